"""training.report renders the README's tables from run JSONs: seeds as mean ± std, paired differences with their
standard error, tag breakdowns, sweeps with every value, and the training cost.

The fixtures in test/fixtures/report/ are small run folders (config.json + evaluate-style JSONs with per-command
rows); expected.md is the rendered output, so a change of format shows up as a diff. After a deliberate change:
    .venv/bin/python test/test_report.py --update
"""
from __future__ import annotations

import json
import math
import os
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from training.metrics import summarize
from training.report import distinct_labels, group_runs, main, mean_std, paired, read_run, seed_free_key, training_cost

FIXTURES = Path(__file__).resolve().parent / "fixtures" / "report"
TOKENS = [f"c{i}" for i in range(8)]
ARGS = ["--eval", "val.json", "heldout.json", "--tag", "color", "--sweep"]


def _rows(bev_a: list[int], tokens=TOKENS) -> list[dict]:
    """Per-command rows as training.metrics.per_command_results writes them; B and 3D derived from BEV A."""
    rows = []
    for i, (token, hit) in enumerate(zip(tokens, bev_a)):
        b = bool(hit and i % 2 == 0)
        rows.append({"command_token": token, "category": "car" if i < 6 else "pedestrian",
                     "tags": ["class", "color"] if i < 4 else ["class"], "bev_iou": 0.6 if hit else 0.1,
                     "iou3d": 0.5 if hit else 0.05,
                     "correct": {"bev": {"A": bool(hit), "B": b}, "3d": {"A": bool(hit), "B": b}}})
    return rows


def _write_eval(run: Path, name: str, bev_a: list[int], tokens=TOKENS, per_command: bool = True) -> None:
    """RUN/NAME.json as training.evaluate --json writes it, and RUN/NAME_per_command.json (--per-command-out)."""
    rows = _rows(bev_a, tokens)
    (run / f"{name}.json").write_text(json.dumps(summarize(rows), indent=1) + "\n")
    if per_command:
        (run / f"{name}_per_command.json").write_text(json.dumps(rows, indent=1) + "\n")


RUNS = {  # folder: (config, val BEV@A pattern, held-out pattern or None, val with per-command rows)
    "mssg_s0": ({"name": "mssg_sim", "model": {"type": "mssg"}, "train": {"seed": 0}},
                [1, 0, 1, 0, 1, 0, 0, 0], [1, 0, 0, 1, 0, 0], True),
    "mssg_s1": ({"name": "mssg_sim", "model": {"type": "mssg"}, "train": {"seed": 1}},
                [1, 1, 1, 0, 1, 0, 0, 0], [1, 1, 0, 0, 0, 0], True),
    "img_s0": ({"name": "mssg_img_sim", "model": {"type": "mssg"}, "data": {"load_image": True}, "train": {"seed": 0}},
               [1, 1, 1, 0, 1, 1, 0, 0], [1, 1, 1, 1, 0, 0], True),
    "gru_s0": ({"name": "gbd_gru_sim", "model": {"type": "gbd", "text_encoder": {"type": "gru"}},
                "provenance": {"init_from": "runs/det_sim/model"}, "train": {"seed": 0}},
               [1, 0, 0, 0, 1, 0, 0, 0], None, False),
}


