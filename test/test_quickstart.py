"""training.quickstart's printed table: the language ablation line and the tag table."""
from training.metrics import evaluate_predictions
from training.quickstart import language_line, tag_markdown


def _result(hit_first_only: bool) -> dict:
    anns = [{"command_token": t, "category": "car", "center": [0.0, 10.0 * i, 0.0], "size": [2.0, 4.0, 1.5],
             "yaw": 0.0, "tags": ["class", "side"] if i else ["class"]} for i, t in enumerate("abcd")]
    preds = [dict(a) for a in anns]
    if hit_first_only:
        preds = [preds[0]] + [{**p, "center": [9.0, p["center"][1], 0.0]} for p in preds[1:]]
    return evaluate_predictions(preds, anns)


def _fake_step(result: dict, commands: list | None = None, step_envs: list | None = None):
    """A stand-in for quickstart.run_step: the done file appears, and the trainer's val evaluation beside it."""
    import json

    envs = step_envs if step_envs is not None else []

    def step(name, cmd, done=None, env=None):
        if commands is not None:
            commands.append(cmd)
            envs.append(env)
        if done is not None and not done.exists():
            done.parent.mkdir(parents=True, exist_ok=True)
            done.write_text(json.dumps(result) if done.suffix == ".json" else "")
            if "training.train" in cmd:
                (done.parent / "val.json").write_text(json.dumps(result))
                (done.parent / "val_predictions.json").write_text("[]")
        return 0.0

    return step


def test_language_line_reports_the_kept_share_of_bev_ap():
    plain, shuffled = _result(False), _result(True)
    assert plain["bev_ap"]["A"] == 100.0 and shuffled["bev_ap"]["A"] == 25.0
    assert language_line(plain, shuffled) == ("Language ablation: with shuffled commands BEV AP@A falls from 100.0 "
                                              "to 25.0 (25 % kept; the bar is <= 25 %).")
    rows = tag_markdown(shuffled).splitlines()
    assert rows[2].startswith("| class | 4 | 25.0") and rows[3].startswith("| side | 3 | 0.0")


def test_main_job_writes_only_under_out_and_leaves_docs_images_alone(tmp_path, monkeypatch):
    """The quick start's steps are stubbed (files appear as the real tools would write them); what is checked is
    where the job itself writes: docs/images is untouched unless --readme-pictures is given."""
    import hashlib
    import json
    from pathlib import Path

    import training.gallery
    import training.quickstart as quickstart

    docs = Path(quickstart.__file__).resolve().parents[1] / "docs" / "images"
    before = {p.name: hashlib.sha1(p.read_bytes()).hexdigest() for p in docs.glob("*.png")}
    commands = []
    fake_step = _fake_step(_result(False), commands)

    def fake_gallery(dataroot, ann, preds, out, per_side=6, version=None):
        for side in ("best", "worst"):
            (out / side).mkdir(parents=True, exist_ok=True)
            (out / side / "tok.png").write_bytes(b"png " + side.encode())
        return {"best": ["tok"], "worst": ["tok"]}

    monkeypatch.setattr(quickstart, "run_step", fake_step)
    monkeypatch.setattr(training.gallery, "write_gallery", fake_gallery)
    out = tmp_path / "runs" / "quickstart"
    (out / "mssg").mkdir(parents=True)
    (out / "mssg" / "metrics.jsonl").write_text(json.dumps({"type": "train", "step": 100, "elapsed_s": 40.0,
                                                            "cpu_s": 70.0}) + "\n")
    assert quickstart.main(["--out", str(out), "--max-steps", "100", "--processes", "1"]) == 0
    assert "training cost: 100 steps, 40 s wall, 70 s CPU, 2.50 steps/s" in (out / "table.md").read_text()
    assert json.loads((out / "eval_plain.json").read_text()) == _result(False)  # the trainer's val evaluation
    assert not any("training.evaluate" in c and "--shuffle-commands" not in c for c in commands)
    after = {p.name: hashlib.sha1(p.read_bytes()).hexdigest() for p in docs.glob("*.png")}
    assert after == before, "the main job must not touch docs/images"

    pictures = tmp_path / "pictures"
    pictures.mkdir()
    assert quickstart.main(["--out", str(out), "--max-steps", "100", "--readme-pictures", str(pictures)]) == 0
    assert sorted(p.name for p in pictures.iterdir()) == ["embedded_failure.png", "embedded_success.png"]
    assert (pictures / "embedded_failure.png").read_bytes() == b"png worst"


def test_gallery_refresh_docs_copies_the_first_best_and_worst_case(tmp_path):
    from training.gallery import refresh_docs

    for side in ("best", "worst"):
        (tmp_path / "g" / side).mkdir(parents=True)
        for token in ("a", "b"):
            (tmp_path / "g" / side / f"{token}.png").write_bytes(f"{side}-{token}".encode())
    target = tmp_path / "images"
    target.mkdir()
    written = refresh_docs(tmp_path / "g", {"best": ["b", "a"], "worst": ["a", "b"]}, target)
    assert [p.name for p in written] == ["embedded_success.png", "embedded_failure.png"]
    assert (target / "embedded_success.png").read_bytes() == b"best-b"
    assert (target / "embedded_failure.png").read_bytes() == b"worst-a"


