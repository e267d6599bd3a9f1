"""The temporal benchmark on the embedded dataroot (issue 16): the per-frame GT against the tables, the CLIs
(annotations --frames-out, evaluate_temporal in both modes, visualize_temporal), and a scene bag against the
per-frame GT (make_bag --scene, evaluate_bag on recorded markers)."""
import json

import numpy as np
import pytest
import torch


@pytest.fixture(scope="module")
def val_dataset(sim_dataroot):
    from training.data.nuscenes import Talk2CarDataset

    return Talk2CarDataset(sim_dataroot, sim_dataroot / "talk2car" / "val_commands.json")


def test_frames_follow_the_instance_through_its_scene(val_dataset):
    from models.inputs import front_camera_mask
    from training.data.nuscenes import annotation_box_in_lidar
    from training.data.temporal import lidar_pose, temporal_commands

    nusc = val_dataset.nusc
    commands = temporal_commands(val_dataset, frames=3)
    assert len(commands) == len(val_dataset) and any(len(c.frames) > 1 for c in commands)
    for tc in commands:
        frames = tc.frames
        assert [f.offset for f in frames] == list(range(len(frames))) and len(frames) <= 4
        np.testing.assert_array_equal(frames[0].box, val_dataset.boxes[tc.index])  # offset 0: the command's box
        assert tc.sequence[0].sample_token == val_dataset.keyframe(tc.index).sample_token
        assert tc.sequence[-1].offset == len(frames) - 1  # the sequence ends on the last evaluated frame
        sample = nusc.get("sample", tc.sequence[0].sample_token)
        for frame in tc.sequence[1:]:  # consecutive keyframes of the scene, hidden ones included
            assert frame.sample_token == sample["next"]
            sample = nusc.get("sample", sample["next"])
        for f in frames[1:]:
            record = nusc.get("sample_annotation", f.annotation_token)
            assert record["instance_token"] == tc.instance_token and record["sample_token"] == f.sample_token
            sd = nusc.get("sample_data", nusc.get("sample", f.sample_token)["data"]["LIDAR_TOP"])
            np.testing.assert_allclose(f.box, annotation_box_in_lidar(nusc, f.annotation_token, sd))
            key = val_dataset.keyframe_of_sample(f.sample_token)
            assert front_camera_mask(f.box[None, :3], key.lidar2cam, key.cam_intrinsic, key.image_size)[0]
            # the pose is world <- LiDAR: the annotation's global centre comes back
            centre = lidar_pose(nusc, sd) @ np.array([*f.box[:3], 1.0])
            np.testing.assert_allclose(centre[:3], record["translation"], atol=1e-6)


def test_annotations_frames_out_and_scoring_cli(sim_dataroot, tmp_path, val_dataset):
    from training.annotations import main as annotations_main
    from training.data.temporal import frames_json, temporal_commands
    from training.evaluate_temporal import main as temporal_main

    commands = sim_dataroot / "talk2car" / "val_commands.json"
    assert annotations_main(["--dataroot", str(sim_dataroot), "--commands", str(commands), "--out",
                             str(tmp_path / "ann.json"), "--frames-out", str(tmp_path / "frames.json"),
                             "--frames", "2"]) == 0
    gt = json.loads((tmp_path / "frames.json").read_text())
    assert gt == json.loads(json.dumps(frames_json(val_dataset, temporal_commands(val_dataset, 2), 2)))
    annotations = {a["command_token"]: a for a in json.loads((tmp_path / "ann.json").read_text())}
    for c in gt["commands"]:  # offset 0 is the annotation export's record
        a = annotations[c["command_token"]]
        assert {k: c["frames"][0][k] for k in ("center", "size", "yaw")} == {k: a[k] for k in ("center", "size", "yaw")}
        assert any(o["instance_token"] == c["instance_token"] for o in gt["keyframe_objects"][c["frames"][0]["sample_token"]])
    # perfect predictions: every frame right, no switch
    perfect = [{"command_token": c["command_token"], "sample_token": f["sample_token"], "score": 1.0,
                **{k: f[k] for k in ("center", "size", "yaw")}} for c in gt["commands"] for f in c["frames"]]
    (tmp_path / "perfect.json").write_text(json.dumps(perfect))
    assert temporal_main(["--predictions", str(tmp_path / "perfect.json"), "--annotations",
                          str(tmp_path / "frames.json"), "--json", str(tmp_path / "result.json")]) == 0
    result = json.loads((tmp_path / "result.json").read_text())
    assert result["bev_ap"] == {"A": 100.0, "B": 100.0} and result["track_rate"] == 1.0
    assert result["switch_rate"] == 0.0 and result["num_frames"] == len(perfect)
    assert set(result["per_offset"]) == {"0", "1", "2"}
    assert temporal_main(["--predictions", str(tmp_path / "perfect.json"), "--annotations",
                          str(tmp_path / "missing.json")]) == 2
    with pytest.raises(SystemExit) as exit_info:  # argparse: a usage error
        temporal_main(["--predictions", str(tmp_path / "perfect.json")])
    assert exit_info.value.code == 2


