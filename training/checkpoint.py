"""Train-side checkpoint code: build a model with its loss attached, write checkpoints and resumable state.

Reading a checkpoint (and building a model without a loss) is the runtime's, in ``models.checkpoint``;
this module adds what only training needs. A checkpoint directory (see ``models.checkpoint``) may also
hold the training state:

    training_state.json            optimizer/scheduler state and extras, tensors
    training_state.safetensors     replaced by references into this file

Every write goes to a temporary sibling directory first and is then renamed into place, so a killed
process leaves either the old or the new checkpoint, never a half-written one.
"""
from __future__ import annotations

import copy
import json
import os
import shutil
import uuid
from pathlib import Path
from typing import Any, Callable, Optional

import torch
from safetensors.torch import save_file
from torch import nn

from models import checkpoint as runtime
from models.checkpoint import CONFIG_FILE, TEXT_DIR, WEIGHTS_FILE, resolve_text_encoder_path
from models.registry import call_with_config
from training.losses import LOSSES, DetectionLoss

STATE_JSON = "training_state.json"
STATE_TENSORS = "training_state.safetensors"


def attach_loss(model: nn.Module, config: dict) -> nn.Module:
    """Give a model (fresh, or loaded by ``models.checkpoint.load_model``) the loss of its ``model.type``,
    built from the ``model.loss`` keys; returns the model."""
    model.criterion = call_with_config(LOSSES.get(runtime.model_type(config), "model.type"), "model.loss",
                                       **(config["model"].get("loss") or {}))
    if getattr(model, "aux_detection", None) is not None:  # MSSG's context supervision: the detector's loss
        model.aux_detection.criterion = DetectionLoss()
    return model


def build_model(config: dict) -> nn.Module:
    """A fresh model from a full config, with its loss attached (what training builds)."""
    return attach_loss(runtime.build_model(config), config)


# --------------------------------------------------------------------------------------------- writing


def _atomic_directory(out_dir: Path, write: Callable[[Path], None]) -> Path:
    """Write into a temp sibling, then swap it in; an existing non-checkpoint folder is never replaced."""
    out_dir = Path(out_dir)
    if out_dir.exists() and (not out_dir.is_dir() or (any(out_dir.iterdir())
                                                      and not (out_dir / CONFIG_FILE).is_file())):
        raise FileExistsError(f"{out_dir} exists and is not a checkpoint directory; refusing to replace it")
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_dir.parent / f".{out_dir.name}.tmp-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        write(tmp)
        if out_dir.exists():
            old = out_dir.parent / f".{out_dir.name}.old-{uuid.uuid4().hex[:8]}"
            os.replace(out_dir, old)
            os.replace(tmp, out_dir)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir


def _save_tensors(tensors: dict, path: Path, metadata: Optional[dict] = None) -> None:
    """safetensors writes owner-only (0600) files whatever the umask; give them the usual mode so a node
    running as another user can read the checkpoint."""
    save_file(tensors, str(path), metadata=metadata)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, 0o666 & ~umask)


def _write_checkpoint(folder: Path, model: nn.Module, config: dict) -> None:
    runtime.model_type(config)
    config = copy.deepcopy(config)
    text_cfg = config["model"].get("text_encoder")
    if text_cfg is not None and (text_cfg.get("pretrained") is None
                                 or Path(text_cfg["pretrained"]).expanduser().is_dir()):
        config.setdefault("provenance", {})["text_encoder_source"] = str(resolve_text_encoder_path(text_cfg))
    (folder / CONFIG_FILE).write_text(json.dumps(config, indent=2), encoding="utf-8")
    tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    _save_tensors(tensors, folder / WEIGHTS_FILE, metadata={"format": "pt"})
    text_encoder = getattr(model, "text_encoder", None)
    if text_encoder is None:
        return
    text_encoder.tokenizer.save_pretrained(str(folder / TEXT_DIR))
    if hasattr(text_encoder, "bert"):
        text_encoder.bert.config.save_pretrained(str(folder / TEXT_DIR))


def save_model(model: nn.Module, config: dict, out_dir) -> Path:
    """Write a self-contained checkpoint directory atomically; returns its path."""
    return _atomic_directory(Path(out_dir), lambda tmp: _write_checkpoint(tmp, model, config))


# ------------------------------------------------------------------------------------- training state


