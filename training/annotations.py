"""Write the LiDAR-frame ground truth of a Talk2Car command file (the evaluator's ANN.json).

    python -m training.annotations --dataroot DATAROOT [--version v1.0-trainval] \\
        --commands DATAROOT/talk2car/val_commands.json --out val_annotations.json

Each record is ``{"command_token", "command", "category" (super class), "center": [x, y, z],
"size": [w, l, h], "yaw", "tags": [...]}`` in the LIDAR_TOP frame of the command's sample, the box
taken from CAM_FRONT by the paper's chain. Commands whose object maps to no detection class are
dropped (and the count is logged). Only the tables are read, never a point cloud.

``--frames-out FRAMES.json [--frames K]`` also writes the per-frame GT of the temporal benchmark
(``training.evaluate_temporal``): each command's object in its keyframe (the record above) and in the next K
keyframes of its scene where it is annotated and its centre projects into CAM_FRONT, each in that keyframe's
LiDAR frame, plus every annotated object of those keyframes (format: ``training/data/temporal.py``).
"""
from __future__ import annotations

import argparse
import logging
from pathlib import Path

from training.data.annotations import build_annotations, write_json_atomic
from training.data.nuscenes import Talk2CarDataset, load_nuscenes

log = logging.getLogger("training.annotations")


def main(argv=None) -> int:
    """Exit codes: training.cli (0 done, 2 bad input, 1 failure while running)."""
    from training.cli import run_main

    return run_main(_main, argv)


def _main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m training.annotations",
        description="Convert a Talk2Car command file's CAM_FRONT boxes into LiDAR-frame ground truth (ANN.json) "
                    "on a nuScenes dataroot, dropping commands whose object maps to no detection class.")
    parser.add_argument("--dataroot", required=True, type=Path, help="nuScenes dataroot (holds v1.0-*/ and samples/)")
    parser.add_argument("--version", default=None,
                        help="table folder, e.g. v1.0-trainval (default: the dataroot's single v1.0-* folder)")
    parser.add_argument("--commands", required=True, type=Path, help="Talk2Car v1.1 command file (*_commands.json)")
    parser.add_argument("--out", required=True, type=Path, help="output JSON list of LiDAR-frame annotations")
    parser.add_argument("--frames-out", type=Path, metavar="FRAMES.json",
                        help="also write the per-frame GT of the temporal benchmark (training.evaluate_temporal)")
    parser.add_argument("--frames", type=int, default=None,
                        help="with --frames-out: later keyframes per command (default 6)")
    args = parser.parse_args(argv)
    if args.frames is not None and args.frames_out is None:
        parser.error("--frames needs --frames-out")
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")

    nusc = load_nuscenes(args.dataroot, args.version)
    dataset = Talk2CarDataset(args.dataroot, args.commands, nusc=nusc)
    records = build_annotations(dataset)
    write_json_atomic(records, args.out)
    log.info("wrote %d annotations to %s (%d commands dropped: object maps to no detection class)",
             len(records), args.out, dataset.dropped)
    if args.frames_out is not None:
        from training.data.temporal import DEFAULT_FRAMES, frames_json, temporal_commands

        frames = DEFAULT_FRAMES if args.frames is None else args.frames
        gt = frames_json(dataset, temporal_commands(dataset, frames), frames)
        write_json_atomic(gt, args.frames_out)
        log.info("wrote the per-frame GT of %d commands (%d frames) to %s", len(gt["commands"]),
                 sum(len(c["frames"]) for c in gt["commands"]), args.frames_out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
