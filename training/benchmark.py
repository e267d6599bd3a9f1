"""Inference latency on a real nuScenes sweep, one row per (config, backend), printed as a table and saved as JSON.

    python -m training.benchmark --json bench.json
    python -m training.benchmark --configs mssg_lite_talk2car.yaml mssg_talk2car.yaml --runs 30 --json bench.json
    python -m training.benchmark --configs mssg_sim.yaml gbd_gru_sim.yaml --json bench.json   # + ratios.mssg_over_gbd
    python -m training.benchmark --configs mssg_lite_talk2car.yaml mssg_sim.yaml \
        --backends torch onnxruntime openvino --json bench.json

Backends (``--backends``, models.backends): ``torch`` eager, and ``onnxruntime`` / ``openvino`` on the config's
export (models.export, written once per config into a temporary folder by its own subprocess, so a row's peak RSS
is the exported runtime's, not the exporter's). A config a backend cannot run (VoxelNet, GBD, the image branch)
gets no row for it and a note under ``skipped``. Each row has ``backend``, ``gflop`` (the per-cloud model work
with the command's text features cached, counted with torch's FlopCounterMode on the real frame, model only;
``gflop_text`` the text encoder's, once per command), ``text_ms`` (the text encoder, once per command) and
``ms_median_text_per_cloud`` (the text encoder run again for every cloud, as before the text cache). The JSON's
``machine.matmul_gflops`` is a 2048x2048 fp32 matmul on the same threads (``training.machine.matmul_gflops``, the
median of 10), measured in the same run before the rows (``machine.matmul_gflops_after``: after them), so
``pct_of_matmul`` = gflop / s / matmul_gflops compares rows across machines and load.

Each row runs in its own subprocess (so peak RSS is that model's, not the sum), with 2 threads, on the
34,688-point LIDAR_TOP sweep in ../shared/data/nuscenes_samples (override with LIDAR_GROUNDING_SAMPLES).
Timed: what the node does per cloud -- the front-camera filter (when the config has it), painting (with
``data.paint_points``) and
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


def _model_and_config(config_name: str, checkpoint: str | None):
    from models.checkpoint import load_model
    from training.checkpoint import build_model
    from training.config import load_config

    if checkpoint:
        return load_model(checkpoint), json.loads((Path(checkpoint) / "config.json").read_text())
    config = load_config(config_name)
    return build_model(config).eval(), config


def row_name(config_name: str, checkpoint: str | None) -> str:
    return Path(config_name).stem if not checkpoint else Path(checkpoint).parent.name


def _frame_points(frame: dict, config: dict, image: np.ndarray | None = None) -> np.ndarray:
    """The real sweep as the node gives it to the model: the front-camera filter, and with ``data.paint_points``
    the colours of the real CAM_FRONT image (``image``, decoded once by the caller as the node's Image arrives
    decoded; read here when not given)."""
    from models.inputs import front_camera_mask, paint_points

    points = frame["points"]
    data_cfg = config.get("data", {})
    if bool(data_cfg.get("front_camera_filter", True)):
        points = points[front_camera_mask(points, frame["lidar2cam"], frame["intrinsic"],
                                          (frame["width"], frame["height"]))]
    if bool(data_cfg.get("paint_points", False)):
        image = load_real_image(frame)["image"] if image is None else image
        points = paint_points(points, image, frame["lidar2cam"], frame["intrinsic"], (frame["width"], frame["height"]))
    return points


def count_gflop(model, config: dict, frame: dict, image_inputs: dict) -> dict:
    """Per-cloud model work (text features cached) and the text encoder's, in GFLOP (FlopCounterMode, model only)."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from models.inputs import GroundingSample, collate

    batch = collate([GroundingSample(command_token="bench", command=COMMAND, points=_frame_points(frame, config),
                                     **image_inputs)])
    with torch.inference_mode():
        if not hasattr(model, "encode_text"):  # GBD: no separate text part
            with FlopCounterMode(display=False) as counter:
                model.predict(batch)
            return {"gflop": counter.get_total_flops() / 1e9, "gflop_text": None}
        with FlopCounterMode(display=False) as counter:
            text = model.encode_text(batch["commands"])
        gflop_text = counter.get_total_flops() / 1e9
        with FlopCounterMode(display=False) as counter:
            model(batch, text)
    return {"gflop": counter.get_total_flops() / 1e9, "gflop_text": gflop_text}


