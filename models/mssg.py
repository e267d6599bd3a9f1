"""MSSG: multi-modal single shot grounding (Cheng et al. 2023, Sec. 3.3).

Topology, each part built from its own ``model.*`` config section:

    points   -> point_encoder (voxelnet | pillars) -> bev_backbone (SECOND) --\
    [images  -> image_encoder (ResNet) -> pseudo-cube lifting to the same grid -]- fusion -> wsa blocks -> head
    commands -> text_encoder (bert | gru) -----------------------------------/

``forward(batch)`` returns the head maps (``heatmap`` (B, 1, H, W) logits, ``offset``, ``z``, ``size``,
``rot``), ``loss(outputs, batch)`` applies the criterion that ``training.checkpoint`` attaches (kept out of
models/, so the runtime has no training dependency) and ``predict(batch)`` decodes one box per command at the
heatmap argmax (``CenterGridCoder.decode_grounding``, shared with the exported backends). The score is the softmax probability of that cell over all cells (the
quantity the training loss maximises at the GT cell), so it lies in [0, 1] and the scores of all
cells of a map sum to 1.

With a ``model.image_encoder`` section the model has an image branch (MSSG + Img, Sec. 3.4,
``models.image_lifting``): it reads ``images``, ``cam_intrinsics``, ``lidar2cam`` and ``aug`` from the batch
and appends its BEV map to the list passed to the fusion; a batch without ``images`` gets a zero image BEV
map (logged once). Without the section those keys are accepted and unused.

With a ``model.attributes`` section (needs the image branch, or painted points, ``models.attributes``) the image
BEV map (or the painted points' colour map) and the command's token features also give every cell an attribute
score ("red" against the cell's colour), added to the heatmap logit; ``loss`` then gets the commands' attribute
labels.

With a ``model.spatial_prior`` section (``models.spatial_prior``) the command's token features mix learned
functions of each cell's position into a logit bonus: "on the left", "far away" as a prior over the grid.

With a ``model.rerank`` section (``models.rerank``) the heatmap's peak cells are re-scored by a small transformer
that compares them with each other and reads the command's tokens: the head alone is local.

Grouped batches (``models.inputs.collate_grouped``: several commands per cloud, ``cloud_index``): the point and
image BEV maps are computed once per cloud and gathered per command before the fusion, so one BEV pass serves
every command of a keyframe; an ungrouped batch is the same with one command per cloud.

With ``model.aux_detection: {weight: w}`` (needs ``data.all_boxes: true``; ``models.detector.AuxDetection``) a
10-class CenterPoint head on the per-cloud BEV maps is trained on every annotated object in train mode
(``det_*`` outputs, ``aux_*`` loss parts, ``loss += w * aux_loss``): recognition supervised on the context objects,
not only the referred one. It is never run by ``predict``.
"""
from __future__ import annotations

from typing import Optional

import torch
from torch import nn

from models.attributes import AttributeGrounding, build_attributes
from models.detector import AuxDetection
from models.fusion import build_fusion
from models.heads import CenterGridCoder, build_head
from models.image_lifting import ImageBEVBranch, build_image_branch
from models.inputs import grounding_inputs, per_command
from models.registry import call_with_config
from models.rerank import CandidateReranker, build_rerank
from models.spatial_prior import TextSpatialPrior, build_spatial_prior
from models.text_encoders import TextFeatures, build_text_encoder
from models.trunk import build_bev_trunk
from models.wsa import build_wsa


