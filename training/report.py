"""The README's result tables, rendered from the JSONs that the experiments write (no number is typed by hand).

    python -m training.report --runs RUN... [--eval val.json heldout.json] [--baseline MSSG] [--tag color]
        [--sweep SWEEP_DIR] [--out docs/results.md] [--json results.json]
    python -m training.report cost --runs RUN...
    python -m training.report colours --dataroot D [--commands F] --runs RUN... [--eval heldout.json]
    python -m training.report landing --dataroot D [--commands F] --runs RUN... [--predictions heldout_predictions.json]
    python -m training.report nouns --dataroot D --commands F --grammar heldout --runs RUN... --eval A.json [B.json]

Each RUN is a ``training.train`` folder. ``--eval NAME`` names one evaluated set per name: ``RUN/NAME``, a
``training.evaluate --json`` result (``val.json`` is the one training writes at its end; ``heldout.json`` the
comparison script's held-out dataroot), and beside it ``RUN/STEM_per_command.json`` (``training.evaluate
--per-command-out``: one row per command, correct at A / B in BEV and 3D), which gives the paired differences; a
set without it (older runs) still gives its AP columns.

Tables (markdown, printed and written to --out):
- **AP per method**, per evaluated set: BEV AP and 3D AP at @A and @B, the per-class mean of BEV AP@A, and
  BEV AP@A on each ``--tag``. AP is *pooled*: 100 x correct commands / all commands (``bev_ap``, ``3d_ap`` of
  the evaluate JSON); the class mean is the mean of the per-class APs (``class_mean``).
- **Seeds.** Runs whose configs differ only in ``train.seed`` (and in the path of ``--init-from``) are one
  method: each cell is the mean ± the standard deviation over those runs (n >= 2), and the seeds are listed.
- **Paired differences** against ``--baseline`` (a method label, default MSSG) on the commands both were
  evaluated on: 100 x mean(c_method - c_baseline) ± its standard error std(d) / sqrt(n), c being a command's
  correctness averaged over the method's seeds. The standard error is that of the command sample, not of the
  training seed (the seed spread is the ± of the AP table).
- **Tags**: BEV AP@A per tag, with the command counts.
- ``--sweep DIR``: a ``training.sweep`` folder as one table with every swept value (unfinished ones say so).

Subcommands:
- ``cost``: per run, the optimizer steps, wall and CPU seconds of training, and steps/s (from metrics.jsonl,
  summed over --resume segments) beside the matmul GFLOP/s each segment measured at its start; the reproduce
  scripts print it at their end.
- ``colours``: on a simulated dataroot (``DATAROOT/sim/meta.json`` holds every object's colour), BEV AP@A of the
  ``color`` commands split by whether the command's first colour word is the target's colour or another
  object's.
- ``landing``: where the prediction lands on the ``--tag`` commands (default ``color``) of a simulated dataroot:
  the nearest annotated object within ``--radius`` m (BEV) of the predicted centre is the target, a same-class
  object of another colour, a same-class object of the same colour, or another class / nothing. Needs the
  predictions (``RUN/heldout_predictions.json`` from the comparison script, ``RUN/val_predictions.json``).
- ``nouns``: BEV AP@A per name of the referred object, on a command file worded by ``--grammar``
  (``training.sim.reword``): the name is the first of the grammar's names for the command's program noun
  (``DATAROOT/sim/meta.json``) in its words; each ``--eval`` set is scored on those same commands (say, the held-out
  words and the original words of the same programs), correctness averaged over the runs. Which unseen names the
  model does not understand.
"""
from __future__ import annotations

import argparse
import copy
import json
import logging
import math
import sys
from pathlib import Path

import numpy as np

from training.compare import ROW_ORDER, method_name
from training.metrics import load_json

log = logging.getLogger("training.report")

AP_KEYS = (("bev_ap", "A"), ("bev_ap", "B"), ("3d_ap", "A"), ("3d_ap", "B"))
AP_HEAD = ("BEV AP@A", "BEV AP@B", "3D AP@A", "3D AP@B")
ROW_KEYS = (("bev", "A"), ("bev", "B"), ("3d", "A"), ("3d", "B"))
SUBCOMMANDS = ("cost", "colours", "landing", "nouns")


