"""Grounding by detection (GBD), the MSSG paper's two-stage baseline (Sec. 3.2, "Talk2Car*").

    points   -> frozen CenterPoint detector -> K proposals -> RoI features (5 BEV points) -> MLP -> L2 --\
                                                                                                  cosine -> scores
    commands -> text_encoder (gru: Bi-GRU 512, final fwd+bwd states | bert) ---------> MLP -> L2 --/

- Proposals: the detector's top ``num_proposals`` (K = 128) boxes after circle NMS
  (``models.detector``), computed under ``no_grad`` from a detector kept in eval mode (its BN
  statistics stay those it was trained with, even while the GBD is in ``train()``).
- RoI features: CenterPoint's second stage, on the BEV map: bilinear samples of the detector's BEV
  features (the map its head reads) at the box centre and the 4 side-face centres, concatenated
  (5 x C values per proposal).
- Matching: one MLP per modality (``Linear -> ReLU -> Linear`` to ``latent_dim`` = 512), L2
  normalisation on both sides, cosine similarity = the matching score.
- Softmax logits are ``cosine * temperature``. Cosines lie in [-1, 1], so without a temperature the
  softmax over K = 128 proposals could never put more than e^2 / (e^2 + 127 e^-2), about 0.3, on the
  positive; the temperature (CLIP-style) is learnable by default (``learn_temperature``), initialised
  to ``temperature`` (10) and clamped to at most 100.
- ``predict`` returns the best-scoring proposal and its softmax probability over the valid
  proposals (in [0, 1], as MSSG's score), so training.evaluate / training.benchmark run unchanged.

The detector is ``self.detector`` with a standalone detector checkpoint's parameter names under the
``detector.`` prefix; :meth:`GBD.load_pretrained` (called by ``training.train --init-from DET/model``)
maps them and refuses a detector of another architecture.

Keys (``model``): ``detector`` (a detector ``model`` section: point_encoder, bev_backbone, head,
decode), ``text_encoder``, ``matching`` (``latent_dim`` 512, ``hidden_dim`` 512, ``temperature`` 10,
``learn_temperature`` true), ``loss`` (training.losses.GBDLoss).
"""
from __future__ import annotations

import math
from typing import Optional

import torch
import torch.nn.functional as F
from torch import nn

from models.detector import CenterPointDetector, build_detector
from models.inputs import grounding_inputs, per_command
from models.registry import call_with_config
from models.text_encoders import build_text_encoder

MAX_TEMPERATURE = 100.0


def roi_points(boxes: torch.Tensor) -> torch.Tensor:
    """(..., 7) boxes -> (..., 5, 2) BEV points: centre, front, back, left and right face centres."""
    centre, yaw = boxes[..., :2], boxes[..., 6]
    along = torch.stack([torch.cos(yaw), torch.sin(yaw)], dim=-1) * (boxes[..., 4:5] / 2)
    across = torch.stack([-torch.sin(yaw), torch.cos(yaw)], dim=-1) * (boxes[..., 3:4] / 2)
    return torch.stack([centre, centre + along, centre - along, centre + across, centre - across], dim=-2)


def bilinear_bev_sample(bev: torch.Tensor, xy: torch.Tensor, origin, cell_size) -> torch.Tensor:
    """Bilinear samples of a (B, C, H, W) BEV map at LiDAR-frame points (B, P, 2) -> (B, P, C).

    Cell ``(r, c)`` spans ``origin + [c, c + 1) * cell``, so its centre is ``grid_sample``'s pixel
    centre with ``align_corners=False``; points off the map read zeros.
    """
    h, w = bev.shape[-2:]
    extent = xy.new_tensor([w * cell_size[0], h * cell_size[1]])
    grid = (xy - xy.new_tensor(origin)) / extent * 2 - 1
    sampled = F.grid_sample(bev, grid.unsqueeze(2).to(bev.dtype), mode="bilinear", padding_mode="zeros",
                            align_corners=False)  # (B, C, P, 1)
    return sampled.squeeze(3).transpose(1, 2)


def _mlp(c_in: int, hidden: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(c_in, hidden), nn.ReLU(), nn.Linear(hidden, c_out))


