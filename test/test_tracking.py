"""Standing commands that track (issue 16): models.tracking on synthetic head maps, the temporal metrics on
hand-made records, and the grounder core's tracking state (reset, odometry, parameters)."""
import math

import numpy as np
import pytest
import torch

from models.heads import CenterGridCoder
from models.tracking import (FRESH, REACQUIRED, TRACKED, TrackParams, Tracker, pose_matrix, quaternion_matrix,
                             relative_motion)

CODER = CenterGridCoder([-20.0, 0.0, -5.0, 20.0, 40.0, 3.0], [1.0, 1.0])  # 40 x 40 cells of 1 m
H = W = 40
S = 1_000_000_000  # ns per second
I4 = np.eye(4)  # a pose: the car stands still (ego motion known)


def maps_with_peaks(peaks, background=-5.0):
    """Head maps with logit peaks {(x, y): logit}; every box 2 x 4 x 1.5 m at the cell centre, yaw 0."""
    heatmap = torch.full((1, 1, H, W), background)
    for (x, y), logit in peaks.items():
        heatmap[0, 0, int(y - CODER.origin[1]), int(x - CODER.origin[0])] = logit
    return {"heatmap": heatmap, "offset": torch.full((1, 2, H, W), 0.5), "z": torch.zeros(1, 1, H, W),
            "size": torch.log(torch.tensor([2.0, 4.0, 1.5])).view(1, 3, 1, 1).expand(1, 3, H, W).clone(),
            "rot": torch.cat([torch.zeros(1, 1, H, W), torch.ones(1, 1, H, W)], dim=1)}


def xy(step):
    return tuple(np.round(step.box[:2], 6))


# ----------------------------------------------------------------------------- poses


def test_quaternion_matrix_matches_pyquaternion():
    from pyquaternion import Quaternion

    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.normal(size=4)
        np.testing.assert_allclose(quaternion_matrix(*q), Quaternion(q / np.linalg.norm(q)).rotation_matrix, atol=1e-12)
    with pytest.raises(ValueError, match="no rotation"):
        quaternion_matrix(0, 0, 0, 0)
    pose = pose_matrix([1, 2, 3], [math.cos(0.3), 0, 0, math.sin(0.3)])
    np.testing.assert_allclose(relative_motion(pose, pose), np.eye(4), atol=1e-12)


def test_track_params_are_validated():
    for bad in ({"radius_m": 0}, {"weight": -1}, {"reacquire_score": 1.5}, {"radius_m": float("nan")},
                {"velocity_smoothing": 0}, {"weight": True}, {"peaks_only": 1}):
        with pytest.raises(ValueError, match="track parameter"):
            TrackParams(**bad)


# ----------------------------------------------------------------------------- the tracker


