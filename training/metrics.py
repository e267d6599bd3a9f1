"""The paper's grounding metrics as pure functions (MSSG, Sec. "Evaluation Metrics", Tables 2 and 3).

Each command has exactly one ground-truth object and the model gives exactly one box per command,
so precision equals recall and AP(%) = 100 x correct / commands. A command is correct at
threshold type T when IoU > ``IOU_THRESHOLDS[T][class]`` (strictly); a command without a
prediction is wrong. BEV AP uses the rotated bird's-eye-view IoU, 3D AP the 3D IoU.

Record formats (all boxes in the LiDAR frame of the command's sweep, see docs/ARCHITECTURE.md):
- annotation: ``{"command_token", "command", "category", "center": [x, y, z], "size": [w, l, h],
  "yaw", "tags": [...]}`` (``category`` a super class; ``command`` and ``tags`` optional here),
- prediction: ``{"command_token", "center", "size", "yaw", "score"}`` (``score`` optional),
- proposals: ``{"command_token", "boxes": [{"center", "size", "yaw", "score"}, ...]}``.
"""
from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import numpy as np
import torch

from models.boxes import bev_iou_paired, iou3d_paired
from models.classes import SUPER_CLASSES
from training.classes import IOU_THRESHOLDS, IOU_TYPES

log = logging.getLogger(__name__)

_SHOW_TOKENS = 5  # how many offending tokens a warning lists


def load_json(path, what: str):
    """Read a JSON file; a missing or broken one raises an error naming the file and what it is."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} file not found: {path}")
    try:
        with path.open(encoding="utf-8") as f:
            return json.load(f)
    except json.JSONDecodeError as e:
        raise ValueError(f"{what} file {path} is not valid JSON: {e}") from None


def load_json_list(path, what: str) -> list[dict]:
    """Read a JSON file that must hold a list of objects; errors name the file and what it is."""
    path = Path(path)
    data = load_json(path, what)
    if not isinstance(data, list):
        raise ValueError(f"{what} file {path} must hold a JSON list of objects, got {type(data).__name__}")
    for i, rec in enumerate(data):
        if not isinstance(rec, dict):
            raise ValueError(f"{what} file {path}: entry {i} must be a JSON object, got {type(rec).__name__}")
    return data


def write_json(result: dict, path) -> None:
    """Write a result dict as indented JSON (creating the folder), atomically via a temp file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    tmp.replace(path)


def _describe(rec: dict, i: int, source: str) -> str:
    token = rec.get("command_token")
    return f"{source} entry {i}" + (f" (command_token {token!r})" if token is not None else "")


def _token(rec: dict, i: int, source: str) -> str:
    token = rec.get("command_token")
    if not isinstance(token, str) or not token:
        raise ValueError(f"{_describe(rec, i, source)}: 'command_token' must be a non-empty string")
    return token


def box_from_record(rec: dict, where: str) -> np.ndarray:
    """``{"center", "size", "yaw"}`` -> ``(7,)`` box ``[x, y, z, w, l, h, yaw]`` with checks."""
    for key in ("center", "size", "yaw"):
        if key not in rec:
            raise ValueError(f"{where}: missing key {key!r}")
    try:
        center = np.asarray(rec["center"], dtype=np.float64)
        size = np.asarray(rec["size"], dtype=np.float64)
        yaw = float(rec["yaw"])
    except (TypeError, ValueError):
        raise ValueError(f"{where}: 'center', 'size' and 'yaw' must be numbers") from None
    if center.shape != (3,):
        raise ValueError(f"{where}: 'center' must be [x, y, z], got {rec['center']!r}")
    if size.shape != (3,):
        raise ValueError(f"{where}: 'size' must be [w, l, h], got {rec['size']!r}")
    box = np.concatenate([center, size, [yaw]])
    if not np.isfinite(box).all():
        raise ValueError(f"{where}: box values must be finite, got center={rec['center']!r} "
                         f"size={rec['size']!r} yaw={rec['yaw']!r}")
    if (size <= 0).any():
        raise ValueError(f"{where}: 'size' [w, l, h] must be positive, got {rec['size']!r}")
    return box


def _score(rec: dict, where: str) -> float:
    score = rec.get("score", -math.inf)
    if isinstance(score, bool) or not isinstance(score, (int, float)) or math.isnan(score):
        raise ValueError(f"{where}: 'score' must be a number, got {score!r}")
    return float(score)


