"""A text-conditioned spatial prior on the heatmap (not in the paper): "on the left", "ahead", "far away" name regions
of the BEV grid, whatever the scene holds.

The fusion can learn where a word points only through the product of the text gate with the BEV features (the
cells' coordinates among them, ``model.fusion.bev_coords``), one channel at a time; the main job's models learn the
sides slowly (held out, the `side` commands: 34 % at the main job's schedule against 77 % after 20,000 steps; its
"left" predictions lie left of the ego as often as right of it). Here every cell gets ``basis`` learned functions of
its position (x, y, range through a small MLP, the same for every command), and the command picks their mixture
from its token features: each token proposes a mixture (a linear map) and a learned score weighs the tokens (softmax
over the real ones), so the word "left" itself can set the mixture; the pooled [CLS] vector alone, tried first,
did not move the sides (a 2-layer encoder's [CLS] barely tells "left" from "right"). The bonus
``logit += mixture · psi(cell)`` is added to the heatmap logits before the softmax over cells: a log-prior over where
the referred object can be; among the objects of the named class the model then prefers the one in the named
region. The mixture map starts at zero, so the model starts as the one without it. One (B, basis) x (basis, H·W)
product per batch.

Keys (``model.spatial_prior``): ``basis`` (16), ``hidden`` (32).
"""
from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from models.fusion import bev_coordinates
from models.registry import call_with_config


class TextSpatialPrior(nn.Module):
    def __init__(self, text_channels: int, origin: Sequence[float], cell_size: Sequence[float], basis: int = 16,
                 hidden: int = 32):
        super().__init__()
        if int(basis) < 1 or int(hidden) < 1:
            raise ValueError(f"model.spatial_prior.basis and hidden must be >= 1, got {basis}, {hidden}")
        self.origin, self.cell_size = tuple(origin), tuple(cell_size)
        self.basis = nn.Sequential(nn.Linear(3, int(hidden)), nn.ReLU(), nn.Linear(int(hidden), int(basis)))
        self.token_score = nn.Linear(text_channels, 1)
        self.mixture = nn.Linear(text_channels, int(basis))
        nn.init.zeros_(self.mixture.weight)
        nn.init.zeros_(self.mixture.bias)

    def forward(self, tokens: torch.Tensor, token_mask: torch.Tensor, shape: Sequence[int]) -> torch.Tensor:
        """(B, 1, H, W) logit bonus for the commands' ``tokens`` (B, T, C) with ``token_mask`` (B, T) on a grid of
        ``shape`` (H, W)."""
        h, w = int(shape[0]), int(shape[1])
        score = self.token_score(tokens).squeeze(2).masked_fill(~token_mask, float("-inf"))
        mixture = (torch.softmax(score, dim=1).unsqueeze(1) @ self.mixture(tokens)).squeeze(1)  # (B, K)
        coords = bev_coordinates(self.origin, self.cell_size, (h, w)).to(tokens).flatten(1).t()  # (HW, 3)
        return (mixture @ self.basis(coords).t()).view(-1, 1, h, w)


def build_spatial_prior(cfg: dict | None, text_channels: int, grid: tuple) -> TextSpatialPrior | None:
    """``model.spatial_prior`` -> TextSpatialPrior on the head's ``grid`` (origin, cell size), or None."""
    if cfg is None:
        return None
    if not isinstance(cfg, dict):
        raise ValueError(f"model.spatial_prior must be a mapping (e.g. {{basis: 16}}) or null, got {cfg!r}")
    return call_with_config(TextSpatialPrior, "model.spatial_prior", text_channels, *grid, **cfg)