class GBD(nn.Module):
    def __init__(self, detector: CenterPointDetector, text_encoder: nn.Module, latent_dim: int = 512,
                 hidden_dim: int = 512, temperature: float = 10.0, learn_temperature: bool = True,
                 criterion: Optional[nn.Module] = None):
        super().__init__()
        if not 0 < float(temperature) <= MAX_TEMPERATURE:
            raise ValueError(f"model.matching.temperature must be in (0, {MAX_TEMPERATURE}], got {temperature}")
        self.detector = detector.requires_grad_(False).eval()
        self.text_encoder = text_encoder
        roi_channels = 5 * detector.bev_channels
        self.roi_mlp = _mlp(roi_channels, int(hidden_dim), int(latent_dim))
        self.text_mlp = _mlp(text_encoder.out_channels, int(hidden_dim), int(latent_dim))
        log_t = torch.tensor(math.log(float(temperature)))
        if learn_temperature:
            self.log_temperature = nn.Parameter(log_t)
        else:
            self.register_buffer("log_temperature", log_t)
        self.criterion = criterion

    @property
    def tokenizer(self):
        return self.text_encoder.tokenizer

    @property
    def temperature(self) -> torch.Tensor:
        return self.log_temperature.exp().clamp(max=MAX_TEMPERATURE)

    def train(self, mode: bool = True):
        super().train(mode)
        self.detector.eval()  # frozen: BN keeps the detector's statistics
        return self

    def load_pretrained(self, state: dict[str, torch.Tensor]) -> dict:
        """Initialise from a checkpoint's tensors: a standalone detector (``point_encoder.*``, ...) goes
        into ``detector.*``; other names (e.g. another GBD's) are copied where name and shape match.
        Every detector tensor must be found, or the detector config differs from the checkpoint's."""
        own = self.state_dict()
        matched = {}
        for key, value in state.items():
            target = key if key in own else f"detector.{key}"
            if target in own and own[target].shape == value.shape:
                matched[target] = value
        missing = sorted(k for k in own if k.startswith("detector.") and k not in matched)
        if missing:
            raise ValueError(f"--init-from: the checkpoint lacks {len(missing)} of the GBD detector's tensors (or "
                             f"their shapes differ), e.g. {missing[:3]}; model.detector must be the detector "
                             "checkpoint's architecture")
        own.update(matched)
        self.load_state_dict(own)
        return {"loaded": len(matched), "skipped": len(state) - len(matched), "total_in_model": len(own)}

    def forward(self, batch: dict) -> dict[str, torch.Tensor]:
        _, commands, cloud_index = grounding_inputs(batch)
        with torch.no_grad():  # detection and RoI features once per cloud, then per command (grouped batches)
            det = self.detector(batch)
            proposals = self.detector.decode(det)
        coder = self.detector.coder
        c, k = proposals["boxes"].shape[:2]
        roi = bilinear_bev_sample(det["bev"], roi_points(proposals["boxes"]).reshape(c, k * 5, 2), coder.origin,
                                  coder.cell_size).reshape(c, k, -1)
        roi = per_command(roi, cloud_index)
        proposals = {name: per_command(t, cloud_index) for name, t in proposals.items()}
        boxes = proposals["boxes"]
        f_p = F.normalize(self.roi_mlp(roi), dim=-1)
        f_t = F.normalize(self.text_mlp(self.text_encoder(commands)), dim=-1)
        cosine = torch.einsum("bkc,bc->bk", f_p, f_t)
        logits = (cosine * self.temperature).masked_fill(~proposals["valid"], float("-inf"))
        return {"logits": logits, "cosine": cosine, "proposals": boxes, "proposal_scores": proposals["scores"],
                "proposal_labels": proposals["labels"], "valid": proposals["valid"]}

    def loss(self, outputs: dict[str, torch.Tensor], batch: dict) -> dict[str, torch.Tensor]:
        if self.criterion is None:
            raise RuntimeError("this model was built without a criterion; build it with training.checkpoint."
                               "build_model to train it")
        for key in ("gt_boxes", "categories"):
            if key not in batch:
                raise KeyError(f"the GBD loss needs batch[{key!r}]; collate adds it when every sample has a box "
                               "and a category")
        return self.criterion(outputs, batch["gt_boxes"].to(outputs["logits"].device), batch["categories"])

    @torch.no_grad()
    def predict(self, batch: dict) -> dict[str, torch.Tensor]:
        out = self.forward(batch)
        probs = torch.softmax(out["logits"].float(), dim=1)
        scores, best = probs.max(dim=1)
        boxes = out["proposals"].gather(1, best.view(-1, 1, 1).expand(-1, 1, 7)).squeeze(1)
        return {"boxes": boxes, "scores": scores}


def build_gbd(model_cfg: dict, tokenizer, bert: Optional[nn.Module] = None,
              criterion: Optional[nn.Module] = None) -> GBD:
    """Assemble GBD from its ``model`` section (keys in the module docstring)."""
    for section in ("detector", "text_encoder"):
        if not isinstance(model_cfg.get(section), dict):
            raise ValueError(f"model.{section} is required for model.type gbd (got sections {sorted(model_cfg)})")
    detector = build_detector(model_cfg["detector"])
    text_encoder = build_text_encoder(model_cfg["text_encoder"], tokenizer, bert)
    return call_with_config(GBD, "model.matching", detector, text_encoder, criterion=criterion,
                            **model_cfg.get("matching", {}))
