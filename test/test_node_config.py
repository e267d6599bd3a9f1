"""The node started with the shipped parameters file (some values changed), observed from a separate rclpy
process: the values take effect, and /diagnostics says WARN while clouds arrive without camera_info for a
front-camera-filter checkpoint, OK once it grounds; grounding/processing_time_ms comes per grounded cloud."""
import copy
import json
import re
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from lidar_grounding_ros import dds
from lidar_grounding_ros.dds import ensure_ros_env, stop_process_group

ensure_ros_env()  # before any participant of this process exists (see test_node.py)

rclpy = pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy wheels) is not installed")

from lidar_grounding_ros import config_files, diagnostics, messages  # noqa: E402
from lidar_grounding_ros.qos import COMMAND_QOS, DIAGNOSTICS_QOS, SENSOR_QOS  # noqa: E402
from test_node import NODE_START_TIMEOUT_S, REPO, Harness, ParameterClient, cloud_msg  # noqa: E402
from test_node_core import INFO, SWEEP, TINY_CONFIG  # noqa: E402

R = messages.rclpy_types()


@pytest.fixture(scope="module")
def filter_checkpoint(tmp_path_factory):
    """The tiny MSSG with data.front_camera_filter on: it needs camera_info and lidar_to_camera."""
    import torch

    from training.checkpoint import build_model, save_model

    torch.set_num_threads(2)
    torch.manual_seed(2)
    config = copy.deepcopy(TINY_CONFIG)
    config["data"]["front_camera_filter"] = True
    return save_model(build_model(config), config, tmp_path_factory.mktemp("node_config") / "model")


def changed_params_file(path, values: dict):
    """The shipped grounder.yaml with some lines changed (``name: value``, uncommenting commented-out ones);
    every other line, comments included, as shipped, so rcl parses the file users copy."""
    text = config_files.PARAMS_FILE.read_text()
    for name, value in values.items():
        text, count = re.subn(rf"^    (# )?{name}: .*$", f"    {name}: {json.dumps(value)}", text, flags=re.M)
        assert count == 1, f"{name} is not once in {config_files.PARAMS_FILE}"
    path.write_text(text)
    return path


class Observer(Harness):
    """The test's participant plus camera_info, /diagnostics and processing_time_ms."""

    def __init__(self):
        super().__init__("/sensors")
        from diagnostic_msgs.msg import DiagnosticArray
        from std_msgs.msg import Float64

        self.camera_info = self.node.create_publisher(R.CameraInfo, "/sensors/camera_info", SENSOR_QOS)
        self.statuses, self.processing_ms = [], []
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, DIAGNOSTICS_QOS)
        self.node.create_subscription(Float64, "grounding/processing_time_ms",
                                      lambda msg: self._append(self.processing_ms, msg.data), DIAGNOSTICS_QOS)

    def _append(self, items, item):
        with self._lock:
            items.append(item)

    def _on_diagnostics(self, msg):
        for status in msg.status:
            if status.hardware_id == "grounder":
                values = {kv.key: kv.value for kv in status.values}
                self._append(self.statuses, (ord(status.level), status.name, status.message, values))

    def status_where(self, predicate):
        return next((s for s in reversed(self.statuses) if predicate(*s)), None)


@pytest.fixture()
def observer():
    o = Observer()
    yield o
    o.close()


