"""What every model consumes: the sample type, its batching, the batch check and the camera-frustum filter.

This is the models' input contract, so it sits below both the models and the data path: the loader
(training.data) makes :class:`GroundingSample` s, the ROS node makes them from messages, and both use
the same :func:`front_camera_mask` (and :func:`paint_points`). See docs/ARCHITECTURE.md ("The sample"). Everything is in the
LiDAR frame of the keyframe; ``aug`` records the point-cloud augmentation so the image branch can map
augmented points back into the camera (``lidar2cam @ inv(aug)``).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np
import torch


@dataclass
class GroundingSample:
    command_token: str
    command: str
    points: np.ndarray                              # float32 (N, C): x, y, z, intensity, ring [, time lag]
    box: Optional[np.ndarray] = None                # float32 (7,) [x, y, z, w, l, h, yaw], LiDAR frame
    category: Optional[str] = None                  # super class of the referred object
    tags: list[str] = field(default_factory=list)
    sample_token: str = ""
    lidar_token: str = ""
    cam_token: str = ""
    timestamp: int = 0                              # LiDAR timestamp, microseconds
    image: Optional[np.ndarray] = None              # uint8 (H, W, 3) RGB, CAM_FRONT
    cam_intrinsic: Optional[np.ndarray] = None      # (3, 3)
    lidar2cam: Optional[np.ndarray] = None          # (4, 4), LiDAR -> CAM_FRONT at their own timestamps
    aug: np.ndarray = field(default_factory=lambda: np.eye(4))  # (4, 4) augmentation applied to points/box
    all_boxes: Optional[np.ndarray] = None          # float32 (M, 7): every annotated object (detector training)
    all_labels: Optional[np.ndarray] = None         # int64 (M,): their SUPER_CLASSES indices

    def __post_init__(self):
        where = f"GroundingSample {self.command_token!r}"
        self.points = np.asarray(self.points)
        if self.points.ndim != 2 or self.points.shape[1] < 3:
            raise ValueError(f"{where}: points must be (N, >=3), got {self.points.shape}")
        if self.points.dtype != np.float32:
            self.points = self.points.astype(np.float32)
        if self.box is not None:
            self.box = np.asarray(self.box, dtype=np.float32)
            if self.box.shape != (7,):
                raise ValueError(f"{where}: box must be (7,) [x, y, z, w, l, h, yaw], got {self.box.shape}")
        if self.image is not None:
            self.image = np.asarray(self.image)
            if self.image.ndim != 3 or self.image.shape[2] != 3 or self.image.dtype != np.uint8:
                raise ValueError(f"{where}: image must be uint8 (H, W, 3), got {self.image.dtype} {self.image.shape}")
        if self.aug is None:
            self.aug = np.eye(4)
        for name, shape in (("cam_intrinsic", (3, 3)), ("lidar2cam", (4, 4)), ("aug", (4, 4))):
            value = getattr(self, name)
            if value is not None:
                value = np.asarray(value, dtype=np.float64)
                if value.shape != shape:
                    raise ValueError(f"{where}: {name} must be {shape}, got {value.shape}")
                setattr(self, name, value)
        self.tags = list(self.tags)
        if (self.all_boxes is None) != (self.all_labels is None):
            raise ValueError(f"{where}: all_boxes and all_labels must be given together")
        if self.all_boxes is not None:
            self.all_boxes = np.asarray(self.all_boxes, dtype=np.float32)
            if self.all_boxes.size == 0:
                self.all_boxes = self.all_boxes.reshape(0, 7)
            self.all_labels = np.asarray(self.all_labels, dtype=np.int64).reshape(-1)
            if self.all_boxes.ndim != 2 or self.all_boxes.shape[1] != 7 or len(self.all_labels) != len(self.all_boxes):
                raise ValueError(f"{where}: all_boxes must be (M, 7) and all_labels (M,), got "
                                 f"{self.all_boxes.shape} and {self.all_labels.shape}")


def collate(samples: Sequence[GroundingSample], device=None) -> dict:
    """Batch samples for the model: ragged point lists, stacked boxes and (when present) images.

    ``gt_boxes`` appears only when every sample has a box, ``categories`` (list[str]) when every
    sample has one, ``all_boxes`` / ``all_labels`` (lists of (M_i, 7) float32 / (M_i,) int64
    tensors, for the detector) when every sample has them; the image keys only when every sample
    has an image (mixing samples with and without images is an error, the fusion needs all or none).
    """
    if len(samples) == 0:
        raise ValueError("collate needs at least one sample")
    batch = {
        "points": [torch.from_numpy(np.ascontiguousarray(s.points, dtype=np.float32)).to(device) for s in samples],
        "commands": [s.command for s in samples],
    }
    if all(s.box is not None for s in samples):
        batch["gt_boxes"] = torch.from_numpy(np.stack([s.box for s in samples]).astype(np.float32)).to(device)
    if all(s.category is not None for s in samples):
        batch["categories"] = [s.category for s in samples]
    if all(s.all_boxes is not None for s in samples):
        batch["all_boxes"] = [torch.from_numpy(s.all_boxes).to(device) for s in samples]
        batch["all_labels"] = [torch.from_numpy(s.all_labels).to(device) for s in samples]
    with_image = [s.image is not None for s in samples]
    if any(with_image):
        if not all(with_image):
            missing = [s.command_token for s in samples if s.image is None]
            raise ValueError(f"collate: some samples have an image and some do not (no image: {missing})")
        shapes = {s.image.shape for s in samples}
        if len(shapes) != 1:
            raise ValueError(f"collate: images differ in size {sorted(shapes)}; resize them before batching")
        for name in ("cam_intrinsic", "lidar2cam"):
            lacking = [s.command_token for s in samples if getattr(s, name) is None]
            if lacking:
                raise ValueError(f"collate: samples with an image but no {name}: {lacking}")
        images = torch.from_numpy(np.stack([s.image for s in samples])).to(device)
        # convert in the (B, H, W, 3) layout, then view it as (B, 3, H, W): the same values, and both the conversion
        # and the image encoder's resize run faster than on a strided permuted copy
        batch["images"] = images.float().div_(255.0).permute(0, 3, 1, 2)
        batch["cam_intrinsics"] = _stack([s.cam_intrinsic for s in samples], device)
        batch["lidar2cam"] = _stack([s.lidar2cam for s in samples], device)
        batch["aug"] = _stack([s.aug for s in samples], device)
    return batch


def _stack(arrays, device) -> torch.Tensor:
    return torch.from_numpy(np.stack(arrays).astype(np.float32)).to(device)


def collate_grouped(groups: Sequence[Sequence[GroundingSample]], device=None) -> dict:
    """A grouped batch: several commands per cloud, so the command-free part of a model runs once per cloud.

    Each group is the samples of one cloud (same points, image, calibration, augmentation). Per-cloud keys
    (``points``, the image keys, ``all_boxes`` / ``all_labels``) come from each group's first sample; per-command
    keys (``commands``, ``gt_boxes``, ``categories``) from every sample; ``cloud_index`` (B,) long gives each
    command's cloud. A batch without ``cloud_index`` is the ungrouped format (one command per cloud, in order).
    """
    if len(groups) == 0 or any(len(g) == 0 for g in groups):
        raise ValueError("collate_grouped needs at least one group and no empty group")
    batch = collate([g[0] for g in groups], device=device)
    flat = [s for g in groups for s in g]
    batch["commands"] = [s.command for s in flat]
    batch.pop("gt_boxes", None), batch.pop("categories", None)
    if all(s.box is not None for s in flat):
        batch["gt_boxes"] = torch.from_numpy(np.stack([s.box for s in flat]).astype(np.float32)).to(device)
    if all(s.category is not None for s in flat):
        batch["categories"] = [s.category for s in flat]
    batch["cloud_index"] = torch.tensor([c for c, g in enumerate(groups) for _ in g], dtype=torch.long, device=device)
    return batch


def grounding_inputs(batch: dict) -> tuple[list, list[str], Optional[torch.Tensor]]:
    """``(points, commands, cloud_index)`` of a grounding batch (MSSG, GBD), checked; ``cloud_index`` is None
    for an ungrouped batch (one command per cloud)."""
    points, commands = batch.get("points"), batch.get("commands")
    if points is None or commands is None:
        raise KeyError(f"batch needs 'points' and 'commands', got keys {sorted(batch)}")
    index = batch.get("cloud_index")
    if index is None:
        if len(points) != len(commands):
            raise ValueError(f"batch has {len(points)} point clouds but {len(commands)} commands and no cloud_index")
        return points, commands, None
    index = torch.as_tensor(index, dtype=torch.long)
    if index.shape != (len(commands),):
        raise ValueError(f"cloud_index must be ({len(commands)},), one per command, got {tuple(index.shape)}")
    if len(index) and (int(index.min()) < 0 or int(index.max()) >= len(points)):
        raise ValueError(f"cloud_index must lie in [0, {len(points)}) (the clouds), got {index.tolist()}")
    return points, commands, index


def per_command(tensor: torch.Tensor, cloud_index: Optional[torch.Tensor]) -> torch.Tensor:
    """A per-cloud tensor (C, ...) -> per-command (B, ...); unchanged for an ungrouped batch. One cloud (a grouped
    batch of one keyframe, as the main job trains on each process) gives a broadcast view, whose backward is a sum
    over the commands: ``index_select``'s backward is a scatter-add, ~15 ms for a 64-channel map gathered to 10
    commands on 1 CPU thread. Several clouds: ``index_select``, not ``tensor[index]``, whose accumulating
    ``index_put_`` backward cost 7x as much again."""
    if cloud_index is None:
        return tensor
    if tensor.shape[0] == 1:
        return tensor.expand(cloud_index.shape[0], *tensor.shape[1:])
    return tensor.index_select(0, cloud_index.to(tensor.device))


def project_to_image(points: np.ndarray, lidar2cam: np.ndarray, intrinsic: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """LiDAR-frame xyz (N, >=3) -> (pixel uv (N, 2), camera depth (N,)); uv is meaningless where depth <= 0."""
    xyz = np.asarray(points, dtype=np.float64)[:, :3]
    cam = xyz @ lidar2cam[:3, :3].T + lidar2cam[:3, 3]
    depth = cam[:, 2]
    pix = cam @ np.asarray(intrinsic, dtype=np.float64).T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = pix[:, :2] / depth[:, None]
    return uv, depth


def paint_points(points: np.ndarray, image: Optional[np.ndarray], lidar2cam: np.ndarray, intrinsic: np.ndarray,
                 image_size: tuple[int, int]) -> np.ndarray:
    """Append the camera's colour at each point, r, g, b in [0, 1]: (N, C) -> (N, C + 3) float32.

    Point painting (Vora et al. 2020, with raw RGB instead of segmentation scores): LiDAR cannot see an object's
    colour, the camera can, and one gather per point costs next to nothing beside an image branch. ``image_size``
    is the (width, height) the intrinsics are calibrated for; ``image`` may be a reduced copy of that frame (a
    JPEG decoded at 1/4 scale, say): pixel coordinates are scaled to its size. Points behind the camera or outside
    the frame, and every point when ``image`` is None (no frame arrived), get black (0, 0, 0).
    """
    points = np.asarray(points, dtype=np.float32)
    colour = np.zeros((len(points), 3), np.float32)
    if image is not None and len(points):
        image = np.asarray(image)
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"image must be uint8 (H, W, 3) RGB, got {image.dtype} {image.shape}")
        height, width = image.shape[:2]
        uv, depth = project_to_image(points, lidar2cam, intrinsic)
        with np.errstate(invalid="ignore"):
            col = np.floor(uv[:, 0] * (width / image_size[0]))
            row = np.floor(uv[:, 1] * (height / image_size[1]))
            inside = (depth > 0) & (col >= 0) & (col < width) & (row >= 0) & (row < height)
        colour[inside] = image[row[inside].astype(np.intp), col[inside].astype(np.intp)] / np.float32(255.0)
    return np.concatenate([points, colour], axis=1)


def front_camera_mask(points: np.ndarray, lidar2cam: np.ndarray, intrinsic: np.ndarray,
                      image_size: tuple[int, int]) -> np.ndarray:
    """Points that project inside the image (width, height) with positive depth: bool (N,).

    One 3x4 projection and no division (u in [0, W) <=> 0 <= u * depth < W * depth for depth > 0):
    this runs on every sample, so it must cost about as much as reading the file.
    """
    intrinsic = np.asarray(intrinsic, dtype=np.float64)
    if not np.allclose(intrinsic[2], [0.0, 0.0, 1.0]):
        raise ValueError(f"camera intrinsic must be a pinhole matrix with last row [0, 0, 1], got {intrinsic.tolist()}")
    projection = intrinsic @ np.asarray(lidar2cam, dtype=np.float64)[:3]  # (3, 4)
    pix = np.asarray(points)[:, :3] @ projection[:, :3].T
    pix += projection[:, 3]
    depth = pix[:, 2]
    width, height = image_size
    return ((depth > 0) & (pix[:, 0] >= 0) & (pix[:, 0] < width * depth)
            & (pix[:, 1] >= 0) & (pix[:, 1] < height * depth))