def _flatten(value: Any, tensors: dict[str, torch.Tensor], where: str) -> Any:
    """Nested state (dicts, lists, tuples, scalars, tensors) -> JSON, tensors moved into ``tensors``."""
    if torch.is_tensor(value):
        key = f"t{len(tensors)}"
        tensors[key] = value.detach().cpu().contiguous().clone()
        return {"__tensor__": key}
    if isinstance(value, dict):
        if all(isinstance(k, str) and not k.startswith("__") for k in value):
            return {k: _flatten(v, tensors, f"{where}.{k}") for k, v in value.items()}
        items = []
        for k, v in value.items():
            if not isinstance(k, (str, int, float, bool)) and k is not None:
                raise TypeError(f"training state: key {k!r} at {where} is not a JSON scalar")
            items.append([k, _flatten(v, tensors, f"{where}[{k!r}]")])
        return {"__items__": items}
    if isinstance(value, tuple):
        return {"__tuple__": [_flatten(v, tensors, f"{where}[{i}]") for i, v in enumerate(value)]}
    if isinstance(value, list):
        return [_flatten(v, tensors, f"{where}[{i}]") for i, v in enumerate(value)]
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise TypeError(f"training state: {where} is a {type(value).__name__}, which cannot be stored without pickle")


def _unflatten(value: Any, tensors: dict[str, torch.Tensor], path: Path) -> Any:
    if isinstance(value, dict):
        if "__tensor__" in value:
            if value["__tensor__"] not in tensors:
                raise ValueError(f"{path}: tensor {value['__tensor__']!r} is referenced but missing")
            return tensors[value["__tensor__"]]
        if "__items__" in value:
            return {k: _unflatten(v, tensors, path) for k, v in value["__items__"]}
        if "__tuple__" in value:
            return tuple(_unflatten(v, tensors, path) for v in value["__tuple__"])
        return {k: _unflatten(v, tensors, path) for k, v in value.items()}
    if isinstance(value, list):
        return [_unflatten(v, tensors, path) for v in value]
    return value


def save_training_state(out_dir, model: nn.Module, config: dict, optimizer: torch.optim.Optimizer,
                        scheduler=None, extra: Optional[dict] = None) -> Path:
    """Checkpoint + optimizer/scheduler state + ``extra`` (step, best metric, ...) in one atomic write."""
    tensors: dict[str, torch.Tensor] = {}
    state = _flatten({"optimizer": optimizer.state_dict(),
                      "scheduler": scheduler.state_dict() if scheduler is not None else None,
                      "extra": dict(extra or {})}, tensors, "state")

    def write(folder: Path) -> None:
        _write_checkpoint(folder, model, config)
        _save_tensors(tensors, folder / STATE_TENSORS)
        (folder / STATE_JSON).write_text(json.dumps(state, indent=1), encoding="utf-8")

    return _atomic_directory(Path(out_dir), write)


def read_training_extra(state_dir) -> dict:
    """``extra`` of a training state (step, best, schedule length) without loading any tensor."""
    state_dir = runtime.checkpoint_dir(state_dir)
    raw = runtime.read_json(state_dir / STATE_JSON)
    if not isinstance(raw, dict) or not isinstance(raw.get("extra"), dict):
        raise ValueError(f"{state_dir / STATE_JSON} lacks the extra section")
    return raw["extra"]


def load_training_state(state_dir, model: nn.Module, optimizer: Optional[torch.optim.Optimizer] = None,
                        scheduler=None) -> dict:
    """Restore model weights (and optimizer/scheduler state when given) in place; returns ``extra``."""
    state_dir = runtime.checkpoint_dir(state_dir)
    raw = runtime.read_json(state_dir / STATE_JSON)
    state = _unflatten(raw, runtime.read_tensors(state_dir / STATE_TENSORS), state_dir / STATE_JSON)
    if not isinstance(state, dict) or not {"optimizer", "scheduler", "extra"} <= set(state):
        raise ValueError(f"{state_dir / STATE_JSON} lacks the optimizer/scheduler/extra sections")
    runtime.load_weights(model, state_dir / WEIGHTS_FILE)
    if optimizer is not None:
        optimizer.load_state_dict(state["optimizer"])
    if scheduler is not None:
        if state["scheduler"] is None:
            raise ValueError(f"{state_dir / STATE_JSON} holds no scheduler state but a scheduler was given")
        scheduler.load_state_dict(state["scheduler"])
    return state["extra"]