# ----------------------------------------------------------------------------------------------------------- runs

def _metrics_records(run: Path) -> list[dict]:
    path = run / "metrics.jsonl"
    if not path.is_file():
        return []
    records = []
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if line.strip():
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError as e:
                raise ValueError(f"{path} line {n} is not JSON: {e}") from None
    return records


def read_eval(run: Path, name: str) -> dict:
    """``RUN/name`` (a training.evaluate --json result); for ``val.json`` of a run without one, the last val eval
    record of RUN/metrics.jsonl (no per-command rows then)."""
    path = run / name
    if path.is_file():
        result = load_json(path, "evaluation")
    elif name == "val.json":
        evals = [r for r in _metrics_records(run) if r.get("type") == "eval" and r.get("split", "val") == "val"]
        if not evals:
            raise FileNotFoundError(f"{run}: neither {path} nor a val eval record in {run / 'metrics.jsonl'}")
        result = evals[-1]
    else:
        raise FileNotFoundError(f"{run}: {path} is missing (training.evaluate --checkpoint {run}/model ... --json {path})")
    if "bev_ap" not in result or "3d_ap" not in result:
        raise ValueError(f"{path} lacks bev_ap/3d_ap (not a training.evaluate --json result)")
    rows = run / f"{Path(name).stem}_per_command.json"
    if "per_command" not in result and rows.is_file():
        result = {**result, "per_command": load_json(rows, "per-command results")}
    return result


def read_run(run: Path, eval_names) -> dict:
    run = Path(run)
    config = load_json(run / "config.json", "run config")
    return {"run": str(run), "config": config, "label": method_name(config),
            "config_name": config.get("name", run.name), "seed": int(config.get("train", {}).get("seed", 0)),
            "evals": {name: read_eval(run, name) for name in eval_names}}


def seed_free_key(config: dict) -> str:
    """What a run is apart from its training seed: the config without train.seed, the --init-from path and where the
    text encoder's weights were read (a venv's path); with ``provenance.train_commands_sha256`` (training.train
    writes it) the data by that content, not by its path."""
    c = copy.deepcopy(config)
    c.get("train", {}).pop("seed", None)
    provenance = c.get("provenance", {})
    provenance.pop("text_encoder_source", None)
    if "init_from" in provenance:
        provenance["init_from"] = True
    if "train_commands_sha256" in provenance:
        for key in ("dataroot", "train_commands"):
            c.get("data", {}).pop(key, None)
    return json.dumps(c, sort_keys=True)


def distinct_labels(labels: list[str], runs: list[str]) -> list[str]:
    """Two variants of one method are named by their (first) run's folder, so no two rows or columns read alike;
    by as many of its path's last parts as tell them apart when the folders share a name (long41/run, long42/run)."""
    out = []
    for label, run in zip(labels, runs):
        others = [Path(r).parts for l, r in zip(labels, runs) if l == label and r != run]
        if not others:
            out.append(label)
            continue
        parts = Path(run).parts
        k = next((k for k in range(1, len(parts)) if all(o[-k:] != parts[-k:] for o in others)), len(parts))
        out.append(f"{label} ({'/'.join(parts[-k:])})")
    return out


def group_runs(runs: list[dict]) -> list[dict]:
    """Runs that differ only in train.seed -> one group ``{"label", "runs", "seeds"}``, in the paper's row order."""
    groups: dict[str, dict] = {}
    for r in runs:
        if r["label"] is None:
            log.warning("%s (%s) is not a grounding method; left out", r["run"], r["config_name"])
            continue
        g = groups.setdefault(seed_free_key(r["config"]), {"label": r["label"], "runs": []})
        if any(o["seed"] == r["seed"] for o in g["runs"]):
            raise ValueError(f"{r['run']} and {[o['run'] for o in g['runs'] if o['seed'] == r['seed']][0]} are the "
                             f"same config with the same train.seed {r['seed']}: pass one of them")
        g["runs"].append(r)
    out = list(groups.values())
    for g in out:
        g["runs"].sort(key=lambda r: r["seed"])
        g["seeds"] = [r["seed"] for r in g["runs"]]
    for g, label in zip(out, distinct_labels([g["label"] for g in out], [g["runs"][0]["run"] for g in out])):
        g["label"] = label
    out.sort(key=lambda g: (ROW_ORDER.index(g["label"].split(" ")[0]) if g["label"].split(" ")[0] in ROW_ORDER
                            else len(ROW_ORDER), g["label"]))
    return out


