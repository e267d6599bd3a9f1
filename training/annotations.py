"""Write the LiDAR-frame ground truth of a Talk2Car command file (the evaluator's ANN.json).

    python -m training.annotations --dataroot DATAROOT [--version v1.0-trainval] \\
        --commands DATAROOT/talk2car/val_commands.json --out val_annotations.json

Each record is ``{"command_token", "command", "category" (super class), "center": [x, y, z],
"size": [w, l, h], "yaw", "tags": [...]}`` in the LIDAR_TOP frame of the command's sample, the box
taken from CAM_FRONT by the paper's chain. Commands whose object maps to no detection class are
dropped (and the count is logged). Only the tables are read, never a point cloud.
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
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")

    nusc = load_nuscenes(args.dataroot, args.version)
    dataset = Talk2CarDataset(args.dataroot, args.commands, nusc=nusc)
    records = build_annotations(dataset)
    write_json_atomic(records, args.out)
    log.info("wrote %d annotations to %s (%d commands dropped: object maps to no detection class)",
             len(records), args.out, dataset.dropped)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
