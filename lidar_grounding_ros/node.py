"""The ROS 2 grounder node: a thin rclpy shell around :class:`lidar_grounding_ros.core.GrounderCore`.

    grounder --ros-args -p model_path:=runs/mssg/model -r points:=/LIDAR_TOP -r command:=/command \\
             -r image:=/CAM_FRONT/image_raw -r camera_info:=/CAM_FRONT/camera_info \\
             -p lidar_to_camera:="[16 floats, row-major]"

    grounder --ros-args --params-file grounder.yaml   # every parameter in a file: a copy of the shipped one,
                                                      # python -m lidar_grounding_ros.config_files params

Subscribes (relative names, remap with ``--ros-args -r``):
  ``points``       sensor_msgs/PointCloud2, sensor-data QoS. Only the newest cloud is kept: one that
                   arrives while the model is busy replaces the waiting one (counted as ``stale``).
  ``command``      std_msgs/String, reliable + transient-local, depth 1 (a late node still gets the
                   last command). It stays active for every new cloud; an empty one stops and DELETEs.
  ``camera_info``  sensor_msgs/CameraInfo (optional): K and size for the front-camera filter.
  ``image``        sensor_msgs/Image (optional): for checkpoints with an image branch.
  ``lidar_to_camera`` std_msgs/Float64MultiArray (optional, 16 floats): overrides the parameter, e.g.
                   from a bag's per-frame ``/CAM_FRONT/lidar_to_camera``.
  ``odom``         nav_msgs/Odometry (optional, best effort): the ego pose for tracking; the pose nearest each
                   cloud's stamp (within ``odom_sync_tolerance``) x ``lidar_to_base`` moves the tracked box into
                   the new cloud's frame. Without it the prior stays in the sensor frame, wider (said once).
  ``lidar_to_base`` std_msgs/Float64MultiArray (optional, 16 floats, latched): overrides the parameter.
Tracking (``track``, on by default; models/tracking.py): a standing command keeps its object from cloud to
cloud; a new command message, even with the same text, starts a new track.
Publishes:
  ``grounding/marker``   visualization_msgs/Marker: ns ``grounding``, id 0, CUBE (ADD or DELETE), the
                         cloud's header, pose = box centre + yaw, scale = (l, w, h), colour by score;
                         text = JSON {score, command, wait_ms, preprocess_ms, model_ms[, track_ms]} (RViz
                         ignores it): time waiting for the model, conversion + filtering, model, tracking.
  ``grounding/markers``  visualization_msgs/MarkerArray: that box plus a TEXT_VIEW_FACING label.
  ``grounding/processing_time_ms`` std_msgs/Float64, per grounded cloud: from taking the cloud to its
                         published marker (conversion, filter, model), without the wait (Autoware's convention).
  ``/diagnostics``       diagnostic_msgs/DiagnosticArray once a second: one status ``<node name>: grounding``,
                         hardware_id the node's name; OK / WARN (drops other than no_command, stale clouds, no
                         camera_info for a front-camera-filter checkpoint) / ERROR (model errors) over the last
                         second, with backend, model path, command, clouds received / grounded / dropped by
                         reason, latency and processing time p50/p95, last score (lidar_grounding_ros.diagnostics).
QoS: lidar_grounding_ros/qos.py.

Parameters come in two kinds (the list below is made from ``PARAMETERS``, the one table in this
module; a new parameter must say its kind there). Run-time parameters apply when set while the node
runs (``ros2 param set /grounder min_score 0.3``); a bad value is refused with the reason and the
old value stays. Read-only parameters are read once at start-up: a set is refused; restart the node.
A bad value at start-up stops the node with exit code 2.
"""
from __future__ import annotations

import sys
import threading
import time
from typing import Any, NamedTuple

import rclpy
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.exceptions import InvalidParameterTypeException, ParameterUninitializedException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter

from lidar_grounding_ros import diagnostics, messages
from lidar_grounding_ros.core import (CheckpointError, GrounderCore, GrounderParams, Grounding, LatestSlot,
                                     ParameterError)
from lidar_grounding_ros.dds import ensure_ros_env
from lidar_grounding_ros.pointcloud2 import DEFAULT_FIELDS
from lidar_grounding_ros.qos import COMMAND_QOS, DIAGNOSTICS_QOS, MARKER_QOS, ODOM_QOS, SENSOR_QOS


class ParameterSpec(NamedTuple):
    default: Any        # the declared default, or a Parameter.Type: typed, no default (unset)
    read_only: bool     # True: read at start-up only, a run-time set is refused (restart to change)
    description: str


