"""Point-cloud augmentation of a :class:`GroundingSample`: points, the referred box and every other box move
together, and ``sample.aug`` records the transform so the image branch can invert it.

An augmentation is a callable ``(sample, rng) -> sample``; the loader runs it last in ``__getitem__``.
"""
from __future__ import annotations

import re
from dataclasses import replace

import numpy as np
from nuscenes.utils.geometry_utils import transform_matrix
from pyquaternion import Quaternion

from models.inputs import GroundingSample


class GlobalScaleTranslate:
    """The paper's only augmentation: one global scale and translation of the whole scene.

    Points and the GT box move together (centre scaled and translated, size scaled, yaw kept); the
    4x4 applied is composed into ``sample.aug`` so the image branch can undo it. Optional mirror
    flips and a global rotation (off by default) are recorded in the same matrix. The left/right
    mirror (``flip_x_prob``: x -> -x, x being lateral in LIDAR_TOP) also rewrites the command's side
    phrases (:func:`mirror_sides`), so the scene and its words agree; the front/back mirror
    (``flip_y_prob``) is for detectors (it turns the scene away from the camera).
    """

    def __init__(self, scale_range=(0.95, 1.05), translate_std=(0.2, 0.2, 0.2), rotation_range=(0.0, 0.0),
                 flip_x_prob: float = 0.0, flip_y_prob: float = 0.0):
        self.scale_range = tuple(float(v) for v in scale_range)
        self.translate_std = tuple(float(v) for v in translate_std)
        self.rotation_range = tuple(float(v) for v in rotation_range)
        if len(self.scale_range) != 2 or not 0 < self.scale_range[0] <= self.scale_range[1]:
            raise ValueError(f"scale_range must be (low, high) with 0 < low <= high, got {scale_range!r}")
        if len(self.translate_std) != 3 or min(self.translate_std) < 0:
            raise ValueError(f"translate_std must be three non-negative std devs (m), got {translate_std!r}")
        if len(self.rotation_range) != 2 or self.rotation_range[0] > self.rotation_range[1]:
            raise ValueError(f"rotation_range must be (low, high) in radians, got {rotation_range!r}")
        for name, p in (("flip_x_prob", flip_x_prob), ("flip_y_prob", flip_y_prob)):
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"{name} must be a probability in [0, 1], got {p!r}")
        self.flip_x_prob, self.flip_y_prob = float(flip_x_prob), float(flip_y_prob)

    def __repr__(self) -> str:
        return (f"GlobalScaleTranslate(scale_range={self.scale_range}, translate_std={self.translate_std}, "
                f"rotation_range={self.rotation_range}, flip_x_prob={self.flip_x_prob}, "
                f"flip_y_prob={self.flip_y_prob})")

    def sample_matrix(self, rng: np.random.Generator) -> tuple[np.ndarray, float]:
        """(4x4 transform, scale): mirror flips, then rotation about z, then scale, then translation."""
        flip = np.diag([-1.0 if rng.random() < self.flip_x_prob else 1.0,   # x -> -x: left/right mirror
                        -1.0 if rng.random() < self.flip_y_prob else 1.0,   # y -> -y: front/back mirror
                        1.0, 1.0])
        angle = rng.uniform(*self.rotation_range)
        rotation = transform_matrix(rotation=Quaternion(axis=[0.0, 0.0, 1.0], angle=angle))
        scale = float(rng.uniform(*self.scale_range))
        matrix = transform_matrix(translation=rng.normal(0.0, self.translate_std)) @ np.diag(
            [scale, scale, scale, 1.0]) @ rotation @ flip
        return matrix, scale

    def __call__(self, sample: GroundingSample, rng: np.random.Generator) -> GroundingSample:
        matrix, scale = self.sample_matrix(rng)
        points = sample.points.copy()
        points[:, :3] = (points[:, :3].astype(np.float64) @ matrix[:3, :3].T + matrix[:3, 3]).astype(np.float32)
        box = None if sample.box is None else move_boxes(sample.box[None], matrix, scale)[0]
        all_boxes = None if sample.all_boxes is None else move_boxes(sample.all_boxes, matrix, scale).astype(
            np.float32)
        command = mirror_sides(sample.command) if swaps_sides(matrix) else sample.command
        return replace(sample, points=points, box=box, aug=matrix @ sample.aug, all_boxes=all_boxes, command=command)


def move_boxes(boxes: np.ndarray, matrix: np.ndarray, scale: float) -> np.ndarray:
    """(M, 7) boxes under a rigid + uniform-scale 4x4: centre moved, size scaled, yaw turned."""
    boxes = boxes.astype(np.float64).reshape(-1, 7)
    heading = np.stack([np.cos(boxes[:, 6]), np.sin(boxes[:, 6]), np.zeros(len(boxes))], axis=1) @ matrix[:3, :3].T
    return np.concatenate([boxes[:, :3] @ matrix[:3, :3].T + matrix[:3, 3], boxes[:, 3:6] * scale,
                           np.arctan2(heading[:, 1], heading[:, 0])[:, None]], axis=1)


# "on the left", "to our right", "on the left-hand side", "left of us" ...: sides, not "right behind" / "right now"
_SIDE_PHRASE = re.compile(r"\b((?:on|to|at|towards|off to|over on) (?:the|your|our) )(left|right)(\b|-hand|hand)|"
                          r"\b(left|right)( of us\b)")
_OTHER = {"left": "right", "right": "left"}


def swaps_sides(matrix: np.ndarray) -> bool:
    """Whether a 4x4 augmentation puts what was on the left on the right: x (lateral) changed sign (the
    rotations used stay well under 90 degrees)."""
    return bool(matrix[0, 0] < 0)


def mirror_sides(command: str) -> str:
    """The command as said in the left/right mirror image of its scene: side phrases swapped ("the car on the
    right" -> "the car on the left"), other uses of the words kept ("right behind", "right now", "turn right"
    stays: it names no object's side)."""
    def swap(m: re.Match) -> str:
        if m.group(2) is not None:
            return m.group(1) + _OTHER[m.group(2)] + m.group(3)
        return _OTHER[m.group(4)] + m.group(5)

    return _SIDE_PHRASE.sub(swap, command)
