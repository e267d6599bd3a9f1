"""Draw grounding results: bird's-eye view of the LiDAR cloud beside the CAM_FRONT image.

    python -m training.visualize --dataroot DATAROOT --annotations val_annotations.json \\
        [--predictions val_predictions.json] --out pictures/ [--limit 20]

One PNG per command, named ``<command_token>.png``: left, the top-down point cloud (ego at the
origin, +y forward up the picture, 10 m grid, points coloured by height or intensity) with the GT
box in yellow and the prediction in red; right, the CAM_FRONT image with both boxes projected as 3D
wireframes; below, the command and the BEV IoU. :func:`render_sample` is the same drawing for one
in-memory sample (the training CLI's gallery uses it).
"""
from __future__ import annotations

import argparse
import json
import logging
import math
from dataclasses import replace
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
from PIL import Image, ImageDraw, ImageFont
from tqdm import tqdm

from models.boxes import bev_corners, bev_iou_paired, corners
from models.inputs import GroundingSample
from training.data.nuscenes import Talk2CarDataset, load_nuscenes, read_image
from training.data.talk2car import load_commands

log = logging.getLogger("training.visualize")

PANEL_SIZE = 720            # BEV panel is PANEL_SIZE square; the camera panel is scaled to this height
CAPTION_HEIGHT = 110
GT_COLOR = (255, 255, 0)
PRED_COLOR = (255, 0, 0)
BACKGROUND = (18, 18, 24)
GRID_COLOR = (55, 55, 65)
LABEL_COLOR = (120, 120, 135)
TEXT_COLOR = (235, 235, 235)
EGO_COLOR = (150, 150, 150)
GRID_STEP = 10.0            # metres
DEFAULT_VIEW = (-30.0, 30.0, -5.0, 55.0)  # x_min, x_max, y_min, y_max (m): ahead of the car, where Talk2Car objects are
VIEW_MARGIN = 6.0
HEIGHT_RANGE = (-2.5, 1.5)  # LiDAR z (the sensor is ~1.8 m above the road)
# Blue -> cyan -> near white: never yellow or red, so the boxes always stand out.
_PALETTE = np.array([[35, 55, 170], [0, 150, 230], [90, 225, 235], [225, 240, 255]], dtype=np.float64)
# Box wireframe: bottom face, top face, verticals, and an X on the front face (corners 0, 3, 4, 7).
_EDGES = ((0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4),
          (0, 4), (1, 5), (2, 6), (3, 7), (0, 7), (3, 4))
_NEAR_PLANE = 0.1


def _font(size: int) -> ImageFont.ImageFont:
    return ImageFont.load_default(size=size)


def _colormap(values: np.ndarray, low: float, high: float) -> np.ndarray:
    t = np.clip((values - low) / max(high - low, 1e-9), 0.0, 1.0) * (len(_PALETTE) - 1)
    anchors = np.arange(len(_PALETTE))
    return np.stack([np.interp(t, anchors, _PALETTE[:, c]) for c in range(3)], axis=-1).astype(np.uint8)


def _view(boxes: Sequence[np.ndarray]) -> tuple[float, float, float, float]:
    """The default front view, grown (square) to include every box drawn."""
    x0, x1, y0, y1 = DEFAULT_VIEW
    for box in boxes:
        xy = bev_corners(np.asarray(box, dtype=np.float64))
        x0, x1 = min(x0, xy[:, 0].min() - VIEW_MARGIN), max(x1, xy[:, 0].max() + VIEW_MARGIN)
        y0, y1 = min(y0, xy[:, 1].min() - VIEW_MARGIN), max(y1, xy[:, 1].max() + VIEW_MARGIN)
    side = max(x1 - x0, y1 - y0)
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    return cx - side / 2, cx + side / 2, cy - side / 2, cy + side / 2