# ------------------------------------------------------------------------------------------------------ numbers

def mean_std(values) -> tuple[float, float | None]:
    """Mean and the sample standard deviation (None for a single value)."""
    values = [float(v) for v in values]
    if not values:
        return math.nan, None
    return float(np.mean(values)), (float(np.std(values, ddof=1)) if len(values) > 1 else None)


def cell(values) -> str:
    m, s = mean_std(values)
    if math.isnan(m):
        return "-"
    return f"{m:.1f}" if s is None else f"{m:.1f} ± {s:.1f}"


def tag_entry(result: dict, tag: str) -> dict | None:
    return result.get("by_tag", {}).get(tag)


def correctness(group: dict, name: str) -> dict[str, dict[tuple, float]] | None:
    """{command_token: {(kind, type): correct averaged over the group's seeds}}, or None without per-command rows.
    Only the commands every seed was evaluated on."""
    per_run = []
    for r in group["runs"]:
        rows = r["evals"][name].get("per_command")
        if rows is None:
            return None
        per_run.append({row["command_token"]: row for row in rows})
    common = set.intersection(*(set(p) for p in per_run))
    return {t: {key: float(np.mean([p[t]["correct"][key[0]][key[1]] for p in per_run])) for key in ROW_KEYS}
            for t in common}


def tags_of(group: dict, name: str) -> dict[str, list[str]]:
    rows = group["runs"][0]["evals"][name].get("per_command") or []
    return {row["command_token"]: row.get("tags", []) for row in rows}


def paired(method: dict, base: dict, key=("bev", "A"), tokens=None) -> dict | None:
    """Paired difference (percentage points) and its standard error over the common commands (``tokens``)."""
    common = sorted(set(method) & set(base) if tokens is None else set(method) & set(base) & set(tokens))
    if not common:
        return None
    d = np.array([method[t][key] - base[t][key] for t in common])
    se = float(np.std(d, ddof=1) / math.sqrt(len(d))) if len(d) > 1 else math.nan
    return {"diff": 100.0 * float(d.mean()), "se": 100.0 * se, "n": len(common)}


def diff_cell(p: dict | None) -> str:
    if p is None:
        return "-"
    return f"{p['diff']:+.1f} ± {p['se']:.1f}" if not math.isnan(p["se"]) else f"{p['diff']:+.1f}"


# ----------------------------------------------------------------------------------------------------- tables

def _counts(groups: list[dict], name: str, tag: str | None = None) -> str:
    counts = set()
    for g in groups:
        for r in g["runs"]:
            result = r["evals"][name]
            entry = result if tag is None else tag_entry(result, tag)
            if entry is not None:
                counts.add(entry.get("num_commands", entry.get("count")))
    counts.discard(None)
    return "/".join(str(c) for c in sorted(counts)) or "?"


def ap_table(groups: list[dict], name: str, tags=()) -> tuple[str, list[dict]]:
    head = ["Method", "runs (seeds)", *AP_HEAD, "class mean BEV AP@A"] + [f"`{t}` ({_counts(groups, name, t)})"
                                                                         for t in tags]
    lines = ["| " + " | ".join(head) + " |", "|---|---|" + "---:|" * (len(head) - 2)]
    data = []
    for g in groups:
        evals = [r["evals"][name] for r in g["runs"]]
        row = {"label": g["label"], "seeds": g["seeds"], "runs": [r["run"] for r in g["runs"]]}
        cells = []
        for (kind, t), head_name in zip(AP_KEYS, AP_HEAD):
            values = [e[kind][t] for e in evals]
            row[head_name] = mean_std(values)
            cells.append(cell(values))
        class_mean = [e["class_mean"]["bev_ap"]["A"] for e in evals if "class_mean" in e]
        row["class mean BEV AP@A"] = mean_std(class_mean)
        cells.append(cell(class_mean) if len(class_mean) == len(evals) else "-")
        for tag in tags:
            values = [tag_entry(e, tag)["bev_ap"]["A"] for e in evals if tag_entry(e, tag) is not None]
            row[f"tag {tag}"] = mean_std(values)
            cells.append(cell(values) if len(values) == len(evals) else "-")
        seeds = f"{len(g['runs'])} ({', '.join(map(str, g['seeds']))})"
        lines.append(f"| {g['label']} | {seeds} | " + " | ".join(cells) + " |")
        data.append(row)
    return "\n".join(lines), data


