"""Generate a whole dataroot: plan scenes per split, simulate them in parallel, merge, write.

Commands are counted per split: scenes are simulated in batches until the split has enough, then
the list is cut to exactly the number asked for (scene order, so the result does not depend on
how many workers ran).
"""
from __future__ import annotations

import logging
import math
import multiprocessing as mp
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from nuscenes.utils import splits
from tqdm import tqdm

from training.sim import nuscenes_writer as W
from training.sim.generate import COMMANDS_PER_SAMPLE, SAMPLES_PER_SCENE, SceneJob, SceneResult, simulate_scene
from training.sim.wording import DEFAULT_WORDING, TRAINING_GRAMMARS

log = logging.getLogger(__name__)

DEFAULT_TRAIN = 2000
DEFAULT_VAL = 400
OUTPUTS = (W.VERSION, "samples/LIDAR_TOP", "samples/CAM_FRONT", "maps", "talk2car", "sim")


@dataclass
class Summary:
    scenes: dict
    samples: int
    commands: dict
    seconds: float

    def one_line(self) -> str:
        return (f"{self.scenes['train']} train + {self.scenes['val']} val scenes, {self.samples} keyframes, "
                f"{self.commands['train']} train + {self.commands['val']} val commands in {self.seconds:.1f} s")


def scene_names(seed: int, split: str) -> list[str]:
    """The split's real nuScenes scene names in a seed-dependent order."""
    names = list(splits.train if split == "train" else splits.val)
    order = np.random.default_rng([seed, 7, 0 if split == "train" else 1]).permutation(len(names))
    return [names[i] for i in order]


def _worker_init():
    import torch  # points_in_boxes runs on the CPU; one thread per worker process
    torch.set_num_threads(1)


def _run(args) -> SceneResult:
    job, dataroot = args
    return simulate_scene(job, Path(dataroot))


def _clean(dataroot: Path) -> None:
    for sub in OUTPUTS:
        path = dataroot / sub
        if path.exists():
            log.info("replacing %s", path)
            shutil.rmtree(path)


def default_workers() -> int:
    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:
        n = os.cpu_count() or 1
    return max(1, min(8, n))


