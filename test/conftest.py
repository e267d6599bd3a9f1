"""Shared pytest fixtures.

ROS isolation: every process that starts ROS must keep DDS on loopback and use its own domain, so
the environment is set here, at import time, before any test imports rclpy or spawns a process.
"""
import os
from pathlib import Path

import pytest

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ["ROS_DOMAIN_ID"] = str(20 + os.getpid() % 80)  # 20..99, distinct per pytest process
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
SHARED_DATA = SHARED / "data"
NUSCENES_SAMPLES = Path(os.environ.get("LIDAR_GROUNDING_SAMPLES", SHARED_DATA / "nuscenes_samples"))
TALK2CAR_DIR = SHARED_DATA / "talk2car"


def _require(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"real data not available: {path} is missing (it lives in ../shared beside the repo)")
    return path


@pytest.fixture(scope="session")
def talk2car_val_json() -> Path:
    """The real Talk2Car v1.1 val command file (skips when ../shared is absent)."""
    return _require(TALK2CAR_DIR / "val_commands.json")


@pytest.fixture(scope="session")
def nuscenes_samples_dir() -> Path:
    """The real nuScenes sweep/images/info folder (skips when ../shared is absent)."""
    return _require(NUSCENES_SAMPLES)


@pytest.fixture()
def ros_env() -> dict:
    """Environment for a subprocess that starts ROS: loopback-only discovery, this run's domain."""
    env = dict(os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["ROS_DOMAIN_ID"] = os.environ["ROS_DOMAIN_ID"]
    return env


@pytest.fixture(scope="session")
def sim_dataroot(tmp_path_factory) -> Path:
    """A small embedded nuScenes-format dataroot (40 train / 10 val), generated once per session."""
    import importlib.util
    import subprocess
    import sys

    if importlib.util.find_spec("training.sim.__main__") is None:
        pytest.skip("the simulator (python -m training.sim) is not available yet")
    out = tmp_path_factory.mktemp("sim") / "dataroot"
    subprocess.run([sys.executable, "-m", "training.sim", "--out", str(out), "--train", "40", "--val", "10"],
                   check=True, cwd=REPO, timeout=600)
    return out
