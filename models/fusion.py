"""Cross-modal fusion of the BEV map with the command feature (MSSG eq. 4).

``f_x = (f_text W_t) ⊙ g(f_bev)``: the text vector is projected into the BEV feature space and
broadcast over every BEV cell, so each location's features are gated by the command.
``g`` is a 1x1 conv + BN + ReLU. The BEV input is a list of maps concatenated on channels: today
the point BEV map alone; an image BEV map (same grid) is appended there by the image branch.

Keys (``model.fusion``): ``channels`` (the fused width, default 128).
"""
from __future__ import annotations

from typing import Sequence

import torch
from torch import nn


class TextBEVFusion(nn.Module):
    def __init__(self, bev_channels: Sequence[int], text_channels: int, channels: int = 128):
        super().__init__()
        self.bev_channels = [int(c) for c in bev_channels]
        self.bev_proj = nn.Sequential(nn.Conv2d(sum(self.bev_channels), channels, 1, bias=False),
                                      nn.BatchNorm2d(channels, eps=1e-3), nn.ReLU())
        self.text_proj = nn.Linear(text_channels, channels, bias=False)  # W_t
        self.out_channels = int(channels)

    def forward(self, bev_maps: Sequence[torch.Tensor], text: torch.Tensor) -> torch.Tensor:
        got = [m.shape[1] for m in bev_maps]
        if got != self.bev_channels:
            raise ValueError(f"fusion expects BEV maps with channels {self.bev_channels}, got {got}")
        bev = self.bev_proj(torch.cat(list(bev_maps), dim=1))
        return self.text_proj(text)[:, :, None, None] * bev


def build_fusion(cfg: dict, bev_channels: Sequence[int], text_channels: int) -> TextBEVFusion:
    cfg = dict(cfg)
    kind = cfg.pop("type", "product")
    if kind != "product":
        raise ValueError(f"model.fusion.type must be 'product', got {kind!r}")
    try:
        return TextBEVFusion(bev_channels, text_channels, **cfg)
    except TypeError as e:
        raise ValueError(f"model.fusion: {e}") from None
