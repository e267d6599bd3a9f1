"""Score grounding predictions with the paper's metrics (MSSG Table 2: BEV / 3D AP at IoU types A and B).

    python -m training.evaluate --predictions P.json --annotations ANN.json [--json OUT.json] [--per-command-out R.json]
    python -m training.evaluate --checkpoint MODEL_DIR --dataroot D [--version V] --split val [--commands F]
        [--shuffle-commands] --json OUT [--predictions-out P.json] [--per-command-out R.json]

``--split dev`` is the dev split a checkpoint's config carves from train (``data.dev_fraction``), exactly the
commands training selected the checkpoint on. ``--per-command-out`` writes one row per command (token, category,
tags, IoUs, correct at A/B: ``training.metrics.per_command_results``), which ``training.report`` pairs across
runs; by its convention it sits beside the --json file as ``NAME_per_command.json``.

The scoring itself lives in training/metrics.py (pure functions); this module only reads files,
prints the tables and writes the JSON, so other modes (e.g. scoring a checkpoint) can reuse
`report` and add their own argument group to `build_parser`.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np

from training.classes import IOU_THRESHOLDS
from training.metrics import format_tables, load_json_list, per_command_results, summarize, write_json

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
    ckpt = parser.add_argument_group("run a checkpoint on a dataroot split")
    ckpt.add_argument("--checkpoint", metavar="MODEL_DIR", help="checkpoint directory (config.json + model.safetensors)")
    ckpt.add_argument("--dataroot", help="nuScenes-format dataroot")
    ckpt.add_argument("--version", help="dataset version (default: the single v1.0-* folder in the dataroot)")
    ckpt.add_argument("--split", default="val",
                      help="command split: train, val, test (DATAROOT/talk2car/SPLIT_commands.json) or dev (the "
                           "scenes of the train commands that the checkpoint's data.dev_fraction holds out for "
                           "checkpoint selection)")
    ckpt.add_argument("--commands", metavar="F", help="another Talk2Car-format command file on the same dataroot")
    ckpt.add_argument("--shuffle-commands", action="store_true",
                      help="language ablation: permute the commands among the split's samples before grounding")
    ckpt.add_argument("--seed", type=int, default=0, help="seed of the --shuffle-commands permutation")
    ckpt.add_argument("--predictions-out", metavar="P.json", help="also write the predictions (P.json format)")
    ckpt.add_argument("--batch-size", type=int, default=4, help="inference batch size")
    ckpt.add_argument("--device", default="cpu", help="cpu, cuda, cuda:1")
    ckpt.add_argument("--limit", type=int, help="only the first N commands")
    parser.add_argument("--json", metavar="OUT.json", help="also write the full result (overall, per class, "
                                                           "class mean, per tag) to this JSON file")
    parser.add_argument("--per-command-out", metavar="R.json",
                        help="also write each command's result (token, category, tags, BEV/3D IoU, correct at A/B), "
                             "the rows training.report pairs across runs (e.g. heldout_per_command.json)")
    return parser


def write_per_command(rows: list[dict], path) -> None:
    if path:
        write_json(rows, path)
        log.info("wrote %d per-command rows to %s", len(rows), path)


def report(result: dict, json_path=None) -> None:
    """Print the tables and optionally write the result JSON."""
    print(format_tables(result))
    if json_path:
        write_json(result, json_path)
        log.info("wrote %s", json_path)


def shuffled_commands(texts: list[str], seed: int) -> list[str]:
    """A permutation with no fixed point when possible, so every sample gets another sample's command."""
    rng = np.random.default_rng(seed)
    n = len(texts)
    if n < 2:
        return list(texts)
    order = rng.permutation(n)
    return [texts[j] for j in np.roll(order, 1)[np.argsort(order)]]


def evaluate_checkpoint(args) -> dict:
    """Ground every command of a split with a checkpoint and score it."""
    import torch

    from models.checkpoint import load_model
    from training.data.builder import build_dataset
    from training.inference import predict_dataset

    model = load_model(args.checkpoint, device=args.device)
    config = json.loads((Path(args.checkpoint) / "config.json").read_text())
    dataset = build_dataset(config, args.split, commands=args.commands, dataroot=args.dataroot, version=args.version)
    indices = list(range(len(dataset)))[:args.limit] if args.limit else None
    commands = None
    if args.shuffle_commands:
        texts = [dataset.commands[i].command for i in (indices or range(len(dataset)))]
        commands = shuffled_commands(texts, args.seed)
    with torch.inference_mode():
        predictions, annotations = predict_dataset(model, dataset, batch_size=args.batch_size, device=args.device,
                                                   indices=indices, commands=commands)
    if args.predictions_out:
        write_json(predictions, args.predictions_out)
        log.info("wrote %d predictions to %s", len(predictions), args.predictions_out)
    rows = per_command_results(predictions, annotations)
    write_per_command(rows, args.per_command_out)
    return summarize(rows)


def main(argv=None) -> int:
    """Exit codes: training.cli (0 done, 2 bad input, 1 failure while running)."""
    from training.cli import run_main

    return run_main(_main, argv)


def _main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.checkpoint is not None:
        if args.dataroot is None:
            parser.error("--checkpoint needs --dataroot")
        result = evaluate_checkpoint(args)
        report(result, args.json)
        return 0
    if args.predictions is None or args.annotations is None:
        parser.error("give --checkpoint MODEL_DIR --dataroot D, or both --predictions P.json and --annotations ANN.json")
    predictions = load_json_list(args.predictions, "predictions")
    annotations = load_json_list(args.annotations, "annotations")
    rows = per_command_results(predictions, annotations, prediction_source=args.predictions,
                               annotation_source=args.annotations)
    write_per_command(rows, args.per_command_out)
    report(summarize(rows), args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
