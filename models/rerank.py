"""Candidate re-ranking: a small text-conditioned transformer over the heatmap's peak cells (issue 14's "small
text-conditioned attention over candidate cells"; not in the paper).

After the head, every cell's logit was made from its own neighbourhood: the late fusion's text product and the
head's 3x3 convolution are local. "The second car on the right" or "the car behind the white van" compare
objects across the scene. So the ``candidates`` highest peaks of the heatmap (cells equal to the 3x3 max around
them, so that one object does not fill the list) are gathered with their fused features, their logit and their
position (x, y, range, as the fusion's ``bev_coords``); ``layers`` pre-norm blocks of self-attention among the
candidates (with a learned bias from each pair's offset: who is closer, who is behind whom), cross-attention to
the command's tokens and an MLP give each candidate a logit change, added in place. The output layer starts at
zero, so the model starts as the one without it. The candidates are picked without gradient; the grounding loss
trains the rest through the changed logits. A few thousand multiply-adds per candidate; one command at a time.

Keys (``model.rerank``): ``candidates`` (16), ``dim`` (64), ``heads`` (4), ``layers`` (2).
"""
from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from models.fusion import bev_coordinates
from models.registry import call_with_config


def _attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, bias: torch.Tensor | None = None,
            key_mask: torch.Tensor | None = None) -> torch.Tensor:
    """(B, heads, N, d) attention as plain matmul + softmax (exports to ONNX / OpenVINO as it is)."""
    scores = q @ k.transpose(-1, -2) * (q.shape[-1] ** -0.5)
    if bias is not None:
        scores = scores + bias
    if key_mask is not None:
        scores = scores.masked_fill(~key_mask[:, None, None, :], float("-inf"))
    return torch.softmax(scores, dim=-1) @ v


class _Block(nn.Module):
    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.norm_self, self.norm_cross, self.norm_mlp = nn.LayerNorm(dim), nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.self_out = nn.Linear(dim, dim)
        self.cross_q, self.cross_kv, self.cross_out = nn.Linear(dim, dim), nn.Linear(dim, 2 * dim), nn.Linear(dim, dim)
        self.mlp = nn.Sequential(nn.Linear(dim, 2 * dim), nn.GELU(), nn.Linear(2 * dim, dim))

    def _split(self, x: torch.Tensor) -> torch.Tensor:  # (B, N, D) -> (B, heads, N, D / heads)
        b, n, d = x.shape
        return x.view(b, n, self.heads, d // self.heads).transpose(1, 2)

    def _merge(self, x: torch.Tensor) -> torch.Tensor:
        b, h, n, d = x.shape
        return x.transpose(1, 2).reshape(b, n, h * d)

    def forward(self, x, tokens, token_mask, pair_bias):
        q, k, v = self.qkv(self.norm_self(x)).chunk(3, dim=-1)
        x = x + self.self_out(self._merge(_attend(self._split(q), self._split(k), self._split(v), pair_bias)))
        k, v = self.cross_kv(tokens).chunk(2, dim=-1)
        q = self.cross_q(self.norm_cross(x))
        x = x + self.cross_out(self._merge(_attend(self._split(q), self._split(k), self._split(v),
                                                   key_mask=token_mask)))
        return x + self.mlp(self.norm_mlp(x))


class CandidateReranker(nn.Module):
    """Heatmap (B, 1, H, W) + the fused map the head read (B, C, H, W) + tokens (B, T, C_t), mask (B, T) ->
    the heatmap with its ``candidates`` peak cells' logits changed."""

    def __init__(self, in_channels: int, text_channels: int, origin: Sequence[float], cell_size: Sequence[float],
                 candidates: int = 16, dim: int = 64, heads: int = 4, layers: int = 2):
        super().__init__()
        if int(candidates) < 2 or int(layers) < 1 or int(dim) % int(heads):
            raise ValueError(f"model.rerank: candidates >= 2, layers >= 1 and dim divisible by heads, got "
                             f"candidates={candidates}, layers={layers}, dim={dim}, heads={heads}")
        self.candidates, self.heads = int(candidates), int(heads)
        self.grid = (tuple(float(v) for v in origin), tuple(float(v) for v in cell_size))
        self.cell_in = nn.Linear(in_channels + 4, dim)  # features, logit, x, y, range
        self.token_in = nn.Linear(text_channels, dim)
        self.pair = nn.Sequential(nn.Linear(3, 16), nn.ReLU(), nn.Linear(16, self.heads * int(layers)))
        self.blocks = nn.ModuleList(_Block(dim, self.heads) for _ in range(int(layers)))
        self.out = nn.Linear(dim, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, heatmap: torch.Tensor, fused: torch.Tensor, tokens: torch.Tensor,
                token_mask: torch.Tensor) -> torch.Tensor:
        b, _, h, w = heatmap.shape
        logits = heatmap.flatten(1)
        with torch.no_grad():
            peak = heatmap == nn.functional.max_pool2d(heatmap, 3, stride=1, padding=1)
            index = logits.masked_fill(~peak.flatten(1), float("-inf")).topk(min(self.candidates, h * w), dim=1)[1]
        features = fused.flatten(2).gather(2, index[:, None, :].expand(-1, fused.shape[1], -1)).transpose(1, 2)
        base = logits.gather(1, index)                                                     # (B, K)
        coords = bev_coordinates(*self.grid, (h, w)).to(fused).flatten(1)                  # (3, HW)
        where = coords[:, index].permute(1, 2, 0)                                          # (B, K, 3)
        x = self.cell_in(torch.cat([features, base.unsqueeze(-1), where], dim=-1))
        pair = self.pair(where[:, :, None, :] - where[:, None, :, :]).permute(0, 3, 1, 2)  # (B, heads*L, K, K)
        text = self.token_in(tokens)
        mask = token_mask.to(tokens.device).bool()
        for i, block in enumerate(self.blocks):
            x = block(x, text, mask, pair[:, i * self.heads:(i + 1) * self.heads])
        changed = base + self.out(x).squeeze(-1).to(base.dtype)
        return logits.scatter(1, index, changed).view(b, 1, h, w)


def build_rerank(cfg: dict | None, in_channels: int, text_channels: int, grid: tuple) -> CandidateReranker | None:
    """``model.rerank`` -> CandidateReranker on the fused map (``in_channels``) of the head's ``grid``, or None."""
    if cfg is None:
        return None
    if not isinstance(cfg, dict):
        raise ValueError(f"model.rerank must be a mapping (e.g. {{candidates: 16}}) or null, got {cfg!r}")
    return call_with_config(CandidateReranker, "model.rerank", in_channels, text_channels, *grid, **cfg)