def paired_table(groups: list[dict], name: str, baseline: str, tags=()) -> tuple[str, list[dict]]:
    base = next((g for g in groups if g["label"] == baseline), None)
    if base is None:
        return f"(no {baseline} run among --runs: no paired differences)", []
    base_c = correctness(base, name)
    if base_c is None:
        return f"({baseline} has no per-command results in {name}: no paired differences)", []
    tag_map = tags_of(base, name)
    head = ["Method", "commands", *AP_HEAD] + [f"`{t}` BEV AP@A" for t in tags]
    lines = [f"| {' | '.join(head)} |", "|---|" + "---:|" * (len(head) - 1)]
    data = []
    for g in groups:
        if g is base:
            continue
        c = correctness(g, name)
        if c is None:
            lines.append(f"| {g['label']} | - |" + " - |" * (len(head) - 2))
            continue
        overall = [paired(c, base_c, key) for key in ROW_KEYS]
        by_tag = [paired(c, base_c, ("bev", "A"), [t for t, ts in tag_map.items() if tag in ts]) for tag in tags]
        n = overall[0]["n"] if overall[0] else 0
        lines.append(f"| {g['label']} − {baseline} | {n} | " + " | ".join(diff_cell(p) for p in overall + by_tag) + " |")
        data.append({"label": g["label"], "baseline": baseline, "n": n,
                     **{h: p for h, p in zip(AP_HEAD, overall)}, **{f"tag {t}": p for t, p in zip(tags, by_tag)}})
    return "\n".join(lines), data


