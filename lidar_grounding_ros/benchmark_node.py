"""End-to-end benchmark of the grounder node on the real nuScenes sweep (a script, not a test).

    python -m lidar_grounding_ros.benchmark_node --model RUN/model [--duration 10] [--rates 10 20] [--json OUT]
    python -m lidar_grounding_ros.benchmark_node --config mssg_talk2car.yaml   # random weights

A real node process grounds the 34,688-point LIDAR_TOP sweep of ../shared/data/nuscenes_samples
(with that sample's CAM_FRONT calibration, so the front-camera filter runs when the checkpoint uses
it), published at each rate for ``duration`` seconds over loopback DDS with the large-data profile.
Per rate it reports:

- latency: cloud published -> its marker received (ms, p50/p95), and the same for the first and the
  second half of the run (a growing queue would show as a growing latency);
- overhead: latency minus the node's model time and minus the time the cloud waited in the
  latest-only slot for the model to finish the previous one (``model_ms`` and ``wait_ms``, which the
  node writes into each marker): DDS both ways, conversion and front-camera filter (``prep``, also
  shown alone), tracking (``track_ms``: the prior and its decodes; the node tracks by default, here with
  a stationary ``/odom`` pose per cloud and the sample's LIDAR_TOP -> ego as ``lidar_to_base``), marker
  building. Goal: <= 5 ms;
- delivery: clouds that reached the node (grounded + dropped as stale, from the node's drop
  report) over clouds published; grounded = clouds that got a marker;
- the node's RSS at start and end, and its peak.

``run(model_dir, duration_s, rates)`` returns the rows for ``python -m lidar_grounding_ros.benchmark --node``.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from lidar_grounding_ros import messages
from lidar_grounding_ros.dds import ensure_ros_env, ros_env, stop_process_group
from lidar_grounding_ros.pointcloud2 import array_to_cloud

REPO = Path(__file__).resolve().parents[1]
SAMPLES = Path(os.environ.get("LIDAR_GROUNDING_SAMPLES", REPO.parent / "shared" / "data" / "nuscenes_samples"))
SWEEP = "n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin"
INFO = "demo_n015-2018-07-24-11-22-45+0800_info.json"
COMMAND = "park behind the white truck on the right"
START_TIMEOUT_S = 120.0


def load_frame(samples: Path = SAMPLES) -> dict:
    if not (samples / SWEEP).is_file():
        raise FileNotFoundError(f"benchmark sweep {samples / SWEEP} not found (set LIDAR_GROUNDING_SAMPLES)")
    points = np.fromfile(samples / SWEEP, dtype=np.float32).reshape(-1, 5)
    cam = json.loads((samples / INFO).read_text())["data_list"][0]["images"]["CAM_FRONT"]
    lidar2ego = json.loads((samples / INFO).read_text())["data_list"][0]["lidar_points"]["lidar2ego"]
    return {"points": points, "lidar2cam": np.asarray(cam["lidar2cam"], dtype=np.float64),
            "lidar2ego": np.asarray(lidar2ego, dtype=np.float64),
            "intrinsic": np.asarray(cam["cam2img"], dtype=np.float64)[:3, :3], "width": 1600, "height": 900}


def _rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def _stale_total(log_text: str) -> int:
    found = re.findall(r"totals: [^)]*?stale (\d+)", log_text)
    return int(found[-1]) if found else 0


class _Harness:
    """Sensors + listener in this process; markers matched to clouds by their stamp."""

    def __init__(self):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        from lidar_grounding_ros.qos import COMMAND_QOS, MARKER_QOS, SENSOR_QOS

        self.rclpy = rclpy
        self.context = rclpy.Context()
        # no arguments: rcl would read this CLI's --param NAME:=VALUE (the node's parameters) as remap rules
        rclpy.init(args=[], context=self.context)
        self.node = rclpy.create_node("grounder_benchmark", context=self.context)
        R = self.types = messages.rclpy_types()
        self.points = self.node.create_publisher(R.PointCloud2, "/bench/points", SENSOR_QOS)
        self.camera_info = self.node.create_publisher(R.CameraInfo, "/bench/camera_info", SENSOR_QOS)
        self.command = self.node.create_publisher(R.String, "/bench/command", COMMAND_QOS)
        self.odom = self.node.create_publisher(R.Odometry, "/bench/odom", MARKER_QOS)  # as a driver: reliable
        self.received = {}
        self._lock = threading.Lock()
        self.node.create_subscription(R.Marker, "/grounding/marker", self._on_marker, MARKER_QOS)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._running = True
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self):
        while self._running and self.context.ok():
            self.executor.spin_once(timeout_sec=0.02)

    def _on_marker(self, msg):
        now = time.perf_counter()
        if msg.action == msg.ADD:
            with self._lock:
                self.received[messages.stamp_to_ns(msg.header.stamp)] = (now, messages.marker_payload(msg))

    def close(self):
        self._running = False
        self._thread.join(2)
        self.executor.shutdown()
        self.node.destroy_node()
        self.rclpy.shutdown(context=self.context)


def _start_node(model_dir: Path, frame: dict, log_path: Path, threads: int, params=()):
    command = [sys.executable, "-m", "lidar_grounding_ros.node", "--ros-args", "-p", f"model_path:={model_dir}",
               "-p", f"num_threads:={threads}", "-p", "drop_report_period:=0.5",
               "-p", "lidar_to_camera:=" + json.dumps(frame["lidar2cam"].ravel().tolist()),
               "-p", "lidar_to_base:=" + json.dumps(frame["lidar2ego"].ravel().tolist()),
               "-r", "points:=/bench/points", "-r", "command:=/bench/command", "-r", "camera_info:=/bench/camera_info",
               "-r", "odom:=/bench/odom"]
    for item in params:  # e.g. track:=false
        command += ["-p", item]
    log = open(log_path, "w")
    return subprocess.Popen(command, cwd=REPO, env=ros_env(), stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)


def _percentile(values, q) -> float:
    return float(np.percentile(values, q)) if len(values) else float("nan")


def run(model_dir, duration_s: float = 5.0, rates=(10.0, 20.0), threads: int = 2, samples: Path = SAMPLES,
        params=()) -> list:
    """One row per rate (see the module docstring); the node runs once for all rates."""
    os.environ.setdefault("ROS_DOMAIN_ID", str(100 + os.getpid() % 100))
    ensure_ros_env()
    frame = load_frame(samples)
    harness = _Harness()
    log_path = Path(tempfile.mkstemp(prefix="grounder_benchmark_", suffix=".log")[1])
    node = _start_node(Path(model_dir), frame, log_path, threads, params)
    R = harness.types
    info = messages.camera_info_msg(R, messages.make_header(R, 0, "CAM_FRONT"), frame["intrinsic"], frame["width"],
                                    frame["height"])
    rows = []
    try:
        deadline = time.monotonic() + START_TIMEOUT_S
        while harness.points.get_subscription_count() == 0 or harness.node.count_publishers("/grounding/marker") == 0:
            if node.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"the node did not come up:\n{log_path.read_text()}")
            time.sleep(0.1)
        harness.command.publish(R.String(data=COMMAND))
        template = array_to_cloud(frame["points"], messages.make_header(R, 0, "LIDAR_TOP"))

        def odometry(stamp_ns):  # a car standing still (the grounder tracks the same box cloud after cloud)
            return messages.odometry_msg(R, messages.make_header(R, stamp_ns, "map"), "base_link", [0.0, 0.0, 0.0],
                                         [1.0, 0.0, 0.0, 0.0])
        stamp = 1_000_000_000
        for warmup in range(3):  # model warm-up, not timed
            harness.camera_info.publish(info)
            stamp += 1
            template.header.stamp = messages.ns_to_stamp(R, stamp)
            harness.points.publish(template)
            time.sleep(1.0)
        for rate in rates:
            stale_before = _stale_total(log_path.read_text())
            sent = {}
            rss = [_rss_mb(node.pid)]
            period, start = 1.0 / rate, time.perf_counter()
            count = int(round(duration_s * rate))
            for i in range(count):
                due = start + i * period
                while (delay := due - time.perf_counter()) > 0:
                    time.sleep(delay)
                stamp += 1
                template.header.stamp = messages.ns_to_stamp(R, stamp)
                harness.camera_info.publish(info)
                harness.odom.publish(odometry(stamp))  # the ego pose of this cloud: tracking with ego motion
                sent[stamp] = time.perf_counter()
                harness.points.publish(template)
                if i % max(int(rate / 2), 1) == 0:
                    rss.append(_rss_mb(node.pid))
            time.sleep(3.0)  # the last cloud's marker and the next drop report
            rss.append(_rss_mb(node.pid))
            with harness._lock:
                got = {s: harness.received[s] for s in sent if s in harness.received}
            order = sorted(got)
            latency = np.array([1e3 * (got[s][0] - sent[s]) for s in order])
            model_ms = np.array([got[s][1].get("model_ms", np.nan) for s in order])
            wait_ms = np.array([got[s][1].get("wait_ms", np.nan) for s in order])
            preprocess_ms = np.array([got[s][1].get("preprocess_ms", np.nan) for s in order])
            track_ms = np.array([got[s][1].get("track_ms", np.nan) for s in order])
            overhead = latency - model_ms - wait_ms
            half = len(order) // 2
            stale = _stale_total(log_path.read_text()) - stale_before
            rows.append({
                "rate_hz": rate, "duration_s": duration_s, "published": count, "grounded": len(order),
                "delivered": min(len(order) + stale, count), "delivery_rate": min(len(order) + stale, count) / count,
                "latency_ms_p50": _percentile(latency, 50), "latency_ms_p95": _percentile(latency, 95),
                "latency_ms_first_half_p50": _percentile(latency[:half], 50),
                "latency_ms_second_half_p50": _percentile(latency[half:], 50),
                "model_ms_p50": _percentile(model_ms, 50), "wait_ms_p50": _percentile(wait_ms, 50),
                "preprocess_ms_p50": _percentile(preprocess_ms, 50),
                "track_ms_p50": _percentile(track_ms[np.isfinite(track_ms)], 50),
                "tracked": int(np.isfinite(track_ms).sum()),
                "overhead_ms_p50": _percentile(overhead, 50),
                "overhead_ms_p95": _percentile(overhead, 95),
                "rss_mb_start": rss[0], "rss_mb_end": rss[-1], "rss_mb_peak": float(np.nanmax(rss)),
            })
    finally:
        stop_process_group(node)
        harness.close()
    return rows


def format_table(rows) -> str:
    columns = [("rate", 5, "{rate_hz:5.0f}"), ("pub", 5, "{published:5d}"), ("grounded", 8, "{grounded:8d}"),
               ("delivery", 8, "{delivery_pct:7.0f}%"), ("lat p50", 8, "{latency_ms_p50:8.1f}"),
               ("lat p95", 8, "{latency_ms_p95:8.1f}"),
               ("1st/2nd half", 13, "{latency_ms_first_half_p50:6.1f}/{latency_ms_second_half_p50:<6.1f}"),
               ("model", 7, "{model_ms_p50:7.1f}"), ("wait", 6, "{wait_ms_p50:6.1f}"),
               ("prep", 5, "{preprocess_ms_p50:5.1f}"), ("track", 5, "{track_ms_p50:5.2f}"),
               ("overhead p50/p95", 16, "{overhead_ms_p50:7.2f}/{overhead_ms_p95:<8.2f}"),
               ("RSS MB start/end/peak", 22, "{rss_mb_start:10.0f}/{rss_mb_end:.0f}/{rss_mb_peak:.0f}")]
    lines = [" ".join(f"{name:>{width}}" for name, width, _ in columns)]
    for r in rows:
        values = dict(r, delivery_pct=100 * r["delivery_rate"])
        lines.append(" ".join(fmt.format(**values) for _, _, fmt in columns))
    return "\n".join(lines)


def main(argv=None) -> int:
    """Exit codes: training.cli (0 done, 2 bad input, 1 failure while running)."""
    from training.cli import run_main

    return run_main(_main, argv)


def _main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m lidar_grounding_ros.benchmark_node", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--model", help="checkpoint directory (config.json + model.safetensors)")
    source.add_argument("--config", help="a training config: benchmark it with random weights")
    parser.add_argument("--duration", type=float, default=5.0, help="seconds per rate (default 5)")
    parser.add_argument("--rates", type=float, nargs="+", default=[10.0, 20.0], help="cloud rates in Hz")
    parser.add_argument("--threads", type=int, default=2, help="torch threads in the node (default 2)")
    parser.add_argument("--json", help="also write the rows as JSON")
    parser.add_argument("--param", action="append", default=[], metavar="NAME:=VALUE",
                        help="an extra node parameter, e.g. --param track:=false (the baseline without tracking)")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="grounder_benchmark_") as tmp:
        model_dir = args.model
        if args.config:
            from training.checkpoint import build_model, save_model
            from training.config import load_config

            config = load_config(args.config)
            model_dir = save_model(build_model(config), config, Path(tmp) / "model")
        rows = run(model_dir, args.duration, args.rates, args.threads, params=args.param)
    print(format_table(rows))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
