"""MSSG: multi-modal single shot grounding (Cheng et al. 2023, Sec. 3.3).

Topology, each part built from its own ``model.*`` config section:

    points   -> point_encoder (voxelnet | pillars) -> bev_backbone (SECOND) --\
    [images  -> image_encoder (ResNet) -> pseudo-cube lifting to the same grid -]- fusion -> wsa blocks -> head
    commands -> text_encoder (bert | gru) -----------------------------------/

``forward(batch)`` returns the head maps (``heatmap`` (B, 1, H, W) logits, ``offset``, ``z``, ``size``,
``rot``), ``loss(outputs, batch)`` applies the criterion given at construction (training.losses; kept
out of models/ so the model has no training dependency) and ``predict(batch)`` decodes one box per
command at the heatmap argmax. The score is the softmax probability of that cell over all cells (the
quantity the training loss maximises at the GT cell), so it lies in [0, 1] and the scores of all
cells of a map sum to 1.

With a ``model.image_encoder`` section the model has an image branch (MSSG + Img, Sec. 3.4,
``models.image_lifting``): it reads ``images``, ``cam_intrinsics``, ``lidar2cam`` and ``aug`` from the batch
and appends its BEV map to the list passed to the fusion; a batch without ``images`` gets a zero image BEV
map (logged once). Without the section those keys are accepted and unused.

With a ``model.attributes`` section (needs the image branch, ``models.attributes``) the image BEV map and the
command's token features also give every cell an attribute score ("red" against the cell's colour), added
to the heatmap logit; ``loss`` then gets the commands' attribute labels.
"""
from __future__ import annotations

from typing import Optional

import torch
from torch import nn

from models.attributes import AttributeGrounding, build_attributes
from models.bev_backbone import build_bev_backbone
from models.fusion import build_fusion
from models.heads import CenterGridCoder, build_head
from models.image_lifting import ImageBEVBranch, build_image_branch
from models.point_encoders import build_point_encoder
from models.text_encoders import build_text_encoder, grounding_inputs
from models.wsa import build_wsa


class MSSG(nn.Module):
    def __init__(self, point_encoder: nn.Module, bev_backbone: nn.Module, text_encoder: nn.Module, fusion: nn.Module,
                 wsa: nn.Module, head: nn.Module, coder: CenterGridCoder, criterion: Optional[nn.Module] = None,
                 image_branch: Optional[ImageBEVBranch] = None, attributes: Optional[AttributeGrounding] = None):
        super().__init__()
        self.point_encoder = point_encoder
        self.bev_backbone = bev_backbone
        self.text_encoder = text_encoder
        self.fusion = fusion
        self.wsa = wsa
        self.head = head
        self.coder = coder
        self.image_branch = image_branch
        self.attributes = attributes
        self.criterion = criterion

    @property
    def tokenizer(self):
        return self.text_encoder.tokenizer

    def forward(self, batch: dict) -> dict[str, torch.Tensor]:
        points, commands = grounding_inputs(batch)
        bev_maps = [self.bev_backbone(self.point_encoder(points))]
        if self.image_branch is not None:
            bev_maps.append(self.image_branch(batch, bev_maps[0]))
        if self.attributes is None:
            return self.head(self.wsa(self.fusion(bev_maps, self.text_encoder(commands))))
        text = self.text_encoder.encode(commands)
        outputs = self.head(self.wsa(self.fusion(bev_maps, text.pooled)))
        attributes = self.attributes(bev_maps[-1], text.tokens, text.mask)
        outputs["heatmap"] = outputs["heatmap"] + attributes.pop("attr_score").to(outputs["heatmap"].dtype)
        outputs.update(attributes)
        return outputs

    def loss(self, outputs: dict[str, torch.Tensor], batch: dict) -> dict[str, torch.Tensor]:
        if self.criterion is None:
            raise RuntimeError("this model was built without a criterion; build it with training.checkpoint."
                               "build_model to train it")
        if "gt_boxes" not in batch:
            raise KeyError("loss needs batch['gt_boxes'] (B, 7); collate adds it when every sample has a box")
        gt = batch["gt_boxes"].to(outputs["heatmap"].device)
        if self.attributes is None:
            return self.criterion(outputs, gt, self.coder)
        labels = self.attributes.vocabulary.labels(batch["commands"]).to(gt.device)
        return self.criterion(outputs, gt, self.coder, attribute_labels=labels)

    @torch.no_grad()
    def predict(self, batch: dict) -> dict[str, torch.Tensor]:
        outputs = self.forward(batch)
        probs = torch.softmax(outputs["heatmap"].flatten(1).float(), dim=1)
        scores, index = probs.max(dim=1)
        return {"boxes": self.coder.decode(outputs, index), "scores": scores}


def build_mssg(model_cfg: dict, tokenizer, bert: Optional[nn.Module] = None,
               criterion: Optional[nn.Module] = None) -> MSSG:
    """Assemble MSSG from the ``model`` config section (see each part's module docstring for its keys)."""
    for section in ("point_encoder", "text_encoder"):
        if section not in model_cfg:
            raise ValueError(f"model.{section} is required (got sections {sorted(model_cfg)})")
    point_encoder = build_point_encoder(model_cfg["point_encoder"])
    bev_backbone = build_bev_backbone(model_cfg.get("bev_backbone", {}), point_encoder.out_channels)
    text_encoder = build_text_encoder(model_cfg["text_encoder"], tokenizer, bert)
    voxelizer = point_encoder.voxelizer
    stride = point_encoder.stride * bev_backbone.stride
    coder = CenterGridCoder(voxelizer.point_cloud_range, [v * stride for v in voxelizer.voxel_size[:2]])
    fusion_cfg = model_cfg.get("fusion", {})
    bev_channels = [bev_backbone.out_channels]
    image_branch = None
    if model_cfg.get("image_encoder") is not None:
        same_width = fusion_cfg.get("bev_merge", "concat") != "concat"  # add/multiply need the point map's width
        image_branch = build_image_branch(model_cfg["image_encoder"], model_cfg.get("image_lifting", {}), coder.origin,
                                          coder.cell_size, bev_backbone.out_channels if same_width else None)
        bev_channels.append(image_branch.out_channels)
    fusion = build_fusion(fusion_cfg, bev_channels, text_encoder.out_channels, grid=(coder.origin, coder.cell_size))
    attributes = build_attributes(model_cfg.get("attributes"), None if image_branch is None else
                                  image_branch.out_channels, text_encoder.out_channels)
    wsa = build_wsa(model_cfg.get("wsa", {}), fusion.out_channels)
    head = build_head(model_cfg.get("head", {}), fusion.out_channels)
    return MSSG(point_encoder, bev_backbone, text_encoder, fusion, wsa, head, coder, criterion, image_branch,
                attributes)
