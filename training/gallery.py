"""Best and worst grounding cases as BEV + camera pictures, for the main job and for error analysis.

    python -m training.gallery --dataroot D --annotations ANN.json --predictions P.json --out DIR [--per-side 6] \
        [--refresh-docs [DIR]]

--refresh-docs copies the best and the worst case to the README's pictures (docs/images/embedded_success.png and
embedded_failure.png); scripts/refresh_readme_images.sh runs it on the main job's output. Nothing else in the
repository is written: the main job (training.quickstart) leaves docs/ alone.

Ranks commands by BEV IoU (training.metrics) and draws each side with training.visualize, so the
pictures are exactly those of `python -m training.visualize`.
"""
from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
from pathlib import Path

from training.metrics import load_json_list, per_command_results
from training import visualize

log = logging.getLogger("training.gallery")
DOCS_IMAGES = Path(__file__).resolve().parents[1] / "docs" / "images"
README_PICTURES = (("best", "embedded_success.png"), ("worst", "embedded_failure.png"))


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


def refresh_docs(gallery: Path, drawn: dict[str, list[str]], target: Path = DOCS_IMAGES) -> list[Path]:
    """Copy the first best and worst case of a gallery to the README's pictures in ``target``."""
    if not target.is_dir():
        raise NotADirectoryError(f"--refresh-docs: {target} is not a folder")
    written = []
    for side, name in README_PICTURES:
        if drawn.get(side):
            shutil.copyfile(gallery / side / f"{drawn[side][0]}.png", target / name)
            written.append(target / name)
            log.info("README picture: %s", target / name)
    return written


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
    p.add_argument("--refresh-docs", type=Path, nargs="?", const=DOCS_IMAGES, default=None, metavar="DIR",
                   help=f"also copy the best and the worst case to the README's pictures in DIR (default {DOCS_IMAGES})")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    drawn = write_gallery(args.dataroot, args.annotations, args.predictions, args.out, args.per_side, args.version)
    if args.refresh_docs is not None:
        refresh_docs(args.out, drawn, args.refresh_docs)
    return 0


if __name__ == "__main__":
    sys.exit(main())
