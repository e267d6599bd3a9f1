"""The evaluator's ground truth: LiDAR-frame records of a command file's referred boxes (ANN.json).

Each record is ``{"command_token", "command", "category" (super class), "center": [x, y, z],
"size": [w, l, h], "yaw", "tags": [...]}`` (``training.inference.annotation_dict``); the CLI is
``python -m training.annotations``.
"""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

from training.data.nuscenes import Talk2CarDataset
from training.inference import annotation_dict


def build_annotations(dataset: Talk2CarDataset) -> list[dict]:
    """ANN.json records of every (kept) command of a dataset, from its resolved LiDAR-frame boxes."""
    return [annotation_dict(c.command_token, c.command, category, box, c.tags)
            for c, box, category in zip(dataset.commands, dataset.boxes, dataset.categories)]


def write_json_atomic(records, out: Path) -> None:
    """Write JSON to a temp file beside ``out`` and rename it in, so a reader never sees half a file."""
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=out.parent, prefix=f".{out.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            json.dump(records, f, indent=1)
        os.replace(tmp, out)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