def test_the_first_cloud_is_the_fresh_argmax_and_the_prior_keeps_the_object():
    tracker = Tracker(CODER, TrackParams(radius_m=2.0, weight=4.0, reacquire_score=0.01))
    first = tracker.step(maps_with_peaks({(5.5, 20.5): 6.0, (-8.5, 20.5): 5.0}), 0)
    assert first.mode == FRESH and xy(first) == (5.5, 20.5)
    assert first.score == pytest.approx(float(CODER.decode_grounding(maps_with_peaks(
        {(5.5, 20.5): 6.0, (-8.5, 20.5): 5.0}))["scores"][0]))
    # the other object becomes the stronger one: a fresh argmax would jump, the track stays
    later = maps_with_peaks({(5.5, 20.5): 5.0, (-8.5, 20.5): 6.5})
    assert xy(Tracker(CODER).step(later, 0)) == (-8.5, 20.5)
    step = tracker.step(later, S // 2)
    assert step.mode == TRACKED and xy(step) == (5.5, 20.5)
    probabilities = torch.softmax(later["heatmap"].flatten(1), dim=1)
    assert step.score == pytest.approx(float(probabilities[0, step.index]))  # the model's own probability


def test_reacquire_when_the_tracked_object_fades():
    tracker = Tracker(CODER, TrackParams(radius_m=2.0, weight=4.0, reacquire_score=0.05))
    tracker.step(maps_with_peaks({(5.5, 20.5): 6.0}), 0, I4)
    # the prior still prefers the faded object (-1 + 4 > 2.5), but its own probability is below reacquire_score
    faded = maps_with_peaks({(5.5, 20.5): -1.0, (-8.5, 30.5): 2.5})
    step = tracker.step(faded, S // 2, I4)
    assert step.mode == REACQUIRED and xy(step) == (-8.5, 30.5) and step.tracked_score < 0.05
    # a far object so much stronger that it outweighs the prior: a re-acquire too (the track starts there)
    tracker.reset()
    tracker.step(maps_with_peaks({(5.5, 20.5): 6.0}), 0, I4)
    step = tracker.step(maps_with_peaks({(5.5, 20.5): 2.0, (-8.5, 30.5): 9.0}), S // 2, I4)
    assert step.mode == REACQUIRED and xy(step) == (-8.5, 30.5)
    assert xy(tracker.step(maps_with_peaks({(5.5, 20.5): 6.5, (-8.5, 30.5): 6.0}), S, I4)) == (-8.5, 30.5)  # new track


def test_reset_and_a_long_gap_drop_the_prior():
    tracker = Tracker(CODER)
    tracker.step(maps_with_peaks({(5.5, 20.5): 6.0}), 0)
    other = maps_with_peaks({(5.5, 20.5): 5.0, (-8.5, 20.5): 6.0})
    tracker.reset()
    assert not tracker.active and tracker.step(other, S // 2).mode == FRESH
    tracker.step(maps_with_peaks({(5.5, 20.5): 6.0}), 0)
    assert tracker.step(other, 10 * S).mode == FRESH  # more than max_dt_s later
    assert tracker.bonus((H, W), 10 * S + S // 2) is not None and tracker.bonus((H, W), 9 * S) is None  # from the past


def test_ego_motion_moves_the_prior_into_the_new_frame():
    # LiDAR frame = world frame at pose 0; the car drives 6 m forward (+y) between the clouds
    params = TrackParams(radius_m=1.0, weight=4.0, reacquire_score=0.0)
    pose0, pose1 = np.eye(4), pose_matrix([0.0, 6.0, 0.0], [1, 0, 0, 0])
    tracker = Tracker(CODER, params)
    tracker.step(maps_with_peaks({(0.5, 20.5): 6.0}), 0, pose0)
    predicted, sigma, gate, ego = tracker.predicted_center(S // 2, pose1)
    np.testing.assert_allclose(predicted, [0.5, 14.5]) and ego
    bonus = tracker.bonus((H, W), S // 2, pose1)
    row, col = np.unravel_index(int(bonus.argmax()), (H, W))
    assert (col + CODER.origin[0] + 0.5, row + 0.5) == (0.5, 14.5) and bonus.max() == pytest.approx(4.0, abs=0.2)
    # the object stands still: in the new frame it is 6 m closer; a parked twin at the old position loses
    step = tracker.step(maps_with_peaks({(0.5, 14.5): 5.0, (0.5, 20.5): 5.5}), S // 2, pose1)
    assert step.mode == TRACKED and step.ego_motion and xy(step) == (0.5, 14.5)
    # without poses (sensor frame) the prior is wider and stays where the box was
    plain = Tracker(CODER, params)
    plain.step(maps_with_peaks({(0.5, 20.5): 6.0}), 0)
    (cx, cy), wide, _, ego = plain.predicted_center(S // 2, None)
    assert (cx, cy) == (0.5, 20.5) and not ego and wide == pytest.approx(params.sensor_frame_radius_scale * sigma)


def test_velocity_carries_the_prior_along_and_a_jump_is_penalised():
    params = TrackParams(radius_m=1.0, weight=4.0, reacquire_score=0.0)
    tracker = Tracker(CODER, params)
    for k in range(3):  # an object moving 4 m per 0.5 s along +x
        step = tracker.step(maps_with_peaks({(-10.5 + 4 * k, 20.5): 6.0}), k * S // 2, np.eye(4))
    (cx, cy), sigma, gate, _ = tracker.predicted_center(3 * S // 2, np.eye(4))
    assert cx == pytest.approx(1.5, abs=1e-6) and cy == pytest.approx(20.5)
    assert sigma == pytest.approx(params.radius_m + params.speed_sigma * 0.5)
    bonus = tracker.bonus((H, W), 3 * S // 2, np.eye(4))
    assert float(bonus.min()) == pytest.approx(-params.jump_penalty * params.weight)  # beyond the gate
    step = tracker.step(maps_with_peaks({(1.5, 20.5): 5.0, (-10.5, 20.5): 5.5}), 3 * S // 2, np.eye(4))
    assert xy(step) == (1.5, 20.5)


def test_the_prior_picks_among_the_heatmap_peaks():
    """peaks_only: near the predicted centre only a cell the model sees as an object can win; the additive prior
    alone would lift a background cell next to the prediction above a weaker peak a few metres away."""
    maps0 = maps_with_peaks({(0.5, 20.5): 6.0})
    later = maps_with_peaks({(0.5, 24.5): 1.0})  # the object moved 4 m; where it was, the heatmap slopes to it
    xs = torch.arange(W) + CODER.origin[0] + 0.5
    ys = torch.arange(H) + CODER.origin[1] + 0.5
    slope = -1.0 - 0.05 * torch.hypot(xs[None, :] - 0.5, ys[:, None] - 24.5)
    later["heatmap"][0, 0] = torch.maximum(later["heatmap"][0, 0], slope)
    picks = {}
    for peaks_only in (True, False):
        tracker = Tracker(CODER, TrackParams(radius_m=1.0, weight=6.0, reacquire_score=0.0, peaks_only=peaks_only))
        tracker.step(maps0, 0, I4)
        picks[peaks_only] = xy(tracker.step(later, S // 10, I4))
    assert picks[True] == (0.5, 24.5) and picks[False] != (0.5, 24.5)


# ----------------------------------------------------------------------------- temporal metrics


def _box(x, y, w=2.0, l=4.0):
    return {"center": [x, y, 0.0], "size": [w, l, 1.5], "yaw": 0.0}


def _gt():
    objects = {s: [{"instance_token": "van", "category": "car", **_box(0, 10 + k)},
                   {"instance_token": "other", "category": "car", **_box(8, 10 + k)}] for k, s in enumerate("abc")}
    return {"format": "lidar_grounding_temporal/1", "frames": 2, "keyframe_objects": objects,
            "commands": [{"command_token": "c1", "command": "the van", "category": "car", "tags": [],
                          "instance_token": "van", "frames": [{"offset": k, "sample_token": s, **_box(0, 10 + k)}
                                                              for k, s in enumerate("abc")]},
                         {"command_token": "c2", "command": "the van again", "category": "car", "tags": ["color"],
                          "instance_token": "van", "frames": [{"offset": 0, "sample_token": "a", **_box(0, 10)}]}]}


def test_switch_and_track_rates():
    from training.temporal_metrics import evaluate_temporal_predictions

    predictions = [{"command_token": "c1", "sample_token": "a", **_box(0, 10), "score": 0.9},
                   {"command_token": "c1", "sample_token": "b", **_box(8, 11), "score": 0.9},   # switched
                   {"command_token": "c1", "sample_token": "c", **_box(8, 12), "score": 0.9},   # stays on other
                   {"command_token": "c1", "sample_token": "hidden", **_box(0, 0), "score": 0.9},
                   {"command_token": "c2", "sample_token": "a", **_box(0, 10), "score": 0.5}]
    result = evaluate_temporal_predictions(predictions, _gt())
    assert result["num_commands"] == 2 and result["num_frames"] == 4 and result["num_commands_multi_frame"] == 1
    assert result["num_switch_pairs"] == 2 and result["num_switches"] == 1 and result["switch_rate"] == 0.5
    assert result["track_rate"] == 0.5 and result["track_rate_multi_frame"] == 0.0
    assert result["bev_ap"]["A"] == 50.0 and result["per_offset"]["0"] == {
        "count": 2, "bev_ap": {"A": 100.0, "B": 100.0}, "3d_ap": {"A": 100.0, "B": 100.0}}
    assert result["per_offset"]["1"]["bev_ap"]["A"] == 0.0 and result["later"]["count"] == 2
    assert result["unscored_predictions"] == 1 and result["missing_predictions"] == 0
    frames = result["per_command"][0]["frames"]
    assert [f["matched_instance"] for f in frames] == ["van", "other", "other"]
    # a missing frame is wrong, and unmatched (no pair)
    result = evaluate_temporal_predictions([p for p in predictions if p["sample_token"] != "b"], _gt())
    assert result["missing_predictions"] == 1 and result["num_switch_pairs"] == 0 and result["switch_rate"] == 0.0


def test_bad_ground_truth_is_refused():
    from training.temporal_metrics import evaluate_temporal_predictions

    gt = _gt()
    gt["commands"][0]["frames"][1]["offset"] = 5
    with pytest.raises(ValueError, match="offsets must be 0, 1"):
        evaluate_temporal_predictions([], gt)
    with pytest.raises(ValueError, match="per-frame GT JSON"):
        evaluate_temporal_predictions([], [])


# ----------------------------------------------------------------------------- the grounder core


@pytest.fixture(scope="module")
def tiny_model():
    from test_node_core import TINY_CONFIG
    from training.checkpoint import build_model

    torch.manual_seed(0)
    return build_model(TINY_CONFIG).eval()


def _core(model, **params):
    from test_node_core import make_core

    return make_core(model, **params)


def _cloud(points, stamp_ns):
    from test_node_core import cloud

    return cloud(points, stamp_ns=stamp_ns)


def _points(seed=0, n=3000):
    rng = np.random.default_rng(seed)
    return np.concatenate([rng.uniform(-30, 30, (n, 2)), rng.uniform(-2, 2, (n, 1)), rng.uniform(0, 255, (n, 1)),
                           rng.integers(0, 32, (n, 1))], axis=1).astype(np.float32)


def test_core_tracks_like_the_offline_tracker_and_a_command_resets(tiny_model):
    """The core's boxes along a sequence equal models.tracking on the model's own maps (the offline path), and
    every command message, even with the same text, starts a new track."""
    from models.inputs import GroundingSample, collate

    core = _core(tiny_model, track_weight=6.0, track_radius_m=3.0, reacquire_score=0.0)
    clouds = [_points(k) for k in range(3)]
    stamps = [S * (10 + k) // 2 for k in range(3)]
    core.set_command("the car")
    got = [core.ground(_cloud(p, t)) for p, t in zip(clouds, stamps)]
    offline = Tracker(tiny_model.coder, core.params.track_params())
    with torch.inference_mode():
        for p, t, result in zip(clouds, stamps, got):
            maps = tiny_model(collate([GroundingSample(command_token="t", command="the car", points=p)]))
            step = offline.step(maps, t)
            np.testing.assert_allclose(result.box, step.box, atol=1e-5)
            assert result.score == pytest.approx(step.score, abs=1e-6)
    assert all("track_ms" in g.timings_ms for g in got)
    assert core._tracker.active
    core.set_command("the car")  # same text: a new track
    assert not core._tracker.active
    fresh = core.ground(_cloud(clouds[2], stamps[2]))
    from test_node_core import direct_prediction

    np.testing.assert_allclose(fresh.box, direct_prediction(tiny_model, clouds[2], "the car")[0], atol=1e-5)


def test_core_tracking_off_is_the_fresh_prediction(tiny_model):
    from test_node_core import direct_prediction

    core = _core(tiny_model, track=False)
    core.set_command("the car")
    for k in range(2):
        result = core.ground(_cloud(_points(k), S * k))
        np.testing.assert_allclose(result.box, direct_prediction(tiny_model, _points(k), "the car")[0], atol=1e-5)
        assert "track_ms" not in result.timings_ms


def test_core_odometry_and_lidar_to_base(tiny_model, caplog):
    import logging

    from lidar_grounding_ros import messages

    T = messages.rosbags_types()
    lidar_to_base = pose_matrix([1.0, 0.0, 1.8], [math.cos(math.pi / 4), 0, 0, -math.sin(math.pi / 4)])
    core = _core(tiny_model, odom_sync_tolerance=0.05)
    assert core.lidar_pose(S) is None  # no lidar_to_base, no odometry
    for k in range(4):
        core.add_odometry(messages.odometry_msg(T, messages.make_header(T, k * S // 10, "map"), "base_link",
                                                [k * 1.0, 0.0, 0.0], [1, 0, 0, 0]))
    assert core.lidar_pose(S // 10) is None  # lidar_to_base unset
    core.set_lidar_to_base(lidar_to_base.ravel().tolist())
    np.testing.assert_allclose(core.lidar_pose(S // 10 + S // 100), pose_matrix([1, 0, 0], [1, 0, 0, 0]) @ lidar_to_base)
    assert core.lidar_pose(S) is None  # 0.7 s from the nearest pose
    bad = messages.odometry_msg(T, messages.make_header(T, 0, "map"), "base_link", [float("nan"), 0, 0], [1, 0, 0, 0])
    core.add_odometry(bad)
    assert core.drops.total["bad_odometry"] == 1
    # tracking without ego motion is said once
    plain = _core(tiny_model)
    plain.set_command("the car")
    with caplog.at_level(logging.WARNING, logger="lidar_grounding_ros"):
        for k in range(3):
            plain.ground(_cloud(_points(k), S * k))
    said = [r for r in caplog.records if "tracking without ego motion" in r.getMessage()]
    assert len(said) == 1 and "lidar_to_base is not set" in said[0].getMessage()


def test_core_tracking_parameters(tiny_model):
    from lidar_grounding_ros.core import GrounderParams, ParameterError

    assert GrounderParams().track is True
    for bad, match in (({"track_radius_m": 0.0}, "track_radius_m"), ({"track_weight": -1.0}, "track_weight"),
                       ({"reacquire_score": 2.0}, "reacquire_score"), ({"track": "yes"}, "track must be"),
                       ({"lidar_to_base": [1.0] * 15}, "lidar_to_base"), ({"odom_sync_tolerance": -1.0}, "odom")):
        with pytest.raises(ParameterError, match=match):
            GrounderParams(**bad)
    core = _core(tiny_model)
    core.set_command("the car")
    core.ground(_cloud(_points(0), 0))
    core.update_params(track_weight=1.5, track_radius_m=4.0)
    assert core._tracker.params.weight == 1.5 and core._tracker.params.radius_m == 4.0 and core._tracker.active
    with pytest.raises(ParameterError):
        core.update_params(track_radius_m=-1.0)
    assert core.params.track_radius_m == 4.0
    core.update_params(track=False)
    assert not core._tracker.active
    core.update_params(lidar_to_base=np.eye(4).ravel().tolist())
    np.testing.assert_array_equal(core._lidar_to_base, np.eye(4))
