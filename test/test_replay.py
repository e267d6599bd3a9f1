"""The whole ROS path against the offline path on the embedded dataroot.

make_bag (simulator val split) -> the grounder node in its own process (front-camera filter on,
camera_info and the per-frame extrinsic from the bag) -> replay --record -> evaluate_bag; compared
with ``training.evaluate --checkpoint ... --predictions-out`` on the same commands: same boxes
(1e-4), same metrics (the node with ``track:=false``). The scene bag of the temporal benchmark
(``make_bag --scene``: /odom, lidar_to_base, a pass per command) through the node with tracking on gives the
boxes of ``training.evaluate_temporal --track on``, and evaluate_bag its temporal metrics. Waits are bounded,
both subprocesses are always killed, logs shown on failure.
"""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lidar_grounding_ros import bags, messages
from lidar_grounding_ros.dds import ros_env as with_dds_defaults
from lidar_grounding_ros.dds import stop_process_group

pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy wheels) is not installed")

REPO = Path(__file__).resolve().parents[1]
COMMANDS = 4


def plumbing_checkpoint(out: Path, dataroot: Path) -> Path:
    """A checkpoint to test plumbing: 5 training steps with the sim config when it exists, else a
    tiny freshly built MSSG; either way with the front-camera filter on, as the paper's setting."""
    config = REPO / "training" / "configs" / "mssg_sim.yaml"
    if config.is_file():
        run = out / "run"
        subprocess.run([sys.executable, "-m", "training.train", "--config", str(config), "--out", str(run),
                        "--dataroot", str(dataroot), "--max-steps", "5", "--device", "cpu", "--quiet",
                        "--set", "data.front_camera_filter=true"], cwd=REPO, check=True, timeout=900,
                       capture_output=True)
        return run / "model"
    import torch

    from test_node_core import TINY_CONFIG
    from training.checkpoint import build_model, save_model

    tiny = json.loads(json.dumps(TINY_CONFIG))
    tiny["data"]["front_camera_filter"] = True
    torch.manual_seed(2)
    return save_model(build_model(tiny), tiny, out / "model")


def run_cli(*args, timeout=600):
    done = subprocess.run([sys.executable, "-m", *args], cwd=REPO, capture_output=True, text=True, timeout=timeout)
    assert done.returncode == 0, f"{' '.join(args)} failed ({done.returncode}):\n{done.stdout}\n{done.stderr}"
    return done


