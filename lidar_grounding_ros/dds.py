"""ROS/DDS environment for the grounder's processes: loopback only, and large samples over SHM.

Every process that starts ROS here calls :func:`ensure_ros_env` before ``rclpy.init``. Values the
user already set win; only absent ones are filled in.
"""
from __future__ import annotations

import os
import signal
import subprocess
from pathlib import Path

FASTDDS_PROFILE = Path(__file__).resolve().parent / "config" / "fastdds_large_data.xml"
PROFILE_VARIABLES = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")


def ros_env(env: dict | None = None) -> dict:
    """``env`` (default: os.environ) plus the grounder's defaults, as a new dict for a subprocess.

    RMW_IMPLEMENTATION=rmw_fastrtps_cpp and the large-data Fast DDS profile (both profile variables,
    for Fast DDS 2.x and 3.x) when no profile is set; ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST.
    """
    env = dict(os.environ if env is None else env)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    if env["RMW_IMPLEMENTATION"].startswith("rmw_fastrtps") and not any(env.get(v) for v in PROFILE_VARIABLES):
        for variable in PROFILE_VARIABLES:
            env[variable] = str(FASTDDS_PROFILE)
    return env


def ensure_ros_env() -> None:
    """Apply :func:`ros_env` to this process (call before rclpy.init)."""
    for key, value in ros_env().items():
        if os.environ.get(key) != value:
            os.environ[key] = value


def stop_process_group(process: subprocess.Popen | None, grace_s: float = 15.0) -> int | None:
    """Stop a ROS process started with ``start_new_session=True``: SIGINT to its group, so rclpy shuts
    down cleanly, then SIGKILL after ``grace_s``. Returns its exit code (None for no process)."""
    if process is None:
        return None
    if process.poll() is None:
        os.killpg(process.pid, signal.SIGINT)
        try:
            process.wait(grace_s)
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait(5)
    return process.returncode
