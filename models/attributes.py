"""Attribute grounding: the colour a command names, matched cell by cell against the camera's colour.

Not in the paper; MAttNet's attribute branch (Yu et al. 2018), on the BEV grid. MSSG's only path from
"red" to the red car is the product of the command's [CLS] vector with the fused BEV map: the model has to
discover, from the grounding loss alone, both which image features mean "red" and which direction of [CLS]
means "red". In 2,000 steps it does not: MSSG + Img lands on a same-class object of another colour as
often as MSSG does. Here both halves are supervised directly and meet in a fixed form:

- ``image_head`` (3x3 conv + BN + ReLU + 1x1 conv) on the image BEV map gives every cell a distribution
  ``p(k | cell)`` over the ``K`` attribute words;
- ``text_head`` attention-pools the command's token features and gives ``q`` over the words plus "none";
- the heatmap logit of every cell gains ``scale * sum_k q_k log p(k | cell)``: about 0 when the command
  names no attribute (``q`` on "none"), ``scale * log p(red | cell)`` when it says "red".

Weak labels from the text alone (:class:`AttributeVocabulary`): an attribute word of the command is taken to
describe the referred object ("the red car behind the white van"), so the image head learns it at the GT
centre cell and the text head learns to find it. No attribute annotation is needed, so the same recipe trains
on real Talk2Car. training.losses adds both cross-entropies (weight ``model.loss.attribute_weight``).
``label_rule`` "first" takes the first attribute word anywhere: wrong when it describes the relation's anchor
("the car behind the white van": 214 of the 624 colour commands of a 2,000-command simulated dev split);
"before_relation" labels such a command "none" (its colour word follows a relation word): on that split 394 of
the 410 right labels kept, 16 lost to "none", none wrong. Telling the text head only "that word or none"
collapsed it onto "none" within 100 steps.

Keys (``model.attributes``): ``words`` (the vocabulary; ``"grey|gray"`` lists synonyms of one attribute;
default :data:`COLOUR_WORDS`), ``hidden`` (32: width of the image head), ``scale`` (1.0: initial value of
the learned score scale), ``label_rule`` ("first" | "before_relation"), ``text_gradient`` (true: the text head's
loss also trains the text encoder; false: it reads detached token features); ``painted_columns`` (the r, g, b
columns of painted points, ``data.paint_points``) reads the colour from the points (:class:`PaintedColourBEV`,
``painted_channels`` 16 wide, max-pooled over ``painted_pool`` cells, 1) instead of an image branch, and
``painted_fusion`` (false) appends that map to the fusion's BEV maps too.
"""
from __future__ import annotations

import re
from typing import Sequence

import torch
from torch import nn

from models.inputs import per_command
from models.registry import call_with_config

COLOUR_WORDS = ("white", "black", "silver", "grey|gray", "red", "blue", "green", "yellow", "orange", "brown")


# Words that attach a second noun phrase to the first one ("the car *behind* the white van"): an attribute word
# after one of them describes that other object (the relation's anchor), not the referred one.
RELATION_WORDS = ("behind", "after", "before", "in front of", "ahead of", "back of", "between", "next to", "beside",
                  "alongside", "near", "nearby", "close to", "by")
LABEL_RULES = ("first", "before_relation")


class AttributeVocabulary:
    """Attribute words -> the index of the one a command names for its referred object (``len(words)`` = none).

    ``rule`` "first": the first attribute word anywhere; "before_relation": the first one unless a relation word
    (:data:`RELATION_WORDS`) stands between the command's first noun phrase (its first determiner, or the
    attribute word itself when it comes earlier) and it, i.e. unless it describes the relation's anchor
    ("park behind the red car": red; "stay behind the car next to the red van": none)."""

    def __init__(self, words: Sequence[str] = COLOUR_WORDS, rule: str = "first"):
        if isinstance(words, str) or not words:
            raise ValueError(f"model.attributes.words must be a non-empty list of words, got {words!r}")
        if rule not in LABEL_RULES:
            raise ValueError(f"model.attributes.label_rule must be one of {list(LABEL_RULES)}, got {rule!r}")
        self.rule = rule
        self.words = [str(w).strip().lower() for w in words]
        if any(not w or not all(s.strip() for s in w.split("|")) for w in self.words):
            raise ValueError(f"model.attributes.words: empty word in {list(words)}")
        alternatives = [(i, s.strip()) for i, w in enumerate(self.words) for s in w.split("|")]
        self._index = {s: i for i, s in alternatives}
        self._pattern = re.compile(r"\b(" + "|".join(re.escape(s) for _, s in sorted(
            alternatives, key=lambda a: -len(a[1]))) + r")\b")

    def __len__(self) -> int:
        return len(self.words)

    def label(self, command: str) -> int:
        """The attribute the command names for its referred object under ``rule``; ``len(self)``: none."""
        text = command.lower()
        match = self._pattern.search(text)
        if match is None:
            return len(self.words)
        if self.rule == "before_relation":
            determiner = _DETERMINER.search(text)
            start = match.start() if determiner is None else min(match.start(), determiner.start())
            if _RELATION.search(text, start, match.start()) is not None:
                return len(self.words)
        return self._index[match.group(1)]

    def labels(self, commands: Sequence[str]) -> torch.Tensor:
        """(B,) long: each command's attribute label (:meth:`label`), ``len(self)`` when it names none."""
        return torch.tensor([self.label(c) for c in commands], dtype=torch.long)