def test_replayed_bag_gives_the_offline_boxes(sim_dataroot, tmp_path, ros_env):
    from lidar_grounding_ros.make_bag import make_bag

    model = plumbing_checkpoint(tmp_path, sim_dataroot)
    from training.evaluate import main as evaluate_main

    assert evaluate_main(["--checkpoint", str(model), "--dataroot", str(sim_dataroot), "--split", "val",
                          "--limit", str(COMMANDS), "--json", str(tmp_path / "offline.json"),
                          "--predictions-out", str(tmp_path / "offline_predictions.json")]) == 0
    bag = tmp_path / "val_bag"
    make_bag(sim_dataroot, sim_dataroot / "talk2car" / "val_commands.json", bag, limit=COMMANDS, period=1.0,
             command_lead=0.4, progress=False)

    env = with_dds_defaults(ros_env)
    remaps = ["points:=/LIDAR_TOP", "command:=/command", "camera_info:=/CAM_FRONT/camera_info",
              "image:=/CAM_FRONT/image_raw", "lidar_to_camera:=/CAM_FRONT/lidar_to_camera"]
    logs = _replay_through_node(model, bag, tmp_path / "rec", env, tmp_path, remaps, node_params=["track:=false"],
                                timeout=300)

    # Recorded markers: one ADD per grounded cloud, with the cloud's frame and stamp.
    store = messages.typestore()
    clouds = [store.deserialize_cdr(raw, mt) for _, mt, _, raw in bags.read_messages(bag, {bags.LIDAR_TOPIC})]
    recorded = [store.deserialize_cdr(raw, mt) for _, mt, _, raw in bags.read_messages(tmp_path / "rec",
                                                                                         {bags.MARKER_TOPIC})]
    adds = [m for m in recorded if m.action == 0]
    cloud_stamps = [messages.stamp_to_ns(c.header.stamp) for c in clouds]
    marker_stamps = [messages.stamp_to_ns(m.header.stamp) for m in adds]
    assert len(adds) == len(clouds) == COMMANDS, f"clouds {cloud_stamps}, markers {marker_stamps}\n{logs}"
    assert {m.header.frame_id for m in adds} == {"LIDAR_TOP"}
    assert [messages.stamp_to_ns(m.header.stamp) for m in adds] == \
        [messages.stamp_to_ns(c.header.stamp) for c in clouds]
    arrays = [store.deserialize_cdr(raw, mt) for _, mt, _, raw in bags.read_messages(tmp_path / "rec",
                                                                                       {bags.MARKERS_TOPIC})]
    assert len(arrays) == COMMANDS and all(len(a.markers) == 2 for a in arrays)

    # The node's boxes are the offline boxes, and the bag evaluation is the offline evaluation.
    run_cli("lidar_grounding_ros.evaluate_bag", str(tmp_path / "rec"), "--ground-truth", str(bag),
            "--json", str(tmp_path / "online.json"), "--predictions-out", str(tmp_path / "online_predictions.json"),
            timeout=300)
    offline = {p["command_token"]: p for p in json.loads((tmp_path / "offline_predictions.json").read_text())}
    online = json.loads((tmp_path / "online_predictions.json").read_text())
    assert [p["command_token"] for p in online] == list(offline)
    for p in online:
        o = offline[p["command_token"]]
        np.testing.assert_allclose(p["center"] + p["size"] + [p["yaw"]], o["center"] + o["size"] + [o["yaw"]],
                                   atol=1e-4, err_msg=p["command_token"])
        assert p["score"] == pytest.approx(o["score"], abs=1e-4)
    online_result = json.loads((tmp_path / "online.json").read_text())
    offline_result = json.loads((tmp_path / "offline.json").read_text())
    for key in ("num_commands", "missing_predictions", "bev_ap", "3d_ap"):
        assert online_result[key] == offline_result[key], key


def _replay_through_node(model, bag, out, env, tmp_path, remaps, node_params=(), wait_for=(), timeout=400):
    """Start the node, replay ``bag`` recording the markers to ``out``; returns the logs (asserts success)."""
    node_log, replay_log = tmp_path / "node.log", tmp_path / "replay.log"
    node = replay = None
    try:
        with open(node_log, "w") as log:
            command = [sys.executable, "-m", "lidar_grounding_ros.node", "--ros-args", "-p", f"model_path:={model}",
                       "-p", "num_threads:=2", "-p", "drop_report_period:=1.0"]
            for item in node_params:
                command += ["-p", item]
            for item in remaps:
                command += ["-r", item]
            node = subprocess.Popen(command, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT,
                                    start_new_session=True)
        with open(replay_log, "w") as log:
            command = [sys.executable, "-m", "lidar_grounding_ros.replay", str(bag), "--record", str(out),
                       "--wait-timeout", "120", "--linger", "3"]
            for topic in wait_for:
                command += ["--wait-for", topic]
            replay = subprocess.Popen(command, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT,
                                      start_new_session=True)
            try:
                replay.wait(timeout)
            except subprocess.TimeoutExpired:
                pytest.fail(f"replay did not finish in {timeout} s\n{replay_log.read_text()}\n{node_log.read_text()}")
    finally:
        stop_process_group(replay)
        stop_process_group(node)
    logs = f"--- replay ---\n{replay_log.read_text()}\n--- node ---\n{node_log.read_text()}"
    assert replay.returncode == 0, logs
    return logs