def _bev_panel(points: np.ndarray, boxes: Sequence[tuple[np.ndarray, tuple]], color_by: str,
               paths: Sequence[tuple[np.ndarray, tuple]] = (), view=None) -> Image.Image:
    """The top-down panel; ``paths`` are polylines ((N, 2) metres, colour) drawn under the boxes (e.g. an
    object's track), ``view`` (x0, x1, y0, y1) fixes the window (default: the front view grown to the boxes)."""
    x0, x1, y0, y1 = view if view is not None else _view([b for b, _ in boxes])
    scale = PANEL_SIZE / (x1 - x0)  # pixels per metre

    def to_px(xy: np.ndarray) -> np.ndarray:
        return np.stack([(xy[..., 0] - x0) * scale, (y1 - xy[..., 1]) * scale], axis=-1)

    canvas = np.empty((PANEL_SIZE, PANEL_SIZE, 3), np.uint8)
    canvas[:] = BACKGROUND
    if len(points):
        if color_by == "height":
            colors = _colormap(points[:, 2], *HEIGHT_RANGE)
            order = np.argsort(points[:, 2], kind="stable")  # higher points drawn last, on top
        else:
            colors = _colormap(points[:, 3], 0.0, 100.0)
            order = np.argsort(points[:, 3], kind="stable")
        px = np.floor(to_px(points[order, :2])).astype(np.int64)
        colors = colors[order]
        for dx, dy in ((0, 0), (1, 0), (0, 1), (1, 1)):  # 2x2 dots
            cols, rows = px[:, 0] + dx, px[:, 1] + dy
            keep = (cols >= 0) & (cols < PANEL_SIZE) & (rows >= 0) & (rows < PANEL_SIZE)
            canvas[rows[keep], cols[keep]] = colors[keep]
    image = Image.fromarray(canvas)
    draw = ImageDraw.Draw(image)
    small = _font(13)
    for value in np.arange(math.ceil(x0 / GRID_STEP) * GRID_STEP, x1, GRID_STEP):
        col = (value - x0) * scale
        draw.line([(col, 0), (col, PANEL_SIZE)], fill=GRID_COLOR, width=1)
        draw.text((col + 2, PANEL_SIZE - 16), f"{value:.0f}", fill=LABEL_COLOR, font=small)
    for value in np.arange(math.ceil(y0 / GRID_STEP) * GRID_STEP, y1, GRID_STEP):
        row = (y1 - value) * scale
        draw.line([(0, row), (PANEL_SIZE, row)], fill=GRID_COLOR, width=1)
        draw.text((2, row + 1), f"{value:.0f} m", fill=LABEL_COLOR, font=small)
    ego = to_px(bev_corners(np.array([0.0, 0.0, 0.0, 1.73, 4.08, 1.56, math.pi / 2])))  # a nuScenes ego car
    draw.polygon([tuple(p) for p in ego], outline=EGO_COLOR, width=2)
    for xy, color in paths:
        px = to_px(np.asarray(xy, dtype=np.float64).reshape(-1, 2))
        if len(px) > 1:
            draw.line([tuple(p) for p in px], fill=color, width=2)
        for p in px:
            draw.ellipse([p[0] - 3, p[1] - 3, p[0] + 3, p[1] + 3], outline=color, width=2)
    for box, color in boxes:
        box = np.asarray(box, dtype=np.float64)
        poly = to_px(bev_corners(box))
        draw.polygon([tuple(p) for p in poly], outline=color, width=3)
        front = (poly[0] + poly[3]) / 2  # front-left, front-right
        draw.line([tuple(to_px(box[:2])), tuple(front)], fill=color, width=3)
    return image


def _camera_panel(sample: GroundingSample, boxes: Sequence[tuple[np.ndarray, tuple]]) -> Image.Image:
    height, width = sample.image.shape[:2]
    panel_width = round(PANEL_SIZE * width / height)
    image = Image.fromarray(sample.image).resize((panel_width, PANEL_SIZE), Image.BILINEAR)
    draw = ImageDraw.Draw(image)
    # Boxes live in the (possibly augmented) sample frame: undo the augmentation before the camera.
    lidar2cam = sample.lidar2cam @ np.linalg.inv(sample.aug)
    intrinsic = np.diag([panel_width / width, PANEL_SIZE / height, 1.0]) @ sample.cam_intrinsic
    for box, color in boxes:
        cam = corners(np.asarray(box, dtype=np.float64)) @ lidar2cam[:3, :3].T + lidar2cam[:3, 3]  # (8, 3)
        for a, b in _EDGES:
            p, q = cam[a], cam[b]
            if p[2] < _NEAR_PLANE and q[2] < _NEAR_PLANE:
                continue
            if p[2] < _NEAR_PLANE or q[2] < _NEAR_PLANE:  # clip the edge at the near plane
                t = (_NEAR_PLANE - p[2]) / (q[2] - p[2])
                clipped = p + t * (q - p)
                p, q = (clipped, q) if p[2] < _NEAR_PLANE else (p, clipped)
            uv = np.stack([p, q]) @ intrinsic.T
            uv = uv[:, :2] / uv[:, 2:]
            draw.line([tuple(uv[0]), tuple(uv[1])], fill=color, width=3)
    return image