def test_evaluate_temporal_checkpoint_both_and_pictures(sim_dataroot, tmp_path):
    from test_node_core import TINY_CONFIG
    from training.checkpoint import build_model, save_model
    from training.evaluate_temporal import main as temporal_main
    from training.visualize_temporal import main as visualize_main

    config = json.loads(json.dumps(TINY_CONFIG))
    config["data"]["front_camera_filter"] = True
    torch.manual_seed(1)
    model = save_model(build_model(config), config, tmp_path / "model")
    args = ["--checkpoint", str(model), "--dataroot", str(sim_dataroot), "--split", "val", "--limit", "3",
            "--frames", "2", "--reacquire-score", "0"]
    assert temporal_main(args + ["--track", "both", "--json", str(tmp_path / "both.json"), "--predictions-out",
                                 str(tmp_path / "p.json"), "--frames-out", str(tmp_path / "frames.json")]) == 0
    both = json.loads((tmp_path / "both.json").read_text())
    assert both["track"] == "both" and set(both) >= {"on", "off"}
    on = json.loads((tmp_path / "p.track_on.json").read_text())
    off = json.loads((tmp_path / "p.track_off.json").read_text())
    assert [(p["command_token"], p["sample_token"]) for p in on] == [(p["command_token"], p["sample_token"]) for p in off]
    assert {p["mode"] for p in off} == {"fresh"} and "tracked" in {p["mode"] for p in on}
    first = {p["command_token"]: p for p in reversed(on) if p["offset"] == 0}  # offset 0: no prior yet
    for p in off:
        if p["offset"] == 0:
            assert p["center"] == first[p["command_token"]]["center"]
    # one mode alone gives the same predictions as that half of --track both, and scores the same from files
    assert temporal_main(args + ["--track", "off", "--json", str(tmp_path / "off.json"), "--predictions-out",
                                 str(tmp_path / "off_only.json")]) == 0
    only = json.loads((tmp_path / "off_only.json").read_text())
    for a, b in zip(only, off):
        np.testing.assert_allclose(a["center"], b["center"], atol=1e-5)
    assert temporal_main(["--predictions", str(tmp_path / "p.track_on.json"), "--annotations",
                          str(tmp_path / "frames.json"), "--json", str(tmp_path / "rescored.json")]) == 0
    rescored = json.loads((tmp_path / "rescored.json").read_text())
    for key in ("bev_ap", "3d_ap", "switch_rate", "track_rate", "per_offset", "num_frames"):
        assert rescored[key] == both["on"][key], key
    token = on[0]["command_token"]
    assert visualize_main(["--dataroot", str(sim_dataroot), "--annotations", str(tmp_path / "frames.json"),
                           "--predictions", str(tmp_path / "p.track_on.json"), "--baseline",
                           str(tmp_path / "p.track_off.json"), "--command", token, "--out",
                           str(tmp_path / "strip.png")]) == 0
    from PIL import Image

    with Image.open(tmp_path / "strip.png") as image:
        frames = len(json.loads((tmp_path / "frames.json").read_text())["commands"][0]["frames"])
        assert image.width >= 300 * frames and image.height > 600  # a panel per frame, two rows


def test_scene_bag_holds_the_per_frame_ground_truth(sim_dataroot, tmp_path, val_dataset):
    from lidar_grounding_ros import bags, messages
    from lidar_grounding_ros.evaluate_bag import evaluate_bag, temporal_ground_truth
    from lidar_grounding_ros.make_bag import make_scene_bag
    from training.data.temporal import frames_json, temporal_commands

    bag = tmp_path / "scene"
    summary = make_scene_bag(sim_dataroot, sim_dataroot / "talk2car" / "val_commands.json", bag, limit=3, frames=2,
                             images=False, progress=False)
    commands = temporal_commands(val_dataset, 2, range(3))
    keyframes = sum(len(c.sequence) for c in commands)
    assert summary["keyframes"] == keyframes
    counts = {}
    for topic, *_ in bags.read_messages(bag):
        counts[topic] = counts.get(topic, 0) + 1
    assert counts[bags.LIDAR_TOPIC] == counts[bags.ODOM_TOPIC] == keyframes
    assert counts[bags.COMMAND_TOPIC] == counts[bags.LIDAR_TO_BASE_TOPIC] == 3
    assert counts[bags.GROUND_TRUTH_TOPIC] == sum(len(c.frames) for c in commands)
    _, gt = temporal_ground_truth(bag)
    expected = json.loads(json.dumps(frames_json(val_dataset, commands, 2)))
    assert gt["commands"] == expected["commands"] and gt["keyframe_objects"] == expected["keyframe_objects"]
    # odometry x lidar_to_base is the pose evaluate_temporal uses
    from lidar_grounding_ros.core import odometry_pose

    store = messages.typestore()
    odoms = [store.deserialize_cdr(raw, mt) for _, mt, _, raw in bags.read_messages(bag, {bags.ODOM_TOPIC})]
    base = np.asarray(json.loads(bags.bag_custom_data(bag)[bags.LIDAR_TO_BASE_KEY])).reshape(4, 4)
    np.testing.assert_array_equal(odometry_pose(odoms[0]) @ base, commands[0].sequence[0].pose)
    assert messages.stamp_to_ns(odoms[0].header.stamp) == commands[0].sequence[0].timestamp * 1000
    # a recording with the GT boxes as the grounder's markers scores perfectly
    T = messages.rosbags_types()
    store = messages.typestore()
    from test_bags import write_bag

    items = []
    for _, mt, stamp, raw in bags.read_messages(bag, {bags.GROUND_TRUTH_TOPIC}):
        gt_marker = store.deserialize_cdr(raw, mt)
        payload = messages.marker_payload(gt_marker)
        items.append((bags.MARKER_TOPIC, "visualization_msgs/msg/Marker",
                      messages.box_marker(T, gt_marker.header, messages.marker_to_box(gt_marker), 0.9,
                                          payload["command"]), stamp))
    write_bag(tmp_path / "rec", items)
    result, predictions, stats = evaluate_bag(tmp_path / "rec", bag)
    assert stats["paired"] == stats["frames"] == len(predictions) and result["track_rate"] == 1.0
    assert result["bev_ap"]["A"] == 100.0 and result["switch_rate"] == 0.0
