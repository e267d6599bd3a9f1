"""SECOND-style 2D BEV backbone + neck (OpenPCDet ``BaseBEVBackbone``).

Each stage is a strided 3x3 conv followed by ``layer_nums[i]`` 3x3 convs; each stage output is
brought to a common resolution (transposed conv for ``upsample_strides >= 1``, strided conv for
fractional ones such as 0.5) and the results are concatenated. The output stride relative to the
input is ``prod(layer_strides[:i + 1]) / upsample_strides[i]`` and must be the same for every stage.

Keys (``model.bev_backbone``): ``layer_nums``, ``layer_strides``, ``num_filters``, ``upsample_strides``,
``num_upsample_filters`` (all lists with one entry per stage).
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import nn

from models.registry import Registry


def _bn2d(channels: int) -> nn.BatchNorm2d:
    return nn.BatchNorm2d(channels, eps=1e-3)


class SecondBEVBackbone(nn.Module):
    def __init__(self, in_channels: int, layer_nums: Sequence[int] = (3, 5), layer_strides: Sequence[int] = (1, 2),
                 num_filters: Sequence[int] = (64, 128), upsample_strides: Sequence[float] = (1, 2),
                 num_upsample_filters: Sequence[int] = (128, 128)):
        super().__init__()
        lists = {"layer_nums": layer_nums, "layer_strides": layer_strides, "num_filters": num_filters,
                 "upsample_strides": upsample_strides, "num_upsample_filters": num_upsample_filters}
        lengths = {k: len(v) for k, v in lists.items()}
        if len(set(lengths.values())) != 1 or lengths["layer_nums"] == 0:
            raise ValueError(f"model.bev_backbone lists must be non-empty and equally long, got lengths {lengths}")
        strides = []
        total = 1
        for s, up in zip(layer_strides, upsample_strides):
            total *= int(s)
            strides.append(total / float(up))
        if any(not math.isclose(s, strides[0]) for s in strides):
            raise ValueError(f"model.bev_backbone: stages end at different strides {strides}; choose upsample_strides "
                             "so that prod(layer_strides[:i+1]) / upsample_strides[i] is equal for all stages")
        self.stride = strides[0]
        blocks, deblocks = [], []
        c_in = int(in_channels)
        for n, s, c, up, c_up in zip(layer_nums, layer_strides, num_filters, upsample_strides, num_upsample_filters):
            layers = [nn.Conv2d(c_in, c, 3, stride=int(s), padding=1, bias=False), _bn2d(c), nn.ReLU()]
            for _ in range(int(n)):
                layers += [nn.Conv2d(c, c, 3, padding=1, bias=False), _bn2d(c), nn.ReLU()]
            blocks.append(nn.Sequential(*layers))
            if up >= 1:
                k = int(round(up))
                resample = nn.ConvTranspose2d(c, c_up, k, stride=k, bias=False)
            else:
                k = int(round(1 / up))
                resample = nn.Conv2d(c, c_up, k, stride=k, bias=False)
            deblocks.append(nn.Sequential(resample, _bn2d(c_up), nn.ReLU()))
            c_in = c
        self.blocks = nn.ModuleList(blocks)
        self.deblocks = nn.ModuleList(deblocks)
        self.out_channels = int(sum(num_upsample_filters))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        outs = []
        for block, deblock in zip(self.blocks, self.deblocks):
            x = block(x)
            outs.append(deblock(x))
        # odd input sizes make strided/upsampled maps differ by a cell: crop to the smallest
        h = min(o.shape[2] for o in outs)
        w = min(o.shape[3] for o in outs)
        return torch.cat([o[:, :, :h, :w] for o in outs], dim=1)


BEV_BACKBONES = Registry("model.bev_backbone", default="second")
BEV_BACKBONES.register("second", SecondBEVBackbone)


def build_bev_backbone(cfg: dict, in_channels: int) -> SecondBEVBackbone:
    return BEV_BACKBONES.build(cfg, in_channels)