def parse_annotations(annotations: list[dict], source: str = "annotations") -> list[dict]:
    """Validate annotation records -> list of ``{"command_token", "category", "tags", "box"}``."""
    if not annotations:
        raise ValueError(f"{source}: no annotations to evaluate against")
    parsed, seen = [], set()
    for i, rec in enumerate(annotations):
        where = _describe(rec, i, source)
        token = _token(rec, i, source)
        if token in seen:
            raise ValueError(f"{where}: command_token appears more than once in the annotations")
        seen.add(token)
        category = rec.get("category")
        if category not in SUPER_CLASSES:
            raise ValueError(f"{where}: 'category' must be one of {', '.join(SUPER_CLASSES)}, got {category!r}")
        tags = rec.get("tags", [])
        if not isinstance(tags, list) or not all(isinstance(t, str) for t in tags):
            raise ValueError(f"{where}: 'tags' must be a list of strings, got {tags!r}")
        parsed.append({"command_token": token, "category": category, "tags": sorted(set(tags)),
                       "box": box_from_record(rec, where)})
    return parsed


def _warn_unknown(unknown: list[str], what: str) -> None:
    if unknown:
        shown = ", ".join(repr(t) for t in unknown[:_SHOW_TOKENS]) + (" ..." if len(unknown) > _SHOW_TOKENS else "")
        log.warning("ignoring %d entries of %s whose command_token is not in the annotations: %s",
                    len(unknown), what, shown)


def parse_predictions(predictions: list[dict], known_tokens, source: str = "predictions") -> dict[str, np.ndarray]:
    """Validate predictions -> ``{command_token: (7,) box}``, one per command.

    Unknown tokens are ignored (warned, since it usually means the wrong split); for duplicate
    tokens the highest-scoring box is kept (warned), ties keep the first.
    """
    known = set(known_tokens)
    best: dict[str, tuple[float, np.ndarray]] = {}
    unknown, duplicated = [], set()
    for i, rec in enumerate(predictions):
        where = _describe(rec, i, source)
        token = _token(rec, i, source)
        box = box_from_record(rec, where)
        score = _score(rec, where)
        if token not in known:
            unknown.append(token)
            continue
        if token in best:
            duplicated.add(token)
            if score <= best[token][0]:
                continue
        best[token] = (score, box)
    _warn_unknown(unknown, source)
    if duplicated:
        dup = sorted(duplicated)
        log.warning("%d commands have several entries in %s; keeping the highest score for each: %s", len(dup), source,
                    ", ".join(repr(t) for t in dup[:_SHOW_TOKENS]) + (" ..." if len(dup) > _SHOW_TOKENS else ""))
    return {token: box for token, (_, box) in best.items()}


def _thresholds(categories: list[str]) -> dict[str, np.ndarray]:
    return {t: np.array([IOU_THRESHOLDS[t][c] for c in categories]) for t in IOU_TYPES}


def per_command_results(predictions: list[dict], annotations: list[dict], *, prediction_source="predictions",
                        annotation_source="annotations") -> list[dict]:
    """One row per annotated command: ``command_token``, ``category``, ``tags``, ``bev_iou`` and
    ``iou3d`` (None when there is no prediction) and ``correct`` ``{"bev": {"A", "B"}, "3d": {...}}``."""
    anns = parse_annotations(annotations, annotation_source)
    preds = parse_predictions(predictions, (a["command_token"] for a in anns), prediction_source)
    has_pred = np.array([a["command_token"] in preds for a in anns])
    bev = np.zeros(len(anns))
    i3d = np.zeros(len(anns))
    if has_pred.any():
        gt = torch.from_numpy(np.stack([a["box"] for a, p in zip(anns, has_pred) if p]))
        pr = torch.from_numpy(np.stack([preds[a["command_token"]] for a, p in zip(anns, has_pred) if p]))
        bev[has_pred] = bev_iou_paired(pr, gt).numpy()
        i3d[has_pred] = iou3d_paired(pr, gt).numpy()
    thr = _thresholds([a["category"] for a in anns])
    correct = {kind: {t: has_pred & (iou > thr[t]) for t in IOU_TYPES} for kind, iou in (("bev", bev), ("3d", i3d))}
    return [
        {
            "command_token": a["command_token"],
            "category": a["category"],
            "tags": a["tags"],
            "bev_iou": float(bev[k]) if has_pred[k] else None,
            "iou3d": float(i3d[k]) if has_pred[k] else None,
            "correct": {kind: {t: bool(correct[kind][t][k]) for t in IOU_TYPES} for kind in correct},
        }
        for k, a in enumerate(anns)
    ]


