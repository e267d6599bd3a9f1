"""The paper's Table 2 from training runs: BEV / 3D AP at @A and @B per method, plus ms/frame.

    python -m training.compare --runs runs/gbd_gru_sim runs/gbd_bert_sim runs/mssg_sim runs/mssg_pre_sim \
        --benchmark bench.json --out table.md

Each RUN is a ``training.train`` output folder. Its row is named from its config (``RUN/config.json``):
``model.type`` gbd -> GBD-GRU / GBD-BERT by text encoder; mssg -> MSSG, + "+Pre" when it was trained
``--init-from`` a checkpoint (``provenance.init_from``; not with ``--init-only image_branch``, a pre-trained
image encoder alone), + "+Img" with images (``data.load_image``), + "+Paint" with the camera's colour painted on
the points (``data.paint_points``, the main job's camera use).
The APs are the last val ``eval`` record of ``RUN/metrics.jsonl`` (the final val evaluation), or
``RUN/eval.json`` (a ``training.evaluate --json`` result) when the run has no eval record, or
``RUN/NAME`` with ``--eval NAME`` (e.g. every run evaluated on a held-out dataroot). ``--tag color``
adds BEV AP@A on the commands of that tag. ms/frame
is the ``ms_median`` of the ``--benchmark`` row named like the run's config or its folder.
Detector runs are not grounding methods and are left out (with a warning).

``--detectors DET_RUN...`` adds the paper's Table 4 (detection with and without image features and
augmentation): each detector run's ``RUN/detection.json`` (``training.detection_eval --json``), with the
Image column from ``model.image_encoder`` and the Aug column from ``data.augment`` in its config.

    python -m training.compare --runs ... --detectors runs/det_sim runs/det_noaug runs/det_img_sim runs/det_img_noaug
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

log = logging.getLogger("training.compare")

ROW_ORDER = ("GBD-GRU", "GBD-BERT", "MSSG", "MSSG+Img", "MSSG+Pre", "MSSG+Pre+Img", "MSSG+Paint", "MSSG+Pre+Paint")


def method_name(config: dict) -> str | None:
    """Table 2 row label of a run's config; None for runs that are not grounding methods."""
    model = config.get("model", {})
    kind = model.get("type", "mssg")
    if kind == "gbd":
        return f"GBD-{model.get('text_encoder', {}).get('type', '?').upper()}"
    if kind != "mssg":
        return None
    name = "MSSG"
    provenance = config.get("provenance", {})
    only = provenance.get("init_only")
    # "Pre" is the paper's detection pre-training of the point branch; a pre-trained image encoder alone is
    # part of "+Img" (the paper's ResNet-152 is always pre-trained)
    if provenance.get("init_from") and (not only or any(p.split(".")[0] != "image_branch" for p in only)):
        name += "+Pre"
    if config.get("data", {}).get("load_image"):
        name += "+Img"
    if config.get("data", {}).get("paint_points"):
        name += "+Paint"
    return name


def read_run(run: Path, eval_name: str | None = None) -> dict:
    """``{"name", "config_name", "run", "bev_ap", "3d_ap", "by_tag", "num_commands", "step"}`` of one run
    folder; with ``eval_name``, the APs are ``RUN/eval_name`` (a ``training.evaluate --json`` result)."""
    config_path = run / "config.json"
    if not config_path.is_file():
        raise FileNotFoundError(f"{run} is not a training run: {config_path} is missing")
    config = json.loads(config_path.read_text(encoding="utf-8"))
    result, step = None, None
    metrics = run / "metrics.jsonl"
    if eval_name is not None:
        path = run / eval_name
        if not path.is_file():
            raise FileNotFoundError(f"{run}: {path} is missing (write it with training.evaluate --checkpoint "
                                    f"{run}/model ... --json {path})")
        result = json.loads(path.read_text(encoding="utf-8"))
        if "bev_ap" not in result or "3d_ap" not in result:
            raise ValueError(f"{path} lacks bev_ap/3d_ap (not a training.evaluate --json result)")
    elif metrics.is_file():
        for n, line in enumerate(metrics.read_text(encoding="utf-8").splitlines(), 1):
            if not line.strip():
                continue
            try:
                record = json.loads(line)
            except json.JSONDecodeError as e:
                raise ValueError(f"{metrics} line {n} is not JSON: {e}") from None
            if record.get("type") == "eval" and record.get("split", "val") == "val":  # not the dev selection
                result, step = record, record.get("step")
    if result is None and (run / "eval.json").is_file():
        result = json.loads((run / "eval.json").read_text(encoding="utf-8"))
    if result is None or "bev_ap" not in result or "3d_ap" not in result:
        raise ValueError(f"{run} has no evaluation: no eval record in {metrics} and no eval.json with bev_ap/3d_ap")
    return {"name": method_name(config), "config_name": config.get("name", run.name), "run": str(run),
            "bev_ap": result["bev_ap"], "3d_ap": result["3d_ap"], "by_tag": result.get("by_tag", {}),
            "num_commands": result.get("num_commands"), "step": step}


def benchmark_ms(bench: dict | None, row: dict) -> float | None:
    if not bench:
        return None
    for entry in bench.get("rows", []):  # torch eager rows (a --backends run also has onnxruntime / openvino ones)
        names = (row["config_name"], Path(row["run"]).name)
        if entry.get("backend", "torch") == "torch" and entry.get("name") in names:
            return float(entry["ms_median"])
    return None


