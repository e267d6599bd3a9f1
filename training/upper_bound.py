"""Upper bound of grounding-by-detection (MSSG Table 3): how often ANY proposal covers the object.

    python -m training.upper_bound --proposals PROPS.json --annotations ANN.json [--json OUT.json]
"""
from __future__ import annotations

import argparse
import logging
import sys

from training.metrics import format_upper_bound, load_json_list, upper_bound, write_json

log = logging.getLogger("training.upper_bound")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m training.upper_bound",
        description=(
            "Proposal upper bound as in the MSSG paper's Table 3: a command is 'found' when ANY of its "
            "proposals has a BEV (bird's-eye-view, rotated) IoU with the ground-truth box larger than the "
            "class threshold of IoU type A or B (Table 1). Found / Total / Ratio bounds what a "
            "grounding-by-detection baseline that ranks these proposals can reach. Commands without "
            "proposals are not found; proposals for unknown command tokens are ignored with a warning."
        ),
    )
    parser.add_argument("--proposals", required=True, metavar="PROPS.json",
                        help='JSON list of {"command_token", "boxes": [{"center": [x,y,z], "size": [w,l,h], '
                             '"yaw", "score"}, ...]} in the LiDAR frame')
    parser.add_argument("--annotations", required=True, metavar="ANN.json",
                        help="JSON list of annotation records as written by training.annotations")
    parser.add_argument("--json", metavar="OUT.json", help="also write the result to this JSON file")
    return parser


def main(argv=None) -> int:
    """Exit codes: training.cli (0 done, 2 bad input, 1 failure while running)."""
    from training.cli import run_main

    return run_main(_main, argv)


def _main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    proposals = load_json_list(args.proposals, "proposals")
    annotations = load_json_list(args.annotations, "annotations")
    result = upper_bound(proposals, annotations, proposal_source=args.proposals, annotation_source=args.annotations)
    print(format_upper_bound(result))
    if args.json:
        write_json(result, args.json)
        log.info("wrote %s", args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
