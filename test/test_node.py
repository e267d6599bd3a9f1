"""The grounder node end to end: a real node process, real DDS on loopback, a tiny real checkpoint.

The test process plays the sensors (clouds, camera) and the passenger (command) with rclpy and
listens to the markers. Waits are bounded; the node process is always killed; its log is printed
on failure.
"""
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from lidar_grounding_ros.dds import ensure_ros_env, ros_env, stop_process_group

# The publishing side needs the large-data Fast DDS profile before any participant of this process
# exists (profiles load once per process), so set it at import, i.e. at collection time.
ensure_ros_env()

rclpy = pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy wheels) is not installed")

from lidar_grounding_ros import messages  # noqa: E402
from lidar_grounding_ros.qos import COMMAND_QOS, MARKER_QOS, SENSOR_QOS  # noqa: E402
from lidar_grounding_ros.pointcloud2 import array_to_cloud  # noqa: E402
from test_node_core import SWEEP, TINY_CONFIG, direct_prediction  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
NODE_START_TIMEOUT_S = 90.0
R = messages.rclpy_types()


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    import torch

    from models.checkpoint import load_model
    from training.checkpoint import build_model, save_model

    torch.set_num_threads(2)
    torch.manual_seed(1)
    path = save_model(build_model(TINY_CONFIG), TINY_CONFIG, tmp_path_factory.mktemp("node") / "model")
    return path, load_model(path)


class Harness:
    """The test's own ROS participant: publishers for the node's inputs, a recorder for its outputs."""

    def __init__(self, prefix: str):
        from rclpy.executors import SingleThreadedExecutor

        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node("grounder_tester", context=self.context)
        self.points = self.node.create_publisher(R.PointCloud2, f"{prefix}/points", SENSOR_QOS)
        self.command = self.node.create_publisher(R.String, f"{prefix}/command", COMMAND_QOS)
        self.markers, self.arrays = [], []
        self._lock = threading.Lock()
        self.node.create_subscription(R.Marker, "grounding/marker", self._on_marker, MARKER_QOS)
        self.node.create_subscription(R.MarkerArray, "grounding/markers", self._on_array, MARKER_QOS)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._spin = threading.Thread(target=self._spin_loop, daemon=True)
        self._running = True
        self._spin.start()

    def _spin_loop(self):
        while self._running and self.context.ok():
            self.executor.spin_once(timeout_sec=0.05)

    def _on_marker(self, msg):
        with self._lock:
            self.markers.append((time.monotonic(), msg))

    def _on_array(self, msg):
        with self._lock:
            self.arrays.append(msg)

    def wait_for(self, predicate, timeout: float, what: str, node_log=None):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                if predicate():
                    return
            time.sleep(0.02)
        raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}" +
                             (f"\n--- node log ---\n{node_log()}" if node_log else ""))

    def close(self):
        self._running = False
        self._spin.join(2)
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)


@pytest.fixture()
def tester():
    t = Harness("/sensors")
    yield t
    t.close()


def start_node(checkpoint_dir, env, log_path, *extra):
    command = [sys.executable, "-m", "lidar_grounding_ros.node", "--ros-args",
               "-p", f"model_path:={checkpoint_dir}", "-p", "num_threads:=1", "-p", "drop_report_period:=1.0",
               "-r", "points:=/sensors/points", "-r", "command:=/sensors/command", *extra]
    log = open(log_path, "w")
    return subprocess.Popen(command, cwd=REPO, env=ros_env(env), stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)


def cloud_msg(points, stamp_ns, fields=("x", "y", "z", "intensity", "ring")):
    return array_to_cloud(points, messages.make_header(R, stamp_ns, "LIDAR_TOP"), fields)


