"""python -m training.sim --out DIR: write the embedded nuScenes-format dataroot with Talk2Car commands.

Defaults are sized for the project's main job (simulate + train MSSG on 2 CPU cores within 15
minutes): --train 2000 / --val 400 commands take ~40 + ~8 scenes of 10-14 keyframes (~550 keyframes,
~4.4 commands each), ~100 CPU-seconds, i.e. about a minute with 2 workers on 2 free cores, and are
enough for a model to learn grounding.
"""
from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from training.sim.dataroot import DEFAULT_TRAIN, DEFAULT_VAL, generate_dataroot
from training.sim.generate import COMMANDS_PER_SAMPLE
from training.sim.wording import DEFAULT_WORDING, TRAINING_GRAMMARS

log = logging.getLogger("training.sim")


def _positive(value: str) -> int:
    n = int(value)
    if n <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {value}")
    return n


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m training.sim",
        description=(
            "Simulate a nuScenes-format dataroot (v1.0-sim tables, LIDAR_TOP sweeps, CAM_FRONT images) with "
            "Talk2Car v1.1 command files (talk2car/train_commands.json, talk2car/val_commands.json, plus a "
            "'tags' key), so the real loader, every model, the node and the bags run without the real data. "
            "Scenes are named after real nuScenes scenes of the devkit's train/val splits. The same seed "
            "always gives byte-identical files."),
        epilog=(
            f"Defaults: --train {DEFAULT_TRAIN} --val {DEFAULT_VAL}. Sized for the main job (generation + MSSG "
            "training on 2 CPU cores within 15 minutes): ~40 train + ~8 val scenes of 10-14 keyframes at 2 Hz "
            "(~550 keyframes, 3-6 commands each), ~100 CPU-seconds, so about a minute with 2 workers on 2 free "
            "cores (~0.5 GB on disk). That is enough commands for a model to learn grounding by class, colour, "
            "side, distance and relations; measure with `python -m training.sim.benchmark`."),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--out", required=True, type=Path, help="dataroot to write (created; our sub-folders are replaced)")
    p.add_argument("--seed", type=int, default=0, help="random seed: same seed, same files")
    p.add_argument("--train", type=_positive, default=DEFAULT_TRAIN, help="number of train commands")
    p.add_argument("--val", type=_positive, default=DEFAULT_VAL, help="number of val commands")
    p.add_argument("--workers", type=_positive, default=None,
                   help="processes (parallel over scenes); default: the CPUs available, at most 8")
    p.add_argument("--commands-per-keyframe", type=_positive, nargs=2, metavar=("LO", "HI"),
                   default=list(COMMANDS_PER_SAMPLE),
                   help="commands asked of each train keyframe, drawn in [LO, HI): more commands on the same scenes "
                        "cost almost nothing (the scenes are the expensive part); each target is then re-worded as "
                        "often as needed. Val keeps the default, so it is the same as any other dataroot of the seed")
    p.add_argument("--train-wording", nargs="+", default=list(DEFAULT_WORDING), choices=list(TRAINING_GRAMMARS),
                   metavar="GRAMMAR",
                   help=f"grammars that word the train commands, one drawn per command ({', '.join(TRAINING_GRAMMARS)};"
                        " 'paraphrase' has its own synonyms, templates, word order and typos); val always uses 'train'"
                        " and the held-out grammar is never used here")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar, warnings only")
    return p.parse_args(argv)


def main(argv=None) -> int:
    """Exit codes: training.cli (0 done, 2 bad input, 1 failure while running)."""
    from training.cli import run_main

    return run_main(_main, argv)


def _main(argv=None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO,
                        format="%(asctime)s %(name)s %(levelname)s: %(message)s")
    summary = generate_dataroot(args.out, seed=args.seed, n_train=args.train, n_val=args.val, workers=args.workers,
                                progress=not args.quiet, commands_per_keyframe=tuple(args.commands_per_keyframe),
                                train_wording=tuple(args.train_wording))
    log.info("wrote %s: %s", args.out, summary.one_line())
    return 0


if __name__ == "__main__":
    sys.exit(main())
