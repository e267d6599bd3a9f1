"""Temporal grounding metrics (issue 16) as pure functions on JSON records.

Ground truth: the per-frame GT JSON of ``training.data.temporal`` (``{"format", "frames", "commands":
[{..., "frames": [{"offset", "sample_token", "center", "size", "yaw", ...}]}], "keyframe_objects"}``).
Predictions: one box per (command, keyframe), ``{"command_token", "sample_token", "center", "size", "yaw",
"score"}`` in that keyframe's LiDAR frame (extra keys such as ``offset`` or ``mode`` are ignored; predictions of
keyframes that are not evaluated, e.g. where the object is hidden, are counted and ignored).

- ``bev_ap`` / ``3d_ap`` ``{"A", "B"}``: over every evaluated frame, each frame scored as a command of
  ``training.metrics`` (same thresholds, Table 1; a frame without a prediction is wrong).
- ``per_offset``: ``{"0": {"count", "bev_ap", "3d_ap"}, "1": ...}`` (offset 0 = the command's own keyframe),
  ``later``: the same over every offset >= 1.
- ``switch_rate``: each prediction is matched to the annotated object of its keyframe with the highest BEV IoU
  (if above ``MATCH_IOU`` = 0.1); over consecutive frame pairs (offset k, k + 1) where both are matched, the
  fraction whose matched instance changes (0 when there is no such pair; ``num_switch_pairs`` says how many).
- ``track_rate``: the fraction of commands grounded correctly (BEV, Type A) in every one of their frames;
  ``track_rate_multi_frame`` the same over the commands with at least 2 frames.
"""
from __future__ import annotations

import numpy as np
import torch

from models.boxes import bev_iou
from training.classes import IOU_TYPES
from training.metrics import box_from_record, per_command_results

MATCH_IOU = 0.1
_SEP = "|"  # composite token command|sample for the per-frame scoring


def _frame_key(command_token: str, sample_token: str) -> str:
    return f"{command_token}{_SEP}{sample_token}"


def validate_ground_truth(gt, source: str = "frames") -> dict:
    """Check the per-frame GT JSON's shape; errors name ``source`` and the offending command."""
    if not isinstance(gt, dict) or not isinstance(gt.get("commands"), list) or \
            not isinstance(gt.get("keyframe_objects"), dict):
        raise ValueError(f"{source}: expected the per-frame GT JSON of training.annotations --frames-out "
                         "({\"format\", \"frames\", \"commands\": [...], \"keyframe_objects\": {...}})")
    if not gt["commands"]:
        raise ValueError(f"{source}: no commands to evaluate against")
    seen = set()
    for i, command in enumerate(gt["commands"]):
        token = command.get("command_token") if isinstance(command, dict) else None
        where = f"{source}: command #{i} ({token!r})"
        if not isinstance(token, str) or not token or token in seen:
            raise ValueError(f"{where}: 'command_token' must be a unique non-empty string")
        seen.add(token)
        frames = command.get("frames")
        if not isinstance(frames, list) or not frames:
            raise ValueError(f"{where}: 'frames' must be a non-empty list")
        offsets = [f.get("offset") if isinstance(f, dict) else None for f in frames]
        if offsets != list(range(len(frames))):
            raise ValueError(f"{where}: frame offsets must be 0, 1, ... in order, got {offsets}")
        for f in frames:
            if not isinstance(f.get("sample_token"), str):
                raise ValueError(f"{where}, offset {f['offset']}: 'sample_token' must be a string")
            box_from_record(f, f"{where}, offset {f['offset']}")
    return gt


def _aps(rows: list[dict]) -> dict:
    n = len(rows)
    if n == 0:
        return {"count": 0, "bev_ap": {t: float("nan") for t in IOU_TYPES}, "3d_ap": {t: float("nan") for t in IOU_TYPES}}
    return {"count": n, **{kind: {t: 100.0 * sum(r["correct"][k][t] for r in rows) / n for t in IOU_TYPES}
                           for kind, k in (("bev_ap", "bev"), ("3d_ap", "3d"))}}


def _matches(frame_boxes: dict, objects: dict) -> dict:
    """(command, sample) -> matched instance token or None, from the predicted boxes."""
    by_sample: dict[str, list] = {}
    for key, box in frame_boxes.items():
        by_sample.setdefault(key[1], []).append((key, box))
    out = {}
    for sample, items in by_sample.items():
        records = objects.get(sample, [])
        if not records:
            out.update({key: None for key, _ in items})
            continue
        gt = torch.from_numpy(np.stack([box_from_record(r, f"keyframe_objects[{sample}]") for r in records]))
        pred = torch.from_numpy(np.stack([box for _, box in items]))
        iou = bev_iou(pred, gt).numpy()
        best = iou.argmax(axis=1)
        for (key, _), j, row in zip(items, best, iou):
            out[key] = records[j]["instance_token"] if row[j] > MATCH_IOU else None
    return out


