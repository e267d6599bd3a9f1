"""The QoS of every grounder topic, in one place: the node, the tools and the tests import these.

- ``SENSOR_QOS`` (rclpy's sensor-data profile: best effort, volatile, keep last 5): ``points``,
  ``image``, ``camera_info``, as LiDAR and camera drivers publish them.
- ``COMMAND_QOS`` (reliable, transient-local, keep last 1): latched state, ``command`` and
  ``lidar_to_camera``; a subscriber that joins late still gets the last value while its publisher
  lives. A publisher must be transient-local too, or DDS reports incompatible QoS and nothing arrives.
- ``MARKER_QOS`` (reliable, volatile, keep last 10): ``grounding/marker`` and ``grounding/markers``,
  and any other topic a tool replays.
- ``ODOM_QOS`` (best effort, volatile, keep last 50): ``odom`` (nav_msgs/Odometry); best effort matches a
  reliable publisher as well as a best-effort one, and the grounder keeps its own pose history.
- ``DIAGNOSTICS_QOS`` (reliable, volatile, keep last 10, as ``diagnostic_updater`` publishes): ``/diagnostics``
  and ``grounding/processing_time_ms``.

:func:`qos_for` picks one of them for a bag topic's message type (``bags.SENSOR_TYPES``,
``bags.LATCHED_TYPES``), as ``replay`` publishes and records.
"""
from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data

from lidar_grounding_ros import bags

SENSOR_QOS = qos_profile_sensor_data
COMMAND_QOS = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
MARKER_QOS = QoSProfile(depth=10, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE)
ODOM_QOS = QoSProfile(depth=50, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.VOLATILE)
DIAGNOSTICS_QOS = QoSProfile(depth=10, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.VOLATILE)


def qos_for(msgtype: str) -> QoSProfile:
    """The QoS of a topic carrying ``msgtype`` (e.g. ``sensor_msgs/msg/PointCloud2``)."""
    if msgtype in bags.SENSOR_TYPES:
        return SENSOR_QOS
    if msgtype in bags.LATCHED_TYPES:
        return COMMAND_QOS
    return MARKER_QOS
