"""Draw one standing command through its frames: a strip of bird's-eye views, one per evaluated keyframe.

    python -m training.visualize_temporal --dataroot D --annotations FRAMES.json --predictions P_on.json
        [--baseline P_off.json] (--command TOKEN ... | --pick success|switch) --out DIR_OR.png

FRAMES.json is the per-frame GT (``training.annotations --frames-out`` or ``training.evaluate_temporal
--frames-out``), P.json the predictions of ``training.evaluate_temporal --predictions-out`` (keyed by command and
sample token). Each panel is one keyframe in its own LiDAR frame (ego at the origin, +y forward): the points, the
GT box in yellow, the prediction in red, and the object's path: the GT centres of every frame (yellow) and the
predicted centres up to this frame (red), moved into this frame by the ego poses. Under each panel: the offset,
the time since the command, the BEV IoU and whether the prediction is on the referred object. ``--baseline``
adds a second row (e.g. tracking off above tracking on). ``--pick success`` draws a command tracked correctly in
every frame (with ``--baseline``: one the baseline lost), ``--pick switch`` one whose box switches to another
object (in ``--predictions``; a track that was right at the command's keyframe first), the command with the
most frames first.
"""
from __future__ import annotations

import argparse
import logging
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from models.tracking import rigid_inverse
from training.metrics import load_json
from training.visualize import BACKGROUND, GT_COLOR, PRED_COLOR, TEXT_COLOR, _bev_panel, _font, _wrap

log = logging.getLogger("training.visualize_temporal")

PANEL = 340
LABEL_HEIGHT = 46
ROW_TITLE = 26
OK_COLOR, BAD_COLOR, OTHER_COLOR = (120, 220, 120), (255, 110, 110), (255, 160, 60)


def _switches(row) -> int:
    matched = [f["matched_instance"] for f in row["frames"]]
    return sum(a is not None and b is not None and a != b for a, b in zip(matched, matched[1:]))


def pick(kind: str, result: dict, baseline: dict | None = None, min_frames: int = 4) -> str:
    """The command token to draw: ``success`` or ``switch`` (module docstring)."""
    base = {r["command_token"]: r for r in baseline["per_command"]} if baseline else {}
    candidates = []
    for row in result["per_command"]:
        n = len(row["frames"])
        if n < min_frames:
            continue
        other = base.get(row["command_token"])
        if kind == "success":
            if not row["tracked"]:
                continue
            rank = (other is not None and _switches(other) > 0, other is not None and not other["tracked"], n)
        else:
            if _switches(row) == 0:
                continue
            # a lost track first: right at the command's keyframe, then on another object
            rank = (row["frames"][0]["correct"]["bev"]["A"], other is not None and other["tracked"], n)
        candidates.append((rank, row["command_token"]))
    if not candidates:
        raise ValueError(f"no command with >= {min_frames} frames fits --pick {kind}")
    best = max(rank for rank, _ in candidates)
    return next(token for rank, token in candidates if rank == best)


def _window(xy: np.ndarray, ego, min_side: float = 36.0, margin: float = 8.0):
    """A square view around the object's path (and the prediction), at least ``min_side`` m wide."""
    x0, y0 = xy.min(axis=0) - margin
    x1, y1 = xy.max(axis=0) + margin
    side = max(min_side, x1 - x0, y1 - y0)
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    return cx - side / 2, cx + side / 2, cy - side / 2, cy + side / 2


def _frame_points(dataset, sample_token):
    return np.asarray(dataset.points_of(dataset.keyframe_of_sample(sample_token)))


