"""The paper's Table 2 from training runs: BEV / 3D AP at @A and @B per method, plus ms/frame.

    python -m training.compare --runs runs/gbd_gru_sim runs/gbd_bert_sim runs/mssg_sim runs/mssg_pre_sim \
        --benchmark bench.json --out table.md

Each RUN is a ``training.train`` output folder. Its row is named from its config (``RUN/config.json``):
``model.type`` gbd -> GBD-GRU / GBD-BERT by text encoder; mssg -> MSSG, + "+Pre" when it was trained
``--init-from`` a checkpoint (``provenance.init_from``), + "+Img" with images (``data.load_image``).
The APs are the last ``eval`` record of ``RUN/metrics.jsonl`` (the final val evaluation), or
``RUN/eval.json`` (a ``training.evaluate --json`` result) when the run has no eval record. ms/frame
is the ``ms_median`` of the ``--benchmark`` row named like the run's config or its folder.
Detector runs are not grounding methods and are left out (with a warning).
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

log = logging.getLogger("training.compare")

ROW_ORDER = ("GBD-GRU", "GBD-BERT", "MSSG", "MSSG+Img", "MSSG+Pre", "MSSG+Pre+Img")


def method_name(config: dict) -> str | None:
    """Table 2 row label of a run's config; None for runs that are not grounding methods."""
    model = config.get("model", {})
    kind = model.get("type", "mssg")
    if kind == "gbd":
        return f"GBD-{model.get('text_encoder', {}).get('type', '?').upper()}"
    if kind != "mssg":
        return None
    name = "MSSG"
    if config.get("provenance", {}).get("init_from"):
        name += "+Pre"
    if config.get("data", {}).get("load_image"):
        name += "+Img"
    return name


def read_run(run: Path) -> dict:
    """``{"name", "config_name", "run", "bev_ap", "3d_ap", "num_commands", "step"}`` of one run folder."""
    config_path = run / "config.json"
    if not config_path.is_file():
        raise FileNotFoundError(f"{run} is not a training run: {config_path} is missing")
    config = json.loads(config_path.read_text(encoding="utf-8"))
    result, step = None, None
    metrics = run / "metrics.jsonl"
    if metrics.is_file():
        for n, line in enumerate(metrics.read_text(encoding="utf-8").splitlines(), 1):
            if not line.strip():
                continue
            try:
                record = json.loads(line)
            except json.JSONDecodeError as e:
                raise ValueError(f"{metrics} line {n} is not JSON: {e}") from None
            if record.get("type") == "eval":
                result, step = record, record.get("step")
    if result is None and (run / "eval.json").is_file():
        result = json.loads((run / "eval.json").read_text(encoding="utf-8"))
    if result is None or "bev_ap" not in result or "3d_ap" not in result:
        raise ValueError(f"{run} has no evaluation: no eval record in {metrics} and no eval.json with bev_ap/3d_ap")
    return {"name": method_name(config), "config_name": config.get("name", run.name), "run": str(run),
            "bev_ap": result["bev_ap"], "3d_ap": result["3d_ap"], "num_commands": result.get("num_commands"),
            "step": step}


def benchmark_ms(bench: dict | None, row: dict) -> float | None:
    if not bench:
        return None
    for entry in bench.get("rows", []):
        if entry.get("name") in (row["config_name"], Path(row["run"]).name):
            return float(entry["ms_median"])
    return None


def format_table(rows: list[dict], bench: dict | None = None) -> str:
    """Markdown in the layout of the paper's Table 2."""
    lines = ["| Method | BEV AP@A | BEV AP@B | 3D AP@A | 3D AP@B | ms/frame | run |",
             "|---|---:|---:|---:|---:|---:|---|"]
    for r in rows:
        ms = benchmark_ms(bench, r)
        lines.append(f"| {r['name']} | {r['bev_ap']['A']:.1f} | {r['bev_ap']['B']:.1f} | {r['3d_ap']['A']:.1f} | "
                     f"{r['3d_ap']['B']:.1f} | {'-' if ms is None else f'{ms:.1f}'} | `{r['run']}` |")
    counts = sorted({r["num_commands"] for r in rows if r["num_commands"] is not None})
    if counts:
        lines += ["", f"AP in % of {', '.join(map(str, counts))} val commands (IoU > class threshold, Table 1)."]
    ratio = (bench or {}).get("ratios", {}).get("mssg_over_gbd")
    if ratio is not None:
        lines.append(f"Latency MSSG / GBD (same point encoder, same benchmark run): {ratio:.2f}.")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    p = argparse.ArgumentParser(prog="python -m training.compare", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", nargs="+", required=True, type=Path, help="training run folders (RUN of training.train)")
    p.add_argument("--benchmark", type=Path, help="training.benchmark --json output, for the ms/frame column")
    p.add_argument("--out", type=Path, help="write the markdown table here (it is printed too)")
    args = p.parse_args(argv)
    try:
        runs = [read_run(r) for r in args.runs]
        bench = json.loads(args.benchmark.read_text(encoding="utf-8")) if args.benchmark else None
    except (FileNotFoundError, ValueError) as e:
        log.error("%s", e)
        return 2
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
    table = format_table(rows, bench)
    print(table, end="")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(table, encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
