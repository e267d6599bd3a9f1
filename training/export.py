"""Export a pillars MSSG checkpoint for the ONNX Runtime / OpenVINO backends (a thin CLI over models.export).

    python -m training.export --checkpoint runs/mssg/model --format onnx --out runs/mssg/model.onnx
    python -m training.export --checkpoint runs/mssg/model --format openvino --out runs/mssg/model.openvino
    grounder --ros-args -p model_path:=runs/mssg/model.onnx -p backend:=onnxruntime

Writes DIR/manifest.json, DIR/tokenizer.json and the two graphs (text: once per command; frame: pillars ->
BEV backbone -> fusion -> WSA -> head maps, once per cloud); voxelisation and decoding run in numpy / torch
beside them (models/export.py says which part runs where). The grounder node does the same on start when
``backend`` is onnxruntime or openvino and ``model_path`` is a checkpoint (cached in MODEL.export-<format>/).

Exit codes (training.cli): 0 done, 2 bad input (missing or corrupt checkpoint, a VoxelNet / GBD / image-branch
checkpoint that cannot be exported, an --out folder that is not empty), 1 a failure while exporting.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from training.cli import run_main


def build_parser() -> argparse.ArgumentParser:
    from models.export import FORMATS

    p = argparse.ArgumentParser(prog="python -m training.export", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True, type=Path, help="checkpoint directory (RUN/model)")
    p.add_argument("--format", required=True, choices=FORMATS, help="onnx (ONNX Runtime; OpenVINO reads it too) or "
                                                                    "openvino (OpenVINO IR, f32)")
    p.add_argument("--out", required=True, type=Path, help="folder to write (created; must be empty if it exists)")
    return p


def _main(argv=None) -> int:
    from models.export import MANIFEST, export_checkpoint

    args = build_parser().parse_args(argv)
    out = export_checkpoint(args.checkpoint, args.format, args.out)
    files = sorted(p.name for p in out.iterdir())
    print(f"exported {args.checkpoint} ({args.format}) to {out}: {', '.join(files)} (see {MANIFEST})")
    return 0


def main(argv=None) -> int:
    """Exit codes: training.cli (0 done, 2 bad input, 1 failure while running)."""
    return run_main(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