# The node's parameters, one row each: name -> (default, read_only, description). Declarations, the
# run-time checks and the docstring all come from this table. Run-time ones are GrounderParams fields,
# validated by GrounderParams at start-up and on every set alike.
PARAMETERS: dict[str, ParameterSpec] = {
    "model_path": ParameterSpec("", True, "checkpoint directory (config.json + model.safetensors); with backend "
                                          "onnxruntime / openvino also an exported folder (python -m training.export)"),
    "device": ParameterSpec("cpu", True, "torch device of the model (cpu, cuda, cuda:1, ...)"),
    "backend": ParameterSpec("torch", True, "inference engine: torch | onnxruntime | openvino (CPU; a checkpoint is "
                                            "exported once into MODEL.export-<format>/ beside it)"),
    "min_score": ParameterSpec(0.0, False, "a box scoring below it is withdrawn: DELETE instead of the box"),
    "image_sync_tolerance": ParameterSpec(0.05, False, "s: the Image nearest in time to a cloud is used when at "
                                                       "most this far from it (image-branch checkpoints)"),
    "lidar_to_camera": ParameterSpec(Parameter.Type.DOUBLE_ARRAY, False,
                                     "16 floats, row-major rigid 4x4 LiDAR -> CAM_FRONT (front-camera filter, "
                                     "image branch); the lidar_to_camera topic overrides it, a set replaces the "
                                     "topic's last value"),
    "max_points": ParameterSpec(300_000, False, "a cloud with more points (after filtering) is subsampled evenly"),
    "fields": ParameterSpec(list(DEFAULT_FIELDS), True, "PointCloud2 fields read, in the model's channel order "
                                                        "(missing ones are zeros)"),
    "num_threads": ParameterSpec(0, True, "CPU threads of the backend (0: its default)"),
    "drop_report_period": ParameterSpec(10.0, False, "s between the log lines counting dropped messages"),
    "track": ParameterSpec(True, False, "track the standing command: the previous box, moved by the ego motion, is "
                                        "a prior on the next cloud's heatmap (false: every cloud afresh)"),
    "track_radius_m": ParameterSpec(3.0, False, "m: sigma of the tracking prior around the predicted box centre "
                                                "(grows with the time between clouds; wider without odometry)"),
    "track_weight": ParameterSpec(6.0, False, "logit bonus of the tracking prior at the predicted centre"),
    "reacquire_score": ParameterSpec(0.005, False, "the tracked object's own score below it: the track is given "
                                                  "up and the best box of the cloud taken (re-acquire)"),
    "lidar_to_base": ParameterSpec(Parameter.Type.DOUBLE_ARRAY, False,
                                   "16 floats, row-major rigid 4x4 LiDAR -> odometry child (base) frame, for the ego "
                                   "motion from odom; the lidar_to_base topic overrides it; unset: no ego motion"),
    "odom_sync_tolerance": ParameterSpec(0.1, False, "s: the odom pose nearest in time to a cloud is used when at "
                                                     "most this far from it"),
}
READ_ONLY_REASON = "{name} is read-only: it is read once at start-up; restart the node to change it"


def _parameter_doc() -> str:
    lines = ["", "Parameters:"]
    for name, spec in PARAMETERS.items():
        default = "unset" if isinstance(spec.default, Parameter.Type) else repr(spec.default)
        kind = "read-only" if spec.read_only else "run-time"
        lines.append(f"  ``{name}`` ({kind}, default {default}): {spec.description}")
    return "\n".join(lines) + "\n"


__doc__ += _parameter_doc()


