"""Bag tools: make_bag on the embedded dataroot (against the loader), evaluate_bag pairing (against
training.metrics on the same records), replay timing and recording (a real rclpy echo participant),
and say. Every wait is bounded and every subprocess is killed."""
import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from lidar_grounding_ros import bags, messages
from lidar_grounding_ros.dds import ensure_ros_env, stop_process_group
from lidar_grounding_ros.dds import ros_env as with_dds_defaults
from lidar_grounding_ros.pointcloud2 import array_to_cloud, cloud_to_array

ensure_ros_env()  # before any participant of this process (see test_node.py)

REPO = Path(__file__).resolve().parents[1]
T = messages.rosbags_types()


def write_bag(path, items, storage="mcap"):
    """items: (topic, msgtype, rosbags message, bag time ns)."""
    store = messages.typestore()
    with bags.open_writer(path, storage) as writer:
        connections = {}
        for topic, msgtype, msg, stamp in items:
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msgtype, typestore=store)
            writer.write(connections[topic], stamp, store.serialize_cdr(msg, msgtype))


# ------------------------------------------------------------------------- make_bag on the embedded data


@pytest.fixture(scope="module")
def sim_bag(sim_dataroot, tmp_path_factory):
    from lidar_grounding_ros.make_bag import make_bag

    out = tmp_path_factory.mktemp("bags") / "sim_val"
    commands = sim_dataroot / "talk2car" / "val_commands.json"
    summary = make_bag(sim_dataroot, commands, out, limit=4, progress=False)
    return out, commands, summary


def test_make_bag_matches_the_loader(sim_bag, sim_dataroot):
    from training.data.nuscenes import Talk2CarDataset
    from training.inference import annotation_record

    out, commands, summary = sim_bag
    dataset = Talk2CarDataset(sim_dataroot, commands, front_camera_filter=False, load_image=True)
    filtered = Talk2CarDataset(sim_dataroot, commands, front_camera_filter=True)
    store = messages.typestore()
    by_topic = {}
    for topic, msgtype, stamp, raw in bags.read_messages(out):
        by_topic.setdefault(topic, []).append((stamp, store.deserialize_cdr(raw, msgtype)))
    assert summary["commands"] == 4
    for topic in (bags.COMMAND_TOPIC, bags.LIDAR_TOPIC, bags.IMAGE_TOPIC, bags.CAMERA_INFO_TOPIC,
                  bags.EXTRINSIC_TOPIC, bags.GROUND_TRUTH_TOPIC):
        assert len(by_topic[topic]) == 4, topic
    for i in range(4):
        sample = dataset[i]
        (t_cmd, cmd), (t_cloud, cloud) = by_topic[bags.COMMAND_TOPIC][i], by_topic[bags.LIDAR_TOPIC][i]
        assert cmd.data == sample.command and t_cmd < t_cloud
        # The full sweep, bit for bit, with the dataset's stamp and frame.
        assert cloud.header.frame_id == "LIDAR_TOP"
        assert messages.stamp_to_ns(cloud.header.stamp) == sample.timestamp * 1000
        np.testing.assert_array_equal(cloud_to_array(cloud), sample.points)
        # The extrinsic and camera_info give the node the loader's own frustum filter.
        from models.inputs import front_camera_mask

        extrinsic = np.asarray(by_topic[bags.EXTRINSIC_TOPIC][i][1].data).reshape(4, 4)
        info = by_topic[bags.CAMERA_INFO_TOPIC][i][1]
        mask = front_camera_mask(sample.points, extrinsic, np.asarray(info.k).reshape(3, 3), (info.width, info.height))
        np.testing.assert_array_equal(sample.points[mask], filtered[i].points)
        image = by_topic[bags.IMAGE_TOPIC][i][1]
        assert image.encoding == "rgb8"
        np.testing.assert_array_equal(np.asarray(image.data).reshape(image.height, image.width, 3), sample.image)
        # Ground truth: the cloud's header, the loader's box, the annotation record in the text.
        gt = by_topic[bags.GROUND_TRUTH_TOPIC][i][1]
        assert gt.header.stamp == cloud.header.stamp and gt.ns == "ground_truth" and gt.id == i
        np.testing.assert_allclose(messages.marker_to_box(gt), dataset.boxes[i], atol=1e-9)
        assert messages.marker_payload(gt)["command_token"] == sample.command_token
        assert {k: v for k, v in messages.marker_payload(gt).items() if k != "score"} == \
            json.loads(json.dumps(annotation_record(sample)))
    static = np.asarray(json.loads(bags.bag_custom_data(out)[bags.EXTRINSIC_KEY])).reshape(4, 4)
    np.testing.assert_allclose(static, np.asarray(summary["lidar_to_camera"]).reshape(4, 4))
    np.testing.assert_allclose(static[:3, :3] @ static[:3, :3].T, np.eye(3), atol=1e-9)


