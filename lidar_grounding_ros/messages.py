"""Message builders shared by the node (rclpy messages) and the bag tools (rosbags messages).

The two libraries have the same message layouts but different Python classes and array types, so
every builder takes a ``types`` namespace (``rclpy_types()`` or ``rosbags_types()``) and passes every
field explicitly (rosbags classes have no defaults). Readers (``marker_to_box``, ``stamp_to_ns``...)
only read attributes and work on either.

The grounding marker convention (docs/ARCHITECTURE.md, "ROS interface"): a CUBE whose pose is the
box centre with a yaw quaternion and whose scale is (l, w, h), since the marker's local x is the
heading. Its ``text`` (unused by RViz for a CUBE) carries JSON with the score and the command, and on
``/ground_truth`` the ``command_token``, so bags stay self-describing.
"""
from __future__ import annotations

import array
import json
import math
from functools import lru_cache
from types import SimpleNamespace

import numpy as np

GROUNDING_NS = "grounding"
GROUND_TRUTH_NS = "ground_truth"
BOX_ID, LABEL_ID = 0, 1
LABEL_HEIGHT_M = 0.6  # text height of the label, metres

_MESSAGES = {
    "Header": "std_msgs/msg/Header", "String": "std_msgs/msg/String",
    "ColorRGBA": "std_msgs/msg/ColorRGBA", "Float64MultiArray": "std_msgs/msg/Float64MultiArray",
    "MultiArrayLayout": "std_msgs/msg/MultiArrayLayout", "MultiArrayDimension": "std_msgs/msg/MultiArrayDimension",
    "Time": "builtin_interfaces/msg/Time", "Duration": "builtin_interfaces/msg/Duration",
    "Point": "geometry_msgs/msg/Point", "Quaternion": "geometry_msgs/msg/Quaternion",
    "Pose": "geometry_msgs/msg/Pose", "Vector3": "geometry_msgs/msg/Vector3",
    "PointCloud2": "sensor_msgs/msg/PointCloud2", "PointField": "sensor_msgs/msg/PointField",
    "Image": "sensor_msgs/msg/Image", "CameraInfo": "sensor_msgs/msg/CameraInfo",
    "CompressedImage": "sensor_msgs/msg/CompressedImage", "RegionOfInterest": "sensor_msgs/msg/RegionOfInterest",
    "Marker": "visualization_msgs/msg/Marker", "MarkerArray": "visualization_msgs/msg/MarkerArray",
    "MeshFile": "visualization_msgs/msg/MeshFile",
    "Odometry": "nav_msgs/msg/Odometry", "PoseWithCovariance": "geometry_msgs/msg/PoseWithCovariance",
    "TwistWithCovariance": "geometry_msgs/msg/TwistWithCovariance", "Twist": "geometry_msgs/msg/Twist",
}


def import_rclpy_message(msgtype: str):
    """``"sensor_msgs/msg/PointCloud2"`` -> the rclpy message class."""
    package, _, name = msgtype.split("/")
    module = __import__(f"{package}.msg", fromlist=[name])
    return getattr(module, name)


@lru_cache(maxsize=None)
def rclpy_types() -> SimpleNamespace:
    """rclpy message classes; uint8[] fields take bytes, float64[] fields take array('d')."""
    classes = {key: import_rclpy_message(msgtype) for key, msgtype in _MESSAGES.items()}
    return SimpleNamespace(**classes, u8=bytes, f64=lambda values: array.array("d", np.asarray(values, float).ravel()),
                           f64_fixed=lambda values: np.asarray(values, dtype=np.float64).ravel(), kind="rclpy")