def prepare(config_name: str, checkpoint: str | None, backends: list[str], out_dir: str, threads: int) -> dict:
    """Body of a config's preparation subprocess: count its GFLOP and export it for the exported backends.
    Returns ``{gflop, gflop_text, exports: {backend: folder}, skipped: {backend: reason}}``."""
    import torch

    from models.export import ExportError, convert_to_openvino, export_model

    torch.set_num_threads(threads)
    model, config = _model_and_config(config_name, checkpoint)
    frame = load_real_frame(samples_dir())
    image_inputs = load_real_image(frame) if config["model"].get("image_encoder") is not None else {}
    result = {**count_gflop(model, config, frame, image_inputs), "exports": {}, "skipped": {}}
    wanted = [b for b in backends if b != "torch"]
    if not wanted:
        return result
    onnx_dir = Path(out_dir) / "onnx"
    try:
        export_model(model, config, onnx_dir, "onnx", {"checkpoint": checkpoint, "config": config_name})
    except ExportError as e:
        result["skipped"] = {b: str(e) for b in wanted}
        return result
    if "onnxruntime" in wanted:
        result["exports"]["onnxruntime"] = str(onnx_dir)
    if "openvino" in wanted:
        result["exports"]["openvino"] = str(convert_to_openvino(onnx_dir, Path(out_dir) / "openvino"))
    return result


def time_one(config_name: str, checkpoint: str | None, runs: int, warmup: int, threads: int, backend: str = "torch",
             exported: str | None = None) -> dict:
    """Body of one row (runs inside its own subprocess): ``backend`` on the model, or on its export folder."""
    import torch

    from models.backends import EXPORTED_BACKENDS, TorchBackend
    from models.inputs import GroundingSample, collate

    torch.set_num_threads(threads)
    frame = load_real_frame(samples_dir())
    if backend == "torch":
        model, config = _model_and_config(config_name, checkpoint)
        runner = TorchBackend(model, config) if hasattr(model, "encode_text") else None  # GBD: predict only
    else:
        runner = EXPORTED_BACKENDS[backend](exported, threads=threads)
        model, config = runner, runner.config
    use_filter = bool(config.get("data", {}).get("front_camera_filter", True))
    model_cfg = config.get("model", {})
    point_encoder = (model_cfg.get("detector") or model_cfg).get("point_encoder")  # GBD: its detector's
    painting = bool(config.get("data", {}).get("paint_points"))
    camera = load_real_image(frame) if config["model"].get("image_encoder") is not None or painting else {}
    image_inputs = camera if config["model"].get("image_encoder") is not None else {}
    paint_image = camera["image"] if painting else None

    text = runner.encode_text([COMMAND]) if runner is not None else None

    def frame_once(cached: bool = True):
        """What the node does per cloud: the front-camera filter, the batch, the head maps (text features cached
        when the command arrived; ``cached=False``: encoded again, as before the cache) and the shared decode."""
        sample = GroundingSample(command_token="bench", command=COMMAND,
                                 points=_frame_points(frame, config, paint_image), **image_inputs)
        batch = collate([sample])
        if runner is None:
            return model.predict(batch)
        features = text if cached else runner.encode_text(batch["commands"])
        return runner.coder.decode_grounding(runner.head_maps(batch, features))

    def timed(fn, n: int) -> list[float]:
        times = []
        for _ in range(n):
            t0 = time.perf_counter()
            fn()
            times.append((time.perf_counter() - t0) * 1000.0)
        return times

    with torch.inference_mode():
        for _ in range(warmup):
            frame_once()
        times = timed(frame_once, runs)
        extra = {}
        if runner is not None:
            extra = {"ms_median_text_per_cloud": float(np.median(timed(lambda: frame_once(cached=False), runs))),
                     "text_ms": float(np.median(timed(lambda: runner.encode_text([COMMAND]), runs)))}
    return {"name": row_name(config_name, checkpoint), "backend": backend,
            "ms_median": float(np.median(times)), "ms_p90": float(np.percentile(times, 90)),
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
            "points": int(frame["points"].shape[0]), "front_camera_filter": use_filter, "image": bool(image_inputs),
            "runs": runs, "model_type": model_cfg.get("type", "mssg"), "point_encoder": point_encoder,
            "load_average_1min": _load_average(), **extra}


def _load_average():
    """The machine's 1-minute load average after the row (rows run one after another: on a shared machine the
    load may differ between them)."""
    try:
        return float(os.getloadavg()[0])
    except OSError:
        return None


