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
import json
import logging
import os
import tempfile
from pathlib import Path

from training.dataset import Talk2CarDataset, load_nuscenes
from training.inference import annotation_dict

log = logging.getLogger("training.annotations")


def build_annotations(dataset: Talk2CarDataset) -> list[dict]:
    """ANN.json records of every (kept) command of a dataset, from its resolved LiDAR-frame boxes."""
    return [annotation_dict(c.command_token, c.command, category, box, c.tags)
            for c, box, category in zip(dataset.commands, dataset.boxes, dataset.categories)]


def write_json_atomic(records, out: Path) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=out.parent, prefix=f".{out.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            json.dump(records, f, indent=1)
        os.replace(tmp, out)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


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