def tag_table(groups: list[dict], name: str) -> str:
    tags = sorted({t for g in groups for r in g["runs"] for t in r["evals"][name].get("by_tag", {})})
    if not tags:
        return "(no tags)"
    head = ["Method"] + [f"`{t}` ({_counts(groups, name, t)})" for t in tags]
    lines = [f"| {' | '.join(head)} |", "|---|" + "---:|" * len(tags)]
    for g in groups:
        cells = []
        for tag in tags:
            values = [tag_entry(r["evals"][name], tag)["bev_ap"]["A"] for r in g["runs"]
                      if tag_entry(r["evals"][name], tag) is not None]
            cells.append(cell(values) if len(values) == len(g["runs"]) else "-")
        lines.append(f"| {g['label']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def sweep_table(folder: Path) -> tuple[str, dict]:
    sweep = load_json(Path(folder) / "sweep.json", "sweep result")
    key, rows = sweep["key"], sweep.get("rows", [])
    by_value = {str(r["value"]): r for r in rows}
    values = [str(v) for v in sweep.get("values", [r["value"] for r in rows])]
    lines = [f"| {key} | {' | '.join(AP_HEAD)} | steps |", "|---|" + "---:|" * 5]
    for v in values:
        r = by_value.get(v)
        if r is None:
            lines.append(f"| {v} | not finished | | | | |")
            continue
        e = r["eval"]
        lines.append(f"| {v} | " + " | ".join(f"{e[k][t]:.1f}" for k, t in AP_KEYS) + f" | {r.get('step', e.get('step'))} |")
    counts = sorted({r["eval"].get("num_commands") for r in rows} - {None})
    note = f"One training run per value, evaluated on val ({'/'.join(map(str, counts)) or '?'} commands, pooled AP)."
    return "\n".join(lines) + "\n\n" + note, {"key": key, "values": values, "rows": rows}


AGGREGATION = ("AP is pooled over commands: 100 × correct commands / all commands, a command being correct when "
               "the IoU of its one predicted box is above its class's threshold (Table 1). \"class mean\" is the mean "
               "of the per-class APs. With several runs of one config differing only in `train.seed`, a cell is "
               "mean ± standard deviation over those runs.")


def render(groups: list[dict], eval_names, baseline: str = "MSSG", tags=(), sweeps=()) -> tuple[str, dict]:
    parts, data = [], {"aggregation": AGGREGATION, "sets": {}, "sweeps": []}
    for name in eval_names:
        ap, ap_rows = ap_table(groups, name, tags)
        pair, pair_rows = paired_table(groups, name, baseline, tags)
        parts += [f"## `{name}` ({_counts(groups, name)} commands)", "", AGGREGATION, "", ap, "",
                  f"Paired differences against {baseline} (percentage points ± one standard error over the commands "
                  f"both were evaluated on; per-command correctness averaged over seeds):", "", pair, "",
                  "BEV AP@A by tag (command counts in brackets):", "", tag_table(groups, name), ""]
        data["sets"][name] = {"ap": ap_rows, "paired": pair_rows}
    for folder in sweeps:
        table, sweep = sweep_table(folder)
        parts += [f"## Sweep of `{sweep['key']}` (`{folder}`)", "", table, ""]
        data["sweeps"].append(sweep)
    return "\n".join(parts), data


# ------------------------------------------------------------------------------------------------------- cost

def training_cost(run: Path) -> dict:
    """Steps, wall and CPU seconds of a run's training, summed over its --resume segments (each restarts its clock
    at 0). steps/s = the final step / the summed wall time: exact for an uninterrupted run; after a resume the
    replayed steps count once and their time twice."""
    every = _metrics_records(Path(run))
    records = [r for r in every if r.get("type") == "train"]
    gflops = [r["matmul_gflops"] for r in every if r.get("type") == "machine"]  # one per segment (none in older runs)
    wall = cpu = 0.0
    for prev, r in zip(records, records[1:] + [None]):
        if r is None or r.get("elapsed_s", 0.0) < prev.get("elapsed_s", 0.0) or r["step"] <= prev["step"]:
            wall, cpu = wall + prev.get("elapsed_s", 0.0), cpu + prev.get("cpu_s", 0.0)  # the end of a segment
    steps = records[-1]["step"] if records else 0
    return {"run": str(run), "steps": steps, "wall_s": wall, "cpu_s": cpu,
            "steps_per_s": steps / wall if wall > 0 else math.nan, "matmul_gflops": gflops}


def cost_table(runs) -> str:
    lines = ["| run | steps | wall s | CPU s | steps/s | matmul GFLOP/s |", "|---|---:|---:|---:|---:|---:|"]
    total_wall = total_cpu = 0.0
    for run in runs:
        c = training_cost(run)
        total_wall, total_cpu = total_wall + c["wall_s"], total_cpu + c["cpu_s"]
        gflops = " / ".join(f"{g:.1f}" for g in c["matmul_gflops"]) or "-"
        lines.append(f"| `{c['run']}` | {c['steps']} | {c['wall_s']:.0f} | {c['cpu_s']:.0f} | {c['steps_per_s']:.2f} "
                     f"| {gflops} |")
    lines.append(f"| total | | {total_wall:.0f} | {total_cpu:.0f} | | |")
    return "\n".join(lines) + ("\n\nTraining only (from metrics.jsonl, up to the last logged step; evaluation not "
                               "included). CPU s is the training's CPU time (all its threads; under torchrun, "
                               "all its ranks). matmul GFLOP/s: a 2048^2 fp32 matmul on each process's threads "
                               "at the start of each --resume segment, the mean over processes (- for a run "
                               "that predates it): the reference its steps/s holds with.")


# -------------------------------------------------------------------------------------- simulated-data analyses

def _sim_meta(dataroot: Path) -> dict:
    path = Path(dataroot) / "sim" / "meta.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing: the colour analyses need a simulated dataroot (training.sim "
                                f"writes every object's colour there)")
    return load_json(path, "simulator sidecar")


def _commands(dataroot: Path, commands: Path | None, split: str):
    from training.data.talk2car import load_commands, split_by_super_class

    path = commands or Path(dataroot) / "talk2car" / f"{split}_commands.json"
    return split_by_super_class(load_commands(path))[0]