def test_budget_sets_the_schedule_from_the_measured_rate_and_max_steps_reproduces_it(tmp_path, monkeypatch, capsys):
    """--budget-minutes: the calibrated steps/s fills what is left of the budget; the chosen N is printed with the
    machine's matmul GFLOP/s, kept for a resume, and --max-steps N passes exactly N to training, on --processes
    processes."""
    import json
    import sys

    import training.quickstart as quickstart

    commands, envs, calibrated = [], [], []
    monkeypatch.setattr(quickstart, "run_step", _fake_step(_result(False), commands, envs))
    monkeypatch.setattr(quickstart, "calibrate", lambda *a, **k: calibrated.append(a) or 10.0)
    monkeypatch.setenv("OMP_NUM_THREADS", "4")
    monkeypatch.setattr("training.gallery.write_gallery", lambda *a, **k: {"best": [], "worst": []})
    assert quickstart.main(["--out", str(tmp_path / "a"), "--budget-minutes", "2"]) == 0
    plan = json.loads((tmp_path / "a" / "schedule.json").read_text())
    assert plan["steps_per_s"] == 10.0 and plan["matmul_gflops"] > 0
    # 2 minutes at 10 steps/s, less what the (faked) steps before calibration took and the reserve
    assert int(10.0 * 110) - quickstart.RESERVE_STEPS <= plan["steps"] <= int(10.0 * 120) - quickstart.RESERVE_STEPS
    train = next(c for c in commands if "training.train" in c)
    assert f"train.steps={plan['steps']}" in train
    # the default recipe: two processes of one keyframe each (torchrun), calibrated so, the threads shared
    assert train[1:4] == ["-m", "torch.distributed.run", "--standalone"] and "--nproc_per_node=2" in train
    assert envs[commands.index(train)]["OMP_NUM_THREADS"] == "2"
    assert calibrated[0][-1] == 2 and plan["processes"] == 2
    printed = capsys.readouterr().out
    assert f"--max-steps {plan['steps']} --processes 2" in printed and "GFLOP/s" in printed
    assert quickstart.budget_steps(2.0, 600.0, 100.0) == (600 - 100) * 2 - quickstart.RESERVE_STEPS
    assert quickstart.budget_steps(4.0, 600.0, 100.0) == (600 - 100) * 4 - quickstart.RESERVE_STEPS  # a faster machine
    assert quickstart.budget_steps(2.0, 60.0, 100.0) == quickstart.MIN_STEPS
    simulate = next(c for c in commands if "training.sim" in c)
    assert simulate[simulate.index("--train") + 1] == str(quickstart.DEFAULT_TRAIN_COMMANDS)
    at = simulate.index("--commands-per-keyframe")
    assert simulate[at + 1:at + 3] == [str(v) for v in quickstart.DEFAULT_COMMANDS_PER_KEYFRAME]
    commands.clear()
    envs.clear()
    assert quickstart.main(["--out", str(tmp_path / "b"), "--max-steps", "77", "--train-commands", "500",
                            "--commands-per-keyframe", "3", "7"]) == 0
    assert "train.steps=77" in next(c for c in commands if "training.train" in c)
    simulate = next(c for c in commands if "training.sim" in c)
    assert simulate[simulate.index("--train") + 1] == "500"
    assert simulate[simulate.index("--commands-per-keyframe") + 1:][:2] == ["3", "7"]
    commands.clear()
    envs.clear()
    assert quickstart.main(["--out", str(tmp_path / "c"), "--max-steps", "5", "--processes", "1"]) == 0
    train = next(c for c in commands if "training.train" in c)
    assert train[:3] == [sys.executable, "-m", "training.train"] and envs[commands.index(train)] is None


def test_calibration_measures_training_steps_per_second(sim_dataroot, tmp_path):
    import sys

    from training.quickstart import calibrate

    rate = calibrate(sys.executable, "mssg_sim.yaml", ["train.batch_size=2"], sim_dataroot, tmp_path / "cal")
    assert 0.05 < rate < 500
    assert not (tmp_path / "cal").exists()  # the throwaway run is removed


def test_calibration_on_two_processes_runs_torchrun(sim_dataroot, tmp_path, monkeypatch):
    """The main job's default launch: torchrun --standalone from the quick start, each process half the threads."""
    import sys

    from training.quickstart import calibrate

    monkeypatch.setenv("OMP_NUM_THREADS", "2")
    overrides = ["train.group_by_keyframe=true", "train.batch_size=1", "train.steps=40"]
    rate = calibrate(sys.executable, "mssg_sim.yaml", overrides, sim_dataroot, tmp_path / "cal", processes=2)
    assert 0.05 < rate < 500
