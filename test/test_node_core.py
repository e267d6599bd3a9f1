"""The grounder's ROS-free core: every bad-input case, the latest-only slot, and equality with direct
model calls (the offline path) on the real nuScenes sweep. No rclpy node is started here."""
import json
import logging
import threading
import time

import numpy as np
import pytest
import torch

from lidar_grounding_ros import messages
from lidar_grounding_ros.core import (CheckpointError, DropCounter, GrounderCore, GrounderParams, InputError,
                                      LatestSlot, ParameterError, decode_command, image_to_rgb, subsample)
from lidar_grounding_ros.pointcloud2 import array_to_cloud

SWEEP = "n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin"
INFO = "demo_n015-2018-07-24-11-22-45+0800_info.json"
T = messages.rosbags_types()

# A deliberately small MSSG (pillars, 64x64 BEV, 1 BERT layer) so a CPU prediction takes ~0.3 s.
TINY_CONFIG = {
    "data": {"front_camera_filter": False},
    "model": {"type": "mssg",
              "point_encoder": {"type": "pillars", "point_cloud_range": [-51.2, -51.2, -5, 51.2, 51.2, 3],
                                "voxel_size": [1.6, 1.6, 8], "num_filters": [16]},
              "bev_backbone": {"layer_nums": [1, 1], "num_filters": [16, 32], "num_upsample_filters": [16, 16]},
              "fusion": {"channels": 32}, "head": {"head_channels": 16},
              "wsa": {"num_blocks": 1, "num_heads": 2, "window_size": 8},
              "text_encoder": {"type": "bert", "num_layers": 1}},
}


@pytest.fixture(scope="module")
def model():
    from training.checkpoint import build_model

    torch.set_num_threads(2)
    torch.manual_seed(0)
    return build_model(TINY_CONFIG).eval()


@pytest.fixture(scope="module")
def real_frame(nuscenes_samples_dir):
    points = np.fromfile(nuscenes_samples_dir / SWEEP, dtype=np.float32).reshape(-1, 5)
    cam = json.loads((nuscenes_samples_dir / INFO).read_text())["data_list"][0]["images"]["CAM_FRONT"]
    return {"points": points, "lidar2cam": np.asarray(cam["lidar2cam"], dtype=np.float64),
            "intrinsic": np.asarray(cam["cam2img"], dtype=np.float64)[:3, :3], "width": 1600, "height": 900}


def make_core(model, front_camera_filter=False, **params):
    config = json.loads(json.dumps(TINY_CONFIG))
    config["data"]["front_camera_filter"] = front_camera_filter
    return GrounderCore(model, config, GrounderParams(**params))


def cloud(points, stamp_ns=1_532_402_927_647_951_000, frame="LIDAR_TOP", fields=("x", "y", "z", "intensity", "ring"),
          **layout):
    return array_to_cloud(points, messages.make_header(T, stamp_ns, frame), fields, types=T, **layout)


def direct_prediction(model, points, command):
    """What the offline path computes for the same points and command."""
    from models.inputs import GroundingSample, collate

    out = model.predict(collate([GroundingSample(command_token="t", command=command, points=points)]))
    return out["boxes"][0].numpy().astype(np.float64), float(out["scores"][0])


# ----------------------------------------------------------------------------- pieces


def test_latest_slot_keeps_only_the_newest():
    slot = LatestSlot()
    assert slot.put(1) is False
    assert slot.put(2) is True and slot.put(3) is True
    assert slot.take(0.01) == 3
    assert slot.take(0.01) is None
    # A fast producer and a slow consumer: the consumer only ever sees fresh items, never a backlog.
    seen, stop = [], threading.Event()

    def consume():
        while not stop.is_set():
            item = slot.take(0.05)
            if item is not None:
                seen.append(item)
                time.sleep(0.02)

    worker = threading.Thread(target=consume)
    worker.start()
    replaced = sum(slot.put(i) for i in range(200) if not time.sleep(0.001))
    time.sleep(0.1)
    stop.set()
    worker.join(2)
    assert seen[-1] == 199 and seen == sorted(seen)
    assert replaced + len(seen) == 200
    assert replaced > 100
    slot.close()
    assert slot.take(None) is None  # close wakes a waiting consumer


def test_drop_counter_reports_changes_only():
    drops = DropCounter()
    assert drops.report() is None
    drops.add("stale")
    drops.add("stale")
    drops.add("bad_cloud")
    assert drops.report() == "dropped since last report: bad_cloud 1, stale 2 (totals: bad_cloud 1, stale 2)"
    assert drops.report() is None
    drops.add("stale")
    assert drops.report().startswith("dropped since last report: stale 1 (totals: bad_cloud 1, stale 3)")


