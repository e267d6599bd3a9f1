"""The BEV + camera pictures: render_sample on the real sweep, and the visualize CLI on the simulator."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from models.boxes import bev_iou_paired, from_openpcdet
from models.inputs import GroundingSample
from training.data.nuscenes import read_image, read_lidar_points
from training.visualize import CAPTION_HEIGHT, DEFAULT_VIEW, GT_COLOR, PANEL_SIZE, PRED_COLOR, render_sample

REPO = Path(__file__).resolve().parents[1]


def _mask(pixels: np.ndarray, color) -> np.ndarray:
    return (pixels == np.array(color, dtype=np.uint8)).all(axis=-1)


def _expected_size(image_hw=None):
    width = PANEL_SIZE + (round(PANEL_SIZE * image_hw[1] / image_hw[0]) if image_hw else 0)
    return width, PANEL_SIZE + CAPTION_HEIGHT


@pytest.fixture(scope="module")
def real_sample(nuscenes_samples_dir):
    info = json.loads(next(nuscenes_samples_dir.glob("*_info.json")).read_text())["data_list"][0]
    cam = info["images"]["CAM_FRONT"]
    boxes = from_openpcdet(np.array([i["bbox_3d"] for i in info["instances"]], dtype=np.float64))
    # A car ahead, inside the default view.
    gt = next(b for b, i in zip(boxes, info["instances"]) if i["bbox_label_3d"] == 0 and 10 < b[1] < 50)
    return GroundingSample(
        "realtoken", "follow the car in front", read_lidar_points(nuscenes_samples_dir / info["lidar_points"]["lidar_path"], "x"),
        box=gt, category="car", image=read_image(nuscenes_samples_dir / cam["img_path"], "y"),
        cam_intrinsic=np.array(cam["cam2img"]), lidar2cam=np.array(cam["lidar2cam"]))


def test_render_sample_draws_boxes_where_they_are(real_sample, tmp_path):
    pred = real_sample.box.astype(np.float64) + np.array([1.5, 1.0, 0.0, 0.0, 0.0, 0.0, 0.3])
    path = render_sample(real_sample, pred, tmp_path / "a.png", score=0.5)
    pixels = np.asarray(Image.open(path).convert("RGB"))
    assert (pixels.shape[1], pixels.shape[0]) == _expected_size(real_sample.image.shape[:2])
    bev, camera = pixels[:PANEL_SIZE, :PANEL_SIZE], pixels[:PANEL_SIZE, PANEL_SIZE:]
    # The GT box outline is drawn around the box centre's BEV pixel (no view growth for this box).
    x0, x1, y0, y1 = DEFAULT_VIEW
    col = (real_sample.box[0] - x0) / (x1 - x0) * PANEL_SIZE
    row = (y1 - real_sample.box[1]) / (y1 - y0) * PANEL_SIZE
    rows, cols = np.nonzero(_mask(bev, GT_COLOR))
    assert len(rows) > 20
    assert abs(rows.mean() - row) < 10 and abs(cols.mean() - col) < 10
    assert _mask(bev, PRED_COLOR).sum() > 20
    # In the camera panel the wireframes sit where the box centre projects.
    centre = real_sample.lidar2cam @ np.append(real_sample.box[:3].astype(np.float64), 1.0)
    uv = (real_sample.cam_intrinsic @ centre[:3])[:2] / centre[2] * (PANEL_SIZE / real_sample.image.shape[0])
    rows, cols = np.nonzero(_mask(camera, GT_COLOR))
    assert len(rows) > 20 and abs(cols.mean() - uv[0]) < 25 and abs(rows.mean() - uv[1]) < 25
    assert _mask(camera, PRED_COLOR).sum() > 20


def test_render_without_image_or_prediction(real_sample, tmp_path):
    sample = GroundingSample("t", "a long command " * 40, real_sample.points, box=real_sample.box)
    pixels = np.asarray(Image.open(render_sample(sample, None, tmp_path / "b.png")).convert("RGB"))
    assert (pixels.shape[1], pixels.shape[0]) == _expected_size()
    assert _mask(pixels, GT_COLOR).sum() > 20 and _mask(pixels[:PANEL_SIZE], PRED_COLOR).sum() == 0
    with pytest.raises(ValueError, match="pred_box must be"):
        render_sample(sample, np.zeros(6), tmp_path / "c.png")


def test_visualize_cli(sim_dataroot, tmp_path):
    val = sim_dataroot / "talk2car" / "val_commands.json"
    ann = tmp_path / "ann.json"
    subprocess.run([sys.executable, "-m", "training.annotations", "--dataroot", str(sim_dataroot), "--commands",
                    str(val), "--out", str(ann)], cwd=REPO, check=True, capture_output=True, timeout=300)
    annotations = json.loads(ann.read_text())
    rng = np.random.default_rng(0)
    predictions = []
    for record in annotations[:3]:
        box = np.array([*record["center"], *record["size"], record["yaw"]]) + rng.normal(0, 0.4, 7) * [1, 1, 0, 0, 0, 0, 1]
        predictions.append({"command_token": record["command_token"], "center": box[:3].tolist(),
                            "size": box[3:6].tolist(), "yaw": float(box[6]), "score": 0.9})
    pred = tmp_path / "pred.json"
    pred.write_text(json.dumps(predictions))
    out = tmp_path / "pictures"
    result = subprocess.run([sys.executable, "-m", "training.visualize", "--dataroot", str(sim_dataroot),
                             "--annotations", str(ann), "--predictions", str(pred), "--out", str(out), "--limit", "3"],
                            cwd=REPO, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    pngs = sorted(out.glob("*.png"))
    assert [p.stem for p in pngs] == sorted(r["command_token"] for r in annotations[:3])
    image_hw = np.asarray(Image.open(next((sim_dataroot / "samples" / "CAM_FRONT").glob("*.jpg")))).shape[:2]
    ious = [float(bev_iou_paired(np.array([[*a["center"], *a["size"], a["yaw"]]]),
                                 np.array([[*p["center"], *p["size"], p["yaw"]]]))[0])
            for a, p in zip(annotations, predictions)]
    assert "mean BEV IoU" in result.stderr and f"{np.mean(ious):.3f}" in result.stderr
    for png in pngs:
        pixels = np.asarray(Image.open(png).convert("RGB"))
        assert (pixels.shape[1], pixels.shape[0]) == _expected_size(image_hw)
        bev = pixels[:PANEL_SIZE, :PANEL_SIZE]
        # Small objects (a pedestrian is ~7 px wide) partly hidden under the prediction: a few pixels.
        assert _mask(bev, GT_COLOR).sum() >= 5 and _mask(bev, PRED_COLOR).sum() >= 5
        camera = pixels[:PANEL_SIZE, PANEL_SIZE:]  # the referred objects are in CAM_FRONT view
        assert _mask(camera, GT_COLOR).sum() >= 5 and _mask(camera, PRED_COLOR).sum() >= 5


def test_visualize_cli_errors(sim_dataroot, tmp_path):
    bad = tmp_path / "ann.json"
    bad.write_text(json.dumps([{"command_token": "x", "center": [0, 0, 0]}]))
    result = subprocess.run([sys.executable, "-m", "training.visualize", "--dataroot", str(sim_dataroot),
                             "--annotations", str(bad), "--out", str(tmp_path / "o")],
                            cwd=REPO, capture_output=True, text=True, timeout=120)
    assert result.returncode != 0 and "record #0 lacks size, yaw" in result.stderr