def _wrap(text: str, font, width: float) -> list[str]:
    lines, line = [], ""
    for word in text.split():
        candidate = f"{line} {word}".strip()
        if line and font.getlength(candidate) > width:
            lines.append(line)
            line = word
        else:
            line = candidate
    return lines + ([line] if line else [])


def render_sample(sample: GroundingSample, pred_box: Optional[np.ndarray], out_path: str | Path,
                  iou: Optional[float] = None, score: Optional[float] = None, color_by: str = "height") -> Path:
    """Write one PNG: BEV (+ CAM_FRONT when ``sample.image`` is set) with GT yellow and prediction red.

    ``iou`` defaults to the BEV IoU of the two boxes. Returns the path written.
    """
    if color_by not in ("height", "intensity"):
        raise ValueError(f"color_by must be 'height' or 'intensity', got {color_by!r}")
    boxes = []
    if sample.box is not None:
        boxes.append((np.asarray(sample.box, dtype=np.float64), GT_COLOR))
    if pred_box is not None:
        pred_box = np.asarray(pred_box, dtype=np.float64)
        if pred_box.shape != (7,):
            raise ValueError(f"pred_box must be (7,) [x, y, z, w, l, h, yaw], got {pred_box.shape}")
        boxes.append((pred_box, PRED_COLOR))
        if iou is None and sample.box is not None:
            iou = float(bev_iou_paired(boxes[0][0][None], pred_box[None])[0])
    panels = [_bev_panel(np.asarray(sample.points), boxes, color_by)]
    if sample.image is not None and sample.cam_intrinsic is not None and sample.lidar2cam is not None:
        panels.append(_camera_panel(sample, boxes))
    width = sum(p.width for p in panels)
    figure = Image.new("RGB", (width, PANEL_SIZE + CAPTION_HEIGHT), BACKGROUND)
    left = 0
    for panel in panels:
        figure.paste(panel, (left, 0))
        left += panel.width
    draw = ImageDraw.Draw(figure)
    font, small = _font(20), _font(15)
    facts = [sample.category or "", f"BEV IoU {iou:.3f}" if iou is not None else "",
             f"score {score:.3f}" if score is not None else "", sample.command_token]
    meta = "   ".join(f for f in facts if f)
    lines = _wrap(f"\u201c{sample.command}\u201d", font, width - 16)
    max_lines = (CAPTION_HEIGHT - 30) // 25
    if len(lines) > max_lines:
        lines = lines[:max_lines]
        lines[-1] = lines[-1].rstrip(".,; ") + " \u2026"
    for i, line in enumerate(lines):
        draw.text((8, PANEL_SIZE + 6 + 25 * i), line, fill=TEXT_COLOR, font=font)
    meta_y = PANEL_SIZE + CAPTION_HEIGHT - 22
    draw.text((8, meta_y), meta, fill=(170, 170, 180), font=small)
    legend = [("GT", GT_COLOR), ("prediction" if pred_box is not None else "no prediction", PRED_COLOR)]
    right = width - 8
    for label, color in reversed(legend):  # right-aligned, in the caption so the panels hold only boxes
        right -= small.getlength(label)
        draw.text((right, meta_y), label, fill=color, font=small)
        right -= 14
        draw.rectangle([right, meta_y + 4, right + 9, meta_y + 13], fill=color)
        right -= 16
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    figure.save(out_path)
    return out_path


def _read_box_records(path: Path, kind: str, need_score: bool = False) -> dict[str, dict]:
    if not path.is_file():
        raise FileNotFoundError(f"{kind} file not found: {path}")
    try:
        records = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{kind} file {path}: not valid JSON ({exc})") from None
    if not isinstance(records, list):
        raise ValueError(f"{kind} file {path}: expected a JSON list of records, got {type(records).__name__}")
    keys = ("command_token", "center", "size", "yaw") + (("score",) if need_score else ())
    out = {}
    for i, record in enumerate(records):
        missing = [k for k in keys if not isinstance(record, dict) or k not in record]
        if missing:
            raise ValueError(f"{kind} file {path}: record #{i} lacks {', '.join(missing)}")
        box = np.array([*record["center"], *record["size"], record["yaw"]], dtype=np.float64)
        if box.shape != (7,) or not np.isfinite(box).all():
            raise ValueError(f"{kind} file {path}: record #{i} ({record['command_token']}) has a malformed box")
        out[record["command_token"]] = dict(record, box=box)
    return out


