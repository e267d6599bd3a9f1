"""Play a rosbag2 with rclpy at its recorded timing, optionally recording what the grounder publishes.

    python -m lidar_grounding_ros.replay BAG [--rate R] [--remap FROM:=TO ...] [--record OUT_BAG]

The bag's bytes are published as they are (no deserialisation), so the replay adds no per-message
work. QoS per type: clouds, images and camera_info sensor-data (best effort, as drivers publish);
std_msgs String and Float64MultiArray (the command, the extrinsic) reliable + transient-local, so a
node that starts late still gets the last one; everything else reliable (``lidar_grounding_ros.qos``,
``qos_for``). Before playing it waits
(``--wait-timeout``) until every cloud topic has a subscriber and, with ``--record``, until every
recorded topic has a publisher, so no message is sent into the void. After the last message it keeps
recording for ``--linger`` seconds.

Environment: ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, RMW_IMPLEMENTATION=rmw_fastrtps_cpp and the
large-data Fast DDS profile (lidar_grounding_ros/config/fastdds_large_data.xml) are set when absent:
without that profile a 700 kB cloud reaches a best-effort subscriber only now and then.
Set ROS_DOMAIN_ID yourself (the node must use the same one).
"""
from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from collections import Counter
from pathlib import Path

from tqdm import tqdm

from lidar_grounding_ros import bags
from lidar_grounding_ros.dds import ensure_ros_env

log = logging.getLogger("lidar_grounding_ros.replay")
RECORD_TYPES = {bags.MARKER_TOPIC: "visualization_msgs/msg/Marker",
                bags.MARKERS_TOPIC: "visualization_msgs/msg/MarkerArray"}


def parse_remaps(items) -> dict:
    remaps = {}
    for item in items or ():
        source, sep, target = item.partition(":=")
        if not sep or not source or not target:
            raise ValueError(f"--remap takes FROM:=TO, got {item!r}")
        remaps[source] = target
    return remaps


def bag_topics(path: Path) -> dict:
    """{topic: msgtype} of a bag."""
    from rosbags.rosbag2 import Reader

    if not Path(path).exists():
        raise FileNotFoundError(f"bag {path} does not exist")
    with Reader(Path(path)) as reader:
        return {c.topic: c.msgtype for c in reader.connections}


class _Recorder:
    """Raw subscriptions written to a bag from the executor thread (arrival time as bag time)."""

    def __init__(self, node, out: Path, topics: dict, storage: str):
        from lidar_grounding_ros.messages import import_rclpy_message, typestore
        from lidar_grounding_ros.qos import qos_for

        self.node = node
        self.writer = bags.open_writer(out, storage)
        self.writer.open()
        self.counts = Counter()
        self._lock = threading.Lock()
        self._connections = {}
        for topic, msgtype in topics.items():
            self._connections[topic] = self.writer.add_connection(topic, msgtype, typestore=typestore())
            node.create_subscription(import_rclpy_message(msgtype), topic, self._callback(topic), qos_for(msgtype),
                                     raw=True)

    def _callback(self, topic):
        def write(data: bytes) -> None:
            with self._lock:
                if self.writer is not None:
                    self.writer.write(self._connections[topic], time.time_ns(), data)
                    self.counts[topic] += 1
        return write

    def close(self) -> None:
        with self._lock:
            if self.writer is not None:
                self.writer.close()
                self.writer = None


