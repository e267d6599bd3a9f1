"""nuScenes detection metrics (mAP, NDS) of a detector checkpoint, with the devkit's own machinery.

    python -m training.detection_eval --checkpoint DET/model --dataroot D [--version V] [--split val] [--json OUT]

Why not ``nuscenes.eval.detection.evaluate.DetectionEval``: it loads the GT with ``load_gt(nusc,
eval_split)``, whose split check asserts a ``*trainval`` / ``*mini`` / ``*test`` version, and the
embedded dataroot is ``v1.0-sim`` (and a Talk2Car split covers only its commands' keyframes). So the
GT comes from ``load_gt_of_sample_tokens`` on the split's keyframes, and everything after that is the
devkit's: ``add_center_dist``, ``filter_eval_boxes`` (class ranges, boxes without points),
``accumulate`` (centre-distance matching at 0.5/1/2/4 m), ``calc_ap``, ``calc_tp`` and
``DetectionMetrics`` (mAP, TP errors, NDS) of ``config_factory('detection_cvpr_2019')``.

The detector sees what it was trained on: with the front-camera filter, only objects whose centre
projects into CAM_FRONT (and, always, inside the point-cloud range) count as GT. Predictions carry no
velocity (the head has none: mAVE is large and NDS pays for it, as the paper's Table 4 detector
would without sweeps) and the devkit's default attribute per class.
"""
from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import numpy as np
import torch
from nuscenes.eval.common.config import config_factory
from nuscenes.eval.common.data_classes import EvalBoxes
from nuscenes.eval.common.loaders import add_center_dist, filter_eval_boxes, load_gt_of_sample_tokens
from nuscenes.eval.detection.algo import accumulate, calc_ap, calc_tp
from nuscenes.eval.detection.constants import TP_METRICS
from nuscenes.eval.detection.data_classes import DetectionBox, DetectionMetricDataList, DetectionMetrics
from pyquaternion import Quaternion
from tqdm import tqdm

from models.boxes import to_nuscenes_box
from models.classes import SUPER_CLASSES
from models.inputs import collate, front_camera_mask
from training.data.nuscenes import _global_from_sensor
from training.metrics import write_json
from training.proposals import add_detector_data_args, load_detector_and_dataset

log = logging.getLogger("training.detection_eval")

# the attribute a detector without velocity reports (mmdetection3d's nuScenes defaults)
DEFAULT_ATTRIBUTE = {"car": "vehicle.parked", "truck": "vehicle.parked", "construction_vehicle": "vehicle.parked",
                     "bus": "vehicle.moving", "trailer": "vehicle.parked", "barrier": "", "motorcycle": "cycle.without_rider",
                     "bicycle": "cycle.without_rider", "pedestrian": "pedestrian.moving", "traffic_cone": ""}


def _keyframe_groups(dataset) -> list[int]:
    """One command index per keyframe of the dataset (the detector runs once per keyframe)."""
    first: dict[str, int] = {}
    for i in range(len(dataset)):
        first.setdefault(dataset.keyframe(i).sample_token, i)
    return list(first.values())


@torch.no_grad()
def predict_boxes(detector, dataset, indices, batch_size=4, device="cpu", progress=True) -> EvalBoxes:
    """Detections (global frame, DetectionBox) of the keyframes at ``indices``."""
    nusc = dataset.nusc
    detector.eval()
    out = EvalBoxes()
    for start in tqdm(range(0, len(indices), batch_size), desc="detect", unit="batch", disable=not progress):
        chunk = indices[start:start + batch_size]
        samples = [dataset[i] for i in chunk]
        det = detector.detect(collate(samples, device=device))
        for i, sample, boxes, scores, labels, valid in zip(chunk, samples, det["boxes"].cpu().numpy(),
                                                           det["scores"].cpu().numpy(), det["labels"].cpu().numpy(),
                                                           det["valid"].cpu().numpy()):
            to_global = _global_from_sensor(nusc, nusc.get("sample_data", sample.lidar_token))
            records = []
            for box, score, label in zip(boxes[valid], scores[valid], labels[valid]):
                name = SUPER_CLASSES[int(label)]
                nb = to_nuscenes_box(box.astype(np.float64))
                nb.rotate(Quaternion(matrix=to_global[:3, :3], atol=1e-6))
                nb.translate(to_global[:3, 3])
                records.append(DetectionBox(sample_token=sample.sample_token, translation=nb.center.tolist(),
                                            size=nb.wlh.tolist(), rotation=nb.orientation.elements.tolist(),
                                            velocity=(0.0, 0.0), detection_name=name, detection_score=float(score),
                                            attribute_name=DEFAULT_ATTRIBUTE[name]))
            out.add_boxes(sample.sample_token, records)
    return out


