"""The dev split (data.dev_fraction): scene-disjoint, deterministic, the only set checkpoints are selected on.

The selection test runs training.train in process on a 2-scene simulated dataroot, records the command tokens
of every evaluation, and checks that no val token reaches an evaluation before RUN/model is fixed.
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from training.config import CONFIG_DIR, load_config
from training.data.builder import build_source, dev_scenes

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def two_scene_dataroot(tmp_path_factory) -> Path:
    """100 train commands on 2 scenes, 10 val commands (the session's sim_dataroot has a single train scene)."""
    out = tmp_path_factory.mktemp("sim2") / "dataroot"
    subprocess.run([sys.executable, "-m", "training.sim", "--out", str(out), "--train", "100", "--val", "10", "-q"],
                   check=True, cwd=REPO, timeout=600)
    scenes = {c["scene_token"] for c in json.loads((out / "talk2car" / "train_commands.json").read_text())["commands"]}
    assert len(scenes) >= 2, "the fixture needs at least 2 train scenes"
    return out


def _tokens(dataset) -> set[str]:
    return {c.command_token for c in dataset.commands}


def test_dev_scenes_are_deterministic_order_free_and_never_all():
    scenes = [f"scene-{i}" for i in range(20)]
    dev = dev_scenes(scenes, 0.1)
    assert len(dev) == 2 and dev <= set(scenes)
    assert dev_scenes(list(reversed(scenes)) * 3, 0.1) == dev, "repeats and order do not matter"
    assert dev_scenes(scenes, 0.0) == set()
    assert len(dev_scenes(scenes[:2], 0.9)) == 1, "at least one scene stays in train"
    assert len(dev_scenes(scenes, 0.01)) == 1, "at least one dev scene when the fraction is > 0"
    assert dev_scenes(scenes, 0.2) >= dev, "a larger fraction only adds scenes"
    with pytest.raises(ValueError, match="at least 2"):
        dev_scenes(["only"] * 5, 0.1)


@pytest.mark.parametrize("bad", [1.0, -0.1, "0.1", True])
def test_dev_fraction_is_validated(sim_dataroot, bad):
    with pytest.raises(ValueError, match=r"data.dev_fraction must be a number in \[0, 1\)"):
        build_source({"data": {"dataroot": str(sim_dataroot), "dev_fraction": bad}})


def test_dev_and_train_are_scene_disjoint_and_cover_the_train_file(two_scene_dataroot):
    config = {"data": {"dataroot": str(two_scene_dataroot), "dev_fraction": 0.5}, "train": {"seed": 0}}
    source = build_source(config)
    train, dev, val = source.split("train"), source.split("dev"), source.split("val")
    full = build_source({"data": {"dataroot": str(two_scene_dataroot)}}).split("train")
    assert len(dev) and len(train)
    assert _tokens(train) | _tokens(dev) == _tokens(full) and not _tokens(train) & _tokens(dev)
    assert not _tokens(dev) & _tokens(val)
    scenes_of = lambda ds: {source.scene_of(c) for c in ds.commands}  # noqa: E731
    assert not scenes_of(train) & scenes_of(dev), "scene-disjoint"
    other_seed = build_source({**config, "train": {"seed": 7}})
    assert _tokens(other_seed.split("dev")) == _tokens(dev), "the dev split does not depend on train.seed"
    with pytest.raises(ValueError, match="split 'dev' needs data.dev_fraction"):
        build_source({"data": {"dataroot": str(two_scene_dataroot)}}).split("dev")


def test_configs_that_evaluate_during_training_set_a_dev_split():
    for path in sorted(CONFIG_DIR.glob("*.yaml")):
        config = load_config(path.name)
        if int(config.get("train", {}).get("eval_every_epochs", 0) or 0):
            assert 0 < float(config.get("data", {}).get("dev_fraction") or 0) < 1, path.name
    assert load_config("mssg_talk2car.yaml")["data"]["dev_fraction"] > 0


def _train_args(dataroot: Path, out: Path, *sets: str):
    from training.train import build_parser

    argv = ["--config", "mssg_sim.yaml", "--out", str(out), "--dataroot", str(dataroot), "--quiet",
            "--set", "train.batch_size=2", "--set", "train.log_every=1", "--set", "train.epochs=3"]
    for item in sets:
        argv += ["--set", item]
    return build_parser().parse_args(argv)


def test_no_val_command_reaches_checkpoint_selection(two_scene_dataroot, tmp_path, monkeypatch):
    import training.train as train_module
    from training.evaluate import main as evaluate_main

    seen: list[tuple[str, set[str]]] = []
    real_predict = train_module.predict_dataset

    def recording_predict(model, dataset, *args, indices=None, desc="", **kwargs):
        chosen = indices if indices is not None else range(len(dataset))
        seen.append((desc, {dataset.commands[i].command_token for i in chosen}))
        return real_predict(model, dataset, *args, indices=indices, desc=desc, **kwargs)

    real_batches = train_module.epoch_batches
    monkeypatch.setattr(train_module, "predict_dataset", recording_predict)
    # one step per epoch, so that 3 epochs give 2 periodic dev evaluations and the final one in seconds
    monkeypatch.setattr(train_module, "epoch_batches", lambda *a, **k: real_batches(*a, **k)[:1])
    run = tmp_path / "run"
    args = _train_args(two_scene_dataroot, run, "data.dev_fraction=0.5", "train.eval_every_epochs=1",
                       "eval.max_commands=6")
    result = train_module.train(args)

    source = build_source({"data": {"dataroot": str(two_scene_dataroot), "dev_fraction": 0.5}})
    dev, val, train = _tokens(source.split("dev")), _tokens(source.split("val")), _tokens(source.split("train"))
    *selection, report = seen
    assert [d for d, _ in selection] == ["eval dev"] * 3 and report[0] == "eval val"
    for _, tokens in selection:
        assert tokens and tokens <= dev and not tokens & val and not tokens & train
    assert report[1] <= val
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    evals = [r for r in records if r["type"] == "eval"]
    assert [r["split"] for r in evals] == ["dev", "dev", "dev", "val"]
    best = max(evals[:-1], key=lambda r: r["bev_ap"]["A"])  # ties: the first (strictly better replaces)
    assert evals[-1]["step"] == best["step"] and evals[-1]["model"] == "best_dev"
    saved = json.loads((run / "val.json").read_text())
    rows = json.loads((run / "val_per_command.json").read_text())
    assert saved["bev_ap"] == result["bev_ap"] and {r["command_token"] for r in rows} == report[1]
    assert len(json.loads((run / "val_predictions.json").read_text())) == len(report[1])

    # training.evaluate --split dev on the checkpoint is exactly that dev split
    out = tmp_path / "dev_per_command.json"
    assert evaluate_main(["--checkpoint", str(run / "model"), "--dataroot", str(two_scene_dataroot),
                          "--split", "dev", "--json", str(tmp_path / "dev.json"), "--per-command-out", str(out)]) == 0
    assert {r["command_token"] for r in json.loads(out.read_text())} == dev


def test_without_a_dev_split_the_model_is_the_last_checkpoint_and_periodic_eval_is_refused(
        two_scene_dataroot, tmp_path, monkeypatch):
    import training.train as train_module

    with pytest.raises(ValueError, match="eval_every_epochs > 0 needs data.dev_fraction"):
        train_module.train(_train_args(two_scene_dataroot, tmp_path / "refused", "train.eval_every_epochs=1"))
    real_batches = train_module.epoch_batches
    monkeypatch.setattr(train_module, "epoch_batches", lambda *a, **k: real_batches(*a, **k)[:1])
    run = tmp_path / "last"
    train_module.train(_train_args(two_scene_dataroot, run, "eval.max_commands=4"))
    evals = [r for r in map(json.loads, (run / "metrics.jsonl").read_text().splitlines()) if r["type"] == "eval"]
    assert [(r["split"], r["step"], r["model"]) for r in evals] == [("val", 3, "last")]