def _wait(condition, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise TimeoutError(f"replay: {what} after {timeout:.0f} s; is the node running with the same "
                               "ROS_DOMAIN_ID and remaps?")
        time.sleep(0.05)


def replay(bag, rate: float = 1.0, remaps: dict | None = None, record=None, record_topics: dict | None = None,
           wait_for=None, wait_timeout: float = 30.0, linger: float = 2.0, storage: str = "mcap",
           progress: bool = True) -> dict:
    """Publish ``bag`` at ``rate`` x its timing; returns {published, recorded, late_ms_max, duration_s}."""
    if rate <= 0:
        raise ValueError(f"--rate must be > 0, got {rate}")
    remaps = remaps or {}
    topics = bag_topics(bag)
    if not topics:
        raise ValueError(f"bag {bag} has no topics")
    ensure_ros_env()
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from lidar_grounding_ros.messages import import_rclpy_message
    from lidar_grounding_ros.qos import qos_for

    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node("bag_replay", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    recorder = None
    spinning = True

    def spin():
        while spinning and context.ok():
            executor.spin_once(timeout_sec=0.05)

    spinner = threading.Thread(target=spin, name="replay-executor", daemon=True)
    published, late = Counter(), 0.0
    try:
        publishers = {topic: node.create_publisher(import_rclpy_message(msgtype), remaps.get(topic, topic),
                                                   qos_for(msgtype))
                      for topic, msgtype in topics.items()}
        if record:
            recorder = _Recorder(node, Path(record), record_topics or RECORD_TYPES, storage)
        spinner.start()
        targets = wait_for if wait_for is not None else [t for t, m in topics.items()
                                                         if m == "sensor_msgs/msg/PointCloud2"]
        for topic in targets:
            if topic not in publishers:
                raise ValueError(f"--wait-for {topic}: not a topic of {bag} ({sorted(topics)})")
            _wait(lambda: publishers[topic].get_subscription_count() > 0, wait_timeout,
                  f"no subscriber on {remaps.get(topic, topic)}")
        for topic in (record_topics or RECORD_TYPES) if record else ():
            _wait(lambda: node.count_publishers(topic) > 0, wait_timeout, f"no publisher on {topic}")
        time.sleep(0.2)  # let the matched endpoints finish their handshake
        total = sum(1 for _ in bags.read_messages(bag))
        start_wall, start_bag = time.monotonic(), None
        with tqdm(total=total, desc="replay", unit="msg", disable=not progress) as bar:
            for topic, _msgtype, stamp, rawdata in bags.read_messages(bag):
                start_bag = stamp if start_bag is None else start_bag
                due = start_wall + (stamp - start_bag) * 1e-9 / rate
                delay = due - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                else:
                    late = max(late, -delay)
                publishers[topic].publish(bytes(rawdata))
                published[topic] += 1
                bar.update()
        time.sleep(max(linger, 0.0))
        duration = time.monotonic() - start_wall
    finally:
        spinning = False
        if spinner.is_alive():
            spinner.join(2.0)
        if recorder is not None:
            recorder.close()
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=context)
    return {"published": dict(published), "recorded": dict(recorder.counts) if recorder else {},
            "late_ms_max": 1e3 * late, "duration_s": duration}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m lidar_grounding_ros.replay", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("bag", help="rosbag2 directory (mcap or sqlite3)")
    parser.add_argument("--rate", type=float, default=1.0, help="playback speed factor (default 1.0)")
    parser.add_argument("--remap", action="append", metavar="FROM:=TO", help="publish bag topic FROM as TO")
    parser.add_argument("--record", metavar="OUT_BAG", help="record the grounder's markers to this new bag")
    parser.add_argument("--record-topic", action="append", metavar="TOPIC",
                        help=f"what to record (default {bags.MARKER_TOPIC} and {bags.MARKERS_TOPIC})")
    parser.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap", help="storage of --record")
    parser.add_argument("--wait-for", action="append", metavar="TOPIC",
                        help="bag topics that need a subscriber before playing (default: the cloud topics)")
    parser.add_argument("--wait-timeout", type=float, default=30.0, help="seconds to wait for the node (default 30)")
    parser.add_argument("--linger", type=float, default=2.0, help="seconds to keep recording after the last message")
    return parser


def main(argv=None) -> int:
    """Exit codes: training.cli (0 done, 2 bad input, 1 failure while running)."""
    from training.cli import run_main

    return run_main(_main, argv)


def _main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    record_topics = None
    if args.record_topic:
        unknown = [t for t in args.record_topic if t not in RECORD_TYPES]
        if unknown:
            parser.error(f"--record-topic knows {sorted(RECORD_TYPES)}, not {unknown}")
        record_topics = {t: RECORD_TYPES[t] for t in args.record_topic}
    # bad bags and flags: ValueError / FileNotFoundError (exit 2); no node in time: TimeoutError (exit 1)
    summary = replay(args.bag, rate=args.rate, remaps=parse_remaps(args.remap), record=args.record,
                     record_topics=record_topics, wait_for=args.wait_for, wait_timeout=args.wait_timeout,
                     linger=args.linger, storage=args.storage)
    log.info("published %s in %.1f s (at most %.0f ms behind schedule)",
             ", ".join(f"{t} {n}" for t, n in sorted(summary["published"].items())), summary["duration_s"],
             summary["late_ms_max"])
    if args.record:
        log.info("recorded to %s: %s", args.record,
                 ", ".join(f"{t} {n}" for t, n in sorted(summary["recorded"].items())) or "nothing")
    return 0


if __name__ == "__main__":
    sys.exit(main())