def _aps(rows: list[dict]) -> dict:
    n = len(rows)
    return {
        "count": n,
        "bev_ap": {t: 100.0 * sum(r["correct"]["bev"][t] for r in rows) / n for t in IOU_TYPES},
        "3d_ap": {t: 100.0 * sum(r["correct"]["3d"][t] for r in rows) / n for t in IOU_TYPES},
    }


def summarize(rows: list[dict]) -> dict:
    """Per-command rows (from :func:`per_command_results`) -> the evaluation result dict."""
    overall = _aps(rows)
    per_class = {c: _aps([r for r in rows if r["category"] == c]) for c in SUPER_CLASSES
                 if any(r["category"] == c for r in rows)}
    tags = sorted({t for r in rows for t in r["tags"]})
    by_tag = {tag: _aps([r for r in rows if tag in r["tags"]]) for tag in tags}
    class_mean = {kind: {t: float(np.mean([pc[kind][t] for pc in per_class.values()])) for t in IOU_TYPES}
                  for kind in ("bev_ap", "3d_ap")}
    return {
        "bev_ap": overall["bev_ap"],
        "3d_ap": overall["3d_ap"],
        "per_class": per_class,
        "class_mean": class_mean,
        "by_tag": by_tag,
        "num_commands": len(rows),
        "missing_predictions": sum(r["bev_iou"] is None for r in rows),
    }


def evaluate_predictions(predictions: list[dict], annotations: list[dict], *, prediction_source="predictions",
                         annotation_source="annotations") -> dict:
    """Score one-box-per-command predictions against the annotations (the Table 2 metrics).

    Returns ``{"bev_ap": {"A", "B"}, "3d_ap": {"A", "B"}, "per_class": {cls: {"count", "bev_ap",
    "3d_ap"}}, "class_mean": {"bev_ap", "3d_ap"}, "by_tag": {tag: {"count", "bev_ap", "3d_ap"}},
    "num_commands", "missing_predictions"}``, APs in percent. The ``*_source`` names appear in
    error messages (pass the file paths).
    """
    rows = per_command_results(predictions, annotations, prediction_source=prediction_source,
                               annotation_source=annotation_source)
    return summarize(rows)


def _ap_line(label: str, entry: dict, count: str = "") -> str:
    return (f"{label:<22}{count:>7}  {entry['bev_ap']['A']:6.1f} {entry['bev_ap']['B']:6.1f}   "
            f"{entry['3d_ap']['A']:6.1f} {entry['3d_ap']['B']:6.1f}")


def format_tables(result: dict) -> str:
    """The paper's Table 2 layout (BEV AP @A @B, 3D AP @A @B), then per class and per tag."""
    head = (f"{'':<22}{'count':>7}  {'BEV AP':^13}   {'3D AP':^13}\n"
            f"{'':<22}{'':>7}  {'@A':>6} {'@B':>6}   {'@A':>6} {'@B':>6}")
    rule = "-" * len(head.splitlines()[0])
    lines = [
        f"Grounding AP (%) on {result['num_commands']} commands "
        f"({result['missing_predictions']} without a prediction count as wrong)",
        head, rule,
        _ap_line("all commands", result, str(result["num_commands"])),
        _ap_line("mean over classes", result["class_mean"], str(len(result["per_class"]))),
        "", "Per class", head, rule,
    ]
    lines += [_ap_line(c, e, str(e["count"])) for c, e in result["per_class"].items()]
    if result["by_tag"]:
        lines += ["", "Per tag", head, rule]
        lines += [_ap_line(t, e, str(e["count"])) for t, e in result["by_tag"].items()]
    return "\n".join(lines)


