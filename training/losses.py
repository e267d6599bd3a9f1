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

- With ``model.attributes`` (models.attributes) and ``attribute_labels`` (each command's first attribute
  word, K = none): ``+ attribute_weight * (L_text + L_image)``, the cross-entropy of the command's attribute
  logits over all samples, and of the image attribute logits at the GT centre cell over the samples that
  name one.

Keys (``model.loss``): ``gamma`` (0.4), ``reg_weight`` (0.25), ``code_weights`` (optional per-part
weights, e.g. {offset: 1, z: 1, size: 1, rot: 1}), ``attribute_weight`` (1.0), ``target_sigma`` (0: the paper's
one-hot target; > 0, in cells: a Gaussian around the GT centre, normalised over the kept cells, so the
neighbours of the right cell on the right object are not pushed down as negatives; training only),
``reg_radius`` (0: L_reg at the GT cell only, the paper; r > 0: also at the cells of its (2r + 1)^2 window, each
with the offset seen from that cell, weighted exp(-(d^2 - d0^2) / 2) by its centre's distance d to the GT centre:
the argmax of a Gaussian-trained heatmap often lands next to the GT cell, whose regression was never trained).

Also here: the CenterPoint detector's loss (:class:`DetectionLoss`: Gaussian heatmap targets, focal
loss, L1 at every object's centre) and the GBD matching loss (:class:`GBDLoss`).
"""
from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F
from torch import nn

from models.boxes import bev_iou_paired
from models.heads import REGRESSION_CHANNELS, CenterGridCoder
from models.registry import Registry
from training.classes import iou_threshold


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


def gaussian_cell_target(target_index: torch.Tensor, offset: torch.Tensor, grid_shape, sigma: float) -> torch.Tensor:
    """(B, H*W) weights exp(-d^2 / 2 sigma^2) of each cell centre's distance d (cells) to the GT centre, the GT cell
    1.0 at most: the soft confidence target of ``model.loss.target_sigma``."""
    h, w = int(grid_shape[0]), int(grid_shape[1])
    centre_x = (target_index % w).float() + offset[:, 0]
    centre_y = torch.div(target_index, w, rounding_mode="floor").float() + offset[:, 1]
    xs = torch.arange(w, device=offset.device, dtype=torch.float32) + 0.5
    ys = torch.arange(h, device=offset.device, dtype=torch.float32) + 0.5
    d2 = (ys[None, :, None] - centre_y[:, None, None]) ** 2 + (xs[None, None, :] - centre_x[:, None, None]) ** 2
    return torch.exp(-d2 / (2.0 * sigma ** 2)).flatten(1)


def regression_window(target_index: torch.Tensor, offset: torch.Tensor, grid_shape, radius: int):
    """The cells where the regression is trained: the GT cell and, with ``radius`` r > 0, its (2r + 1)^2 window,
    since the heatmap argmax (Gaussian target) often lands next to the GT cell and decodes that cell's regression.

    Returns ``cells`` (N, K) flat indices, ``weights`` (N, K): exp(-(d^2 - d0^2) / 2) of each cell centre's distance
    d (cells) to the GT centre, d0 the GT cell's, so the GT cell weighs 1 as with r = 0 and cells outside the grid
    0; and ``shift`` (1, K, 2): each cell's (column, row) offset from the GT cell, subtracted from the offset
    target."""
    h, w = int(grid_shape[0]), int(grid_shape[1])
    steps = torch.arange(-radius, radius + 1, device=target_index.device)
    dy, dx = torch.meshgrid(steps, steps, indexing="ij")
    shift = torch.stack([dx.flatten(), dy.flatten()], dim=1)  # (K, 2) column, row
    row = torch.div(target_index, w, rounding_mode="floor")[:, None] + shift[None, :, 1]
    col = (target_index % w)[:, None] + shift[None, :, 0]
    inside = (row >= 0) & (row < h) & (col >= 0) & (col < w)
    cells = torch.where(inside, row * w + col, target_index[:, None])
    centre = offset.float()[:, None, :] - 0.5  # the GT centre relative to the GT cell's centre
    d2 = ((centre - shift[None].float()) ** 2).sum(dim=2) - (centre ** 2).sum(dim=2)
    weights = torch.exp(-0.5 * d2) * inside
    return cells, weights, shift[None].float()


def masked_log_softmax(logits: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """log p with p = b exp(h) / sum(b exp(h)) over the kept locations (-inf where dropped): (B, L) -> (B, L)."""
    return torch.log_softmax(logits.float().masked_fill(~mask, float("-inf")), dim=1)


def masked_softmax_nll(logits: torch.Tensor, mask: torch.Tensor, target_index: torch.Tensor) -> torch.Tensor:
    """-log p(target) with p the :func:`masked_log_softmax` over the kept locations: (B, L) -> (B,)."""
    return -masked_log_softmax(logits, mask).gather(1, target_index.view(-1, 1)).squeeze(1)


class GroundingLoss(nn.Module):
    def __init__(self, gamma: float = 0.4, reg_weight: float = 0.25, code_weights: Optional[dict] = None,
                 attribute_weight: float = 1.0, target_sigma: float = 0.0, reg_radius: int = 0):
        super().__init__()
        if int(reg_radius) != reg_radius or reg_radius < 0:
            raise ValueError(f"model.loss.reg_radius must be an integer >= 0 (0: the GT cell only), got {reg_radius}")
        self.reg_radius = int(reg_radius)
        if target_sigma < 0:
            raise ValueError(f"model.loss.target_sigma must be >= 0 (0: the paper's one-hot target), got {target_sigma}")
        self.target_sigma = float(target_sigma)
        if not 0.0 < gamma <= 1.0:
            raise ValueError(f"model.loss.gamma must be in (0, 1], got {gamma}")
        unknown = set(code_weights or {}) - set(REGRESSION_CHANNELS)
        if unknown:
            raise ValueError(f"model.loss.code_weights: unknown parts {sorted(unknown)}; "
                             f"known: {list(REGRESSION_CHANNELS)}")
        self.gamma = float(gamma)
        self.reg_weight = float(reg_weight)
        self.code_weights = {name: float((code_weights or {}).get(name, 1.0)) for name in REGRESSION_CHANNELS}
        self.attribute_weight = float(attribute_weight)

    def forward(self, outputs: dict[str, torch.Tensor], gt_boxes: torch.Tensor, coder: CenterGridCoder,
                attribute_labels: Optional[torch.Tensor] = None) -> dict[str, torch.Tensor]:
        targets = coder.encode(gt_boxes, outputs["heatmap"].shape[-2:])
        result = self.grounding(outputs, targets)
        if attribute_labels is None:
            return result
        if "attr_text_logits" not in outputs:
            raise ValueError("attribute_labels given but the outputs have no attribute logits (model.attributes)")
        parts = attribute_losses(outputs, attribute_labels, targets)
        result["loss"] = result["loss"] + self.attribute_weight * (parts["loss_attr_text"] + parts["loss_attr_image"])
        result.update({k: v.detach() for k, v in parts.items()})
        return result

    def grounding(self, outputs: dict[str, torch.Tensor], targets: dict) -> dict[str, torch.Tensor]:
        """L_conf + reg_weight * L_reg given ``coder.encode`` of the GT boxes on the heatmap's grid."""
        logits = outputs["heatmap"].flatten(1)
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
        if self.target_sigma > 0 and self.training:  # soft target: the GT cell's neighbours are not negatives
            soft = gaussian_cell_target(index, targets["offset"][valid], outputs["heatmap"].shape[-2:],
                                        self.target_sigma) * mask
            soft = soft / soft.sum(1, keepdim=True)
            loss_conf = -(soft * masked_log_softmax(logits, mask).masked_fill(~mask, 0.0)).sum(1).mean()
        else:
            loss_conf = masked_softmax_nll(logits, mask, index).mean()
        cells, weights, cell_shift = regression_window(index, targets["offset"][valid], outputs["heatmap"].shape[-2:],
                                                       self.reg_radius)
        predicted = CenterGridCoder.gather({k: outputs[k][valid] for k in REGRESSION_CHANNELS}, cells)  # (N, K, C)
        parts = {}
        for name in REGRESSION_CHANNELS:
            target = targets[name][valid][:, None, :]
            if name == "offset":  # the centre seen from each window cell
                target = target - cell_shift
            parts[name] = ((predicted[name].float() - target).abs().sum(dim=2) * weights).sum(dim=1).mean()
        loss_reg = sum(self.code_weights[name] * parts[name] for name in REGRESSION_CHANNELS)
        result.update(loss=loss_conf + self.reg_weight * loss_reg, loss_conf=loss_conf.detach(),
                      loss_reg=loss_reg.detach(), **{f"loss_{k}": v.detach() for k, v in parts.items()})
        return result


