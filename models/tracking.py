"""Standing commands that track: the previous box becomes a prior on the next cloud's heatmap.

One command is grounded on a sequence of clouds (the node's standing command, or the keyframes of a
scene offline). Without a prior every cloud is a fresh argmax, so the box may jump from the referred
van to another one between two clouds. :class:`Tracker` keeps the last chosen box and turns it into a
``logit_bonus`` (H, W) for ``CenterGridCoder.decode_grounding``, so it applies to every backend that
gives head maps (torch, exported ones):

1. **Predict.** The last box centre (plus its velocity x dt, once two consecutive clouds tracked it) is
   moved into the new cloud's LiDAR frame by the ego motion between the two clouds,
   ``inv(pose_new) @ pose_old`` with ``pose`` = world <- LiDAR (offline: the nuScenes ego pose x the
   LIDAR_TOP calibration; the node: ``nav_msgs/Odometry`` x ``lidar_to_base``). Without poses the prior
   stays in the sensor frame and the radius is ``sensor_frame_radius_scale`` times wider.
2. **Prior.** ``bonus = weight * exp(-d^2 / (2 sigma^2))`` over the cell centres, ``d`` the distance to the
   predicted centre, ``sigma = radius_m + speed_sigma * dt`` (``unknown_speed_sigma`` before a velocity
   is known); cells farther than ``max_speed_mps * dt + 3 sigma`` (a jump no plausible object speed
   explains) get ``-jump_penalty * weight``, and so do the cells that are no local maximum (3 x 3) of the
   heatmap (``peaks_only``): the prior chooses among the objects the model sees, it never makes a box
   where the model sees none.
3. **Decide.** The prior's argmax is the tracked object. Its **score** is the model's own probability of
   that cell (the softmax of the heatmap logits *without* the prior, the scale of the node's
   ``min_score``). Below ``reacquire_score`` the track is given up and the fresh argmax is taken (an
   explicit re-acquire), which starts the track anew from that box; so does a prior's argmax farther
   than 3 sigma from the prediction (an object so much stronger that it outweighed the prior).
4. **Update.** The chosen box becomes the last box; the velocity is the smoothed displacement between
   two tracked boxes (``velocity_smoothing``), capped at ``max_speed_mps``.

``Tracker.reset()`` starts over (a new command, even with the same text). The module is ROS-free and
needs only torch and numpy: the node's core and ``training.evaluate_temporal`` run the same code, so a
replayed bag gives the offline boxes.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Optional

import numpy as np
import torch

from models.heads import cell_centers

FRESH, TRACKED, REACQUIRED = "fresh", "tracked", "reacquired"


@dataclass(frozen=True)
class TrackParams:
    """How strongly the last box pulls the next one (see the module docstring). ``ValueError`` names a bad
    value. The first four are the node's run-time parameters ``track_radius_m``, ``track_weight``,
    ``reacquire_score`` (``track`` switches the tracker on and off)."""

    radius_m: float = 3.0                  # sigma of the Gaussian prior at dt = 0, m
    weight: float = 6.0                    # logit bonus at the predicted centre
    reacquire_score: float = 0.005         # the tracked cell's own probability below it: re-acquire
    max_speed_mps: float = 25.0            # an object moving faster than this is not the tracked one
    jump_penalty: float = 1.0              # x weight: the logit penalty beyond the plausible-jump gate
    speed_sigma: float = 2.0               # m/s: sigma grows with dt once a velocity is known
    unknown_speed_sigma: float = 6.0       # m/s: ... and before (the first cloud after the command)
    sensor_frame_radius_scale: float = 2.0  # no ego motion (no odometry): sigma this much wider
    velocity_smoothing: float = 0.5        # weight of the newest displacement in the velocity estimate
    max_dt_s: float = 2.0                  # a longer gap between two clouds: no prior (re-acquire)
    peaks_only: bool = True                # the prior picks among the heatmap's local maxima (3x3) only

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "peaks_only":
                if not isinstance(value, bool):
                    raise ValueError(f"track parameter peaks_only must be true or false, got {value!r}")
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"track parameter {f.name} must be a finite number, got {value!r}")
        for name in ("radius_m", "max_speed_mps", "sensor_frame_radius_scale", "max_dt_s"):
            if getattr(self, name) <= 0:
                raise ValueError(f"track parameter {name} must be > 0, got {getattr(self, name)}")
        for name in ("weight", "jump_penalty", "speed_sigma", "unknown_speed_sigma"):
            if getattr(self, name) < 0:
                raise ValueError(f"track parameter {name} must be >= 0, got {getattr(self, name)}")
        if not 0 <= self.reacquire_score <= 1:
            raise ValueError(f"track parameter reacquire_score must be in [0, 1], got {self.reacquire_score}")
        if not 0 < self.velocity_smoothing <= 1:
            raise ValueError(f"track parameter velocity_smoothing must be in (0, 1], got {self.velocity_smoothing}")


# ---------------------------------------------------------------------------------------------- poses


def quaternion_matrix(w: float, x: float, y: float, z: float) -> np.ndarray:
    """Unit quaternion (w, x, y, z; normalised here) -> 3x3 rotation, float64 (no pyquaternion/tf2 at run time)."""
    q = np.array([w, x, y, z], dtype=np.float64)
    norm = float(np.linalg.norm(q))
    if not math.isfinite(norm) or norm < 1e-9:
        raise ValueError(f"quaternion {q.tolist()} has no rotation (zero or non-finite)")
    w, x, y, z = q / norm
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def pose_matrix(translation, rotation_wxyz) -> np.ndarray:
    """4x4 float64 parent <- child from a translation (3,) and a (w, x, y, z) quaternion (nuScenes order)."""
    matrix = np.eye(4)
    matrix[:3, :3] = quaternion_matrix(*[float(v) for v in rotation_wxyz])
    matrix[:3, 3] = np.asarray(translation, dtype=np.float64)
    return matrix


def rigid_inverse(matrix: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = matrix[:3, :3].T
    out[:3, 3] = -matrix[:3, :3].T @ matrix[:3, 3]
    return out


def relative_motion(pose_old: np.ndarray, pose_new: np.ndarray) -> np.ndarray:
    """new LiDAR <- old LiDAR from the two world <- LiDAR poses."""
    return rigid_inverse(pose_new) @ pose_old


# ---------------------------------------------------------------------------------------------- tracker


@dataclass
class TrackStep:
    """One cloud's decision: the box (7,) float64, its score (the model's own probability of the chosen
    cell), the flat cell, how it was chosen (``fresh``: no prior; ``tracked``; ``reacquired``) and
    whether ego motion moved the prior (False: sensor frame)."""

    box: np.ndarray
    score: float
    index: int
    mode: str
    ego_motion: bool = False
    tracked_score: float = float("nan")  # the prior's choice's own probability (before a re-acquire)


@dataclass
class _State:
    box: np.ndarray                       # (7,) in the LiDAR frame of the last cloud
    stamp_ns: int
    pose: Optional[np.ndarray]            # world <- LiDAR of that cloud, or None
    velocity: Optional[np.ndarray] = None  # (2,) m/s in that LiDAR frame, once known


class Tracker:
    """The tracking state of one standing command (not thread-safe: one owner at a time)."""

    def __init__(self, coder, params: TrackParams | None = None):
        self.coder = coder
        self.params = params or TrackParams()
        self._state: Optional[_State] = None
        self._grid = None  # (shape, xs, ys) of the last heatmap

    @property
    def active(self) -> bool:
        return self._state is not None

    @property
    def last_box(self) -> Optional[np.ndarray]:
        return None if self._state is None else self._state.box.copy()

    def reset(self) -> None:
        self._state = None

    # ------------------------------------------------------------------ prior

    def predicted_center(self, stamp_ns: int, pose: Optional[np.ndarray]):
        """(xy (2,) in the new LiDAR frame, sigma m, gate m, ego motion used) or None when there is no prior."""
        state, p = self._state, self.params
        if state is None:
            return None
        dt = (int(stamp_ns) - state.stamp_ns) * 1e-9
        if not 0 <= dt <= p.max_dt_s:
            return None
        xy = state.box[:2].copy()
        velocity = state.velocity
        if velocity is not None:
            xy = xy + velocity * dt
        ego = pose is not None and state.pose is not None
        if ego:
            motion = relative_motion(state.pose, pose)
            xy = motion[:2, :2] @ xy + motion[:2, 3] + motion[:2, 2] * state.box[2]
        sigma = p.radius_m + (p.speed_sigma if velocity is not None else p.unknown_speed_sigma) * dt
        if not ego:
            sigma *= p.sensor_frame_radius_scale
        return xy, sigma, p.max_speed_mps * dt + 3.0 * sigma, ego

    def bonus(self, grid_shape, stamp_ns: int, pose: Optional[np.ndarray] = None, device=None, heatmap=None,
              predicted=None):
        """The prior as a (H, W) float32 tensor to add to the heatmap logits, or None (no track, or a gap). With
        ``heatmap`` (H, W) and ``peaks_only``, the cells that are no 3 x 3 local maximum of it get the penalty.

        Computed in numpy: a few thousand cells, and torch would split the exp over its intra-op threads, whose
        wake-up costs milliseconds on a busy CPU (the node runs the model with 2 threads)."""
        if predicted is None:
            predicted = self.predicted_center(stamp_ns, pose)
        if predicted is None:
            return None
        (cx, cy), sigma, gate, _ = predicted
        shape = tuple(int(v) for v in grid_shape)
        if self._grid is None or self._grid[0] != shape:
            xs, ys = cell_centers(self.coder.origin, self.coder.cell_size, shape, dtype=torch.float64)
            self._grid = (shape, xs.numpy(), ys.numpy())
        _, xs, ys = self._grid
        d2 = (xs[None, :] - cx) ** 2 + (ys[:, None] - cy) ** 2
        p = self.params
        # exp of at most -50 (2e-22 of the weight): no denormals either
        out = p.weight * np.exp(-np.minimum(d2 / (2.0 * sigma * sigma), 50.0))
        penalty = -p.jump_penalty * p.weight
        out[d2 > gate * gate] = penalty
        if heatmap is not None and p.peaks_only:
            out[~local_maxima(heatmap)] = penalty
        return torch.from_numpy(out.astype(np.float32)).to(device=device)

    # ------------------------------------------------------------------ decide + update

    def step(self, maps: dict, stamp_ns: int, pose: Optional[np.ndarray] = None) -> TrackStep:
        """Ground one cloud: ``maps`` are one command's head maps (batch of 1: ``heatmap`` (1, 1, H, W), ...).
        :meth:`prior`, then ``coder.decode_grounding(maps, prior)``, then :meth:`observe` (the node's core runs the
        three itself, so the decode counts as model time there, as without tracking)."""
        bonus = self.prior(maps, stamp_ns, pose)
        decoded = self.coder.decode_grounding(maps, None if bonus is None else bonus[None])
        return self.observe(maps, decoded, stamp_ns, pose)

    def prior(self, maps: dict, stamp_ns: int, pose: Optional[np.ndarray] = None):
        """The ``logit_bonus`` (H, W) for this cloud's decode, or None (no track yet, or a gap): the tracker
        remembers what it predicted for :meth:`observe`."""
        heatmap = maps["heatmap"]
        if heatmap.shape[0] != 1 or heatmap.shape[1] != 1:
            raise ValueError(f"Tracker takes one command's maps, heatmap (1, 1, H, W); got {tuple(heatmap.shape)}")
        logits = heatmap[0, 0].detach().float().cpu().numpy()
        predicted = self.predicted_center(stamp_ns, pose)
        bonus = None if predicted is None else self.bonus(heatmap.shape[-2:], stamp_ns, pose, device=heatmap.device,
                                                          heatmap=logits, predicted=predicted)
        self._pending = (int(stamp_ns), logits, predicted if bonus is not None else None)
        return bonus

    def observe(self, maps: dict, decoded: dict, stamp_ns: int, pose: Optional[np.ndarray] = None) -> TrackStep:
        """Decide on ``decoded`` (``decode_grounding`` of ``maps`` with :meth:`prior`'s bonus): keep it (tracked),
        or re-acquire (the fresh argmax, decoded here); update the track."""
        pending, self._pending = getattr(self, "_pending", None), None
        if pending is None or pending[0] != int(stamp_ns):
            raise RuntimeError("Tracker.observe needs the prior() of the same cloud first")
        _, logits, predicted = pending
        ego = pose is not None and self._state is not None and self._state.pose is not None
        mode, chosen, tracked_score = FRESH, decoded, float("nan")
        if predicted is not None:
            index = int(decoded["index"][0])
            shifted = np.exp(logits.astype(np.float64).ravel() - float(logits.max()))
            tracked_score = float(shifted[index] / shifted.sum())  # the model's own probability, no prior
            if tracked_score >= self.params.reacquire_score:
                chosen = dict(decoded, scores=decoded["scores"].new_tensor([tracked_score]))
                (cx, cy), sigma, _, _ = predicted
                box_xy = decoded["boxes"][0, :2].double().cpu().numpy()
                # within the prior: the same object; beyond 3 sigma a much stronger object outweighed it
                near = math.hypot(box_xy[0] - cx, box_xy[1] - cy) <= 3.0 * sigma
                mode = TRACKED if near else REACQUIRED
            else:
                mode, chosen = REACQUIRED, self.coder.decode_grounding(maps)  # the fresh argmax
        box = chosen["boxes"][0].detach().cpu().numpy().astype(np.float64)
        score = float(chosen["scores"][0])
        self._update(box, int(stamp_ns), pose, continued=mode == TRACKED)
        return TrackStep(box=box, score=score, index=int(chosen["index"][0]), mode=mode, ego_motion=bool(ego),
                         tracked_score=tracked_score)

    def _update(self, box: np.ndarray, stamp_ns: int, pose: Optional[np.ndarray], continued: bool) -> None:
        state, p = self._state, self.params
        velocity = None
        if continued and state is not None:
            dt = (stamp_ns - state.stamp_ns) * 1e-9
            if dt > 1e-3:
                old_xy = state.box[:2]
                old_velocity = state.velocity
                if pose is not None and state.pose is not None:
                    motion = relative_motion(state.pose, pose)
                    old_xy = motion[:2, :2] @ old_xy + motion[:2, 3] + motion[:2, 2] * state.box[2]
                    if old_velocity is not None:
                        old_velocity = motion[:2, :2] @ old_velocity
                measured = (box[:2] - old_xy) / dt
                velocity = measured if old_velocity is None else \
                    p.velocity_smoothing * measured + (1.0 - p.velocity_smoothing) * old_velocity
                speed = float(np.linalg.norm(velocity))
                if speed > p.max_speed_mps:
                    velocity = velocity * (p.max_speed_mps / speed)
            else:
                velocity = state.velocity
        self._state = _State(box=box.copy(), stamp_ns=stamp_ns, pose=None if pose is None else pose.copy(),
                             velocity=velocity)


def local_maxima(values: np.ndarray) -> np.ndarray:
    """(H, W) bool: the cells not below any of their 8 neighbours (a 3 x 3 max filter, edges padded with -inf)."""
    h, w = values.shape
    padded = np.full((h + 2, w + 2), -np.inf, dtype=values.dtype)
    padded[1:-1, 1:-1] = values
    rows = np.maximum(np.maximum(padded[:-2], padded[1:-1]), padded[2:])  # (h, w + 2): max over the 3 rows
    best = np.maximum(np.maximum(rows[:, :-2], rows[:, 1:-1]), rows[:, 2:])
    return values >= best


def supports_tracking(model) -> bool:
    """True for models whose head maps are one grounding heatmap decoded by ``coder.decode_grounding`` (MSSG)."""
    import inspect

    coder = getattr(model, "coder", None)
    predict = getattr(model, "predict", None)
    if coder is None or not hasattr(coder, "decode_grounding") or predict is None:
        return False
    return "logit_bonus" in inspect.signature(predict).parameters