def colour_groups(dataroot: Path, commands: Path | None = None, split: str = "val") -> dict[str, str]:
    """{command_token: "target" | "other object"} for the `color` commands: does the command's first colour word
    (models.attributes' ``label_rule`` "first") name the target's colour?"""
    from models.attributes import AttributeVocabulary

    colours = {k: v.get("colour") for k, v in _sim_meta(dataroot)["annotations"].items()}
    vocab = AttributeVocabulary(rule="first")
    out = {}
    for c in _commands(dataroot, commands, split):
        if "color" not in c.tags:
            continue
        k = vocab.label(c.command)
        names = [] if k == len(vocab) else vocab.words[k].split("|")
        out[c.command_token] = "target" if colours.get(c.box_token) in names else "other object"
    return out


def colours_table(groups: list[dict], name: str, split_of: dict[str, str]) -> str:
    kinds = ("target", "other object")
    counts = {k: sum(v == k for v in split_of.values()) for k in kinds}
    lines = ["| Method | " + " | ".join(f"first colour word is the {k}'s ({counts[k]})" for k in kinds) + " |",
             "|---|---:|---:|"]
    for g in groups:
        c = correctness(g, name)
        if c is None:
            lines.append(f"| {g['label']} | - | - |")
            continue
        cells = []
        for k in kinds:
            tokens = [t for t, v in split_of.items() if v == k and t in c]
            cells.append(f"{100.0 * np.mean([c[t][('bev', 'A')] for t in tokens]):.1f}" if tokens else "-")
        lines.append(f"| {g['label']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + (f"\n\nBEV AP@A (pooled) on the `color` commands of `{name}`, split by whether the "
                               "command's first colour word (the attribute label, models.attributes) is the target's "
                               "colour or another object's (\"the car behind the white van\").")


LANDING = ("the target", "a same-class object of another colour", "a same-class object of the same colour",
           "another class / nothing")


def landing_counts(dataroot: Path, predictions: list[dict], commands: Path | None = None, split: str = "val",
                   tag: str | None = "color", radius: float = 2.0) -> dict[str, int]:
    """Where each prediction of the ``tag`` commands lands (see :data:`LANDING`): the nearest annotated object
    within ``radius`` m (BEV centre distance) of the predicted centre."""
    from training.classes import to_super_class
    from training.data.builder import build_source
    from training.data.nuscenes import annotation_box_in_lidar

    colours = {k: v.get("colour") for k, v in _sim_meta(dataroot)["annotations"].items()}
    source = build_source({"data": {"dataroot": str(dataroot), "front_camera_filter": False}})
    path = commands or source.commands_path(split)
    dataset = source.split(split, commands=path)
    nusc = source.nusc
    by_token = {p["command_token"]: np.asarray(p["center"], dtype=np.float64) for p in predictions}
    objects: dict[str, list] = {}
    counts = dict.fromkeys(LANDING, 0)
    for i, c in enumerate(dataset.commands):
        if tag and tag not in c.tags:
            continue
        center = by_token.get(c.command_token)
        if center is None:
            counts[LANDING[3]] += 1
            continue
        key = dataset.keyframe(i)
        if key.lidar_token not in objects:
            lidar_sd = nusc.get("sample_data", key.lidar_token)
            objects[key.lidar_token] = [
                (t, annotation_box_in_lidar(nusc, t, lidar_sd)[:2], to_super_class(nusc.get("sample_annotation", t)
                                                                                   ["category_name"]))
                for t in nusc.get("sample", key.sample_token)["anns"]]
        near = [(float(np.linalg.norm(xy - center[:2])), t, cls) for t, xy, cls in objects[key.lidar_token]]
        near = [n for n in near if n[0] <= radius]
        if not near:
            counts[LANDING[3]] += 1
            continue
        _, token, cls = min(near)
        if token == c.box_token:
            counts[LANDING[0]] += 1
        elif cls == c.super_class:
            counts[LANDING[1] if colours.get(token) != colours.get(c.box_token) else LANDING[2]] += 1
        else:
            counts[LANDING[3]] += 1
    return counts


