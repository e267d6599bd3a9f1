"""Batched inference over a dataset, shared by the train loop, the evaluate CLI and the benchmark.

Predictions and annotations come out as the JSON records of the metrics contract, so one scorer
(`training.metrics.evaluate_predictions`) serves every caller.
"""
from __future__ import annotations

from typing import Iterable, Sequence

import numpy as np
import torch
from tqdm import tqdm

from models.inputs import GroundingSample, collate, collate_grouped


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


def _keyframe_batches(dataset, indices: Sequence[int], batch_size: int) -> Iterable[list[list[int]]]:
    """Batches of ``batch_size`` keyframes, each the indices of its commands (first-appearance order)."""
    groups: dict[str, list[int]] = {}
    for i in indices:
        groups.setdefault(dataset.keyframe(i).lidar_token, []).append(i)
    keyframes = list(groups.values())
    for start in range(0, len(keyframes), batch_size):
        yield keyframes[start:start + batch_size]


def groups_keyframes(model, dataset) -> bool:
    """Whether :func:`predict_dataset` groups by keyframe by default: for models that run the command-free part once
    per cloud of a grouped batch and ground every command (MSSG: ``encode_text``), on datasets that know their
    keyframes."""
    return hasattr(model, "encode_text") and hasattr(dataset, "keyframe")


@torch.no_grad()
def predict_dataset(model, dataset, batch_size: int = 4, device: str = "cpu", indices: Sequence[int] | None = None,
                    commands: Sequence[str] | None = None, progress: bool = True, desc: str = "predict",
                    group_by_keyframe: bool | None = None):
    """Run ``model.predict`` over ``dataset``; returns (predictions, annotations) as metric records.

    ``commands`` optionally replaces each sample's text (same order as ``indices``): the language
    ablation swaps commands between samples without touching anything else.

    ``group_by_keyframe`` (default: :func:`groups_keyframes`): a batch is ``batch_size`` keyframes with all their
    commands (``training.data.grouped.load_group``: each cloud loaded once, ``models.inputs.collate_grouped``), so
    the point branch runs once per keyframe, as the node runs it once per cloud; records come out in ``indices``
    order either way.
    """
    model.eval()
    indices = list(range(len(dataset))) if indices is None else list(indices)
    replacement = None if commands is None else dict(zip(indices, commands))
    if group_by_keyframe is None:
        group_by_keyframe = groups_keyframes(model, dataset)
    records: dict[int, tuple] = {}
    with tqdm(total=len(indices), desc=desc, unit="cmd", disable=not progress, leave=False) as bar:
        if group_by_keyframe:
            from training.data.grouped import load_group

            batches = ((groups, [load_group(dataset, g) for g in groups])
                       for groups in _keyframe_batches(dataset, indices, batch_size))
        else:
            batches = (([[i] for i in batch_indices], [[dataset[i]] for i in batch_indices])
                       for batch_indices in _batches(indices, batch_size))
        for groups, sample_groups in batches:
            flat_indices = [i for g in groups for i in g]
            samples = [s for g in sample_groups for s in g]
            annotation = {i: annotation_record(s) for i, s in zip(flat_indices, samples) if s.box is not None}
            if replacement is not None:
                for i, sample in zip(flat_indices, samples):
                    sample.command = replacement[i]
            batch = collate_grouped(sample_groups, device=device) if group_by_keyframe else collate(samples,
                                                                                                     device=device)
            out = model.predict(batch)
            boxes = out["boxes"].detach().cpu().numpy().astype(np.float64)
            scores = out["scores"].detach().cpu().numpy().astype(np.float64)
            for i, sample, box, score in zip(flat_indices, samples, boxes, scores):
                records[i] = (box_record(sample.command_token, box, score), annotation.get(i))
            bar.update(len(samples))
    predictions = [records[i][0] for i in indices]
    annotations = [records[i][1] for i in indices if records[i][1] is not None]
    return predictions, annotations