def test_make_bag_cli(sim_dataroot, tmp_path):
    out = tmp_path / "cli_bag"
    done = subprocess.run([sys.executable, "-m", "lidar_grounding_ros.make_bag", "--dataroot", str(sim_dataroot),
                           "--commands", str(sim_dataroot / "talk2car" / "val_commands.json"), "--out", str(out),
                           "--limit", "2", "--storage", "sqlite3", "--no-images"], cwd=REPO, capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert len(json.loads(done.stdout.strip().splitlines()[-1])) == 16
    topics = {t for t, *_ in bags.read_messages(out)}
    assert bags.IMAGE_TOPIC not in topics and bags.LIDAR_TOPIC in topics
    again = subprocess.run([sys.executable, "-m", "lidar_grounding_ros.make_bag", "--dataroot", str(sim_dataroot),
                            "--commands", str(sim_dataroot / "talk2car" / "val_commands.json"), "--out", str(out)],
                           cwd=REPO, capture_output=True, text=True, timeout=300)
    assert again.returncode == 2 and "already exists" in again.stderr  # bad input (training.cli)


# ------------------------------------------------------------------------- evaluate_bag pairing


def gt_marker(index, stamp, command, box, category="car"):
    record = {"command_token": f"tok{index}", "command": command, "category": category,
              "center": list(box[:3]), "size": list(box[3:6]), "yaw": box[6], "tags": ["color"]}
    return messages.box_marker(T, messages.make_header(T, stamp, "LIDAR_TOP"), box, 1.0, command,
                               ns=messages.GROUND_TRUTH_NS, marker_id=index, extra=record)


def test_evaluate_bag_pairs_by_stamp_and_command(tmp_path):
    from lidar_grounding_ros.evaluate_bag import evaluate_bag
    from training.inference import box_record
    from training.metrics import evaluate_predictions

    boxes = [np.array([10.0 + i, 5.0, -1.0, 1.9, 4.5, 1.6, 0.3 * i]) for i in range(4)]
    # Commands 1 and 2 share one sample (same cloud stamp); command 3 gets no marker.
    stamps = [100, 200, 200, 300]
    texts = ["the red car", "the blue car", "the van", "the bus"]
    write_bag(tmp_path / "gt", [(bags.GROUND_TRUTH_TOPIC, "visualization_msgs/msg/Marker",
                                 gt_marker(i, stamps[i], texts[i], boxes[i]), 10 + i) for i in range(4)])
    predicted = [boxes[0] + [0.1, 0, 0, 0, 0, 0, 0], boxes[1] + [3.0, 0, 0, 0, 0, 0, 0], boxes[2]]
    items = []
    for i, box in enumerate(predicted):
        header = messages.make_header(T, stamps[i], "LIDAR_TOP")
        items.append((bags.MARKER_TOPIC, "visualization_msgs/msg/Marker",
                      messages.box_marker(T, header, box, 0.5 + 0.1 * i, texts[i]), 20 + i))
    items.insert(0, (bags.MARKER_TOPIC, "visualization_msgs/msg/Marker",  # a DELETE is not a prediction
                     messages.delete_marker(T, messages.make_header(T, 100, "LIDAR_TOP")), 15))
    write_bag(tmp_path / "out", items)
    result, predictions, stats = evaluate_bag(tmp_path / "out", tmp_path / "gt")
    assert stats == {"commands": 4, "paired": 3, "unpaired_markers": 0}
    assert [p["command_token"] for p in predictions] == ["tok0", "tok1", "tok2"]
    np.testing.assert_allclose([p["center"] for p in predictions], [b[:3] for b in predicted])
    np.testing.assert_allclose([p["yaw"] for p in predictions], [b[6] for b in predicted], atol=1e-12)
    expected = evaluate_predictions([box_record(f"tok{i}", predicted[i], 0.5 + 0.1 * i) for i in range(3)],
                                    [messages.marker_payload(gt_marker(i, stamps[i], texts[i], boxes[i]))
                                     for i in range(4)])
    assert result == expected
    assert result["missing_predictions"] == 1 and result["bev_ap"]["A"] == pytest.approx(50.0)


def test_evaluate_bag_cli_errors(tmp_path):
    done = subprocess.run([sys.executable, "-m", "lidar_grounding_ros.evaluate_bag", str(tmp_path / "none"),
                           "--ground-truth", str(tmp_path / "gt")], cwd=REPO, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 2 and "does not exist" in done.stderr  # bad input (training.cli)


# ------------------------------------------------------------------------- replay and say (real DDS)


class Echo:
    """A stand-in consumer: records what the replay publishes and answers each cloud with a marker."""

    def __init__(self, cloud_topic="/LIDAR_TOP"):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from lidar_grounding_ros.qos import COMMAND_QOS, MARKER_QOS, SENSOR_QOS

        self.rclpy = rclpy
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node("echo", context=self.context)
        R = messages.rclpy_types()
        self.clouds, self.commands = [], []
        self.marker = self.node.create_publisher(R.Marker, "/grounding/marker", MARKER_QOS)
        self.node.create_subscription(R.PointCloud2, cloud_topic, self._on_cloud, SENSOR_QOS)
        self.node.create_subscription(R.String, "/command", lambda m: self.commands.append(m.data), COMMAND_QOS)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.running = True
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self):
        while self.running and self.context.ok():
            self.executor.spin_once(timeout_sec=0.05)

    def _on_cloud(self, msg):
        self.clouds.append((time.monotonic(), msg))
        R = messages.rclpy_types()
        box = np.r_[cloud_to_array(msg)[:, :3].mean(axis=0), [1.0, 2.0, 1.5, 0.0]]
        self.marker.publish(messages.box_marker(R, msg.header, box, 0.9, "echo"))

    def close(self):
        self.running = False
        self.thread.join(2)
        self.executor.shutdown()
        self.node.destroy_node()
        self.rclpy.shutdown(context=self.context)


def test_replay_timing_remap_and_record(tmp_path, ros_env):
    pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy wheels) is not installed")
    rng = np.random.default_rng(0)
    clouds = [rng.normal(size=(35_000, 5)).astype(np.float32) for _ in range(6)]  # ~700 kB each: SHM path
    items = [(bags.COMMAND_TOPIC, "std_msgs/msg/String", messages.string_msg(T, "the car"), 0)]
    for i, points in enumerate(clouds):
        header = messages.make_header(T, 5_000_000_000 + i, "LIDAR_TOP")
        items.append((bags.LIDAR_TOPIC, "sensor_msgs/msg/PointCloud2", array_to_cloud(points, header, types=T),
                      100_000_000 + i * 200_000_000))  # 5 Hz
    write_bag(tmp_path / "in", items)
    echo = Echo(cloud_topic="/points")
    replay = None
    try:
        log = open(tmp_path / "replay.log", "w")
        replay = subprocess.Popen([sys.executable, "-m", "lidar_grounding_ros.replay", str(tmp_path / "in"),
                                   "--remap", "/LIDAR_TOP:=/points", "--record", str(tmp_path / "rec"),
                                   "--record-topic", bags.MARKER_TOPIC, "--linger", "1.0", "--wait-timeout", "60"],
                                  cwd=REPO, env=with_dds_defaults(ros_env), stdout=log, stderr=subprocess.STDOUT,
                                  start_new_session=True)
        replay.wait(120)
    finally:
        if replay is not None:
            stop_process_group(replay, grace_s=10)
        echo.close()
    text = (tmp_path / "replay.log").read_text()
    assert replay.returncode == 0, text
    assert echo.commands == ["the car"]
    assert len(echo.clouds) == 6, f"{len(echo.clouds)} of 6 clouds arrived\n{text}"
    for (_, msg), points in zip(echo.clouds, clouds):
        np.testing.assert_array_equal(cloud_to_array(msg), points)
    gaps = np.diff([t for t, _ in echo.clouds])
    np.testing.assert_allclose(gaps, 0.2, atol=0.08)  # the bag's 5 Hz timing
    store = messages.typestore()
    recorded = [store.deserialize_cdr(raw, mt) for _, mt, _, raw in bags.read_messages(tmp_path / "rec")]
    assert [messages.stamp_to_ns(m.header.stamp) for m in recorded] == [5_000_000_000 + i for i in range(6)]
    assert "recorded to" in text