_DETERMINER = re.compile(r"\b(the|a|an|this|that)\b")
_RELATION = re.compile(r"\b(" + "|".join(re.escape(w) for w in RELATION_WORDS) + r")\b")


class AttributeGrounding(nn.Module):
    """Image BEV map (B, C, H, W) + tokens (B, T, C_t) and mask (B, T) -> cell logits (B, K, H, W),
    command logits (B, K + 1) and the heatmap score (B, 1, H, W)."""

    def __init__(self, image_channels: int, text_channels: int, words: Sequence[str] = COLOUR_WORDS,
                 hidden: int = 32, scale: float = 1.0, label_rule: str = "first", text_gradient: bool = True,
                 colour_map: "PaintedColourBEV | None" = None, fuse_colour: bool = False):
        super().__init__()
        self.vocabulary = AttributeVocabulary(words, label_rule)
        k = len(self.vocabulary)
        self.image_head = nn.Sequential(nn.Conv2d(image_channels, hidden, 3, padding=1, bias=False),
                                        nn.BatchNorm2d(hidden, eps=1e-3), nn.ReLU(), nn.Conv2d(hidden, k, 1))
        self.token_attention = nn.Linear(text_channels, 1)
        self.text_head = nn.Linear(text_channels, k + 1)
        self.scale = nn.Parameter(torch.tensor(float(scale)))
        self.text_gradient = bool(text_gradient)  # False: the attribute losses do not reach the text encoder
        self.colour_map = colour_map  # painted points' colour map, read in place of the image branch's
        self.fuse_colour = bool(fuse_colour) and colour_map is not None  # it also joins the fusion's BEV maps

    def forward(self, image_bev: torch.Tensor, tokens: torch.Tensor, mask: torch.Tensor,
                cloud_index: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """``image_bev`` is per cloud (C, ...) and ``cloud_index`` (B,) gives each command's cloud (None: one
        command per cloud): the cells' colour does not depend on the command, so the image head runs once per
        cloud and its output is gathered per command."""
        cell_logits = self.image_head(image_bev)
        log_p = torch.log_softmax(cell_logits.float(), dim=1)                     # (C, K, H, W)
        cell_logits, log_p = per_command(cell_logits, cloud_index), per_command(log_p, cloud_index)  # (B, K, H, W)
        if not self.text_gradient:
            tokens = tokens.detach()
        attention = self.token_attention(tokens).squeeze(-1).masked_fill(~mask.to(tokens.device), float("-inf"))
        pooled = torch.einsum("bt,btc->bc", torch.softmax(attention, dim=1), tokens)
        text_logits = self.text_head(pooled)
        q = torch.softmax(text_logits.float(), dim=1)[:, :-1]                      # (B, K), "none" dropped
        score = self.scale * torch.einsum("bk,bkhw->bhw", q, log_p).unsqueeze(1)
        return {"attr_cell_logits": cell_logits, "attr_text_logits": text_logits, "attr_score": score}


class PaintedColourBEV(nn.Module):
    """Painted points (``data.paint_points``: r, g, b per point) -> a colour map on the head's grid, in place of the
    image branch's: each point's colour and height through a linear layer + BN + ReLU, max over the points of
    each cell. The height lets it prefer a car's roof and sides over the road around it. A few thousand
    multiply-adds per point; no image in the batch."""

    def __init__(self, columns: Sequence[int], origin: Sequence[float], cell_size: Sequence[float],
                 channels: int = 16, pool: int = 1):
        super().__init__()
        self.columns = [int(c) for c in columns]
        if len(self.columns) != 3 or min(self.columns) < 3:
            raise ValueError(f"model.attributes.painted_columns must be the 3 point columns of r, g, b (after x, y, z), "
                             f"got {list(columns)}")
        self.origin, self.cell_size = tuple(float(v) for v in origin), tuple(float(v) for v in cell_size)
        self.out_channels = int(channels)
        self.point_net = nn.Sequential(nn.Linear(4, channels, bias=False), nn.BatchNorm1d(channels, eps=1e-3),
                                       nn.ReLU())
        if int(pool) < 1 or int(pool) % 2 == 0:
            raise ValueError(f"model.attributes.painted_pool must be an odd cell count >= 1, got {pool}")
        self.pool = int(pool)

    def forward(self, points: Sequence[torch.Tensor], grid_shape: Sequence[int]) -> torch.Tensor:
        h, w = int(grid_shape[0]), int(grid_shape[1])
        need = max(self.columns) + 1
        device = self.point_net[0].weight.device
        cells, features = [], []
        for i, p in enumerate(points):
            if p.ndim != 2 or p.shape[1] < need:
                raise ValueError(f"points[{i}] must be (N, >={need}) with r, g, b in columns {self.columns} "
                                 f"(data.paint_points), got {tuple(p.shape)}")
            p = p.to(device=device, dtype=torch.float32)
            col = torch.floor((p[:, 0] - self.origin[0]) / self.cell_size[0]).long()
            row = torch.floor((p[:, 1] - self.origin[1]) / self.cell_size[1]).long()
            inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
            cells.append((i * h + row[inside]) * w + col[inside])
            features.append(torch.cat([p[inside][:, self.columns], p[inside, 2:3] / 4.0], dim=1))
        return self.pool_cells(torch.cat(features), torch.cat(cells), len(points), h, w)

    def pool_cells(self, features: torch.Tensor, cells: torch.Tensor, clouds: int, h: int, w: int) -> torch.Tensor:
        """Point inputs (N, 4: r, g, b, z/4) and their flat cells (N,) in [0, clouds*h*w] -> (clouds, C, h, w); the
        extra cell ``clouds*h*w`` takes the points outside the grid and is dropped (the exported graph gets every
        point, with that cell from ``models.backends.PaintedCells``)."""
        x = self.point_net(features)
        out = x.new_zeros(clouds * h * w + 1, x.shape[1])  # ReLU output >= 0: empty cells stay 0
        out = out.scatter_reduce(0, cells[:, None].expand(-1, x.shape[1]), x, "amax", include_self=True)
        out = out[: clouds * h * w].view(clouds, h, w, -1).permute(0, 3, 1, 2).contiguous()
        if self.pool > 1:  # each cell also sees its neighbours' colours: a car's sides around its centre cell
            out = nn.functional.max_pool2d(out, self.pool, stride=1, padding=self.pool // 2)
        return out


def build_attributes(cfg: dict | None, image_channels: int | None, text_channels: int,
                     grid: tuple | None = None) -> AttributeGrounding | None:
    """``model.attributes`` -> AttributeGrounding on the image branch's map, or with ``painted_columns`` (the r, g, b
    columns of painted points) on a :class:`PaintedColourBEV` (``painted_channels`` wide) of the head's ``grid``
    ((origin, cell size)), kept as its ``colour_map``."""
    if cfg is None:
        return None
    if not isinstance(cfg, dict):
        raise ValueError(f"model.attributes must be a mapping (e.g. {{words: [red, blue]}}) or null, got {cfg!r}")
    cfg = dict(cfg)
    for key in ("colour_map", "fuse_colour"):  # built here from the painted_* keys, never given directly
        if key in cfg:
            raise ValueError(f"model.attributes: unknown key {key!r} (use painted_columns / painted_fusion)")
    columns, channels = cfg.pop("painted_columns", None), cfg.pop("painted_channels", 16)
    pool, fuse = cfg.pop("painted_pool", 1), cfg.pop("painted_fusion", False)
    colour_map = None
    if columns is not None:
        colour_map = PaintedColourBEV(columns, *grid, channels=channels, pool=pool)
        image_channels = colour_map.out_channels
    elif image_channels is None:
        raise ValueError("model.attributes needs the image branch (model.image_encoder) or painted points "
                         "(model.attributes.painted_columns with data.paint_points): colour is only in the image")
    return call_with_config(AttributeGrounding, "model.attributes", image_channels, text_channels, **cfg,
                            colour_map=colour_map, fuse_colour=fuse)