def generate_dataroot(dataroot, seed: int = 0, n_train: int = DEFAULT_TRAIN, n_val: int = DEFAULT_VAL,
                      workers: int | None = None, progress: bool = True,
                      commands_per_keyframe: tuple[int, int] = COMMANDS_PER_SAMPLE,
                      train_wording: tuple[str, ...] = DEFAULT_WORDING) -> Summary:
    """Write the dataroot; returns a summary. Same arguments, same bytes (any ``workers``).
    ``commands_per_keyframe`` (lo, hi): commands asked of each keyframe, drawn in [lo, hi) (more commands on
    the same scenes cost almost nothing: the scenes are the expensive part), for the train split; val keeps the
    default density, so it is the val of any other dataroot with the same seed and ``n_val``. ``train_wording``:
    the grammars (``training.sim.wording.TRAINING_GRAMMARS``) that word the train commands, one drawn per command;
    val is always worded by ``train``, so val numbers stay comparable across dataroots."""
    dataroot = Path(dataroot)
    if n_train <= 0 or n_val <= 0:
        raise ValueError(f"need positive command counts, got train={n_train} val={n_val}")
    train_wording = tuple(train_wording)
    unknown = [g for g in train_wording if g not in TRAINING_GRAMMARS]
    if not train_wording or unknown:
        raise ValueError(f"train wording {list(train_wording)}: each must be one of {list(TRAINING_GRAMMARS)} "
                         "(the held-out grammar is for evaluation only: python -m training.sim.reword)")
    lo, hi = (int(v) for v in commands_per_keyframe)
    if not 1 <= lo < hi:
        raise ValueError(f"commands per keyframe must be 1 <= lo < hi, got {commands_per_keyframe}")
    # planning estimate of commands per scene: keyframes x commands asked x share that find a target
    density = {"train": (lo, hi), "val": tuple(COMMANDS_PER_SAMPLE)}
    wording = {"train": train_wording, "val": DEFAULT_WORDING}
    per_scene = {s: np.mean(SAMPLES_PER_SCENE) * np.mean(d) * 0.85 for s, d in density.items()}
    if dataroot.exists() and not dataroot.is_dir():
        raise NotADirectoryError(f"the output dataroot {dataroot} exists and is not a directory")
    workers = workers or default_workers()
    start = time.time()
    dataroot.mkdir(parents=True, exist_ok=True)
    _clean(dataroot)
    wanted = {"train": n_train, "val": n_val}
    names = {s: scene_names(seed, s) for s in wanted}
    results: dict[str, list[SceneResult]] = {"train": [], "val": []}
    got = {"train": 0, "val": 0}
    # forkserver: workers fork from a clean server process, never from a parent that may already run
    # torch / OpenMP threads (forking those can deadlock); the preload keeps worker start-up cheap.
    methods = mp.get_all_start_methods()
    ctx = mp.get_context("forkserver" if "forkserver" in methods else "spawn")
    if "forkserver" in methods:
        ctx.set_forkserver_preload(["training.sim.generate"])
    planned = sum(math.ceil(n / per_scene[s]) for s, n in wanted.items())
    log.info("simulating ~%d scenes (%d train / %d val commands, seed %d) into %s with %d worker(s)",
             planned, n_train, n_val, seed, dataroot, workers)
    bar = tqdm(total=planned, unit="scene", desc="simulating", disable=not progress)
    with ctx.Pool(workers, initializer=_worker_init) if workers > 1 else _Serial() as pool:
        while True:
            jobs = []
            for split, n in wanted.items():
                missing = n - got[split]
                if missing <= 0:
                    continue
                count = max(1, math.ceil(missing / per_scene[split]))
                first = len(results[split])
                if first + count > len(names[split]):
                    raise ValueError(f"--{split} {n} needs more scenes than the {len(names[split])} nuScenes "
                                     f"{split} scene names; ask for fewer commands")
                jobs += [SceneJob(seed, split, i, names[split][i], density[split], wording[split])
                         for i in range(first, first + count)]
            if not jobs:
                break
            if bar.n + len(jobs) > bar.total:
                bar.total = bar.n + len(jobs)
                bar.refresh()
            for res in pool.imap(_run, [(j, str(dataroot)) for j in jobs]):
                results[res.job.split].append(res)
                got[res.job.split] += len(res.commands)
                bar.update(1)
                bar.set_postfix(train=got["train"], val=got["val"])
    bar.close()
    summary = _write(dataroot, seed, results, wanted)
    summary.seconds = time.time() - start
    return summary


class _Serial:
    """Pool stand-in for --workers 1 (no fork, easier to debug and profile)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    @staticmethod
    def imap(fn, items):
        return map(fn, items)


def _write(dataroot: Path, seed: int, results: dict, wanted: dict) -> Summary:
    tables = W.static_tables()
    for name in ("log", "scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "instance",
                 "sample_annotation"):
        tables[name] = []
    maps: dict[str, dict] = {}
    polygons: dict[str, list] = {}
    meta = {"seed": seed, "annotations": {}, "commands": {}}
    commands = {}
    for split in ("train", "val"):
        split_cmds = []
        for res in sorted(results[split], key=lambda r: r.job.index):
            for name, rows in res.tables.items():
                tables[name] += rows
            map_token = W.token("map", res.location)
            rec = maps.setdefault(map_token, {"category": "semantic_prior", "token": map_token,
                                             "filename": f"maps/{map_token}.png", "log_tokens": []})
            rec["log_tokens"].append(res.log_token)
            polygons.setdefault(map_token, []).append(res.road_polygon)
            meta["annotations"].update(res.meta["annotations"])
            split_cmds += res.commands
            meta["commands"].update(res.meta["commands"])
        split_cmds = split_cmds[:wanted[split]]
        for i, c in enumerate(split_cmds):
            c["t2c_img"] = f"img_{split}_{i}.jpg"
        commands[split] = split_cmds
    kept = {c["command_token"] for cs in commands.values() for c in cs}
    meta["commands"] = {k: v for k, v in meta["commands"].items() if k in kept}
    tables["map"] = list(maps.values())
    W.write_tables(dataroot, tables)
    W.write_map_masks(dataroot, tables["map"], polygons)
    for split, cs in commands.items():
        W.write_talk2car(dataroot, split, cs)
    W.write_json(dataroot / "sim" / "meta.json", meta)
    return Summary({s: len(r) for s, r in results.items()}, len(tables["sample"]),
                   {s: len(c) for s, c in commands.items()}, 0.0)
