"""MSSG training loss (Sec. 3.3): masked softmax confidence + L1 regression at the GT centre.

- Binary mask map (BMM): in training mode every BEV location is kept with probability ``gamma`` and
  the GT centre cell always, so the one positive is not drowned by ~32k negatives. In eval mode (a
  validation loss) all locations are kept, the softmax of ``predict``.
- ``L_conf = -log p(gt)`` with ``p`` the softmax over the kept locations (the one-hot ``-sum g log p``).
- ``L_reg``: L1 between the head's regression at the GT cell and the encoded GT box (offset 2, z 1,
  log size 3, sin/cos 2), summed over those 8 values (CenterPoint's normalisation, for which its 0.25
  weight was tuned).
- ``L = L_conf + reg_weight * L_reg``, each averaged over the samples whose GT centre falls inside
  the BEV grid; samples outside are skipped and counted in ``num_skipped``.

Keys (``model.loss``): ``gamma`` (0.4), ``reg_weight`` (0.25), ``code_weights`` (optional per-part
weights, e.g. {offset: 1, z: 1, size: 1, rot: 1}).
"""
from __future__ import annotations

from typing import Optional

import torch
from torch import nn

from models.heads import REGRESSION_CHANNELS, CenterGridCoder


def sample_location_mask(num_locations: int, target_index: torch.Tensor, gamma: float,
                         generator: Optional[torch.Generator] = None) -> torch.Tensor:
    """Bool (B, num_locations): each location kept with probability gamma, the target always."""
    if not 0.0 < gamma <= 1.0:
        raise ValueError(f"loss gamma must be in (0, 1], got {gamma}")
    b = len(target_index)
    rand = torch.rand(b, num_locations, device=target_index.device, generator=generator)
    mask = rand < gamma
    mask[torch.arange(b, device=target_index.device), target_index] = True
    return mask


def masked_softmax_nll(logits: torch.Tensor, mask: torch.Tensor, target_index: torch.Tensor) -> torch.Tensor:
    """-log p(target) with p = b exp(h) / sum(b exp(h)) over the kept locations: (B, L) -> (B,)."""
    masked = logits.float().masked_fill(~mask, float("-inf"))
    log_p = torch.log_softmax(masked, dim=1)
    return -log_p.gather(1, target_index.view(-1, 1)).squeeze(1)


class GroundingLoss(nn.Module):
    def __init__(self, gamma: float = 0.4, reg_weight: float = 0.25, code_weights: Optional[dict] = None):
        super().__init__()
        if not 0.0 < gamma <= 1.0:
            raise ValueError(f"model.loss.gamma must be in (0, 1], got {gamma}")
        unknown = set(code_weights or {}) - set(REGRESSION_CHANNELS)
        if unknown:
            raise ValueError(f"model.loss.code_weights: unknown parts {sorted(unknown)}; "
                             f"known: {list(REGRESSION_CHANNELS)}")
        self.gamma = float(gamma)
        self.reg_weight = float(reg_weight)
        self.code_weights = {name: float((code_weights or {}).get(name, 1.0)) for name in REGRESSION_CHANNELS}

    def forward(self, outputs: dict[str, torch.Tensor], gt_boxes: torch.Tensor,
                coder: CenterGridCoder) -> dict[str, torch.Tensor]:
        heatmap = outputs["heatmap"]
        logits = heatmap.flatten(1)
        targets = coder.encode(gt_boxes, heatmap.shape[-2:])
        valid = targets["valid"]
        num_valid = int(valid.sum())
        result = {"num_skipped": torch.tensor(float(len(valid) - num_valid), device=logits.device)}
        if num_valid == 0:
            # keep the graph connected so backward() works (e.g. every GT outside a cropped grid)
            zero = sum(o.sum() for o in outputs.values()) * 0.0
            result.update(loss=zero, loss_conf=zero.detach(), loss_reg=zero.detach(),
                          **{f"loss_{name}": zero.detach() for name in REGRESSION_CHANNELS})
            return result
        index = targets["index"][valid]
        logits = logits[valid]
        gamma = self.gamma if self.training else 1.0
        mask = sample_location_mask(logits.shape[1], index, gamma) if gamma < 1.0 else torch.ones_like(
            logits, dtype=torch.bool)
        loss_conf = masked_softmax_nll(logits, mask, index).mean()
        predicted = CenterGridCoder.gather({k: v[valid] for k, v in outputs.items()}, index)
        parts = {}
        for name in REGRESSION_CHANNELS:
            parts[name] = (predicted[name].float() - targets[name][valid]).abs().sum(dim=1).mean()
        loss_reg = sum(self.code_weights[name] * parts[name] for name in REGRESSION_CHANNELS)
        result.update(loss=loss_conf + self.reg_weight * loss_reg, loss_conf=loss_conf.detach(),
                      loss_reg=loss_reg.detach(), **{f"loss_{k}": v.detach() for k, v in parts.items()})
        return result


def build_loss(cfg: Optional[dict]) -> GroundingLoss:
    try:
        return GroundingLoss(**(cfg or {}))
    except TypeError as e:
        raise ValueError(f"model.loss: {e}") from None
