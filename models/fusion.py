"""Cross-modal fusion of the BEV map with the command feature (MSSG eq. 4).

``f_x = (f_text W_t) ⊙ g(f_bev)``: the text vector is projected into the BEV feature space and
broadcast over every BEV cell, so each location's features are gated by the command.
``g`` is a 1x1 conv + BN + ReLU. The BEV input is a list of maps on the same grid (the point BEV map,
then the image BEV map when the model has an image branch), merged first: the paper's token fusion
``G([L; P; I])``, a channel concatenation by default, or an element-wise sum / product (Sec. 3.4).

Keys (``model.fusion``): ``channels`` (the fused width, default 128), ``bev_merge`` (``concat`` |
``add`` | ``multiply``; add/multiply need maps of equal width), ``bev_coords`` (false): append each cell
centre's LiDAR-frame x, y and range (in units of ``COORD_SCALE_M``) to the merged map before ``g``.
Convolutions and window attention are translation invariant, so without them the model cannot tell
"the car on the left" or "the nearest car" from any other car (not in the paper; CoordConv, Liu et al. 2018).
``late`` (false, the paper): MSSG runs its WSA blocks on ``g(f_bev)`` before the text product instead of after
it, so the context blocks run once per cloud and only the product and the head run per command (with grouped
batches, many commands of a keyframe for little more than the cost of one; not in the paper).
``word_attention`` (0, the paper: off; else the key width, e.g. 32): each cell attends over the command's tokens
(query from the cell's ``g`` features, keys and values from the token features, padding masked) and adds the
result to the command vector before the product, so the gate can differ per cell: "left of the bus" can weigh
"left" and "bus" where they matter instead of one [CLS] vector everywhere (LidaRefer's word-level
cross-attention; not in the paper). The value projection starts at zero, so training starts from the paper's
fusion.
"""
from __future__ import annotations

import functools
from typing import Sequence

import torch
from torch import nn

from models.heads import cell_centers
from models.inputs import per_command
from models.registry import Registry

COORD_SCALE_M = 50.0
BEV_MERGES = {"concat": lambda maps: torch.cat(maps, dim=1), "add": lambda maps: functools.reduce(torch.add, maps),
              "multiply": lambda maps: functools.reduce(torch.mul, maps)}


def bev_coordinates(origin: Sequence[float], cell_size: Sequence[float], shape: Sequence[int]) -> torch.Tensor:
    """(3, H, W): x, y and range of every cell centre (row = y, column = x), divided by COORD_SCALE_M."""
    h, w = int(shape[0]), int(shape[1])
    xs, ys = cell_centers(origin, cell_size, (h, w))
    x, y = xs.view(1, w).expand(h, w), ys.view(h, 1).expand(h, w)
    return torch.stack([x, y, torch.hypot(x, y)]) / COORD_SCALE_M


