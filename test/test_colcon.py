"""`colcon build` of the repository gives the ROS 2 layout `ros2 run lidar_grounding_ros grounder` needs."""
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def find_colcon():
    beside = Path(sys.executable).parent / "colcon"
    return str(beside) if beside.is_file() else shutil.which("colcon")


def test_colcon_build_layout(tmp_path, ros_env):
    colcon = find_colcon()
    if colcon is None:
        pytest.skip("colcon is not installed (pip install colcon-common-extensions)")
    install = tmp_path / "install"
    # --paths (not --base-paths): never crawl into a venv inside the repo, whose ROS wheels ship package.xml files.
    done = subprocess.run([colcon, "--log-base", str(tmp_path / "log"), "build", "--merge-install",
                           "--paths", str(REPO), "--build-base", str(tmp_path / "build"),
                           "--install-base", str(install)], cwd=tmp_path, capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stdout + done.stderr
    grounder = install / "lib" / "lidar_grounding_ros" / "grounder"
    assert grounder.is_file() and os.access(grounder, os.X_OK)
    assert (install / "share" / "ament_index" / "resource_index" / "packages" / "lidar_grounding_ros").is_file()
    assert (install / "share" / "lidar_grounding_ros" / "package.xml").is_file()
    site = next((install / "lib").glob("python3*/site-packages"))
    for name in ("fastdds_large_data.xml", "grounder.yaml", "grounder.rviz"):  # share/ and beside the package
        assert (install / "share" / "lidar_grounding_ros" / "config" / name).is_file(), name
        assert (site / "lidar_grounding_ros" / "config" / name).is_file(), name
    # The installed executable runs the node: a missing checkpoint is a clear error and exit code 2.
    env = dict(ros_env, PYTHONPATH=os.pathsep.join(filter(None, [str(site), ros_env.get("PYTHONPATH")])))
    run = subprocess.run([str(grounder), "--ros-args", "-p", f"model_path:={tmp_path / 'missing'}"], env=env,
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 2, run.stdout + run.stderr
    assert f"checkpoint directory {tmp_path / 'missing'} does not exist" in run.stderr
