"""Talk2Car v1.1 command files, read in their real format.

A command file is ``{"commands": [...], "scene_tokens": [...]}`` (a bare list of commands is also
accepted). Each command names a CAM_FRONT ``sample_data`` token (``sample_token``, despite the name),
the referred nuScenes ``sample_annotation`` (``box_token``) and that object's box in the CAM_FRONT
camera frame: ``translation``, ``size`` (w, l, h) and ``rotation`` (w, x, y, z quaternion, stored as
strings). Unknown keys are ignored so newer exports still load; ``tags`` is kept when present.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Optional

from nuscenes.utils.data_classes import Box
from pyquaternion import Quaternion

from training.classes import to_super_class

_REQUIRED = ("command_token", "command", "sample_token", "translation", "size", "rotation", "obj_name")


class Talk2CarFormatError(ValueError):
    """A command file, or one of its entries, does not follow the Talk2Car v1.1 format."""


@dataclass(frozen=True)
class Talk2CarCommand:
    """One Talk2Car command; the box is in the CAM_FRONT camera frame of ``cam_token``."""

    command_token: str
    command: str
    cam_token: str                                  # the file's ``sample_token``: a CAM_FRONT sample_data token
    translation: tuple[float, float, float]         # box centre, camera frame, metres
    size: tuple[float, float, float]                # w, l, h (nuScenes order)
    rotation: tuple[float, float, float, float]     # w, x, y, z
    obj_name: str                                   # nuScenes category name, e.g. "vehicle.car"
    box_token: Optional[str] = None                 # sample_annotation token of the referred object
    scene_token: Optional[str] = None
    box_2d: Optional[tuple[float, float, float, float]] = None  # x, y, w, h in the Talk2Car image
    tags: tuple[str, ...] = field(default_factory=tuple)

    @property
    def super_class(self) -> Optional[str]:
        """The nuScenes detection class of the referred object, or None (dropped by the loader)."""
        return to_super_class(self.obj_name)

    def camera_box(self) -> Box:
        """The referred box as a devkit ``Box`` in the CAM_FRONT camera frame."""
        return Box(list(self.translation), list(self.size), Quaternion(list(self.rotation)),
                   name=self.obj_name, token=self.box_token)


def _floats(value: Any, n: int, key: str, where: str) -> tuple[float, ...]:
    if not isinstance(value, (list, tuple)) or len(value) != n:
        raise Talk2CarFormatError(f"{where}: '{key}' must be a list of {n} numbers, got {value!r}")
    try:
        out = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise Talk2CarFormatError(f"{where}: '{key}' has a non-numeric entry: {value!r}") from None
    if not all(math.isfinite(v) for v in out):
        raise Talk2CarFormatError(f"{where}: '{key}' has a non-finite entry: {value!r}")
    return out


def _optional_str(entry: dict, key: str, where: str) -> Optional[str]:
    value = entry.get(key)
    if value is not None and not isinstance(value, str):
        raise Talk2CarFormatError(f"{where}: '{key}' must be a string, got {value!r}")
    return value


def parse_command(entry: Any, path: str | Path = "<memory>", index: int = 0) -> Talk2CarCommand:
    """Validate and type one command entry; errors name the file, the index and the token."""
    where = f"{path}: command #{index}"
    if not isinstance(entry, dict):
        raise Talk2CarFormatError(f"{where}: expected an object, got {type(entry).__name__}")
    if isinstance(entry.get("command_token"), str):
        where += f" (command_token {entry['command_token']})"
    missing = [k for k in _REQUIRED if k not in entry]
    if missing:
        raise Talk2CarFormatError(f"{where}: missing key(s) {', '.join(missing)}")
    for key in ("command_token", "command", "sample_token", "obj_name"):
        if not isinstance(entry[key], str) or not entry[key]:
            raise Talk2CarFormatError(f"{where}: '{key}' must be a non-empty string, got {entry[key]!r}")
    size = _floats(entry["size"], 3, "size", where)
    if min(size) <= 0:
        raise Talk2CarFormatError(f"{where}: 'size' must be positive, got {size}")
    rotation = _floats(entry["rotation"], 4, "rotation", where)
    norm = math.sqrt(sum(q * q for q in rotation))
    if abs(norm - 1.0) > 1e-3:
        raise Talk2CarFormatError(f"{where}: 'rotation' is not a unit quaternion (norm {norm:.6f})")
    tags = entry.get("tags", ())
    if not isinstance(tags, (list, tuple)) or not all(isinstance(t, str) for t in tags):
        raise Talk2CarFormatError(f"{where}: 'tags' must be a list of strings, got {tags!r}")
    box_2d = entry.get("2d_box")
    return Talk2CarCommand(
        command_token=entry["command_token"],
        command=entry["command"],
        cam_token=entry["sample_token"],
        translation=_floats(entry["translation"], 3, "translation", where),
        size=size,
        rotation=tuple(q / norm for q in rotation),
        obj_name=entry["obj_name"],
        box_token=_optional_str(entry, "box_token", where),
        scene_token=_optional_str(entry, "scene_token", where),
        box_2d=None if box_2d is None else _floats(box_2d, 4, "2d_box", where),
        tags=tuple(tags),
    )


def load_commands(path: str | Path) -> list[Talk2CarCommand]:
    """Read a Talk2Car v1.1 command file (``{"commands": [...]}`` or a bare list)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Talk2Car command file not found: {path}")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise Talk2CarFormatError(f"{path}: not valid JSON ({exc})") from None
    if isinstance(data, dict):
        if "commands" not in data:
            raise Talk2CarFormatError(f"{path}: expected a top-level 'commands' list, found keys {sorted(data)}")
        data = data["commands"]
    if not isinstance(data, list):
        raise Talk2CarFormatError(f"{path}: 'commands' must be a list, got {type(data).__name__}")
    commands = [parse_command(entry, path, i) for i, entry in enumerate(data)]
    seen: dict[str, int] = {}
    for i, cmd in enumerate(commands):
        if cmd.command_token in seen:
            raise Talk2CarFormatError(
                f"{path}: command #{i} repeats command_token {cmd.command_token} (first at #{seen[cmd.command_token]})")
        seen[cmd.command_token] = i
    return commands


def split_by_super_class(commands: Iterable[Talk2CarCommand]) -> tuple[list[Talk2CarCommand], list[Talk2CarCommand]]:
    """(kept, dropped): commands whose object maps to a detection super class, and the rest.

    Works from ``obj_name`` alone, so it needs no nuScenes tables (the real val file keeps 1,132 of 1,163).
    """
    kept, dropped = [], []
    for cmd in commands:
        (kept if cmd.super_class is not None else dropped).append(cmd)
    return kept, dropped

