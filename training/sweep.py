"""Sweep one config key: train a run per value, evaluate each on val, print one table.

    python -m training.sweep --config mssg_sim.yaml --dataroot data/sim --key model.loss.gamma \\
        --values 0.1 0.2 0.3 0.4 0.5 0.6 0.7 0.8 0.9 1.0 --out runs/gamma

This is the paper's gamma sensitivity analysis (Sec. 4.4, the binary-mask negative sampling ratio), and works
for any key that --set accepts. Each value trains `python -m training.train ... --set KEY=VALUE` into
OUT/KEY=VALUE/; a value whose run already holds its final evaluation is not trained again, so a rerun
resumes the sweep. OUT/sweep.json holds the swept values and every finished value's val metrics, OUT/sweep.md
the table (`python -m training.report --sweep OUT` lists every value, unfinished ones too).
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys
import time
from pathlib import Path

log = logging.getLogger("training.sweep")


def final_eval(run: Path) -> dict | None:
    """The last val evaluation in RUN/metrics.jsonl once training finished (RUN/model exists), else None."""
    metrics = run / "metrics.jsonl"
    if not metrics.is_file() or not (run / "model" / "model.safetensors").is_file():
        return None
    evals = [r for r in map(json.loads, metrics.read_text().splitlines())
             if r.get("type") == "eval" and r.get("split", "val") == "val"]
    return evals[-1] if evals else None


def sweep_markdown(key: str, rows: list[dict], values=None) -> str:
    """One line per swept value (``values``, default those of ``rows``); a value without a finished run says so."""
    lines = [f"| {key} | BEV AP@A | BEV AP@B | 3D AP@A | 3D AP@B | steps |", "|---|---|---|---|---|---|"]
    by_value = {str(row["value"]): row for row in rows}
    for value in (values if values is not None else list(by_value)):
        row = by_value.get(str(value))
        if row is None:
            lines.append(f"| {value} | not finished | | | | |")
            continue
        r = row["eval"]
        lines.append(f"| {row['value']} | {r['bev_ap']['A']:.1f} | {r['bev_ap']['B']:.1f} | {r['3d_ap']['A']:.1f} | "
                     f"{r['3d_ap']['B']:.1f} | {r['step']} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    """Exit codes: training.cli (0 done, 2 bad input, 1 failure while running)."""
    from training.cli import run_main

    return run_main(_main, argv)


def _main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m training.sweep", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", required=True, help="training config (a path or a name in training/configs)")
    p.add_argument("--key", required=True, help="the config key to sweep, as for --set (model.loss.gamma)")
    p.add_argument("--values", required=True, nargs="+", help="one run per value")
    p.add_argument("--out", required=True, type=Path, help="sweep folder: one run per value, sweep.json, sweep.md")
    p.add_argument("--dataroot", help="nuScenes-format dataroot (overrides data.dataroot)")
    p.add_argument("--max-steps", type=int, help="cap every run's schedule (a quicker, coarser sweep)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="further overrides shared by every run")
    p.add_argument("--parallel", type=int, default=1,
                   help="runs trained at once; each gets OMP_NUM_THREADS = --threads / --parallel")
    p.add_argument("--threads", type=int, default=2, help="CPU threads shared by the parallel runs")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if args.parallel < 1:
        p.error("--parallel must be >= 1")
    args.out.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, OMP_NUM_THREADS=str(max(1, args.threads // args.parallel)))
    env.setdefault("HF_HUB_OFFLINE", "1")

    def command(value: str, run: Path) -> list[str]:
        cmd = [sys.executable, "-m", "training.train", "--config", args.config, "--out", str(run), "--quiet"]
        if args.dataroot:
            cmd += ["--dataroot", args.dataroot]
        if args.max_steps is not None:
            cmd += ["--max-steps", str(args.max_steps)]
        for item in args.overrides:
            cmd += ["--set", item]
        cmd += ["--set", f"{args.key}={value}"]
        if (run / "last" / "model.safetensors").is_file():
            cmd.append("--resume")
        return cmd

    runs = {value: args.out / f"{args.key}={value}" for value in args.values}
    pending = [v for v in args.values if final_eval(runs[v]) is None]
    log.info("%d of %d values to train (%d already done)", len(pending), len(runs), len(runs) - len(pending))
    running: dict[str, tuple[subprocess.Popen, float, object]] = {}
    failed = []
    while pending or running:
        while pending and len(running) < args.parallel:
            value = pending.pop(0)
            runs[value].mkdir(parents=True, exist_ok=True)
            log_file = open(runs[value] / "train.log", "a", encoding="utf-8")
            cmd = command(value, runs[value])
            log.info("[%s=%s] %s", args.key, value, " ".join(cmd))
            running[value] = (subprocess.Popen(cmd, env=env, stdout=log_file, stderr=subprocess.STDOUT),
                              time.time(), log_file)
        time.sleep(1.0)
        for value, (proc, t0, log_file) in list(running.items()):
            if proc.poll() is None:
                continue
            log_file.close()
            del running[value]
            if proc.returncode != 0:
                failed.append(value)
                log.error("[%s=%s] training failed (exit %d), see %s", args.key, value, proc.returncode,
                          runs[value] / "train.log")
            else:
                log.info("[%s=%s] done in %.0f s", args.key, value, time.time() - t0)
    rows = [{"value": v, "run": str(runs[v]), "eval": final_eval(runs[v])} for v in args.values]
    rows = [dict(r, step=r["eval"]["step"]) for r in rows if r["eval"] is not None]
    (args.out / "sweep.json").write_text(json.dumps({"key": args.key, "config": args.config, "values": args.values,
                                                     "rows": rows}, indent=1))
    table = sweep_markdown(args.key, rows, args.values)
    (args.out / "sweep.md").write_text(table + "\n")
    print("\n" + table + "\n")
    if failed:
        from training.cli import Failure

        raise Failure(f"failed values: {failed}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
