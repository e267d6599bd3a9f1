"""Composable YAML configs (mmdetection3d style).

A config file may list ``_base_: [a.yaml, b.yaml]`` (paths relative to itself, or bare names found in
``training/configs``); bases are merged in order, then the file itself, dicts recursively, everything else
replaced. ``--set a.b.c=value`` overrides are applied last, with ``value`` parsed as YAML so numbers, bools
and lists keep their types.
"""
from __future__ import annotations

import copy
from pathlib import Path
from typing import Any, Iterable

import yaml

CONFIG_DIR = Path(__file__).resolve().parent / "configs"


def resolve_config_path(name: str | Path, relative_to: Path | None = None) -> Path:
    """Find a config by path, relative path, or bare name in training/configs."""
    candidates = [Path(name)]
    if relative_to is not None:
        candidates.append(relative_to / name)
    candidates += [CONFIG_DIR / name, CONFIG_DIR / f"{name}.yaml"]
    for path in candidates:
        if path.is_file():
            return path.resolve()
    raise FileNotFoundError(f"config {name!r} not found (looked in: {', '.join(str(c) for c in candidates)})")


def merge(base: dict, override: dict) -> dict:
    """Recursive dict merge; values of ``override`` win, nested dicts merge."""
    out = copy.deepcopy(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def _load_file(path: Path, seen: tuple[Path, ...]) -> dict:
    if path in seen:
        raise ValueError(f"config {path} includes itself through _base_: {' -> '.join(map(str, seen + (path,)))}")
    with open(path, encoding="utf-8") as f:
        data = yaml.safe_load(f) or {}
    if not isinstance(data, dict):
        raise ValueError(f"config {path} must be a YAML mapping, got {type(data).__name__}")
    bases = data.pop("_base_", [])
    if isinstance(bases, str):
        bases = [bases]
    merged: dict = {}
    for base in bases:
        merged = merge(merged, _load_file(resolve_config_path(base, path.parent), seen + (path,)))
    return merge(merged, data)


def apply_overrides(config: dict, overrides: Iterable[str]) -> dict:
    """Apply ``key.sub=value`` strings; the value is parsed as YAML."""
    out = copy.deepcopy(config)
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"--set expects key=value, got {item!r}")
        dotted, raw = item.split("=", 1)
        keys = dotted.strip().split(".")
        node = out
        for key in keys[:-1]:
            child = node.setdefault(key, {})
            if not isinstance(child, dict):
                raise ValueError(f"--set {item!r}: {key!r} is not a section (it is {child!r})")
            node = child
        node[keys[-1]] = yaml.safe_load(raw)
    return out


def load_config(path: str | Path, overrides: Iterable[str] = ()) -> dict[str, Any]:
    """Load a config with its ``_base_`` chain and ``--set`` overrides applied."""
    resolved = resolve_config_path(path)
    config = apply_overrides(_load_file(resolved, ()), overrides)
    config.setdefault("name", resolved.stem)
    return config
