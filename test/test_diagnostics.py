"""GroundingStats: counters -> diagnostic level, message and key-values, without ROS (a fake clock)."""
import threading

import pytest

from lidar_grounding_ros import diagnostics
from lidar_grounding_ros.core import DropCounter
from lidar_grounding_ros.diagnostics import ERROR, NOT_AVAILABLE, OK, WARN, GroundingStats


class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def make(front_camera_filter=False):
    drops, clock = DropCounter(), Clock()
    stats = GroundingStats(drops, backend="torch", model_path="runs/mssg/model",
                           front_camera_filter=front_camera_filter, clock=clock)
    return stats, drops, clock


def test_idle_is_ok_and_reports_every_key():
    stats, drops, clock = make()
    clock.t += 1.0
    report = stats.report(command=None)
    assert (report.level, report.message) == (OK, "idle: no command")
    for key, value in (("backend", "torch"), ("model path", "runs/mssg/model"), ("active command", ""),
                       ("period s", "1.00"), ("clouds received", "0"), ("clouds grounded", "0"),
                       ("clouds dropped", "0"), ("latency p50 ms", NOT_AVAILABLE), ("latency p95 ms", NOT_AVAILABLE),
                       ("last score", NOT_AVAILABLE)):
        assert report.value(key) == value, key
    # clouds without a command: dropped as no_command, still OK (idle by design)
    for _ in range(3):
        stats.cloud_received()
        drops.add("no_command")
    report = stats.report(command=None)
    assert report.level == OK and report.value("clouds received") == "3"
    assert report.value("dropped no_command") == "3" and report.value("clouds dropped") == "3"
    assert stats.report(command="the car").message == "waiting for clouds"


def test_grounding_ok_with_latency_percentiles_per_period():
    stats, drops, clock = make()
    for i in range(20):
        stats.cloud_received()
        stats.cloud_grounded(latency_ms=10.0 + i, processing_ms=5.0 + i, score=0.5 + i / 100)
    clock.t += 1.0
    report = stats.report(command="park behind the white truck")
    assert (report.level, report.message) == (OK, "grounding 20 of 20 clouds")
    assert report.value("active command") == "park behind the white truck"
    assert report.value("latency p50 ms") == "19.50" and report.value("latency p95 ms") == "28.05"
    assert report.value("processing time p50 ms") == "14.50"
    assert report.value("last score") == "0.6900" and report.value("boxes withdrawn") == "0"
    # the next period starts empty; totals and the last score carry over
    stats.cloud_received()
    report = stats.report(command="park behind the white truck")
    assert report.value("clouds grounded") == "0" and report.value("latency p50 ms") == NOT_AVAILABLE
    assert report.value("clouds received total") == "21" and report.value("clouds grounded total") == "20"
    assert report.value("last score") == "0.6900"
    stats.cloud_grounded(10.0, 5.0, 0.1, withdrawn=True)  # below min_score: a DELETE, still OK
    report = stats.report(command="park behind the white truck")
    assert report.level == OK and report.value("boxes withdrawn") == "1" and report.value("last score") == "0.1000"


@pytest.mark.parametrize("reason", ["stale", "no_camera_info", "bad_cloud", "empty_cloud", "no_extrinsic"])
def test_drops_other_than_no_command_warn_for_one_period(reason):
    stats, drops, _ = make()
    stats.cloud_received()
    drops.add(reason)
    drops.add("no_command")
    report = stats.report(command="the car")
    assert report.level == WARN and report.message == f"dropped {reason} 1", report.message
    assert report.value(f"dropped {reason}") == "1" and report.value("clouds dropped") == "2"
    report = stats.report(command="the car")  # nothing new: back to OK, the totals stay
    assert report.level == OK
    assert report.value(f"dropped {reason}") == "0" and report.value(f"dropped {reason} total") == "1"


def test_front_camera_filter_without_camera_info_warns_while_clouds_arrive():
    stats, drops, _ = make(front_camera_filter=True)
    assert stats.report(command=None).level == OK  # no clouds at all: idle
    stats.cloud_received()
    drops.add("no_command")  # no command yet: still a warning, the first command could not be grounded
    report = stats.report(command=None, camera_info=False, lidar_to_camera=True)
    assert report.level == WARN
    assert report.message == "no camera_info for the front-camera filter: clouds cannot be grounded"
    assert report.value("camera_info") == "missing" and report.value("front-camera filter") == "on"
    stats.cloud_received()
    drops.add("no_camera_info")
    report = stats.report(command="the car", camera_info=False, lidar_to_camera=False)
    assert report.level == WARN and report.message.startswith(
        "no camera_info and no lidar_to_camera for the front-camera filter")
    assert "dropped no_camera_info 1" in report.message
    stats.cloud_received()
    stats.cloud_grounded(30.0, 20.0, 0.7)
    report = stats.report(command="the car", camera_info=True, lidar_to_camera=True)
    assert report.level == OK and report.value("camera_info") == "received"
    # without the filter, camera_info does not matter
    plain, _, _ = make(front_camera_filter=False)
    plain.cloud_received()
    assert plain.report(command="the car", camera_info=False).level == OK


def test_model_errors_are_errors():
    stats, drops, _ = make()
    stats.cloud_received()
    drops.add("model_error")
    drops.add("stale")
    report = stats.report(command="the car")
    assert report.level == ERROR and report.message == "model errors 1; dropped stale 1"
    assert report.value("model errors") == "1"
    stats.cloud_received()
    stats.cloud_grounded(30.0, 20.0, float("nan"), model_error=True)  # a non-finite box
    assert stats.report(command="the car").level == ERROR
    assert stats.report(command="the car").level == OK


def test_counters_are_thread_safe():
    stats, drops, _ = make()

    def feed():
        for _ in range(2000):
            stats.cloud_received()
            drops.add("stale")
            stats.cloud_grounded(1.0, 1.0, 0.5)

    threads = [threading.Thread(target=feed) for _ in range(4)]
    reports = []
    for t in threads:
        t.start()
    while any(t.is_alive() for t in threads):
        reports.append(stats.report(command="x"))
    for t in threads:
        t.join()
    reports.append(stats.report(command="x"))
    assert sum(int(r.value("clouds received")) for r in reports) == 8000
    assert sum(int(r.value("dropped stale")) for r in reports) == 8000
    assert reports[-1].value("clouds grounded total") == "8000"


def test_diagnostic_array_message():
    pytest.importorskip("diagnostic_msgs", reason="diagnostic_msgs (ROS 2 Jazzy wheels) is not installed")
    from diagnostic_msgs.msg import DiagnosticStatus

    stats, drops, _ = make()
    stats.cloud_received()
    drops.add("stale")
    msg = diagnostics.diagnostic_array(stats.report(command="the car"), name="grounder: grounding",
                                       hardware_id="grounder")
    [status] = msg.status
    assert status.level == DiagnosticStatus.WARN and status.name == "grounder: grounding"
    assert status.hardware_id == "grounder" and status.message == "dropped stale 1"
    assert {kv.key: kv.value for kv in status.values}["backend"] == "torch"