def make_fixtures(folder: Path = FIXTURES) -> None:
    if folder.exists():
        shutil.rmtree(folder)
    for name, (config, val, heldout, per_command) in RUNS.items():
        run = folder / name
        run.mkdir(parents=True)
        (run / "config.json").write_text(json.dumps(config, indent=1) + "\n")
        _write_eval(run, "val", val, per_command=per_command)
        if heldout is not None:
            _write_eval(run, "heldout", heldout, TOKENS[:6])
        else:  # a run without a held-out evaluation copies its val one, so that every run has both sets
            shutil.copyfile(run / "val.json", run / "heldout.json")
        (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in [
            {"type": "machine", "step": 0, "matmul_gflops": 50.0, "threads": 1, "world_size": 2},
            {"type": "train", "step": 10, "elapsed_s": 5.0, "cpu_s": 9.0},
            {"type": "train", "step": 20, "elapsed_s": 10.0, "cpu_s": 18.0},
            {"type": "machine", "step": 10, "matmul_gflops": 40.0, "threads": 1, "world_size": 2},  # --resume
            {"type": "train", "step": 11, "elapsed_s": 1.0, "cpu_s": 2.0},
            {"type": "train", "step": 30, "elapsed_s": 10.0, "cpu_s": 20.0}]))
    sweep = folder / "gamma"
    sweep.mkdir()
    evaluation = summarize(_rows([1, 0, 1, 0, 1, 0, 0, 0]))
    (sweep / "sweep.json").write_text(json.dumps({"key": "model.loss.gamma", "config": "mssg_sim.yaml",
                                                  "values": ["0.1", "0.4", "1.0"],
                                                  "rows": [{"value": "0.1", "run": "x", "eval": evaluation, "step": 20},
                                                           {"value": "1.0", "run": "y", "eval": evaluation, "step": 20}]},
                                                 indent=1) + "\n")
    render(folder, folder / "expected.md")


def render(folder: Path, out: Path) -> None:
    """Render from the folder's parent with relative paths, so that the output does not depend on the clone."""
    here = os.getcwd()
    os.chdir(folder.parent)
    try:
        runs = [f"{folder.name}/{name}" for name in RUNS]
        assert main(["--runs", *runs, *ARGS, f"{folder.name}/gamma", "--out", str(out)]) == 0
    finally:
        os.chdir(here)


def test_report_renders_the_fixture_tables_as_committed(tmp_path):
    folder = tmp_path / "report"
    shutil.copytree(FIXTURES, folder)
    out = tmp_path / "results.md"
    render(folder, out)
    assert out.read_text() == (FIXTURES / "expected.md").read_text(), "format changed: run test/test_report.py --update"


def test_seeds_group_into_one_row_with_mean_and_std():
    runs = [read_run(FIXTURES / name, ["val.json"]) for name in RUNS]
    groups = group_runs(runs)
    assert [(g["label"], g["seeds"]) for g in groups] == [("GBD-GRU", [0]), ("MSSG", [0, 1]), ("MSSG+Img", [0])]
    text = (FIXTURES / "expected.md").read_text()
    m, s = mean_std([37.5, 50.0])
    assert f"| MSSG | 2 (0, 1) | {m:.1f} ± {s:.1f} |" in text
    assert seed_free_key(RUNS["mssg_s0"][0]) == seed_free_key(RUNS["mssg_s1"][0])
    other = {**RUNS["gru_s0"][0], "provenance": {"init_from": "elsewhere/model"}}
    assert seed_free_key(other) == seed_free_key(RUNS["gru_s0"][0]), "the --init-from path is not the config"
    here, copy = ({**RUNS["mssg_s0"][0], "data": {"dataroot": root}} for root in ("runs/quickstart/sim", "data/copy"))
    assert seed_free_key(here) != seed_free_key(copy), "without the data's hash, another path is other data"
    for config, digest in ((here, "ab" * 32), (copy, "ab" * 32)):
        config.setdefault("provenance", {})["train_commands_sha256"] = digest
    assert seed_free_key(here) == seed_free_key(copy), "the same train commands at another path are the same data"
    copy["provenance"]["train_commands_sha256"] = "cd" * 32
    assert seed_free_key(here) != seed_free_key(copy)
    with pytest.raises(ValueError, match="same train.seed"):
        group_runs([runs[0], read_run(FIXTURES / "mssg_s0", ["val.json"])])


