"""The Talk2Car-on-nuScenes loader: box chain, points, frustum filter, augmentation, errors, collate.

The simulator dataroot (``sim_dataroot``) has real nuScenes tables, so the devkit is the oracle for
every transform; the real sweep in ../shared checks the point reader and the frustum filter.
"""
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from nuscenes.utils.data_classes import LidarPointCloud
from nuscenes.utils.geometry_utils import view_points
from nuscenes.utils.data_classes import Box
from pyquaternion import Quaternion

from models.boxes import from_nuscenes_box, normalize_angle, points_in_boxes
from models.classes import SUPER_CLASSES
from models.inputs import GroundingSample, collate, front_camera_mask, paint_points
from training.data.augment import GlobalScaleTranslate
from training.data.nuscenes import (PAINT_REDUCE, Talk2CarDataset, boxes_to_frame, find_version, lidar_box_both_ways,
                                    load_nuscenes, read_image, read_lidar_points)
from training.data.talk2car import load_commands

REPO = Path(__file__).resolve().parents[1]
ANNOTATION_KEYS = {"command_token", "command", "category", "center", "size", "yaw", "tags"}


@pytest.fixture(scope="module")
def nusc(sim_dataroot):
    return load_nuscenes(sim_dataroot)


@pytest.fixture(scope="module")
def val_file(sim_dataroot):
    return sim_dataroot / "talk2car" / "val_commands.json"


@pytest.fixture(scope="module")
def val_set(sim_dataroot, val_file, nusc):
    return Talk2CarDataset(sim_dataroot, val_file, nusc=nusc, load_image=True)


def _devkit_in_image(nusc, points_xyz, cam_sd, lidar_sd):
    """The devkit's own chain (as NuScenesExplorer.map_pointcloud_to_image): lidar -> ego -> global -> ego -> cam."""
    pc = LidarPointCloud(np.vstack([points_xyz.T.astype(np.float64), np.zeros((1, len(points_xyz)))]))
    for sd, forward in ((lidar_sd, True), (cam_sd, False)):
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        pose = nusc.get("ego_pose", sd["ego_pose_token"])
        if forward:
            pc.rotate(Quaternion(cs["rotation"]).rotation_matrix)
            pc.translate(np.array(cs["translation"]))
            pc.rotate(Quaternion(pose["rotation"]).rotation_matrix)
            pc.translate(np.array(pose["translation"]))
        else:
            pc.translate(-np.array(pose["translation"]))
            pc.rotate(Quaternion(pose["rotation"]).rotation_matrix.T)
            pc.translate(-np.array(cs["translation"]))
            pc.rotate(Quaternion(cs["rotation"]).rotation_matrix.T)
    depth = pc.points[2]
    intrinsic = np.array(nusc.get("calibrated_sensor", cam_sd["calibrated_sensor_token"])["camera_intrinsic"])
    uv = view_points(pc.points[:3], intrinsic, normalize=True)
    return (depth > 0) & (uv[0] >= 0) & (uv[0] < cam_sd["width"]) & (uv[1] >= 0) & (uv[1] < cam_sd["height"])


def _devkit_to_lidar(nusc, box, sd_chain):
    """The devkit's own Box chain (as its get_sample_data): through each (sample_data, direction) in turn, sensor ->
    ego -> global when forward, global -> ego -> sensor otherwise."""
    for sd, forward in sd_chain:
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        pose = nusc.get("ego_pose", sd["ego_pose_token"])
        if forward:
            box.rotate(Quaternion(cs["rotation"]))
            box.translate(np.array(cs["translation"]))
            box.rotate(Quaternion(pose["rotation"]))
            box.translate(np.array(pose["translation"]))
        else:
            box.translate(-np.array(pose["translation"]))
            box.rotate(Quaternion(pose["rotation"]).inverse)
            box.translate(-np.array(cs["translation"]))
            box.rotate(Quaternion(cs["rotation"]).inverse)
    return from_nuscenes_box(box)


# ---------------------------------------------------------------------------------------------- real data