def test_node_end_to_end(checkpoint, tester, ros_env, nuscenes_samples_dir, tmp_path):
    checkpoint_dir, model = checkpoint
    points = np.fromfile(nuscenes_samples_dir / SWEEP, dtype=np.float32).reshape(-1, 5)
    command = "park behind the white truck on the right"
    # The command is published before the node exists: transient-local delivers it late.
    tester.command.publish(R.String(data=command))
    log_path = tmp_path / "node.log"
    node = start_node(checkpoint_dir, ros_env, log_path)
    node_log = lambda: log_path.read_text()  # noqa: E731
    try:
        deadline = time.monotonic() + NODE_START_TIMEOUT_S
        while tester.points.get_subscription_count() == 0 or tester.node.count_publishers("grounding/marker") == 0:
            assert node.poll() is None, f"the node exited with {node.returncode}\n{node_log()}"
            assert time.monotonic() < deadline, f"the node did not come up\n{node_log()}"
            time.sleep(0.1)
        tester.wait_for(lambda: "command: 'park behind" in node_log(), 20, "the late command", node_log)

        # 1. A real sweep: one marker, the cloud's header, the offline box.
        stamp = 1_532_402_927_647_951_000
        tester.points.publish(cloud_msg(points, stamp))
        tester.wait_for(lambda: len(tester.markers) >= 1 and len(tester.arrays) >= 1, 30, "the first marker",
                        node_log)
        marker = tester.markers[0][1]
        assert (marker.header.frame_id, messages.stamp_to_ns(marker.header.stamp)) == ("LIDAR_TOP", stamp)
        assert (marker.ns, marker.id, marker.type, marker.action) == ("grounding", 0, R.Marker.CUBE, R.Marker.ADD)
        box, score = direct_prediction(model, points, command)
        np.testing.assert_allclose(messages.marker_to_box(marker), box, atol=1e-4)
        payload = messages.marker_payload(marker)
        assert payload["command"] == command and payload["score"] == pytest.approx(score, rel=1e-4)
        assert 0 < marker.color.a < 1
        cube, label = tester.arrays[0].markers
        assert label.type == R.Marker.TEXT_VIEW_FACING and command in label.text
        np.testing.assert_allclose(messages.marker_to_box(cube), box, atol=1e-4)

        # 2. Bad input: a cloud without z, a short buffer, NaN-only; the node logs, drops, keeps serving.
        # (One at a time: clouds arriving together would replace each other in the latest-only slot.)
        bad = cloud_msg(points[:100], stamp + 2)
        bad.data = bytes(bad.data)[:-7]
        for msg, line in ((cloud_msg(points[:, [0, 1, 3]], stamp + 1, fields=("x", "y", "intensity")),
                           "lacks field(s) ['z']"),
                          (bad, "data has 1993 bytes, expected row_step x height"),
                          (cloud_msg(np.full((5, 5), np.nan, np.float32), stamp + 3), "all 5 points are NaN/Inf")):
            tester.points.publish(msg)
            tester.wait_for(lambda: line in node_log(), 20, f"the log line {line!r}", node_log)
        time.sleep(0.5)
        tester.points.publish(cloud_msg(points, stamp + 4))
        tester.wait_for(lambda: any(messages.stamp_to_ns(m.header.stamp) == stamp + 4 for _, m in tester.markers),
                        30, "a marker after bad clouds", node_log)
        assert {messages.stamp_to_ns(m.header.stamp) for _, m in tester.markers} == {stamp, stamp + 4}

        # 3. A burst faster than the model: stale clouds are dropped, the newest is grounded, no backlog.
        before = len(tester.markers)
        burst = [stamp + 100 + i for i in range(15)]
        clouds = [cloud_msg(points, s) for s in burst]
        for msg in clouds:  # back to back: ~1 ms apart, the model takes ~20 ms
            tester.points.publish(msg)
        sent = time.monotonic()
        tester.wait_for(lambda: any(messages.stamp_to_ns(m.header.stamp) == burst[-1] for _, m in tester.markers),
                        30, "the newest burst cloud's marker", node_log)
        grounded = [messages.stamp_to_ns(m.header.stamp) for _, m in tester.markers[before:]]
        assert grounded == sorted(grounded) and len(grounded) < len(burst) / 2, grounded
        print(f"burst: {len(grounded)} of {len(burst)} clouds grounded")
        last_at = next(t for t, m in tester.markers if messages.stamp_to_ns(m.header.stamp) == burst[-1])
        assert last_at - sent < 10.0
        tester.wait_for(lambda: "stale" in node_log(), 10, "the periodic drop report", node_log)

        # 4. An empty command withdraws the box (DELETE) and stops grounding.
        tester.command.publish(R.String(data=""))
        tester.wait_for(lambda: tester.markers[-1][1].action == R.Marker.DELETE, 20, "the DELETE marker", node_log)
        count = len(tester.markers)
        tester.points.publish(cloud_msg(points, stamp + 1000))
        time.sleep(1.5)
        assert len(tester.markers) == count
        assert node.poll() is None, node_log()
        text = node_log()
        for line in ("grounding stopped", "bad_cloud 2", "empty_cloud 1"):
            assert line in text, f"{line!r} missing from the node log\n{text}"
    finally:
        code = stop_process_group(node)
    assert code == 0, f"the node exited with {code} on SIGINT\n{node_log()}"


