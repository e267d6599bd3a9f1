"""CenterPoint-style 3D detector on MSSG's point encoder and BEV backbone (Yin et al. 2021).

    points -> point_encoder (voxelnet | pillars) -> bev_backbone (SECOND) -> det_head
              (10-class heatmap + offset, z, log size, sin/cos yaw; velocity omitted)

The point encoder and BEV backbone are MSSG's own modules under the same attribute names
(``point_encoder.*``, ``bev_backbone.*``), so ``python -m training.train --init-from DET/model`` copies
them into MSSG by name and shape (the paper's "MSSG + Pre"). The head is ``det_head`` (not ``head``):
MSSG's grounding head must not be initialised from the detection head.

Heatmap channels follow ``models.classes.SUPER_CLASSES``. ``detect(batch)`` decodes, per sample,
the ``pre_max`` highest heatmap peaks over all classes, suppresses same-class centres closer than
the class's circle-NMS distance (CenterPoint: squared metres, car 4, truck/c.v. 12, bus/trailer 10,
barrier 1, motorcycle/bicycle 0.85, pedestrian/cone 0.175) and keeps the best ``num_proposals``:
``boxes`` (B, K, 7), ``scores`` (B, K) sigmoid, ``labels`` (B, K), ``valid`` (B, K) (False where fewer
than K survive). ``predict(batch)`` is the grounding API (one box per sample: the top detection) so
the generic train/evaluate loop runs; the real detection metrics are in ``training.detection_eval``.

With ``model.image_encoder`` (+ ``model.image_lifting``) the detector has MSSG + Img's image branch
(``models.image_lifting``, the paper's Table 4 ablation): the lifted image BEV map is concatenated with the
point BEV map before the head, and ``bev`` (what the head and GBD's RoI pooling read) is that
concatenation, ``bev_channels`` wide.

Keys (``model``): ``point_encoder``, ``bev_backbone``, ``image_encoder``/``image_lifting`` (optional), ``head`` (``head_channels`` 64,
``sub_head_convs`` 2), ``decode`` (``pre_max`` 500, ``num_proposals`` 128, ``score_threshold`` 0,
``nms_dist2`` per class or one value), ``loss`` (training.losses.DetectionLoss).
"""
from __future__ import annotations

from typing import Optional, Sequence

import torch
from torch import nn

from models.classes import NUM_CLASSES, SUPER_CLASSES
from models.heads import CenterGridCoder, GroundingHead, build_head
from models.image_lifting import ImageBEVBranch, build_image_branch
from models.registry import call_with_config
from models.trunk import build_bev_trunk

CIRCLE_NMS_DIST2 = {"car": 4.0, "truck": 12.0, "construction_vehicle": 12.0, "bus": 10.0, "trailer": 10.0,
                    "barrier": 1.0, "motorcycle": 0.85, "bicycle": 0.85, "pedestrian": 0.175, "traffic_cone": 0.175}
HEATMAP_PRIOR_BIAS = -2.19  # CenterPoint: sigmoid(-2.19) = 0.1, so the focal loss starts balanced