def format_table(rows: list[dict], bench: dict | None = None, tags=()) -> str:
    """Markdown in the layout of the paper's Table 2, plus BEV AP@A on the commands of each tag in ``tags``."""
    lines = ["| Method | BEV AP@A | BEV AP@B | 3D AP@A | 3D AP@B | ms/frame | "
             + "".join(f"BEV AP@A `{t}` | " for t in tags) + "run |",
             "|---|---:|---:|---:|---:|---:|" + "---:|" * len(tags) + "---|"]
    for r in rows:
        ms = benchmark_ms(bench, r)
        by_tag = [r["by_tag"].get(t) for t in tags]
        lines.append(f"| {r['name']} | {r['bev_ap']['A']:.1f} | {r['bev_ap']['B']:.1f} | {r['3d_ap']['A']:.1f} | "
                     f"{r['3d_ap']['B']:.1f} | {'-' if ms is None else f'{ms:.1f}'} | "
                     + "".join("- | " if e is None else f"{e['bev_ap']['A']:.1f} ({e['count']}) | " for e in by_tag)
                     + f"`{r['run']}` |")
    counts = sorted({r["num_commands"] for r in rows if r["num_commands"] is not None})
    if counts:
        lines += ["", f"AP in % of {', '.join(map(str, counts))} val commands (IoU > class threshold, Table 1)."]
    ratio = (bench or {}).get("ratios", {}).get("mssg_over_gbd")
    if ratio is not None:
        lines.append(f"Latency MSSG / GBD (same point encoder, same benchmark run): {ratio:.2f}.")
    return "\n".join(lines) + "\n"


def read_detector_run(run: Path) -> dict:
    """``{"run", "image", "augment", "mean_ap", "nd_score", "num_samples"}`` of one detector run folder."""
    config_path, detection = run / "config.json", run / "detection.json"
    for path in (config_path, detection):
        if not path.is_file():
            raise FileNotFoundError(f"{run}: {path} is missing (detection.json comes from training.detection_eval "
                                    f"--checkpoint {run}/model --json {detection})")
    config = json.loads(config_path.read_text(encoding="utf-8"))
    if config.get("model", {}).get("type") != "detector":
        raise ValueError(f"{run} is not a detector run (model.type {config.get('model', {}).get('type')!r})")
    summary = json.loads(detection.read_text(encoding="utf-8"))
    if "mean_ap" not in summary or "nd_score" not in summary:
        raise ValueError(f"{detection} lacks mean_ap/nd_score (not a training.detection_eval result)")
    augment = config.get("data", {}).get("augment")
    return {"run": str(run), "image": config["model"].get("image_encoder") is not None,
            "augment": bool(augment), "mean_ap": float(summary["mean_ap"]), "nd_score": float(summary["nd_score"]),
            "num_samples": summary.get("num_samples")}


def format_detector_table(rows: list[dict]) -> str:
    """Markdown in the layout of the paper's Table 4 (mAP and NDS in %)."""
    lines = ["| Image | Aug | mAP | NDS | run |", "|:-:|:-:|---:|---:|---|"]
    for r in sorted(rows, key=lambda r: (r["image"], r["augment"])):
        lines.append(f"| {'✓' if r['image'] else ''} | {'✓' if r['augment'] else ''} | {100 * r['mean_ap']:.1f} | "
                     f"{100 * r['nd_score']:.1f} | `{r['run']}` |")
    counts = sorted({r["num_samples"] for r in rows if r["num_samples"] is not None})
    if counts:
        lines += ["", f"nuScenes detection metrics (devkit matching and AP) on {', '.join(map(str, counts))} val "
                      "keyframes, objects inside the point-cloud range and CAM_FRONT."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    """Exit codes: training.cli (0 done, 2 bad input, 1 failure while running)."""
    from training.cli import run_main

    return run_main(_main, argv)


def _main(argv=None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    p = argparse.ArgumentParser(prog="python -m training.compare", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", nargs="+", default=[], type=Path, help="training run folders (RUN of training.train)")
    p.add_argument("--detectors", nargs="+", default=[], type=Path,
                   help="detector run folders holding detection.json: adds Table 4 (image / augmentation ablation)")
    p.add_argument("--benchmark", type=Path, help="training.benchmark --json output, for the ms/frame column")
    p.add_argument("--eval", dest="eval_name", metavar="NAME",
                   help="read each run's APs from RUN/NAME, a training.evaluate --json result (e.g. a held-out "
                        "dataroot's heldout.json), instead of its last training eval record")
    p.add_argument("--tag", dest="tags", nargs="+", default=[], metavar="TAG",
                   help="add a BEV AP@A column for the commands of each tag, e.g. color (count in brackets)")
    p.add_argument("--out", type=Path, help="write the markdown table here (it is printed too)")
    args = p.parse_args(argv)
    if not args.runs and not args.detectors:
        p.error("give --runs and/or --detectors")
    runs = [read_run(r, args.eval_name) for r in args.runs]
    detectors = [read_detector_run(r) for r in args.detectors]
    bench = json.loads(args.benchmark.read_text(encoding="utf-8")) if args.benchmark else None
    rows = []
    for r in runs:
        if r["name"] is None:
            log.warning("%s (%s) is not a grounding method; left out of the table", r["run"], r["config_name"])
        else:
            rows.append(r)
    names = [r["name"] for r in rows]
    for name in sorted({n for n in names if names.count(n) > 1}):
        log.warning("several runs are %s; each gets its own row", name)
    rows.sort(key=lambda r: ROW_ORDER.index(r["name"]) if r["name"] in ROW_ORDER else len(ROW_ORDER))
    parts = [format_table(rows, bench, args.tags)] if rows else []
    if detectors:
        parts.append(format_detector_table(detectors))
    table = "\n".join(parts)
    print(table, end="")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(table, encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
