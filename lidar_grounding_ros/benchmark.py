"""The model rows of ``training.benchmark`` plus the ROS side: the grounder node and PointCloud2 conversion.

    python -m lidar_grounding_ros.benchmark --node runs/mssg/model --json bench.json
    python -m lidar_grounding_ros.benchmark --configs mssg_lite_talk2car.yaml --node RUN/model --node-duration 600
    python -m lidar_grounding_ros.benchmark --pointcloud2 --json bench.json

Takes every flag of ``python -m training.benchmark`` (``--configs``, ``--checkpoints``, ``--runs``,
``--warmup``, ``--threads``, ``--backends``, ``--json``) and times those rows first, the same way; then
``--pointcloud2`` compares PointCloud2 -> numpy against the per-field copy
(``lidar_grounding_ros.benchmark_pc2``, under ``pointcloud2``) and ``--node MODEL_DIR`` runs the
grounder node on that checkpoint and reports end-to-end latency, node overhead, delivery and RSS at
10 and 20 Hz (``lidar_grounding_ros.benchmark_node``, under ``node``). The JSON is
``{machine, rows, ratios[, pointcloud2, node]}``.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

from training import benchmark as model_benchmark
from training.cli import run_main


def build_parser():
    p = model_benchmark.build_parser(prog="python -m lidar_grounding_ros.benchmark", description=__doc__,
                                     json_help="write {machine, rows, ratios[, pointcloud2, node]} here")
    p.add_argument("--node", type=Path, metavar="MODEL_DIR",
                   help="also run the grounder node on this checkpoint and report end-to-end latency, node overhead, "
                        "delivery and RSS at 10 and 20 Hz (lidar_grounding_ros.benchmark_node) under 'node'")
    p.add_argument("--node-duration", type=float, default=20.0, help="seconds of replay per rate for --node "
                                                                     "(600 for the 10-minute soak)")
    p.add_argument("--pointcloud2", action="store_true",
                   help="also compare PointCloud2 -> numpy against the per-field copy (under 'pointcloud2')")
    return p


def _main(argv=None) -> int:
    from lidar_grounding_ros import benchmark_node, benchmark_pc2

    parser = build_parser()
    args = parser.parse_args(argv)
    if args.node is not None and not (args.node / "config.json").is_file():
        raise FileNotFoundError(f"--node {args.node}: not a checkpoint directory (no config.json)")
    if args.node_duration <= 0:
        parser.error("--node-duration must be > 0")
    result = model_benchmark.run_rows(args, parser)
    if args.pointcloud2:
        result["pointcloud2"] = benchmark_pc2.run()
        print(benchmark_pc2.format_table(result["pointcloud2"]))
    if args.node:
        result["node"] = benchmark_node.run(args.node, duration_s=args.node_duration, threads=args.threads)
        print(benchmark_node.format_table(result["node"]))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))
    return 0


def main(argv=None) -> int:
    """Exit codes: training.cli (0 done, 2 bad input, 1 failure while running)."""
    return run_main(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
