"""Box geometry and camera projection against a real nuScenes sweep and its mmdet3d info JSON.

Finding (what these tests pin down): the info JSON's ``bbox_3d`` z is the box's geometric (gravity)
centre, not the bottom centre mmdet3d's LiDARInstance3DBoxes use internally, and its yaw is already
in our convention (heading (cos yaw, sin yaw), dx along it). With z as centre, counting the sweep's
points per box reproduces ``num_lidar_pts`` exactly for 61 of 69 boxes (correlation 0.9999); reading
z as the bottom gives 14 of 69; the old mmdet3d yaw (-yaw - pi/2) gives 0.93. Independently, the
``cam_instances`` ``center_2d`` (mmdet3d projects the devkit Box centre) matches our projection of the
LiDAR box centres to a few thousandths of a pixel.
"""
import json
import math

import numpy as np
import pytest
import torch
from nuscenes.utils.geometry_utils import points_in_box

from models.boxes import from_openpcdet, points_in_boxes, to_nuscenes_box

SWEEP = "n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin"
INFO = "demo_n015-2018-07-24-11-22-45+0800_info.json"
WIDTH, HEIGHT = 1600, 900


@pytest.fixture(scope="module")
def sweep(nuscenes_samples_dir):
    points = np.fromfile(nuscenes_samples_dir / SWEEP, dtype=np.float32).reshape(-1, 5)
    assert points.shape == (34688, 5)
    return points


@pytest.fixture(scope="module")
def info(nuscenes_samples_dir):
    return json.loads((nuscenes_samples_dir / INFO).read_text())["data_list"][0]


@pytest.fixture(scope="module")
def lidar_boxes(info):
    """The 69 instances in our convention, plus their num_lidar_pts and labels."""
    instances = info["instances"]
    assert len(instances) == 69
    boxes = from_openpcdet(np.array([i["bbox_3d"] for i in instances], dtype=np.float64))
    counts = np.array([i["num_lidar_pts"] for i in instances])
    labels = np.array([i["bbox_label_3d"] for i in instances])
    return boxes, counts, labels


def test_points_in_boxes_reproduce_num_lidar_pts(sweep, lidar_boxes):
    boxes, want, _ = lidar_boxes
    got = points_in_boxes(torch.from_numpy(sweep), torch.from_numpy(boxes)).sum(dim=1).numpy()
    corr = np.corrcoef(got, want)[0, 1]
    assert corr > 0.99, corr
    assert (got == want).mean() > 0.8  # 61 of 69 exact; the rest differ by a few points
    # The other readings of z and yaw fit clearly worse: this is how the convention was settled.
    bottom = boxes.copy()
    bottom[:, 2] += bottom[:, 5] / 2  # if z were the bottom face, the centre would be h/2 higher
    got_bottom = points_in_boxes(sweep, bottom).sum(axis=1)
    assert (got_bottom == want).mean() < 0.5
    old_yaw = boxes.copy()
    old_yaw[:, 6] = -old_yaw[:, 6] - math.pi / 2
    assert np.corrcoef(points_in_boxes(sweep, old_yaw).sum(axis=1), want)[0, 1] < corr - 0.05


def test_points_in_boxes_agree_with_devkit_on_real_boxes(sweep, lidar_boxes):
    boxes, _, _ = lidar_boxes
    ours = points_in_boxes(sweep, boxes)
    xyz = sweep[:, :3].T.astype(np.float64)
    # The devkit tests one Box at a time; 69 boxes is the oracle's loop, not ours.
    devkit = np.stack([points_in_box(to_nuscenes_box(b), xyz) for b in boxes])
    assert np.array_equal(ours, devkit)


def _project(points, cam):
    from models.inputs import project_to_image  # the project's own projection, under test

    return project_to_image(points, np.array(cam["lidar2cam"]), np.array(cam["cam2img"]))


def test_projection_into_cam_front_matches_its_field_of_view(sweep, info):
    cam = info["images"]["CAM_FRONT"]
    k = np.array(cam["cam2img"])
    uv, depth = _project(sweep, cam)
    with np.errstate(invalid="ignore"):
        inside = (depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < WIDTH) & (uv[:, 1] >= 0) & (uv[:, 1] < HEIGHT)
    assert inside.sum() > 2000  # 3,067 of 34,688

    # Horizontal FOV from the intrinsics: 2 atan(800 / 1266) = 64.6 deg, with the principal point
    # at u = 816 the edges are -32.8 and +31.8 deg. Points that land inside span exactly that.
    cam_xyz = sweep[:, :3].astype(np.float64) @ np.array(cam["lidar2cam"])[:3, :3].T + np.array(cam["lidar2cam"])[:3, 3]
    azimuth = np.degrees(np.arctan2(cam_xyz[:, 0], cam_xyz[:, 2]))
    left, right = -np.degrees(np.arctan(k[0, 2] / k[0, 0])), np.degrees(np.arctan((WIDTH - k[0, 2]) / k[0, 0]))
    assert 63 < right - left < 66
    assert azimuth[inside].min() == pytest.approx(left, abs=0.2)
    assert azimuth[inside].max() == pytest.approx(right, abs=0.2)

    # Of the points more than 1 m ahead, those inside are the ones within the horizontal FOV,
    # except near-ground points below the image's lower edge (the vertical FOV is only 39 deg).
    ahead = depth > 1
    in_wedge = ahead & (azimuth > left) & (azimuth < right)
    fraction_inside = inside[ahead].mean()
    assert 0.2 < fraction_inside <= in_wedge.sum() / ahead.sum()  # 0.29 vs 0.36
    missed = in_wedge & ~inside
    assert (uv[missed, 1] >= HEIGHT).all() and depth[missed].max() < 6  # all ground within ~4.5 m
    assert inside[in_wedge & (depth > 6)].all()


def test_cam_instances_centres_match_projected_lidar_boxes(info, lidar_boxes):
    """Pair each CAM_FRONT cam_instance with its LiDAR instance (same label and exact size), then
    compare the info's own ``center_2d`` / ``depth`` with our projection of the LiDAR box centre."""
    boxes, _, labels = lidar_boxes
    cam_instances = info["cam_instances"]["CAM_FRONT"]
    assert len(cam_instances) > 40  # 47
    pcdet = np.array([i["bbox_3d"] for i in info["instances"]])
    pairs = []
    for ci in cam_instances:
        cam_box = np.array(ci["bbox_3d"])  # camera frame: x, y, z, l, h, w, yaw
        same_size = np.all(np.isclose(pcdet[:, [3, 5, 4]], cam_box[3:6]), axis=1)
        same = np.flatnonzero((labels == ci["bbox_label_3d"]) & same_size)
        assert len(same) == 1, ci
        pairs.append((same[0], ci["center_2d"], ci["depth"]))
    idx = np.array([p[0] for p in pairs])
    want_uv = np.array([p[1] for p in pairs])
    want_depth = np.array([p[2] for p in pairs])
    uv, depth = _project(boxes[idx, :3], info["images"]["CAM_FRONT"])
    assert np.abs(uv - want_uv).max() < 2.0  # pixels (measured: < 0.01)
    assert np.abs(depth - want_depth).max() < 0.05  # metres
    # Reading z as the bottom would move the projected centres by h/2 * f / depth: many pixels.
    raised = boxes[idx, :3] + np.c_[np.zeros((len(idx), 2)), boxes[idx, 5] / 2]
    uv_raised, _ = _project(raised, info["images"]["CAM_FRONT"])
    assert np.median(np.abs(uv_raised[:, 1] - want_uv[:, 1])) > 5