class GrounderNode(Node):
    def __init__(self, node_name: str = "grounder", **kwargs):
        super().__init__(node_name, **kwargs)
        for name, spec in PARAMETERS.items():
            constraints = READ_ONLY_REASON.format(name=name) if spec.read_only else "run-time: applied when set"
            # read-only parameters are refused in _on_set_parameters, not with the descriptor's read_only
            # flag: rclpy's refusal for that flag would not tell the caller to restart the node
            self.declare_parameter(name, spec.default, ParameterDescriptor(description=spec.description,
                                                                           additional_constraints=constraints))
        value = self.get_parameter

        threads = value("num_threads").value
        if threads > 0:
            import torch

            torch.set_num_threads(threads)
        try:
            extrinsic = value("lidar_to_camera").value
        except ParameterUninitializedException:  # not given: only needed with the front-camera filter
            extrinsic = None
        try:
            lidar_to_base = value("lidar_to_base").value
        except ParameterUninitializedException:  # not given: tracking without ego motion
            lidar_to_base = None
        params = GrounderParams(min_score=value("min_score").value,
                                image_sync_tolerance=value("image_sync_tolerance").value,
                                lidar_to_camera=list(extrinsic) if extrinsic is not None else None,
                                max_points=value("max_points").value, fields=list(value("fields").value),
                                drop_report_period=value("drop_report_period").value,
                                track=value("track").value, track_radius_m=value("track_radius_m").value,
                                track_weight=value("track_weight").value,
                                reacquire_score=value("reacquire_score").value,
                                lidar_to_base=list(lidar_to_base) if lidar_to_base is not None else None,
                                odom_sync_tolerance=value("odom_sync_tolerance").value)
        self.core = GrounderCore.from_checkpoint(value("model_path").value, value("device").value, params,
                                                 logger=self.get_logger(), backend=value("backend").value,
                                                 num_threads=threads)
        self.get_logger().info(
            f"model {value('model_path').value} on {self.core.backend.describe()}; front-camera filter "
            f"{'on' if self.core.front_camera_filter else 'off'}; fields {list(params.fields)}; "
            f"min_score {params.min_score}")
        self.get_logger().info(f"warm-up prediction: {self.core.warm_up():.0f} ms")
        self.types = messages.rclpy_types()
        self._slot = LatestSlot()
        self._running = True

        self.marker_pub = self.create_publisher(self.types.Marker, "grounding/marker", MARKER_QOS)
        self.markers_pub = self.create_publisher(self.types.MarkerArray, "grounding/markers", MARKER_QOS)
        self._init_diagnostics()
        # The executor serves ready subscriptions in creation order: command and camera state first,
        # so a cloud that arrives together with them is grounded with the new state.
        self.create_subscription(self.types.String, "command", self._on_command, COMMAND_QOS)
        self.create_subscription(self.types.CameraInfo, "camera_info", self.core.set_camera_info, SENSOR_QOS)
        self.create_subscription(self.types.Float64MultiArray, "lidar_to_camera",
                                 lambda msg: self.core.set_lidar_to_camera(msg.data), COMMAND_QOS)
        self.create_subscription(self.types.Image, "image", self.core.add_image, SENSOR_QOS)
        self.create_subscription(self.types.Odometry, "odom", self.core.add_odometry, ODOM_QOS)
        self.create_subscription(self.types.Float64MultiArray, "lidar_to_base",
                                 lambda msg: self.core.set_lidar_to_base(msg.data), COMMAND_QOS)
        self.create_subscription(self.types.PointCloud2, "points", self._on_cloud, SENSOR_QOS)
        self._drop_timer = self.create_timer(params.drop_report_period, self._report_drops)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._worker = threading.Thread(target=self._work, name="grounder-worker", daemon=True)
        self._worker.start()

    # -------------------------------------------------------------- callbacks (executor thread)

    def _on_cloud(self, msg) -> None:
        self.stats.cloud_received()
        if self._slot.put((time.perf_counter(), msg, self.core.command)):
            self.core.drops.add("stale")
            self.get_logger().debug("a cloud was replaced by a newer one before grounding (model slower than "
                                    "the cloud rate)")

    def _on_command(self, msg) -> None:
        result = self.core.set_command(msg.data)
        if result is not None:
            self.publish(result)

    def _on_set_parameters(self, parameters) -> SetParametersResult:
        """A run-time parameter set (all of it or nothing): read-only ones are refused; the values are
        validated by GrounderParams (the start-up rules) and swapped into the core at once."""
        changes = {}
        for parameter in parameters:
            spec = PARAMETERS.get(parameter.name)
            if spec is None:  # rclpy's own (use_sim_time)
                continue
            if spec.read_only:
                return SetParametersResult(successful=False, reason=READ_ONLY_REASON.format(name=parameter.name))
            value = parameter.value
            changes[parameter.name] = list(value) if parameter.name in ("lidar_to_camera", "lidar_to_base") else value
        if not changes:
            return SetParametersResult(successful=True)
        old_period = self.core.params.drop_report_period
        try:
            params = self.core.update_params(**changes)
        except ParameterError as e:
            self.get_logger().warning(f"parameter set refused: {e}")
            return SetParametersResult(successful=False, reason=str(e))
        if params.drop_report_period != old_period:
            self.destroy_timer(self._drop_timer)
            self._drop_timer = self.create_timer(params.drop_report_period, self._report_drops)
        shown = {k: ("unset" if k in ("lidar_to_camera", "lidar_to_base") and getattr(params, k) is None else v)
                 for k, v in changes.items()}
        self.get_logger().info("parameters set: " + ", ".join(f"{k} {v}" for k, v in shown.items()))
        return SetParametersResult(successful=True)

    def _report_drops(self) -> None:
        report = self.core.drops.report()
        if report:
            self.get_logger().info(report)

    # -------------------------------------------------------------- worker thread

    def _work(self) -> None:
        while self._running:
            item = self._slot.take(timeout=0.5)
            if item is None:
                continue
            received_at, msg, command = item
            taken_at = time.perf_counter()
            waited_ms = 1e3 * (taken_at - received_at)
            try:
                result = self.core.ground(msg, command)
            except Exception as e:  # noqa: BLE001 - a model failure on one cloud must not kill the node
                self.core.drops.add("model_error")
                self.get_logger().error(f"grounding failed on a cloud: {type(e).__name__}: {e}")
                continue
            if result is not None and self._running:
                result.timings_ms["wait_ms"] = waited_ms  # time in the slot while the model was busy
                self.publish(result)
                self._grounded(result, received_at, taken_at)

    # -------------------------------------------------------------- diagnostics

    def _init_diagnostics(self) -> None:
        """``/diagnostics`` (once a second) and ``grounding/processing_time_ms`` (per grounded cloud); the
        counting and the levels are lidar_grounding_ros.diagnostics.GroundingStats (ROS-free)."""
        from diagnostic_msgs.msg import DiagnosticArray
        from std_msgs.msg import Float64

        self._float64 = Float64
        backend = self.get_parameter("backend").value if self.has_parameter("backend") else "torch"
        self.stats = diagnostics.GroundingStats(self.core.drops, backend=backend,
                                                model_path=self.get_parameter("model_path").value,
                                                front_camera_filter=self.core.front_camera_filter)
        self.diagnostics_pub = self.create_publisher(DiagnosticArray, "/diagnostics", DIAGNOSTICS_QOS)
        self.processing_time_pub = self.create_publisher(Float64, "grounding/processing_time_ms", DIAGNOSTICS_QOS)
        self._diagnostics_timer = self.create_timer(diagnostics.PERIOD_S, self._publish_diagnostics)

    def _grounded(self, result: Grounding, received_at: float, taken_at: float) -> None:
        done = time.perf_counter()
        processing_ms = 1e3 * (done - taken_at)
        self.processing_time_pub.publish(self._float64(data=processing_ms))
        self.stats.cloud_grounded(1e3 * (done - received_at), processing_ms, result.score,
                                  model_error=result.reason == "non_finite_box", withdrawn=result.is_delete)

    def _publish_diagnostics(self) -> None:
        core = self.core
        report = self.stats.report(command=core.command, camera_info=core.has_camera_info,
                                   lidar_to_camera=core.has_lidar_to_camera)
        self.diagnostics_pub.publish(diagnostics.diagnostic_array(
            report, name=f"{self.get_name()}: {diagnostics.TASK}", hardware_id=self.get_name(),
            stamp=self.get_clock().now().to_msg()))

    def publish(self, result: Grounding) -> None:
        t = self.types
        header = messages.make_header(t, result.stamp_ns, result.frame_id)
        if result.is_delete:
            markers = [messages.delete_marker(t, header), messages.delete_marker(t, header,
                                                                                 marker_id=messages.LABEL_ID)]
        else:
            label = self.core.display_command(result.command)
            timings = {k: round(v, 3) for k, v in result.timings_ms.items() if k.endswith("_ms")}
            markers = [messages.box_marker(t, header, result.box, result.score, result.command, extra=timings),
                       messages.label_marker(t, header, result.box, result.score, label)]
        self.marker_pub.publish(markers[0])
        self.markers_pub.publish(messages.marker_array(t, markers))

    def destroy_node(self):
        self._running = False
        self._slot.close()
        self._worker.join(timeout=5.0)
        return super().destroy_node()


def main(args=None) -> int:
    argv = list(args if args is not None else sys.argv)
    own = argv[1:argv.index("--ros-args")] if "--ros-args" in argv else argv[1:]
    if "-h" in own or "--help" in own:
        print(__doc__)
        return 0
    ensure_ros_env()
    rclpy.init(args=argv)
    node = None
    try:
        node = GrounderNode()
        rclpy.spin(node)
    except (CheckpointError, ParameterError, InvalidParameterTypeException) as e:
        rclpy.logging.get_logger("grounder").fatal(str(e))
        return 2  # bad input, as training.cli.BAD_INPUT (the node's runtime imports no training code)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
