"""Weights in their gradients' memory layout.

A conv that runs on channels-last input gives its weight a channels-last gradient. For a depthwise (C, 1, k, k)
or a 1x1 (O, I, 1, 1) weight that is the same memory as the contiguous layout, only with other strides; DDP's
reducer compares strides, so it copies such a gradient at every step and warns "Grad strides do not match bucket
view strides". Giving the weight the gradient's strides up front costs nothing and changes no number.
"""
from __future__ import annotations

import torch
from torch import nn


def channels_last_weight_(conv: nn.Conv2d) -> nn.Conv2d:
    """Give ``conv.weight`` channels-last strides in place (``contiguous(memory_format=channels_last)`` would keep
    such a weight as it is, since it already counts as channels-last contiguous)."""
    weight = conv.weight.data
    conv.weight.data = torch.empty_like(weight, memory_format=torch.channels_last).copy_(weight)
    return conv