def _row(dataset, poses, command, predictions, rows_by_token, title, color_by="height"):
    """One strip: a panel per frame; returns a PIL image."""
    from models.boxes import bev_iou_paired
    from training.metrics import box_from_record

    frames = command["frames"]
    gt = [box_from_record(f, "frame") for f in frames]
    pred = [predictions.get((command["command_token"], f["sample_token"])) for f in frames]
    pred = [None if p is None else box_from_record(p, "prediction") for p in pred]
    per_frame = rows_by_token[command["command_token"]]["frames"]
    world_gt = [poses[f["sample_token"]] @ np.array([*b[:3], 1.0]) for f, b in zip(frames, gt)]
    world_pred = [None if b is None else poses[f["sample_token"]] @ np.array([*b[:3], 1.0])
                  for f, b in zip(frames, pred)]
    t0 = frames[0].get("timestamp")
    panels = []
    font = _font(15)
    for k, f in enumerate(frames):
        to_frame = rigid_inverse(poses[f["sample_token"]])
        gt_path = np.array([(to_frame @ p)[:2] for p in world_gt])
        pred_path = np.array([(to_frame @ p)[:2] for p in world_pred[:k + 1] if p is not None]).reshape(-1, 2)
        boxes = [(gt[k], GT_COLOR)] + ([(pred[k], PRED_COLOR)] if pred[k] is not None else [])
        panel = _bev_panel(_frame_points(dataset, f["sample_token"]), boxes, color_by,
                           paths=[(gt_path, GT_COLOR), (pred_path, PRED_COLOR)],
                           view=_window(np.concatenate([gt_path, pred_path[-1:]]), [0.0, 0.0]))
        panel = panel.resize((PANEL, PANEL), Image.BILINEAR)
        labelled = Image.new("RGB", (PANEL, PANEL + LABEL_HEIGHT), BACKGROUND)
        labelled.paste(panel, (0, 0))
        draw = ImageDraw.Draw(labelled)
        when = f"  t+{(f['timestamp'] - t0) * 1e-6:.1f} s" if t0 is not None and "timestamp" in f else ""
        draw.text((6, PANEL + 3), f"offset {f['offset']}{when}", fill=TEXT_COLOR, font=font)
        info = per_frame[k]
        if pred[k] is None:
            text, color = "no prediction", BAD_COLOR
        else:
            iou = float(bev_iou_paired(gt[k][None], pred[k][None])[0])
            correct = info["correct"]["bev"]["A"]
            on_object = info["matched_instance"] == command.get("instance_token") and \
                info["matched_instance"] is not None
            what = "correct" if correct else ("on the object" if on_object else
                                              ("other object" if info["matched_instance"] else "nothing"))
            text, color = f"IoU {iou:.2f}  {what}", OK_COLOR if correct else (
                OTHER_COLOR if info["matched_instance"] and not on_object else BAD_COLOR)
        draw.text((6, PANEL + 23), text, fill=color, font=font)
        panels.append(labelled)
    strip = Image.new("RGB", (PANEL * len(panels), PANEL + LABEL_HEIGHT + ROW_TITLE), BACKGROUND)
    ImageDraw.Draw(strip).text((6, 4), title, fill=TEXT_COLOR, font=_font(17))
    for k, panel in enumerate(panels):
        strip.paste(panel, (PANEL * k, ROW_TITLE))
    return strip


def render_command(dataset, gt_command, rows: list[tuple[str, dict, dict]], out_path, color_by="height") -> Path:
    """``rows`` = [(title, predictions {(command, sample): record}, result of evaluate_temporal_predictions)]."""
    from training.data.temporal import lidar_pose

    nusc = dataset.nusc
    poses = {}
    for f in gt_command["frames"]:
        sample = nusc.get("sample", f["sample_token"])
        poses[f["sample_token"]] = lidar_pose(nusc, nusc.get("sample_data", sample["data"]["LIDAR_TOP"]))
    strips = []
    for title, predictions, result in rows:
        by_token = {r["command_token"]: r for r in result["per_command"]}
        row = by_token[gt_command["command_token"]]
        switches = _switches(row)
        summary = "tracked in every frame" if row["tracked"] else \
            (f"{switches} switch{'es' if switches != 1 else ''} to another object" if switches else "lost")
        strips.append(_row(dataset, poses, gt_command, predictions, by_token, f"{title}: {summary}", color_by))
    width = max(s.width for s in strips)
    font = _font(19)
    lines = _wrap(f"\u201c{gt_command['command']}\u201d", font, width - 16)[:2]
    caption = 34 + 24 * len(lines)
    figure = Image.new("RGB", (width, sum(s.height for s in strips) + caption), BACKGROUND)
    top = 0
    for strip in strips:
        figure.paste(strip, (0, top))
        top += strip.height
    draw = ImageDraw.Draw(figure)
    for i, line in enumerate(lines):
        draw.text((8, top + 6 + 24 * i), line, fill=TEXT_COLOR, font=font)
    small = _font(14)
    draw.text((8, top + caption - 22), f"{gt_command['category']}   {gt_command['command_token']}   "
              "GT yellow, prediction red; paths: the object's GT centres and the predicted ones (ego poses)",
              fill=(170, 170, 180), font=small)
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    figure.save(out_path)
    return out_path