class TextBEVFusion(nn.Module):
    def __init__(self, bev_channels: Sequence[int], text_channels: int, channels: int = 128, bev_merge: str = "concat",
                 bev_coords: bool = False, grid: tuple[Sequence[float], Sequence[float]] | None = None,
                 late: bool = False, word_attention: int = 0):
        super().__init__()
        self.late = bool(late)
        if int(word_attention) < 0:
            raise ValueError(f"model.fusion.word_attention must be 0 (off) or a key width > 0, got {word_attention}")
        if bev_coords and grid is None:
            raise ValueError("model.fusion.bev_coords needs the BEV grid (origin, cell size) of the model")
        self.grid = (tuple(grid[0]), tuple(grid[1])) if bev_coords else None
        self.bev_channels = [int(c) for c in bev_channels]
        if bev_merge not in BEV_MERGES:
            raise ValueError(f"model.fusion.bev_merge must be one of {list(BEV_MERGES)}, got {bev_merge!r}")
        if bev_merge != "concat" and len(set(self.bev_channels)) > 1:
            raise ValueError(f"model.fusion.bev_merge={bev_merge!r} needs BEV maps of equal width, "
                             f"got {self.bev_channels}")
        self.bev_merge = bev_merge
        merged = sum(self.bev_channels) if bev_merge == "concat" else self.bev_channels[0]
        merged += 3 if bev_coords else 0
        self.bev_proj = nn.Sequential(nn.Conv2d(merged, channels, 1, bias=False),
                                      nn.BatchNorm2d(channels, eps=1e-3), nn.ReLU())
        self.text_proj = nn.Linear(text_channels, channels, bias=False)  # W_t
        self.out_channels = int(channels)
        self.word_attention = int(word_attention)
        if self.word_attention:
            self.word_query = nn.Conv2d(channels, self.word_attention, 1)
            self.word_key = nn.Linear(text_channels, self.word_attention)
            self.word_value = nn.Linear(text_channels, channels, bias=False)
            nn.init.zeros_(self.word_value.weight)

    def forward(self, bev_maps: Sequence[torch.Tensor], text: torch.Tensor, tokens: torch.Tensor | None = None,
                token_mask: torch.Tensor | None = None) -> torch.Tensor:
        return self.modulate(self.project(bev_maps), text, tokens, token_mask)

    def modulate(self, bev: torch.Tensor, text: torch.Tensor, tokens: torch.Tensor | None = None,
                 token_mask: torch.Tensor | None = None, cloud_index: torch.Tensor | None = None) -> torch.Tensor:
        """``(f_text W_t) * bev``: the language part, one row of ``text`` per command; with ``word_attention``,
        + each cell's attention read of ``tokens`` (B, T, C_text), ``token_mask`` (B, T). ``bev`` is one map per
        command, or with ``cloud_index`` (B,) one per cloud: the command-free query then runs once per cloud."""
        gate = self.text_proj(text)[:, :, None, None]
        bev = bev.contiguous()  # WSA's output is channels-last: the product and the per-command head run on NCHW
        if not self.word_attention:
            return gate * per_command(bev, cloud_index)
        if tokens is None or token_mask is None:
            raise ValueError("model.fusion.word_attention needs the command's token features and mask")
        query = per_command(self.word_query(bev), cloud_index).flatten(2).transpose(1, 2)  # (B, HW, d)
        bev = per_command(bev, cloud_index)
        c, h, w = bev.shape[1:]
        scores = query @ self.word_key(tokens).transpose(1, 2) * self.word_attention ** -0.5  # (B, HW, T)
        scores = scores.masked_fill(~token_mask[:, None, :], float("-inf"))
        read = torch.softmax(scores, dim=2) @ self.word_value(tokens)  # (B, HW, C)
        return (gate + read.transpose(1, 2).reshape(read.shape[0], c, h, w)) * bev  # (one map may serve B)

    def project(self, bev_maps: Sequence[torch.Tensor]) -> torch.Tensor:
        """``g``: merge the BEV maps (+ the cells' coordinates) and project them; command-free."""
        got = [m.shape[1] for m in bev_maps]
        if got != self.bev_channels:
            raise ValueError(f"fusion expects BEV maps with channels {self.bev_channels}, got {got}")
        merged = BEV_MERGES[self.bev_merge](list(bev_maps))
        if self.grid is not None:
            coords = bev_coordinates(*self.grid, merged.shape[2:]).to(merged)
            merged = torch.cat([merged, coords.expand(merged.shape[0], -1, -1, -1)], dim=1)
        return self.bev_proj(merged)


FUSIONS = Registry("model.fusion", default="product")
FUSIONS.register("product", TextBEVFusion)


def build_fusion(cfg: dict, bev_channels: Sequence[int], text_channels: int,
                 grid: tuple[Sequence[float], Sequence[float]] | None = None) -> TextBEVFusion:
    """``grid`` = (origin, cell size) of the BEV map in metres, used by ``bev_coords``."""
    return FUSIONS.build(cfg, bev_channels, text_channels, grid=grid)
