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

Weak labels from the text alone (:class:`AttributeVocabulary`): the first attribute word of a command is
taken to describe the referred object ("the red car behind the white van"), so the image head learns it at
the GT centre cell and the text head learns to find it. No attribute annotation is needed, so the same
recipe trains on real Talk2Car. training.losses adds both cross-entropies (weight
``model.loss.attribute_weight``). The label is wrong when the word describes another object ("the car behind
the white van": a third of the simulator's labels); telling the text head only "that word or none"
collapsed it onto "none" within 100 steps.

Keys (``model.attributes``): ``words`` (the vocabulary; ``"grey|gray"`` lists synonyms of one attribute;
default :data:`COLOUR_WORDS`), ``hidden`` (32: width of the image head), ``scale`` (1.0: initial value of
the learned score scale).
"""
from __future__ import annotations

import re
from typing import Sequence

import torch
from torch import nn

from models.registry import call_with_config

COLOUR_WORDS = ("white", "black", "silver", "grey|gray", "red", "blue", "green", "yellow", "orange", "brown")


class AttributeVocabulary:
    """Attribute words -> the index of the first one a command names (``len(words)`` = none)."""

    def __init__(self, words: Sequence[str] = COLOUR_WORDS):
        if isinstance(words, str) or not words:
            raise ValueError(f"model.attributes.words must be a non-empty list of words, got {words!r}")
        self.words = [str(w).strip().lower() for w in words]
        if any(not w or not all(s.strip() for s in w.split("|")) for w in self.words):
            raise ValueError(f"model.attributes.words: empty word in {list(words)}")
        alternatives = [(i, s.strip()) for i, w in enumerate(self.words) for s in w.split("|")]
        self._index = {s: i for i, s in alternatives}
        self._pattern = re.compile(r"\b(" + "|".join(re.escape(s) for _, s in sorted(
            alternatives, key=lambda a: -len(a[1]))) + r")\b")

    def __len__(self) -> int:
        return len(self.words)

    def first(self, command: str) -> int:
        match = self._pattern.search(command.lower())
        return len(self.words) if match is None else self._index[match.group(1)]

    def labels(self, commands: Sequence[str]) -> torch.Tensor:
        """(B,) long: each command's first attribute word, ``len(self)`` when it names none."""
        return torch.tensor([self.first(c) for c in commands], dtype=torch.long)


class AttributeGrounding(nn.Module):
    """Image BEV map (B, C, H, W) + tokens (B, T, C_t) and mask (B, T) -> cell logits (B, K, H, W),
    command logits (B, K + 1) and the heatmap score (B, 1, H, W)."""

    def __init__(self, image_channels: int, text_channels: int, words: Sequence[str] = COLOUR_WORDS,
                 hidden: int = 32, scale: float = 1.0):
        super().__init__()
        self.vocabulary = AttributeVocabulary(words)
        k = len(self.vocabulary)
        self.image_head = nn.Sequential(nn.Conv2d(image_channels, hidden, 3, padding=1, bias=False),
                                        nn.BatchNorm2d(hidden, eps=1e-3), nn.ReLU(), nn.Conv2d(hidden, k, 1))
        self.token_attention = nn.Linear(text_channels, 1)
        self.text_head = nn.Linear(text_channels, k + 1)
        self.scale = nn.Parameter(torch.tensor(float(scale)))

    def forward(self, image_bev: torch.Tensor, tokens: torch.Tensor, mask: torch.Tensor) -> dict[str, torch.Tensor]:
        cell_logits = self.image_head(image_bev)
        attention = self.token_attention(tokens).squeeze(-1).masked_fill(~mask.to(tokens.device), float("-inf"))
        pooled = torch.einsum("bt,btc->bc", torch.softmax(attention, dim=1), tokens)
        text_logits = self.text_head(pooled)
        q = torch.softmax(text_logits.float(), dim=1)[:, :-1]                      # (B, K), "none" dropped
        log_p = torch.log_softmax(cell_logits.float(), dim=1)                     # (B, K, H, W)
        score = self.scale * torch.einsum("bk,bkhw->bhw", q, log_p).unsqueeze(1)
        return {"attr_cell_logits": cell_logits, "attr_text_logits": text_logits, "attr_score": score}


def build_attributes(cfg: dict | None, image_channels: int | None, text_channels: int) -> AttributeGrounding | None:
    if cfg is None:
        return None
    if not isinstance(cfg, dict):
        raise ValueError(f"model.attributes must be a mapping (e.g. {{words: [red, blue]}}) or null, got {cfg!r}")
    if image_channels is None:
        raise ValueError("model.attributes needs the image branch (model.image_encoder): colour is only in the image")
    return call_with_config(AttributeGrounding, "model.attributes", image_channels, text_channels, **cfg)
