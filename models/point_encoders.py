"""Point cloud -> BEV feature map encoders (OpenPCDet / CenterPoint style).

Both encoders take ``points``: a list of ``(N_i, C)`` float tensors (x, y, z, intensity 0-255, ...)
in the LiDAR frame, drop what lies outside ``point_cloud_range`` and return a dense
``(B, C_out, ny / stride, nx / stride)`` map whose rows run along +y and columns along +x.

- ``voxelnet``: mean-of-points voxels + sparse 3D convolutions (spconv), CenterPoint's
  VoxelResBackBone8x / SpMiddleResNetFHD, then height and channels concatenated into BEV (MSSG paper).
- ``pillars``: PointPillars' pillar feature net in dense torch, for CPU real-time configs.

Config keys shared by both (``model.point_encoder``):
  ``point_cloud_range`` [x_min, y_min, z_min, x_max, y_max, z_max] (m), ``voxel_size`` [vx, vy, vz] (m)
  (pillars: vz = the full z range), ``max_points_per_voxel`` (the first points of a voxel in input
  order are kept; shuffle in the loader for random ones), ``point_channels`` (raw input columns used
  as features, default [0, 1, 2, 3] = x, y, z, intensity) and ``intensity_scale`` (column 3 is
  divided by it, default 255).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch
from torch import nn

import spconv.pytorch as spconv

import models.spconv_cpu  # noqa: F401  (correct multi-threaded CPU kernels for spconv's sparse conv)
from models.registry import Registry, call_with_config


@dataclass
class Voxels:
    """Points grouped into voxels, all flat over the batch.

    ``point_features`` (K, F) and ``point_voxel`` (K,) describe the kept points; ``coords`` (M, 4) int64
    is (batch, z, y, x) per voxel, ``point_xyz`` (K, 3) the kept points' coordinates.
    """

    point_features: torch.Tensor
    point_xyz: torch.Tensor
    point_voxel: torch.Tensor
    coords: torch.Tensor
    num_voxels: int
    batch_size: int


class Voxelizer(nn.Module):
    """Vectorised hard voxelisation: range filter, integer voxel coords, unique, cap points per voxel."""

    def __init__(self, point_cloud_range: Sequence[float], voxel_size: Sequence[float], max_points_per_voxel: int = 10,
                 point_channels: Sequence[int] = (0, 1, 2, 3), intensity_scale: float = 255.0):
        super().__init__()
        if len(point_cloud_range) != 6 or len(voxel_size) != 3:
            raise ValueError(f"point_cloud_range must have 6 values and voxel_size 3, got {point_cloud_range} "
                             f"and {voxel_size}")
        lo, hi = torch.tensor(point_cloud_range[:3], dtype=torch.float64), torch.tensor(point_cloud_range[3:],
                                                                                           dtype=torch.float64)
        size = torch.tensor(voxel_size, dtype=torch.float64)
        if (hi <= lo).any() or (size <= 0).any():
            raise ValueError(f"point_cloud_range {point_cloud_range} must have max > min and voxel_size {voxel_size} "
                             "must be positive")
        if max_points_per_voxel < 1:
            raise ValueError(f"max_points_per_voxel must be >= 1, got {max_points_per_voxel}")
        self.point_cloud_range = [float(v) for v in point_cloud_range]
        self.voxel_size = [float(v) for v in voxel_size]
        self.grid_size = [int(v) for v in torch.round((hi - lo) / size).tolist()]  # (nx, ny, nz)
        self.max_points_per_voxel = int(max_points_per_voxel)
        self.point_channels = [int(c) for c in point_channels]
        if self.point_channels[:3] != [0, 1, 2]:
            raise ValueError(f"point_channels must start with x, y, z = [0, 1, 2], got {self.point_channels}")
        self.intensity_scale = float(intensity_scale)
        self.register_buffer("range_min", lo.float(), persistent=False)
        self.register_buffer("voxel", size.float(), persistent=False)

    @property
    def num_point_features(self) -> int:
        return len(self.point_channels)

    def forward(self, points: Sequence[torch.Tensor]) -> Voxels:
        if not isinstance(points, (list, tuple)) or len(points) == 0:
            raise ValueError("points must be a non-empty list of (N_i, C) tensors, one per sample")
        need = max(self.point_channels) + 1
        for i, p in enumerate(points):
            if not torch.is_tensor(p) or p.ndim != 2 or p.shape[1] < need:
                raise ValueError(f"points[{i}] must be a (N, >={need}) tensor for point_channels "
                                 f"{self.point_channels}, got {getattr(p, 'shape', type(p))}")
        device = self.range_min.device
        batch_index = torch.cat([torch.full((len(p),), i, dtype=torch.long, device=device)
                                 for i, p in enumerate(points)])
        feats = torch.cat([p.to(device=device, dtype=torch.float32)[:, self.point_channels] for p in points])
        if feats.shape[1] > 3:
            feats = torch.cat([feats[:, :3], feats[:, 3:4] / self.intensity_scale, feats[:, 4:]], dim=1)
        grid = torch.tensor(self.grid_size, device=device)
        cell = torch.floor((feats[:, :3] - self.range_min) / self.voxel).long()
        inside = ((cell >= 0) & (cell < grid)).all(dim=1)
        feats, cell, batch_index = feats[inside], cell[inside], batch_index[inside]
        nx, ny, nz = self.grid_size
        key = ((batch_index * nz + cell[:, 2]) * ny + cell[:, 1]) * nx + cell[:, 0]
        unique_keys, inverse, counts = torch.unique(key, return_inverse=True, return_counts=True)
        # rank of each point inside its voxel, in input order (stable sort), to cap points per voxel
        order = torch.argsort(inverse, stable=True)
        first = torch.cumsum(counts, 0) - counts
        rank = torch.empty_like(inverse)
        rank[order] = torch.arange(len(order), device=device) - first[inverse[order]]
        keep = rank < self.max_points_per_voxel
        coords = torch.stack([unique_keys // (nx * ny * nz), (unique_keys // (nx * ny)) % nz,
                              (unique_keys // nx) % ny, unique_keys % nx], dim=1)
        return Voxels(point_features=feats[keep], point_xyz=feats[keep, :3], point_voxel=inverse[keep], coords=coords,
                      num_voxels=len(unique_keys), batch_size=len(points))


def scatter_mean(values: torch.Tensor, index: torch.Tensor, size: int) -> torch.Tensor:
    """Mean of ``values`` rows per ``index`` (every index in [0, size) is assumed present)."""
    total = values.new_zeros(size, values.shape[1]).index_add_(0, index, values)
    count = values.new_zeros(size).index_add_(0, index, torch.ones_like(index, dtype=values.dtype))
    return total / count.clamp(min=1).unsqueeze(1)


def _bn1d(channels: int) -> nn.BatchNorm1d:
    return nn.BatchNorm1d(channels, eps=1e-3)


class SparseBasicBlock(spconv.SparseModule):
    """Residual block of two submanifold 3x3x3 convs (CenterPoint / OpenPCDet)."""

    def __init__(self, channels: int, indice_key: str):
        super().__init__()
        self.conv1 = spconv.SubMConv3d(channels, channels, 3, padding=1, bias=False, indice_key=indice_key)
        self.bn1 = _bn1d(channels)
        self.conv2 = spconv.SubMConv3d(channels, channels, 3, padding=1, bias=False, indice_key=indice_key)
        self.bn2 = _bn1d(channels)
        self.relu = nn.ReLU()

    def forward(self, x: spconv.SparseConvTensor) -> spconv.SparseConvTensor:
        identity = x.features
        out = self.conv1(x)
        out = out.replace_feature(self.relu(self.bn1(out.features)))
        out = self.conv2(out)
        return out.replace_feature(self.relu(self.bn2(out.features) + identity))


def _sparse_conv_block(c_in: int, c_out: int, kernel, stride, padding, indice_key: str, subm: bool):
    conv_type = spconv.SubMConv3d if subm else spconv.SparseConv3d
    return spconv.SparseSequential(conv_type(c_in, c_out, kernel, stride=stride, padding=padding, bias=False,
                                             indice_key=indice_key), _bn1d(c_out), nn.ReLU())


def _conv_out_size(size: int, kernel: int, stride: int, padding: int) -> int:
    return (size + 2 * padding - kernel) // stride + 1


class VoxelNetEncoder(nn.Module):
    """Mean voxel features -> sparse residual 3D backbone -> dense BEV (height x channels).

    Keys: ``channels`` (per stage, default [16, 32, 64, 128]; every stage after the first halves the
    grid with a stride-2 sparse conv, so BEV stride = 2 ** (stages - 1)), ``blocks_per_stage`` (residual
    blocks, default 2), ``out_channels`` (of the final z-reducing conv, default 128). As in CenterPoint,
    the z axis gets one extra voxel (40 -> 41), the last downsampling stage does not pad z, and a final
    (3, 1, 1) stride-(2, 1, 1) conv shrinks z before the BEV reshape (nuScenes grid: z 41 -> 2, 256 BEV
    channels).
    """

    def __init__(self, voxelizer: Voxelizer, channels: Sequence[int] = (16, 32, 64, 128), blocks_per_stage: int = 2,
                 out_channels: int = 128):
        super().__init__()
        self.voxelizer = voxelizer
        nx, ny, nz = voxelizer.grid_size
        self.sparse_shape = [nz + 1, ny, nx]
        channels = [int(c) for c in channels]
        if len(channels) < 1:
            raise ValueError("voxelnet channels must list at least one stage")
        c_in = voxelizer.num_point_features
        self.conv_input = _sparse_conv_block(c_in, channels[0], 3, 1, 1, "subm1", subm=True)
        stages = []
        depth, rows, cols = self.sparse_shape
        for i, c in enumerate(channels):
            layers = []
            if i > 0:
                z_pad = 0 if i == len(channels) - 1 else 1
                layers.append(_sparse_conv_block(channels[i - 1], c, 3, 2, (z_pad, 1, 1), f"spconv{i + 1}", subm=False))
                depth, rows, cols = (_conv_out_size(depth, 3, 2, z_pad), _conv_out_size(rows, 3, 2, 1),
                                     _conv_out_size(cols, 3, 2, 1))
            layers += [SparseBasicBlock(c, f"res{i + 1}") for _ in range(int(blocks_per_stage))]
            stages.append(spconv.SparseSequential(*layers))
        self.stages = nn.ModuleList(stages)
        self.conv_out = _sparse_conv_block(channels[-1], out_channels, (3, 1, 1), (2, 1, 1), 0, "spconv_down2",
                                           subm=False)
        depth = _conv_out_size(depth, 3, 2, 0)
        if depth < 1:
            raise ValueError(f"voxelnet: the z grid ({nz} voxels) is too small for {len(channels)} stages; use a "
                             "larger z range, a smaller z voxel size or fewer stages")
        self.bev_shape = (rows, cols)
        self.stride = 2 ** (len(channels) - 1)
        self.out_channels = out_channels * depth

    def forward(self, points: Sequence[torch.Tensor]) -> torch.Tensor:
        v = self.voxelizer(points)
        voxel_features = scatter_mean(v.point_features, v.point_voxel, v.num_voxels)
        x = spconv.SparseConvTensor(voxel_features, v.coords.int(), self.sparse_shape, v.batch_size)
        x = self.conv_input(x)
        for stage in self.stages:
            x = stage(x)
        dense = self.conv_out(x).dense()  # (B, C, D, H, W)
        b, c, d, h, w = dense.shape
        return dense.reshape(b, c * d, h, w)


class PillarEncoder(nn.Module):
    """PointPillars: per-point features with offsets, linear + BN + ReLU, max per pillar, scatter to BEV.

    Keys: ``num_filters`` (PFN widths, default [64]; every layer but the last concatenates the
    per-pillar max back onto its points, as PointPillars). ``voxel_size[2]`` must span the z range.
    """

    def __init__(self, voxelizer: Voxelizer, num_filters: Sequence[int] = (64,)):
        super().__init__()
        if voxelizer.grid_size[2] != 1:
            raise ValueError(f"pillars need one voxel along z: voxel_size[2] must equal the z range, got grid "
                             f"{voxelizer.grid_size}")
        self.voxelizer = voxelizer
        c_in = voxelizer.num_point_features + 6  # + offsets to the pillar mean and to the pillar centre
        layers = []
        num_filters = [int(c) for c in num_filters]
        for i, c in enumerate(num_filters):
            last = i == len(num_filters) - 1
            layers.append(nn.ModuleDict({"linear": nn.Linear(c_in, c if last else c // 2, bias=False),
                                         "norm": _bn1d(c if last else c // 2)}))
            c_in = c
        self.pfn = nn.ModuleList(layers)
        nx, ny, _ = voxelizer.grid_size
        self.bev_shape = (ny, nx)
        self.stride = 1
        self.out_channels = num_filters[-1]

    def forward(self, points: Sequence[torch.Tensor]) -> torch.Tensor:
        v = self.voxelizer(points)
        centre = (v.coords[:, [3, 2, 1]].float() + 0.5) * self.voxelizer.voxel + self.voxelizer.range_min
        mean = scatter_mean(v.point_xyz, v.point_voxel, v.num_voxels)
        x = torch.cat([v.point_features, v.point_xyz - mean[v.point_voxel], v.point_xyz - centre[v.point_voxel]], 1)
        index = v.point_voxel.unsqueeze(1)
        for i, layer in enumerate(self.pfn):
            x = torch.relu(layer["norm"](layer["linear"](x)))
            pooled = x.new_full((v.num_voxels, x.shape[1]), -math.inf).scatter_reduce(
                0, index.expand_as(x), x, reduce="amax", include_self=True)
            if i < len(self.pfn) - 1:
                x = torch.cat([x, pooled[v.point_voxel]], dim=1)
        ny, nx = self.bev_shape
        canvas = pooled.new_zeros(v.batch_size * ny * nx, pooled.shape[1])
        flat = (v.coords[:, 0] * ny + v.coords[:, 2]) * nx + v.coords[:, 3]
        canvas[flat] = pooled
        return canvas.view(v.batch_size, ny, nx, -1).permute(0, 3, 1, 2).contiguous()


POINT_ENCODERS = Registry("model.point_encoder")
POINT_ENCODERS.register("voxelnet", VoxelNetEncoder)
POINT_ENCODERS.register("pillars", PillarEncoder)
_VOXELIZER_KEYS = ("point_cloud_range", "voxel_size", "max_points_per_voxel", "point_channels", "intensity_scale")


def build_point_encoder(cfg: dict) -> nn.Module:
    """``model.point_encoder`` -> encoder with ``out_channels``, ``stride`` and ``bev_shape`` attributes.
    The voxelizer's keys (``_VOXELIZER_KEYS``) build the :class:`Voxelizer` the encoder is given."""
    kind = POINT_ENCODERS.type_of(cfg)
    encoder_cfg = {k: v for k, v in cfg.items() if k not in _VOXELIZER_KEYS}
    voxelizer = call_with_config(Voxelizer, f"model.point_encoder ({kind})",
                                 **{k: cfg[k] for k in _VOXELIZER_KEYS if k in cfg})
    return POINT_ENCODERS.build(encoder_cfg, voxelizer)
