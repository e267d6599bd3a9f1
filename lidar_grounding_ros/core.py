"""The grounder's logic without ROS: commands, clouds, camera data in; boxes out.

The node (``lidar_grounding_ros.node``) is a thin rclpy shell around :class:`GrounderCore`, so all of
this is tested with plain pytest. Messages are read by attribute only (rclpy or rosbags messages, or
anything with the same fields).

Preprocessing equals the offline pipeline (``training.data.nuscenes.Talk2CarDataset``): the same channels
in the same order, the same NaN handling and, when the checkpoint's config has
``data.front_camera_filter``, the very same ``front_camera_mask`` function with the LiDAR -> camera
extrinsic and the latest camera_info. So the node's box for a cloud equals the offline prediction.

Bad input never stops the grounder: each case is logged with what was wrong, the message is dropped
(and counted under a reason in :attr:`GrounderCore.drops`), and the last good state stays in use.
"""
from __future__ import annotations

import logging
import math
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from lidar_grounding_ros.pointcloud2 import DEFAULT_FIELDS, CloudError, cloud_to_array
from models.inputs import GroundingSample, collate, front_camera_mask, paint_points
from models.tracking import TrackParams, Tracker, pose_matrix

REPLACEMENT_CHARACTER = "\ufffd"
# Image encodings the grounder converts to RGB (channels in order, bytes per pixel).
IMAGE_ENCODINGS = {"rgb8": (0, 1, 2), "bgr8": (2, 1, 0), "rgba8": (0, 1, 2), "bgra8": (2, 1, 0), "mono8": (0, 0, 0)}
_IMAGE_CHANNELS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1}


class CheckpointError(RuntimeError):
    """The model directory cannot be loaded (missing, corrupt or mismatched)."""


class ParameterError(ValueError):
    """A node parameter with an unusable value (the node refuses to start)."""


class InputError(ValueError):
    """A message the grounder cannot use; ``reason`` is the drop-counter key."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


@dataclass
class GrounderParams:
    """The node's ROS parameters (see the node's docstring for their meaning).

    The one place their values are checked: at start-up and for every run-time set
    (:meth:`GrounderCore.update_params`); a bad value raises ParameterError naming it.
    """

    min_score: float = 0.0
    image_sync_tolerance: float = 0.05           # seconds
    lidar_to_camera: Optional[Sequence[float]] = None  # 16 floats, row-major LiDAR -> CAM_FRONT
    max_points: int = 300_000
    fields: Sequence[str] = DEFAULT_FIELDS
    drop_report_period: float = 10.0             # seconds between the node's drop reports
    # tracking (models.tracking): the previous box as a prior on the next cloud's heatmap
    track: bool = True
    track_radius_m: float = TrackParams.radius_m
    track_weight: float = TrackParams.weight
    reacquire_score: float = TrackParams.reacquire_score
    lidar_to_base: Optional[Sequence[float]] = None  # 16 floats, row-major LiDAR -> odometry child (base) frame
    odom_sync_tolerance: float = 0.1             # seconds: the odometry pose nearest a cloud, at most this far

    def __post_init__(self):
        self.fields = tuple(self.fields)
        for name in ("x", "y", "z"):
            if name not in self.fields:
                raise ParameterError(f"fields must contain x, y and z, got {list(self.fields)}")
        if len(set(self.fields)) != len(self.fields):
            raise ParameterError(f"fields has duplicates: {list(self.fields)}")
        if self.max_points < 1:
            raise ParameterError(f"max_points must be >= 1, got {self.max_points}")
        if not self.image_sync_tolerance >= 0:  # also NaN
            raise ParameterError(f"image_sync_tolerance must be >= 0 s, got {self.image_sync_tolerance}")
        if math.isnan(self.min_score):
            raise ParameterError("min_score must be a number, got nan")
        if not 0 < self.drop_report_period < math.inf:
            raise ParameterError(f"drop_report_period must be > 0 s and finite, got {self.drop_report_period}")
        if self.lidar_to_camera is not None and len(self.lidar_to_camera) == 0:
            self.lidar_to_camera = None
        if self.lidar_to_camera is not None:
            try:
                self.lidar_to_camera = parse_matrix(self.lidar_to_camera, "lidar_to_camera")
            except ValueError as e:
                raise ParameterError(str(e)) from None
        if not isinstance(self.track, (bool, np.bool_)):
            raise ParameterError(f"track must be true or false, got {self.track!r}")
        self.track = bool(self.track)
        try:
            self.track_params()
        except ValueError as e:
            raise ParameterError(str(e).replace("track parameter radius_m", "track_radius_m")
                                 .replace("track parameter weight", "track_weight")
                                 .replace("track parameter ", "")) from None
        if not 0 <= self.odom_sync_tolerance < math.inf:
            raise ParameterError(f"odom_sync_tolerance must be >= 0 s and finite, got {self.odom_sync_tolerance}")
        if self.lidar_to_base is not None and len(self.lidar_to_base) == 0:
            self.lidar_to_base = None
        if self.lidar_to_base is not None:
            try:
                self.lidar_to_base = parse_matrix(self.lidar_to_base, "lidar_to_base")
            except ValueError as e:
                raise ParameterError(str(e)) from None

    def track_params(self) -> TrackParams:
        """The tracker's settings (models.tracking.TrackParams; ValueError on a bad value)."""
        return replace(TrackParams(), radius_m=self.track_radius_m, weight=self.track_weight,
                       reacquire_score=self.reacquire_score)