def test_reader_keeps_the_ring_on_a_real_sweep(nuscenes_samples_dir):
    path = next(nuscenes_samples_dir.glob("n015-*LIDAR_TOP*.pcd.bin"))
    points = read_lidar_points(path, "real")
    assert points.shape == (34688, 5) and points.dtype == np.float32
    devkit = LidarPointCloud.from_file(str(path)).points.T  # x, y, z, intensity only
    np.testing.assert_array_equal(points[:, :4], devkit)
    assert set(np.unique(points[:, 4]).astype(int)) == set(range(32))  # 32 rings of the HDL-32E


def test_front_camera_mask_on_real_calibration(nuscenes_samples_dir):
    info = json.loads(next(nuscenes_samples_dir.glob("*_info.json")).read_text())["data_list"][0]
    cam = info["images"]["CAM_FRONT"]
    points = read_lidar_points(nuscenes_samples_dir / info["lidar_points"]["lidar_path"], "real")
    lidar2cam, intrinsic = np.array(cam["lidar2cam"]), np.array(cam["cam2img"])
    mask = front_camera_mask(points, lidar2cam, intrinsic, (1600, 900))
    cam_xyz = points[:, :3].astype(np.float64) @ lidar2cam[:3, :3].T + lidar2cam[:3, 3]
    uv = view_points(cam_xyz.T, intrinsic, normalize=True)
    expected = (cam_xyz[:, 2] > 0) & (uv[0] >= 0) & (uv[0] < 1600) & (uv[1] >= 0) & (uv[1] < 900)
    np.testing.assert_array_equal(mask, expected)
    assert 1000 < mask.sum() < len(points) // 2  # the front camera sees a slice of the sweep
    assert (points[mask, 1] > 0).all()  # everything kept is ahead of the car (y forward)