def test_paired_difference_and_standard_error_from_per_command_rows():
    base = np.mean([RUNS["mssg_s0"][1], RUNS["mssg_s1"][1]], axis=0)   # correctness averaged over the seeds
    d = np.array(RUNS["img_s0"][1]) - base
    want = f"{100 * d.mean():+.1f} ± {100 * d.std(ddof=1) / math.sqrt(len(d)):.1f}"
    assert want == "+18.8 ± 13.2"
    text = (FIXTURES / "expected.md").read_text()
    assert f"| MSSG+Img − MSSG | 8 | {want} |" in text
    # the colour tag: the first 4 commands only
    dc = d[:4]
    assert f"{100 * dc.mean():+.1f} ± {100 * dc.std(ddof=1) / 2:.1f} |" in text.split("MSSG+Img − MSSG | 8 |")[1].splitlines()[0]
    # a method without per-command rows gets no paired numbers, but keeps its AP columns
    assert "| GBD-GRU | - |" in text and "| GBD-GRU | 1 (0) | 25.0 |" in text
    one = {"a": {("bev", "A"): 1.0}, "b": {("bev", "A"): 0.0}}
    assert paired(one, one)["diff"] == 0.0 and paired(one, one, tokens=["zzz"]) is None


def test_two_variants_whose_folders_share_a_name_are_told_apart_by_their_paths():
    labels = distinct_labels(["MSSG", "MSSG", "GBD-GRU", "MSSG"], ["/a/long41/run", "/a/long42/run", "/b/run", "/c/s0"])
    assert labels == ["MSSG (long41/run)", "MSSG (long42/run)", "GBD-GRU", "MSSG (s0)"]


def test_sweep_lists_every_swept_value_and_cost_sums_resumed_segments():
    text = (FIXTURES / "expected.md").read_text()
    assert "| 0.1 | 37.5 |" in text and "| 0.4 | not finished |" in text and "| 1.0 | 37.5 |" in text
    cost = training_cost(FIXTURES / "mssg_s0")
    assert cost["steps"] == 30 and cost["wall_s"] == 20.0 and cost["cpu_s"] == 38.0
    assert cost["steps_per_s"] == 30 / 20.0 and cost["matmul_gflops"] == [50.0, 40.0]  # each segment's reference


def test_cost_subcommand_and_bad_input(tmp_path, capsys):
    assert main(["cost", "--runs", str(FIXTURES / "mssg_s0"), str(FIXTURES / "img_s0")]) == 0
    out = capsys.readouterr().out
    assert "| total | | 40 | 76 | | |" in out and "steps/s" in out and "| 1.50 | 50.0 / 40.0 |" in out
    assert main(["--runs", str(tmp_path)]) == 2, "a folder without config.json is bad input"
    assert main(["--runs", str(FIXTURES / "mssg_s0"), "--eval", "missing.json"]) == 2


def test_nouns_subcommand_scores_each_name_on_the_reworded_commands(sim_dataroot, tmp_path, capsys):
    """The held-out words of the val programs; a run right exactly on the commands that call their target by one
    name: that name 100.0, every other 0.0, and on the original words (the same tokens) the same split."""
    from training.report import noun_names
    from training.sim.reword import reword
    from training.sim.wording import HELDOUT

    original = json.loads((sim_dataroot / "talk2car" / "val_commands.json").read_text())
    programs = json.loads((sim_dataroot / "sim" / "meta.json").read_text())["commands"]
    words = tmp_path / "val_words.json"
    words.write_text(json.dumps(reword(original, programs, "heldout", seed=3)))
    name_of = noun_names(sim_dataroot, words, "heldout")
    rows = {r["command_token"]: r for r in json.loads(words.read_text())["commands"]}
    assert len(name_of) >= 0.9 * len(rows)  # only typos or the like leave a command out
    for token, (noun, name) in name_of.items():
        assert name in HELDOUT.nouns[noun] and f" {name}" in " " + rows[token]["command"].lower()
    chosen = max(set(name_of.values()), key=lambda k: sum(v == k for v in name_of.values()))

    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"name": "mssg_sim", "model": {"type": "mssg"}}))
    per_command = [{"command_token": t, "category": "car", "tags": ["class"], "bev_iou": 0.0, "iou3d": 0.0,
                    "correct": {k: {"A": name_of.get(t) == chosen, "B": False} for k in ("bev", "3d")}}
                   for t in rows]
    for name in ("words", "original"):
        (run / f"{name}.json").write_text(json.dumps(summarize(per_command)))
        (run / f"{name}_per_command.json").write_text(json.dumps(per_command))
    assert main(["nouns", "--dataroot", str(sim_dataroot), "--commands", str(words), "--runs", str(run),
                 "--eval", "words.json", "original.json"]) == 0
    out = capsys.readouterr().out
    n = sum(v == chosen for v in name_of.values())
    assert f"| {chosen[0]} | {chosen[1]} | {n} | 100.0 | 100.0 |" in out
    others = [line for line in out.splitlines() if line.startswith("| ") and "---" not in line
              and not line.startswith("| noun") and f"| {chosen[1]} |" not in line]
    assert others and all(line.endswith("| 0.0 | 0.0 |") for line in others)
    args = ["nouns", "--dataroot", str(sim_dataroot), "--runs", str(run), "--eval", "words.json"]
    assert main(args) == 2, "no --commands"
    assert main(args + ["--commands", str(words), "--grammar", "klingon"]) == 2