def attribute_losses(outputs: dict[str, torch.Tensor], labels: torch.Tensor, targets: dict) -> dict[str, torch.Tensor]:
    """Cross-entropies of the attribute heads (models.attributes) against the commands' first attribute word:
    the command's logits, and the image logits of the GT centre cell (``targets``: ``coder.encode`` of the GT
    boxes on the BEV grid the attribute map shares with the heatmap)."""
    text_logits, cell_logits = outputs["attr_text_logits"].float(), outputs["attr_cell_logits"]
    labels = labels.to(text_logits.device)
    num_words = cell_logits.shape[1]
    loss_text = F.cross_entropy(text_logits, labels)
    named = targets["valid"] & (labels < num_words)
    if not named.any():
        zero = cell_logits.sum() * 0.0
        return {"loss_attr_text": loss_text, "loss_attr_image": zero, "attr_image_accuracy": zero.detach(),
                "num_attr_named": named.sum().float()}
    at_target = cell_logits.flatten(2)[named, :, targets["index"][named]].float()        # (N, K)
    loss_image = F.cross_entropy(at_target, labels[named])
    accuracy = (at_target.argmax(1) == labels[named]).float().mean()
    return {"loss_attr_text": loss_text, "loss_attr_image": loss_image, "attr_image_accuracy": accuracy,
            "num_attr_named": named.sum().float()}