def machine_info(threads: int) -> dict:
    import torch

    info = {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(), "threads": threads, "python": platform.python_version(),
            "torch": torch.__version__}
    try:
        info["load_average"] = list(os.getloadavg())  # a shared machine's load, at the start of the run
    except OSError:
        pass
    for module in ("onnxruntime", "openvino"):
        try:
            info[module] = __import__(module).__version__
        except ImportError:
            pass
    return info


def format_table(rows: list[dict]) -> str:
    head = (f"{'name':<28} {'backend':<12} {'ms_median':>10} {'ms_p90':>9} {'peak_rss_mb':>12} {'gflop':>7} "
            f"{'%matmul':>8} {'points':>8}")
    lines = [head, "-" * len(head)]
    for r in rows:
        gflop = f"{r['gflop']:>7.2f}" if r.get("gflop") is not None else f"{'':>7}"
        pct = f"{r['pct_of_matmul']:>8.1f}" if r.get("pct_of_matmul") is not None else f"{'':>8}"
        lines.append(f"{r['name']:<28} {r.get('backend', 'torch'):<12} {r['ms_median']:>10.1f} {r['ms_p90']:>9.1f} "
                     f"{r['peak_rss_mb']:>12.0f} {gflop} {pct} {r['points']:>8d}")
    return "\n".join(lines)