@lru_cache(maxsize=None)
def typestore():
    """The rosbags type store for ROS 2 Jazzy (no ROS install needed)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


@lru_cache(maxsize=None)
def rosbags_types() -> SimpleNamespace:
    """rosbags message classes; every array field is a numpy array."""
    store = typestore()
    classes = {key: store.types[msgtype] for key, msgtype in _MESSAGES.items()}
    as_f64 = lambda values: np.asarray(values, dtype=np.float64).ravel()  # noqa: E731
    return SimpleNamespace(**classes, u8=lambda buf: np.frombuffer(bytes(buf), dtype=np.uint8), f64=as_f64,
                           f64_fixed=as_f64, kind="rosbags")


def ns_to_stamp(types, stamp_ns: int):
    return types.Time(sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000))


def stamp_to_ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def make_header(types, stamp_ns: int, frame_id: str):
    return types.Header(stamp=ns_to_stamp(types, stamp_ns), frame_id=frame_id)


def copy_header(types, header):
    """A header of ``types`` with the same stamp and frame as ``header`` (of either library)."""
    return make_header(types, stamp_to_ns(header.stamp), header.frame_id)


def yaw_quaternion(types, yaw: float):
    return types.Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2.0), w=math.cos(yaw / 2.0))


def quaternion_yaw(q) -> float:
    """Yaw of a rotation about +z (the only kind the grounder writes)."""
    return 2.0 * math.atan2(float(q.z), float(q.w))


def score_color(types, score: float):
    """Translucent red (low score) to green (high score)."""
    s = min(max(float(score), 0.0), 1.0) if math.isfinite(score) else 0.0
    return types.ColorRGBA(r=1.0 - s, g=s, b=0.2, a=0.3 + 0.4 * s)


def _marker(types, header, ns: str, marker_id: int, marker_type: int, action: int, position=(0.0, 0.0, 0.0),
            yaw: float = 0.0, scale=(1.0, 1.0, 1.0), color=None, text: str = ""):
    m = types.Marker
    return m(
        header=header, ns=ns, id=int(marker_id), type=int(marker_type), action=int(action),
        pose=types.Pose(position=types.Point(x=float(position[0]), y=float(position[1]), z=float(position[2])),
                        orientation=yaw_quaternion(types, yaw)),
        scale=types.Vector3(x=float(scale[0]), y=float(scale[1]), z=float(scale[2])),
        color=color if color is not None else types.ColorRGBA(r=0.0, g=0.0, b=0.0, a=0.0),
        lifetime=types.Duration(sec=0, nanosec=0), frame_locked=False, points=[], colors=[],
        texture_resource="", texture=types.CompressedImage(header=make_header(types, 0, ""), format="",
                                                           data=types.u8(b"")),
        uv_coordinates=[], text=text, mesh_resource="", mesh_file=types.MeshFile(filename="", data=types.u8(b"")),
        mesh_use_embedded_materials=False)


def box_marker(types, header, box, score: float, command: str, ns: str = GROUNDING_NS, marker_id: int = BOX_ID,
               extra: dict | None = None, color=None):
    """The CUBE of ``box`` ``[x, y, z, w, l, h, yaw]``: scale (l, w, h), text = JSON score/command(+extra)."""
    x, y, z, w, l, h, yaw = (float(v) for v in box)
    payload = {"score": float(score), "command": command, **(extra or {})}
    return _marker(types, header, ns, marker_id, types.Marker.CUBE, types.Marker.ADD, (x, y, z), yaw, (l, w, h),
                   color if color is not None else score_color(types, score), json.dumps(payload))


def label_marker(types, header, box, score: float, command: str, ns: str = GROUNDING_NS, marker_id: int = LABEL_ID):
    """A TEXT_VIEW_FACING label above the box: the command and the score."""
    x, y, z, _, _, h, _ = (float(v) for v in box)
    white = types.ColorRGBA(r=1.0, g=1.0, b=1.0, a=1.0)
    return _marker(types, header, ns, marker_id, types.Marker.TEXT_VIEW_FACING, types.Marker.ADD,
                   (x, y, z + h / 2.0 + LABEL_HEIGHT_M), 0.0, (0.0, 0.0, LABEL_HEIGHT_M), white,
                   f"{command} ({score:.2f})")


def delete_marker(types, header, ns: str = GROUNDING_NS, marker_id: int = BOX_ID):
    return _marker(types, header, ns, marker_id, types.Marker.CUBE, types.Marker.DELETE)


def marker_array(types, markers):
    return types.MarkerArray(markers=list(markers))


def marker_to_box(marker) -> np.ndarray:
    """Inverse of ``box_marker``: ``[x, y, z, w, l, h, yaw]`` float64."""
    p, s = marker.pose.position, marker.scale
    return np.array([p.x, p.y, p.z, s.y, s.x, s.z, quaternion_yaw(marker.pose.orientation)], dtype=np.float64)


def marker_payload(marker) -> dict:
    """The JSON that ``box_marker`` put in the marker text ({} for markers written by others)."""
    try:
        payload = json.loads(marker.text)
    except (TypeError, ValueError):
        return {}
    return payload if isinstance(payload, dict) else {}


def string_msg(types, text: str):
    return types.String(data=text)


def image_msg(types, header, image: np.ndarray):
    """An rgb8 Image from a uint8 (H, W, 3) RGB array."""
    image = np.ascontiguousarray(image, dtype=np.uint8)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image must be (H, W, 3) RGB, got {image.shape}")
    height, width = image.shape[:2]
    return types.Image(header=header, height=height, width=width, encoding="rgb8", is_bigendian=0,
                       step=3 * width, data=types.u8(image.tobytes()))


def camera_info_msg(types, header, intrinsic: np.ndarray, width: int, height: int):
    """A rectified pinhole CameraInfo (no distortion: nuScenes images are undistorted)."""
    k = np.asarray(intrinsic, dtype=np.float64).reshape(3, 3)
    p = np.concatenate([k, np.zeros((3, 1))], axis=1)
    return types.CameraInfo(header=header, height=int(height), width=int(width), distortion_model="plumb_bob",
                            d=types.f64(np.zeros(5)), k=types.f64_fixed(k), r=types.f64_fixed(np.eye(3)),
                            p=types.f64_fixed(p), binning_x=0, binning_y=0,
                            roi=types.RegionOfInterest(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))


def matrix_msg(types, matrix: np.ndarray):
    """A row-major 4x4 matrix as Float64MultiArray (dims rows, cols), e.g. the LiDAR -> camera extrinsic."""
    matrix = np.asarray(matrix, dtype=np.float64)
    rows, cols = matrix.shape
    layout = types.MultiArrayLayout(dim=[types.MultiArrayDimension(label="rows", size=rows, stride=rows * cols),
                                         types.MultiArrayDimension(label="cols", size=cols, stride=cols)],
                                    data_offset=0)
    return types.Float64MultiArray(layout=layout, data=types.f64(matrix))


def odometry_msg(types, header, child_frame_id: str, translation, rotation_wxyz):
    """A nav_msgs/Odometry holding a pose only (header frame <- child frame; zero twist, zero covariance),
    e.g. a nuScenes ego pose: translation (3,), rotation (w, x, y, z)."""
    w, x, y, z = (float(v) for v in rotation_wxyz)
    tx, ty, tz = (float(v) for v in translation)
    pose = types.Pose(position=types.Point(x=tx, y=ty, z=tz), orientation=types.Quaternion(x=x, y=y, z=z, w=w))
    zero = types.Vector3(x=0.0, y=0.0, z=0.0)
    return types.Odometry(header=header, child_frame_id=child_frame_id,
                          pose=types.PoseWithCovariance(pose=pose, covariance=types.f64_fixed(np.zeros(36))),
                          twist=types.TwistWithCovariance(twist=types.Twist(linear=zero, angular=zero),
                                                          covariance=types.f64_fixed(np.zeros(36))))
