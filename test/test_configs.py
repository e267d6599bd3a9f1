"""Every shipped config composes and builds; the CPU configs also run one prediction on a real-sized cloud.

test_configs_resolve_as_the_snapshot pins every top-level config's resolved dict to
test/fixtures/resolved_configs.json, so reorganising the _base_ files cannot change what a config means.
After a deliberate config change, regenerate the fixture and review its diff:
    .venv/bin/python test/test_configs.py --update
"""

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from training.checkpoint import build_model
from training.config import CONFIG_DIR, load_config
from models.inputs import GroundingSample, collate

# top-level configs only: the pieces they compose live in training/configs/_base_/{models,data,schedules}
CONFIGS = sorted(p.name for p in CONFIG_DIR.glob("*.yaml"))
SNAPSHOT = Path(__file__).resolve().parent / "fixtures" / "resolved_configs.json"
# 180 x 180 x 512 BEV: built here, run on GPU machines only
HEAVY = {"mssg_talk2car.yaml", "mssg_img_talk2car.yaml", "mssg_pre_talk2car.yaml"}


def resolve_all() -> dict:
    return {name: load_config(name) for name in CONFIGS}


def write_snapshot(path: Path = SNAPSHOT) -> None:
    """Rewrite the fixture from the configs as they are now (``python test/test_configs.py --update``)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(resolve_all(), sort_keys=True, indent=2) + "\n", encoding="utf-8")


def test_configs_resolve_as_the_snapshot():
    expected = json.loads(SNAPSHOT.read_text(encoding="utf-8"))
    resolved = resolve_all()
    assert sorted(resolved) == sorted(expected), "configs added or removed: regenerate the snapshot"
    for name in CONFIGS:
        assert resolved[name] == expected[name], name
        # the JSON text too, so that 1 vs 1.0 or a tuple for a list counts as a change
        assert json.dumps(resolved[name], sort_keys=True) == json.dumps(expected[name], sort_keys=True), name


def test_there_are_configs():
    assert {"mssg_sim.yaml", "mssg_talk2car.yaml", "mssg_lite_talk2car.yaml"} <= set(CONFIGS)


@pytest.mark.parametrize("name", CONFIGS)
def test_config_builds(name):
    config = load_config(name)
    model = build_model(config).eval()
    if name in HEAVY or config["model"].get("type", "mssg") != "mssg":
        return
    assert 0.0 < config["model"]["loss"]["gamma"] <= 1.0
    rng = np.random.default_rng(0)
    lo, hi = np.array(config["model"]["point_encoder"]["point_cloud_range"][:3]), \
        np.array(config["model"]["point_encoder"]["point_cloud_range"][3:])
    points = np.concatenate([rng.uniform(lo, hi, (5000, 3)), rng.uniform(0, 255, (5000, 1)),
                             rng.integers(0, 32, (5000, 1))], axis=1).astype(np.float32)
    if config["data"].get("paint_points"):  # the camera's r, g, b on each point (models.inputs.paint_points)
        points = np.concatenate([points, rng.uniform(0, 1, (5000, 3)).astype(np.float32)], axis=1)
    torch.set_num_threads(2)
    out = model.predict(collate([GroundingSample(command_token="t", command="follow the red car", points=points)]))
    assert out["boxes"].shape == (1, 7) and torch.isfinite(out["boxes"]).all()
    assert 0.0 <= float(out["scores"][0]) <= 1.0


def test_paper_config_keeps_the_paper_settings():
    cfg = load_config("mssg_talk2car.yaml")
    enc = cfg["model"]["point_encoder"]
    assert enc["type"] == "voxelnet" and enc["voxel_size"][:2] == [0.075, 0.075]
    # 108 m / 0.075 m = 1440 voxels, stride 8 -> the paper's 180 x 180 BEV
    assert (enc["point_cloud_range"][3] - enc["point_cloud_range"][0]) / enc["voxel_size"][0] / 8 == pytest.approx(180)
    assert cfg["model"]["text_encoder"] == {"type": "bert", "pretrained": None, "num_layers": 2, "max_length": 64}
    assert cfg["model"]["wsa"]["num_blocks"] == 2 and cfg["model"]["wsa"]["window_size"] == 9
    assert cfg["model"]["loss"]["reg_weight"] == 0.25
    t = cfg["train"]
    assert (t["optimizer"], t["schedule"], t["lr"], t["weight_decay"], t["momentum_range"], t["epochs"],
            t["batch_size"]) == ("adamw", "onecycle", 0.001, 0.01, [0.85, 0.95], 20, 4)
    assert cfg["data"]["front_camera_filter"] is True and cfg["data"]["augment"]["scale_range"] == [0.95, 1.05]


if __name__ == "__main__":
    if sys.argv[1:] != ["--update"]:
        sys.exit("usage: python test/test_configs.py --update   (rewrites test/fixtures/resolved_configs.json)")
    write_snapshot()
    print(f"wrote {SNAPSHOT} ({len(CONFIGS)} configs)")