def test_node_exits_nonzero_on_a_bad_checkpoint_or_parameter(ros_env, tmp_path, checkpoint):
    import shutil

    corrupt = tmp_path / "corrupt"
    shutil.copytree(checkpoint[0], corrupt)
    (corrupt / "config.json").write_text("{not json")
    cases = [(["-p", f"model_path:={tmp_path / 'missing'}"], "cannot load the checkpoint", "does not exist"),
             (["-p", f"model_path:={corrupt}"], "cannot load the checkpoint", "not valid JSON"),
             (["-p", f"model_path:={checkpoint[0]}", "-p", "lidar_to_camera:=[1.0, 2.0]"], "lidar_to_camera",
              "16 floats"),
             (["-p", f"model_path:={checkpoint[0]}", "-p", "min_score:=1"], "min_score", "expecting type 'DOUBLE'")]
    for args, what, expected in cases:
        done = subprocess.run([sys.executable, "-m", "lidar_grounding_ros.node", "--ros-args", *args], cwd=REPO,
                              env=ros_env, capture_output=True, text=True, timeout=120)
        assert done.returncode == 2, done.stdout + done.stderr
        assert what in done.stderr and expected in done.stderr, done.stderr


def test_every_parameter_says_its_kind():
    """One table (node.PARAMETERS) makes the declarations and the docstring; run-time parameters are applied
    through GrounderCore.update_params, so each must be a GrounderParams field (validated there)."""
    from dataclasses import fields

    from lidar_grounding_ros import node
    from lidar_grounding_ros.core import GrounderParams

    assert {"model_path", "device", "fields", "num_threads", "backend"} == {n for n, s in node.PARAMETERS.items()
                                                                       if s.read_only}
    runtime = {n for n, s in node.PARAMETERS.items() if not s.read_only}
    assert runtime == {"min_score", "image_sync_tolerance", "max_points", "drop_report_period", "lidar_to_camera",
                       "track", "track_radius_m", "track_weight", "reacquire_score", "lidar_to_base",
                       "odom_sync_tolerance"}
    assert runtime <= {f.name for f in fields(GrounderParams)}
    for name, spec in node.PARAMETERS.items():
        kind = "read-only" if spec.read_only else "run-time"
        assert isinstance(spec.read_only, bool) and spec.description and f"``{name}`` ({kind}," in node.__doc__


class ParameterClient:
    """The node's parameter services, through rclpy's AsyncParameterClient on the tester's participant."""

    def __init__(self, tester: Harness, node_name: str = "grounder"):
        from rclpy.parameter_client import AsyncParameterClient

        self.client = AsyncParameterClient(tester.node, node_name)
        assert self.client.wait_for_services(timeout_sec=30.0), "the node's parameter services did not appear"

    @staticmethod
    def _wait(future, what: str, timeout: float = 20.0):
        deadline = time.monotonic() + timeout
        while not future.done():
            assert time.monotonic() < deadline, f"timed out waiting for {what}"
            time.sleep(0.02)
        return future.result()

    def set(self, **values) -> list:
        """One SetParametersResult per value (rclpy's set_parameters: each set on its own)."""
        from rclpy.parameter import Parameter

        future = self.client.set_parameters([Parameter(name, value=value) for name, value in values.items()])
        return list(self._wait(future, f"set {sorted(values)}").results)

    def get(self, *names) -> dict:
        from rclpy.parameter import parameter_value_to_python

        response = self._wait(self.client.get_parameters(list(names)), f"get {names}")
        return {name: parameter_value_to_python(v) for name, v in zip(names, response.values)}