# ------------------------------------------------------------------------------ detector (CenterPoint)


def gaussian_radius(length: torch.Tensor, width: torch.Tensor, min_overlap: float = 0.1) -> torch.Tensor:
    """CenterNet's radius (in cells) within which a shifted box keeps IoU >= min_overlap; the smallest
    root of its three corner cases, vectorised over boxes (CenterPoint uses min_overlap 0.1)."""
    a1, b1 = 1.0, length + width
    c1 = width * length * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + torch.sqrt((b1 ** 2 - 4 * a1 * c1).clamp(min=0))) / 2
    a2, b2 = 4.0, 2 * (length + width)
    c2 = (1 - min_overlap) * width * length
    r2 = (b2 + torch.sqrt((b2 ** 2 - 4 * a2 * c2).clamp(min=0))) / 2
    a3, b3 = 4 * min_overlap, -2 * min_overlap * (length + width)
    c3 = (min_overlap - 1) * width * length
    r3 = (b3 + torch.sqrt((b3 ** 2 - 4 * a3 * c3).clamp(min=0))) / 2
    return torch.minimum(torch.minimum(r1, r2), r3)


def heatmap_targets(boxes: torch.Tensor, labels: torch.Tensor, batch_index: torch.Tensor, batch_size: int,
                    num_classes: int, grid_shape, coder: CenterGridCoder, min_overlap: float = 0.1,
                    min_radius: int = 2) -> tuple[torch.Tensor, dict]:
    """CenterPoint's class heatmaps: a Gaussian (sigma = (2r + 1) / 6, truncated to the (2r + 1)^2
    window) at each object's centre cell, max over objects of a class: (B, num_classes, H, W), value 1
    exactly at the centre cells. Also returns ``coder.encode`` of the boxes (``valid``: centre in grid)."""
    h, w = grid_shape
    enc = coder.encode(boxes, grid_shape)
    target = boxes.new_zeros(batch_size * num_classes, h * w, dtype=torch.float32)
    valid = enc["valid"]
    if valid.any():
        index = enc["index"][valid]
        col, row = index % w, torch.div(index, w, rounding_mode="floor")
        size_cells = boxes[valid, 3:5].float() / boxes.new_tensor(coder.cell_size, dtype=torch.float32)
        radius = torch.floor(gaussian_radius(size_cells[:, 1], size_cells[:, 0], min_overlap)).clamp(min=min_radius)
        sigma = (2 * radius + 1) / 6
        dx = torch.arange(w, device=boxes.device)[None, :] - col[:, None]            # (N, W)
        dy = torch.arange(h, device=boxes.device)[None, :] - row[:, None]            # (N, H)
        inside = (dy.abs()[:, :, None] <= radius[:, None, None]) & (dx.abs()[:, None, :] <= radius[:, None, None])
        g = torch.exp(-(dx[:, None, :] ** 2 + dy[:, :, None] ** 2).float() / (2 * sigma[:, None, None] ** 2))
        g = torch.where(inside, g, 0.0).view(len(index), h * w)
        channel = batch_index[valid] * num_classes + labels[valid]
        target.scatter_reduce_(0, channel[:, None].expand(-1, h * w), g, reduce="amax", include_self=True)
    return target.view(batch_size, num_classes, h, w), enc


