"""Single-object grounding head (CenterPoint-style, one heatmap channel) and its box coder.

The head predicts, per BEV cell, a confidence logit (``heatmap``, 1 channel: the referred object of any
class) and four regression maps: ``offset`` (2: the box centre inside the cell, in cells, 0..1 along
x and y), ``z`` (1: centre height, m), ``size`` (3: log of w, l, h in m) and ``rot`` (2: sin, cos yaw).

Keys (``model.head``): ``head_channels`` (64: the shared 3x3 conv), ``sub_head_convs`` (2: 3x3 conv +
BN + ReLU layers before each sub-head's 1x1 output conv, CenterPoint's SepHead has 1 + the output).
"""
from __future__ import annotations

from typing import Optional, Sequence

import torch
from torch import nn

from models.boxes import normalize_angle
from models.registry import Registry

REGRESSION_CHANNELS = {"offset": 2, "z": 1, "size": 3, "rot": 2}


def _conv_bn_relu(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, padding=1, bias=False), nn.BatchNorm2d(c_out, eps=1e-3), nn.ReLU())


class GroundingHead(nn.Module):
    """``num_classes`` heatmap channels: 1 for grounding (the referred object), 10 for the detector."""

    def __init__(self, in_channels: int, head_channels: int = 64, sub_head_convs: int = 2, num_classes: int = 1):
        super().__init__()
        self.shared = _conv_bn_relu(in_channels, head_channels)
        outputs = {"heatmap": int(num_classes), **REGRESSION_CHANNELS}
        self.sub_heads = nn.ModuleDict()
        for name, channels in outputs.items():
            layers = [_conv_bn_relu(head_channels, head_channels) for _ in range(int(sub_head_convs) - 1)]
            self.sub_heads[name] = nn.Sequential(*layers, nn.Conv2d(head_channels, channels, 1))

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        x = self.shared(x)
        return {name: head(x) for name, head in self.sub_heads.items()}


def cell_centers(origin: Sequence[float], cell_size: Sequence[float], shape: Sequence[int], device=None,
                 dtype=torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
    """The BEV grid's cell centres in metres: x of every column (W,) and y of every row (H,).

    The one definition of where a cell lies (row = y, column = x, cell ``(r, c)`` covers
    ``origin + [c, c + 1) * cell``): the fusion's coordinates and the image lifting use it.
    """
    h, w = int(shape[0]), int(shape[1])
    xs = float(origin[0]) + (torch.arange(w, device=device, dtype=dtype) + 0.5) * float(cell_size[0])
    ys = float(origin[1]) + (torch.arange(h, device=device, dtype=dtype) + 0.5) * float(cell_size[1])
    return xs, ys


class CenterGridCoder:
    """Boxes <-> (cell, regression targets) on the head's BEV grid.

    Cell ``(row, col)`` covers x in ``x_min + col * cell_x + [0, cell_x)`` and y likewise by row; the
    flat location index is ``row * W + col``, matching ``heatmap.flatten(1)``.
    """

    def __init__(self, point_cloud_range: Sequence[float], cell_size: Sequence[float]):
        self.origin = (float(point_cloud_range[0]), float(point_cloud_range[1]))
        self.cell_size = (float(cell_size[0]), float(cell_size[1]))

    def _cells(self, xy: torch.Tensor) -> torch.Tensor:
        origin = xy.new_tensor(self.origin)
        return (xy - origin) / xy.new_tensor(self.cell_size)

    def encode(self, boxes: torch.Tensor, grid_shape: Sequence[int]) -> dict[str, torch.Tensor]:
        """(B, 7) boxes -> ``index`` (B,) flat cell, ``valid`` (B,) centre inside the grid, and the
        regression targets ``offset`` (B, 2), ``z`` (B, 1), ``size`` (B, 3) log, ``rot`` (B, 2) sin/cos."""
        if boxes.ndim != 2 or boxes.shape[1] != 7:
            raise ValueError(f"gt_boxes must be (B, 7) [x, y, z, w, l, h, yaw], got {tuple(boxes.shape)}")
        h, w = grid_shape
        cells = self._cells(boxes[:, :2].float())
        col_row = torch.floor(cells)
        finite = torch.isfinite(boxes).all(dim=1)
        valid = finite & (col_row[:, 0] >= 0) & (col_row[:, 0] < w) & (col_row[:, 1] >= 0) & (col_row[:, 1] < h)
        col = torch.where(valid, col_row[:, 0], 0).long()
        row = torch.where(valid, col_row[:, 1], 0).long()
        return {
            "index": row * w + col,
            "valid": valid,
            "offset": cells - col_row,
            "z": boxes[:, 2:3].float(),
            "size": torch.log(boxes[:, 3:6].float().clamp(min=1e-3)),
            "rot": torch.stack([torch.sin(boxes[:, 6]), torch.cos(boxes[:, 6])], dim=1).float(),
        }

    @staticmethod
    def gather(maps: dict[str, torch.Tensor], index: torch.Tensor) -> dict[str, torch.Tensor]:
        """The regression outputs at flat locations: index (B,) -> name -> (B, channels); index (B, K)
        (several locations per sample, e.g. a detector's top K) -> name -> (B, K, channels)."""
        out = {}
        many = index.ndim == 2
        for name in REGRESSION_CHANNELS:
            flat = maps[name].flatten(2)  # (B, C, H*W)
            picked = flat.gather(2, index.view(len(index), 1, -1).expand(-1, flat.shape[1], -1))  # (B, C, K)
            out[name] = picked.transpose(1, 2) if many else picked.squeeze(2)
        return out

    def decode(self, maps: dict[str, torch.Tensor], index: torch.Tensor) -> torch.Tensor:
        """Head outputs + flat locations (B,) or (B, K) -> (B, 7) or (B, K, 7) boxes in the LiDAR frame."""
        w = maps["heatmap"].shape[-1]
        values = self.gather(maps, index)
        cells = torch.stack([index % w, torch.div(index, w, rounding_mode="floor")], dim=-1).to(values["offset"])
        xy = (cells + values["offset"]) * values["offset"].new_tensor(self.cell_size) + \
            values["offset"].new_tensor(self.origin)
        yaw = normalize_angle(torch.atan2(values["rot"][..., 0], values["rot"][..., 1]))
        return torch.cat([xy, values["z"], torch.exp(values["size"]), yaw.unsqueeze(-1)], dim=-1)

    def decode_grounding(self, maps: dict[str, torch.Tensor], logit_bonus: Optional[torch.Tensor] = None) -> dict:
        """One box per command at the heatmap argmax: ``boxes`` (B, 7), ``scores`` (B,) = the softmax probability of
        that cell over all cells (in [0, 1]), ``index`` (B,) the flat cell. ``logit_bonus`` (B, H, W) or
        (B, 1, H, W) is added to the heatmap logits first (a prior, e.g. a tracked object's last position).

        Every grounding backend decodes here, after its graph: torch, and the exported ones (as tensors)."""
        logits = maps["heatmap"].flatten(1).float()
        if logit_bonus is not None:
            logits = logits + logit_bonus.reshape(logits.shape).to(logits)
        scores, index = torch.softmax(logits, dim=1).max(dim=1)
        return {"boxes": self.decode(maps, index), "scores": scores, "index": index}


HEADS = Registry("model.head", default="center")
HEADS.register("center", GroundingHead)


def build_head(cfg: dict, in_channels: int, num_classes: int = 1) -> GroundingHead:
    return HEADS.build(cfg, in_channels, num_classes=num_classes)