def test_runtime_parameters_apply_validate_and_refuse_read_only(checkpoint, tester, ros_env, nuscenes_samples_dir,
                                                                 tmp_path):
    points = np.fromfile(nuscenes_samples_dir / SWEEP, dtype=np.float32).reshape(-1, 5)
    tester.command.publish(R.String(data="the white truck"))
    log_path = tmp_path / "node.log"
    node = start_node(checkpoint[0], ros_env, log_path)
    node_log = lambda: log_path.read_text()  # noqa: E731

    def marker_of(stamp):
        tester.wait_for(lambda: any(messages.stamp_to_ns(m.header.stamp) == stamp for _, m in tester.markers), 30,
                        f"the marker of cloud {stamp}", node_log)
        return next(m for _, m in tester.markers if messages.stamp_to_ns(m.header.stamp) == stamp)

    try:
        deadline = time.monotonic() + NODE_START_TIMEOUT_S
        while tester.points.get_subscription_count() == 0 or tester.node.count_publishers("grounding/marker") == 0:
            assert node.poll() is None, f"the node exited with {node.returncode}\n{node_log()}"
            assert time.monotonic() < deadline, f"the node did not come up\n{node_log()}"
            time.sleep(0.1)
        tester.wait_for(lambda: "command: 'the white truck'" in node_log(), 20, "the late command", node_log)
        params = ParameterClient(tester)
        stamp = 1_532_402_927_647_951_000
        tester.points.publish(cloud_msg(points, stamp))
        assert marker_of(stamp).action == R.Marker.ADD

        # 1. A run-time min_score above any score: the next cloud's marker is a DELETE.
        [result] = params.set(min_score=2.0)
        assert result.successful, result.reason
        assert params.get("min_score") == {"min_score": 2.0}
        tester.points.publish(cloud_msg(points, stamp + 1))
        assert marker_of(stamp + 1).action == R.Marker.DELETE

        # 2. Bad values are refused with the reason (the start-up rules); the old values stay.
        for name, value, reason in (("min_score", "high", "Wrong parameter type"),
                                    ("max_points", 0, "max_points must be >= 1"),
                                    ("lidar_to_camera", [1.0] * 5, "16 floats"),
                                    ("drop_report_period", 0.0, "drop_report_period must be > 0"),
                                    ("track_radius_m", -1.0, "track_radius_m must be > 0"),
                                    ("lidar_to_base", [1.0] * 5, "16 floats")):
            [result] = params.set(**{name: value})
            assert not result.successful and reason in result.reason, (name, result.reason)
        assert params.get("min_score", "max_points", "drop_report_period") == {
            "min_score": 2.0, "max_points": 300_000, "drop_report_period": 1.0}

        # 3. Read-only parameters: refused, the reason says so and that a restart is needed.
        for name, value in (("model_path", "/elsewhere"), ("device", "cuda"), ("fields", ["x", "y", "z"]),
                            ("num_threads", 2)):
            [result] = params.set(**{name: value})
            assert not result.successful and "read-only" in result.reason and "restart" in result.reason, result
        assert params.get("model_path") == {"model_path": str(checkpoint[0])}

        # 4. Several at once (each applied on its own), incl. the extrinsic and the drop-report timer.
        identity = np.eye(4).ravel().tolist()
        results = params.set(min_score=0.0, max_points=1000, lidar_to_camera=identity, drop_report_period=0.5)
        assert all(r.successful for r in results), [r.reason for r in results]
        tester.points.publish(cloud_msg(points, stamp + 2))
        assert marker_of(stamp + 2).action == R.Marker.ADD
        tester.wait_for(lambda: "more than max_points=1000: subsampled evenly" in node_log(), 10,
                        "the max_points warning", node_log)
        assert list(params.get("lidar_to_camera")["lidar_to_camera"]) == identity
        # 5. Tracking settings (issue 16) at run time: applied, and the next cloud is grounded afresh with track off
        results = params.set(track_weight=1.5, lidar_to_base=identity, track=False)
        assert all(r.successful for r in results), [r.reason for r in results]
        assert params.get("track", "track_weight") == {"track": False, "track_weight": 1.5}
        tester.points.publish(cloud_msg(points, stamp + 3))
        assert "track_ms" not in messages.marker_payload(marker_of(stamp + 3))
        text = node_log()
        for line in ("parameters set: min_score 2.0", "parameter set refused: max_points must be >= 1",
                     "parameters set: drop_report_period 0.5"):
            assert line in text, f"{line!r} missing from the node log\n{text}"
        assert node.poll() is None, text
    finally:
        code = stop_process_group(node)
    assert code == 0, f"the node exited with {code} on SIGINT\n{node_log()}"