def test_scene_bag_replay_tracks_like_evaluate_temporal(sim_dataroot, tmp_path, ros_env):
    """Tracking on, ego motion from /odom x lidar_to_base: the node's boxes on every evaluated keyframe equal
    ``training.evaluate_temporal --track on`` (1e-4), and evaluate_bag's temporal metrics equal the offline ones."""
    from lidar_grounding_ros.make_bag import make_scene_bag

    commands, frames = 2, 2
    model = plumbing_checkpoint(tmp_path, sim_dataroot)
    run_cli("training.evaluate_temporal", "--checkpoint", str(model), "--dataroot", str(sim_dataroot), "--split",
            "val", "--limit", str(commands), "--frames", str(frames), "--track", "on", "--batch-size", "1",
            "--reacquire-score", "0",  # a 5-step model's heatmap is flat: keep the prior in play
            "--json", str(tmp_path / "offline.json"), "--predictions-out", str(tmp_path / "offline_predictions.json"))
    bag = tmp_path / "scene_bag"
    summary = make_scene_bag(sim_dataroot, sim_dataroot / "talk2car" / "val_commands.json", bag, limit=commands,
                             period=1.0, command_lead=0.4, frames=frames, images=False, progress=False)
    offline_all = json.loads((tmp_path / "offline_predictions.json").read_text())
    assert summary["keyframes"] == len(offline_all)  # one cloud per keyframe of every pass
    assert {p["mode"] for p in offline_all} >= {"fresh", "tracked"}

    logs = _replay_through_node(
        model, bag, tmp_path / "rec", with_dds_defaults(ros_env), tmp_path, node_params=["reacquire_score:=0.0"],
        remaps=["points:=/LIDAR_TOP", "command:=/command", "camera_info:=/CAM_FRONT/camera_info",
                "image:=/CAM_FRONT/image_raw", "lidar_to_camera:=/CAM_FRONT/lidar_to_camera", "odom:=/odom",
                "lidar_to_base:=/LIDAR_TOP/lidar_to_base"],
        wait_for=[bags.LIDAR_TOPIC, bags.ODOM_TOPIC, bags.LIDAR_TO_BASE_TOPIC])
    assert "tracking without ego motion" not in logs, logs
    store = messages.typestore()
    adds = [m for m in (store.deserialize_cdr(raw, mt) for _, mt, _, raw in
                        bags.read_messages(tmp_path / "rec", {bags.MARKER_TOPIC})) if m.action == 0]
    assert len(adds) == summary["keyframes"], logs  # every cloud grounded, none dropped as stale

    run_cli("lidar_grounding_ros.evaluate_bag", str(tmp_path / "rec"), "--ground-truth", str(bag),
            "--json", str(tmp_path / "online.json"), "--predictions-out", str(tmp_path / "online_predictions.json"),
            timeout=300)
    offline = {(p["command_token"], p["sample_token"]): p for p in offline_all if p["offset"] is not None}
    online = json.loads((tmp_path / "online_predictions.json").read_text())
    assert [(p["command_token"], p["sample_token"]) for p in online] == list(offline)
    for p in online:
        o = offline[(p["command_token"], p["sample_token"])]
        np.testing.assert_allclose(p["center"] + p["size"] + [p["yaw"]], o["center"] + o["size"] + [o["yaw"]],
                                   atol=1e-4, err_msg=str((p["command_token"], p["sample_token"], o["mode"])))
        assert p["score"] == pytest.approx(o["score"], abs=1e-4)
    online_result = json.loads((tmp_path / "online.json").read_text())
    offline_result = json.loads((tmp_path / "offline.json").read_text())
    for key in ("num_commands", "num_frames", "missing_predictions", "bev_ap", "3d_ap", "switch_rate", "track_rate",
                "per_offset"):
        assert online_result[key] == offline_result[key], key
