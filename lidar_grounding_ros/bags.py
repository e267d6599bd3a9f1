"""Shared rosbag2 conventions of the bag tools (make_bag, replay, evaluate_bag); rosbags only, no ROS.

Topics of a grounding bag (one time slot per command, in the command file's order):

- ``/command`` (std_msgs/String): the command text, first in its slot.
- ``/CAM_FRONT/camera_info`` (sensor_msgs/CameraInfo): K and the image size, frame ``CAM_FRONT``.
- ``/CAM_FRONT/lidar_to_camera`` (std_msgs/Float64MultiArray): 4x4 row-major LiDAR -> CAM_FRONT, the exact
  matrix the offline loader uses for that sample (it includes the ego motion between the two timestamps).
- ``/CAM_FRONT/image_raw`` (sensor_msgs/Image): rgb8, unless ``--no-images``.
- ``/LIDAR_TOP`` (sensor_msgs/PointCloud2): the full sweep, float32 x, y, z, intensity, ring; frame
  ``LIDAR_TOP``; stamp = the dataset's LiDAR timestamp.
- ``/ground_truth`` (visualization_msgs/Marker): the referred box as a grounding CUBE (ns ``ground_truth``,
  id = command index, the cloud's header); its text is JSON holding the evaluation annotation record
  (``command_token``, ``command``, ``category``, ``center``, ``size``, ``yaw``, ``tags``).

The bag's metadata ``custom_data`` holds ``lidar_to_camera`` (JSON, 16 floats): the static
calibrated extrinsic (LiDAR -> ego -> CAM_FRONT, no ego motion) of the first command's log, for a
node given the extrinsic as a parameter.

A **scene bag** (``make_bag --scene``, the temporal benchmark) has one pass per command through its scene:
every keyframe from the command's to its last evaluated one (``training.data.temporal``), one slot each, with
the topics above per keyframe (the command only in the first slot, so each pass is a new track) plus

- ``/odom`` (nav_msgs/Odometry): the keyframe's ego pose (frame ``map`` <- ``base_link``), stamp = the LiDAR
  timestamp, before the cloud;
- ``/LIDAR_TOP/lidar_to_base`` (std_msgs/Float64MultiArray, latched): LIDAR_TOP -> ego of the pass's log, first
  in the pass;
- ``/ground_truth`` only on the evaluated keyframes; its text also holds ``sample_token``, ``offset``,
  ``instance_token``, ``annotation_token`` and ``objects`` (every annotated object of the keyframe:
  ``instance_token``, ``category``, ``center``, ``size``, ``yaw``), so the per-frame GT JSON is rebuilt from the
  bag. ``custom_data`` adds ``lidar_to_base`` (the first pass's) and ``scene_frames`` (K).
"""
from __future__ import annotations

from pathlib import Path

COMMAND_TOPIC = "/command"
LIDAR_TOPIC = "/LIDAR_TOP"
IMAGE_TOPIC = "/CAM_FRONT/image_raw"
CAMERA_INFO_TOPIC = "/CAM_FRONT/camera_info"
EXTRINSIC_TOPIC = "/CAM_FRONT/lidar_to_camera"
GROUND_TRUTH_TOPIC = "/ground_truth"
MARKER_TOPIC = "/grounding/marker"
MARKERS_TOPIC = "/grounding/markers"
EXTRINSIC_KEY = "lidar_to_camera"
LIDAR_FRAME, CAMERA_FRAME = "LIDAR_TOP", "CAM_FRONT"
ODOM_TOPIC = "/odom"
LIDAR_TO_BASE_TOPIC = "/LIDAR_TOP/lidar_to_base"
LIDAR_TO_BASE_KEY = "lidar_to_base"
SCENE_FRAMES_KEY = "scene_frames"
ODOM_FRAME, BASE_FRAME = "map", "base_link"

# Latched (transient-local, depth 1) topics: a subscriber that joins late still gets the last value.
LATCHED_TYPES = {"std_msgs/msg/String", "std_msgs/msg/Float64MultiArray"}
SENSOR_TYPES = {"sensor_msgs/msg/PointCloud2", "sensor_msgs/msg/Image", "sensor_msgs/msg/CameraInfo"}


def storage_plugin(name: str):
    from rosbags.rosbag2 import StoragePlugin

    plugins = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
    if name not in plugins:
        raise ValueError(f"storage must be one of {sorted(plugins)}, got {name!r}")
    return plugins[name]


def open_writer(path: Path, storage: str = "mcap"):
    """A rosbags rosbag2 writer (format version 9, readable by ROS 2 Jazzy's ros2 bag)."""
    from rosbags.rosbag2 import Writer

    path = Path(path)
    if path.exists():
        raise FileExistsError(f"output bag {path} already exists; remove it or choose another --out")
    return Writer(path, version=9, storage_plugin=storage_plugin(storage))


def read_messages(path: Path, topics=None):
    """Yield (topic, msgtype, timestamp_ns, rawdata) in time order; raises naming a missing/invalid bag."""
    from rosbags.rosbag2 import Reader, ReaderError

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"bag {path} does not exist")
    try:
        with Reader(path) as reader:
            connections = [c for c in reader.connections if topics is None or c.topic in topics]
            for connection, timestamp, rawdata in reader.messages(connections=connections):
                yield connection.topic, connection.msgtype, timestamp, rawdata
    except ReaderError as e:
        raise ValueError(f"{path} is not a readable rosbag2 bag: {e}") from e


def bag_custom_data(path: Path) -> dict:
    """The ``custom_data`` of a rosbag2 directory's metadata.yaml (format version >= 6)."""
    import yaml

    meta = Path(path) / "metadata.yaml"
    if not meta.is_file():
        raise FileNotFoundError(f"{meta} does not exist (not a rosbag2 bag directory)")
    info = yaml.safe_load(meta.read_text(encoding="utf-8")).get("rosbag2_bagfile_information", {})
    return dict(info.get("custom_data") or {})