def main(argv=None) -> int:
    """Exit codes: training.cli (0 done, 2 bad input, 1 failure while running)."""
    from training.cli import run_main

    return run_main(_main, argv)


def _main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m training.visualize_temporal", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataroot", required=True, type=Path, help="nuScenes dataroot")
    parser.add_argument("--version", default=None, help="table folder (default: the single v1.0-* folder)")
    parser.add_argument("--annotations", required=True, type=Path, help="per-frame GT (FRAMES.json)")
    parser.add_argument("--predictions", required=True, type=Path, help="training.evaluate_temporal predictions")
    parser.add_argument("--label", default="track on", help="title of the --predictions row (default 'track on')")
    parser.add_argument("--baseline", type=Path, help="a second predictions file, drawn above (e.g. tracking off)")
    parser.add_argument("--baseline-label", default="track off", help="title of the --baseline row")
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument("--command", nargs="+", help="command token(s) to draw")
    which.add_argument("--pick", choices=("success", "switch"), help="choose a command (module docstring)")
    parser.add_argument("--min-frames", type=int, default=4, help="with --pick: at least this many frames")
    parser.add_argument("--front-camera-filter", action="store_true", help="draw only the points the model sees")
    parser.add_argument("--out", required=True, type=Path, help="output PNG (one command) or folder")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from training.data.nuscenes import Talk2CarDataset, load_nuscenes
    from training.temporal_metrics import evaluate_temporal_predictions, validate_ground_truth
    from training.visualize import _find_commands

    gt = validate_ground_truth(load_json(args.annotations, "per-frame GT"), str(args.annotations))
    rows = []
    for path, label in ((args.baseline, args.baseline_label), (args.predictions, args.label)):
        if path is None:
            continue
        records = load_json(path, "predictions")
        if not isinstance(records, list):
            raise ValueError(f"predictions file {path} must hold a JSON list")
        result = evaluate_temporal_predictions(records, gt, prediction_source=str(path),
                                               annotation_source=str(args.annotations))
        rows.append((label, {(r["command_token"], r["sample_token"]): r for r in records}, result))
    tokens = args.command or [pick(args.pick, rows[-1][2], rows[0][2] if args.baseline else None, args.min_frames)]
    by_token = {c["command_token"]: c for c in gt["commands"]}
    unknown = [t for t in tokens if t not in by_token]
    if unknown:
        raise ValueError(f"command token(s) {unknown} are not in {args.annotations}")
    commands = _find_commands(args.dataroot, None, set(tokens))
    dataset = Talk2CarDataset(args.dataroot, [commands[t] for t in tokens], nusc=load_nuscenes(args.dataroot,
                                                                                               args.version),
                              front_camera_filter=args.front_camera_filter)
    for token in tokens:
        out = args.out if args.out.suffix == ".png" and len(tokens) == 1 else args.out / f"{token}.png"
        render_command(dataset, by_token[token], rows, out)
        log.info("wrote %s (%d frames)", out, len(by_token[token]["frames"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