def test_params_file_and_diagnostics(filter_checkpoint, observer, ros_env, nuscenes_samples_dir, tmp_path):
    points = np.fromfile(nuscenes_samples_dir / SWEEP, dtype=np.float32).reshape(-1, 5)
    camera = json.loads((nuscenes_samples_dir / INFO).read_text())["data_list"][0]["images"]["CAM_FRONT"]
    lidar_to_camera = np.asarray(camera["lidar2cam"], dtype=np.float64).ravel().tolist()
    intrinsic = np.asarray(camera["cam2img"], dtype=np.float64)[:3, :3]
    # 3,067 of the sweep's points lie in the front camera's view: max_points 2000 subsamples them
    changes = {"model_path": str(filter_checkpoint), "min_score": 2.0, "max_points": 2000, "num_threads": 1,
               "drop_report_period": 0.5, "image_sync_tolerance": 0.2, "lidar_to_camera": lidar_to_camera}
    params_file = changed_params_file(tmp_path / "grounder.yaml", changes)
    log_path = tmp_path / "node.log"
    command = [sys.executable, "-m", "lidar_grounding_ros.node", "--ros-args", "--params-file", str(params_file),
               "-r", "points:=/sensors/points", "-r", "command:=/sensors/command",
               "-r", "camera_info:=/sensors/camera_info"]
    with open(log_path, "w") as log:
        node = subprocess.Popen(command, cwd=REPO, env=dds.ros_env(ros_env), stdout=log, stderr=subprocess.STDOUT,
                                start_new_session=True)
    node_log = lambda: log_path.read_text()  # noqa: E731
    o = observer
    stamp = 1_532_402_927_647_951_000
    try:
        deadline = time.monotonic() + NODE_START_TIMEOUT_S
        while o.points.get_subscription_count() == 0 or o.node.count_publishers("/diagnostics") == 0:
            assert node.poll() is None, f"the node exited with {node.returncode}\n{node_log()}"
            assert time.monotonic() < deadline, f"the node did not come up\n{node_log()}"
            time.sleep(0.1)

        # 1. The file's values took effect (read back through the node's parameter services).
        got = ParameterClient(o).get(*changes, "fields", "device")
        assert list(got.pop("lidar_to_camera")) == lidar_to_camera
        assert got == {**{k: v for k, v in changes.items() if k != "lidar_to_camera"},
                       "fields": ["x", "y", "z", "intensity", "ring"], "device": "cpu"}

        # 2. Idle (no command, no clouds): OK, with the node's constants.
        o.wait_for(lambda: o.status_where(lambda level, *_: level == diagnostics.OK), 20, "an OK status", node_log)
        level, name, message, values = o.statuses[-1]
        assert (name, message) == ("grounder: grounding", "idle: no command")
        assert values["backend"] == "torch" and values["model path"] == str(filter_checkpoint)
        assert values["front-camera filter"] == "on" and values["lidar_to_camera"] == "set"
        assert values["camera_info"] == "missing" and values["active command"] == ""

        # 3. A command, clouds, no camera_info: every cloud is dropped (no_camera_info), the status is WARN.
        o.command.publish(R.String(data="the white truck"))
        o.wait_for(lambda: "command: 'the white truck'" in node_log(), 20, "the command", node_log)
        warned = lambda: o.status_where(  # noqa: E731
            lambda level, _, message, values: level == diagnostics.WARN and "no camera_info" in message
            and int(values.get("dropped no_camera_info", 0)) > 0)  # a period may close between receipt and drop
        deadline = time.monotonic() + 30
        while not warned():
            assert time.monotonic() < deadline, f"no WARN status for clouds without camera_info: " \
                                                f"{o.statuses[-3:]}\n{node_log()}"
            stamp += 1
            o.points.publish(cloud_msg(points, stamp))
            time.sleep(0.4)
        _, _, message, values = warned()
        assert message.startswith("no camera_info for the front-camera filter") and values["camera_info"] == "missing"
        assert values["active command"] == "the white truck" and values["clouds grounded"] == "0"
        assert not o.markers
        print(f"without camera_info: WARN {message!r}")

        # 4. camera_info arrives: clouds are grounded (the file's lidar_to_camera and max_points in use) and the
        # status goes back to OK, with latency and score; one processing_time_ms per grounded cloud.
        header = messages.make_header(R, stamp, "CAM_FRONT")
        deadline = time.monotonic() + 60
        while not (o.status_where(lambda level, _, message, values: level == diagnostics.OK
                                  and values["camera_info"] == "received" and int(values["clouds grounded"]) > 0)):
            assert time.monotonic() < deadline, f"no OK status after camera_info: {o.statuses[-3:]}\n{node_log()}"
            o.camera_info.publish(messages.camera_info_msg(R, header, intrinsic, 1600, 900))
            time.sleep(0.1)
            stamp += 1
            o.points.publish(cloud_msg(points, stamp))
            before = time.monotonic()
            while time.monotonic() - before < 5 and not any(
                    messages.stamp_to_ns(m.header.stamp) == stamp for _, m in o.markers):
                time.sleep(0.05)  # one cloud at a time: none is dropped as stale
            time.sleep(0.3)
        ok = o.status_where(lambda level, _, message, values: level == diagnostics.OK
                            and int(values["clouds grounded"]) > 0)
        _, _, message, values = ok
        assert re.fullmatch(r"grounding \d+ of \d+ clouds", message), message
        print(f"with camera_info: OK {message!r}, " + ", ".join(f"{k} {v}" for k, v in values.items()))
        assert float(values["latency p50 ms"]) >= float(values["processing time p50 ms"]) > 0
        assert 0 <= float(values["last score"]) <= 1
        # min_score 2.0 from the file, above any score: every marker is a DELETE (the box withdrawn), counted so
        assert o.markers and all(m.action == R.Marker.DELETE for _, m in o.markers)
        assert values["boxes withdrawn"] == values["clouds grounded"]
        assert int(values["dropped no_camera_info total"]) > 0 and values["dropped no_camera_info"] == "0"
        o.wait_for(lambda: len(o.processing_ms) >= len(o.markers) > 0, 10, "processing_time_ms", node_log)
        assert all(0 < ms < 30_000 for ms in o.processing_ms)
        text = node_log()
        assert "more than max_points=2000: subsampled evenly" in text, text
        assert "no_extrinsic" not in text, text
        assert node.poll() is None, text
    finally:
        code = stop_process_group(node)
    assert code == 0, f"the node exited with {code} on SIGINT\n{node_log()}"