def test_invalid_utf8_commands():
    from rclpy.serialization import deserialize_message, serialize_message
    from std_msgs.msg import String

    assert decode_command("park behind the truck") == "park behind the truck"
    assert decode_command("gare-toi derrière le camion".encode()) == "gare-toi derrière le camion"
    with pytest.raises(InputError, match="not valid UTF-8"):
        decode_command(b"park \xff\xfe behind")
    # What rclpy does with invalid UTF-8 on the wire: it decodes with errors="replace" (U+FFFD).
    wire = bytearray(serialize_message(String(data="park XX behind")))
    at = wire.index(b"XX")
    wire[at:at + 2] = b"\xff\xfe"
    received = deserialize_message(bytes(wire), String).data
    assert received == "park \ufffd\ufffd behind"
    with pytest.raises(InputError, match="U\\+FFFD"):
        decode_command(received)


def test_image_to_rgb_encodings_and_padding():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (5, 7, 3), dtype=np.uint8)
    header = messages.make_header(T, 1, "cam")

    def image(encoding, pixels, pad=0):
        h, w = pixels.shape[:2]
        rows = pixels.reshape(h, -1)
        rows = np.concatenate([rows, np.zeros((h, pad), np.uint8)], axis=1)
        return T.Image(header=header, height=h, width=w, encoding=encoding, is_bigendian=0, step=rows.shape[1],
                       data=rows.reshape(-1).copy())

    np.testing.assert_array_equal(image_to_rgb(image("rgb8", rgb, pad=3)), rgb)
    np.testing.assert_array_equal(image_to_rgb(image("bgr8", rgb[..., ::-1].copy())), rgb)
    rgba = np.concatenate([rgb, np.full((5, 7, 1), 255, np.uint8)], axis=2)
    np.testing.assert_array_equal(image_to_rgb(image("rgba8", rgba, pad=4)), rgb)
    np.testing.assert_array_equal(image_to_rgb(image("bgra8", rgba[..., [2, 1, 0, 3]].copy())), rgb)
    gray = rgb[..., :1].copy()
    np.testing.assert_array_equal(image_to_rgb(image("mono8", gray)), np.repeat(gray, 3, axis=2))
    with pytest.raises(InputError, match="encoding 'yuv422' is not supported"):
        image_to_rgb(image("yuv422", rgb))
    short = image("rgb8", rgb)
    short.data = short.data[:-1]
    with pytest.raises(InputError, match="inconsistent"):
        image_to_rgb(short)


def test_subsample_is_deterministic_and_ordered():
    points = np.arange(1000, dtype=np.float32).reshape(-1, 1).repeat(5, axis=1)
    kept = subsample(points, 300)
    assert kept.shape == (300, 5)
    np.testing.assert_array_equal(kept, subsample(points, 300))
    assert (np.diff(kept[:, 0]) > 0).all() and kept[0, 0] == 0
    assert subsample(points, 2000) is points


def test_parameters_are_validated():
    with pytest.raises(ParameterError, match="16 floats"):
        GrounderParams(lidar_to_camera=[1.0] * 15)
    with pytest.raises(ParameterError, match="not a rotation"):
        GrounderParams(lidar_to_camera=[2.0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1])
    with pytest.raises(ParameterError, match="must contain x, y and z"):
        GrounderParams(fields=["x", "y", "intensity"])
    with pytest.raises(ParameterError, match="max_points"):
        GrounderParams(max_points=0)
    assert GrounderParams(lidar_to_camera=[]).lidar_to_camera is None