def _find_commands(dataroot: Path, given: Optional[Sequence[Path]], tokens: set[str]):
    files = list(given) if given else sorted((dataroot / "talk2car").glob("*_commands.json"))
    if not files:
        raise FileNotFoundError(f"no Talk2Car command files: pass --commands or put them in {dataroot / 'talk2car'}")
    found = {}
    for path in files:
        for command in load_commands(path):
            if command.command_token in tokens:
                found.setdefault(command.command_token, command)
    missing = sorted(tokens - set(found))
    if missing:
        raise ValueError(f"{len(missing)} annotation command_token(s) are in none of {[str(f) for f in files]}, "
                         f"e.g. {missing[:3]}")
    return found


def main(argv=None) -> int:
    """Exit codes: training.cli (0 done, 2 bad input, 1 failure while running)."""
    from training.cli import run_main

    return run_main(_main, argv)


def _main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m training.visualize",
        description="Draw one PNG per annotated command: BEV LiDAR cloud with GT (yellow) and prediction (red) "
                    "boxes, the CAM_FRONT image with both boxes projected, the command and the BEV IoU.")
    parser.add_argument("--dataroot", required=True, type=Path, help="nuScenes dataroot")
    parser.add_argument("--version", default=None, help="table folder (default: the single v1.0-* folder)")
    parser.add_argument("--annotations", required=True, type=Path, help="ANN.json from python -m training.annotations")
    parser.add_argument("--predictions", type=Path, default=None,
                        help="predictions JSON: list of {command_token, center, size, yaw, score}")
    parser.add_argument("--commands", type=Path, nargs="+", default=None,
                        help="Talk2Car command file(s) holding the annotated tokens "
                             "(default: every DATAROOT/talk2car/*_commands.json)")
    parser.add_argument("--out", required=True, type=Path, help="output folder for <command_token>.png")
    parser.add_argument("--limit", type=int, default=None, help="draw only the first N annotated commands")
    parser.add_argument("--front-camera-filter", action="store_true",
                        help="draw only the points inside the CAM_FRONT frustum (what the model sees)")
    parser.add_argument("--color-by", choices=("height", "intensity"), default="height", help="point colouring")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.limit is not None and args.limit < 1:
        parser.error("--limit must be at least 1")

    annotations = _read_box_records(args.annotations, "annotations")
    predictions = _read_box_records(args.predictions, "predictions", need_score=True) if args.predictions else {}
    tokens = list(annotations)[: args.limit]
    commands = _find_commands(args.dataroot, args.commands, set(tokens))
    nusc = load_nuscenes(args.dataroot, args.version)
    dataset = Talk2CarDataset(args.dataroot, [commands[t] for t in tokens], nusc=nusc,
                              front_camera_filter=args.front_camera_filter)
    missing_pred, ious = 0, []
    for token in tqdm(tokens, desc="visualize", unit="cmd"):
        index = dataset.index_of(token)
        sample = replace(dataset[index], box=annotations[token]["box"])
        image_path = dataset.image_path(index)
        if image_path.is_file():
            sample = replace(sample, image=read_image(image_path, sample.cam_token))
        pred = predictions.get(token)
        missing_pred += pred is None and bool(predictions)
        path = render_sample(sample, None if pred is None else pred["box"], args.out / f"{token}.png",
                             score=None if pred is None else float(pred["score"]), color_by=args.color_by)
        if pred is not None:
            ious.append(float(bev_iou_paired(sample.box[None].astype(np.float64), pred["box"][None])[0]))
        log.debug("wrote %s", path)
    if missing_pred:
        log.warning("%d of %d drawn commands have no prediction in %s", missing_pred, len(tokens), args.predictions)
    summary = f", mean BEV IoU {np.mean(ious):.3f} over {len(ious)} predictions" if ious else ""
    log.info("wrote %d PNGs to %s%s", len(tokens), args.out, summary)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
