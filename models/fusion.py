"""Cross-modal fusion of the BEV map with the command feature (MSSG eq. 4).

``f_x = (f_text W_t) ⊙ g(f_bev)``: the text vector is projected into the BEV feature space and
broadcast over every BEV cell, so each location's features are gated by the command.
``g`` is a 1x1 conv + BN + ReLU. The BEV input is a list of maps on the same grid (the point BEV map,
then the image BEV map when the model has an image branch), merged first: the paper's token fusion
``G([L; P; I])``, a channel concatenation by default, or an element-wise sum / product (Sec. 3.4).

Keys (``model.fusion``): ``channels`` (the fused width, default 128), ``bev_merge`` (``concat`` |
``add`` | ``multiply``; add/multiply need maps of equal width).
"""
from __future__ import annotations

import functools
from typing import Sequence

import torch
from torch import nn


BEV_MERGES = {"concat": lambda maps: torch.cat(maps, dim=1), "add": lambda maps: functools.reduce(torch.add, maps),
              "multiply": lambda maps: functools.reduce(torch.mul, maps)}


class TextBEVFusion(nn.Module):
    def __init__(self, bev_channels: Sequence[int], text_channels: int, channels: int = 128, bev_merge: str = "concat"):
        super().__init__()
        self.bev_channels = [int(c) for c in bev_channels]
        if bev_merge not in BEV_MERGES:
            raise ValueError(f"model.fusion.bev_merge must be one of {list(BEV_MERGES)}, got {bev_merge!r}")
        if bev_merge != "concat" and len(set(self.bev_channels)) > 1:
            raise ValueError(f"model.fusion.bev_merge={bev_merge!r} needs BEV maps of equal width, "
                             f"got {self.bev_channels}")
        self.bev_merge = bev_merge
        merged = sum(self.bev_channels) if bev_merge == "concat" else self.bev_channels[0]
        self.bev_proj = nn.Sequential(nn.Conv2d(merged, channels, 1, bias=False),
                                      nn.BatchNorm2d(channels, eps=1e-3), nn.ReLU())
        self.text_proj = nn.Linear(text_channels, channels, bias=False)  # W_t
        self.out_channels = int(channels)

    def forward(self, bev_maps: Sequence[torch.Tensor], text: torch.Tensor) -> torch.Tensor:
        got = [m.shape[1] for m in bev_maps]
        if got != self.bev_channels:
            raise ValueError(f"fusion expects BEV maps with channels {self.bev_channels}, got {got}")
        bev = self.bev_proj(BEV_MERGES[self.bev_merge](list(bev_maps)))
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
