"""Detector proposals per command (the PROPS format of training.upper_bound), for MSSG Table 3.

    python -m training.proposals --checkpoint DET/model --dataroot D [--version V] --split val --out PROPS.json
    python -m training.annotations --dataroot D --commands D/talk2car/val_commands.json --out ANN.json
    python -m training.upper_bound --proposals PROPS.json --annotations ANN.json

The detector runs once per keyframe (commands on the same keyframe share its proposals) with the
checkpoint's own data settings (front-camera filter, sweeps), without augmentation, and writes its
top ``model.decode.num_proposals`` (K = 128) boxes after circle NMS with their heatmap scores.
A GBD checkpoint works too: its frozen detector is used.
"""
from __future__ import annotations

import argparse
import copy
import logging
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from models.checkpoint import load_config_of, load_model
from training.data.builder import build_dataset
from training.inference import box_record
from training.metrics import write_json
from models.inputs import collate

log = logging.getLogger("training.proposals")


def detector_of(model):
    """The detector inside a checkpoint's model (a detector, or a GBD's frozen one)."""
    detector = getattr(model, "detector", model)
    if not hasattr(detector, "detect"):
        raise ValueError(f"{type(model).__name__} is not a detector (model.type detector) nor holds one (gbd)")
    return detector


@torch.no_grad()
def proposals_for_dataset(detector, dataset, batch_size: int = 4, device: str = "cpu", progress: bool = True,
                          indices=None) -> list[dict]:
    """``[{"command_token", "boxes": [{"center", "size", "yaw", "score"}, ...]}]`` for every command."""
    detector.eval()
    indices = list(range(len(dataset))) if indices is None else list(indices)
    by_keyframe: dict[str, list[int]] = defaultdict(list)
    for i in indices:
        by_keyframe[dataset.keyframe(i).lidar_token].append(i)
    groups = list(by_keyframe.values())
    records: dict[int, dict] = {}
    for start in tqdm(range(0, len(groups), batch_size), desc="proposals", unit="batch", disable=not progress):
        chunk = groups[start:start + batch_size]
        samples = [dataset[g[0]] for g in chunk]
        det = detector.detect(collate(samples, device=device))
        boxes = det["boxes"].cpu().numpy().astype(np.float64)
        scores = det["scores"].cpu().numpy().astype(np.float64)
        valid = det["valid"].cpu().numpy()
        for group, b, s, v in zip(chunk, boxes, scores, valid):
            props = [{k: r[k] for k in ("center", "size", "yaw", "score")}
                     for r in (box_record("", box, score) for box, score in zip(b[v], s[v]))]
            for i in group:
                records[i] = {"command_token": dataset.commands[i].command_token, "boxes": props}
    return [records[i] for i in indices]


def add_detector_data_args(p: argparse.ArgumentParser) -> None:
    """The detector tools' shared flags (this CLI and training.detection_eval)."""
    p.add_argument("--dataroot", required=True, help="nuScenes-format dataroot")
    p.add_argument("--version", help="table folder (default: the single v1.0-* folder)")
    p.add_argument("--split", default="val", help="command split: DATAROOT/talk2car/<split>_commands.json")
    p.add_argument("--batch-size", type=int, default=4, help="keyframes per forward pass")
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:1")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def load_detector_and_dataset(args, commands: Path | None = None):
    """The checkpoint's detector (a GBD's frozen one) and every command of the split, with the checkpoint's
    own data settings, no augmentation and no training targets. A record missing from the checkpoint's config or
    the dataroot is bad input (exit 2), named with both paths."""
    from training.cli import BadInput

    try:
        config = copy.deepcopy(load_config_of(args.checkpoint))
        config.setdefault("data", {}).update(all_boxes=False, unique_keyframes=False)
        detector = detector_of(load_model(args.checkpoint, device=args.device))
        dataset = build_dataset(config, args.split, commands=commands, augment=False, dataroot=args.dataroot,
                                version=args.version)
    except KeyError as e:
        raise BadInput(f"{args.checkpoint} on {args.dataroot}: missing {e}") from e
    return detector, dataset


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m training.proposals", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True, type=Path, help="detector (or GBD) checkpoint directory")
    p.add_argument("--out", required=True, type=Path, help="PROPS.json to write")
    p.add_argument("--commands", type=Path, help="a command file instead of the split's")
    add_detector_data_args(p)
    return p


def main(argv=None) -> int:
    """Exit codes: training.cli (0 done, 2 bad input, 1 failure while running)."""
    from training.cli import run_main

    return run_main(_main, argv)


def _main(argv=None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    args = build_parser().parse_args(argv)
    detector, dataset = load_detector_and_dataset(args, commands=args.commands)
    records = proposals_for_dataset(detector, dataset, args.batch_size, args.device, progress=not args.quiet)
    write_json(records, args.out)
    per = [len(r["boxes"]) for r in records]
    log.info("wrote %s: %d commands, %s proposals each", args.out, len(records),
             f"{min(per)}-{max(per)}" if per else "no")
    return 0


if __name__ == "__main__":
    sys.exit(main())