def landing_table(labels: list[str], counts: list[dict[str, int]], tag: str | None, radius: float) -> str:
    lines = ["| where the prediction lands | " + " | ".join(labels) + " |", "|---|" + "---:|" * len(labels)]
    totals = [max(1, sum(c.values())) for c in counts]
    for kind in LANDING:
        lines.append(f"| {kind} | " + " | ".join(f"{100.0 * c[kind] / n:.1f} %" for c, n in zip(counts, totals)) + " |")
    return "\n".join(lines) + (f"\n\nOn the {sum(counts[0].values()) if counts else 0} "
                               f"{f'`{tag}` ' if tag else ''}commands: the nearest annotated object within {radius:g} m "
                               "(BEV centre distance) of the predicted centre.")


def noun_names(dataroot: Path, commands: Path, grammar: str, split: str = "val") -> dict[str, tuple[str, str]]:
    """{command_token: (program noun, name)}: the first of ``grammar``'s names for the command's program noun in its
    words (the longest at a position, so "pickup truck" before "pickup"); a command with none of them (a typo in
    it) is left out."""
    import re

    from training.sim.wording import GRAMMARS

    if grammar not in GRAMMARS:
        raise ValueError(f"unknown grammar {grammar!r}; known: {sorted(GRAMMARS)}")
    names = GRAMMARS[grammar].nouns
    programs = _sim_meta(dataroot)["commands"]
    out = {}
    for c in _commands(dataroot, commands, split):
        if c.command_token not in programs:
            raise ValueError(f"command {c.command_token} of {commands} is not in {dataroot}/sim/meta.json: "
                             "--commands must word that dataroot's programs")
        key = programs[c.command_token]["program"]["noun"]
        text = " " + re.sub(r"[^a-z ]+", " ", c.command.lower()) + " "
        found = [(text.find(f" {n} "), -len(n), n) for n in set(names[key]) if f" {n} " in text]
        if found:
            out[c.command_token] = (key, min(found)[2])
    return out


def nouns_table(groups: list[dict], eval_names, name_of: dict[str, tuple[str, str]]) -> str:
    """BEV AP@A per (program noun, name) on each evaluated set, correctness averaged over every run of ``groups``."""
    sets = []
    for name in eval_names:
        per_run = [c for g in groups if (c := correctness(g, name)) is not None]
        if not per_run:
            raise ValueError(f"no run has {name} with its per-command results")
        sets.append({t: np.mean([c[t][("bev", "A")] for c in per_run if t in c]) for t in name_of
                     if any(t in c for c in per_run)})
    by_name: dict[tuple[str, str], list[str]] = {}
    for token, key in name_of.items():
        by_name.setdefault(key, []).append(token)
    lines = ["| noun | name | commands | " + " | ".join(f"`{n}`" for n in eval_names) + " |",
             "|---|---|---:|" + "---:|" * len(eval_names)]
    for (noun, name), tokens in sorted(by_name.items()):
        cells = []
        for scores in sets:
            hit = [scores[t] for t in tokens if t in scores]
            cells.append(f"{100.0 * np.mean(hit):.1f}" if hit else "-")
        lines.append(f"| {noun} | {name} | {len(tokens)} | " + " | ".join(cells) + " |")
    runs = sum(len(g["runs"]) for g in groups)
    return "\n".join(lines) + (f"\n\nBEV AP@A (pooled) per name of the referred object, the commands' correctness "
                               f"averaged over {runs} run(s).")


# -------------------------------------------------------------------------------------------------------- CLI

def _write(text: str, out: Path | None) -> None:
    print(text, end="" if text.endswith("\n") else "\n")
    if out:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text if text.endswith("\n") else text + "\n", encoding="utf-8")
        log.info("wrote %s", out)


def main(argv=None) -> int:
    """Exit codes: training.cli (0 done, 2 bad input, 1 failure while running)."""
    from training.cli import run_main

    return run_main(_main, argv)