def circle_nms(centers: torch.Tensor, scores: torch.Tensor, labels: torch.Tensor, dist2: torch.Tensor,
               valid: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Greedy same-class circle NMS, batched: (B, N, 2) centres, (B, N) scores, (B, N) labels,
    (num_classes,) squared distances -> keep mask (B, N).

    Greedy NMS keeps a candidate iff no better *kept* candidate of its class lies within the
    class's distance. That recurrence has one solution; iterating ``keep = not any(keep[j] and j
    suppresses i)`` from all-kept fixes one more rank per pass and stops at it (a few passes in
    practice), all as (B, N, N) tensor ops.
    """
    b, n = scores.shape
    valid = torch.ones_like(scores, dtype=torch.bool) if valid is None else valid
    order = torch.argsort(torch.where(valid, scores, -torch.inf), dim=1, descending=True)
    c = centers.gather(1, order[..., None].expand(-1, -1, 2))
    lab = labels.gather(1, order)
    ok = valid.gather(1, order)
    d2 = ((c[:, :, None, :] - c[:, None, :, :]) ** 2).sum(-1)
    better = torch.ones(n, n, dtype=torch.bool, device=scores.device).triu(1)  # j (row) ranks above i (col)
    suppresses = better & (lab[:, :, None] == lab[:, None, :]) & (d2 <= dist2[lab][:, None, :]) & ok[:, :, None]
    keep = ok.clone()
    for _ in range(n):
        new = ok & ~(suppresses & keep[:, :, None]).any(dim=1)
        if torch.equal(new, keep):
            break
        keep = new
    out = torch.zeros_like(keep)
    return out.scatter(1, order, keep)


class CenterPointDetector(nn.Module):
    def __init__(self, point_encoder: nn.Module, bev_backbone: nn.Module, det_head: GroundingHead,
                 coder: CenterGridCoder, pre_max: int = 500, num_proposals: int = 128, score_threshold: float = 0.0,
                 nms_dist2: Sequence[float] = tuple(CIRCLE_NMS_DIST2.values()), criterion: Optional[nn.Module] = None,
                 image_branch: Optional[ImageBEVBranch] = None):
        super().__init__()
        self.point_encoder = point_encoder
        self.bev_backbone = bev_backbone
        self.image_branch = image_branch
        self.bev_channels = bev_backbone.out_channels + (image_branch.out_channels if image_branch is not None else 0)
        self.det_head = det_head
        self.coder = coder
        self.pre_max = int(pre_max)
        self.num_proposals = int(num_proposals)
        if self.num_proposals < 1 or self.pre_max < self.num_proposals:
            raise ValueError(f"model.decode: need 1 <= num_proposals <= pre_max, got {self.num_proposals} and "
                             f"{self.pre_max}")
        self.score_threshold = float(score_threshold)
        self.register_buffer("nms_dist2", torch.tensor([float(v) for v in nms_dist2]), persistent=False)
        if len(self.nms_dist2) != NUM_CLASSES:
            raise ValueError(f"model.decode.nms_dist2 needs {NUM_CLASSES} values (one per class), got {len(nms_dist2)}")
        self.criterion = criterion

    def features(self, batch: dict) -> torch.Tensor:
        """BEV features (B, bev_channels, H, W) that the head reads (and GBD's RoI pooling samples)."""
        if batch.get("points") is None:
            raise KeyError(f"batch needs 'points', got keys {sorted(batch)}")
        bev = self.bev_backbone(self.point_encoder(batch["points"]))
        if self.image_branch is not None:
            bev = torch.cat([bev, self.image_branch(batch, bev)], dim=1)
        return bev

    def forward(self, batch: dict) -> dict[str, torch.Tensor]:
        bev = self.features(batch)
        out = self.det_head(bev)
        out["bev"] = bev
        return out

    def loss(self, outputs: dict[str, torch.Tensor], batch: dict) -> dict[str, torch.Tensor]:
        if self.criterion is None:
            raise RuntimeError("this detector was built without a criterion; build it with training.checkpoint."
                               "build_model to train it")
        if "all_boxes" not in batch or "all_labels" not in batch:
            raise KeyError("the detector loss needs batch['all_boxes'] and batch['all_labels'] (every annotated "
                           "object): set data.all_boxes: true in the config")
        return self.criterion(outputs, batch["all_boxes"], batch["all_labels"], self.coder)

    def decode(self, outputs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Head maps -> top ``num_proposals`` boxes per sample after circle NMS (see the module doc)."""
        heat = torch.sigmoid(outputs["heatmap"].float())
        b, c, h, w = heat.shape
        k = min(self.pre_max, c * h * w)
        scores, flat = heat.flatten(1).topk(k, dim=1)
        labels = torch.div(flat, h * w, rounding_mode="floor")
        boxes = self.coder.decode(outputs, flat % (h * w))  # (B, k, 7)
        valid = scores > self.score_threshold
        keep = circle_nms(boxes[..., :2], scores, labels, self.nms_dist2, valid)
        ranked = torch.where(keep, scores, -1.0)
        top = ranked.topk(min(self.num_proposals, k), dim=1).indices  # kept ones first, by score
        result = {"boxes": boxes.gather(1, top[..., None].expand(-1, -1, 7)), "scores": scores.gather(1, top),
                  "labels": labels.gather(1, top), "valid": keep.gather(1, top)}
        short = self.num_proposals - result["scores"].shape[1]
        if short > 0:  # a grid smaller than K cells: pad to K, marked invalid
            result = {name: torch.cat([t, t.new_zeros((b, short) + t.shape[2:])], dim=1) for name, t in result.items()}
        return result

    @torch.no_grad()
    def detect(self, batch: dict) -> dict[str, torch.Tensor]:
        return self.decode(self.forward(batch))

    @torch.no_grad()
    def predict(self, batch: dict) -> dict[str, torch.Tensor]:
        det = self.detect(batch)
        return {"boxes": det["boxes"][:, 0], "scores": det["scores"][:, 0]}


def build_detection_head(head_cfg: dict, in_channels: int) -> GroundingHead:
    """CenterPoint's 10-class head (``model.head`` keys), its heatmap bias at the focal loss's prior."""
    head = build_head(head_cfg, in_channels, num_classes=NUM_CLASSES)
    nn.init.constant_(head.sub_heads["heatmap"][-1].bias, HEATMAP_PRIOR_BIAS)
    return head


class AuxDetection(nn.Module):
    """Context supervision for a grounding model (LidaRefer supervises the context objects too): the detector's
    10-class head on the grounding model's per-cloud BEV features, trained on every annotated object of the
    keyframe with the detector's loss (``criterion``, attached by training.checkpoint) at ``weight``.
    Inference never runs it."""

    PREFIX = "det_"

    def __init__(self, in_channels: int, head_cfg: dict, weight: float = 1.0):
        super().__init__()
        if not weight >= 0:
            raise ValueError(f"model.aux_detection.weight must be >= 0, got {weight}")
        self.head = build_detection_head(head_cfg, in_channels)
        self.weight = float(weight)
        self.criterion: Optional[nn.Module] = None

    def forward(self, bev: torch.Tensor) -> dict[str, torch.Tensor]:
        return {self.PREFIX + k: v for k, v in self.head(bev).items()}

    def split(self, outputs: dict) -> tuple[dict, dict]:
        """(the grounding outputs, this head's maps without the prefix)."""
        mine = {k[len(self.PREFIX):]: v for k, v in outputs.items() if k.startswith(self.PREFIX)}
        return {k: v for k, v in outputs.items() if not k.startswith(self.PREFIX)}, mine

    def loss(self, maps: dict, batch: dict, coder: CenterGridCoder) -> dict[str, torch.Tensor]:
        if self.criterion is None:
            raise RuntimeError("model.aux_detection has no loss; build the model with training.checkpoint.build_model")
        if "all_boxes" not in batch or "all_labels" not in batch:
            raise KeyError("model.aux_detection needs batch['all_boxes'] and ['all_labels']: set data.all_boxes: true")
        return {"aux_" + k: v for k, v in self.criterion(maps, batch["all_boxes"], batch["all_labels"], coder).items()}


def build_detector(model_cfg: dict, criterion: Optional[nn.Module] = None) -> CenterPointDetector:
    """Assemble the detector from its ``model`` section (see the module docstring for the keys)."""
    point_encoder, bev_backbone, coder = build_bev_trunk(model_cfg)
    image_branch = None
    head_in = bev_backbone.out_channels
    if model_cfg.get("image_encoder") is not None:
        image_branch = build_image_branch(model_cfg["image_encoder"], model_cfg.get("image_lifting", {}), coder.origin,
                                          coder.cell_size)
        head_in += image_branch.out_channels
    det_head = build_detection_head(model_cfg.get("head", {}), head_in)
    decode = dict(model_cfg.get("decode", {}))
    dist2 = decode.pop("nms_dist2", None)
    if isinstance(dist2, dict):
        unknown = set(dist2) - set(SUPER_CLASSES)
        if unknown:
            raise ValueError(f"model.decode.nms_dist2: unknown classes {sorted(unknown)}")
        dist2 = [float(dist2.get(name, CIRCLE_NMS_DIST2[name])) for name in SUPER_CLASSES]
    elif isinstance(dist2, (int, float)):
        dist2 = [float(dist2)] * NUM_CLASSES
    elif dist2 is None:
        dist2 = list(CIRCLE_NMS_DIST2.values())
    return call_with_config(CenterPointDetector, "model.decode", point_encoder, bev_backbone, det_head, coder,
                            nms_dist2=dist2, criterion=criterion, image_branch=image_branch, **decode)
