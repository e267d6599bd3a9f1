"""The main job on the embedded default: simulate, train MSSG, evaluate, draw, print the table.

    python -m training.quickstart --out runs/quickstart

Steps (each skipped when its output already exists, so a rerun resumes):
1. `python -m training.sim --out OUT/sim --train 16000 --commands-per-keyframe 6 12` (the embedded nuScenes-format
   dataroot: 4x the simulator's default scenes, twice its commands per train keyframe),
2. `torchrun --nproc_per_node 2 -m training.train --config mssg_paint_sim.yaml --out OUT/mssg --set train.steps=N`:
   two training processes of one keyframe each (`--processes`; each with half the threads), so a step is two
   keyframes; the same wall time on every machine. A short calibration run measures this machine's steps/s, and N
   fills what is left of `--budget-minutes` after simulating and before evaluating; N is printed, and
   `--max-steps N --processes P` reproduces the run exactly (no calibration) on any machine,
3. val: the trainer's own evaluation of its model (copied to OUT/eval_plain.json, OUT/val_predictions.json) and
   `python -m training.evaluate --shuffle-commands` (does the language matter?),
4. a gallery of BEV pictures (best and worst cases),
5. the Table 2-style table, printed and written to OUT/table.md.

It writes under OUT only (a fresh clone's `git status` stays clean). The README's two pictures in docs/images/
are refreshed by their own command, from this gallery: `bash scripts/refresh_readme_images.sh` (or
`--readme-pictures docs/images` here).
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

log = logging.getLogger("training.quickstart")
# The whole quick start (install excluded) within 15 minutes: 14 leave a margin for process start-ups.
DEFAULT_BUDGET_MINUTES = 14.0
# 4x the simulator's default scenes: at the same 928 steps, +4.2 ± 1.1 BEV AP@A on a 2,000-command dev dataroot
# of another seed (31.4 against 27.2; docs/EXPERIMENTS.md, "Choices, measured on a dev dataroot")
DEFAULT_TRAIN_COMMANDS = 16000
# twice the simulator's default commands per train keyframe, on the same ~160 scenes: at 928 steps +3.5 ± 1.0 BEV
# AP@A on the dev dataroot (34.9 against 31.4) for 1.33x the CPU per step (the scenes' BEV is computed once per
# keyframe, whatever its number of commands)
DEFAULT_COMMANDS_PER_KEYFRAME = (6, 12)
# two processes of one keyframe each: on a 2-core host, back to back with one 2-thread process, 1.22-1.72x the
# keyframes per second in three rounds (intra-op threads scale poorly on this model's small ops); the two quick
# starts back to back: 1,708 steps of 2 keyframes against 2,653 of 1, held out +1.2 ± 1.0 (one seed each;
# docs/EXPERIMENTS.md, "Two training processes")
DEFAULT_PROCESSES = 2
# steps/s measured between these two logged steps of a throwaway run: steps 10-30 read 3.70 and 3.10 steps/s in two
# clean-clone quick starts (stops 27, 28) whose 2-process runs both went at 3.35 over the run, so one chose 2,012
# steps and finished in 14 min 39 s, the other 1,617 and 12 min 56 s; 50 steps (about 15 s) average more of that out
CALIBRATION_STEPS = (10, 60)
# kept for what follows the training steps (the trainer's start-up, save and val evaluation, the shuffled
# evaluation, gallery, table), in training steps of this machine, so that it scales with the machine as they do:
# 65 s in a clean-clone quick start on a 2-core host (the dataset index vectorised, val evaluated once), ~220 steps
# at the 3.35 steps/s its next quick start calibrated, + 30 %
RESERVE_STEPS = 300
MIN_STEPS = 50
LANGUAGE_BAR = 0.25              # shuffled commands may keep at most this share of BEV AP@A


def trainer(py: str, processes: int) -> tuple[list[str], dict | None]:
    """The command prefix that starts ``training.train`` on ``processes`` processes (torchrun, gloo on this host's
    loopback) and their environment: this job's threads (OMP_NUM_THREADS, else the CPU count) shared among them."""
    if processes < 1:
        raise ValueError(f"--processes must be >= 1, got {processes}")
    if processes == 1:
        return [py, "-m", "training.train"], None
    threads = int(os.environ.get("OMP_NUM_THREADS") or os.cpu_count() or 1)
    env = {**os.environ, "OMP_NUM_THREADS": str(max(1, threads // processes))}
    return [py, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={processes}",
            "-m", "training.train"], env


def calibrate(py: str, config: str, overrides: list[str], dataroot: Path, folder: Path, processes: int = 1) -> float:
    """This machine's training steps/s for the config on ``processes`` processes: a throwaway run of
    CALIBRATION_STEPS[1] steps, timed between two logged steps so that start-up and the first (slow) steps do not
    count."""
    shutil.rmtree(folder, ignore_errors=True)
    first, last = CALIBRATION_STEPS
    launch, env = trainer(py, processes)
    cmd = [*launch, "--config", config, "--out", str(folder), "--dataroot", str(dataroot),
           "--max-steps", str(last), "--quiet", "--set", f"train.log_every={first}", "--set", "eval.max_commands=4",
           "--set", "train.save_every_steps=0"]
    for item in overrides:
        cmd += ["--set", item]
    cmd += ["--set", f"train.steps={last}"]  # a schedule that reaches the last timed step, whatever the overrides
    run_step("calibrate", cmd, env=env)
    records = [json.loads(line) for line in (folder / "metrics.jsonl").read_text().splitlines()]
    elapsed = {r["step"]: r["elapsed_s"] for r in records if r.get("type") == "train"}
    shutil.rmtree(folder, ignore_errors=True)
    if first not in elapsed or last not in elapsed or elapsed[last] <= elapsed[first]:
        raise RuntimeError(f"calibration: no timing at steps {first} and {last} in {folder / 'metrics.jsonl'}")
    return (last - first) / (elapsed[last] - elapsed[first])


def budget_steps(steps_per_s: float, budget_s: float, spent_s: float) -> int:
    """Training steps that fit the budget: what is left after ``spent_s``, less RESERVE_STEPS for what follows."""
    return max(MIN_STEPS, int((budget_s - spent_s) * steps_per_s) - RESERVE_STEPS)


def run_step(name: str, cmd: list[str], done: Path | None = None, env: dict | None = None) -> float:
    if done is not None and done.exists():
        log.info("[%s] already done (%s exists), skipping", name, done)
        return 0.0
    threads = f"OMP_NUM_THREADS={env['OMP_NUM_THREADS']} " if env and "OMP_NUM_THREADS" in env else ""
    log.info("[%s] %s%s", name, threads, " ".join(cmd))
    t0 = time.time()
    subprocess.run(cmd, check=True, env=env)
    elapsed = time.time() - t0
    log.info("[%s] done in %.0f s", name, elapsed)
    return elapsed


def table_markdown(rows: list[tuple[str, dict]]) -> str:
    lines = ["| Method | BEV AP@A | BEV AP@B | 3D AP@A | 3D AP@B | commands |",
             "|---|---|---|---|---|---|"]
    for name, r in rows:
        lines.append(f"| {name} | {r['bev_ap']['A']:.1f} | {r['bev_ap']['B']:.1f} | {r['3d_ap']['A']:.1f} | "
                     f"{r['3d_ap']['B']:.1f} | {r['num_commands']} |")
    return "\n".join(lines)


def tag_markdown(result: dict) -> str:
    lines = ["| tag | commands | BEV AP@A | BEV AP@B | 3D AP@A | 3D AP@B |", "|---|---|---|---|---|---|"]
    for tag, r in sorted(result.get("by_tag", {}).items()):
        lines.append(f"| {tag} | {r['count']} | {r['bev_ap']['A']:.1f} | {r['bev_ap']['B']:.1f} | "
                     f"{r['3d_ap']['A']:.1f} | {r['3d_ap']['B']:.1f} |")
    return "\n".join(lines)


def language_line(plain: dict, shuffled: dict) -> str:
    """How much of BEV AP@A the commands carry: with the commands shuffled among the split's samples, at most
    LANGUAGE_BAR of it may remain (issue 14's bar)."""
    a, b = plain["bev_ap"]["A"], shuffled["bev_ap"]["A"]
    kept = 100.0 * b / a if a > 0 else float("nan")
    return (f"Language ablation: with shuffled commands BEV AP@A falls from {a:.1f} to {b:.1f} "
            f"({kept:.0f} % kept; the bar is <= {100 * LANGUAGE_BAR:.0f} %).")


def cost_line(run: Path) -> str:
    """The training run's steps, wall and CPU seconds and steps/s (training.report cost, from its metrics.jsonl)."""
    from training.report import training_cost

    c = training_cost(run)
    return (f"training cost: {c['steps']} steps, {c['wall_s']:.0f} s wall, {c['cpu_s']:.0f} s CPU, "
            f"{c['steps_per_s']:.2f} steps/s")


def publish_readme_pictures(gallery: Path, drawn: dict, target: Path | None) -> None:
    """With --readme-pictures DIR only: copy one success and one failure case there (training.gallery)."""
    if target is None or not target.is_dir():
        return
    from training.gallery import refresh_docs

    refresh_docs(gallery, drawn, target)


def main(argv=None) -> int:
    """Exit codes: training.cli (0 done, 2 bad input, 1 failure while running)."""
    from training.cli import run_main

    return run_main(_main, argv)


def _main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m training.quickstart", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("runs/quickstart"), help="output folder")
    p.add_argument("--config", default="mssg_paint_sim.yaml",
                   help="training config (mssg_paint_sim: mssg_late_sim + the camera's colour painted on the points; "
                        "mssg_late_sim: LiDAR only; mssg_late_img_sim: + a camera branch; mssg_sim: the paper's order)")
    p.add_argument("--seed", type=int, default=0, help="simulator seed")
    p.add_argument("--train-commands", type=int, default=DEFAULT_TRAIN_COMMANDS,
                   help="train commands to simulate (python -m training.sim --train): more scenes generalise better "
                        "to unseen ones at the same step count, and simulating costs less than the steps it displaces")
    p.add_argument("--commands-per-keyframe", type=int, nargs=2, metavar=("LO", "HI"),
                   default=list(DEFAULT_COMMANDS_PER_KEYFRAME),
                   help="commands asked of each train keyframe (python -m training.sim --commands-per-keyframe): more "
                        "language supervision per BEV pass")
    p.add_argument("--set", dest="overrides", action="append", default=[], help="training config overrides")
    p.add_argument("--budget-minutes", type=float, default=DEFAULT_BUDGET_MINUTES,
                   help="wall-clock budget of the whole job (simulate, calibrate, train, evaluate): the training "
                        "length is set from the steps/s measured at the start, so the job takes the same time on "
                        "every machine")
    p.add_argument("--max-steps", type=int, default=None,
                   help="train exactly this many optimizer steps (the number a budgeted run printed): reproduces that "
                        "run on any machine; skips the calibration")
    p.add_argument("--processes", type=int, default=DEFAULT_PROCESSES,
                   help="training processes (torchrun on this host, gloo), one keyframe each per step, the job's "
                        "threads shared among them; part of the recipe: a step is this many keyframes, so "
                        "--max-steps N reproduces a run only with the same --processes")
    p.add_argument("--gallery", type=int, default=6, help="best and worst cases to draw")
    p.add_argument("--readme-pictures", type=Path, default=None,
                   help="also copy one success and one failure case into this folder (e.g. docs/images, the README's "
                        "pictures; skipped when it does not exist). Default: none, the main job writes only under "
                        "--out; scripts/refresh_readme_images.sh refreshes docs/images")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    py = sys.executable
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    if (args.budget_minutes <= 0 or (args.max_steps is not None and args.max_steps < 1) or args.train_commands < 1
            or args.processes < 1):
        raise ValueError("--budget-minutes must be > 0, --max-steps, --train-commands and --processes >= 1")
    from training.machine import matmul_gflops

    started = time.time()
    gflops = matmul_gflops()
    sim, run = out / "sim", out / "mssg"
    timings = {}
    timings["simulate"] = run_step("simulate", [py, "-m", "training.sim", "--out", str(sim), "--seed", str(args.seed),
                                                "--train", str(args.train_commands), "--commands-per-keyframe",
                                                *(str(v) for v in args.commands_per_keyframe)],
                                   done=sim / "talk2car" / "val_commands.json")
    schedule = out / "schedule.json"  # the step count (and processes) a resumed run must keep
    if args.max_steps is not None:
        plan = {"steps": args.max_steps, "source": "--max-steps", "processes": args.processes}
    elif schedule.is_file():
        plan = json.loads(schedule.read_text())
    else:
        steps_per_s = calibrate(py, args.config, args.overrides, sim, out / "calibration", args.processes)
        plan = {"steps": budget_steps(steps_per_s, 60.0 * args.budget_minutes, time.time() - started),
                "source": f"--budget-minutes {args.budget_minutes:g}", "steps_per_s": round(steps_per_s, 3),
                "matmul_gflops": round(gflops, 1), "processes": args.processes}
    schedule.write_text(json.dumps(plan, indent=1) + "\n")
    processes = int(plan.get("processes", 1))
    reproduce = f"--max-steps {plan['steps']} --processes {processes}"
    rate = f" at {plan['steps_per_s']} steps/s measured here" if "steps_per_s" in plan else ""
    log.info("training %d steps on %d process(es) (%s%s); reproduce this run on any machine with %s",
             plan["steps"], processes, plan["source"], rate, reproduce)
    launch, train_env = trainer(py, processes)
    train_cmd = [*launch, "--config", args.config, "--out", str(run), "--dataroot", str(sim)]
    for item in args.overrides:
        train_cmd += ["--set", item]
    train_cmd += ["--set", f"train.steps={plan['steps']}"]
    if (run / "last" / "model.safetensors").exists() and not (run / "done").exists():
        train_cmd.append("--resume")
    timings["train"] = run_step("train", train_cmd, done=run / "done", env=train_env)
    (run / "done").touch()
    ann = out / "val_annotations.json"
    run_step("annotations", [py, "-m", "training.annotations", "--dataroot", str(sim), "--commands",
                             str(sim / "talk2car" / "val_commands.json"), "--out", str(ann)], done=ann)
    # the trainer evaluated RUN/model on val once (the same evaluation as training.evaluate, same files): reused
    shutil.copyfile(run / "val.json", out / "eval_plain.json")
    shutil.copyfile(run / "val_predictions.json", out / "val_predictions.json")
    shuffled = out / "eval_shuffled.json"
    timings["evaluate_shuffled"] = run_step(
        "evaluate (shuffled)", [py, "-m", "training.evaluate", "--checkpoint", str(run / "model"), "--dataroot",
                                str(sim), "--split", "val", "--json", str(shuffled), "--shuffle-commands"],
        done=shuffled)
    evals = {"plain": json.loads((out / "eval_plain.json").read_text()), "shuffled": json.loads(shuffled.read_text())}
    from training.gallery import write_gallery

    drawn = write_gallery(sim, ann, out / "val_predictions.json", out / "gallery", per_side=args.gallery)
    publish_readme_pictures(out / "gallery", drawn, args.readme_pictures)
    table = "\n\n".join([
        "## MSSG on the embedded default (val)",
        table_markdown([("MSSG", evals["plain"]), ("MSSG, shuffled commands", evals["shuffled"])]),
        language_line(evals["plain"], evals["shuffled"]),
        "### By tag", tag_markdown(evals["plain"]),
        "timings (s): " + ", ".join(f"{k} {v:.0f}" for k, v in timings.items() if v)
        + f"; total {time.time() - started:.0f}",
        f"machine: 2048^2 fp32 matmul {gflops:.0f} GFLOP/s; trained {plan['steps']} steps on {processes} "
        f"process(es) ({plan['source']}" + (f", {plan['steps_per_s']} steps/s" if "steps_per_s" in plan else "")
        + f"); reproduce with `python -m training.quickstart {reproduce}`",
        cost_line(run),
    ])
    (out / "table.md").write_text(table + "\n")
    print("\n" + table + "\n")
    print(f"gallery: {out / 'gallery'}  model: {run / 'model'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