def _tables_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m training.report", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", nargs="+", default=[], type=Path, help="training run folders (optional with --sweep)")
    p.add_argument("--eval", dest="evals", nargs="+", default=["val.json"], metavar="NAME",
                   help="evaluated sets: RUN/NAME, training.evaluate --json results (val.json: training's own)")
    p.add_argument("--baseline", default="MSSG", help="the method label the paired differences are taken against")
    p.add_argument("--tag", dest="tags", nargs="+", default=[], metavar="TAG",
                   help="BEV AP@A columns (and paired differences) on the commands of each tag, e.g. color")
    p.add_argument("--sweep", dest="sweeps", nargs="+", default=[], type=Path, metavar="DIR",
                   help="training.sweep folders (sweep.json) to add as tables, every swept value listed")
    p.add_argument("--out", type=Path, help="write the markdown here (it is printed too), e.g. docs/results.md")
    p.add_argument("--json", type=Path, help="also write every number of the tables as JSON")
    return p


def _sub_parser(name: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=f"python -m training.report {name}", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", nargs="+", required=True, type=Path, help="training run folders")
    p.add_argument("--out", type=Path, help="write the markdown here (it is printed too)")
    if name in ("colours", "landing", "nouns"):
        p.add_argument("--dataroot", required=True, type=Path, help="the simulated dataroot the runs were evaluated on")
        p.add_argument("--commands", type=Path, help="its command file (default DATAROOT/talk2car/SPLIT_commands.json)")
        p.add_argument("--split", default="val", help="command split of the dataroot")
    if name == "colours":
        p.add_argument("--eval", dest="eval_name", default="heldout.json", metavar="NAME",
                       help="the evaluated set: RUN/NAME with per-command results")
    if name == "landing":
        p.add_argument("--predictions", default="heldout_predictions.json", metavar="NAME",
                       help="RUN/NAME: the predictions on that dataroot (training.evaluate --predictions-out)")
        p.add_argument("--tag", default="color", help="only the commands of this tag ('' for all)")
        p.add_argument("--radius", type=float, default=2.0, help="m: farther objects do not count as landed on")
    if name == "nouns":
        p.add_argument("--grammar", default="heldout", help="the grammar that worded --commands (training.sim.reword)")
        p.add_argument("--eval", dest="eval_names", nargs="+", required=True, metavar="NAME",
                       help="evaluated sets (RUN/NAME with per-command results) scored on the --commands' commands")
    return p


def _main(argv=None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in SUBCOMMANDS:
        name, args = argv[0], _sub_parser(argv[0]).parse_args(argv[1:])
        if name == "cost":
            _write(cost_table(args.runs), args.out)
        elif name == "nouns":
            if args.commands is None:
                raise ValueError("nouns needs --commands: the command file --grammar worded")
            groups = group_runs([read_run(r, args.eval_names) for r in args.runs])
            name_of = noun_names(args.dataroot, args.commands, args.grammar, args.split)
            _write(nouns_table(groups, args.eval_names, name_of), args.out)
        elif name == "colours":
            groups = group_runs([read_run(r, [args.eval_name]) for r in args.runs])
            split_of = colour_groups(args.dataroot, args.commands, args.split)
            _write(colours_table(groups, args.eval_name, split_of), args.out)
        else:
            labels, paths, counts = [], [], []
            for run in args.runs:
                r = read_run(run, [])
                predictions = load_json(Path(run) / args.predictions, "predictions")
                labels.append(r["label"] or r["config_name"])
                paths.append(r["run"])
                counts.append(landing_counts(args.dataroot, predictions, args.commands, args.split, args.tag or None,
                                             args.radius))
            _write(landing_table(distinct_labels(labels, paths), counts, args.tag or None, args.radius), args.out)
        return 0
    parser = _tables_parser()
    args = parser.parse_args(argv)
    if not args.runs and not args.sweeps:
        parser.error("give --runs and/or --sweep")
    groups = group_runs([read_run(r, args.evals) for r in args.runs])
    if args.runs and not groups:
        raise ValueError("none of --runs is a grounding method")
    evals = args.evals if groups else []
    text, data = render(groups, evals, args.baseline, args.tags, args.sweeps)
    shown = [a for i, a in enumerate(argv) if a not in ("--out", "--json") and (i == 0 or argv[i - 1] not in
                                                                                ("--out", "--json"))]
    header = ("# Results\n\nRendered by `python -m training.report " + " ".join(shown) + "` from the runs' JSON files; "
              "do not edit by hand.\n\n")
    _write(header + text, args.out)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(data, indent=1) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
