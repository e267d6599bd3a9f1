"""scripts/reproduce_comparison.sh's plan (and reproduce_colour.sh's, before or after it), run against a recording
stand-in for python (PY=...): every run trains the main job's schedule (steps and processes from its schedule.json),
the main job's own run is a row without being trained twice, a killed run resumes, and a rerun of a finished comparison
trains nothing.

The stand-in writes the files each tool would write (empty JSON objects, a model folder) and logs its arguments;
``python -c`` snippets run on the real interpreter, so the script's own schedule and config checks are exercised.
"""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from training.benchmark import SWEEP
from training.config import load_config

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "reproduce_comparison.sh"
COLOUR = ROOT / "scripts" / "reproduce_colour.sh"

FAKE_PYTHON = r'''#!{python}
import json, os, subprocess, sys
from pathlib import Path
argv = sys.argv[1:]
if argv[:1] == ["-c"]:
    sys.exit(subprocess.call([{python!r}, *argv]))
with open(os.environ["FAKE_LOG"], "a") as log:
    log.write(json.dumps({{"argv": argv, "omp": os.environ.get("OMP_NUM_THREADS")}}) + "\n")
def arg(flag):
    return argv[argv.index(flag) + 1] if flag in argv else None
module = argv[argv.index("-m") + 1] if "-m" in argv else None
if module == "torch.distributed.run":
    module = argv[argv.index("-m", argv.index("-m") + 1) + 1]
if module == "training.train":
    run = Path(arg("--out"))
    if os.environ.get("FAKE_KILL") == run.name:
        (run / "last").mkdir(parents=True, exist_ok=True)
        (run / "last" / "model.safetensors").write_text("")
        sys.exit(1)
    (run / "model").mkdir(parents=True, exist_ok=True)
    (run / "config.json").write_text(json.dumps({{"name": Path(arg("--config")).stem, "train": {{}}}}))
    (run / "val.json").write_text("{{}}")
elif module == "training.sim":
    (Path(arg("--out")) / "talk2car").mkdir(parents=True, exist_ok=True)
    (Path(arg("--out")) / "talk2car" / "val_commands.json").write_text("{{}}")
elif module == "training.sweep":
    Path(arg("--out")).mkdir(parents=True, exist_ok=True)
else:
    for flag in ("--out", "--json", "--per-command-out", "--predictions-out"):
        if arg(flag):
            Path(arg(flag)).parent.mkdir(parents=True, exist_ok=True)
            Path(arg(flag)).write_text("{{}}")
'''


def _setup(tmp_path: Path, steps: int = 17, processes: int = 2, main_steps: int | None = None, older_recipe=False):
    fake = tmp_path / "fakepy"
    fake.write_text(FAKE_PYTHON.format(python=sys.executable))
    fake.chmod(0o755)
    main = tmp_path / "quickstart"
    (main / "sim").mkdir(parents=True)
    (main / "schedule.json").write_text(json.dumps({"steps": steps, "processes": processes}))
    (main / "mssg").mkdir()
    main_config = load_config("mssg_paint_sim.yaml", [f"train.steps={steps if main_steps is None else main_steps}"])
    if older_recipe:
        main_config["model"].pop("spatial_prior")
    (main / "mssg" / "config.json").write_text(json.dumps(main_config))
    (main / "mssg" / "done").write_text("")
    samples = tmp_path / "samples"  # the benchmark's sweep, as the script checks for it before training
    samples.mkdir()
    (samples / SWEEP).write_bytes(b"")
    env = {**os.environ, "PY": str(fake), "MAIN": str(main), "D": str(main / "sim"), "OUT": str(tmp_path / "out"),
           "FAKE_LOG": str(tmp_path / "log.jsonl"), "OMP_NUM_THREADS": "4", "SEEDS": "1", "LONG": "0",
           "LIDAR_GROUNDING_SAMPLES": str(samples)}
    return env


def _run(env: dict, script: Path = SCRIPT, **extra) -> tuple:
    """(the finished process, the stand-in's logged calls) of one run of ``script``."""
    log = Path(env["FAKE_LOG"])
    log.unlink(missing_ok=True)
    done = subprocess.run(["bash", str(script)], env={**env, **extra}, cwd=ROOT, capture_output=True, text=True)
    calls = [json.loads(line) for line in log.read_text().splitlines()] if log.exists() else []
    return done, calls


def _trained(calls):
    """run folder name -> its training call"""
    return {c["argv"][c["argv"].index("--out") + 1].rsplit("/", 1)[-1]: c
            for c in calls if "training.train" in c["argv"]}


