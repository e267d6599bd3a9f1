"""Train a grounding model from a YAML config.

    python -m training.train --config mssg_sim.yaml --out runs/mssg
    torchrun --nproc_per_node=2 -m training.train --config mssg_sim.yaml --out runs/mssg

Writes RUN/metrics.jsonl (one JSON record per log step and per evaluation, and before the first step of the run and
of each --resume a ``machine`` record: the 2048^2 matmul GFLOP/s its steps/s are to be read with), RUN/model/
(config.json + model.safetensors: the last checkpoint, or with ``data.dev_fraction`` the best by BEV AP@A on the dev
split, scene-disjoint from train and never val) and RUN/last/ (the latest checkpoint plus optimizer/scheduler/step
state, so --resume continues at the step where a killed run stopped). Once RUN/model is fixed it is evaluated on
val, once: the last ``eval`` record (``"split": "val"``), RUN/val.json (as training.evaluate --json writes it),
RUN/val_per_command.json (as its --per-command-out writes it) and RUN/val_predictions.json. Periodic evaluations
(``train.eval_every_epochs``) run on dev and need ``data.dev_fraction``.
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from models.inputs import collate, collate_grouped
from training import distributed as dist_utils
from models.checkpoint import load_weights
from training.checkpoint import build_model, load_training_state, read_training_extra, save_model, save_training_state
from training.config import load_config
from training.data.builder import build_training_splits
from training.data.grouped import grouped_epoch_batches, keyframe_groups, load_group
from training.inference import predict_dataset
from training.machine import matmul_gflops
from training.metrics import format_tables, per_command_results, summarize, write_json

log = logging.getLogger("training.train")
# per-step loss counts summed over the run and logged as KEY_total (GBD: samples without a proposal above the
# class's Type A threshold; MSSG: GT centres outside the BEV grid)
COUNTED_LOSS_KEYS = ("num_skipped",)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m training.train",
        description="Train a LiDAR grounding model (MSSG, GBD, detector) from a YAML config. The config composes "
                    "with _base_ and any key can be overridden with --set. RUN/model/ is the last checkpoint, or "
                    "with data.dev_fraction the best by BEV AP@A on the dev split (scene-disjoint, carved from "
                    "train; evaluated every train.eval_every_epochs epochs and at the end), never selected on val; "
                    "it is then evaluated on val once (RUN/val.json, val_per_command.json, val_predictions.json); the "
                    "latest state in RUN/last/ for --resume.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--config", required=True, help="config YAML: a path or a name in training/configs (mssg_sim.yaml)")
    p.add_argument("--out", required=True, type=Path, help="run directory (created)")
    p.add_argument("--dataroot", help="nuScenes-format dataroot (overrides data.dataroot)")
    p.add_argument("--version", help="dataset version folder (default: the single v1.0-* folder in the dataroot)")
    p.add_argument("--max-steps", type=int, help="stop after this many optimizer steps (caps the schedule too)")
    p.add_argument("--resume", action="store_true", help="continue from RUN/last/ at the step it stopped")
    p.add_argument("--init-from", type=Path, metavar="MODEL_DIR",
                   help="initialise matching weights (same name and shape) from another checkpoint, e.g. a detector")
    p.add_argument("--init-only", nargs="+", metavar="PREFIX",
                   help="with --init-from: copy only the tensors under these module prefixes, e.g. image_branch "
                        "(a detection-pre-trained image encoder without the detector's point branch)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key, e.g. --set train.epochs=2 --set model.loss.gamma=0.2")
    p.add_argument("--device", default=None, help="cpu, cuda, cuda:1 (default: cuda when available)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    return p


class MetricsLog:
    """Append-only JSON lines; only rank 0 writes."""

    def __init__(self, path: Path, enabled: bool):
        self.path, self.enabled = path, enabled

    def write(self, record: dict) -> None:
        if self.enabled:
            with open(self.path, "a", encoding="utf-8") as f:
                f.write(json.dumps(record) + "\n")


def epoch_batches(n: int, batch_size: int, epoch: int, seed: int, rank: int = 0, world: int = 1) -> list[list[int]]:
    """Deterministic per-epoch shuffle, sharded by rank; resuming replays the same order."""
    order = np.random.default_rng(seed + epoch).permutation(n)
    per_rank = len(order) // world if world > 1 else len(order)
    order = order[rank * per_rank:(rank + 1) * per_rank] if world > 1 else order
    return [order[i:i + batch_size].tolist() for i in range(0, len(order) - batch_size + 1, batch_size)] or \
        ([order.tolist()] if len(order) else [])


def under(name: str, prefix: str) -> bool:
    """Whether parameter ``name`` lies under the module prefix (``text_encoder`` holds ``text_encoder.x``, not
    ``text_encoder2.x``): the one reading of a prefix for ``train.lr_scale``, ``train.freeze`` and ``--init-only``."""
    return name == prefix or name.startswith(prefix + ".")


def param_groups(model: torch.nn.Module, lr: float, lr_scale: dict | None) -> list[dict]:
    """One group per `train.lr_scale` prefix (e.g. {text_encoder: 0.05}: pretrained BERT layers fine-tuned
    at 1/20 of the lr, so the language features are adapted rather than overwritten), plus the rest at lr."""
    lr_scale = {str(k): float(v) for k, v in (lr_scale or {}).items()}
    groups = {prefix: [] for prefix in lr_scale}
    rest = []
    for name, param in model.named_parameters():
        if not param.requires_grad:
            continue
        prefix = next((pre for pre in lr_scale if under(name, pre)), None)
        (groups[prefix] if prefix is not None else rest).append(param)
    empty = [pre for pre, params in groups.items() if not params]
    if empty:
        raise ValueError(f"train.lr_scale: no trainable parameters under {empty} "
                         f"(top-level modules: {sorted({n.split('.')[0] for n, _ in model.named_parameters()})})")
    return [{"params": rest, "lr": lr}] + [{"params": groups[pre], "lr": lr * lr_scale[pre], "name": pre}
                                           for pre in lr_scale]


def freeze(model: torch.nn.Module, prefixes) -> int:
    """``train.freeze``: parameter-name prefixes kept at their initial values (no gradient, no optimizer state),
    e.g. the text encoder's 11.7M-row word embeddings (``text_encoder.bert.embeddings.word_embeddings``): their
    dense gradient and update were a sixth of a main-job step, and a frozen pretrained vocabulary keeps the words
    training never uses where the pretraining put them. Returns the number of parameters frozen."""
    frozen = 0
    for prefix in prefixes or []:
        hits = [p for name, p in model.named_parameters() if under(name, prefix)]
        if not hits:
            raise ValueError(f"train.freeze: no parameters under {prefix!r}")
        for param in hits:
            param.requires_grad_(False)
            frozen += param.numel()
    return frozen


def build_optimizer(train_cfg: dict, model: torch.nn.Module, total_steps: int):
    opt_type = train_cfg.get("optimizer", "adamw").lower()
    lr = float(train_cfg.get("lr", 1e-3))
    wd = float(train_cfg.get("weight_decay", 0.01))
    params = param_groups(model, lr, train_cfg.get("lr_scale"))
    if opt_type == "adamw":
        # fused: one kernel over all parameters instead of a Python loop over them; on CPU the loop was a third of
        # a main-job step (134 vs 28 ms per update of the 15.8M parameters at 1 thread), same arithmetic
        optimizer = torch.optim.AdamW(params, lr=lr, weight_decay=wd, betas=(0.95, 0.99), fused=True)
    elif opt_type == "sgd":
        optimizer = torch.optim.SGD(params, lr=lr, momentum=float(train_cfg.get("momentum", 0.9)), weight_decay=wd)
    else:
        raise ValueError(f"train.optimizer must be adamw or sgd, got {opt_type!r}")
    sched_type = train_cfg.get("schedule", "onecycle").lower()
    if sched_type == "onecycle":
        low, high = train_cfg.get("momentum_range", [0.85, 0.95])
        scheduler = torch.optim.lr_scheduler.OneCycleLR(
            optimizer, max_lr=[group["lr"] for group in optimizer.param_groups], total_steps=max(total_steps, 1),
            pct_start=float(train_cfg.get("pct_start", 0.4)),
            base_momentum=low, max_momentum=high, div_factor=float(train_cfg.get("div_factor", 10.0)),
            final_div_factor=float(train_cfg.get("final_div_factor", 100.0)), cycle_momentum=True)
    elif sched_type == "step":
        # milestones are given in fractions of the schedule so they scale with epochs (paper: epoch 16 of 20)
        milestones = [max(1, int(f * total_steps)) for f in train_cfg.get("milestones", [0.8])]
        scheduler = torch.optim.lr_scheduler.MultiStepLR(optimizer, milestones, gamma=float(train_cfg.get("lr_drop", 0.1)))
    elif sched_type == "constant":
        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda _: 1.0)
    else:
        raise ValueError(f"train.schedule must be onecycle, step or constant, got {sched_type!r}")
    return optimizer, scheduler


def init_from(model: torch.nn.Module, model_dir: Path, only=None) -> dict:
    """Copy every tensor whose name and shape match (e.g. point encoder + backbone of a detector); with
    ``only``, just those under these prefixes (each must match at least one tensor)."""
    from safetensors.torch import load_file

    path = Path(model_dir) / "model.safetensors"
    if not path.is_file():
        raise FileNotFoundError(f"--init-from: {path} does not exist (expected a checkpoint directory)")
    source = load_file(str(path))
    if only:
        prefixes = [str(pre).rstrip(".") for pre in only]
        kept = {k: v for k, v in source.items() if any(under(k, pre) for pre in prefixes)}
        empty = [pre for pre in prefixes if not any(under(k, pre) for k in kept)]
        if empty:
            raise ValueError(f"--init-only: {path} has no tensors under {empty} "
                             f"(its top-level modules: {sorted({k.split('.')[0] for k in source})})")
        source = kept
    if hasattr(model, "load_pretrained"):  # models that map names themselves (GBD: detector.* <- a detector)
        return model.load_pretrained(source)
    own = model.state_dict()
    matched = {k: v for k, v in source.items() if k in own and own[k].shape == v.shape}
    own.update(matched)
    model.load_state_dict(own)
    skipped = sorted(set(source) - set(matched))
    return {"loaded": len(matched), "skipped": len(skipped), "total_in_model": len(own)}


def resume_state(state_dir: Path, model, optimizer, scheduler, total_steps: int) -> dict:
    """Restore RUN/last. When the schedule length changed (another --max-steps or epochs), the saved
    scheduler would run past its end, so a fresh schedule of the new length is fast-forwarded instead."""
    saved_total = read_training_extra(state_dir).get("total_steps")
    same_length = saved_total is None or int(saved_total) == total_steps
    state = load_training_state(state_dir, model, optimizer, scheduler if same_length else None)
    if not same_length:
        log.warning("schedule length changed from %d to %d steps: the lr schedule continues on the new length",
                    int(saved_total), total_steps)
        scheduler.last_epoch = int(state["step"])
    return state


def evaluate_split(model, dataset, config: dict, device: str, progress: bool, split: str = "dev"):
    """(result, predictions, per-command rows) of a model on one split (``eval.max_commands`` caps it)."""
    eval_cfg = config.get("eval", {})
    limit = eval_cfg.get("max_commands")
    indices = list(range(len(dataset)))[:limit] if limit else None
    predictions, annotations = predict_dataset(model, dataset, batch_size=int(eval_cfg.get("batch_size", 4)),
                                               device=device, indices=indices, progress=progress, desc=f"eval {split}")
    rows = per_command_results(predictions, annotations)
    return summarize(rows), predictions, rows


def run_evaluation(model, dataset, config: dict, device: str, progress: bool, split: str = "dev") -> dict:
    return evaluate_split(model, dataset, config, device, progress, split)[0]


def check_selection(config: dict, dev_set) -> None:
    """Periodic evaluations select the checkpoint, so they need a dev split: val is never a selection set."""
    if int(config.get("train", {}).get("eval_every_epochs", 0) or 0) and dev_set is None:
        raise ValueError("train.eval_every_epochs > 0 needs data.dev_fraction > 0: checkpoints are selected on a "
                         "dev split carved from train, never on val (set e.g. --set data.dev_fraction=0.1, or "
                         "train.eval_every_epochs=0 to keep the last checkpoint)")


def record_train_commands(config: dict) -> None:
    """``provenance.train_commands_sha256``: the train split's command file by content, so that training.report
    groups seeds of one recipe on the same data at different paths (a quick start's dataroot and a copy of it)."""
    import hashlib

    from training.data.builder import build_source

    source = build_source(config)
    if hasattr(source, "commands_path"):
        digest = hashlib.sha256(source.commands_path("train").read_bytes()).hexdigest()
        config.setdefault("provenance", {})["train_commands_sha256"] = digest


def train(args) -> dict:
    config = load_config(args.config, args.overrides)
    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    info = dist_utils.init_distributed(device)
    if info.enabled and device.startswith("cuda"):
        device = f"cuda:{info.local_rank}"
    out: Path = args.out
    if info.is_main:
        out.mkdir(parents=True, exist_ok=True)
    dist_utils.barrier(info)
    progress = info.is_main and not args.quiet
    train_cfg = config.setdefault("train", {})
    seed = int(train_cfg.get("seed", 0))
    torch.manual_seed(seed + info.rank)

    train_set, dev_set, val_set = build_training_splits(config, dataroot=args.dataroot, version=args.version)
    check_selection(config, dev_set)
    record_train_commands(config)
    batch_size = int(train_cfg.get("batch_size", 4))
    epochs = int(train_cfg.get("epochs", 20))
    # train.group_by_keyframe: a step = batch_size keyframes with all their commands (training.data.grouped)
    groups = keyframe_groups(train_set) if train_cfg.get("group_by_keyframe", False) else None
    max_commands = train_cfg.get("max_commands_per_step")

    def batches_of(epoch: int) -> list:
        if groups is not None:
            return grouped_epoch_batches(groups, batch_size, epoch, seed, int(max_commands) if max_commands else None,
                                         info.rank, info.world_size)
        return epoch_batches(len(train_set), batch_size, epoch, seed, info.rank, info.world_size)

    def load_batch(item: list) -> dict:
        if groups is not None:
            return collate_grouped([load_group(train_set, g) for g in item], device=device)
        return collate([train_set[i] for i in item], device=device)

    steps_per_epoch = len(batches_of(0))
    if steps_per_epoch == 0:
        raise ValueError(f"the train split has {len(train_set)} commands, fewer than one batch of {batch_size}")
    if train_cfg.get("steps") is not None:  # train.steps: the schedule in optimizer steps (as many epochs as needed)
        total_steps = int(train_cfg["steps"])
        if total_steps < 1:
            raise ValueError(f"train.steps must be >= 1, got {total_steps}")
        epochs = math.ceil(total_steps / steps_per_epoch)
    else:
        total_steps = epochs * steps_per_epoch
    if args.max_steps is not None:
        total_steps = min(total_steps, args.max_steps)

    model = build_model(config).to(device)
    if args.init_from is not None:
        stats = init_from(model, args.init_from, args.init_only)
        log.info("initialised from %s%s: %s", args.init_from,
                 f" (only {', '.join(args.init_only)})" if args.init_only else "", stats)
        config.setdefault("provenance", {})["init_from"] = str(args.init_from)
        if args.init_only:
            config["provenance"]["init_only"] = list(args.init_only)
    if train_cfg.get("freeze"):
        log.info("train.freeze: %d parameters kept as initialised (%s)", freeze(model, train_cfg["freeze"]),
                 ", ".join(train_cfg["freeze"]))
    optimizer, scheduler = build_optimizer(train_cfg, model, total_steps)
    step, best, best_step = 0, -math.inf, None
    counted: dict[str, float] = {}
    if args.resume:
        if not (out / "last" / "model.safetensors").is_file():
            raise FileNotFoundError(f"--resume: no checkpoint in {out / 'last'}")
        state = resume_state(out / "last", model, optimizer, scheduler, total_steps)
        step, best = int(state["step"]), float(state.get("best", -math.inf))
        best_step = state.get("best_step")
        counted = {k: float(v) for k, v in state.get("counted", {}).items()}
        log.info("resumed from %s at step %d", out / "last", step)
    if info.enabled:  # part of the recipe (a step is batch_size x world samples): training.report tells runs apart
        config.setdefault("provenance", {})["world_size"] = info.world_size
    ddp_model = torch.nn.parallel.DistributedDataParallel(model) if info.enabled else model
    metrics = MetricsLog(out / "metrics.jsonl", info.is_main)
    if info.is_main:
        (out / "config.json").write_text(json.dumps(config, indent=2))
    log_every = int(train_cfg.get("log_every", 10))
    eval_every = int(train_cfg.get("eval_every_epochs", 0))
    save_every = int(train_cfg.get("save_every_steps", 200))

    def save_last() -> None:
        if info.is_main:
            save_training_state(out / "last", model, config, optimizer, scheduler,
                                {"step": step, "best": best, "best_step": best_step, "total_steps": total_steps,
                                 "counted": counted})

    def evaluate_and_keep_best(epoch: int) -> dict:
        """Selection: BEV AP@A on the dev split (never val); without one, RUN/model is the last checkpoint."""
        nonlocal best, best_step
        result = {}
        if info.is_main and dev_set is None:
            save_model(model, config, out / "model")
            best_step = step
        elif info.is_main:
            result = run_evaluation(model, dev_set, config, device, progress, "dev")
            metrics.write({"type": "eval", "step": step, "epoch": epoch, "split": "dev", **result})
            if result["bev_ap"]["A"] > best or not (out / "model" / "model.safetensors").is_file():
                best, best_step = max(best, result["bev_ap"]["A"]), step
                save_model(model, config, out / "model")
            log.info("step %d dev BEV AP@A %.2f (best %.2f at step %s)", step, result["bev_ap"]["A"], best, best_step)
        model.train()
        dist_utils.barrier(info)
        return result

    model.train()
    start_epoch = step // steps_per_epoch
    # the speed reference of this segment's steps/s, measured by every rank on its own threads (training.report cost)
    gflops = dist_utils.all_reduce_mean(matmul_gflops(repeats=3), info, device)
    metrics.write({"type": "machine", "step": step, "matmul_gflops": round(gflops, 1),
                   "threads": torch.get_num_threads(), "world_size": info.world_size})
    bar = tqdm(total=total_steps, initial=step, desc="train", unit="step", disable=not progress, dynamic_ncols=True)
    t0, c0 = time.time(), time.process_time()  # cpu_s: this process's CPU time, comparable on a shared machine
    result: dict = {}
    for epoch in range(start_epoch, epochs):
        if step >= total_steps:
            break
        batches = batches_of(epoch)
        train_set.set_epoch(epoch)  # augmentation draws depend on (seed, epoch, index): resume replays them
        for batch_indices in batches[step - epoch * steps_per_epoch:]:
            batch = load_batch(batch_indices)
            outputs = ddp_model(batch)
            losses = model.loss(outputs, batch)
            optimizer.zero_grad(set_to_none=True)
            losses["loss"].backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), float(train_cfg.get("grad_clip", 10.0)))
            optimizer.step()
            scheduler.step()
            step += 1
            counted["num_commands"] = counted.get("num_commands", 0.0) + len(batch["commands"])  # commands seen
            for key in COUNTED_LOSS_KEYS:  # samples the loss skipped on this rank, kept across --resume
                if key in losses:
                    counted[key] = counted.get(key, 0.0) + float(losses[key])
            if step % log_every == 0 or step == total_steps:
                record = {k: dist_utils.all_reduce_mean(float(v.detach()), info, device) for k, v in losses.items()
                          if torch.is_tensor(v) and v.numel() == 1}
                record.update({f"{k}_total": dist_utils.all_reduce_mean(v, info, device) * info.world_size
                               for k, v in counted.items()})
                # cpu_s: every rank's CPU time together, so that a torchrun run's cost counts all its processes
                cpu_s = dist_utils.all_reduce_mean(time.process_time() - c0, info, device) * info.world_size
                record.update(type="train", step=step, epoch=epoch, lr=scheduler.get_last_lr()[0],
                              elapsed_s=round(time.time() - t0, 2), cpu_s=round(cpu_s, 2))
                metrics.write(record)
                bar.set_postfix(loss=f"{record['loss']:.3f}", lr=f"{record['lr']:.2e}")
            bar.update(1)
            if save_every and step % save_every == 0:
                save_last()
            if step >= total_steps:
                break
        finished_epoch = step == (epoch + 1) * steps_per_epoch
        if eval_every and finished_epoch and (epoch + 1) % eval_every == 0 and step < total_steps:
            evaluate_and_keep_best(epoch)
    bar.close()
    for key, value in counted.items():
        if key not in COUNTED_LOSS_KEYS:
            continue
        total = dist_utils.all_reduce_mean(value, info, device) * info.world_size
        log.info("%d training samples skipped by the loss (%s: GT centre outside the grid, or for GBD no proposal "
                 "above the class's Type A threshold)", round(total), key)
    save_last()
    evaluate_and_keep_best(step // steps_per_epoch)
    result = {}
    if info.is_main:  # RUN/model is fixed now: evaluate it on val, once
        dist_utils.borrow_idle_threads(info)
        selected = "last" if dev_set is None else "best_dev"
        if best_step != step:
            load_weights(model, out / "model" / "model.safetensors")
        result, predictions, rows = evaluate_split(model, val_set, config, device, progress, "val")
        metrics.write({"type": "eval", "step": best_step, "epoch": step // steps_per_epoch, "split": "val",
                       "model": selected, **result})
        write_json(result, out / "val.json")
        write_json(rows, out / "val_per_command.json")
        write_json(predictions, out / "val_predictions.json")
        print(format_tables(result))
        how = "last checkpoint" if dev_set is None else f"best on dev, BEV AP@A {best:.2f}"
        print(f"model (step {best_step}, {how}; val BEV AP@A {result['bev_ap']['A']:.2f}): {out / 'model'}")
    dist_utils.barrier(info)
    dist_utils.shutdown(info)
    return result


def main(argv=None) -> int:
    """Exit codes: training.cli (0 done, 2 bad input, 1 failure while running)."""
    from training.cli import run_main

    return run_main(_main, argv)


def _main(argv=None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.init_only and args.init_from is None:
        parser.error("--init-only needs --init-from MODEL_DIR")
    threads = os.environ.get("OMP_NUM_THREADS")
    if threads:
        torch.set_num_threads(int(threads))
    train(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