class MSSG(nn.Module):
    def __init__(self, point_encoder: nn.Module, bev_backbone: nn.Module, text_encoder: nn.Module, fusion: nn.Module,
                 wsa: nn.Module, head: nn.Module, coder: CenterGridCoder, criterion: Optional[nn.Module] = None,
                 image_branch: Optional[ImageBEVBranch] = None, attributes: Optional[AttributeGrounding] = None,
                 aux_detection: Optional[AuxDetection] = None, rerank: Optional[CandidateReranker] = None,
                 spatial_prior: Optional[TextSpatialPrior] = None):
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
        self.aux_detection = aux_detection
        self.rerank = rerank
        self.spatial_prior = spatial_prior
        self.criterion = criterion

    @property
    def tokenizer(self):
        return self.text_encoder.tokenizer

    def encode_text(self, commands) -> TextFeatures:
        """The command-only part: text features (pooled (B, C), tokens (B, T, C), mask (B, T)) of ``commands``.

        Computed once per command and passed to :meth:`forward` / :meth:`predict` as ``text`` for every cloud it
        is grounded in (the node's text cache); the exported backends run it as their own graph."""
        return self.text_encoder.encode(commands)

    def forward(self, batch: dict, text: Optional[TextFeatures] = None) -> dict[str, torch.Tensor]:
        """Head maps of every command of ``batch``; ``text`` = :meth:`encode_text` of ``batch["commands"]`` when
        the caller has it already (one row per command), else it is computed here."""
        # the point and image BEV maps do not depend on the command: once per cloud, then gathered per command
        points, commands, cloud_index = grounding_inputs(batch)
        if text is None:
            text = self.encode_text(commands)
        elif text.pooled.shape[0] != len(commands):
            raise ValueError(f"text features have {text.pooled.shape[0]} rows for {len(commands)} commands")
        bev_maps = [self.bev_backbone(self.point_encoder(points))]
        if self.image_branch is not None:
            bev_maps.append(self.image_branch(batch, bev_maps[0]))
        colour = None
        if self.attributes is not None:
            colour = bev_maps[-1] if self.attributes.colour_map is None else \
                self.attributes.colour_map(points, bev_maps[0].shape[2:])
            if self.attributes.fuse_colour:
                bev_maps.append(colour)
        aux = {}
        if self.aux_detection is not None and self.training:
            aux = self.aux_detection(torch.cat(bev_maps, dim=1))
        if self.fusion.late:  # the WSA context runs once per cloud, the language multiplies in after it
            context = self.wsa(self.fusion.project(bev_maps))
            fused = self.fusion.modulate(context, text.pooled, text.tokens, text.mask, cloud_index)
        else:  # the paper: fusion, then WSA on the language-conditioned map, per command
            fused = self.wsa(self.fusion([per_command(m, cloud_index) for m in bev_maps], text.pooled, text.tokens,
                                         text.mask))
        outputs = self.head(fused)
        if self.attributes is not None:
            attributes = self.attributes(colour, text.tokens, text.mask, cloud_index)
            outputs["heatmap"] = outputs["heatmap"] + attributes.pop("attr_score").to(outputs["heatmap"].dtype)
            outputs.update(attributes)
        if self.spatial_prior is not None:
            outputs["heatmap"] = outputs["heatmap"] + self.spatial_prior(text.tokens, text.mask,
                                                                             outputs["heatmap"].shape[2:])
        if self.rerank is not None:
            outputs["heatmap"] = self.rerank(outputs["heatmap"], fused, text.tokens, text.mask)
        outputs.update(aux)
        return outputs

    def loss(self, outputs: dict[str, torch.Tensor], batch: dict) -> dict[str, torch.Tensor]:
        if self.criterion is None:
            raise RuntimeError("this model was built without a criterion; build it with training.checkpoint."
                               "build_model to train it")
        if "gt_boxes" not in batch:
            raise KeyError("loss needs batch['gt_boxes'] (B, 7); collate adds it when every sample has a box")
        gt = batch["gt_boxes"].to(outputs["heatmap"].device)
        aux = {}
        if self.aux_detection is not None:
            outputs, aux = self.aux_detection.split(outputs)
        if self.attributes is None:
            result = self.criterion(outputs, gt, self.coder)
        else:
            labels = self.attributes.vocabulary.labels(batch["commands"]).to(gt.device)
            result = self.criterion(outputs, gt, self.coder, attribute_labels=labels)
        if aux:  # train mode: + weight * the detector's loss on every annotated object of each cloud
            parts = self.aux_detection.loss(aux, batch, self.coder)
            result["loss"] = result["loss"] + self.aux_detection.weight * parts["aux_loss"]
            result.update({k: v.detach() for k, v in parts.items()})
        return result

    @torch.no_grad()
    def predict(self, batch: dict, logit_bonus: Optional[torch.Tensor] = None,
                text: Optional[TextFeatures] = None) -> dict[str, torch.Tensor]:
        """``boxes`` (B, 7), ``scores`` (B,), ``index`` (B,): ``CenterGridCoder.decode_grounding`` of the head maps
        (``text``: cached :meth:`encode_text` of the batch's commands, as in :meth:`forward`)."""
        return self.coder.decode_grounding(self.forward(batch, text), logit_bonus)


def build_mssg(model_cfg: dict, tokenizer, bert: Optional[nn.Module] = None,
               criterion: Optional[nn.Module] = None) -> MSSG:
    """Assemble MSSG from the ``model`` config section (see each part's module docstring for its keys)."""
    if "text_encoder" not in model_cfg:
        raise ValueError(f"model.text_encoder is required (got sections {sorted(model_cfg)})")
    point_encoder, bev_backbone, coder = build_bev_trunk(model_cfg)
    text_encoder = build_text_encoder(model_cfg["text_encoder"], tokenizer, bert)
    fusion_cfg = model_cfg.get("fusion", {})
    bev_channels = [bev_backbone.out_channels]
    image_branch = None
    if model_cfg.get("image_encoder") is not None:
        same_width = fusion_cfg.get("bev_merge", "concat") != "concat"  # add/multiply need the point map's width
        image_branch = build_image_branch(model_cfg["image_encoder"], model_cfg.get("image_lifting", {}), coder.origin,
                                          coder.cell_size, bev_backbone.out_channels if same_width else None)
        bev_channels.append(image_branch.out_channels)
    attributes = build_attributes(model_cfg.get("attributes"), None if image_branch is None else
                                  image_branch.out_channels, text_encoder.out_channels, (coder.origin, coder.cell_size))
    if attributes is not None and attributes.fuse_colour:
        bev_channels.append(attributes.colour_map.out_channels)
    fusion = build_fusion(fusion_cfg, bev_channels, text_encoder.out_channels, grid=(coder.origin, coder.cell_size))
    wsa = build_wsa(model_cfg.get("wsa", {}), fusion.out_channels)
    head = build_head(model_cfg.get("head", {}), fusion.out_channels)
    aux_detection = None
    if model_cfg.get("aux_detection") is not None:
        aux_detection = call_with_config(AuxDetection, "model.aux_detection", sum(bev_channels),
                                         model_cfg.get("head", {}), **model_cfg["aux_detection"])
    rerank = build_rerank(model_cfg.get("rerank"), fusion.out_channels, text_encoder.out_channels,
                          (coder.origin, coder.cell_size))
    spatial_prior = build_spatial_prior(model_cfg.get("spatial_prior"), text_encoder.out_channels,
                                        (coder.origin, coder.cell_size))
    return MSSG(point_encoder, bev_backbone, text_encoder, fusion, wsa, head, coder, criterion, image_branch,
                attributes, aux_detection, rerank, spatial_prior)
