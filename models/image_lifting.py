"""Image features lifted into the point BEV grid (MSSG + Img, Sec. 3.4: the "pseudo-cube").

Every BEV cell centre of the point branch's grid is repeated at a few heights; these pseudo points live in
the (augmented) LiDAR frame of the points, so they are mapped back with ``inv(aug)`` before the
LiDAR -> camera extrinsic and the feature map's intrinsics project them (the paper's inverse
augmentation). Features are sampled bilinearly (``grid_sample``), points behind the camera or outside the
image are masked, and the heights are reduced (mean over the valid ones, or max). Cell ``(r, c)`` of the
result is cell ``(r, c)`` of the point BEV map: same origin, cell size and shape (``model.coder``).

Optionally (``rgb``) the resized image's own pixels are lifted too, one RGB triple per height: a
randomly initialised ResNet has to learn colour from the grounding loss alone, and in 2,000 steps it does
not (MSSG + Img gained nothing on colour commands), while the pixels carry it from the first step. This is
PointPainting with raw colour, next to the learned features rather than instead of them.

Keys (``model.image_lifting``):
- ``heights`` ([-1.6, -1.0, -0.4, 0.2, 0.8]): pseudo point z in the LiDAR frame, m (nuScenes LIDAR_TOP
  sits ~1.8 m above the road, so these span ~0.2-2.6 m above ground).
- ``reduce`` ("mean"): "mean" over the valid heights, "max", or "stack" (every height its own channels,
  ``C * len(heights)`` of them; masked heights are zero).
- ``rgb`` (false): also lift the encoder's resized, normalised input image, stacked per height
  (``3 * len(heights)`` more channels into the 3x3 conv).
- ``min_depth`` (0.1): points closer to the camera plane than this (m), or behind it, are masked.
- ``out_channels`` (the encoder's): width of the 3x3 conv + BN + ReLU on the lifted map; with
  ``model.fusion.bev_merge`` add/multiply it is forced to the point BEV map's width.
"""
from __future__ import annotations

import logging
from typing import Optional, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from models.heads import cell_centers
from models.image_encoder import ResNetImageEncoder, build_image_encoder
from models.registry import call_with_config

log = logging.getLogger(__name__)
DEFAULT_HEIGHTS = (-1.6, -1.0, -0.4, 0.2, 0.8)


class PseudoCubeLifting(nn.Module):
    """(B, C, Hf, Wf) features + (B, 3, 4) projections -> (B, C, H, W) BEV map and (B, H, W) valid-height counts.

    With ``reduce="stack"`` the map is (B, C * Z, H, W), channel ``c * Z + z`` = channel c at height z.

    ``projection`` maps homogeneous points of the BEV grid's frame to feature-map pixels ``(u, v)``
    (pixel centres at integers, the map covering ``[-0.5, Wf - 0.5] x [-0.5, Hf - 0.5]``) and depth.
    """

    def __init__(self, origin: Sequence[float], cell_size: Sequence[float], heights: Sequence[float] = DEFAULT_HEIGHTS,
                 reduce: str = "mean", min_depth: float = 0.1):
        super().__init__()
        if reduce not in ("mean", "max", "stack"):
            raise ValueError(f"model.image_lifting.reduce must be 'mean', 'max' or 'stack', got {reduce!r}")
        heights = [float(h) for h in heights]
        if not heights:
            raise ValueError("model.image_lifting.heights must list at least one height (m)")
        self.origin = (float(origin[0]), float(origin[1]))
        self.cell_size = (float(cell_size[0]), float(cell_size[1]))
        self.reduce, self.min_depth = reduce, float(min_depth)
        self.register_buffer("heights", torch.tensor(heights), persistent=False)

    def cube(self, grid_shape: Sequence[int]) -> torch.Tensor:
        """(H, W, Z, 3) pseudo points: cell centres x heights; row = y, column = x."""
        h, w = int(grid_shape[0]), int(grid_shape[1])
        device, dtype = self.heights.device, self.heights.dtype
        xs, ys = cell_centers(self.origin, self.cell_size, (h, w), device=device, dtype=dtype)
        z = self.heights.numel()
        return torch.stack([xs.view(1, w, 1).expand(h, w, z), ys.view(h, 1, 1).expand(h, w, z),
                            self.heights.view(1, 1, z).expand(h, w, z)], dim=-1)

    @property
    def num_heights(self) -> int:
        return self.heights.numel()

    def out_channels(self, in_channels: int) -> int:
        return in_channels * self.num_heights if self.reduce == "stack" else in_channels

    def forward(self, features: torch.Tensor, projection: torch.Tensor,
                grid_shape: Sequence[int]) -> tuple[torch.Tensor, torch.Tensor]:
        b, c, hf, wf = features.shape
        if projection.shape != (b, 3, 4):
            raise ValueError(f"projection must be (B={b}, 3, 4), got {tuple(projection.shape)}")
        h, w = int(grid_shape[0]), int(grid_shape[1])
        points = self.cube((h, w)).reshape(1, -1, 3).to(projection.dtype)           # (1, N, 3), N = H*W*Z
        pix = points @ projection[:, :, :3].transpose(1, 2) + projection[:, None, :, 3]  # (B, N, 3)
        depth = pix[..., 2]
        in_front = depth > self.min_depth
        uv = pix[..., :2] / torch.where(in_front, depth, torch.ones_like(depth)).unsqueeze(-1)
        inside = in_front & (uv[..., 0] >= -0.5) & (uv[..., 0] <= wf - 0.5) & \
            (uv[..., 1] >= -0.5) & (uv[..., 1] <= hf - 0.5)
        size = uv.new_tensor([wf, hf])
        grid = torch.where(inside.unsqueeze(-1), (uv + 0.5) / size * 2.0 - 1.0, torch.zeros_like(uv))
        z = self.heights.numel()
        sampled = F.grid_sample(features, grid.view(b, h * w, z, 2).to(features.dtype), mode="bilinear",
                                padding_mode="border", align_corners=False)                 # (B, C, H*W, Z)
        valid = inside.view(b, 1, h * w, z)
        count = valid.sum(dim=-1)                                                             # (B, 1, H*W)
        if self.reduce == "stack":
            stacked = (sampled * valid).view(b, c, h, w, z).permute(0, 1, 4, 2, 3)
            return stacked.reshape(b, c * z, h, w), count.view(b, h, w)
        if self.reduce == "mean":
            bev = (sampled * valid).sum(dim=-1) / count.clamp(min=1)
        else:
            bev = sampled.masked_fill(~valid, float("-inf")).amax(dim=-1)
            bev = torch.where(count > 0, bev, torch.zeros_like(bev))
        return bev.view(b, c, h, w), count.view(b, h, w)


