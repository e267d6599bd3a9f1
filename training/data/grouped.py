"""Grouped training batches: sample keyframes, not commands, and ground every command of a keyframe on one cloud.

    train:
      group_by_keyframe: true     # a step = train.batch_size keyframes with all their commands
      max_commands_per_step: 16   # optional cap (a seeded random subset of the step's commands)

Each cloud is loaded and augmented once; the same augmentation matrix moves every command's box, so all the
boxes of a keyframe move with its points. The batch is ``models.inputs.collate_grouped``'s.
"""
from __future__ import annotations

from dataclasses import replace
from typing import Optional, Sequence

import numpy as np

from models.inputs import GroundingSample
from training.data.augment import mirror_sides, move_boxes, swaps_sides
from training.data.nuscenes import Talk2CarDataset


def keyframe_groups(dataset: Talk2CarDataset) -> list[list[int]]:
    """Command indices of each LiDAR keyframe, in first-appearance order."""
    groups: dict[str, list[int]] = {}
    for i in range(len(dataset)):
        groups.setdefault(dataset.keyframe(i).lidar_token, []).append(i)
    return list(groups.values())


def grouped_epoch_batches(groups: Sequence[Sequence[int]], keyframes_per_step: int, epoch: int, seed: int,
                          max_commands: Optional[int] = None, rank: int = 0, world: int = 1) -> list[list[list[int]]]:
    """Deterministic per-epoch shuffle of keyframes; each step = ``keyframes_per_step`` groups of command indices
    (with ``max_commands``, a seeded random subset of the step's commands; emptied groups are dropped).

    With ``world`` > 1 ranks (torchrun), ``keyframes_per_step`` is per rank, as ``train.batch_size`` is for
    ungrouped batches: a global step draws ``keyframes_per_step * world`` keyframes (``max_commands`` caps them all)
    and deals them out round-robin, so the ranks' shards are disjoint and together form the one-process schedule
    of the global step; a step with fewer groups than ranks is dropped on every rank."""
    if not 0 <= rank < world:
        raise ValueError(f"rank {rank} outside a world of {world}")
    per_step = keyframes_per_step * world
    rng = np.random.default_rng((seed, epoch, 1))
    order = rng.permutation(len(groups))
    if per_step > 1:
        order = _similar_sizes_per_step(order, [len(g) for g in groups], per_step, rng)
    steps = []
    for start in range(0, len(order) - per_step + 1, per_step):
        step = [list(groups[g]) for g in order[start:start + per_step]]
        total = sum(len(g) for g in step)
        if max_commands and total > max_commands:
            flat = [(k, i) for k, g in enumerate(step) for i in g]
            keep = sorted(rng.choice(len(flat), size=max_commands, replace=False))
            step = [[i for k2, i in (flat[j] for j in keep) if k2 == k] for k in range(len(step))]
            step = [g for g in step if g]
        if len(step) >= world:
            steps.append(step[rank::world])
    return steps


def _similar_sizes_per_step(order: np.ndarray, sizes: Sequence[int], per_step: int, rng: np.random.Generator,
                            window: int = 32) -> np.ndarray:
    """The shuffled keyframe ``order``, rearranged so that each step's keyframes have about as many commands: within
    windows of ``window`` steps' keyframes, sorted by command count and cut into steps, the steps then shuffled.
    Under torchrun each rank's step waits at the gradient all-reduce for the rank with the most commands (6 to 11
    per keyframe in the main job). The keyframes left over from the last full step stay at the end, as before."""
    cut = len(order) - len(order) % per_step
    steps = []
    for start in range(0, cut, per_step * window):
        block = order[start:min(start + per_step * window, cut)]
        block = block[np.argsort([sizes[g] for g in block], kind="stable")]
        steps += [block[i:i + per_step] for i in range(0, len(block), per_step)]
    return np.concatenate([steps[i] for i in rng.permutation(len(steps))] + [order[cut:]])


def load_group(dataset: Talk2CarDataset, indices: Sequence[int]) -> list[GroundingSample]:
    """The samples of commands on one keyframe, sharing one loaded and augmented cloud (and image)."""
    first = dataset[indices[0]]
    aug = first.aug
    scale = float(abs(np.linalg.det(aug[:3, :3])) ** (1.0 / 3.0))
    samples = [first]
    for i in indices[1:]:
        if dataset.keyframe(i).lidar_token != first.lidar_token:
            raise ValueError(f"load_group: command {i} is on another keyframe than command {indices[0]}")
        command = dataset.commands[i]
        box = move_boxes(dataset.boxes[i][None], aug, scale)[0].astype(np.float32)
        text = mirror_sides(command.command) if swaps_sides(aug) else command.command
        samples.append(replace(first, command_token=command.command_token, command=text, box=box,
                               category=dataset.categories[i], tags=list(command.tags)))
    return samples
