"""Inference latency on a real nuScenes sweep, one row per config, printed as a table and saved as JSON.

    python -m training.benchmark --json bench.json
    python -m training.benchmark --configs mssg_lite_talk2car.yaml mssg_talk2car.yaml --runs 30 --json bench.json
    python -m training.benchmark --configs mssg_sim.yaml gbd_gru_sim.yaml --json bench.json   # + ratios.mssg_over_gbd

Each row runs in its own subprocess (so peak RSS is that model's, not the sum), with 2 threads, on the
34,688-point LIDAR_TOP sweep in ../shared/data/nuscenes_samples (override with LIDAR_GROUNDING_SAMPLES).
Timed: what the node does per cloud -- the front-camera filter (when the config has it) and
`model.predict` for one command, with the real CAM_FRONT image and its calibration for configs with an
image branch (`model.image_encoder`; the JPEG is decoded once, outside the timing) -- after warm-up. Weights are random unless --checkpoints is given:
latency does not depend on the weights. GBD rows time detector + RoI pooling + matching end to end;
``ratios.mssg_over_gbd`` = MSSG / GBD latency of the first MSSG and GBD rows with the same point encoder.
The grounder node and PointCloud2 benchmarks: ``python -m lidar_grounding_ros.benchmark --node MODEL_DIR``
/ ``--pointcloud2`` (the same flags, plus those).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DEFAULT_SAMPLES = REPO.parent / "shared" / "data" / "nuscenes_samples"
SWEEP = "n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin"
INFO = "demo_n015-2018-07-24-11-22-45+0800_info.json"
DEFAULT_CONFIGS = ["mssg_lite_talk2car.yaml", "mssg_talk2car.yaml"]
COMMAND = "park behind the white truck on the right"


def samples_dir() -> Path:
    path = Path(os.environ.get("LIDAR_GROUNDING_SAMPLES", DEFAULT_SAMPLES))
    if not (path / SWEEP).is_file():
        raise FileNotFoundError(f"benchmark sweep {path / SWEEP} not found: set LIDAR_GROUNDING_SAMPLES to the folder "
                                f"holding {SWEEP} and {INFO}")
    return path


def load_real_frame(path: Path) -> dict:
    """The real sweep (N x 5), its CAM_FRONT calibration from the mmdet3d info JSON and the image path."""
    points = np.fromfile(path / SWEEP, dtype=np.float32).reshape(-1, 5)
    info = json.loads((path / INFO).read_text())["data_list"][0]["images"]["CAM_FRONT"]
    return {"points": points, "lidar2cam": np.asarray(info["lidar2cam"], dtype=np.float64),
            "intrinsic": np.asarray(info["cam2img"], dtype=np.float64)[:3, :3], "width": 1600, "height": 900,
            "image_path": path / info["img_path"]}


def load_real_image(frame: dict) -> dict:
    """GroundingSample image fields for the real frame: uint8 RGB CAM_FRONT, intrinsics, LiDAR -> camera."""
    from PIL import Image

    with Image.open(frame["image_path"]) as image:
        rgb = np.asarray(image.convert("RGB"))
    if rgb.shape != (frame["height"], frame["width"], 3):
        raise ValueError(f"{frame['image_path']} is {rgb.shape}, expected {(frame['height'], frame['width'], 3)}")
    return {"image": rgb, "cam_intrinsic": frame["intrinsic"], "lidar2cam": frame["lidar2cam"]}


def time_one(config_name: str, checkpoint: str | None, runs: int, warmup: int, threads: int) -> dict:
    """Body of one row (runs inside its own subprocess)."""
    import torch

    from models.checkpoint import load_model
    from training.checkpoint import build_model
    from training.config import load_config
    from models.inputs import front_camera_mask
    from models.inputs import GroundingSample, collate

    torch.set_num_threads(threads)
    frame = load_real_frame(samples_dir())
    if checkpoint:
        model = load_model(checkpoint)
        config = json.loads((Path(checkpoint) / "config.json").read_text())
    else:
        config = load_config(config_name)
        model = build_model(config).eval()
    use_filter = bool(config.get("data", {}).get("front_camera_filter", True))
    model_cfg = config.get("model", {})
    point_encoder = (model_cfg.get("detector") or model_cfg).get("point_encoder")  # GBD: its detector's
    image_inputs = load_real_image(frame) if config["model"].get("image_encoder") is not None else {}

    def frame_once():
        points = frame["points"]
        if use_filter:
            points = points[front_camera_mask(points, frame["lidar2cam"], frame["intrinsic"],
                                              (frame["width"], frame["height"]))]
        sample = GroundingSample(command_token="bench", command=COMMAND, points=points, **image_inputs)
        return model.predict(collate([sample]))

    with torch.inference_mode():
        for _ in range(warmup):
            frame_once()
        times = []
        for _ in range(runs):
            t0 = time.perf_counter()
            frame_once()
            times.append((time.perf_counter() - t0) * 1000.0)
    return {"name": Path(config_name).stem if not checkpoint else Path(checkpoint).parent.name,
            "ms_median": float(np.median(times)), "ms_p90": float(np.percentile(times, 90)),
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
            "points": int(frame["points"].shape[0]), "front_camera_filter": use_filter, "image": bool(image_inputs),
            "runs": runs, "model_type": model_cfg.get("type", "mssg"), "point_encoder": point_encoder}


def machine_info(threads: int) -> dict:
    import torch

    return {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(), "threads": threads, "python": platform.python_version(),
            "torch": torch.__version__}


def format_table(rows: list[dict]) -> str:
    head = f"{'name':<28} {'ms_median':>10} {'ms_p90':>9} {'peak_rss_mb':>12} {'points':>8}"
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(f"{r['name']:<28} {r['ms_median']:>10.1f} {r['ms_p90']:>9.1f} {r['peak_rss_mb']:>12.0f} "
                     f"{r['points']:>8d}")
    return "\n".join(lines)


def build_parser(prog: str = "python -m training.benchmark", description: str = __doc__,
                 json_help: str = "write {machine, rows, ratios} here") -> argparse.ArgumentParser:
    """The model-row flags; ``python -m lidar_grounding_ros.benchmark`` adds its node and PointCloud2 ones."""
    p = argparse.ArgumentParser(prog=prog, description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--configs", nargs="+", default=DEFAULT_CONFIGS, help="config names or paths (one row each)")
    p.add_argument("--checkpoints", nargs="*", default=[], help="checkpoint dirs to time as extra rows")
    p.add_argument("--runs", type=int, default=20, help="timed runs per row (>= 20)")
    p.add_argument("--warmup", type=int, default=3, help="untimed warm-up runs")
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    p.add_argument("--json", type=Path, help=json_help)
    return p


def run_rows(args, parser: argparse.ArgumentParser) -> dict:
    """Time every config and checkpoint of ``args`` (one subprocess each), print the table and return
    ``{machine, rows, ratios}``."""
    if args.runs < 20:
        parser.error("--runs must be >= 20")
    env = dict(os.environ, OMP_NUM_THREADS=str(args.threads), MKL_NUM_THREADS=str(args.threads),
               HF_HUB_OFFLINE="1")
    rows = []
    for config, checkpoint in [(c, "") for c in args.configs] + [("", c) for c in args.checkpoints]:
        out = subprocess.run([sys.executable, "-m", "training.benchmark", "--runs", str(args.runs), "--warmup",
                              str(args.warmup), "--threads", str(args.threads), "--_row", config, checkpoint],
                             check=True, capture_output=True, text=True, env=env)
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
        print(format_table(rows[-1:]).splitlines()[-1], file=sys.stderr)
    by_name = {r["name"]: r["ms_median"] for r in rows}
    ratios = {}
    names = list(by_name)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            ratios[f"{a}_over_{b}"] = by_name[a] / by_name[b]
    # the paper's claim (single shot is cheaper than detect-then-match): first MSSG / GBD pair on one point encoder
    pair = next(((m, g) for m in rows for g in rows if m.get("model_type") == "mssg" and g.get("model_type") == "gbd"
                 and m.get("point_encoder") == g.get("point_encoder")), None)
    if pair:
        ratios["mssg_over_gbd"] = pair[0]["ms_median"] / pair[1]["ms_median"]
    result = {"machine": machine_info(args.threads), "rows": rows, "ratios": ratios}
    print(format_table(rows))
    for k, v in ratios.items():
        print(f"{k}: {v:.3f}")
    return result


def main(argv=None) -> int:
    """Exit codes: training.cli (0 done, 2 bad input, 1 failure while running)."""
    from training.cli import run_main

    return run_main(_main, argv)


def _main(argv=None) -> int:
    p = build_parser()
    p.add_argument("--_row", nargs=2, metavar=("CONFIG", "CHECKPOINT"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args._row:
        config, checkpoint = args._row
        print(json.dumps(time_one(config, checkpoint or None, args.runs, args.warmup, args.threads)))
        return 0
    result = run_rows(args, p)
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
