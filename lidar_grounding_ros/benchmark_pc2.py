"""Benchmark ``cloud_to_array`` against the per-field copy of ``sensor_msgs_py.read_points_numpy``.

``read_points_numpy`` builds a structured view, masks NaNs field by field and then copies the fields
one by one into an unstructured array (``structured_to_unstructured``). When sensor_msgs_py is not
importable (it is not in the ROS 2 PyPI wheels) the same method is re-implemented here as
``per_field_copy`` so the comparison still runs. Not a test: it prints a table.

    python -m lidar_grounding_ros.benchmark_pc2 [--sweep FILE.pcd.bin] [--repeats 50]
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from numpy.lib import recfunctions

from lidar_grounding_ros.messages import make_header, rclpy_types
from lidar_grounding_ros.pointcloud2 import DEFAULT_FIELDS, array_to_cloud, cloud_dtype, cloud_to_array

DEFAULT_SWEEP = (Path(__file__).resolve().parents[2] / "shared" / "data" / "nuscenes_samples"
                 / "n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin")


def per_field_copy(msg, fields=DEFAULT_FIELDS) -> np.ndarray:
    """The read_points_numpy method: structured view, per-field NaN masks, per-field copy out."""
    try:
        from sensor_msgs_py.point_cloud2 import read_points_numpy

        return read_points_numpy(msg, field_names=fields, skip_nans=True)
    except ImportError:
        pass
    dtype = cloud_dtype(msg.fields, msg.point_step, msg.is_bigendian)
    points = np.frombuffer(msg.data, dtype=np.uint8).reshape(msg.height, msg.row_step)[:, :msg.width * msg.point_step]
    structured = np.ascontiguousarray(points).view(dtype).reshape(-1)
    keep = np.ones(structured.shape[0], dtype=bool)
    for name in fields:
        keep &= ~np.isnan(structured[name])
    return recfunctions.structured_to_unstructured(structured[keep][list(fields)]).astype(np.float32, copy=False)


def _layouts(sweep: np.ndarray):
    """(name, msg) for the nuScenes packed layout, a Velodyne-like padded layout and an organised one."""
    types = rclpy_types()
    header = make_header(types, 1, "lidar")
    n = sweep.shape[0]
    yield f"nuScenes float32 x5, {n} pts", array_to_cloud(sweep, header, types=types)
    yield (f"Velodyne-like 32 B points (ring uint16), {n} pts",
           array_to_cloud(sweep, header, types=types, datatypes=[7, 7, 7, 7, 4], point_step=32))
    rows, cols = 64, 1024
    rng = np.random.default_rng(0)
    organised = sweep[rng.integers(0, n, rows * cols)].copy()
    organised[rng.random(rows * cols) < 0.2, :3] = np.nan  # no-return pixels
    yield ("organised 64x1024, 20% NaN, uint8/uint16, row padding",
           array_to_cloud(organised, header, types=types, datatypes=[7, 7, 7, 2, 4], point_step=16, height=rows,
                          row_step=16 * cols + 64))


def _median_ms(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e3 * float(np.median(times))


def run(sweep_path: Path | str = DEFAULT_SWEEP, repeats: int = 50) -> list[dict]:
    """Rows of {layout, points, ours_ms, per_field_ms, speedup}; both readers must agree exactly."""
    sweep = np.fromfile(sweep_path, dtype=np.float32).reshape(-1, 5)
    rows = []
    for name, msg in _layouts(sweep):
        ours, reference = cloud_to_array(msg), per_field_copy(msg)
        np.testing.assert_array_equal(ours, reference)
        ours_ms = _median_ms(lambda: cloud_to_array(msg), repeats)
        reference_ms = _median_ms(lambda: per_field_copy(msg), repeats)
        rows.append({"layout": name, "points": int(ours.shape[0]), "ours_ms": ours_ms, "per_field_ms": reference_ms,
                     "speedup": reference_ms / ours_ms})
    return rows


def format_table(rows: list[dict]) -> str:
    lines = [f"{'layout':58s} {'points':>7s} {'ours ms':>8s} {'per-field ms':>12s} {'speedup':>8s}"]
    lines += [f"{r['layout']:58s} {r['points']:7d} {r['ours_ms']:8.3f} {r['per_field_ms']:12.3f} {r['speedup']:7.1f}x"
              for r in rows]
    return "\n".join(lines)


def main(argv=None) -> int:
    """Exit codes: training.cli (0 done, 2 bad input, 1 failure while running)."""
    from training.cli import run_main

    return run_main(_main, argv)


def _main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sweep", type=Path, default=DEFAULT_SWEEP, help="a nuScenes .pcd.bin (float32 x 5)")
    parser.add_argument("--repeats", type=int, default=50, help="timed calls per reader and layout")
    args = parser.parse_args(argv)
    if not args.sweep.exists():
        parser.error(f"sweep not found: {args.sweep}")
    print(format_table(run(args.sweep, args.repeats)))


if __name__ == "__main__":
    raise SystemExit(main())
