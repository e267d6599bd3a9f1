"""training.train end to end on the simulator: checkpoints, resume after a kill, and torchrun on 2 CPU processes."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from models.checkpoint import load_model

TINY = ["--set", "eval.max_commands=8", "--set", "train.log_every=1", "--set", "train.batch_size=2"]


def _env():
    return dict(os.environ, OMP_NUM_THREADS="1", HF_HUB_OFFLINE="1")


def _train_cmd(sim_dataroot: Path, out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "training.train", "--config", "mssg_sim.yaml", "--out", str(out), "--dataroot",
            str(sim_dataroot), "--quiet", *TINY, *extra]


def _records(run: Path, kind: str) -> list[dict]:
    lines = (run / "metrics.jsonl").read_text().splitlines()
    return [r for r in map(json.loads, lines) if r["type"] == kind]


def test_resume_after_kill_continues_at_the_saved_step(sim_dataroot, tmp_path):
    run = tmp_path / "run"
    # the left half of the frustum only, so that some GT centres fall outside the grid and are counted as skipped
    cmd = _train_cmd(sim_dataroot, run, "--max-steps", "12", "--set", "train.save_every_steps=3",
                     "--set", "model.point_encoder.point_cloud_range=[-20.0, 0.0, -5.0, 0.0, 60.0, 3.0]")
    proc = subprocess.Popen(cmd, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    state = run / "last" / "training_state.json"
    deadline = time.time() + 300
    try:
        while not state.exists() and proc.poll() is None and time.time() < deadline:
            time.sleep(0.2)
        assert state.exists(), f"no checkpoint in {run / 'last'} (exit {proc.poll()}): {proc.stderr.read()[-2000:]}"
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
    killed_at = max(r["step"] for r in _records(run, "train"))
    assert killed_at < 12, "the run finished before it could be killed: make it longer"
    saved_step = json.loads(state.read_text())["extra"]["step"] if "extra" in json.loads(state.read_text()) else None
    subprocess.run(cmd + ["--resume"], env=_env(), check=True, capture_output=True, timeout=600)
    steps = [r["step"] for r in _records(run, "train")]
    resumed = steps[steps.index(killed_at) + 1:] if killed_at in steps else steps
    assert resumed[0] <= killed_at + 1 and resumed[-1] == 12, f"steps after resume: {resumed}"
    assert resumed[0] > 1, f"--resume restarted from scratch: {steps}"
    if saved_step is not None:
        assert resumed[0] == saved_step + 1
        records = _records(run, "train")
        first_run = records[:steps.index(killed_at) + 1]
        kept = [r for r in first_run if r["step"] <= saved_step] + records[steps.index(killed_at) + 1:]
        assert records[-1]["num_skipped_total"] == sum(r["num_skipped"] for r in kept) > 0
    assert _records(run, "eval")[-1]["step"] == 12
    # each segment measures the speed reference its steps/s are read with (training.report cost)
    machine = _records(run, "machine")
    assert [r["step"] for r in machine] == [0, resumed[0] - 1], machine
    assert all(r["matmul_gflops"] > 0 and r["threads"] == 1 and r["world_size"] == 1 for r in machine)
    model = load_model(run / "model")
    assert sum(p.numel() for p in model.parameters()) > 0
    assert not list(run.rglob("*.pt")) and not list(run.rglob("*.pkl")), "no pickle checkpoints"


@pytest.mark.parametrize("grouped", [False, True], ids=["per_command", "grouped_by_keyframe"])
def test_torchrun_two_cpu_processes(sim_dataroot, tmp_path, grouped):
    run = tmp_path / "ddp"
    cmd = _train_cmd(sim_dataroot, run, "--max-steps", "3")
    if grouped:  # the main job's batches: each rank grounds every command of its own keyframe
        cmd += ["--set", "train.group_by_keyframe=true", "--set", "train.batch_size=1"]
    cmd[1:3] = ["-m", "torch.distributed.run", "--nproc_per_node=2", "--master_port", str(29500 + os.getpid() % 500),
                "-m", "training.train"]
    result = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    # every gradient matches its parameter's layout, so DDP's reducer copies no bucket view (and says nothing)
    assert "Grad strides do not match" not in result.stderr, result.stderr[-3000:]
    steps = [r["step"] for r in _records(run, "train")]
    assert steps == [1, 2, 3], f"rank 0 alone logs each step once: {steps}"
    assert [(r["step"], r["world_size"]) for r in _records(run, "machine")] == [(0, 2)]
    # the world size is part of the recipe, so training.report does not take this run for a one-process one
    assert json.loads((run / "config.json").read_text())["provenance"]["world_size"] == 2
    assert (run / "model" / "model.safetensors").is_file() and (run / "last" / "training_state.json").is_file()
    load_model(run / "model")


def test_help_explains_itself():
    out = subprocess.run([sys.executable, "-m", "training.train", "--help"], capture_output=True, text=True, check=True)
    for flag in ("--config", "--out", "--dataroot", "--version", "--max-steps", "--resume", "--init-from", "--init-only",
                 "--set"):
        assert flag in out.stdout


def test_missing_dataroot_is_a_clear_error(tmp_path):
    out = subprocess.run([sys.executable, "-m", "training.train", "--config", "mssg_sim.yaml", "--out",
                          str(tmp_path / "r"), "--dataroot", str(tmp_path / "nope")], capture_output=True, text=True,
                         env=_env())
    assert out.returncode != 0 and "nope" in out.stderr and "does not exist" in out.stderr


def test_sweep_trains_one_run_per_value_and_resumes_without_retraining(sim_dataroot, tmp_path):
    out = tmp_path / "gamma"
    cmd = [sys.executable, "-m", "training.sweep", "--config", "mssg_sim.yaml", "--dataroot", str(sim_dataroot),
           "--key", "model.loss.gamma", "--values", "0.1", "1.0", "--out", str(out), "--max-steps", "2",
           "--parallel", "2", *TINY]
    result = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    sweep = json.loads((out / "sweep.json").read_text())
    assert [row["value"] for row in sweep["rows"]] == ["0.1", "1.0"] and all(r["step"] == 2 for r in sweep["rows"])
    for value in ("0.1", "1.0"):
        config = json.loads((out / f"model.loss.gamma={value}" / "config.json").read_text())
        assert config["model"]["loss"]["gamma"] == float(value)
    assert "| model.loss.gamma |" in result.stdout and "| 1.0 |" in result.stdout
    before = (out / "model.loss.gamma=0.1" / "metrics.jsonl").read_text()
    again = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=600)
    assert again.returncode == 0 and "0 of 2 values to train" in again.stderr
    assert (out / "model.loss.gamma=0.1" / "metrics.jsonl").read_text() == before


def test_the_main_jobs_painted_config_trains_and_evaluates_from_the_cli(sim_dataroot, tmp_path):
    """The quick start's default config end to end: the loader paints every point from the dataroot's JPEGs,
    attribute grounding trains on them (its losses are logged), and the checkpoint grounds offline."""
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "training.train", "--config", "mssg_paint_sim.yaml", "--out", str(run), "--dataroot",
           str(sim_dataroot), "--quiet", "--max-steps", "4", "--set", "eval.max_commands=8", "--set",
           "train.log_every=1"]
    subprocess.run(cmd, env=_env(), check=True, capture_output=True, timeout=600)
    train = _records(run, "train")
    assert len(train) == 4 and all("loss_attr_image" in r and "aux_loss" in r for r in train)
    assert _records(run, "eval")[-1]["num_commands"] == 8
    saved = json.loads((run / "model" / "config.json").read_text())
    assert saved["data"]["paint_points"] and saved["model"]["attributes"]["painted_columns"] == [5, 6, 7]
