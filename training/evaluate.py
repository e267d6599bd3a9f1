"""Score grounding predictions with the paper's metrics (MSSG Table 2: BEV / 3D AP at IoU types A and B).

    python -m training.evaluate --predictions P.json --annotations ANN.json [--json OUT.json]

The scoring itself lives in training/metrics.py (pure functions); this module only reads files,
prints the tables and writes the JSON, so other modes (e.g. scoring a checkpoint) can reuse
`report` and add their own argument group to `build_parser`.
"""
from __future__ import annotations

import argparse
import logging
import sys

from training.classes import IOU_THRESHOLDS
from training.metrics import evaluate_predictions, format_tables, load_json_list, write_json

log = logging.getLogger("training.evaluate")


def _threshold_help() -> str:
    return "; ".join(f"type {t}: " + ", ".join(f"{c} {v}" for c, v in th.items()) for t, th in IOU_THRESHOLDS.items())


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m training.evaluate",
        description=(
            "Talk2Car grounding evaluation as in the MSSG paper. Each command has one ground-truth box and "
            "one predicted box; it is correct when IoU > the class threshold (strictly). AP(%) = 100 x "
            "correct / commands; commands without a prediction count as wrong, predictions for unknown "
            "command tokens are ignored with a warning, and for repeated tokens the highest score is kept. "
            "BEV AP uses the rotated bird's-eye-view IoU, 3D AP the 3D IoU. Thresholds (Table 1): "
            + _threshold_help() + "."
        ),
    )
    files = parser.add_argument_group("score a predictions file")
    files.add_argument("--predictions", metavar="P.json",
                       help='JSON list of {"command_token", "center": [x,y,z], "size": [w,l,h], "yaw", "score"} '
                            "in the LiDAR frame")
    files.add_argument("--annotations", metavar="ANN.json",
                       help='JSON list of {"command_token", "command", "category", "center", "size", "yaw", '
                            '"tags"} as written by training.annotations')
    parser.add_argument("--json", metavar="OUT.json", help="also write the full result (overall, per class, "
                                                           "class mean, per tag) to this JSON file")
    return parser


def report(result: dict, json_path=None) -> None:
    """Print the tables and optionally write the result JSON."""
    print(format_tables(result))
    if json_path:
        write_json(result, json_path)
        log.info("wrote %s", json_path)


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.predictions is None or args.annotations is None:
        parser.error("give both --predictions P.json and --annotations ANN.json")
    try:
        predictions = load_json_list(args.predictions, "predictions")
        annotations = load_json_list(args.annotations, "annotations")
        result = evaluate_predictions(predictions, annotations, prediction_source=args.predictions,
                                      annotation_source=args.annotations)
    except (FileNotFoundError, ValueError) as e:
        log.error("%s", e)
        return 2
    report(result, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