def evaluate_temporal_predictions(predictions: list[dict], ground_truth: dict, *, prediction_source="predictions",
                                  annotation_source="frames") -> dict:
    """Score per-(command, keyframe) predictions (module docstring); ``per_command`` holds a row per command."""
    gt = validate_ground_truth(ground_truth, annotation_source)
    annotations, evaluated = [], set()
    for command in gt["commands"]:
        for f in command["frames"]:
            key = _frame_key(command["command_token"], f["sample_token"])
            evaluated.add(key)
            annotations.append({"command_token": key, "category": command["category"], "tags": command.get("tags", []),
                                **{k: f[k] for k in ("center", "size", "yaw")}})
    scored, unscored = [], 0
    for i, p in enumerate(predictions):
        if not isinstance(p, dict) or not isinstance(p.get("command_token"), str) or \
                not isinstance(p.get("sample_token"), str):
            raise ValueError(f"{prediction_source} entry {i}: needs string 'command_token' and 'sample_token'")
        key = _frame_key(p["command_token"], p["sample_token"])
        if key in evaluated:
            scored.append({**p, "command_token": key})
        else:
            unscored += 1
    rows = {r["command_token"]: r for r in per_command_results(scored, annotations,
                                                               prediction_source=prediction_source,
                                                               annotation_source=annotation_source)}
    # the kept box per frame (per_command_results keeps the highest score of duplicates: do the same)
    boxes: dict = {}
    for p in scored:
        command_token, sample_token = p["command_token"].split(_SEP, 1)
        key = (command_token, sample_token)
        score = float(p.get("score", -np.inf))
        if key not in boxes or score > boxes[key][0]:
            boxes[key] = (score, box_from_record(p, f"{prediction_source} ({command_token}, {sample_token})"))
    matched = _matches({k: b for k, (_, b) in boxes.items()}, gt["keyframe_objects"])

    frame_rows, per_command = [], []
    pairs = switches = tracked = 0
    multi = multi_tracked = 0
    for command in gt["commands"]:
        token = command["command_token"]
        frames = []
        for f in command["frames"]:
            row = rows[_frame_key(token, f["sample_token"])]
            frame_rows.append({**row, "offset": f["offset"]})
            frames.append({"offset": f["offset"], "sample_token": f["sample_token"], "bev_iou": row["bev_iou"],
                           "iou3d": row["iou3d"], "correct": row["correct"],
                           "matched_instance": matched.get((token, f["sample_token"]))})
        for a, b in zip(frames, frames[1:]):
            if a["matched_instance"] is not None and b["matched_instance"] is not None:
                pairs += 1
                switches += a["matched_instance"] != b["matched_instance"]
        ok = all(f["correct"]["bev"]["A"] for f in frames)
        tracked += ok
        if len(frames) > 1:
            multi += 1
            multi_tracked += ok
        per_command.append({"command_token": token, "category": command["category"],
                            "instance_token": command.get("instance_token"), "tracked": ok, "frames": frames})
    offsets = sorted({r["offset"] for r in frame_rows})
    overall = _aps(frame_rows)
    return {
        "bev_ap": overall["bev_ap"], "3d_ap": overall["3d_ap"],
        "switch_rate": switches / pairs if pairs else 0.0,
        "track_rate": tracked / len(per_command),
        "track_rate_multi_frame": multi_tracked / multi if multi else 0.0,
        "per_offset": {str(k): _aps([r for r in frame_rows if r["offset"] == k]) for k in offsets},
        "later": _aps([r for r in frame_rows if r["offset"] >= 1]),
        "num_commands": len(per_command), "num_commands_multi_frame": multi, "num_frames": len(frame_rows),
        "num_switch_pairs": pairs, "num_switches": switches,
        "missing_predictions": sum(r["bev_iou"] is None for r in frame_rows),
        "unscored_predictions": unscored,
        "per_command": per_command,
    }


def format_temporal(results: dict) -> str:
    """Side by side: ``results`` = {label: result}, e.g. {"track off": ..., "track on": ...}."""
    first = next(iter(results.values()))
    rows = [("BEV AP@A / @B (all frames)", lambda r: f"{r['bev_ap']['A']:.1f}/{r['bev_ap']['B']:.1f}"),
            ("3D AP@A / @B (all frames)", lambda r: f"{r['3d_ap']['A']:.1f}/{r['3d_ap']['B']:.1f}"),
            ("switch rate %", lambda r: f"{100 * r['switch_rate']:.1f} ({r['num_switches']}/{r['num_switch_pairs']})"),
            ("track rate %", lambda r: f"{100 * r['track_rate']:.1f}"),
            ("track rate % (>= 2 frames)", lambda r: f"{100 * r['track_rate_multi_frame']:.1f}"),
            ("BEV AP@A later frames", lambda r: f"{r['later']['bev_ap']['A']:.1f}")]
    rows += [(f"BEV AP@A offset {k} (n={first['per_offset'][k]['count']})",
              lambda r, k=k: f"{r['per_offset'][k]['bev_ap']['A']:.1f}" if k in r["per_offset"] else "-")
             for k in first["per_offset"]]
    cells = [[fn(r) for r in results.values()] for _, fn in rows]
    width = max(len(c) for c in [*results, *(c for row in cells for c in row)]) + 3
    lines = [f"Temporal grounding on {first['num_commands']} commands, {first['num_frames']} frames "
             f"({first['num_commands_multi_frame']} commands with >= 2 frames)",
             f"{'':<28}" + "".join(f"{label:>{width}}" for label in results), "-" * (28 + width * len(results))]
    lines += [f"{name:<28}" + "".join(f"{c:>{width}}" for c in row) for (name, _), row in zip(rows, cells)]
    return "\n".join(lines)
