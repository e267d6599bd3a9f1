"""Composable YAML configs (mmdetection3d style).

A config file may list ``_base_: [a.yaml, b.yaml]`` (paths relative to itself, or bare names found in
``training/configs``); bases are merged in order, then the file itself, dicts recursively, everything else
replaced. A base may have ``_base_`` of its own (resolved relative to that base). ``--set a.b.c=value``
overrides are applied last, with ``value`` parsed as YAML so numbers, bools and lists keep their types.

A ``_base_`` entry may also be a mapping that takes one section of a base and places it under another key::

    _base_:
      - {file: _base_/models/centerpoint_sim.yaml, key: model, into: model.detector}

``file`` is required; ``key`` (dotted, default: the whole resolved file) picks the section, ``into``
(dotted, default: the top level) is where it lands before the merge. The GBD configs use this to nest the
detector's architecture under ``model.detector``. Layout of the shipped configs: docs/ARCHITECTURE.md, "Configs".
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
    if relative_to is not None:  # an include: next to the including file first
        candidates.insert(0, relative_to / name)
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


_ENTRY_KEYS = ("file", "key", "into")


def _parse_base_entry(entry: Any, path: Path) -> tuple[str, str | None, str | None]:
    """``name`` or ``{file, key, into}`` -> (file, key, into); ValueError naming ``path`` otherwise."""
    if isinstance(entry, str):
        return entry, None, None
    if not isinstance(entry, dict):
        raise ValueError(f"config {path}: a _base_ entry must be a file name or a mapping "
                         f"{{file: PATH, key: SECTION, into: SECTION}}, got {entry!r}")
    unknown = sorted(set(entry) - set(_ENTRY_KEYS))
    if unknown:
        raise ValueError(f"config {path}: _base_ entry {entry!r} has unknown keys {unknown} "
                         f"(allowed: {', '.join(_ENTRY_KEYS)})")
    if not isinstance(entry.get("file"), str) or not entry["file"]:
        raise ValueError(f"config {path}: _base_ entry {entry!r} needs file: PATH")
    for option in ("key", "into"):
        value = entry.get(option)
        if value is not None and (not isinstance(value, str) or not all(value.split("."))):
            raise ValueError(f"config {path}: _base_ entry {entry!r}: {option} must be a dotted section name "
                             f"such as model.detector, got {value!r}")
    return entry["file"], entry.get("key"), entry.get("into")


def _section(config: dict, dotted: str, base: Path, path: Path) -> Any:
    node: Any = config
    for key in dotted.split("."):
        if not isinstance(node, dict) or key not in node:
            raise ValueError(f"config {path}: _base_ entry takes key {dotted!r} from {base}, which has no such section")
        node = node[key]
    return node


def _load_file(path: Path, seen: tuple[Path, ...]) -> dict:
    if path in seen:
        raise ValueError(f"config {path} includes itself through _base_: {' -> '.join(map(str, seen + (path,)))}")
    with open(path, encoding="utf-8") as f:
        data = yaml.safe_load(f) or {}
    if not isinstance(data, dict):
        raise ValueError(f"config {path} must be a YAML mapping, got {type(data).__name__}")
    bases = data.pop("_base_", [])
    if isinstance(bases, (str, dict)):
        bases = [bases]
    if not isinstance(bases, list):
        raise ValueError(f"config {path}: _base_ must be a file name, a mapping or a list of them, got {bases!r}")
    merged: dict = {}
    for entry in bases:
        name, key, into = _parse_base_entry(entry, path)
        try:
            base_path = resolve_config_path(name, path.parent)
        except FileNotFoundError as err:
            raise FileNotFoundError(f"config {path}: _base_ {err}") from None
        part: Any = _load_file(base_path, seen + (path,))
        if key is not None:
            part = _section(part, key, base_path, path)
        if into is not None:
            for k in reversed(into.split(".")):
                part = {k: part}
        if not isinstance(part, dict):
            raise ValueError(f"config {path}: _base_ entry {entry!r} yields {part!r}, not a mapping; "
                             f"give into: SECTION to place it under a key")
        merged = merge(merged, part)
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