def centernet_focal_loss(logits: torch.Tensor, target: torch.Tensor, alpha: float = 2.0,
                         beta: float = 4.0) -> tuple[torch.Tensor, torch.Tensor]:
    """CenterNet's penalty-reduced focal loss, summed and divided by the number of centre cells
    (target == 1): returns (loss, num_pos)."""
    pred = torch.sigmoid(logits.float()).clamp(1e-4, 1 - 1e-4)
    pos = target.eq(1.0)
    pos_loss = (torch.log(pred) * (1 - pred) ** alpha)[pos].sum()
    neg_loss = (torch.log(1 - pred) * pred ** alpha * (1 - target) ** beta)[~pos].sum()
    num_pos = pos.sum()
    return -(pos_loss + neg_loss) / num_pos.clamp(min=1), num_pos


class DetectionLoss(nn.Module):
    """CenterPoint's detector loss on all objects of each sample.

    ``L = focal(heatmap) + reg_weight * L1``, L1 at each object's centre cell summed over the 8
    regression values (per-part ``code_weights``) and averaged over objects. Objects whose centre is
    outside the BEV grid are skipped and counted (``num_outside``); a sample without objects adds
    negatives only. Keys (``model.loss``): ``reg_weight`` (0.25), ``code_weights``, ``min_overlap``
    (0.1) and ``min_radius`` (2 cells) of the Gaussian targets.
    """

    def __init__(self, reg_weight: float = 0.25, code_weights: Optional[dict] = None, min_overlap: float = 0.1,
                 min_radius: int = 2):
        super().__init__()
        unknown = set(code_weights or {}) - set(REGRESSION_CHANNELS)
        if unknown:
            raise ValueError(f"model.loss.code_weights: unknown parts {sorted(unknown)}; "
                             f"known: {list(REGRESSION_CHANNELS)}")
        self.reg_weight = float(reg_weight)
        self.code_weights = {name: float((code_weights or {}).get(name, 1.0)) for name in REGRESSION_CHANNELS}
        self.min_overlap = float(min_overlap)
        self.min_radius = int(min_radius)

    def forward(self, outputs: dict[str, torch.Tensor], boxes: list[torch.Tensor], labels: list[torch.Tensor],
                coder: CenterGridCoder) -> dict[str, torch.Tensor]:
        heatmap = outputs["heatmap"]
        b, num_classes, h, w = heatmap.shape
        if len(boxes) != b or len(labels) != b:
            raise ValueError(f"detection loss: {b} samples but {len(boxes)} box lists and {len(labels)} label lists")
        device = heatmap.device
        flat_boxes = torch.cat([bx.to(device).float().reshape(-1, 7) for bx in boxes])
        flat_labels = torch.cat([lb.to(device).long().reshape(-1) for lb in labels])
        if len(flat_labels) and (flat_labels.min() < 0 or flat_labels.max() >= num_classes):
            raise ValueError(f"detection loss: labels must be in [0, {num_classes}), got {flat_labels.unique().tolist()}")
        batch_index = torch.cat([torch.full((len(bx),), i, dtype=torch.long, device=device)
                                 for i, bx in enumerate(boxes)])
        target, enc = heatmap_targets(flat_boxes, flat_labels, batch_index, b, num_classes, (h, w), coder,
                                      self.min_overlap, self.min_radius)
        loss_heatmap, _ = centernet_focal_loss(heatmap, target)
        valid = enc["valid"]
        num_objects = int(valid.sum())
        parts = {}
        for name in REGRESSION_CHANNELS:
            if num_objects == 0:
                parts[name] = outputs[name].sum() * 0.0
                continue
            flat = outputs[name].flatten(2)  # (B, C, H*W)
            predicted = flat[batch_index[valid], :, enc["index"][valid]]  # (N, C)
            parts[name] = (predicted.float() - enc[name][valid]).abs().sum(dim=1).mean()
        loss_reg = sum(self.code_weights[name] * parts[name] for name in REGRESSION_CHANNELS)
        return {"loss": loss_heatmap + self.reg_weight * loss_reg, "loss_heatmap": loss_heatmap.detach(),
                "loss_reg": loss_reg.detach(), **{f"loss_{k}": v.detach() for k, v in parts.items()},
                "num_objects": torch.tensor(float(num_objects), device=device),
                "num_outside": torch.tensor(float(len(valid) - num_objects), device=device)}


