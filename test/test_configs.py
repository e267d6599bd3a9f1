"""Every shipped config composes and builds; the CPU configs also run one prediction on a real-sized cloud."""

import numpy as np
import pytest
import torch

from training.checkpoint import build_model
from training.config import CONFIG_DIR, load_config
from training.sample import GroundingSample, collate

CONFIGS = sorted(p.name for p in CONFIG_DIR.glob("*.yaml") if not p.name.endswith("_base.yaml"))
# 180 x 180 x 512 BEV: built here, run on GPU machines only
HEAVY = {"mssg_talk2car.yaml", "mssg_img_talk2car.yaml", "mssg_pre_talk2car.yaml"}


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