def parse_proposals(proposals: list[dict], known_tokens, source: str = "proposals") -> dict[str, np.ndarray]:
    """Validate proposal records -> ``{command_token: (K, 7) boxes}`` (repeated tokens are merged)."""
    known = set(known_tokens)
    boxes: dict[str, list[np.ndarray]] = {}
    unknown, repeated = [], set()
    for i, rec in enumerate(proposals):
        where = _describe(rec, i, source)
        token = _token(rec, i, source)
        entries = rec.get("boxes")
        if not isinstance(entries, list):
            raise ValueError(f"{where}: 'boxes' must be a list of {{center, size, yaw, score}} objects")
        parsed = []
        for j, entry in enumerate(entries):
            if not isinstance(entry, dict):
                raise ValueError(f"{where}, box {j}: must be a JSON object")
            parsed.append(box_from_record(entry, f"{where}, box {j}"))
        if token not in known:
            unknown.append(token)
            continue
        if token in boxes:
            repeated.add(token)
        boxes.setdefault(token, []).extend(parsed)
    _warn_unknown(unknown, source)
    if repeated:
        log.warning("%d commands appear in several %s entries; their boxes are merged", len(repeated), source)
    return {t: np.stack(b) if b else np.zeros((0, 7)) for t, b in boxes.items()}


def upper_bound(proposals: list[dict], annotations: list[dict], *, proposal_source="proposals",
                annotation_source="annotations") -> dict:
    """Table 3: share of commands where ANY proposal has BEV IoU > the class threshold.

    This bounds a grounding-by-detection baseline: if no candidate covers the object, ranking
    cannot pick it. Returns ``{"found": {"A", "B"}, "total", "ratio": {"A", "B"},
    "missing_proposals", "per_class": {cls: {"total", "found": {...}, "ratio": {...}}}}``.
    """
    anns = parse_annotations(annotations, annotation_source)
    props = parse_proposals(proposals, (a["command_token"] for a in anns), proposal_source)
    owner = np.concatenate([np.full(len(props.get(a["command_token"], ())), k) for k, a in enumerate(anns)])
    best = torch.zeros(len(anns), dtype=torch.float64)
    if len(owner):
        owner_t = torch.from_numpy(owner.astype(np.int64))
        cand = torch.from_numpy(np.concatenate([props[t] for t in (a["command_token"] for a in anns) if t in props]))
        gt = torch.from_numpy(np.stack([a["box"] for a in anns]))[owner_t]
        best = best.scatter_reduce(0, owner_t, bev_iou_paired(cand, gt), reduce="amax", include_self=True)
    categories = [a["category"] for a in anns]
    has_any = np.array([len(props.get(a["command_token"], ())) > 0 for a in anns])
    thr = _thresholds(categories)
    found = {t: has_any & (best.numpy() > thr[t]) for t in IOU_TYPES}

    def _counts(mask):
        total = int(mask.sum())
        hits = {t: int((found[t] & mask).sum()) for t in IOU_TYPES}
        return total, hits, {t: hits[t] / total for t in IOU_TYPES}

    total, hits, ratio = _counts(np.ones(len(anns), dtype=bool))
    per_class = {}
    cats = np.array(categories)
    for c in SUPER_CLASSES:
        if (cats == c).any():
            c_total, c_hits, c_ratio = _counts(cats == c)
            per_class[c] = {"total": c_total, "found": c_hits, "ratio": c_ratio}
    return {"found": hits, "total": total, "ratio": ratio, "missing_proposals": int((~has_any).sum()),
            "per_class": per_class}


def format_upper_bound(result: dict) -> str:
    """The paper's Table 3 layout: Found / Total / Ratio per IoU type, then per class."""
    lines = [
        f"Proposal upper bound (BEV IoU > class threshold); {result['missing_proposals']} commands without proposals",
        f"{'IoU type':<10}{'Found':>8}{'Total':>8}{'Ratio':>8}",
        "-" * 34,
    ]
    lines += [f"{t:<10}{result['found'][t]:>8}{result['total']:>8}{result['ratio'][t]:>8.2f}" for t in IOU_TYPES]
    lines += ["", f"{'class':<22}{'Total':>7}{'Found@A':>9}{'Found@B':>9}{'Ratio@A':>9}{'Ratio@B':>9}", "-" * 65]
    lines += [f"{c:<22}{e['total']:>7}{e['found']['A']:>9}{e['found']['B']:>9}{e['ratio']['A']:>9.2f}"
              f"{e['ratio']['B']:>9.2f}" for c, e in result["per_class"].items()]
    return "\n".join(lines)
