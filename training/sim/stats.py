"""Statistics of a simulated dataroot (for the report and for tuning): tags, objects, points."""
from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np

from training.sim.commands import TAGS
from training.sim.nuscenes_writer import VERSION


def dataroot_stats(dataroot) -> dict:
    root = Path(dataroot)
    table = lambda name: json.loads((root / VERSION / f"{name}.json").read_text())  # noqa: E731
    samples, anns, sds = table("sample"), table("sample_annotation"), table("sample_data")
    meta = json.loads((root / "sim" / "meta.json").read_text())
    per_sample = Counter(a["sample_token"] for a in anns)
    in_view = Counter(a["sample_token"] for a in anns if meta["annotations"][a["token"]]["visible_px"] >= 80)
    lidar = [sd for sd in sds if sd["filename"].startswith("samples/LIDAR_TOP")]
    n_points = [(root / sd["filename"]).stat().st_size // 20 for sd in lidar]
    out = {"samples": len(samples), "annotations_per_sample": float(np.mean([per_sample[s["token"]] for s in samples])),
           "in_camera_view_per_sample": float(np.mean([in_view[s["token"]] for s in samples])),
           "points_per_sweep": (int(np.min(n_points)), float(np.mean(n_points)), int(np.max(n_points)))}
    for split in ("train", "val"):
        cmds = json.loads((root / "talk2car" / f"{split}_commands.json").read_text())["commands"]
        tags = Counter(t for c in cmds for t in c["tags"])
        per_kf = Counter(c["sample_token"] for c in cmds)
        out[split] = {"commands": len(cmds), "keyframes": len(per_kf),
                      "commands_per_keyframe": float(np.mean(list(per_kf.values()))) if per_kf else 0.0,
                      "tags": {t: round(tags[t] / max(1, len(cmds)), 3) for t in TAGS},
                      "classes": dict(Counter(c["obj_name"] for c in cmds).most_common()),
                      "words_per_command": float(np.mean([len(c["command"].split()) for c in cmds]))}
    return out