class ImageBEVBranch(nn.Module):
    """Batch images -> image BEV map on the point grid (``F_i`` then the pseudo-cube lifting).

    ``rgb_lifting`` (optional) lifts the encoder's input pixels as well, concatenated before ``bev_conv``.
    """

    def __init__(self, encoder: ResNetImageEncoder, lifting: PseudoCubeLifting, out_channels: int,
                 rgb_lifting: Optional[PseudoCubeLifting] = None):
        super().__init__()
        self.encoder = encoder
        self.lifting = lifting
        self.rgb_lifting = rgb_lifting
        lifted = lifting.out_channels(encoder.out_channels) + (0 if rgb_lifting is None else rgb_lifting.out_channels(3))
        self.bev_conv = nn.Sequential(nn.Conv2d(lifted, out_channels, 3, padding=1, bias=False),
                                      nn.BatchNorm2d(out_channels, eps=1e-3), nn.ReLU())
        self.out_channels = int(out_channels)
        self._warned_no_image = False

    @staticmethod
    def projection(feature_intrinsics: torch.Tensor, lidar2cam: torch.Tensor, aug=None) -> torch.Tensor:
        """(B, 3, 4): augmented LiDAR frame -> feature pixels, ``K_f [lidar2cam inv(aug)]_{3x4}``."""
        lidar2cam = lidar2cam.double()
        cam_from_aug = lidar2cam if aug is None else lidar2cam @ torch.linalg.inv(aug.to(lidar2cam))
        return (feature_intrinsics.to(lidar2cam) @ cam_from_aug[:, :3, :]).float()

    def lift(self, batch: dict, grid_shape: Sequence[int]) -> tuple[torch.Tensor, torch.Tensor]:
        """The lifted encoder features (and pixels, with ``rgb_lifting``) before ``bev_conv``, and the
        valid-height counts."""
        for key in ("cam_intrinsics", "lidar2cam"):
            if key not in batch:
                raise KeyError(f"the image branch needs batch[{key!r}] with batch['images'] (models.inputs.collate "
                               "adds it when samples carry an image)")
        images = batch["images"]
        device = images.device
        pixels = self.encoder.normalized_input(images)
        features = self.encoder.encode(pixels)
        image_intrinsics = batch["cam_intrinsics"].to(device).float()
        lidar2cam = batch["lidar2cam"].to(device)
        aug = batch.get("aug")
        aug = None if aug is None else aug.to(device)
        image_size = tuple(images.shape[-2:])
        intrinsics = self.encoder.feature_intrinsics(image_intrinsics, image_size)
        lifted, count = self.lifting(features, self.projection(intrinsics, lidar2cam, aug), grid_shape)
        if self.rgb_lifting is not None:
            pixel_intrinsics = self.encoder.feature_intrinsics(image_intrinsics, image_size, stride=1)
            colour, _ = self.rgb_lifting(pixels, self.projection(pixel_intrinsics, lidar2cam, aug), grid_shape)
            lifted = torch.cat([lifted, colour.to(lifted.dtype)], dim=1)
        return lifted, count

    def forward(self, batch: dict, point_bev: torch.Tensor) -> torch.Tensor:
        b, _, h, w = point_bev.shape
        if batch.get("images") is None:
            if not self._warned_no_image:
                log.warning("the model has an image branch but the batch has no 'images': the image BEV map is "
                            "zeros (logged once)")
                self._warned_no_image = True
            return point_bev.new_zeros(b, self.out_channels, h, w)
        if batch["images"].shape[0] != b:
            raise ValueError(f"batch has {batch['images'].shape[0]} images but {b} point clouds")
        lifted, _ = self.lift(batch, (h, w))
        return self.bev_conv(lifted.to(point_bev.dtype))


def build_image_branch(encoder_cfg: dict, lifting_cfg: dict, origin: Sequence[float], cell_size: Sequence[float],
                       out_channels=None) -> ImageBEVBranch:
    """``model.image_encoder`` + ``model.image_lifting`` on the grid of the point BEV map."""
    encoder = build_image_encoder(encoder_cfg)
    cfg = dict(lifting_cfg or {})
    width = cfg.pop("out_channels", encoder.out_channels) if out_channels is None else out_channels
    cfg.pop("out_channels", None)
    rgb = bool(cfg.pop("rgb", False))
    lifting = call_with_config(PseudoCubeLifting, "model.image_lifting", origin, cell_size, **cfg)
    rgb_lifting = None
    if rgb:
        rgb_lifting = PseudoCubeLifting(origin, cell_size, heights=lifting.heights.tolist(), reduce="stack",
                                        min_depth=lifting.min_depth)
    return ImageBEVBranch(encoder, lifting, int(width), rgb_lifting)
