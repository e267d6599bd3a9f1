"""python -m training.sim.benchmark: how fast the simulator is, stage by stage and end to end.

Prints a small table (keyframes/s and points/s per stage, one process), then optionally times a
whole dataroot with ``--train/--val/--workers`` like the CLI and prints its statistics.
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from training.sim.calibration import camera_offset_s, sample_calibration
from training.sim.camera import render
from training.sim.commands import ObjectView, make_commands
from training.sim.generate import SceneJob, simulate_scene
from training.sim.lidar import simulate_sweep
from training.sim.raycast import Primitives
from training.sim.scene import generate_scene


def stage_table(n_scenes: int, seed: int) -> list[tuple[str, float, float]]:
    """(stage, keyframes/s, points/s) in this process, over ``n_scenes`` scenes."""
    t_scene = t_lidar = t_cam = t_cmd = 0.0
    n_kf = n_pts = 0
    for i in range(n_scenes):
        rng = np.random.default_rng([seed, 99, i])
        t0 = time.perf_counter()
        scene = generate_scene(rng, 12)
        calib = sample_calibration(rng)
        t_scene += time.perf_counter() - t0
        sun = np.array([0.3, 0.2, 0.93])
        for t in scene.keyframe_times:
            t = float(t)
            t0 = time.perf_counter()
            prims = Primitives.concat([scene.object_primitives(t), scene.clutter])
            prims.t_ref = t
            sweep = simulate_sweep(scene, prims, calib, t, rng)
            t1 = time.perf_counter()
            tc = t - camera_offset_s(rng)
            prims_c = Primitives.concat([scene.object_primitives(tc), scene.clutter])
            prims_c.t_ref = tc
            img = render(scene, prims_c, calib, scene.ego_matrix(tc) @ calib.cam2ego, rng, sun)
            t2 = time.perf_counter()
            views = [ObjectView(str(k), o.category, o.colour, (float(o.pose(scene.road, t)[0][0]), 0.0, 10.0 + k),
                                o.size, img.visible_px.get(o.index, 0.0)) for k, o in enumerate(scene.objects)]
            make_commands([v for v in views if v.visible_px > 400], views, 5, rng)
            t3 = time.perf_counter()
            t_lidar, t_cam, t_cmd = t_lidar + t1 - t0, t_cam + t2 - t1, t_cmd + t3 - t2
            n_kf += 1
            n_pts += len(sweep.points)
    total = t_scene + t_lidar + t_cam + t_cmd
    return [("scene layout", n_kf / t_scene, 0.0), ("LiDAR sweep", n_kf / t_lidar, n_pts / t_lidar),
            ("camera render", n_kf / t_cam, 0.0), ("commands (search)", n_kf / t_cmd, 0.0),
            ("sensors + commands", n_kf / total, n_pts / total)]


def scene_rate(seed: int, n_scenes: int) -> tuple[float, float]:
    """End to end per scene (files, annotations, commands): keyframes/s, points/s in one process."""
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        results = [simulate_scene(SceneJob(seed, "train", i, f"scene-{i:04d}"), Path(d)) for i in range(n_scenes)]
        dt = time.perf_counter() - t0
    n_kf = sum(len(r.n_points) for r in results)
    return n_kf / dt, sum(sum(r.n_points) for r in results) / dt


def main(argv=None) -> int:
    """Exit codes: training.cli (0 done, 2 bad input, 1 failure while running)."""
    from training.cli import run_main

    return run_main(_main, argv)


def _main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m training.sim.benchmark", description=__doc__,
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--scenes", type=int, default=2, help="scenes for the per-stage table")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--full", action="store_true", help="also time a whole dataroot (like the CLI)")
    p.add_argument("--train", type=int, default=None, help="--full: train commands (default: the CLI's)")
    p.add_argument("--val", type=int, default=None, help="--full: val commands (default: the CLI's)")
    p.add_argument("--workers", type=int, default=None, help="--full: processes (default: the CLI's)")
    args = p.parse_args(argv)

    print(f"{'stage (1 process)':<24}{'keyframes/s':>12}{'points/s':>14}")
    for name, kf, pts in stage_table(args.scenes, args.seed):
        print(f"{name:<24}{kf:>12.2f}{pts:>14,.0f}")
    kf, pts = scene_rate(args.seed, 1)
    print(f"{'end to end (1 scene)':<24}{kf:>12.2f}{pts:>14,.0f}")
    if args.full:
        from training.sim.dataroot import DEFAULT_TRAIN, DEFAULT_VAL, generate_dataroot
        from training.sim.stats import dataroot_stats
        with tempfile.TemporaryDirectory() as d:
            s = generate_dataroot(d, seed=args.seed, n_train=args.train or DEFAULT_TRAIN,
                                  n_val=args.val or DEFAULT_VAL, workers=args.workers, progress=False)
            print(f"\nwhole dataroot: {s.one_line()} ({s.samples / s.seconds:.2f} keyframes/s)")
            print(json.dumps(dataroot_stats(d), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
