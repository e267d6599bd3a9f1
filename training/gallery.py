"""Best and worst grounding cases as BEV + camera pictures, for the main job and for error analysis.

    python -m training.gallery --dataroot D --annotations ANN.json --predictions P.json --out DIR [--per-side 6]

Ranks commands by BEV IoU (training.metrics) and draws each side with training.visualize, so the
pictures are exactly those of `python -m training.visualize`.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from training.metrics import load_json_list, per_command_results
from training import visualize

log = logging.getLogger("training.gallery")


def write_gallery(dataroot: Path, annotations_path: Path, predictions_path: Path, out: Path, per_side: int = 6,
                  version: str | None = None) -> dict[str, list[str]]:
    annotations = load_json_list(annotations_path, "annotations")
    predictions = load_json_list(predictions_path, "predictions")
    rows = per_command_results(predictions, annotations)
    ranked = sorted(rows, key=lambda r: -1.0 if r["bev_iou"] is None else r["bev_iou"])
    by_token = {a["command_token"]: a for a in annotations}
    sides = {"best": ranked[::-1][:per_side], "worst": ranked[:per_side]}
    drawn = {}
    for side, chosen in sides.items():
        folder = out / side
        folder.mkdir(parents=True, exist_ok=True)
        subset = folder / "annotations.json"
        subset.write_text(json.dumps([by_token[r["command_token"]] for r in chosen], indent=1))
        argv = ["--dataroot", str(dataroot), "--annotations", str(subset), "--predictions", str(predictions_path),
                "--out", str(folder)]
        if version:
            argv += ["--version", version]
        visualize.main(argv)
        subset.unlink()
        drawn[side] = [r["command_token"] for r in chosen]
        log.info("%s cases: BEV IoU %s", side, ", ".join(f"{r['bev_iou'] or 0:.2f}" for r in chosen))
    return drawn


def main(argv=None) -> int:
    """Exit codes: training.cli (0 done, 2 bad input, 1 failure while running)."""
    from training.cli import run_main

    return run_main(_main, argv)


def _main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m training.gallery", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataroot", required=True, type=Path, help="nuScenes-format dataroot")
    p.add_argument("--version", help="table folder (default: the single v1.0-* folder)")
    p.add_argument("--annotations", required=True, type=Path, help="ANN.json (python -m training.annotations)")
    p.add_argument("--predictions", required=True, type=Path, help="P.json (training.evaluate --predictions-out)")
    p.add_argument("--out", required=True, type=Path, help="writes OUT/best/*.png and OUT/worst/*.png")
    p.add_argument("--per-side", type=int, default=6, help="how many best and worst cases")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    write_gallery(args.dataroot, args.annotations, args.predictions, args.out, args.per_side, args.version)
    return 0


if __name__ == "__main__":
    sys.exit(main())
