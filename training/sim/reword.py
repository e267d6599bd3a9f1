"""python -m training.sim.reword --dataroot D --split val --out F.json: the same commands in held-out words.

Reads a simulated dataroot's command file and the referring program behind every command (``sim/meta.json``)
and words each program again with another grammar (``training.sim.wording.HELDOUT`` by default: templates,
synonyms and word order that training never sees). Tokens, targets, boxes and tags are unchanged, so

    python -m training.evaluate --checkpoint RUN/model --dataroot D --split val --commands F.json

scores the same model on the same targets in words it has not seen, beside its score on the original wording.
``--parts nouns`` (or ``modifiers``, ``frame``; ``training.sim.wording.PARTS``) takes only those slots from the
other grammar and the rest from the training grammar, so the AP lost to each part can be told apart.
"""
from __future__ import annotations

import argparse
import copy
import json
import logging
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from training.sim.commands import Program
from training.sim.wording import GRAMMARS, PARTS, TRAIN, TRAINING_GRAMMARS, with_parts, word

log = logging.getLogger("training.sim.reword")


def _require_programs(tokens: list, programs: dict, who: str) -> None:
    """Every command token has its program in the sidecar, else a ValueError naming the first that has none."""
    missing = [t for t in tokens if t not in programs]
    if missing:
        raise ValueError(f"{len(missing)} of {len(tokens)} commands have no program in the sidecar (first: "
                         f"{missing[0]}); {who} needs a simulated dataroot's sim/meta.json")


def reword(commands: dict, programs: dict, grammar: str = "heldout", seed: int = 0, parts=None) -> dict:
    """A copy of a Talk2Car command file (``{"commands": [...], ...}``) with every ``command`` text re-worded from
    its program (``programs``: command token -> ``{"program": Program.to_dict()}``, the sidecar's ``commands``);
    ``parts``: only these slots from ``grammar``, the others from the training grammar (None: all of them)."""
    if grammar not in GRAMMARS:
        raise ValueError(f"unknown grammar {grammar!r}; known: {sorted(GRAMMARS)}")
    wording = GRAMMARS[grammar] if parts is None else with_parts(TRAIN, GRAMMARS[grammar], parts)
    rows = commands.get("commands") if isinstance(commands, dict) else None
    if not isinstance(rows, list):
        raise ValueError("not a Talk2Car command file: no 'commands' list")
    _require_programs([r.get("command_token") for r in rows], programs, "reword")
    rng = np.random.default_rng(seed)
    out = copy.deepcopy(commands)
    for row in out["commands"]:
        row["command"] = word(Program.from_dict(programs[row["command_token"]]["program"]), rng, wording)
    return out


def reword_share(commands: list, programs: dict, grammar: str = "paraphrase", share: float = 0.5,
                 seed: int = 0, epoch: int = 0) -> list:
    """``commands`` (``Talk2CarCommand``s of a simulated dataroot) with a ``share`` of them, drawn per command in
    order, worded again by the training grammar ``grammar`` from their programs (``programs``: the sidecar's
    ``commands``): what ``python -m training.sim --train-wording train GRAMMAR`` draws at share 0.5, on the scenes
    of an existing dataroot (``data.train_rewording``). The held-out grammar is refused: it is for evaluation only.
    ``epoch`` > 0 draws other words from (seed, epoch), so that a long schedule need not see one sentence per
    program in every epoch (``each_epoch`` in ``data.train_rewording``); epoch 0 is the seed's own draw."""
    if grammar not in TRAINING_GRAMMARS:
        raise ValueError(f"data.train_rewording.grammar must be a training grammar {list(TRAINING_GRAMMARS)} (the "
                         f"held-out grammar is for evaluation only), got {grammar!r}")
    if not 0.0 <= float(share) <= 1.0:
        raise ValueError(f"data.train_rewording.share must be in [0, 1], got {share}")
    _require_programs([c.command_token for c in commands], programs, "data.train_rewording")
    rng = np.random.default_rng(seed if not epoch else (seed, epoch))
    out = []
    for c in commands:
        if rng.random() < share:
            c = replace(c, command=word(Program.from_dict(programs[c.command_token]["program"]), rng,
                                        GRAMMARS[grammar]))
        out.append(c)
    log.info("train split: %d of %d commands worded again by the %s grammar (data.train_rewording%s)",
             sum(a.command != b.command for a, b in zip(out, commands)), len(out), grammar,
             f", epoch {epoch}" if epoch else "")
    return out


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m training.sim.reword", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--dataroot", required=True, type=Path, help="a dataroot written by python -m training.sim")
    p.add_argument("--split", default="val", help="command split: DATAROOT/talk2car/SPLIT_commands.json")
    p.add_argument("--grammar", default="heldout", choices=sorted(GRAMMARS), help="the wording to use")
    p.add_argument("--parts", nargs="+", choices=list(PARTS), default=None,
                   help="take only these parts of the wording from --grammar, the rest from the training grammar "
                        "(nouns: the object's names; modifiers: side, distance, ordinal, size, colour and relation "
                        "phrases and their order; frame: the action templates and filler); default: all")
    p.add_argument("--seed", type=int, default=0, help="seed of the word choices")
    p.add_argument("--out", required=True, type=Path, help="command file to write (Talk2Car format)")
    return p.parse_args(argv)


def _main(argv=None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s: %(message)s")
    source = args.dataroot / "talk2car" / f"{args.split}_commands.json"
    sidecar = args.dataroot / "sim" / "meta.json"
    for path in (source, sidecar):
        if not path.is_file():
            raise FileNotFoundError(f"{path} not found: --dataroot must be a simulated dataroot")
    out = reword(json.loads(source.read_text()), json.loads(sidecar.read_text())["commands"], args.grammar,
                 args.seed, args.parts)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1))
    what = args.grammar if args.parts is None else f"{args.grammar} ({' '.join(args.parts)}; the rest train)"
    log.info("wrote %s: %d commands of %s in the %s wording", args.out, len(out["commands"]), source, what)
    return 0


def main(argv=None) -> int:
    from training.cli import run_main

    return run_main(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
