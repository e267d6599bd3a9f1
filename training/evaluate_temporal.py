"""The temporal grounding benchmark: does a standing command keep its object over the following keyframes?

    python -m training.evaluate_temporal --checkpoint RUN/model --dataroot D [--version V] --split val
        [--commands F] [--frames 6] [--track on|off|both] [--no-ego-motion] [--json OUT]
        [--predictions-out P.json] [--frames-out FRAMES.json] [--limit N]
    python -m training.evaluate_temporal --predictions P.json --annotations FRAMES.json [--json OUT]

For each command: its keyframe and the next ``--frames`` keyframes of its scene where the referred instance is
annotated and its centre projects into CAM_FRONT (offset k = the k-th such frame; ``training.data.temporal``).
The model grounds the command on every keyframe from the command's to its last evaluated one (also the
keyframes in between where the object is hidden, as a node sees every cloud), with the tracker of
``models.tracking`` (``--track on``: the previous box, moved by the ego motion from the ego poses, is a prior on
the heatmap; ``off``: every frame a fresh argmax, the single-frame evaluation). ``--track both`` runs the model
once per frame and decodes it both ways, side by side in one run; the JSON is then ``{"track": "both", "on":
RESULT, "off": RESULT}`` and ``--predictions-out P.json`` writes ``P.track_on.json`` and ``P.track_off.json``.

RESULT (``training.temporal_metrics``): ``bev_ap`` / ``3d_ap`` ``{"A", "B"}`` over all frames, ``switch_rate``,
``track_rate`` (fractions), ``per_offset`` ``{"0": {"count", "bev_ap", "3d_ap"}, ...}``, ``later`` (offsets >= 1),
``num_commands``, ``num_frames``, ``per_command``. Predictions are keyed by (``command_token``,
``sample_token``) and also carry ``offset`` (null on a hidden keyframe) and ``mode`` (fresh, tracked,
reacquired). ``--frames-out`` writes the per-frame GT (the format of ``training.annotations --frames-out``).
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from dataclasses import replace
from pathlib import Path
from typing import Optional

import numpy as np

from training.metrics import write_json

log = logging.getLogger("training.evaluate_temporal")


def build_parser() -> argparse.ArgumentParser:
    from models.tracking import TrackParams
    from training.data.temporal import DEFAULT_FRAMES

    defaults = TrackParams()
    parser = argparse.ArgumentParser(prog="python -m training.evaluate_temporal", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    files = parser.add_argument_group("score a predictions file")
    files.add_argument("--predictions", metavar="P.json", help="JSON list of {command_token, sample_token, center, "
                                                               "size, yaw, score} (each keyframe's LiDAR frame)")
    files.add_argument("--annotations", metavar="FRAMES.json",
                       help="per-frame GT from training.annotations --frames-out (or this tool's --frames-out)")
    ckpt = parser.add_argument_group("run a checkpoint on a dataroot split")
    ckpt.add_argument("--checkpoint", metavar="MODEL_DIR", help="checkpoint directory (config.json + model.safetensors)")
    ckpt.add_argument("--dataroot", help="nuScenes-format dataroot")
    ckpt.add_argument("--version", help="dataset version (default: the single v1.0-* folder in the dataroot)")
    ckpt.add_argument("--split", default="val", help="command split (as training.evaluate)")
    ckpt.add_argument("--commands", metavar="F", help="another Talk2Car-format command file on the same dataroot")
    ckpt.add_argument("--frames", type=int, default=DEFAULT_FRAMES,
                      help=f"later keyframes per command (default {DEFAULT_FRAMES})")
    ckpt.add_argument("--track", choices=("on", "off", "both"), default="on",
                      help="tracking prior on, off (fresh argmax per frame), or both side by side (default on)")
    ckpt.add_argument("--track-radius-m", type=float, default=defaults.radius_m, help="prior sigma at dt = 0 (m)")
    ckpt.add_argument("--track-weight", type=float, default=defaults.weight, help="prior logit bonus at the centre")
    ckpt.add_argument("--reacquire-score", type=float, default=defaults.reacquire_score,
                      help="re-acquire when the tracked cell's own probability falls below this")
    ckpt.add_argument("--no-ego-motion", action="store_true",
                      help="ignore the ego poses: the prior stays in the sensor frame (wider), as a node without odom")
    ckpt.add_argument("--predictions-out", metavar="P.json", help="also write the predictions")
    ckpt.add_argument("--frames-out", metavar="FRAMES.json", help="also write the per-frame GT")
    ckpt.add_argument("--batch-size", type=int, default=4, help="commands per forward pass")
    ckpt.add_argument("--device", default="cpu", help="cpu, cuda, cuda:1")
    ckpt.add_argument("--limit", type=int, help="only the first N commands")
    parser.add_argument("--json", metavar="OUT.json", help="write the result JSON")
    return parser


def frame_sample(dataset, command, frame):
    """The model input for one command on one keyframe of its sequence (the loader's preprocessing, no
    augmentation; the image too when the dataset loads images)."""
    from models.inputs import GroundingSample
    from training.data.nuscenes import read_image

    key = dataset.keyframe_of_sample(frame.sample_token)
    image = read_image(key.image_path, key.cam_token) if dataset.load_image else None
    return GroundingSample(command_token=command.command_token, command=command.command,
                           points=dataset.points_of(key), category=command.category, tags=list(command.tags),
                           sample_token=key.sample_token, lidar_token=key.lidar_token, cam_token=key.cam_token,
                           timestamp=key.timestamp, image=image, cam_intrinsic=key.cam_intrinsic.copy(),
                           lidar2cam=key.lidar2cam.copy(), aug=np.eye(4))


def predict_temporal(model, dataset, commands, modes: dict, batch_size: int = 4, device: str = "cpu",
                     ego_motion: bool = True, progress: bool = True) -> dict:
    """Ground each command along its sequence; ``modes`` = {name: TrackParams or None (no tracking)}.
    Returns {name: [prediction records]}; the model runs once per (command, keyframe) for all modes."""
    import torch
    from tqdm import tqdm

    from models.inputs import collate
    from models.tracking import FRESH, Tracker, supports_tracking
    from training.inference import box_record

    if any(p is not None for p in modes.values()) and not supports_tracking(model):
        raise ValueError(f"tracking needs a heatmap grounding model (MSSG); {type(model).__name__} has none: "
                         "use --track off")
    coder = getattr(model, "coder", None)
    direct = not supports_tracking(model)  # e.g. GBD: its own predict, no maps
    out = {name: [] for name in modes}
    model.eval()
    total = sum(len(c.sequence) for c in commands)
    with torch.inference_mode(), tqdm(total=total, desc="temporal", unit="frame", disable=not progress,
                                      leave=False) as bar:
        for start in range(0, len(commands), batch_size):
            chunk = commands[start:start + batch_size]
            trackers = {name: [Tracker(coder, params) if params is not None else None for _ in chunk]
                        for name, params in modes.items()}
            for step in range(max(len(c.sequence) for c in chunk)):
                active = [j for j, c in enumerate(chunk) if step < len(c.sequence)]
                samples = [frame_sample(dataset, chunk[j], chunk[j].sequence[step]) for j in active]
                batch = collate(samples, device=device)
                if direct:
                    predicted = model.predict(batch)
                else:
                    maps = model(batch)
                for b, j in enumerate(active):
                    command, frame = chunk[j], chunk[j].sequence[step]
                    for name in modes:
                        tracker = trackers[name][j]
                        if direct:
                            box = predicted["boxes"][b].detach().cpu().numpy().astype(np.float64)
                            score, mode = float(predicted["scores"][b]), FRESH
                        elif tracker is None:
                            decoded = coder.decode_grounding({k: v[b:b + 1] for k, v in maps.items()})
                            box = decoded["boxes"][0].detach().cpu().numpy().astype(np.float64)
                            score, mode = float(decoded["scores"][0]), FRESH
                        else:
                            result = tracker.step({k: v[b:b + 1] for k, v in maps.items()}, frame.timestamp * 1000,
                                                  frame.pose if ego_motion else None)
                            box, score, mode = result.box, result.score, result.mode
                        record = box_record(command.command_token, box, score)
                        out[name].append({**record, "sample_token": frame.sample_token, "offset": frame.offset,
                                          "mode": mode})
                bar.update(len(active))
    return out


def _track_params(args):
    from models.tracking import TrackParams

    return replace(TrackParams(), radius_m=args.track_radius_m, weight=args.track_weight,
                   reacquire_score=args.reacquire_score)


def evaluate_checkpoint(args) -> dict:
    from models.checkpoint import load_model
    from training.data.builder import build_dataset
    from training.data.temporal import frames_json, temporal_commands
    from training.temporal_metrics import evaluate_temporal_predictions, format_temporal

    if args.frames < 0:
        raise ValueError(f"--frames must be >= 0, got {args.frames}")
    model = load_model(args.checkpoint, device=args.device)
    config = json.loads((Path(args.checkpoint) / "config.json").read_text())
    dataset = build_dataset(config, args.split, commands=args.commands, dataroot=args.dataroot, version=args.version)
    indices = list(range(len(dataset)))[:args.limit] if args.limit else None
    commands = temporal_commands(dataset, args.frames, indices)
    gt = frames_json(dataset, commands, args.frames)
    if args.frames_out:
        write_json(gt, args.frames_out)
    params = _track_params(args)
    modes = {"on": params, "off": None} if args.track == "both" else {args.track: params if args.track == "on" else None}
    predictions = predict_temporal(model, dataset, commands, modes, batch_size=args.batch_size, device=args.device,
                                   ego_motion=not args.no_ego_motion)
    results = {}
    for name, records in predictions.items():
        if args.predictions_out:
            path = Path(args.predictions_out)
            if args.track == "both":
                path = path.with_name(f"{path.stem}.track_{name}{path.suffix}")
            write_json(records, path)
            log.info("wrote %d predictions to %s", len(records), path)
        results[name] = evaluate_temporal_predictions(records, gt, prediction_source=f"track {name}")
    settings = {"split": args.split, "frames": args.frames, "ego_motion": not args.no_ego_motion,
                "track_params": {k: getattr(params, k) for k in ("radius_m", "weight", "reacquire_score")}}
    print(format_temporal({f"track {name}": results[name] for name in (("off", "on") if args.track == "both"
                                                                           else (args.track,))}))
    if args.track == "both":
        return {"track": "both", **settings, "on": results["on"], "off": results["off"]}
    return {"track": args.track, **settings, **results[args.track]}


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
    else:
        if args.predictions is None or args.annotations is None:
            parser.error("give --checkpoint MODEL_DIR --dataroot D, or both --predictions P.json and "
                         "--annotations FRAMES.json")
        from training.metrics import load_json, load_json_list
        from training.temporal_metrics import evaluate_temporal_predictions, format_temporal

        predictions = load_json_list(args.predictions, "predictions")
        gt = load_json(args.annotations, "per-frame GT")
        result = evaluate_temporal_predictions(predictions, gt, prediction_source=args.predictions,
                                               annotation_source=args.annotations)
        print(format_temporal({"predictions": result}))
    if args.json:
        write_json(result, args.json)
        log.info("wrote %s", args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
