"""The node's runtime needs no training stack: importing the node, loading a checkpoint and grounding the real
nuScenes sweep (with the front-camera filter) leaves the devkit, plotting and geometry libraries unimported.

Checked in a fresh interpreter, since this test process has imported everything already."""
import json
import os
import subprocess
import sys
from pathlib import Path

import torch
from test_node_core import INFO, SWEEP, TINY_CONFIG

REPO = Path(__file__).resolve().parents[1]
# what a car does not need to ground a command (scipy and PIL come with transformers and may stay)
TRAINING_ONLY = ("nuscenes", "matplotlib", "cv2", "sklearn", "shapely", "pyquaternion", "training")

CHILD = r"""
import json, sys
import numpy as np
import lidar_grounding_ros.node  # what the grounder console script imports
from lidar_grounding_ros import messages
from lidar_grounding_ros.core import GrounderCore, GrounderParams
from lidar_grounding_ros.pointcloud2 import array_to_cloud

model_dir, sweep, info, forbidden = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4].split(",")
cam = json.loads(open(info).read())["data_list"][0]["images"]["CAM_FRONT"]
core = GrounderCore.from_checkpoint(model_dir, params=GrounderParams(lidar_to_camera=np.asarray(cam["lidar2cam"]).ravel()))
T = messages.rclpy_types()
info_msg = T.CameraInfo(header=messages.make_header(T, 0, "CAM_FRONT"), width=1600, height=900,
                        k=np.asarray(cam["cam2img"], dtype=np.float64)[:3, :3].ravel().tolist())
core.set_camera_info(info_msg)
core.set_command("the car in front of us")
points = np.fromfile(sweep, dtype=np.float32).reshape(-1, 5)
result = core.ground(array_to_cloud(points, messages.make_header(T, 1, "LIDAR_TOP"), ("x", "y", "z", "intensity", "ring"),
                                    types=T))
loaded = sorted({m.split(".")[0] for m in sys.modules} & set(forbidden))
print(json.dumps({"loaded": loaded, "box": None if result is None or result.box is None else result.box.tolist(),
                  "points": None if result is None else result.timings_ms.get("points")}))
"""


def test_node_runtime_imports_no_training_stack(tmp_path, nuscenes_samples_dir, ros_env):
    from training.checkpoint import build_model, save_model

    config = json.loads(json.dumps(TINY_CONFIG))
    config["data"]["front_camera_filter"] = True
    torch.manual_seed(0)
    save_model(build_model(config).eval(), config, tmp_path / "model")
    env = dict(ros_env, HF_HUB_OFFLINE="1", PYTHONPATH=str(REPO))
    out = subprocess.run([sys.executable, "-c", CHILD, str(tmp_path / "model"), str(nuscenes_samples_dir / SWEEP),
                          str(nuscenes_samples_dir / INFO), ",".join(TRAINING_ONLY)],
                         capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    report = json.loads(out.stdout.strip().splitlines()[-1])
    assert report["loaded"] == [], f"the runtime imported {report['loaded']}"
    assert report["box"] is not None and all(map(lambda v: v == v and abs(v) < 1e6, report["box"]))
    assert 0 < report["points"] < 34_688  # the front-camera filter ran on the real 34,688-point sweep
    assert os.path.isdir(tmp_path / "model" / "text_encoder")