def combine_rounds(rows: list[dict]) -> dict:
    """One row from the rounds of one (config, backend): median of the per-round medians and p90s, the largest
    RSS, each round's median kept in ``ms_median_rounds``."""
    out = dict(rows[len(rows) // 2])
    out["ms_median"] = float(np.median([r["ms_median"] for r in rows]))
    out["ms_p90"] = float(np.median([r["ms_p90"] for r in rows]))
    out["peak_rss_mb"] = max(r["peak_rss_mb"] for r in rows)
    out["ms_median_rounds"] = [r["ms_median"] for r in rows]
    return out


def build_parser(prog: str = "python -m training.benchmark", description: str = __doc__,
                 json_help: str = "write {machine, rows, ratios} here") -> argparse.ArgumentParser:
    """The model-row flags; ``python -m lidar_grounding_ros.benchmark`` adds its node and PointCloud2 ones."""
    p = argparse.ArgumentParser(prog=prog, description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--configs", nargs="+", default=DEFAULT_CONFIGS, help="config names or paths (one row each)")
    p.add_argument("--checkpoints", nargs="*", default=[], help="checkpoint dirs to time as extra rows")
    p.add_argument("--runs", type=int, default=20, help="timed runs per row (>= 20)")
    p.add_argument("--warmup", type=int, default=3, help="untimed warm-up runs")
    p.add_argument("--threads", type=int, default=2, help="CPU threads of every backend")
    p.add_argument("--backends", nargs="+", default=["torch"], choices=["torch", "onnxruntime", "openvino"],
                   help="one row per config and backend (onnxruntime / openvino: the config's export)")
    p.add_argument("--rounds", type=int, default=1,
                   help="time each config's backends this many times, interleaved (torch, onnxruntime, openvino, "
                        "torch, ...): a row's ms_median is the median of its rounds and each ratio the median of the "
                        "per-round ratios, so a machine whose speed drifts during the run shifts both sides alike")
    p.add_argument("--json", type=Path, help=json_help)
    return p


def _child(args_list: list[str], env: dict) -> dict:
    out = subprocess.run([sys.executable, "-m", "training.benchmark", *args_list], capture_output=True, text=True,
                         env=env)
    if out.returncode != 0:
        raise RuntimeError(f"benchmark child {' '.join(args_list)} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def run_rows(args, parser: argparse.ArgumentParser) -> dict:
    """Time every (config or checkpoint, backend) of ``args`` (one subprocess each, after one preparation
    subprocess per config: GFLOP and exports), print the table and return ``{machine, rows, ratios, skipped}``."""
    import tempfile

    if args.runs < 20:
        parser.error("--runs must be >= 20")
    rounds = int(getattr(args, "rounds", 1))
    if rounds < 1:
        parser.error("--rounds must be >= 1")
    env = dict(os.environ, OMP_NUM_THREADS=str(args.threads), MKL_NUM_THREADS=str(args.threads),
               HF_HUB_OFFLINE="1")
    common = ["--runs", str(args.runs), "--warmup", str(args.warmup), "--threads", str(args.threads)]
    backends = list(dict.fromkeys(args.backends))
    machine = machine_info(args.threads)
    machine["matmul_gflops"] = _child([*common, "--_matmul"], env)["gflops"]
    rows, skipped = [], []
    with tempfile.TemporaryDirectory(prefix="benchmark-exports-") as scratch:
        for k, (config, checkpoint) in enumerate([(c, "") for c in args.configs] + [("", c) for c in args.checkpoints]):
            name = row_name(config, checkpoint or None)
            prepared = _child([*common, "--_prepare", config, checkpoint, str(Path(scratch) / str(k)), *backends], env)
            for backend in backends:
                if backend in prepared["skipped"]:
                    skipped.append({"name": name, "backend": backend, "reason": prepared["skipped"][backend]})
                    print(f"{name} / {backend}: skipped: {prepared['skipped'][backend]}", file=sys.stderr)
            timed = [b for b in backends if b not in prepared["skipped"]]
            per_round = {b: [] for b in timed}
            for _ in range(rounds):
                for backend in timed:
                    row = _child([*common, "--_row", config, checkpoint, backend,
                                  prepared["exports"].get(backend, "")], env)
                    per_round[backend].append(row)
                    print(f"{name} / {backend}: {row['ms_median']:.1f} ms", file=sys.stderr)
            for backend in timed:
                row = combine_rounds(per_round[backend])
                row["gflop"], row["gflop_text"] = prepared["gflop"], prepared["gflop_text"]
                row["pct_of_matmul"] = 100.0 * row["gflop"] / (row["ms_median"] / 1e3) / machine["matmul_gflops"]
                rows.append(row)
                print(format_table(rows[-1:]).splitlines()[-1], file=sys.stderr)
    machine["matmul_gflops_after"] = _child([*common, "--_matmul"], env)["gflops"]
    ratios, ratio_rounds = {}, {}
    torch_rows = {r["name"]: r for r in rows if r["backend"] == "torch"}
    names = list(torch_rows)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            ratios[f"{a}_over_{b}"] = torch_rows[a]["ms_median"] / torch_rows[b]["ms_median"]
    for r in rows:  # each exported backend against torch eager on the same config, round by round
        if r["backend"] != "torch" and r["name"] in torch_rows:
            key = f"{r['name']}_{r['backend']}_over_torch"
            base = torch_rows[r["name"]]["ms_median_rounds"]
            ratio_rounds[key] = [a / b for a, b in zip(r["ms_median_rounds"], base)]
            ratios[key] = float(np.median(ratio_rounds[key]))
    # the paper's claim (single shot is cheaper than detect-then-match): first MSSG / GBD pair on one point encoder
    pair = next(((m, g) for m in rows for g in rows if m.get("model_type") == "mssg" and g.get("model_type") == "gbd"
                 and m.get("point_encoder") == g.get("point_encoder") and m["backend"] == g["backend"] == "torch"),
                None)
    if pair:
        ratios["mssg_over_gbd"] = pair[0]["ms_median"] / pair[1]["ms_median"]
    result = {"machine": machine, "rows": rows, "ratios": ratios, "skipped": skipped, "rounds": rounds}
    if rounds > 1:
        result["ratio_rounds"] = ratio_rounds
    print(format_table(rows))
    print(f"matmul 2048^2 fp32, {args.threads} threads: {machine['matmul_gflops']:.1f} GFLOP/s before the rows, "
          f"{machine['matmul_gflops_after']:.1f} after")
    for k, v in ratios.items():
        print(f"{k}: {v:.3f}")
    for s in skipped:
        print(f"skipped {s['name']} / {s['backend']}: {s['reason']}")
    return result


def main(argv=None) -> int:
    """Exit codes: training.cli (0 done, 2 bad input, 1 failure while running)."""
    from training.cli import run_main

    return run_main(_main, argv)


def _main(argv=None) -> int:
    p = build_parser()
    p.add_argument("--_row", nargs=4, metavar=("CONFIG", "CHECKPOINT", "BACKEND", "EXPORTED"), help=argparse.SUPPRESS)
    p.add_argument("--_prepare", nargs="+", metavar="CONFIG CHECKPOINT OUT_DIR BACKEND", help=argparse.SUPPRESS)
    p.add_argument("--_matmul", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args._matmul:
        from training.machine import matmul_gflops
        print(json.dumps({"gflops": matmul_gflops(threads=args.threads, statistic="median", warmups=3)}))
        return 0
    if args._prepare:
        config, checkpoint, out_dir, *backends = args._prepare
        print(json.dumps(prepare(config, checkpoint or None, backends, out_dir, args.threads)))
        return 0
    if args._row:
        config, checkpoint, backend, exported = args._row
        print(json.dumps(time_one(config, checkpoint or None, args.runs, args.warmup, args.threads, backend,
                                  exported or None)))
        return 0
    result = run_rows(args, p)
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
