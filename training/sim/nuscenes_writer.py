"""nuScenes tables, tokens, files and the Talk2Car command files, in the real formats.

What ``NuScenes(version, dataroot)`` loads is exactly the 13 tables below (nuscenes-devkit 1.2),
plus one map mask PNG per map record (``MapMask`` asserts the file exists; its pixels are read
lazily). Tokens are 32 hex digits like nuScenes', derived from the seed and the record's identity,
so the same seed always gives the same dataroot, whatever the number of worker processes.
"""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import cv2
import numpy as np

VERSION = "v1.0-sim"
TABLES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log",
          "scene", "sample", "sample_data", "sample_annotation", "map")
MAP_RESOLUTION_M = 0.1   # nuScenes semantic-prior masks are 10 px per metre

# nuScenes v1.0 categories (with the lidarseg index of category.json) and attributes.
CATEGORIES = [
    ("animal", 1), ("human.pedestrian.adult", 2), ("human.pedestrian.child", 3),
    ("human.pedestrian.construction_worker", 4), ("human.pedestrian.personal_mobility", 5),
    ("human.pedestrian.police_officer", 6), ("human.pedestrian.stroller", 7), ("human.pedestrian.wheelchair", 8),
    ("movable_object.barrier", 9), ("movable_object.debris", 10), ("movable_object.pushable_pullable", 11),
    ("movable_object.trafficcone", 12), ("static_object.bicycle_rack", 13), ("vehicle.bicycle", 14),
    ("vehicle.bus.bendy", 15), ("vehicle.bus.rigid", 16), ("vehicle.car", 17), ("vehicle.construction", 18),
    ("vehicle.emergency.ambulance", 19), ("vehicle.emergency.police", 20), ("vehicle.motorcycle", 21),
    ("vehicle.trailer", 22), ("vehicle.truck", 23),
]
ATTRIBUTES = {
    "vehicle.moving": "Vehicle is moving.",
    "vehicle.stopped": "Vehicle, with a driver/rider in/on it, is currently stationary but has an intent to move.",
    "vehicle.parked": "Vehicle is stationary (usually for longer duration) with no immediate intent to move.",
    "cycle.with_rider": "There is a rider on the bicycle or motorcycle.",
    "cycle.without_rider": "There is NO rider on the bicycle or motorcycle.",
    "pedestrian.sitting_lying_down": "The human is sitting or lying down.",
    "pedestrian.standing": "The human is standing.",
    "pedestrian.moving": "The human is moving.",
}
VISIBILITY = [("1", "v0-40", "visibility of whole object is between 0 and 40%"),
              ("2", "v40-60", "visibility of whole object is between 40 and 60%"),
              ("3", "v60-80", "visibility of whole object is between 60 and 80%"),
              ("4", "v80-100", "visibility of whole object is between 80 and 100%")]
SENSORS = (("LIDAR_TOP", "lidar"), ("CAM_FRONT", "camera"))
# Column order of the real Talk2Car v1.1 command entries, then our one extra key.
TALK2CAR_KEYS = ("scene_token", "sample_token", "translation", "size", "rotation", "command", "obj_name",
                 "box_token", "command_token", "2d_box", "t2c_img", "tags")


def token(*parts) -> str:
    """A deterministic nuScenes-like token (32 lowercase hex digits) for a record's identity."""
    return hashlib.md5("/".join(str(p) for p in parts).encode()).hexdigest()


def category_token(name: str) -> str:
    return token("category", name)


def attribute_token(name: str) -> str:
    return token("attribute", name)


def sensor_token(channel: str) -> str:
    return token("sensor", channel)


def visibility_token(fraction: float) -> str:
    """nuScenes visibility bins: '1' (0-40 %), '2' (40-60 %), '3' (60-80 %), '4' (80-100 %)."""
    return "1" if fraction < 0.4 else "2" if fraction < 0.6 else "3" if fraction < 0.8 else "4"


def static_tables() -> dict[str, list]:
    return {
        "category": [{"token": category_token(n), "name": n, "description": f"nuScenes category {n}", "index": i}
                     for n, i in CATEGORIES],
        "attribute": [{"token": attribute_token(n), "name": n, "description": d} for n, d in ATTRIBUTES.items()],
        "visibility": [{"description": d, "token": t, "level": lvl} for t, lvl, d in VISIBILITY],
        "sensor": [{"token": sensor_token(c), "channel": c, "modality": m} for c, m in SENSORS],
    }


def sample_data_filename(logfile: str, channel: str, timestamp: int) -> str:
    """nuScenes file naming: ``samples/<CHANNEL>/<log>__<CHANNEL>__<timestamp>.<ext>``."""
    ext = "pcd.bin" if channel.startswith("LIDAR") else "jpg"
    return f"samples/{channel}/{logfile}__{channel}__{timestamp}.{ext}"


def write_json(path: Path, obj) -> None:
    """Write atomically (temp file + rename) so a crashed run never leaves half a table. A table (a list) gets
    one record per line, each encoded by json's C encoder (an ``indent`` falls back to the pure-Python one,
    6.5 s of a quarter-size main-job dataroot's serial write, profiled)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        if isinstance(obj, list):
            f.write("[\n" + ",\n".join(json.dumps(record) for record in obj) + "\n]\n")
        else:
            json.dump(obj, f)
    os.replace(tmp, path)


def write_tables(dataroot: Path, tables: dict[str, list]) -> None:
    missing = [t for t in TABLES if t not in tables]
    if missing:
        raise ValueError(f"cannot write {VERSION}: tables missing: {', '.join(missing)}")
    for name in TABLES:
        write_json(dataroot / VERSION / f"{name}.json", tables[name])


def write_map_masks(dataroot: Path, maps: list[dict], polygons: dict[str, list[np.ndarray]]) -> None:
    """One drivable-area mask per map (0.1 m per pixel, row 0 at the top = largest global y)."""
    for rec in maps:
        polys = polygons[rec["token"]]
        extent = np.max(np.concatenate(polys), axis=0) + 20.0
        w, h = int(np.ceil(extent[0] / MAP_RESOLUTION_M)), int(np.ceil(extent[1] / MAP_RESOLUTION_M))
        mask = np.zeros((h, w), dtype=np.uint8)
        for poly in polys:
            px = np.stack([poly[:, 0] / MAP_RESOLUTION_M, h - poly[:, 1] / MAP_RESOLUTION_M], axis=1)
            cv2.fillPoly(mask, [np.round(px).astype(np.int32)], 255)
        path = dataroot / rec["filename"]
        path.parent.mkdir(parents=True, exist_ok=True)
        ok, png = cv2.imencode(".png", mask, [cv2.IMWRITE_PNG_COMPRESSION, 3])  # 9 took 1 s per map
        if not ok:
            raise RuntimeError(f"could not encode map mask {path}")
        path.write_bytes(png.tobytes())


def talk2car_entry(**fields) -> dict:
    """One command in the real Talk2Car v1.1 key order and value types (rotation as strings)."""
    entry = {k: fields[k] for k in TALK2CAR_KEYS}
    entry["translation"] = [float(v) for v in entry["translation"]]
    entry["size"] = [float(v) for v in entry["size"]]
    entry["rotation"] = [repr(float(v)) for v in entry["rotation"]]
    entry["2d_box"] = [int(v) for v in entry["2d_box"]]
    return entry


def write_talk2car(dataroot: Path, split: str, commands: list[dict]) -> Path:
    scenes = list(dict.fromkeys(c["scene_token"] for c in commands))
    path = dataroot / "talk2car" / f"{split}_commands.json"
    write_json(path, {"commands": commands, "scene_tokens": scenes})
    return path