def test_replay_fails_clearly_without_a_subscriber(tmp_path, ros_env):
    header = messages.make_header(T, 1, "LIDAR_TOP")
    write_bag(tmp_path / "in", [(bags.LIDAR_TOPIC, "sensor_msgs/msg/PointCloud2",
                                 array_to_cloud(np.zeros((3, 5), np.float32), header, types=T), 1)])
    env = with_dds_defaults(ros_env)
    env["ROS_DOMAIN_ID"] = str((int(env["ROS_DOMAIN_ID"]) + 101) % 232)  # an empty domain
    done = subprocess.run([sys.executable, "-m", "lidar_grounding_ros.replay", str(tmp_path / "in"),
                           "--wait-timeout", "2"], cwd=REPO, env=env, capture_output=True, text=True, timeout=60)
    # a failure while running (training.cli): exit 1, one line
    assert done.returncode == 1 and "no subscriber on /LIDAR_TOP after 2 s" in done.stderr, done.stderr
    assert "Traceback" not in done.stderr, done.stderr


def test_say_reaches_a_late_subscriber(ros_env):
    pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy wheels) is not installed")
    say = subprocess.Popen([sys.executable, "-m", "lidar_grounding_ros.say", "park behind the bus", "--wait", "30",
                            "--hold", "2"], cwd=REPO, env=with_dds_defaults(ros_env), stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True, start_new_session=True)
    echo = None
    try:
        time.sleep(3.0)  # the command is published before anyone listens
        echo = Echo()
        deadline = time.monotonic() + 30
        while not echo.commands and time.monotonic() < deadline:
            time.sleep(0.05)
        out, err = say.communicate(timeout=60)
    finally:
        stop_process_group(say, grace_s=10)
        if echo is not None:
            echo.close()
    assert echo.commands == ["park behind the bus"], err
    assert say.returncode == 0 and "1 subscriber" in out, out + err


