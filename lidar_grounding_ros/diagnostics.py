"""The grounder's health, without ROS: counters in, one diagnostic status (level, message, key-values) out.

The node feeds :class:`GroundingStats` (a cloud received, a cloud grounded with its times and score) and, once
a second, turns it into a :class:`Report` that it publishes as ``diagnostic_msgs/DiagnosticArray`` on
``/diagnostics`` (one status, ``<node name>: grounding``, ``hardware_id`` the node's name). Each report closes a
*period* (the time since the previous one); drops come from the core's :class:`~lidar_grounding_ros.core.DropCounter`.

Levels:

- ``ERROR``: the model failed in the period (drops counted as ``model_error``, or a non-finite box).
- ``WARN``: messages were dropped in the period for a reason other than ``no_command`` / ``command_cleared``
  (``stale``: the model is slower than the cloud rate; ``no_camera_info``, ``bad_cloud``, ...), or clouds are
  arriving for a front-camera-filter checkpoint without camera_info (or without ``lidar_to_camera``), so no
  command could be grounded.
- ``OK``: otherwise, also while idle (no command, or no clouds).

:func:`diagnostic_array` builds the message (it imports ``diagnostic_msgs`` only when called).
"""
from __future__ import annotations

import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

# diagnostic_msgs/DiagnosticStatus levels
OK, WARN, ERROR, STALE = 0, 1, 2, 3
LEVEL_NAMES = {OK: "OK", WARN: "WARN", ERROR: "ERROR", STALE: "STALE"}
TASK = "grounding"                       # the status is named "<node name>: grounding"
PERIOD_S = 1.0                           # the node publishes a report this often
BENIGN_DROPS = frozenset({"no_command", "command_cleared"})  # expected while idle: never a warning
MODEL_ERROR_DROPS = frozenset({"model_error"})
NOT_AVAILABLE = "n/a"                    # a value without data in the period (no cloud grounded)
MAX_SAMPLES = 10_000                     # latencies kept per period (a 1 s period at 20 Hz holds 20)


@dataclass
class Report:
    """One diagnostic status: level (OK/WARN/ERROR), a one-line message, ordered (key, value) strings."""

    level: int
    message: str
    values: list = field(default_factory=list)

    def value(self, key: str) -> str:
        return dict(self.values)[key]


def _short(text: str, limit: int = 200) -> str:
    return text if len(text) <= limit else text[:limit - 1] + "\u2026"


def _ms(values: list, q: float) -> str:
    return f"{float(np.percentile(values, q)):.2f}" if values else NOT_AVAILABLE