def test_every_run_trains_the_main_jobs_schedule_on_its_processes(tmp_path):
    done, calls = _run(_setup(tmp_path))
    assert done.returncode == 0, done.stderr[-2000:]
    trained = _trained(calls)
    assert {"det_sim", "det_img_light", "mssg_late_sim", "mssg_late_pre", "mssg_late_img_sim", "mssg_late_pre_img",
            "gbd_gru_sim", "gbd_bert_sim", "mssg_sim", "gbd_gru_sim_s1", "mssg_late_sim_s1", "mssg_late_img_sim_s1",
            "mssg_late_pre_img_s1", "det_sim_noaug", "det_img_light_noaug"} == set(trained)
    for name, call in trained.items():
        argv = call["argv"]
        assert argv[:4] == ["-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2"], name
        assert call["omp"] == "2", name                                       # 4 threads shared by 2 processes
        assert "train.steps=17" in argv, name
    assert "train.seed=1" in trained["mssg_late_sim_s1"]["argv"]
    pre_img = trained["mssg_late_pre_img"]["argv"]
    assert pre_img[pre_img.index("--init-from") + 1].endswith("out/det_img_light/model")
    # the main job's run is the MSSG+Paint row: linked, evaluated on both held-out sets, not trained again
    paint = tmp_path / "out" / "mssg_paint_sim"
    assert paint.is_symlink() and paint.resolve() == (tmp_path / "quickstart" / "mssg").resolve()
    for name in ("heldout.json", "heldout_words_per_command.json", "heldout_predictions.json"):
        assert (paint / name).is_file() and (tmp_path / "out" / "mssg_late_sim" / name).is_file()
    report = [c["argv"] for c in calls if "training.report" in c["argv"] and "--baseline" in c["argv"]]
    assert report and report[0][report[0].index("--baseline") + 1] == "MSSG (mssg_late_sim)"


def test_a_rerun_resumes_the_killed_run_and_trains_nothing_finished(tmp_path):
    env = _setup(tmp_path, processes=1)
    done, _ = _run(env, FAKE_KILL="mssg_late_img_sim")
    assert done.returncode != 0
    done, calls = _run(env)
    assert done.returncode == 0, done.stderr[-2000:]
    trained = _trained(calls)
    assert "det_sim" not in trained and "mssg_late_sim" not in trained      # finished before the kill
    argv = trained["mssg_late_img_sim"]["argv"]
    assert argv[:2] == ["-m", "training.train"] and "--resume" in argv      # one process: no torchrun
    done, calls = _run(env)
    assert done.returncode == 0 and not _trained(calls)


@pytest.mark.parametrize("other", ["schedule", "recipe"])
def test_a_main_job_of_another_schedule_or_recipe_is_trained_as_its_own_row(tmp_path, other):
    done, calls = _run(_setup(tmp_path, main_steps=5) if other == "schedule" else _setup(tmp_path, older_recipe=True))
    assert done.returncode == 0, done.stderr[-2000:]
    assert "train.steps=17" in _trained(calls)["mssg_paint_sim"]["argv"]
    assert not (tmp_path / "out" / "mssg_paint_sim").is_symlink()


def test_without_the_benchmarks_sweep_it_says_so_before_training(tmp_path):
    done, calls = _run(_setup(tmp_path), LIDAR_GROUNDING_SAMPLES=str(tmp_path / "nowhere"))
    assert done.returncode == 2 and "real sweep is not found" in done.stderr and not calls


def test_without_a_main_job_it_says_what_to_run(tmp_path):
    env = _setup(tmp_path)
    (Path(env["MAIN"]) / "schedule.json").unlink()
    done, calls = _run(env)
    assert done.returncode == 2 and "run bash scripts/quickstart.sh" in done.stderr and not calls


@pytest.mark.parametrize("first", ["comparison", "colour"])
def test_the_colour_analysis_trains_the_comparisons_schedule_and_shares_its_mssg_run(tmp_path, first):
    """Run after the comparison, the colour analysis reuses its held-out dataroot and mssg_sim row; run first, it
    makes them itself (the same paths), and the comparison then does not train mssg_sim again."""
    env = _setup(tmp_path)
    if first == "comparison":
        done, _ = _run(env)
        assert done.returncode == 0, done.stderr[-2000:]
    done, calls = _run(env, COLOUR)
    assert done.returncode == 0, done.stderr[-2000:]
    trained = _trained(calls)
    colour_runs = {"mssg_img_sim", "det_img_sim", "colour_img_seed1", "colour_img_no_pixels", "colour_paper_branch",
                   "colour_paper_branch_lr3", "colour_paper_branch_det_image"}
    assert set(trained) == (colour_runs if first == "comparison" else colour_runs | {"mssg_sim"})
    for name, call in trained.items():
        argv = call["argv"]
        assert argv[:4] == ["-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2"], name
        where = "out/mssg_sim" if name == "mssg_sim" else f"out/colour/{name}"
        assert "train.steps=17" in argv and argv[argv.index("--out") + 1].endswith(where), name
    assert (first == "colour") == any("training.sim" in c["argv"] for c in calls)   # the held-out dataroot
    assert (tmp_path / "out" / "mssg_sim" / "heldout_predictions.json").is_file()
    report = next(c["argv"] for c in calls if "training.report" in c["argv"] and "--tag" in c["argv"]
                  and "landing" not in c["argv"])
    runs = report[report.index("--runs") + 1:report.index("--eval")]
    assert runs[0].endswith("out/mssg_sim") and runs[1].endswith("out/colour/mssg_img_sim")  # the paired reference
    if first == "colour":
        done, calls = _run(env)
        assert done.returncode == 0, done.stderr[-2000:]
        assert "mssg_sim" not in _trained(calls) and "mssg_late_sim" in _trained(calls)