def test_missing_and_corrupt_checkpoints(tmp_path, model):
    from training.checkpoint import save_model

    with pytest.raises(CheckpointError, match="model_path is empty"):
        GrounderCore.from_checkpoint("")
    with pytest.raises(CheckpointError, match=str(tmp_path / "nope")):
        GrounderCore.from_checkpoint(tmp_path / "nope")
    good = save_model(model, TINY_CONFIG, tmp_path / "ckpt")
    (good / "model.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(CheckpointError, match="model.safetensors"):
        GrounderCore.from_checkpoint(good)


# ----------------------------------------------------------------------------- grounding


def test_grounds_real_sweep_like_offline_and_keeps_the_command(model, real_frame):
    core = make_core(model)
    assert core.ground(cloud(real_frame["points"])) is None  # no command yet
    assert core.drops.total["no_command"] == 1
    assert core.set_command("park behind the white truck on the right") is None
    box, score = direct_prediction(model, real_frame["points"], "park behind the white truck on the right")
    for stamp in (10, 20):  # the command stays active for every new cloud
        result = core.ground(cloud(real_frame["points"], stamp_ns=stamp))
        assert (result.stamp_ns, result.frame_id) == (stamp, "LIDAR_TOP")
        np.testing.assert_allclose(result.box, box, atol=1e-5)
        assert result.score == pytest.approx(score, rel=1e-5)
        assert result.timings_ms["points"] == real_frame["points"].shape[0]


def test_empty_command_deletes_and_stops(model, real_frame):
    core = make_core(model)
    core.set_command("the red car")
    core.ground(cloud(real_frame["points"][:2000], stamp_ns=77, frame="velodyne"))
    cleared = core.set_command("   ")
    assert cleared.is_delete and cleared.reason == "cleared"
    assert (cleared.stamp_ns, cleared.frame_id) == (77, "velodyne")
    assert core.command is None
    assert core.ground(cloud(real_frame["points"][:2000])) is None


def test_bad_clouds_are_dropped_and_the_core_keeps_serving(model, real_frame, caplog):
    caplog.set_level(logging.INFO, logger="lidar_grounding_ros")
    core = make_core(model)
    core.set_command("the car on the left")
    points = real_frame["points"][:3000]
    no_z = cloud(points[:, [0, 1, 3]], fields=("x", "y", "intensity"))
    good = cloud(points)
    short = T.PointCloud2(header=good.header, height=1, width=good.width, fields=good.fields, is_bigendian=False,
                          point_step=20, row_step=good.row_step, data=good.data[:-20], is_dense=True)
    narrow = T.PointCloud2(header=good.header, height=1, width=good.width, fields=good.fields, is_bigendian=False,
                           point_step=16, row_step=good.row_step, data=good.data, is_dense=True)
    empty = cloud(np.zeros((0, 5), np.float32))
    all_nan = cloud(np.full((10, 5), np.nan, np.float32))
    for bad in (no_z, short, narrow, empty, all_nan):
        assert core.ground(bad) is None
    assert core.drops.total["bad_cloud"] == 3 and core.drops.total["empty_cloud"] == 2
    text = caplog.text
    assert "lacks field(s) ['z']" in text
    assert "data has 59980 bytes, expected row_step x height" in text
    assert "beyond point_step 16" in text
    assert "empty cloud" in text and "all 10 points are NaN/Inf" in text
    assert core.ground(good).box is not None  # still serving


def test_nan_points_are_dropped_not_the_cloud(model, real_frame):
    core = make_core(model)
    core.set_command("the truck")
    points = real_frame["points"][:5000].copy()
    holed = points.copy()
    holed[::7, 1] = np.nan
    holed[3::11, 4] = np.inf
    finite = np.isfinite(holed).all(axis=1)
    result = core.ground(cloud(holed))
    assert result.timings_ms["points"] == finite.sum()
    box, _ = direct_prediction(model, points[finite], "the truck")
    np.testing.assert_allclose(result.box, box, atol=1e-5)


def test_max_points_subsamples_deterministically_and_warns(model, real_frame, caplog):
    caplog.set_level(logging.WARNING, logger="lidar_grounding_ros")
    core = make_core(model, max_points=10_000)
    core.set_command("the bus")
    first = core.ground(cloud(real_frame["points"]))
    second = core.ground(cloud(real_frame["points"]))
    assert first.timings_ms["points"] == 10_000
    np.testing.assert_array_equal(first.box, second.box)
    box, _ = direct_prediction(model, subsample(real_frame["points"], 10_000), "the bus")
    np.testing.assert_allclose(first.box, box, atol=1e-5)
    assert "more than max_points=10000: subsampled" in caplog.text


def test_front_camera_filter_uses_the_dataset_function(model, real_frame, caplog):
    from models.inputs import front_camera_mask

    caplog.set_level(logging.WARNING, logger="lidar_grounding_ros")
    core = make_core(model, front_camera_filter=True)
    core.set_command("the pedestrian")
    msg = cloud(real_frame["points"])
    assert core.ground(msg) is None and core.drops.total["no_camera_info"] == 1
    header = messages.make_header(T, 1, "CAM_FRONT")
    core.set_camera_info(messages.camera_info_msg(T, header, real_frame["intrinsic"], 1600, 900))
    assert core.ground(msg) is None and core.drops.total["no_extrinsic"] == 1
    assert "lidar_to_camera parameter" in caplog.text
    core.set_lidar_to_camera(real_frame["lidar2cam"].ravel())
    result = core.ground(msg)
    mask = front_camera_mask(real_frame["points"], real_frame["lidar2cam"], real_frame["intrinsic"], (1600, 900))
    assert 0 < mask.sum() < 0.5 * mask.size  # the front camera sees a wedge of the sweep
    assert result.timings_ms["points"] == mask.sum()
    box, _ = direct_prediction(model, real_frame["points"][mask], "the pedestrian")
    np.testing.assert_allclose(result.box, box, atol=1e-5)
    # The same extrinsic as a parameter gives the same box.
    by_param = make_core(model, front_camera_filter=True, lidar_to_camera=real_frame["lidar2cam"].ravel().tolist())
    by_param.set_command("the pedestrian")
    by_param.set_camera_info(messages.camera_info_msg(T, header, real_frame["intrinsic"], 1600, 900))
    np.testing.assert_array_equal(by_param.ground(msg).box, result.box)


def test_painted_checkpoint_paints_with_the_loaders_function_on_the_real_frame(real_frame, nuscenes_samples_dir,
                                                                                 caplog):
    """data.paint_points: the node colours the filtered points from the Image nearest in time, exactly as the
    offline loader does (same function, real sweep + its real CAM_FRONT JPEG); without an image they are black."""
    from models.inputs import front_camera_mask, paint_points
    from training.checkpoint import build_model
    from training.data.nuscenes import read_image

    caplog.set_level(logging.WARNING, logger="lidar_grounding_ros")
    config = json.loads(json.dumps(TINY_CONFIG))
    config["data"] = {"front_camera_filter": True, "paint_points": True}
    config["model"]["attributes"] = {"painted_columns": [5, 6, 7]}  # mssg_paint_sim's colour path
    torch.manual_seed(0)
    painted_model = build_model(config).eval()
    core = GrounderCore(painted_model, config, GrounderParams(lidar_to_camera=real_frame["lidar2cam"].ravel().tolist(), track=False))
    assert core.uses_image and not core.image_in_batch
    core.warm_up()
    core.set_command("the white car")
    header = messages.make_header(T, 1, "CAM_FRONT")
    core.set_camera_info(messages.camera_info_msg(T, header, real_frame["intrinsic"], 1600, 900))
    msg = cloud(real_frame["points"])
    mask = front_camera_mask(real_frame["points"], real_frame["lidar2cam"], real_frame["intrinsic"], (1600, 900))
    black = core.ground(msg)  # no image yet: grounded with black points, said once
    assert "black painted points" in caplog.text
    unpainted = paint_points(real_frame["points"][mask], None, np.eye(4), np.eye(3), (1, 1))
    np.testing.assert_allclose(black.box, direct_prediction(painted_model, unpainted, "the white car")[0], atol=1e-5)
    jpeg = next(nuscenes_samples_dir.glob("*__CAM_FRONT__*.jpg"))
    image = read_image(jpeg, "real")
    core.add_image(messages.image_msg(T, messages.make_header(T, msg.header.stamp.sec * 10**9
                                                              + msg.header.stamp.nanosec, "CAM_FRONT"), image))
    fed, predict = [], core._predict
    core._predict = lambda batch, *args: fed.append(batch) or predict(batch, *args)
    result = core.ground(msg)
    offline = paint_points(real_frame["points"][mask], image, real_frame["lidar2cam"], real_frame["intrinsic"],
                           (1600, 900))
    np.testing.assert_array_equal(fed[0]["points"][0].numpy(), offline)
    assert "images" not in fed[0] and offline[:, 5:].max() > 0.5  # the colours, not the frame, reach the model
    box, score = direct_prediction(painted_model, offline, "the white car")
    np.testing.assert_allclose(result.box, box, atol=1e-5)
    assert abs(result.score - score) < 1e-5


def test_low_score_publishes_delete(model, real_frame, caplog):
    caplog.set_level(logging.INFO, logger="lidar_grounding_ros")
    core = make_core(model, min_score=0.99)
    core.set_command("the cone")
    result = core.ground(cloud(real_frame["points"][:4000], stamp_ns=5))
    assert result.is_delete and result.reason == "low_score" and result.stamp_ns == 5
    assert "< min_score 0.99: box withdrawn (DELETE)" in caplog.text


def test_update_params_validates_like_start_up_and_swaps_atomically(model, real_frame):
    core = make_core(model, front_camera_filter=True)
    core.set_command("the car")
    before = core.params
    for changes, match in (({"max_points": 0}, "max_points"), ({"lidar_to_camera": [1.0] * 5}, "16 floats"),
                           ({"min_score": 0.5, "image_sync_tolerance": -1.0}, "image_sync_tolerance"),
                           ({"min_score": float("nan")}, "min_score"), ({"drop_report_period": 0.0}, "drop_report"),
                           ({"model_path": "x"}, "unknown parameter")):
        with pytest.raises(ParameterError, match=match):
            core.update_params(**changes)
        assert core.params is before  # all or nothing: min_score stayed too
    with pytest.raises(ParameterError, match="drop_report_period"):
        GrounderParams(drop_report_period=-1.0)  # the start-up rule is the same code

    core.set_camera_info(messages.camera_info_msg(T, messages.make_header(T, 0, "CAM_FRONT"), real_frame["intrinsic"],
                                                  real_frame["width"], real_frame["height"]))
    msg = cloud(real_frame["points"])
    assert core.ground(msg) is None and core.drops.total["no_extrinsic"] == 1
    params = core.update_params(lidar_to_camera=real_frame["lidar2cam"].ravel().tolist(), min_score=2.0,
                                max_points=500)
    assert core.params is params and params.max_points == 500 and params.fields == before.fields
    result = core.ground(msg)  # the extrinsic now set, the new min_score applies: DELETE
    assert result.is_delete and result.reason == "low_score" and result.timings_ms["points"] == 500
    core.update_params(min_score=0.0)
    assert not core.ground(msg).is_delete
    core.update_params(lidar_to_camera=[])  # unsets it, as an empty parameter at start-up
    assert core.ground(msg) is None and core.drops.total["no_extrinsic"] == 2


def test_bad_images_and_camera_info(model, caplog):
    caplog.set_level(logging.WARNING, logger="lidar_grounding_ros")
    core = make_core(model)
    header = messages.make_header(T, 1, "CAM_FRONT")
    image = messages.image_msg(T, header, np.zeros((4, 6, 3), np.uint8))
    core.add_image(image)
    assert core.drops.total["image_without_camera_info"] == 1
    assert "image without camera_info" in caplog.text
    core.set_camera_info(messages.camera_info_msg(T, header, np.zeros((3, 3)), 6, 4))
    assert core.drops.total["bad_camera_info"] == 1
    core.set_camera_info(messages.camera_info_msg(T, header, np.diag([5.0, 5.0, 1.0]), 6, 4))
    image.encoding = "16UC1"
    core.add_image(image)
    assert core.drops.total["bad_image"] == 1 and "encoding '16UC1' is not supported" in caplog.text
    image.encoding = "rgb8"
    core.add_image(image)
    assert core.nearest_image(1) is image
    assert core.nearest_image(1 + int(0.2e9)) is None  # beyond image_sync_tolerance


def test_invalid_and_long_commands(model, real_frame, caplog):
    caplog.set_level(logging.WARNING, logger="lidar_grounding_ros")
    core = make_core(model)
    core.set_command("the white van")
    core.set_command(b"the \xc3\x28 van")  # invalid UTF-8: dropped, the previous command stays
    core.set_command("the \ufffd van")
    assert core.command == "the white van" and core.drops.total["bad_command"] == 2
    long_command = "park next to the white van that is parked behind the red car on the right side " * 64
    assert len(long_command.encode()) > 5000
    core.set_command(long_command)
    assert core.command == long_command
    assert "exceeds the text encoder's 64 tokens" in caplog.text
    kept = core.tokenizer_prefix(long_command)
    tokenizer = model.tokenizer
    ids = tokenizer(long_command, truncation=True, max_length=64)["input_ids"]
    assert tokenizer(kept, truncation=True, max_length=64)["input_ids"] == ids
    assert len(tokenizer(kept)["input_ids"]) == 64  # the prefix is exactly what fits
    points = real_frame["points"][:4000]
    result = core.ground(cloud(points))
    np.testing.assert_allclose(result.box, direct_prediction(model, points, kept)[0], atol=1e-5)


def test_a_box_is_not_published_after_the_command_was_cleared(model, real_frame):
    core = make_core(model)
    core.set_command("the car")
    head_maps = core.backend.head_maps

    def head_maps_then_clear(batch, text):
        out = head_maps(batch, text)
        core.set_command("")  # arrives while the model runs
        return out

    core.backend.head_maps = head_maps_then_clear
    assert core.ground(cloud(real_frame["points"][:3000])) is None
    assert core.drops.total["command_cleared"] == 1


def test_a_cloud_is_grounded_with_the_command_active_when_it_arrived(model, real_frame):
    core = make_core(model)
    core.set_command("the new command")
    points = real_frame["points"][:3000]
    result = core.ground(cloud(points), command="the command at arrival")
    assert result.command == "the command at arrival"
    np.testing.assert_allclose(result.box, direct_prediction(model, points, "the command at arrival")[0], atol=1e-5)
    core.set_command("")
    assert core.ground(cloud(points), command="the command at arrival") is None  # cleared since: nothing