class GroundingStats:
    """Counts what the node does between two reports (a period) and since start; thread-safe.

    ``drops`` is the core's DropCounter (anything with ``snapshot() -> Counter`` of totals per reason);
    ``backend``, ``model_path`` and ``front_camera_filter`` are constants of the node, reported as they are.
    """

    def __init__(self, drops, *, backend: str = "torch", model_path: str = "", front_camera_filter: bool = False,
                 clock=time.monotonic):
        self.drops = drops
        self.backend = str(backend)
        self.model_path = str(model_path)
        self.front_camera_filter = bool(front_camera_filter)
        self._clock = clock
        self._lock = threading.Lock()
        self._period_start = clock()
        self._drops_before: Counter = Counter(drops.snapshot())
        self._received = self._grounded = self._model_errors = self._withdrawn = 0
        self._received_total = self._grounded_total = 0
        self._latency_ms: list = []
        self._processing_ms: list = []
        self._last_score: Optional[float] = None

    def cloud_received(self) -> None:
        with self._lock:
            self._received += 1
            self._received_total += 1

    def cloud_grounded(self, latency_ms: float, processing_ms: float, score: float, model_error: bool = False,
                       withdrawn: bool = False) -> None:
        """A cloud went through the model and its result was published. ``latency_ms``: from its arrival to the
        publication; ``processing_ms``: the grounding itself (conversion, filter, model, publication), without
        the wait for the previous cloud; ``model_error``: the model's output was unusable (a non-finite box);
        ``withdrawn``: a DELETE was published instead of a box (score below min_score, or the model error)."""
        with self._lock:
            self._grounded += 1
            self._grounded_total += 1
            self._model_errors += bool(model_error)
            self._withdrawn += bool(withdrawn)
            if len(self._latency_ms) < MAX_SAMPLES:
                self._latency_ms.append(float(latency_ms))
                self._processing_ms.append(float(processing_ms))
            self._last_score = float(score)

    def report(self, command: Optional[str] = None, camera_info: bool = False, lidar_to_camera: bool = False,
               ) -> Report:
        """Close the period: level, message and key-values for it. ``command``: the active one (None: idle);
        ``camera_info`` / ``lidar_to_camera``: whether the core has them (they matter with the front-camera
        filter)."""
        totals = Counter(self.drops.snapshot())
        with self._lock:
            now = self._clock()
            period_s = now - self._period_start
            dropped = totals - self._drops_before
            received, grounded, model_errors = self._received, self._grounded, self._model_errors
            withdrawn = self._withdrawn
            latency, processing, last_score = self._latency_ms, self._processing_ms, self._last_score
            received_total, grounded_total = self._received_total, self._grounded_total
            self._period_start, self._drops_before = now, totals
            self._received = self._grounded = self._model_errors = self._withdrawn = 0
            self._latency_ms, self._processing_ms = [], []

        errors = model_errors + sum(dropped[r] for r in MODEL_ERROR_DROPS)
        warnings = [f"dropped {reason} {count}" for reason, count in sorted(dropped.items())
                    if reason not in BENIGN_DROPS | MODEL_ERROR_DROPS]
        if self.front_camera_filter and received:
            missing = [name for name, present in (("camera_info", camera_info), ("lidar_to_camera", lidar_to_camera))
                       if not present]
            if missing:
                warnings.insert(0, f"no {' and no '.join(missing)} for the front-camera filter: clouds cannot be "
                                   "grounded")
        if errors:
            level = ERROR
            message = f"model errors {errors}" + "".join(f"; {w}" for w in warnings)
        elif warnings:
            level, message = WARN, "; ".join(warnings)
        elif command is None:
            level, message = OK, "idle: no command"
        elif not received:
            level, message = OK, "waiting for clouds"
        else:
            level, message = OK, f"grounding {grounded} of {received} clouds"

        values = [
            ("backend", self.backend),
            ("model path", self.model_path),
            ("active command", _short(command or "")),
            ("front-camera filter", "on" if self.front_camera_filter else "off"),
            ("camera_info", "received" if camera_info else "missing"),
            ("lidar_to_camera", "set" if lidar_to_camera else "missing"),
            ("period s", f"{period_s:.2f}"),
            ("clouds received", str(received)),
            ("clouds grounded", str(grounded)),
            ("boxes withdrawn", str(withdrawn)),
            ("clouds dropped", str(sum(dropped.values()))),
            ("model errors", str(errors)),
        ]
        values += [(f"dropped {reason}", str(dropped[reason])) for reason in sorted(totals)]
        values += [
            ("latency p50 ms", _ms(latency, 50)), ("latency p95 ms", _ms(latency, 95)),
            ("processing time p50 ms", _ms(processing, 50)), ("processing time p95 ms", _ms(processing, 95)),
            ("last score", NOT_AVAILABLE if last_score is None else f"{last_score:.4f}"),
            ("clouds received total", str(received_total)),
            ("clouds grounded total", str(grounded_total)),
        ]
        values += [(f"dropped {reason} total", str(totals[reason])) for reason in sorted(totals)]
        return Report(level, message, values)


def diagnostic_array(report: Report, *, name: str, hardware_id: str, stamp=None):
    """``report`` as a ``diagnostic_msgs/DiagnosticArray`` with one status (rclpy message classes);
    ``stamp``: a builtin_interfaces/Time for the header (the node's clock)."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    status = DiagnosticStatus(level=bytes([report.level]), name=name, message=report.message,
                              hardware_id=hardware_id,
                              values=[KeyValue(key=k, value=v) for k, v in report.values])
    array = DiagnosticArray(status=[status])
    if stamp is not None:
        array.header.stamp = stamp
    return array
