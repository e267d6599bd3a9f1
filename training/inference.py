"""Batched inference over a dataset, shared by the train loop, the evaluate CLI and the benchmark.

Predictions and annotations come out as the JSON records of the metrics contract, so one scorer
(`training.metrics.evaluate_predictions`) serves every caller.
"""
from __future__ import annotations

from typing import Iterable, Sequence

import numpy as np
import torch
from tqdm import tqdm

from models.inputs import GroundingSample, collate


def box_record(token: str, box: Sequence[float], score: float | None = None) -> dict:
    record = {
        "command_token": token,
        "center": [float(v) for v in box[:3]],
        "size": [float(v) for v in box[3:6]],
        "yaw": float(box[6]),
    }
    if score is not None:
        record["score"] = float(score)
    return record


def annotation_dict(token: str, command: str, category: str, box: Sequence[float], tags: Sequence[str]) -> dict:
    """The ANN.json record (LiDAR frame, our box convention) shared by every writer of annotations."""
    geometry = box_record(token, box)
    return {"command_token": token, "command": command, "category": category,
            **{k: geometry[k] for k in ("center", "size", "yaw")}, "tags": list(tags)}


def annotation_record(sample: GroundingSample) -> dict:
    """The ANN.json record of one sample."""
    return annotation_dict(sample.command_token, sample.command, sample.category, sample.box, sample.tags)


def _batches(indices: Sequence[int], batch_size: int) -> Iterable[Sequence[int]]:
    for start in range(0, len(indices), batch_size):
        yield indices[start:start + batch_size]


@torch.no_grad()
def predict_dataset(model, dataset, batch_size: int = 4, device: str = "cpu", indices: Sequence[int] | None = None,
                    commands: Sequence[str] | None = None, progress: bool = True, desc: str = "predict"):
    """Run ``model.predict`` over ``dataset``; returns (predictions, annotations) as metric records.

    ``commands`` optionally replaces each sample's text (same order as ``indices``): the language
    ablation swaps commands between samples without touching anything else.
    """
    model.eval()
    indices = list(range(len(dataset))) if indices is None else list(indices)
    predictions, annotations = [], []
    position = 0
    with tqdm(total=len(indices), desc=desc, unit="cmd", disable=not progress, leave=False) as bar:
        for batch_indices in _batches(indices, batch_size):
            samples = [dataset[i] for i in batch_indices]
            annotations += [annotation_record(s) for s in samples if s.box is not None]
            if commands is not None:
                for sample in samples:
                    sample.command = commands[position]
                    position += 1
            batch = collate(samples, device=device)
            out = model.predict(batch)
            boxes = out["boxes"].detach().cpu().numpy().astype(np.float64)
            scores = out["scores"].detach().cpu().numpy().astype(np.float64)
            for sample, box, score in zip(samples, boxes, scores):
                predictions.append(box_record(sample.command_token, box, score))
            bar.update(len(samples))
    return predictions, annotations