def test_fastdds_profile_keeps_large_samples_in_shared_memory_and_udp_on_loopback():
    import xml.etree.ElementTree as ET

    from lidar_grounding_ros.dds import FASTDDS_PROFILE, PROFILE_VARIABLES

    ns = {"f": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}
    root = ET.parse(FASTDDS_PROFILE).getroot()
    transports = {t.find("f:transport_id", ns).text: t for t in root.iterfind(".//f:transport_descriptor", ns)}
    shm = [t for t in transports.values() if t.find("f:type", ns).text == "SHM"]
    udp = [t for t in transports.values() if t.find("f:type", ns).text == "UDPv4"]
    assert len(shm) == 1 and int(shm[0].find("f:segment_size", ns).text) >= 8 * 700_000  # several clouds
    assert [a.text for a in udp[0].iterfind("f:interfaceWhiteList/f:address", ns)] == ["127.0.0.1"]
    participant = root.find("f:participant", ns)
    assert participant.get("is_default_profile") == "true"
    assert participant.find("f:rtps/f:useBuiltinTransports", ns).text == "false"
    assert sorted(t.text for t in participant.iterfind("f:rtps/f:userTransports/f:transport_id", ns)) == \
        sorted(transports)
    env = with_dds_defaults({"ROS_DOMAIN_ID": "7"})
    assert env["RMW_IMPLEMENTATION"] == "rmw_fastrtps_cpp" and env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    assert all(env[v] == str(FASTDDS_PROFILE) for v in PROFILE_VARIABLES)
    mine = with_dds_defaults({"FASTRTPS_DEFAULT_PROFILES_FILE": "/my/profile.xml"})
    assert mine["FASTRTPS_DEFAULT_PROFILES_FILE"] == "/my/profile.xml" and "FASTDDS_DEFAULT_PROFILES_FILE" not in mine