def _restrict_to_view(nusc, boxes: EvalBoxes, dataset, index_of_sample: dict, point_cloud_range,
                      front_camera: bool) -> EvalBoxes:
    """Keep the boxes whose centre the detector can see: inside the range (and CAM_FRONT)."""
    kept = EvalBoxes()
    lo, hi = np.asarray(point_cloud_range[:3]), np.asarray(point_cloud_range[3:])
    for token in boxes.sample_tokens:
        key = dataset.keyframe(index_of_sample[token])
        from_global = np.linalg.inv(_global_from_sensor(nusc, nusc.get("sample_data", key.lidar_token)))
        items = boxes[token]
        if not items:
            kept.add_boxes(token, [])
            continue
        centres = np.array([b.translation for b in items]) @ from_global[:3, :3].T + from_global[:3, 3]
        keep = ((centres[:, :2] >= lo[:2]) & (centres[:, :2] < hi[:2])).all(axis=1)
        if front_camera:
            keep &= front_camera_mask(centres, key.lidar2cam, key.cam_intrinsic, key.image_size)
        kept.add_boxes(token, [b for b, k in zip(items, keep) if k])
    return kept


def evaluate_detector(detector, dataset, point_cloud_range, front_camera: bool, batch_size=4, device="cpu",
                      progress=True) -> dict:
    """mAP, NDS, TP errors and per-class APs on the dataset's keyframes (the devkit's detection metrics)."""
    nusc = dataset.nusc
    cfg = config_factory("detection_cvpr_2019")
    indices = _keyframe_groups(dataset)
    index_of_sample = {dataset.keyframe(i).sample_token: i for i in indices}
    tokens = list(index_of_sample)
    pred = predict_boxes(detector, dataset, indices, batch_size, device, progress)
    gt = load_gt_of_sample_tokens(nusc, tokens, DetectionBox)
    pred, gt = add_center_dist(nusc, pred), add_center_dist(nusc, gt)
    pred = _restrict_to_view(nusc, filter_eval_boxes(nusc, pred, cfg.class_range), dataset, index_of_sample,
                             point_cloud_range, front_camera)
    gt = _restrict_to_view(nusc, filter_eval_boxes(nusc, gt, cfg.class_range), dataset, index_of_sample,
                           point_cloud_range, front_camera)
    metric_data = DetectionMetricDataList()
    for name in cfg.class_names:
        for dist_th in cfg.dist_ths:
            metric_data.set(name, dist_th, accumulate(gt, pred, name, cfg.dist_fcn_callable, dist_th))
    metrics = DetectionMetrics(cfg)
    for name in cfg.class_names:
        for dist_th in cfg.dist_ths:
            metrics.add_label_ap(name, dist_th, calc_ap(metric_data[(name, dist_th)], cfg.min_recall,
                                                        cfg.min_precision))
        for metric in TP_METRICS:  # the devkit's exclusions (DetectionEval.evaluate)
            if (name == "traffic_cone" and metric in ("attr_err", "vel_err", "orient_err")) or (
                    name == "barrier" and metric in ("attr_err", "vel_err")):
                tp = np.nan
            else:
                tp = calc_tp(metric_data[(name, cfg.dist_th_tp)], cfg.min_recall, metric)
            metrics.add_label_tp(name, metric, tp)
    summary = metrics.serialize()
    summary["num_samples"] = len(tokens)
    summary["num_gt"] = sum(len(gt[t]) for t in gt.sample_tokens)
    summary["num_predictions"] = sum(len(pred[t]) for t in pred.sample_tokens)
    return summary


def format_summary(s: dict) -> str:
    lines = [f"mAP {s['mean_ap']:.4f}  NDS {s['nd_score']:.4f}  ({s['num_samples']} keyframes, {s['num_gt']} GT, "
             f"{s['num_predictions']} predictions)",
             "  ".join(f"{k} {v:.3f}" for k, v in s["tp_errors"].items()), "",
             f"{'class':<22}{'AP':>8}"]
    lines += [f"{c:<22}{ap:>8.3f}" for c, ap in s["mean_dist_aps"].items()]
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m training.detection_eval", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True, type=Path, help="detector checkpoint directory (RUN/model)")
    p.add_argument("--json", type=Path, help="also write the metrics here")
    add_detector_data_args(p)
    return p


def main(argv=None) -> int:
    """Exit codes: training.cli (0 done, 2 bad input, 1 failure while running)."""
    from training.cli import run_main

    return run_main(_main, argv)


def _main(argv=None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    args = build_parser().parse_args(argv)
    detector, dataset = load_detector_and_dataset(args)
    summary = evaluate_detector(detector, dataset, detector.point_encoder.voxelizer.point_cloud_range,
                                dataset.front_camera_filter, args.batch_size, args.device, not args.quiet)
    print(format_summary(summary))
    if args.json:
        write_json(summary, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