def parse_matrix(values, name: str) -> np.ndarray:
    """16 row-major floats (or a 4x4) -> a rigid 4x4 float64 matrix; raises naming ``name``."""
    matrix = np.asarray(values, dtype=np.float64)
    if matrix.size != 16:
        raise ValueError(f"{name} must hold 16 floats (row-major 4x4), got {matrix.size}")
    matrix = matrix.reshape(4, 4)
    if not np.isfinite(matrix).all():
        raise ValueError(f"{name} has non-finite entries")
    if not np.allclose(matrix[3], [0, 0, 0, 1]):
        raise ValueError(f"{name}: the last row must be [0, 0, 0, 1], got {matrix[3].tolist()}")
    rotation = matrix[:3, :3]
    if not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-4):
        raise ValueError(f"{name}: the upper-left 3x3 is not a rotation")
    return matrix


@dataclass
class Grounding:
    """What the node publishes for one cloud, or a DELETE (``box`` None) with the reason."""

    stamp_ns: int
    frame_id: str
    command: str
    box: Optional[np.ndarray] = None   # (7,) [x, y, z, w, l, h, yaw], LiDAR frame
    score: float = float("nan")
    reason: str = ""                    # why a DELETE ("cleared", "low_score")
    timings_ms: dict = field(default_factory=dict)

    @property
    def is_delete(self) -> bool:
        return self.box is None


class LatestSlot:
    """A one-element mailbox: ``put`` replaces what was not taken yet, so nothing ever queues."""

    def __init__(self):
        self._item = None
        self._cond = threading.Condition()
        self._closed = False

    def put(self, item) -> bool:
        """Store ``item``; True when it replaced (dropped) an item that was never taken."""
        with self._cond:
            replaced = self._item is not None
            self._item = item
            self._cond.notify()
            return replaced

    def take(self, timeout: float | None = None):
        """The newest item (and empty the slot), or None on timeout / close."""
        with self._cond:
            if self._item is None and not self._closed:
                self._cond.wait(timeout)
            item, self._item = self._item, None
            return item

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()


class DropCounter:
    """Dropped messages per reason; ``report()`` says what changed since the last report."""

    def __init__(self):
        self.total: Counter = Counter()
        self._reported: Counter = Counter()
        self._lock = threading.Lock()

    def add(self, reason: str) -> None:
        with self._lock:
            self.total[reason] += 1

    def snapshot(self) -> Counter:
        """A copy of the totals per reason (safe while other threads add)."""
        with self._lock:
            return Counter(self.total)

    def report(self) -> Optional[str]:
        with self._lock:
            new = self.total - self._reported
            self._reported = Counter(self.total)
        if not new:
            return None
        return "dropped since last report: " + ", ".join(f"{k} {v}" for k, v in sorted(new.items())) + \
            " (totals: " + ", ".join(f"{k} {v}" for k, v in sorted(self.total.items())) + ")"


def decode_command(data) -> str:
    """The command text of a std_msgs/String payload (str from rclpy, or raw bytes).

    rclpy decodes the wire bytes with errors="replace", so invalid UTF-8 arrives as U+FFFD: such a
    command is rejected rather than grounded with garbled words.
    """
    if isinstance(data, (bytes, bytearray, memoryview)):
        try:
            data = bytes(data).decode("utf-8")
        except UnicodeDecodeError as e:
            raise InputError("bad_command", f"command is not valid UTF-8 ({e}); dropped") from None
    if not isinstance(data, str):
        raise InputError("bad_command", f"command must be text, got {type(data).__name__}")
    if REPLACEMENT_CHARACTER in data:
        raise InputError("bad_command", "command is not valid UTF-8 (it holds U+FFFD, rclpy's replacement for "
                                        f"undecodable bytes): {data[:80]!r}; dropped")
    return data


