"""Window self-attention blocks over the fused BEV map (MSSG Sec. 3.3).

Each block: ``U = X + Attn(X)``, ``X' = LN(U + MLP(LN(U)))``, where Attn is multi-head scaled
dot-product attention inside non-overlapping ``window x window`` windows (the map is zero-padded to a
multiple of the window, padded cells are masked out as keys) and the MLP is SegFormer's Mix-FFN:
linear -> 3x3 conv (depthwise or full) -> GELU -> linear, the 3x3 conv widening the receptive field
across windows.

Keys (``model.wsa``): ``num_blocks`` (2), ``window_size`` (9), ``num_heads`` (4), ``mlp_ratio`` (2),
``mlp_conv`` ('depthwise' or 'full').
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from models.layout import channels_last_weight_
from models.registry import Registry


class WindowAttention(nn.Module):
    def __init__(self, dim: int, num_heads: int, window_size: int):
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"wsa: channels {dim} must be divisible by num_heads {num_heads}")
        self.num_heads, self.window = int(num_heads), int(window_size)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, H, W, C) -> (B, H, W, C)."""
        b, h, w, c = x.shape
        s = self.window
        pad_h, pad_w = (-h) % s, (-w) % s
        if pad_h or pad_w:
            x = F.pad(x, (0, 0, 0, pad_w, 0, pad_h))
        hp, wp = h + pad_h, w + pad_w
        windows = x.reshape(b, hp // s, s, wp // s, s, c).permute(0, 1, 3, 2, 4, 5).reshape(-1, s * s, c)
        qkv = self.qkv(windows).view(windows.shape[0], s * s, 3, self.num_heads, c // self.num_heads)
        q, k, v = qkv.permute(2, 0, 3, 1, 4)  # each (nW*B, heads, s*s, d)
        mask = None
        if pad_h or pad_w:
            # the real cells (no in-place slice assignment: it exports to ONNX as a broken slice_scatter)
            valid = (torch.arange(hp, device=x.device) < h)[:, None] & (torch.arange(wp, device=x.device) < w)[None, :]
            valid = valid.view(hp // s, s, wp // s, s).permute(0, 2, 1, 3).reshape(-1, s * s)
            mask = valid.repeat(b, 1)[:, None, None, :]  # keys only; every window has a real cell
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        out = self.proj(out.transpose(1, 2).reshape(windows.shape[0], s * s, c))
        out = out.view(b, hp // s, wp // s, s, s, c).permute(0, 1, 3, 2, 4, 5).reshape(b, hp, wp, c)
        return out[:, :h, :w]


class MixFFN(nn.Module):
    def __init__(self, dim: int, hidden: int, conv: str = "depthwise"):
        super().__init__()
        if conv not in ("depthwise", "full"):
            raise ValueError(f"wsa.mlp_conv must be 'depthwise' or 'full', got {conv!r}")
        self.fc1 = nn.Linear(dim, hidden)
        self.conv = nn.Conv2d(hidden, hidden, 3, padding=1, groups=hidden if conv == "depthwise" else 1)
        if conv == "depthwise":  # it runs on channels-last memory (forward): see models/layout.py
            channels_last_weight_(self.conv)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, H, W, C) -> (B, H, W, C); the conv runs on the channels-last memory as is (no copy)."""
        h = self.conv(self.fc1(x).permute(0, 3, 1, 2)).permute(0, 2, 3, 1)
        return self.fc2(F.gelu(h))


class WSABlock(nn.Module):
    def __init__(self, dim: int, num_heads: int = 4, window_size: int = 9, mlp_ratio: float = 2.0,
                 mlp_conv: str = "depthwise"):
        super().__init__()
        self.attn = WindowAttention(dim, num_heads, window_size)
        self.norm1 = nn.LayerNorm(dim)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = MixFFN(dim, int(dim * mlp_ratio), mlp_conv)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, H, W, C) -> (B, H, W, C)."""
        u = x + self.attn(x)
        return self.norm2(u + self.mlp(self.norm1(u)))


class WSA(nn.Module):
    """A stack of WSA blocks on a (B, C, H, W) map, run channels-last inside (LayerNorm and the linear
    layers act per cell), so the only layout copy is the one at the entry."""

    def __init__(self, channels: int, num_blocks: int = 2, num_heads: int = 4, window_size: int = 9,
                 mlp_ratio: float = 2.0, mlp_conv: str = "depthwise"):
        super().__init__()
        self.blocks = nn.ModuleList([WSABlock(channels, num_heads, window_size, mlp_ratio, mlp_conv)
                                     for _ in range(int(num_blocks))])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = x.permute(0, 2, 3, 1).contiguous()
        for block in self.blocks:
            y = block(y)
        return y.permute(0, 3, 1, 2)  # logical (B, C, H, W) in channels-last memory, which convs accept


WSA_STACKS = Registry("model.wsa", default="window")
WSA_STACKS.register("window", WSA)


def build_wsa(cfg: dict, channels: int) -> WSA:
    return WSA_STACKS.build(cfg, channels)
