"""Text-conditioned attention over candidate cells (``model.candidates``; issue 14, not in the paper).

The paper's fusion multiplies one [CLS] vector into every cell and its WSA blocks see 9 x 9-cell windows, so a
command decided by comparing objects ("the second car", "the truck behind the bus", "the one on the left") or by
words the [CLS] summary loses has no path to the answer. LidaRefer (arXiv 2411.04351) credits its gains to
word-level cross-attention on object-centric features; this is the smallest form of that inside MSSG:

- the K cells of each cloud that the auxiliary detection head (``model.aux_detection``, trained on every
  annotated object) rates most object-like are the candidates (a top-K, no NMS);
- each candidate is described by the command-free BEV context at its cell, the detector's 10 class logits there
  (detached: the grounding loss does not reshape the detector) and its position (x, y, range / 50 m);
- ``layers`` pre-norm transformer decoder layers run per command: the candidates attend to each other (the
  comparison) and to the command's token features (word level);
- each candidate's score is added to the grounding heatmap logit of its cell. The output stays one heatmap,
  decoded by the same argmax (single shot, one box per command); cells outside the top K keep their logit.
  The score layer starts at zero, so training starts from plain MSSG.

The target cell is not forced into the candidates in training: it would be the one candidate the detector did
not rank, a cue that does not exist at test time (measured: 23.5 against 28.1 BEV AP@A without it).

Keys (``model.candidates``): ``k`` (32), ``channels`` (64), ``layers`` (2), ``heads`` (4).
"""
from __future__ import annotations

from typing import Optional, Sequence

import torch
from torch import nn

from models.classes import NUM_CLASSES
from models.fusion import bev_coordinates
from models.registry import call_with_config


POSITION_SCALE = 4.0  # bev_coordinates are x / 50 m: spread them to about [-2, 5] for the MLP


class CandidateRanker(nn.Module):
    def __init__(self, context_channels: int, text_channels: int, grid: tuple[Sequence[float], Sequence[float]],
                 k: int = 32, channels: int = 64, layers: int = 2, heads: int = 4):
        super().__init__()
        if int(k) < 1 or int(layers) < 1:
            raise ValueError(f"model.candidates: need k >= 1 and layers >= 1, got k={k}, layers={layers}")
        if int(channels) % int(heads):
            raise ValueError(f"model.candidates: channels {channels} must be divisible by heads {heads}")
        self.k = int(k)
        self.grid = (tuple(float(v) for v in grid[0]), tuple(float(v) for v in grid[1]))
        self.candidate_in = nn.Linear(int(context_channels) + NUM_CLASSES, int(channels))
        # position through its own MLP: "left of", "second closest" are comparisons of coordinates
        self.position_in = nn.Sequential(nn.Linear(3, int(channels)), nn.ReLU(), nn.Linear(int(channels), int(channels)))
        self.text_in = nn.Linear(int(text_channels), int(channels))
        self.layers = nn.ModuleList(
            nn.TransformerDecoderLayer(int(channels), int(heads), dim_feedforward=2 * int(channels), dropout=0.0,
                                       batch_first=True, norm_first=True) for _ in range(int(layers)))
        self.norm = nn.LayerNorm(int(channels))
        self.score = nn.Linear(int(channels), 1)
        nn.init.zeros_(self.score.weight)
        nn.init.zeros_(self.score.bias)

    def select(self, det_heatmap: torch.Tensor) -> torch.Tensor:
        """(clouds, classes, H, W) detector logits -> (clouds, K) flat cells, most object-like first."""
        objectness = det_heatmap.detach().amax(dim=1).flatten(1)
        return objectness.topk(min(self.k, objectness.shape[1]), dim=1).indices

    def forward(self, heatmap: torch.Tensor, context: torch.Tensor, det_heatmap: torch.Tensor,
                cloud_index: Optional[torch.Tensor], tokens: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """``heatmap`` (commands, 1, H, W) + each candidate's score at its cell.

        ``context`` (clouds, C, H, W) and ``det_heatmap`` (clouds, 10, H, W) are per cloud, ``cloud_index``
        (commands,) maps each command to its cloud (None: one command per cloud); ``tokens`` (commands, T, C_t)
        and ``mask`` (commands, T) are the command's token features."""
        clouds, _, h, w = context.shape
        cells = self.select(det_heatmap)  # (clouds, K)
        coords = bev_coordinates(*self.grid, (h, w)).to(context).flatten(1)  # (3, H*W)
        per_cloud = torch.cat([context.flatten(2), det_heatmap.detach().flatten(2).to(context),
                               coords.expand(clouds, -1, -1)], dim=1)  # (clouds, C + 10 + 3, H*W)
        if cloud_index is None:
            cloud_index = torch.arange(clouds, device=context.device)
        cells = cells[cloud_index]  # (commands, K)
        feats = per_cloud[cloud_index].gather(2, cells[:, None, :].expand(-1, per_cloud.shape[1], -1))
        feats = feats.transpose(1, 2)  # (commands, K, C + 10 + 3)
        x = self.candidate_in(feats[..., :-3]) + self.position_in(feats[..., -3:] * POSITION_SCALE)
        memory = self.text_in(tokens.to(x))
        padding = ~mask.to(device=x.device, dtype=torch.bool)
        for layer in self.layers:
            x = layer(x, memory, memory_key_padding_mask=padding)
        scores = self.score(self.norm(x)).squeeze(-1).to(heatmap.dtype)  # (commands, K)
        return heatmap.flatten(1).scatter_add(1, cells, scores).view_as(heatmap)


def build_candidates(cfg: Optional[dict], context_channels: int, text_channels: int,
                     grid: tuple[Sequence[float], Sequence[float]]) -> Optional[CandidateRanker]:
    if cfg is None:
        return None
    return call_with_config(CandidateRanker, "model.candidates", context_channels, text_channels, grid, **cfg)