if __name__ == "__main__":
    if "--update" in sys.argv:
        make_fixtures()
        print(f"wrote {FIXTURES}")


def test_colour_and_landing_subcommands_on_a_simulated_dataroot(sim_dataroot, tmp_path, capsys):
    from training.data.builder import build_source
    from training.report import LANDING, colour_groups

    meta = json.loads((sim_dataroot / "sim" / "meta.json").read_text())["annotations"]
    source = build_source({"data": {"dataroot": str(sim_dataroot)}})
    val = source.split("val")
    split_of = colour_groups(sim_dataroot)
    colour_commands = [c for c in val.commands if "color" in c.tags]
    assert set(split_of) == {c.command_token for c in colour_commands}
    for c in colour_commands:  # "target" exactly when the target's colour is the first colour word of the command
        first = min((c.command.lower().find(w), w) for w in ("white", "black", "silver", "grey", "gray", "red", "blue",
                                                                 "green", "yellow", "orange", "brown")
                    if f" {w}" in f" {c.command.lower()}")[1]
        assert (split_of[c.command_token] == "target") == (meta[c.box_token]["colour"] in (first, {"gray": "grey"}.get(first)))

    # a run whose predictions are the GT boxes: every colour command correct, every prediction on its target
    run = tmp_path / "gt"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"name": "mssg_sim", "model": {"type": "mssg"}}))
    predictions = [{"command_token": c.command_token, "center": val.boxes[i][:3].tolist(),
                    "size": val.boxes[i][3:6].tolist(), "yaw": float(val.boxes[i][6])} for i, c in enumerate(val.commands)]
    (run / "heldout_predictions.json").write_text(json.dumps(predictions))
    rows = [{"command_token": c.command_token, "category": c.super_class, "tags": list(c.tags), "bev_iou": 1.0,
             "iou3d": 1.0, "correct": {"bev": {"A": True, "B": True}, "3d": {"A": True, "B": True}}} for c in val.commands]
    (run / "heldout.json").write_text(json.dumps(summarize(rows)))
    (run / "heldout_per_command.json").write_text(json.dumps(rows))
    far = tmp_path / "far"
    shutil.copytree(run, far)
    (far / "heldout_predictions.json").write_text(json.dumps(
        [{**p, "center": [p["center"][0] + 60.0, *p["center"][1:]]} for p in predictions]))

    assert main(["colours", "--dataroot", str(sim_dataroot), "--runs", str(run)]) == 0
    out = capsys.readouterr().out
    n_target = sum(v == "target" for v in split_of.values())
    assert f"first colour word is the target's ({n_target})" in out and "| MSSG |" in out
    assert main(["landing", "--dataroot", str(sim_dataroot), "--runs", str(run), str(far), "--tag", ""]) == 0
    out = capsys.readouterr().out
    assert f"| {LANDING[0]} | 100.0 % | 0.0 % |" in out and f"| {LANDING[3]} | 0.0 % | 100.0 % |" in out
    assert "| MSSG (gt) | MSSG (far) |" in out, "two runs of one method are told apart by their folders"
    assert main(["landing", "--dataroot", str(tmp_path), "--runs", str(run)]) == 2, "not a simulated dataroot"