# ------------------------------------------------------------------------------ grounding by detection


class GBDLoss(nn.Module):
    """GBD matching loss (MSSG paper Sec. 3.2): softmax cross-entropy over the K proposals.

    The positive is the proposal of highest BEV IoU with the GT box. A sample whose proposals all
    have BEV IoU <= the class's Type A threshold (Table 1) has no correct proposal to learn from: it is
    skipped and counted (``num_skipped``). Also reports ``mean_best_iou`` (of all samples), a
    measure of the frozen detector's recall on the batch.
    """

    def forward(self, outputs: dict[str, torch.Tensor], gt_boxes: torch.Tensor,
                categories: list[str]) -> dict[str, torch.Tensor]:
        logits, proposals, valid = outputs["logits"], outputs["proposals"], outputs["valid"]
        b, k = logits.shape
        if gt_boxes.shape != (b, 7) or len(categories) != b:
            raise ValueError(f"GBD loss: {b} samples but gt_boxes {tuple(gt_boxes.shape)} and {len(categories)} "
                             "categories")
        iou = bev_iou_paired(proposals.reshape(-1, 7).float(), gt_boxes.float().repeat_interleave(k, dim=0))
        iou = torch.where(valid, iou.view(b, k), -1.0)
        best_iou, positive = iou.max(dim=1)
        threshold = best_iou.new_tensor([iou_threshold(c, "A") for c in categories])
        keep = best_iou > threshold
        result = {"num_skipped": (~keep).sum().float(), "mean_best_iou": best_iou.clamp(min=0).mean().detach()}
        if not keep.any():
            zero = logits.masked_fill(~valid, 0.0).sum() * 0.0  # keeps backward() working
            result.update(loss=zero, loss_match=zero.detach())
            return result
        loss = F.cross_entropy(logits[keep].float(), positive[keep])
        result.update(loss=loss, loss_match=loss.detach())
        return result


# model.type -> its training loss, built from the model.loss keys (training.checkpoint.build_model attaches it)
LOSSES = Registry("model.loss")
LOSSES.register("mssg", GroundingLoss)
LOSSES.register("detector", DetectionLoss)
LOSSES.register("gbd", GBDLoss)
