"""The BEV trunk every model stands on: point encoder -> BEV backbone, and the grid its maps live on.

MSSG, the CenterPoint detector and (through its detector) GBD build it here, under the same attribute
names (``point_encoder.*``, ``bev_backbone.*``), so ``--init-from DET/model`` maps the detector's trunk
into MSSG by construction (the paper's "MSSG + Pre").
"""
from __future__ import annotations

from torch import nn

from models.bev_backbone import build_bev_backbone
from models.heads import CenterGridCoder
from models.point_encoders import build_point_encoder


def build_bev_trunk(model_cfg: dict) -> tuple[nn.Module, nn.Module, CenterGridCoder]:
    """``model.point_encoder`` + ``model.bev_backbone`` -> (point encoder, BEV backbone, the head grid's coder)."""
    if not isinstance(model_cfg.get("point_encoder"), dict):
        raise ValueError(f"model.point_encoder is required (got sections {sorted(model_cfg)})")
    point_encoder = build_point_encoder(model_cfg["point_encoder"])
    bev_backbone = build_bev_backbone(model_cfg.get("bev_backbone", {}), point_encoder.out_channels)
    voxelizer = point_encoder.voxelizer
    stride = point_encoder.stride * bev_backbone.stride
    coder = CenterGridCoder(voxelizer.point_cloud_range, [v * stride for v in voxelizer.voxel_size[:2]])
    return point_encoder, bev_backbone, coder