def image_to_rgb(msg) -> np.ndarray:
    """A sensor_msgs/Image (rgb8, bgr8, rgba8, bgra8, mono8) as uint8 (H, W, 3) RGB, vectorised."""
    encoding = str(msg.encoding).lower()
    if encoding not in IMAGE_ENCODINGS:
        raise InputError("bad_image", f"image encoding {msg.encoding!r} is not supported "
                                      f"(use one of {sorted(IMAGE_ENCODINGS)}); image dropped")
    channels = _IMAGE_CHANNELS[encoding]
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.frombuffer(msg.data, dtype=np.uint8)
    if height <= 0 or width <= 0 or step < width * channels or data.size < step * height:
        raise InputError("bad_image", f"image {width}x{height} {encoding} with step {step} and {data.size} bytes "
                                      f"is inconsistent (needs step >= {width * channels}, {step * height} bytes)")
    pixels = np.ndarray((height, width, channels), dtype=np.uint8, buffer=data, strides=(step, channels, 1))
    return np.ascontiguousarray(pixels[..., list(IMAGE_ENCODINGS[encoding])])


def _stamp_ns(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


@dataclass
class CameraInfo:
    intrinsic: np.ndarray  # (3, 3)
    width: int
    height: int
    stamp_ns: int


def camera_info_from_msg(msg) -> CameraInfo:
    k = np.asarray(msg.k, dtype=np.float64).reshape(-1)
    if k.size != 9 or not np.isfinite(k).all() or k[0] <= 0 or k[4] <= 0 or k[8] != 1:
        raise InputError("bad_camera_info", f"camera_info K {k.tolist()} is not a pinhole matrix; dropped")
    if int(msg.width) <= 0 or int(msg.height) <= 0:
        raise InputError("bad_camera_info", f"camera_info size {msg.width}x{msg.height} is empty; dropped")
    return CameraInfo(k.reshape(3, 3), int(msg.width), int(msg.height), _stamp_ns(msg.header))


def odometry_pose(msg) -> np.ndarray:
    """A nav_msgs/Odometry's pose (header frame <- child frame) as a 4x4 float64; InputError when unusable."""
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    values = [float(v) for v in (p.x, p.y, p.z, q.w, q.x, q.y, q.z)]
    try:
        if not all(math.isfinite(v) for v in values):
            raise ValueError("non-finite entries")
        return pose_matrix(values[:3], values[3:])
    except ValueError as e:
        raise InputError("bad_odometry", f"odometry pose {values} is unusable ({e}); dropped") from None


def subsample(points: np.ndarray, max_points: int) -> np.ndarray:
    """Evenly spaced points in their original order: deterministic, keeps the scan's coverage."""
    n = points.shape[0]
    if n <= max_points:
        return points
    return points[(np.arange(max_points, dtype=np.int64) * n) // max_points]


class GrounderCore:
    """Holds the active command and camera state; grounds one cloud at a time (thread-safe)."""

    def __init__(self, model, config: dict, params: GrounderParams | None = None, device: str = "cpu",
                 logger=None):
        from models.backends import as_backend

        # one backend object grounds (models.backends: torch, onnxruntime, openvino): head maps from it, decoded by
        # the one shared CenterGridCoder.decode_grounding; a torch MSSG given here is wrapped in TorchBackend
        self.backend = as_backend(model, config, device)
        self.model = model
        self.model_coder = self.backend.coder
        self._text_cache: dict = {}  # command -> the backend's TextFeatures (computed when the command arrives)
        self.config = config
        self.params = params or GrounderParams()
        self.device = device
        self.log = logger or logging.getLogger("lidar_grounding_ros")
        data_cfg = config.get("data", {}) if isinstance(config, dict) else {}
        self.front_camera_filter = bool(data_cfg.get("front_camera_filter", True))
        # an image branch (MSSG + Img) reads images; data.load_image says the same for other image models
        self.image_in_batch = self.backend.uses_image or bool(data_cfg.get("load_image", False))
        # data.paint_points: each point carries the camera's colour (models.inputs.paint_points), as offline
        self.paint_points = bool(data_cfg.get("paint_points", False))
        self.uses_image = self.image_in_batch or self.paint_points
        self.n_sweeps = int(data_cfg.get("n_sweeps", 0))
        self.drops = DropCounter()
        self._lock = threading.Lock()
        self._command: Optional[str] = None
        self._camera: Optional[CameraInfo] = None
        self._lidar_to_camera = self.params.lidar_to_camera
        self._images: deque = deque(maxlen=32)
        self._last_header = (0, "")
        self._warned: set = set()
        self._last_log: dict = {}
        # tracking state (models.tracking): one Tracker for the standing command, reset by every command message
        self._tracker = Tracker(self.model_coder, self.params.track_params()) if self.model_coder is not None else None
        self._track_generation = 0
        self._odometry: deque = deque(maxlen=400)  # (stamp ns, odom <- base 4x4)
        self._lidar_to_base = self.params.lidar_to_base
        if self.n_sweeps:
            self._once("sweeps", "warning", f"the checkpoint was trained with n_sweeps={self.n_sweeps}; the node "
                       "feeds single sweeps with a zero time-lag channel (no TF for motion compensation)")

    # ------------------------------------------------------------------ construction

    @classmethod
    def from_checkpoint(cls, model_path, device: str = "cpu", params: GrounderParams | None = None, logger=None,
                        backend: str = "torch", num_threads: int = 0):
        """Load ``model_path`` (a checkpoint: config.json + model.safetensors; for the exported backends also an
        exported folder) on ``backend`` (models.backends: torch | onnxruntime | openvino; a checkpoint is exported
        once into a cache folder beside it); CheckpointError names what is wrong."""
        from models.backends import load_backend

        if not model_path:
            raise CheckpointError("parameter model_path is empty: pass a checkpoint directory "
                                  "(config.json + model.safetensors), e.g. -p model_path:=runs/mssg/model")
        path = Path(model_path).expanduser()
        log = logger or logging.getLogger("lidar_grounding_ros")
        try:
            runner = load_backend(path, backend, device=device, threads=num_threads, log=log.info)
        except Exception as e:  # noqa: BLE001 - any failure to load is reported the same way
            raise CheckpointError(f"cannot load the checkpoint {path} on backend {backend}: {e}") from e
        return cls(getattr(runner, "model", None) or runner, runner.config, params, device=device, logger=logger)

    def update_params(self, **changes) -> GrounderParams:
        """Apply run-time parameter changes (GrounderParams field -> new value) all at once.

        The new set is validated by GrounderParams, as at start-up; a ParameterError leaves every value
        as it was. Swapped under the lock, so a cloud being grounded sees either the old or the new set.
        A new ``lidar_to_camera`` replaces the extrinsic in use (also one from the topic; an empty one
        unsets it); the topic's next message overrides it again.
        """
        from dataclasses import fields, replace

        unknown = sorted(set(changes) - {f.name for f in fields(GrounderParams)})
        if unknown:
            raise ParameterError(f"unknown parameter(s) {unknown}")
        with self._lock:
            params = replace(self.params, **changes)
            self.params = params
            if "lidar_to_camera" in changes:
                self._lidar_to_camera = params.lidar_to_camera
            if "lidar_to_base" in changes:
                self._lidar_to_base = params.lidar_to_base
            if self._tracker is not None:
                self._tracker.params = params.track_params()
                if not params.track:
                    self._tracker.reset()
        return params

    def warm_up(self) -> float:
        """One prediction on a synthetic cloud, so the first real cloud is not slowed by lazy
        initialisation (allocator, kernels, tokenizer caches); returns its duration in ms."""
        rng = np.random.default_rng(0)
        points = np.concatenate([rng.uniform(-30, 30, (4096, 2)), rng.uniform(-2, 2, (4096, 1)),
                                 rng.uniform(0, 255, (4096, 1)), rng.integers(0, 32, (4096, 1))], axis=1)
        if self.n_sweeps:
            points = np.concatenate([points, np.zeros((len(points), 1))], axis=1)
        if self.paint_points:
            points = self._paint(points, {})  # black, as without an image
        image_inputs = {}
        if self.image_in_batch:  # a grey nuScenes-sized frame, camera looking along +y, so the encoder warms up too
            image_inputs = {"image": np.full((900, 1600, 3), 128, np.uint8),
                            "cam_intrinsic": np.array([[1266.0, 0, 800], [0, 1266.0, 450], [0, 0, 1]]),
                            "lidar2cam": np.array([[1.0, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]])}
        start = time.perf_counter()
        batch = collate([GroundingSample(command_token="warm-up", command="the car in front",
                                         points=points.astype(np.float32), **image_inputs)], device=self.device)
        self.model_coder.decode_grounding(self.backend.head_maps(batch, self.backend.encode_text(batch["commands"])))
        return 1e3 * (time.perf_counter() - start)

    def text_features(self, command: str):
        """The backend's text features of ``command``: computed once (when the command arrives) and reused for
        every cloud until it changes; the last few commands stay cached (a cloud carries the command active
        when it arrived, which may be the previous one)."""
        with self._lock:
            cached = self._text_cache.get(command)
        if cached is not None:
            return cached
        text = self.backend.encode_text([command])
        with self._lock:
            self._text_cache[command] = text
            while len(self._text_cache) > 4:
                self._text_cache.pop(next(iter(self._text_cache)))
        return text

    # ------------------------------------------------------------------ logging helpers

    def _emit(self, level: str, message: str) -> None:
        # One call site per level: rclpy's logger raises when one call site logs at another severity
        # (e.g. the low_score info, then the max_points warning, once min_score is set at run time).
        if level == "debug":
            self.log.debug(message)
        elif level == "info":
            self.log.info(message)
        elif level == "warning":
            self.log.warning(message)
        else:
            self.log.error(message)

    def _once(self, key: str, level: str, message: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            self._emit(level, message)

    def _throttled(self, key: str, level: str, message: str, period_s: float = 5.0) -> None:
        now = time.monotonic()
        if now - self._last_log.get(key, -math.inf) >= period_s:
            self._last_log[key] = now
            self._emit(level, message)

    def drop(self, error: InputError) -> None:
        """Count and log one dropped message."""
        self.drops.add(error.reason)
        self._throttled(error.reason + str(error)[:40], "warning", str(error), period_s=2.0)

    # ------------------------------------------------------------------ inputs

    @property
    def command(self) -> Optional[str]:
        return self._command

    @property
    def has_camera_info(self) -> bool:
        """Whether a valid camera_info has arrived (needed by the front-camera filter)."""
        return self._camera is not None

    @property
    def has_lidar_to_camera(self) -> bool:
        """Whether the LiDAR -> camera extrinsic is known (parameter or topic)."""
        return self._lidar_to_camera is not None

    def set_command(self, data) -> Optional[Grounding]:
        """A new command (str or bytes). Returns a DELETE when the command clears the box, else None."""
        try:
            text = decode_command(data)
        except InputError as e:
            self.drop(e)
            return None
        if not text.strip():
            with self._lock:
                had = self._command is not None
                self._command = None
                self._reset_track()
                stamp, frame = self._last_header
            self.log.info("empty command: grounding stopped" + ("" if had else " (none was active)"))
            return Grounding(stamp, frame, "", reason="cleared")
        self._check_length(text)
        try:
            self.text_features(text)  # the text encoder runs here, once per command, not once per cloud
        except Exception as e:  # noqa: BLE001 - reported; ground() tries again and counts a model error
            self.log.error(f"text encoder failed on the command: {type(e).__name__}: {e}")
        with self._lock:
            self._command = text
            self._reset_track()
        self.log.info(f"command: {self.short(text)!r}")
        return None

    def _reset_track(self) -> None:
        """A new command message (even with the same text) or an empty one: the track starts over (under _lock)."""
        self._track_generation += 1
        if self._tracker is not None:
            self._tracker.reset()

    def _check_length(self, text: str) -> None:
        """Warn when the tokenizer will truncate (the model reads the text as offline, truncated alike)."""
        tokenizer = getattr(self.backend, "tokenizer", None)
        max_length = getattr(self.backend, "max_length", None)
        if tokenizer is None or max_length is None:
            return
        kept = self.tokenizer_prefix(text)
        if len(kept) < len(text.rstrip()):
            self.log.warning(f"command of {len(text)} characters exceeds the text encoder's {max_length} tokens: "
                             f"the model reads only {self.short(kept)!r}")

    def tokenizer_prefix(self, text: str) -> str:
        """The part of ``text`` the model's tokenizer keeps after truncation to ``max_length`` tokens."""
        tokenizer = self.backend.tokenizer
        max_length = self.backend.max_length
        try:
            encoded = tokenizer(text, truncation=True, max_length=max_length, return_offsets_mapping=True)
        except (NotImplementedError, TypeError, ValueError):  # slow tokenizers have no offsets
            return text
        ends = [end for start, end in encoded["offset_mapping"] if end > start]
        return text[:max(ends)] if ends else ""

    def display_command(self, text: str, limit: int = 80) -> str:
        """What the model reads of ``text`` (tokenizer truncation), shortened for a label or a log line."""
        if getattr(self.backend, "tokenizer", None) is not None:
            text = self.tokenizer_prefix(text)
        return self.short(text, limit)

    @staticmethod
    def short(text: str, limit: int = 120) -> str:
        return text if len(text) <= limit else text[:limit - 1] + "\u2026"

    def set_camera_info(self, msg) -> None:
        try:
            info = camera_info_from_msg(msg)
        except InputError as e:
            self.drop(e)
            return
        with self._lock:
            first = self._camera is None
            self._camera = info
        if first:
            self.log.info(f"camera_info: {info.width}x{info.height}, fx {info.intrinsic[0, 0]:.1f}")

    def set_lidar_to_camera(self, values) -> None:
        """Override the ``lidar_to_camera`` parameter (e.g. from a bag's per-frame extrinsic topic)."""
        try:
            matrix = parse_matrix(values, "lidar_to_camera")
        except ValueError as e:
            self.drop(InputError("bad_extrinsic", f"{e}; dropped"))
            return
        with self._lock:
            self._lidar_to_camera = matrix

    def set_lidar_to_base(self, values) -> None:
        """Override the ``lidar_to_base`` parameter (e.g. from a bag's ``/LIDAR_TOP/lidar_to_base``)."""
        try:
            matrix = parse_matrix(values, "lidar_to_base")
        except ValueError as e:
            self.drop(InputError("bad_extrinsic", f"{e}; dropped"))
            return
        with self._lock:
            self._lidar_to_base = matrix

    def add_odometry(self, msg) -> None:
        """Keep a nav_msgs/Odometry pose (odom <- base, its header stamp) for the tracker's ego motion."""
        try:
            pose = odometry_pose(msg)
        except InputError as e:
            self.drop(e)
            return
        with self._lock:
            self._odometry.append((_stamp_ns(msg.header), pose))

    def lidar_pose(self, stamp_ns: int) -> Optional[np.ndarray]:
        """odom <- LiDAR at a cloud's stamp: the odometry pose nearest in time (within odom_sync_tolerance) x
        lidar_to_base; None without either."""
        tolerance_ns = self.params.odom_sync_tolerance * 1e9
        with self._lock:
            lidar_to_base, candidates = self._lidar_to_base, list(self._odometry)
        if lidar_to_base is None or not candidates:
            return None
        stamp, pose = min(candidates, key=lambda item: abs(item[0] - stamp_ns))
        return pose @ lidar_to_base if abs(stamp - stamp_ns) <= tolerance_ns else None

    def add_image(self, msg) -> None:
        """Keep an Image for time sync; validated now, converted only when the model uses it."""
        with self._lock:
            has_camera = self._camera is not None
        try:
            if not has_camera:
                raise InputError("image_without_camera_info", "image without camera_info (no CameraInfo received "
                                 "yet, so it cannot be projected); image dropped")
            encoding = str(msg.encoding).lower()
            if encoding not in IMAGE_ENCODINGS:
                raise InputError("bad_image", f"image encoding {msg.encoding!r} is not supported "
                                              f"(use one of {sorted(IMAGE_ENCODINGS)}); image dropped")
        except InputError as e:
            self.drop(e)
            return
        with self._lock:
            self._images.append((_stamp_ns(msg.header), msg))

    def nearest_image(self, stamp_ns: int):
        """The buffered Image nearest in time to ``stamp_ns`` within image_sync_tolerance, or None."""
        tolerance_ns = self.params.image_sync_tolerance * 1e9  # one read: update_params swaps params
        with self._lock:
            candidates = list(self._images)
        if not candidates:
            return None
        stamp, msg = min(candidates, key=lambda item: abs(item[0] - stamp_ns))
        return msg if abs(stamp - stamp_ns) <= tolerance_ns else None

    # ------------------------------------------------------------------ grounding

    def points_from_cloud(self, msg) -> np.ndarray:
        """Cloud -> the model's input points, exactly as the offline loader makes them. Raises InputError."""
        params = self.params  # one snapshot per cloud: update_params may swap them meanwhile
        try:
            points = cloud_to_array(msg, params.fields, missing="zeros")
        except CloudError as e:
            raise InputError("bad_cloud", f"cloud dropped: {e}") from None
        lacking = [f for f in params.fields if f not in {pf.name for pf in msg.fields}]
        if lacking:
            self._once("lacking" + ",".join(lacking), "warning",
                       f"clouds lack {lacking}: those channels are zeros (fields: {list(params.fields)})")
        total = int(msg.width) * int(msg.height)
        if points.shape[0] == 0:
            reason = "empty cloud" if total == 0 else f"all {total} points are NaN/Inf"
            raise InputError("empty_cloud", f"cloud dropped: {reason}")
        if points.shape[0] < total:
            self._throttled("nan", "debug", f"dropped {total - points.shape[0]} NaN/Inf points of {total}")
        if self.front_camera_filter:
            points = np.compress(self._frustum_mask(points), points, axis=0)  # = points[mask], 6x faster
            if points.shape[0] == 0:
                raise InputError("empty_cloud", "cloud dropped: no point lies in the front camera's view")
        if points.shape[0] > params.max_points:
            self._throttled("max_points", "warning", f"cloud has {points.shape[0]} points (after filtering), more "
                            f"than max_points={params.max_points}: subsampled evenly")
            points = subsample(points, params.max_points)
        if self.n_sweeps:
            points = np.concatenate([points, np.zeros((points.shape[0], 1), np.float32)], axis=1)
        return points if points.flags.writeable else points.copy()

    def _frustum_mask(self, points: np.ndarray) -> np.ndarray:
        with self._lock:
            camera, lidar_to_camera = self._camera, self._lidar_to_camera
        if camera is None:
            raise InputError("no_camera_info", "cloud dropped: the checkpoint uses the front-camera filter "
                             "(data.front_camera_filter) and no camera_info has arrived yet")
        if lidar_to_camera is None:
            raise InputError("no_extrinsic", "cloud dropped: the checkpoint uses the front-camera filter and the "
                             "lidar_to_camera parameter (16 floats, row-major LiDAR -> camera) is not set")
        return front_camera_mask(points, lidar_to_camera, camera.intrinsic, (camera.width, camera.height))

    def _image_inputs(self, stamp_ns: int) -> dict:
        """Camera inputs for a GroundingSample (image branch, painting): the Image nearest in time (within image_sync_tolerance),
        the latest camera_info and the LiDAR -> camera extrinsic; ``aug`` stays the identity. Without them
        the sample carries no image: the model's image BEV map is zeros, painted points are black (logged once)."""
        if not self.uses_image:
            return {}
        with self._lock:
            camera, lidar_to_camera = self._camera, self._lidar_to_camera
        if camera is None or lidar_to_camera is None:
            self._once("no_camera", "warning", f"the checkpoint reads the camera but camera_info or lidar_to_camera "
                       f"is missing: grounding with {self._without_image} (logged once)")
            return {}
        msg = self.nearest_image(stamp_ns)
        image = None
        if msg is not None:
            try:
                image = image_to_rgb(msg)
            except InputError as e:
                self.drop(e)
        if image is None:
            self._once("no_image", "warning", f"no image within {self.params.image_sync_tolerance} s of a cloud: "
                       f"grounding with {self._without_image} (logged once)")
            return {}
        return {"image": image, "cam_intrinsic": camera.intrinsic, "lidar2cam": lidar_to_camera}

    @property
    def _without_image(self) -> str:
        return "a zero image BEV map" if self.image_in_batch else "black painted points"

    def _paint(self, points: np.ndarray, image_inputs: dict) -> np.ndarray:
        """The camera's colour on each point, the offline loader's very function; black without an image (the
        _image_inputs warning says why)."""
        with self._lock:
            camera, lidar_to_camera = self._camera, self._lidar_to_camera
        if camera is None or lidar_to_camera is None:
            return paint_points(points, None, np.eye(4), np.eye(3), (1, 1))
        return paint_points(points, image_inputs.get("image"), lidar_to_camera, camera.intrinsic,
                            (camera.width, camera.height))

    def _predict(self, batch: dict, stamp_ns: int, command: str) -> tuple[np.ndarray, float, float]:
        """(box, score, track ms) of one cloud. With ``track`` on (and a heatmap model) the head maps are decoded
        by the standing command's Tracker (models.tracking: prior from the previous box, moved by the ego
        motion when odometry and lidar_to_base are there, else in the sensor frame; re-acquire below
        reacquire_score); otherwise a fresh argmax."""
        import torch

        params = self.params
        if params.track and self._tracker is None:
            self._once("track_unsupported", "warning", f"track is on but {type(self.model).__name__} has no "
                       "grounding heatmap to put a prior on: every cloud is grounded afresh (logged once)")
        with self._lock:
            generation = self._track_generation
            tracking = params.track and self._tracker is not None and command == self._command
        with torch.inference_mode():
            maps = self.backend.head_maps(batch, self.text_features(command))
        if not tracking:
            out = self.model_coder.decode_grounding(maps)
            return out["boxes"][0].detach().cpu().numpy().astype(np.float64), float(out["scores"][0]), 0.0
        started = time.perf_counter()
        pose = self.lidar_pose(stamp_ns)
        with self._lock:
            if generation != self._track_generation:  # a new command arrived meanwhile: its track starts clean
                tracker = Tracker(self._tracker.coder, self._tracker.params)
            else:
                tracker = self._tracker
            had_track = tracker.active
            # the tracker's prior, the one shared decode (model time, as without tracking), the tracker's decision
            bonus = tracker.prior(maps, stamp_ns, pose)
            decode_started = time.perf_counter()
            decoded = self.model_coder.decode_grounding(maps, None if bonus is None else bonus[None])
            decode_s = time.perf_counter() - decode_started
            step = tracker.observe(maps, decoded, stamp_ns, pose)
        if had_track and not step.ego_motion:
            self._once("track_sensor_frame", "warning",
                       "tracking without ego motion: " + ("lidar_to_base is not set" if self._lidar_to_base is None
                                                          else f"no odometry within {params.odom_sync_tolerance} s "
                                                               "of the cloud") +
                       "; the prior stays in the sensor frame with a "
                       f"{tracker.params.sensor_frame_radius_scale:g}x wider radius (logged once)")
        if step.mode == "reacquired":
            why = (f"the tracked object's score {step.tracked_score:.3f} < reacquire_score "
                   f"{tracker.params.reacquire_score}" if step.tracked_score < tracker.params.reacquire_score
                   else "an object far from the track outweighed the prior")
            self._throttled("reacquired", "info", f"track re-acquired: {why}")
        return step.box, step.score, 1e3 * (time.perf_counter() - started - decode_s)

    def ground(self, msg, command: Optional[str] = None) -> Optional[Grounding]:
        """Ground a command in one PointCloud2; None when there is nothing to publish.

        ``command`` is the one that was active when the cloud arrived (the node snapshots it, so the
        pairing of cloud and command does not depend on how long the cloud waited); by default the
        active one. Nothing is grounded once the command has been cleared.
        """
        start = time.perf_counter()
        stamp_ns, frame_id = _stamp_ns(msg.header), str(msg.header.frame_id)
        with self._lock:
            self._last_header = (stamp_ns, frame_id)
            command = self._command if command is None or self._command is None else command
        if command is None:
            self.drops.add("no_command")
            self._throttled("no_command", "info", "cloud received but no command is active: waiting for one")
            return None
        try:
            points = self.points_from_cloud(msg)
            image_inputs = self._image_inputs(stamp_ns)
        except InputError as e:
            self.drop(e)
            return None
        if self.paint_points:
            points = self._paint(points, image_inputs)
            if not self.image_in_batch:
                image_inputs = {}
        prepared = time.perf_counter()
        sample = GroundingSample(command_token=f"ros:{stamp_ns}", command=command, points=points,
                                 timestamp=stamp_ns // 1000, **image_inputs)
        box, score, track_ms = self._predict(collate([sample], device=self.device), stamp_ns, command)
        done = time.perf_counter()
        with self._lock:
            cleared = self._command is None
        if cleared:  # an empty command arrived while the model ran: its DELETE must stay the last word
            self.drops.add("command_cleared")
            return None
        timings = {"preprocess_ms": 1e3 * (prepared - start), "model_ms": 1e3 * (done - prepared) - track_ms,
                   "points": int(points.shape[0])}
        if track_ms:
            timings["track_ms"] = track_ms  # prior + decision (+ a re-acquire's decode): overhead, not model_ms
        min_score = self.params.min_score
        if not (score >= min_score):
            self._throttled("low_score", "info", f"score {score:.3f} < min_score {min_score}: "
                            f"box withdrawn (DELETE) for {self.short(command, 60)!r}")
            return Grounding(stamp_ns, frame_id, command, score=score, reason="low_score", timings_ms=timings)
        if not np.isfinite(box).all():
            self.log.error(f"the model returned a non-finite box {box.tolist()}; DELETE published")
            return Grounding(stamp_ns, frame_id, command, score=score, reason="non_finite_box", timings_ms=timings)
        return Grounding(stamp_ns, frame_id, command, box=box, score=score, timings_ms=timings)