def test_paint_points_on_the_real_sweep_take_the_pixel_the_devkit_projects_to(nuscenes_samples_dir):
    """Oracle: the devkit's view_points on the real calibration, then the JPEG's pixel; a half-size copy of the
    frame is read at half the pixel coordinates; points behind or outside the camera are black."""
    info = json.loads(next(nuscenes_samples_dir.glob("*_info.json")).read_text())["data_list"][0]
    cam = info["images"]["CAM_FRONT"]
    points = read_lidar_points(nuscenes_samples_dir / info["lidar_points"]["lidar_path"], "real")
    image = read_image(nuscenes_samples_dir / cam["img_path"], "real")
    lidar2cam, intrinsic = np.array(cam["lidar2cam"]), np.array(cam["cam2img"])
    painted = paint_points(points, image, lidar2cam, intrinsic, (1600, 900))
    assert painted.shape == (len(points), 8) and painted.dtype == np.float32
    np.testing.assert_array_equal(painted[:, :5], points)
    cam_xyz = points[:, :3].astype(np.float64) @ lidar2cam[:3, :3].T + lidar2cam[:3, 3]
    uv = view_points(cam_xyz.T, intrinsic, normalize=True)[:2].T
    seen = (cam_xyz[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < 1600) & (uv[:, 1] >= 0) & (uv[:, 1] < 900)
    assert 1000 < seen.sum() < len(points) // 2
    pixel = np.floor(uv[seen]).astype(int)
    np.testing.assert_allclose(painted[seen, 5:], image[pixel[:, 1], pixel[:, 0]] / 255.0, atol=1e-6)
    assert (painted[~seen, 5:] == 0).all() and painted[seen, 5:].max() > 0.5
    half = image[::2, ::2]
    np.testing.assert_allclose(paint_points(points, half, lidar2cam, intrinsic, (1600, 900))[seen, 5:],
                               half[pixel[:, 1] // 2, pixel[:, 0] // 2] / 255.0, atol=1e-6)
    assert (paint_points(points, None, lidar2cam, intrinsic, (1600, 900))[:, 5:] == 0).all()
    with pytest.raises(ValueError, match="uint8"):
        paint_points(points, image.astype(np.float32), lidar2cam, intrinsic, (1600, 900))


def test_grounding_sample_validates():
    with pytest.raises(ValueError, match="points must be"):
        GroundingSample("t", "c", np.zeros((4, 2)))
    with pytest.raises(ValueError, match="box must be"):
        GroundingSample("t", "c", np.zeros((4, 5)), box=np.zeros(6))
    sample = GroundingSample("t", "c", np.zeros((4, 5), np.float64), box=np.zeros(7))
    assert sample.points.dtype == np.float32 and np.array_equal(sample.aug, np.eye(4))


def test_find_version(tmp_path):
    with pytest.raises(ValueError, match="none"):
        find_version(tmp_path)
    (tmp_path / "v1.0-mini").mkdir()
    assert find_version(tmp_path) == "v1.0-mini"
    (tmp_path / "v1.0-trainval").mkdir()
    with pytest.raises(ValueError, match="v1.0-mini.*v1.0-trainval"):
        find_version(tmp_path)
    with pytest.raises(FileNotFoundError, match="nope"):
        find_version(tmp_path / "nope")


# ---------------------------------------------------------------------------------------------- simulator


def test_camera_chain_agrees_with_box_token_annotations(sim_dataroot, nusc):
    checked = 0
    for split in ("train", "val"):
        for command in load_commands(sim_dataroot / "talk2car" / f"{split}_commands.json"):
            from_camera, from_annotation = lidar_box_both_ways(nusc, command)
            if from_annotation is None:
                continue
            checked += 1
            assert np.linalg.norm(from_camera[:3] - from_annotation[:3]) <= 0.01, command.command_token
            assert abs(normalize_angle(from_camera[6] - from_annotation[6])) <= 0.01, command.command_token
            np.testing.assert_allclose(from_camera[3:6], from_annotation[3:6], atol=1e-6)
    assert checked >= 10


def test_boxes_to_frame_matches_the_devkit_box_for_any_rotation():
    rng = np.random.default_rng(0)
    n = 200
    centers, sizes = rng.normal(0, 20, (n, 3)), rng.uniform(0.3, 12, (n, 3))
    rotations = rng.normal(size=(n, 4)) * rng.uniform(0.5, 2.0, (n, 1))  # any axis, not unit length
    transform = np.eye(4)
    transform[:3, :3] = Quaternion(rng.normal(size=4)).rotation_matrix
    transform[:3, 3] = rng.normal(0, 100, 3)
    per_box = np.stack([transform] * n)
    per_box[1::2, :3, 3] += 5.0
    for transforms in (transform, per_box):
        got = boxes_to_frame(transforms, centers, sizes, rotations)
        for i in range(n):
            m = transforms if transforms.ndim == 2 else transforms[i]
            box = Box(centers[i], sizes[i], Quaternion(rotations[i]))
            box.rotate(Quaternion(matrix=m[:3, :3]))
            box.translate(m[:3, 3])
            want = from_nuscenes_box(box)
            np.testing.assert_allclose(got[i, :6], want[:6], atol=1e-9)
            assert abs(normalize_angle(got[i, 6] - want[6])) < 1e-9


def test_dataset_boxes_follow_the_devkit_chain(sim_dataroot, nusc):
    commands = [c for split in ("train", "val")
                for c in load_commands(sim_dataroot / "talk2car" / f"{split}_commands.json")]
    dataset = Talk2CarDataset(sim_dataroot, commands, nusc=nusc, with_all_boxes=True)
    keyframes_checked = set()
    for i, command in enumerate(dataset.commands):
        cam_sd = nusc.get("sample_data", command.cam_token)
        lidar_sd = nusc.get("sample_data", nusc.get("sample", cam_sd["sample_token"])["data"]["LIDAR_TOP"])
        want = _devkit_to_lidar(nusc, command.camera_box(), ((cam_sd, True), (lidar_sd, False)))
        np.testing.assert_allclose(dataset.boxes[i, :6], want[:6], atol=1e-9)
        assert abs(normalize_angle(dataset.boxes[i, 6] - want[6])) < 1e-9
        keyframe = dataset.keyframe(i)
        if keyframe.lidar_token in keyframes_checked:
            continue
        keyframes_checked.add(keyframe.lidar_token)
        tokens = [t for t in nusc.get("sample", keyframe.sample_token)["anns"]
                  if nusc.get("sample_annotation", t)["num_lidar_pts"] > 0]
        want = np.array([_devkit_to_lidar(nusc, nusc.get_box(t), ((lidar_sd, False),)) for t in tokens])
        got = keyframe.all_boxes
        assert len(got) == len(want) > 0
        np.testing.assert_allclose(got[:, :6], want[:, :6], atol=1e-4)  # all_boxes are float32
        assert np.abs(normalize_angle(got[:, 6] - want[:, 6])).max() < 1e-5
    assert len(keyframes_checked) >= 10, len(keyframes_checked)


def test_dataset_boxes_and_categories(val_set, val_file):
    raw = load_commands(val_file)
    assert len(val_set) + val_set.dropped == len(raw) and len(val_set) > 0
    sample = val_set[0]
    assert sample.box.dtype == np.float32 and sample.box.shape == (7,)
    np.testing.assert_allclose(sample.box, val_set.boxes[0], atol=1e-4)
    assert sample.category in SUPER_CLASSES and np.array_equal(sample.aug, np.eye(4))
    assert sample.command_token == val_set.commands[0].command_token
    assert sample.tags == list(val_set.commands[0].tags)


def test_points_shape_dtype_and_frustum(val_set, nusc):
    sample = val_set[0]
    assert sample.points.ndim == 2 and sample.points.shape[1] == 5 and sample.points.dtype == np.float32
    assert len(sample.points) > 0
    cam_sd, lidar_sd = nusc.get("sample_data", sample.cam_token), nusc.get("sample_data", sample.lidar_token)
    assert cam_sd["sample_token"] == lidar_sd["sample_token"] == sample.sample_token
    assert sample.timestamp == lidar_sd["timestamp"]
    assert _devkit_in_image(nusc, sample.points[:, :3], cam_sd, lidar_sd).all()

    unfiltered = Talk2CarDataset(val_set.dataroot, val_set.commands[:1], nusc=nusc, front_camera_filter=False)[0]
    inside = _devkit_in_image(nusc, unfiltered.points[:, :3], cam_sd, lidar_sd)
    assert 0 < inside.sum() < len(unfiltered.points)
    np.testing.assert_array_equal(unfiltered.points[inside], sample.points)  # exactly the devkit's in-image points


def test_image_and_lidar2cam(val_set, nusc):
    sample = val_set[0]
    cam_sd = nusc.get("sample_data", sample.cam_token)
    assert sample.image.dtype == np.uint8 and sample.image.shape == (cam_sd["height"], cam_sd["width"], 3)
    # lidar2cam must be the devkit's chain: compare where 100 points land.
    xyz = np.random.default_rng(0).uniform(-30, 30, (100, 3))
    cam = xyz @ sample.lidar2cam[:3, :3].T + sample.lidar2cam[:3, 3]
    mine = (cam[:, 2] > 0) & front_camera_mask(xyz, sample.lidar2cam, sample.cam_intrinsic,
                                                (cam_sd["width"], cam_sd["height"]))
    np.testing.assert_array_equal(mine, _devkit_in_image(nusc, xyz, cam_sd, nusc.get("sample_data", sample.lidar_token)))


def test_painted_loader_appends_the_frames_colours_before_augmenting(sim_dataroot, val_file, val_set, nusc):
    painted = Talk2CarDataset(sim_dataroot, val_file, nusc=nusc, paint_points=True)
    sample, plain = painted[0], val_set[0]
    assert sample.image is None and sample.points.shape[1] == plain.points.shape[1] + 3
    np.testing.assert_array_equal(sample.points[:, :5], plain.points)
    quarter = read_image(painted.image_path(0), sample.cam_token, reduce=PAINT_REDUCE)  # the JPEG decoded at 1/4
    assert quarter.shape == (plain.image.shape[0] // 4, plain.image.shape[1] // 4, 3)
    np.testing.assert_array_equal(sample.points, paint_points(plain.points, quarter, plain.lidar2cam,
                                                              plain.cam_intrinsic, plain.image.shape[1::-1]))
    full = paint_points(plain.points, plain.image, plain.lidar2cam, plain.cam_intrinsic, plain.image.shape[1::-1])
    assert np.abs(sample.points[:, 5:] - full[:, 5:]).mean() < 0.03  # the node paints from the full frame
    assert sample.points[:, 5:].std(axis=0).min() > 0.02  # a real picture: the colours vary over the points
    augmented = Talk2CarDataset(sim_dataroot, val_file, nusc=nusc, paint_points=True, seed=0,
                                augment=GlobalScaleTranslate(translate_std=(1.0, 1.0, 0.0)))[0]
    np.testing.assert_array_equal(augmented.points[:, 5:], sample.points[:, 5:])  # colours move with their points
    assert not np.allclose(augmented.points[:, :3], sample.points[:, :3])


def test_sweeps_match_devkit_multisweep(sim_dataroot, nusc):
    dataset = Talk2CarDataset(sim_dataroot, sim_dataroot / "talk2car" / "train_commands.json", nusc=nusc,
                              front_camera_filter=False, n_sweeps=3)
    index = next(i for i in range(len(dataset)) if len(dataset._keyframes[i].sweeps) == 3)
    points = dataset[index].points
    assert points.shape[1] == 6 and points.dtype == np.float32
    sample_rec = nusc.get("sample", dataset[index].sample_token)
    devkit, times = LidarPointCloud.from_file_multisweep(nusc, sample_rec, "LIDAR_TOP", "LIDAR_TOP", nsweeps=4)
    # The devkit also drops close points from the keyframe; CenterPoint (and we) only from the sweeps.
    close = (np.abs(points[:, 0]) < 1.0) & (np.abs(points[:, 1]) < 1.0) & (points[:, 5] == 0)
    ours = points[~close]
    assert len(ours) == devkit.nbr_points()
    np.testing.assert_allclose(ours[:, :4], devkit.points.T, atol=2e-3)
    np.testing.assert_allclose(ours[:, 5], times[0], atol=1e-6)
    assert len(np.unique(ours[:, 5])) == 4 and ours[:, 5].min() == 0


def test_augmentation_moves_points_and_box_together(val_set):
    sample = val_set[0]
    inside = points_in_boxes(sample.points, sample.box[None].astype(np.float64))[0]
    assert inside.sum() > 0, "the referred object should have LiDAR points"
    aug = GlobalScaleTranslate(scale_range=(0.9, 1.1), translate_std=(0.5, 0.5, 0.2))
    rng = np.random.default_rng(3)
    moved = aug(sample, rng)
    scale = np.cbrt(np.linalg.det(moved.aug[:3, :3]))
    assert not np.allclose(moved.aug, np.eye(4)) and 0.9 <= scale <= 1.1
    np.testing.assert_allclose(moved.box[3:6], sample.box[3:6] * scale, rtol=1e-5)
    assert moved.box[6] == pytest.approx(sample.box[6], abs=1e-6)
    np.testing.assert_array_equal(points_in_boxes(moved.points, moved.box[None].astype(np.float64))[0], inside)
    back = moved.points[:, :3].astype(np.float64) @ np.linalg.inv(moved.aug)[:3, :3].T + np.linalg.inv(moved.aug)[:3, 3]
    np.testing.assert_allclose(back, sample.points[:, :3], atol=1e-4)  # the image branch can undo it
    np.testing.assert_array_equal(moved.points[:, 3:], sample.points[:, 3:])

    # Rotation and a mirror flip (off by default) stay consistent and are recorded too.
    wild = GlobalScaleTranslate(rotation_range=(-0.8, 0.8), flip_x_prob=1.0)(sample, rng)
    np.testing.assert_array_equal(points_in_boxes(wild.points, wild.box[None].astype(np.float64))[0], inside)
    assert np.linalg.det(wild.aug[:3, :3]) < 0  # the mirror is in the recorded matrix


@pytest.mark.parametrize("text, mirrored", [
    ("park behind the red car on the left", "park behind the red car on the right"),
    ("stop right behind the bus to our right right now", "stop right behind the bus to our left right now"),
    ("the truck on the left-hand side, turn right after it", "the truck on the right-hand side, turn right after it"),
    ("Tail the moped left of us", "Tail the moped right of us"),
    ("the car right next to the cone", "the car right next to the cone"),
])
def test_left_right_mirror_rewrites_the_side_words(text, mirrored):
    from training.data.augment import mirror_sides

    assert mirror_sides(text) == mirrored and mirror_sides(mirrored) == text
    sample = GroundingSample(command_token="t", command=text, points=np.zeros((4, 5), np.float32),
                             box=np.array([-5.0, 10.0, 0.0, 2.0, 4.0, 1.5, 0.3], np.float32), category="car")
    rng = np.random.default_rng(0)
    flipped = GlobalScaleTranslate(scale_range=(1.0, 1.0), translate_std=(0, 0, 0), flip_x_prob=1.0)(sample, rng)
    assert flipped.command == mirrored and flipped.box[0] == pytest.approx(5.0)  # the car moved to the right too
    kept = GlobalScaleTranslate(rotation_range=(-0.5, 0.5))(sample, rng)
    assert kept.command == text


def test_augment_hook_and_seed(sim_dataroot, val_file, nusc):
    aug = GlobalScaleTranslate()
    a = Talk2CarDataset(sim_dataroot, val_file, nusc=nusc, augment=aug, seed=7)
    b = Talk2CarDataset(sim_dataroot, val_file, nusc=nusc, augment=aug, seed=7)
    np.testing.assert_array_equal(a[0].aug, b[0].aug)
    assert not np.allclose(a[0].aug, np.eye(4))
    a.set_epoch(1)
    assert not np.allclose(a[0].aug, b[0].aug)
    with pytest.raises(TypeError, match="augment must be a callable"):
        Talk2CarDataset(sim_dataroot, val_file, nusc=nusc, augment="scale")


def test_missing_files_name_file_and_token(sim_dataroot, val_file, tmp_path):
    root = tmp_path / "broken"
    shutil.copytree(sim_dataroot, root, copy_function=os.symlink)  # cheap: every file a link
    dataset = Talk2CarDataset(root, val_file, load_image=True)
    sample = dataset._keyframes[0]
    sample.lidar_path.unlink()
    with pytest.raises(FileNotFoundError) as info:
        dataset[0]
    text = str(info.value)
    assert str(sample.lidar_path) in text and sample.lidar_token in text and dataset.commands[0].command_token in text
    other = next(i for i in range(len(dataset)) if dataset._keyframes[i].lidar_token != sample.lidar_token)
    dataset.image_path(other).unlink()
    with pytest.raises(FileNotFoundError) as info:
        dataset[other]
    assert str(dataset.image_path(other)) in str(info.value) and dataset._keyframes[other].cam_token in str(info.value)


def test_annotations_cli(sim_dataroot, val_file, val_set, tmp_path):
    out = tmp_path / "ann.json"
    result = subprocess.run([sys.executable, "-m", "training.annotations", "--dataroot", str(sim_dataroot),
                             "--commands", str(val_file), "--out", str(out)],
                            cwd=REPO, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert "dropped" in result.stderr
    records = json.loads(out.read_text())
    assert len(records) == len(val_set)
    for record, command, box in zip(records, val_set.commands, val_set.boxes):
        assert set(record) == ANNOTATION_KEYS
        assert record["command_token"] == command.command_token and record["command"] == command.command
        assert record["category"] == command.super_class and record["tags"] == list(command.tags)
        np.testing.assert_allclose([*record["center"], *record["size"], record["yaw"]], box)


def test_collate_shapes(val_set):
    samples = [val_set[i] for i in range(min(3, len(val_set)))]
    batch = collate(samples)
    b = len(samples)
    assert [tuple(p.shape) for p in batch["points"]] == [s.points.shape for s in samples]
    assert all(p.dtype == torch.float32 for p in batch["points"])
    assert batch["commands"] == [s.command for s in samples]
    assert batch["gt_boxes"].shape == (b, 7) and batch["gt_boxes"].dtype == torch.float32
    h, w = samples[0].image.shape[:2]
    assert batch["images"].shape == (b, 3, h, w) and 0 <= batch["images"].min() and batch["images"].max() <= 1
    assert batch["cam_intrinsics"].shape == (b, 3, 3) and batch["lidar2cam"].shape == (b, 4, 4)
    assert batch["aug"].shape == (b, 4, 4)
    np.testing.assert_allclose(batch["images"][0, :, 5, 7].numpy() * 255, samples[0].image[5, 7], atol=1e-3)

    no_image = [GroundingSample(s.command_token, s.command, s.points) for s in samples]
    plain = collate(no_image)
    assert set(plain) == {"points", "commands"}
    with pytest.raises(ValueError, match="some samples have an image"):
        collate(samples[:1] + no_image[1:])
