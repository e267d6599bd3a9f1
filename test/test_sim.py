"""The embedded simulator: its dataroot must be real nuScenes + Talk2Car data to every reader.

Oracles: nuscenes-devkit (loads the tables, transforms boxes), the real Talk2Car val file (keys and
types), models.boxes.points_in_boxes (LiDAR support), the rendered pixels (colours), and the
independent referring-expression resolver (uniqueness). The dataroot is the session's
``sim_dataroot`` (conftest: ``python -m training.sim --out ... --train 40 --val 10``).
"""
from __future__ import annotations

import filecmp
import json
import math
import os
import re
import subprocess
import sys
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import pytest
from nuscenes import NuScenes
from nuscenes.utils import splits
from nuscenes.utils.data_classes import Box
from nuscenes.utils.geometry_utils import BoxVisibility
from pyquaternion import Quaternion

from models.boxes import from_nuscenes_box, points_in_boxes
from training.sim import materials as M
from training.sim import shapes
from training.sim.commands import (TAGS, ObjectView, Program, domain, find_program, identifies, resolve,
                                   tags_for)
from training.sim.nuscenes_writer import TABLES, VERSION

REPO = Path(__file__).resolve().parents[1]
HEX32 = re.compile(r"^[0-9a-f]{32}$")


@pytest.fixture(scope="module")
def nusc(sim_dataroot) -> NuScenes:
    return NuScenes(VERSION, str(sim_dataroot), verbose=False)


@pytest.fixture(scope="module")
def commands(sim_dataroot) -> dict:
    return {s: json.loads((sim_dataroot / "talk2car" / f"{s}_commands.json").read_text()) for s in ("train", "val")}


@pytest.fixture(scope="module")
def meta(sim_dataroot) -> dict:
    return json.loads((sim_dataroot / "sim" / "meta.json").read_text())


def _all(commands):
    return [c for s in ("train", "val") for c in commands[s]["commands"]]


# ------------------------------------------------------------------------------------------ tables

def test_devkit_loads_every_table_consistently(nusc, sim_dataroot, commands):
    assert all(len(getattr(nusc, t)) > 0 for t in TABLES)
    for table in TABLES:
        for rec in getattr(nusc, table):
            if table != "visibility":
                assert HEX32.match(rec["token"]), (table, rec["token"])
    for scene in nusc.scene:
        chain, tok = [], scene["first_sample_token"]
        while tok:
            chain.append(nusc.get("sample", tok))
            tok = chain[-1]["next"]
        assert len(chain) == scene["nbr_samples"] >= 10
        assert chain[-1]["token"] == scene["last_sample_token"]
        assert all(b["prev"] == a["token"] for a, b in zip(chain, chain[1:]))
        assert np.allclose(np.diff([s["timestamp"] for s in chain]) / 1e6, 0.5, atol=0.01)  # 2 Hz keyframes
        for s in chain:
            lidar, cam = (nusc.get("sample_data", s["data"][c]) for c in ("LIDAR_TOP", "CAM_FRONT"))
            assert lidar["is_key_frame"] and cam["is_key_frame"]
            assert lidar["timestamp"] == s["timestamp"]
            assert 0.01 < (lidar["timestamp"] - cam["timestamp"]) / 1e6 < 0.06  # camera fires mid-sweep
            assert (sim_dataroot / lidar["filename"]).is_file() and (sim_dataroot / cam["filename"]).is_file()
            assert re.match(r"samples/LIDAR_TOP/n0\d\d-\d{4}(-\d\d){5}[+-]\d{4}__LIDAR_TOP__\d{16}\.pcd\.bin$",
                            lidar["filename"])
            for sd in (lidar, cam):
                assert nusc.get("ego_pose", sd["ego_pose_token"])["timestamp"] == sd["timestamp"]
    for inst in nusc.instance:
        chain, tok = [], inst["first_annotation_token"]
        while tok:
            chain.append(nusc.get("sample_annotation", tok))
            tok = chain[-1]["next"]
        assert len(chain) == inst["nbr_annotations"] and chain[-1]["token"] == inst["last_annotation_token"]
    for ann in nusc.sample_annotation:
        assert ann["num_lidar_pts"] >= 0 and ann["visibility_token"] in {"1", "2", "3", "4"}
        assert np.isclose(ann["translation"][2], ann["size"][2] / 2)  # boxes stand on the flat ground
    for rec in nusc.map:
        assert (sim_dataroot / rec["filename"]).is_file()
    # Scenes are real nuScenes scene names of the split their commands belong to.
    for split, names in (("train", splits.train), ("val", splits.val)):
        for tok in commands[split]["scene_tokens"]:
            assert nusc.get("scene", tok)["name"] in names
    assert nusc.box_velocity(nusc.sample_annotation[0]["token"]).shape == (3,)


def test_map_mask_is_the_drivable_area(nusc):
    """The map masks are real semantic priors: the ego always drives on them."""
    rec = nusc.map[0]
    log_tokens = set(rec["log_tokens"])
    for sd in nusc.sample_data:
        scene = nusc.get("scene", nusc.get("sample", sd["sample_token"])["scene_token"])
        if scene["log_token"] in log_tokens and sd["channel"] == "LIDAR_TOP":
            x, y = nusc.get("ego_pose", sd["ego_pose_token"])["translation"][:2]
            assert rec["mask"].is_on_mask(x, y)[0]


# ------------------------------------------------------------------------------------------ Talk2Car

def _type_signature(entry: dict) -> dict:
    def sig(v):
        if isinstance(v, list):
            return ("list", len(v), tuple(sorted({type(x).__name__ for x in v})))
        return type(v).__name__
    return {k: sig(v) for k, v in entry.items()}


def test_talk2car_format_matches_the_real_file(commands, talk2car_val_json):
    real = json.loads(Path(talk2car_val_json).read_text())
    assert set(real) == set(commands["val"]) == {"commands", "scene_tokens"}
    real_sig = _type_signature(real["commands"][0])
    assert all(_type_signature(c) == real_sig for c in real["commands"][:200])  # the real file is uniform
    for c in _all(commands):
        sig = _type_signature(c)
        assert list(c)[-1] == "tags" and set(c) == set(real["commands"][0]) | {"tags"}
        assert {k: v for k, v in sig.items() if k != "tags"} == real_sig
        assert isinstance(c["tags"], list) and set(c["tags"]) <= set(TAGS) and "class" in c["tags"]
    for split in ("train", "val"):
        cmds = commands[split]["commands"]
        assert commands[split]["scene_tokens"] == list(dict.fromkeys(c["scene_token"] for c in cmds))
        assert [c["t2c_img"] for c in cmds] == [f"img_{split}_{i}.jpg" for i in range(len(cmds))]


def test_talk2car_tokens_point_where_the_real_ones_do(nusc, commands):
    """sample_token is the CAM_FRONT sample_data token, box_token the sample_annotation of that keyframe."""
    for c in _all(commands):
        sd = nusc.get("sample_data", c["sample_token"])
        assert sd["channel"] == "CAM_FRONT" and sd["is_key_frame"]
        ann = nusc.get("sample_annotation", c["box_token"])
        assert ann["sample_token"] == sd["sample_token"] and ann["category_name"] == c["obj_name"]
        assert nusc.get("sample", sd["sample_token"])["scene_token"] == c["scene_token"]
        q = Quaternion([float(v) for v in c["rotation"]])
        assert abs(q.norm - 1.0) < 1e-9
        assert np.allclose(c["size"], ann["size"])
        x, y, w, h = c["2d_box"]
        assert 0 <= x and 0 <= y and w > 0 and h > 0 and x + w <= 1600 and y + h <= 900


def test_camera_box_is_the_annotation_seen_from_cam_front(nusc, commands):
    """The Talk2Car box is global -> ego (camera time) -> camera, exactly (devkit's get_sample_data)."""
    for c in _all(commands):
        _, boxes, K = nusc.get_sample_data(c["sample_token"], selected_anntokens=[c["box_token"]])
        (box,) = boxes
        assert np.allclose(box.center, c["translation"], atol=1e-6)
        assert np.allclose(box.wlh, c["size"])
        q = Quaternion([float(v) for v in c["rotation"]])
        assert min(abs(q.elements @ box.orientation.elements), 1.0) > 1 - 1e-9
        # the 2d box is the projected 3D box, clipped (as in the real files)
        uv = K @ box.corners()
        uv = uv[:2] / uv[2]
        x0, y0 = np.clip(uv.min(1), 0, [1600, 900])
        x1, y1 = np.clip(uv.max(1), 0, [1600, 900])
        assert np.allclose(c["2d_box"], [x0, y0, x1 - x0, y1 - y0], atol=1.0)


def _to_lidar_via_camera(nusc, c) -> np.ndarray:
    """Talk2Car camera box -> ego (camera time) -> global -> ego (LiDAR time) -> LIDAR_TOP, with devkit Boxes."""
    cam_sd = nusc.get("sample_data", c["sample_token"])
    lidar_sd = nusc.get("sample_data", nusc.get("sample", cam_sd["sample_token"])["data"]["LIDAR_TOP"])
    box = Box(c["translation"], c["size"], Quaternion([float(v) for v in c["rotation"]]))
    for sd, inverse in ((cam_sd, False), (lidar_sd, True)):
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        pose = nusc.get("ego_pose", sd["ego_pose_token"])
        steps = [(cs["rotation"], cs["translation"]), (pose["rotation"], pose["translation"])]
        if not inverse:
            for rot, trans in steps:
                box.rotate(Quaternion(rot))
                box.translate(np.asarray(trans))
        else:
            for rot, trans in reversed(steps):
                box.translate(-np.asarray(trans))
                box.rotate(Quaternion(rot).inverse)
    return from_nuscenes_box(box)


def _annotation_in_lidar(nusc, c) -> tuple[np.ndarray, np.ndarray]:
    cam_sd = nusc.get("sample_data", c["sample_token"])
    lidar_token = nusc.get("sample", cam_sd["sample_token"])["data"]["LIDAR_TOP"]
    path, boxes, _ = nusc.get_sample_data(lidar_token, selected_anntokens=[c["box_token"]])
    points = np.fromfile(path, dtype=np.float32).reshape(-1, 5)
    return from_nuscenes_box(boxes[0]), points


def test_camera_chain_agrees_with_the_annotation_in_lidar(nusc, commands):
    for c in _all(commands):
        via_cam = _to_lidar_via_camera(nusc, c)
        direct, _ = _annotation_in_lidar(nusc, c)
        assert np.linalg.norm(via_cam[:3] - direct[:3]) <= 0.01
        assert abs(math.remainder(via_cam[6] - direct[6], 2 * math.pi)) <= 0.01
        assert np.allclose(via_cam[3:6], direct[3:6])


def test_referred_boxes_contain_lidar_points(nusc, commands):
    cmds = _all(commands)
    with_points = 0
    for c in cmds:
        box, points = _annotation_in_lidar(nusc, c)
        n = int(points_in_boxes(points[:, :3].astype(np.float64), box[None])[0].sum())
        with_points += n > 0
        assert n <= nusc.get("sample_annotation", c["box_token"])["num_lidar_pts"] + 50
    assert with_points >= 0.95 * len(cmds)


# ------------------------------------------------------------------------------------------ sensors

def test_sweep_statistics_like_the_real_sensor(nusc, sim_dataroot):
    lidar = [sd for sd in nusc.sample_data if sd["channel"] == "LIDAR_TOP"]
    for sd in lidar[::4]:
        p = np.fromfile(sim_dataroot / sd["filename"], dtype=np.float32).reshape(-1, 5)
        assert 28_000 <= len(p) <= 38_000 and np.isfinite(p).all()
        assert p[:, 4].min() == 0 and p[:, 4].max() == 31 and np.all(p[:, 4] == np.round(p[:, 4]))
        assert p[:, 3].min() >= 0 and p[:, 3].max() <= 255 and np.all(p[:, 3] == np.round(p[:, 3]))
        assert list(p[:32, 4]) == list(range(32))  # stored firing by firing, like the real files
        r = np.linalg.norm(p[:, :3], axis=1)
        ret = r > 1.0
        elevation = np.degrees(np.arcsin(p[ret, 2] / r[ret]))
        medians = [np.median(elevation[p[ret, 4] == k]) for k in range(8, 32)]
        assert np.all(np.diff(medians) > 0) and -25 < medians[0] < -15 and 5 < medians[-1] < 14
        assert 3.0 < np.median(r[ret]) < 25.0 and r.max() <= 101.0
        ground = ret & (p[:, 2] < -1.5) & (r < 30)
        assert 3 <= np.median(p[ground, 3]) <= 30  # asphalt is dark to the LiDAR


def _inside(kind: int, local: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Point-in-primitive in the primitive's frame: the oracle of the compiled ray casting."""
    from training.sim.raycast import BOX, CYLINDER

    if kind == BOX:
        return (np.abs(local) <= half).all(-1)
    if kind == CYLINDER:
        return (local[..., 0] ** 2 + local[..., 1] ** 2 <= half[0] ** 2) & (np.abs(local[..., 2]) <= half[2])
    return ((local / half) ** 2).sum(-1) <= 1.0


def test_ray_casting_agrees_with_marching_along_each_ray():
    """cast() and surface() against an independent oracle: step 2 mm along each ray and take the first sample
    inside any primitive (boxes, cylinders, ellipsoids turned about z, some moving, rays fired at different
    times), or the ground plane; the hit distance, the primitive, and a normal facing the ray."""
    from training.sim.raycast import BOX, CYLINDER, ELLIPSOID, Primitives, candidate_blocks, cast, surface

    rng = np.random.default_rng(3)
    n_prims, n_rays, step = 12, 400, 0.002
    kind = rng.choice([BOX, CYLINDER, ELLIPSOID], n_prims)
    half = rng.uniform(0.3, 2.0, (n_prims, 3))
    half[kind == CYLINDER, 1] = half[kind == CYLINDER, 0]
    centre = np.column_stack([rng.uniform(-12, 12, (n_prims, 2)), rng.uniform(0.5, 2.5, n_prims)])
    velocity = np.where(rng.random((n_prims, 1)) < 0.5, rng.uniform(-8, 8, (n_prims, 3)) * [1, 1, 0], 0.0)
    prims = Primitives(kind, centre, rng.uniform(-np.pi, np.pi, n_prims), half, velocity,
                       np.zeros((n_prims, 6), int), np.zeros((n_prims, 6, 3)), np.arange(n_prims), t_ref=0.0)
    origins = np.column_stack([rng.uniform(-3, 3, (n_rays, 2)), rng.uniform(5.0, 7.0, n_rays)])  # above every primitive
    aim = np.column_stack([rng.uniform(-12, 12, (n_rays, 2)), rng.uniform(-1.0, 3.0, n_rays)])
    dirs = (aim - origins) / np.linalg.norm(aim - origins, axis=1, keepdims=True)
    times = rng.uniform(-0.05, 0.05, n_rays)
    every = candidate_blocks(np.zeros(n_prims), np.full(n_prims, n_rays), np.zeros(n_prims), np.ones(n_prims), 0, 1)
    hits, silhouettes = cast(prims, origins, dirs, every, times=times, max_range=30.0, want_silhouettes=True)

    ts = np.arange(1, int(30.0 / step) + 1) * step                          # (S,)
    first = np.full((n_prims, n_rays), np.inf)
    for i in range(n_prims):  # the oracle may loop: it marches every ray at once
        c, s = np.cos(prims.yaw[i]), np.sin(prims.yaw[i])
        at = origins[:, None] + ts[None, :, None] * dirs[:, None] - centre[i] - (times[:, None] * velocity[i])[:, None]
        local = np.stack([at[..., 0] * c + at[..., 1] * s, -at[..., 0] * s + at[..., 1] * c, at[..., 2]], -1)
        inside = _inside(int(kind[i]), local, half[i])
        first[i] = np.where(inside.any(1), ts[inside.argmax(1)], np.inf)
        assert set(np.nonzero(inside.any(1))[0]) == set(silhouettes.get(i, [])), f"silhouette of primitive {i}"
    ground = np.where(dirs[:, 2] < 0, -origins[:, 2] / np.minimum(dirs[:, 2], -1e-12), np.inf)
    best = first.min(0)
    expected_t = np.minimum(best, ground)
    expected_t[expected_t > 30.0] = np.inf
    finite = np.isfinite(expected_t)
    assert finite.sum() > 200 and (np.isfinite(best) & (best < ground)).sum() > 100   # both kinds of hits occur
    assert np.array_equal(np.isfinite(hits.t), finite)
    assert np.allclose(hits.t[finite], expected_t[finite], atol=2 * step)
    on_prim = finite & (best < ground - 4 * step)
    assert np.array_equal(hits.prim[on_prim], first.argmin(0)[on_prim])
    rays, face, normal, local = surface(prims, hits, origins, dirs, times)
    assert set(rays) == set(np.nonzero(hits.prim >= 0)[0])
    assert np.allclose(np.linalg.norm(normal, axis=1), 1.0)
    assert ((normal * dirs[rays]).sum(1) < 1e-9).all()                        # it faces the ray
    for i in range(n_prims):  # the hit point lies on the primitive's surface
        mine = hits.prim[rays] == i
        assert _inside(int(kind[i]), local[mine] * (1 - 1e-6), half[i]).all()
        assert not _inside(int(kind[i]), local[mine] * (1 + 1e-3) + 1e-4, half[i]).all() or not mine.any()


def test_rendered_objects_lie_inside_their_projected_boxes():
    """Camera rays and the pinhole model agree: an object's pixels fall in its projected 3D box."""
    from training.sim.calibration import camera_offset_s, sample_calibration
    from training.sim.camera import render
    from training.sim.raycast import Primitives
    from training.sim.scene import generate_scene

    rng = np.random.default_rng(5)
    scene, calib = generate_scene(rng, 10), sample_calibration(rng)
    checked = 0
    for t in scene.keyframe_times[::3]:
        t_cam = float(t - camera_offset_s(rng))
        prims = Primitives.concat([scene.object_primitives(t_cam), scene.clutter])
        prims.t_ref = t_cam
        cam2global = scene.ego_matrix(t_cam) @ calib.cam2ego
        out = render(scene, prims, calib, cam2global, rng, np.array([0.0, 0.0, 1.0]))
        world2cam = np.linalg.inv(cam2global)
        for obj in scene.objects:
            rows, cols = np.nonzero(out.owner == obj.index)
            if len(rows) < 50:
                continue
            centre, yaw, _ = obj.pose(scene.road, t_cam)
            box = Box(centre.tolist(), list(obj.size), Quaternion(axis=[0, 0, 1], angle=yaw))
            corners = world2cam[:3, :3] @ box.corners() + world2cam[:3, 3:4]
            if corners[2].min() < 0.5:
                continue
            uv = calib.K @ corners
            uv = uv[:2] / uv[2]
            u = (cols + 0.5) / out.scale - 0.5          # render pixel centres in image pixels
            v = (rows + 0.5) / out.scale - 0.5
            inside = ((u >= uv[0].min() - 1) & (u <= uv[0].max() + 1) & (v >= uv[1].min() - 1)
                      & (v <= uv[1].max() + 1))
            assert inside.all(), (obj.category, 1 - inside.mean())
            checked += 1
    assert checked >= 10


def test_image_shows_the_referred_colour_in_its_2d_box(nusc, sim_dataroot, commands, meta):
    """Commands that name the target's colour: it is the commonest object colour in the 2d box."""
    names = list(M.COLOURS)
    palette = np.array([M.COLOURS[n] for n in names], dtype=np.float64)
    background = np.concatenate([M.BASE_RGB, M.FACADE_RGB, shapes.TROUSERS_RGB,
                                 [M.WINDOW_RGB, M.YELLOW_LINE_RGB, M.HAZE_RGB, (96, 140, 205), (150, 180, 216)]])
    # Background colours that look like an object colour (tyres ~ black, plates ~ white) cannot be told apart.
    gap = np.linalg.norm(background[:, None] - palette[None], axis=2).min(1)
    refs = np.concatenate([palette, background[(background.sum(1) > 0) & (gap > 30)]])
    checked = ok = 0
    for c in _all(commands):
        colour = meta["commands"][c["command_token"]]["program"]["colour"]
        seen = meta["annotations"][c["box_token"]]
        x, y, w, h = c["2d_box"]
        # the 2d box of a half-hidden object shows mostly its occluder: check the well visible ones
        if colour is None or w * h < 400 or seen["visible_px"] < 0.7 * seen["silhouette_px"]:
            continue
        assert re.search(rf"\b{colour}\b", c["command"])
        img = cv2.imread(str(sim_dataroot / nusc.get("sample_data", c["sample_token"])["filename"]))[:, :, ::-1]
        px = img[y:y + h:2, x:x + w:2].reshape(-1, 3).astype(np.float64)
        # shading-aware nearest reference colour: pixel ~ s * ref with s in [0.7, 1.05]
        s = np.clip(px @ refs.T / (refs * refs).sum(1), 0.7, 1.05)
        label = np.linalg.norm(px[:, None, :] - s[..., None] * refs[None], axis=2).argmin(1)
        counts = np.bincount(label[label < len(names)], minlength=len(names))
        checked += 1
        ok += names[int(counts.argmax())] == colour
    assert checked >= 2
    assert ok >= 0.85 * checked, f"{ok}/{checked} colour commands show their colour in the 2d box"


# ------------------------------------------------------------------------------------------ commands

def _views(nusc, meta, cam_token) -> list[ObjectView]:
    """What the resolver knows, rebuilt from the devkit (camera-frame boxes) and the sidecar (colours)."""
    _, boxes, _ = nusc.get_sample_data(cam_token, box_vis_level=BoxVisibility.NONE)
    out = []
    for b in boxes:
        ann = nusc.get("sample_annotation", b.token)
        m = meta["annotations"][b.token]
        out.append(ObjectView(b.token, ann["category_name"], m["colour"], tuple(b.center), tuple(ann["size"]),
                              m["visible_px"]))
    return out


def test_commands_are_unique_and_resolve_to_their_object(nusc, meta, commands):
    cmds = _all(commands)
    assert len({c["command_token"] for c in cmds}) == len(cmds)
    assert len({(c["command"], c["sample_token"]) for c in cmds}) == len(cmds)
    per_keyframe = Counter(c["sample_token"] for c in cmds)
    assert 3.0 <= np.mean(list(per_keyframe.values())) <= 6.0
    for c in cmds:
        program = Program.from_dict(meta["commands"][c["command_token"]]["program"])
        views = _views(nusc, meta, c["sample_token"])
        definite, possible = resolve(program, views)
        assert definite == possible == [c["box_token"]], c["command"]
        target = next(v for v in views if v.token == c["box_token"])
        assert c["tags"] == tags_for(program, target)
        if program.colour:
            assert program.colour in c["command"]
        # irreducible: every attribute is needed
        for key in ("colour", "side", "far", "ordinal", "size", "relation"):
            if getattr(program, key):
                reduced = {**program.to_dict(), key: False if key == "far" else None}
                assert not identifies(Program.from_dict(reduced), target, views), (c["command"], key)


def test_tag_shares_cover_the_vocabulary(commands):
    cmds = _all(commands)
    share = {t: np.mean([t in c["tags"] for c in cmds]) for t in TAGS}
    assert share["class"] == 1.0
    # ~1/3 need colour in a default-size run (real Talk2Car: 30 %); a 50-command run varies more
    assert 0.08 <= share["color"] <= 0.65
    assert sum(share[t] > 0 for t in TAGS) >= 5


def _obj(token, category="vehicle.car", colour="red", x=0.0, z=10.0, size=(1.9, 4.6, 1.7), px=2000.0):
    return ObjectView(token, category, colour, (x, 0.8, z), size, px)


def test_resolver_counts_boundary_objects_as_distractors():
    target = _obj("a", x=-4.0, z=12.0)
    near_boundary = _obj("b", x=-1.5, z=20.0)          # maybe on the left
    right = _obj("c", x=4.0, z=15.0)
    objs = [target, near_boundary, right]
    assert resolve(Program("car", side="left"), objs) == (["a"], ["a", "b"])
    assert not identifies(Program("car", side="left"), target, objs)
    assert identifies(Program("car", side="left"), target, [target, right])
    # hidden objects are not in the domain
    assert [o.token for o in domain([target, _obj("d", px=10.0)])] == ["a"]


def test_resolver_ordinal_size_and_relation():
    cars = [_obj("a", x=4, z=10), _obj("b", x=4, z=11.0), _obj("c", x=4, z=20)]
    assert resolve(Program("car", side="right", ordinal=3), cars)[0] == ["c"]
    assert resolve(Program("car", side="right", ordinal=1), cars)[0] == []   # a and b are too close to rank
    big = [_obj("t", "vehicle.truck", size=(2.5, 8.0, 3.0)), _obj("u", "vehicle.truck", z=30, size=(2.4, 5.0, 2.5))]
    assert resolve(Program("truck", size="big"), big)[0] == ["t"]
    assert resolve(Program("vehicle"), [big[0], cars[0]])[1] == ["t", "a"]
    bus = _obj("bus", "vehicle.bus.rigid", x=4, z=30, size=(2.9, 11, 3.4))
    scene = cars + [bus]
    prog = Program("car", relation=("in_front_of", Program("bus")))
    assert resolve(prog, scene)[0] == ["c"]
    assert resolve(Program("car", relation=("behind", Program("car"))), scene)[0] == []  # ambiguous anchor


def test_find_program_is_irreducible_and_needs_colour_only_when_colour_disambiguates():
    rng = np.random.default_rng(0)
    red, white = _obj("r", colour="red", x=4, z=12), _obj("w", colour="white", x=4, z=12.5)
    seen = set()
    for _ in range(30):
        p = find_program(red, [red, white], rng)
        assert p is not None and identifies(p, red, [red, white])
        # same side, same size, too close to rank: only the colour, or a relation to the white car, tells them apart
        assert p.colour == "red" or (p.relation is not None and p.relation[1].colour == "white")
        seen.add(p.colour)
    assert "red" in seen
    lone, person = _obj("l", x=-4), _obj("p", "human.pedestrian.adult", x=5, size=(0.7, 0.7, 1.8))
    for _ in range(10):
        assert find_program(lone, [lone, person], rng).cost == 0  # "the car" (or "the vehicle") suffices


# ------------------------------------------------------------------------------------------ CLI

def test_same_seed_same_bytes_whatever_the_workers(sim_dataroot, tmp_path):
    out = tmp_path / "again"
    subprocess.run([sys.executable, "-m", "training.sim", "--out", str(out), "--train", "40", "--val", "10",
                    "--workers", "1", "-q"], check=True, cwd=REPO, timeout=600)
    files = sorted(str(p.relative_to(sim_dataroot)) for p in sim_dataroot.rglob("*") if p.is_file())
    assert files == sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file())
    _, mismatch, errors = filecmp.cmpfiles(sim_dataroot, out, files, shallow=False)
    assert not mismatch and not errors


def test_other_seed_other_data(tmp_path):
    from training.sim.generate import SceneJob, simulate_scene
    a = simulate_scene(SceneJob(0, "train", 0, "scene-0001"), tmp_path / "a")
    b = simulate_scene(SceneJob(1, "train", 0, "scene-0001"), tmp_path / "b")
    assert a.tables["sample"][0]["token"] != b.tables["sample"][0]["token"]
    assert {c["command"] for c in a.commands} != {c["command"] for c in b.commands}


def test_cli_help_and_bad_arguments():
    env = dict(os.environ)
    help_text = subprocess.run([sys.executable, "-m", "training.sim", "--help"], capture_output=True, text=True,
                               cwd=REPO, env=env, check=True).stdout
    for flag in ("--out", "--seed", "--train", "--val", "--workers"):
        assert flag in help_text
    bad = subprocess.run([sys.executable, "-m", "training.sim", "--out", "/tmp/x", "--train", "0"],
                         capture_output=True, text=True, cwd=REPO, env=env)
    assert bad.returncode != 0 and "--train" in bad.stderr


def test_more_commands_per_keyframe_on_fewer_scenes(sim_dataroot, tmp_path):
    """--commands-per-keyframe asks more commands of each keyframe (re-wording targets as needed): more
    grounding data from the same, expensive, scenes; every command text is still unique."""
    import collections
    import json
    import subprocess
    import sys

    def per_keyframe(root):
        commands = json.loads((root / "talk2car" / "train_commands.json").read_text())["commands"]
        counts = collections.Counter(c["sample_token"] for c in commands)
        return commands, sum(counts.values()) / len(counts)

    out = tmp_path / "dense"
    subprocess.run([sys.executable, "-m", "training.sim", "--out", str(out), "--train", "40", "--val", "10",
                    "--commands-per-keyframe", "10", "16", "--quiet"], check=True, timeout=600)
    dense, dense_rate = per_keyframe(out)
    _, default_rate = per_keyframe(sim_dataroot)
    assert len(dense) == 40 and dense_rate > 1.5 * default_rate
    assert len({c["command"] for c in dense}) == len(dense)
    val = "talk2car/val_commands.json"  # val keeps the default density: the same commands as the default dataroot
    assert (out / val).read_bytes() == (sim_dataroot / val).read_bytes()
    bad = subprocess.run([sys.executable, "-m", "training.sim", "--out", str(tmp_path / "bad"), "--train", "4",
                          "--commands-per-keyframe", "5", "5"], capture_output=True, text=True)
    assert bad.returncode == 2 and "lo < hi" in bad.stderr


def test_train_wording_mixes_the_training_grammars_and_keeps_val_and_targets(tmp_path):
    """--train-wording train paraphrase: each train command worded by one of the two (recorded in the sidecar),
    val by the training grammar only; the held-out grammar is refused."""
    import json

    from training.sim.dataroot import generate_dataroot
    from training.sim.wording import PARAPHRASE, TRAIN

    out = tmp_path / "mixed"
    generate_dataroot(out, seed=2, n_train=40, n_val=10, workers=1, progress=False,
                      train_wording=("train", "paraphrase"))
    meta = json.loads((out / "sim" / "meta.json").read_text())["commands"]
    train = json.loads((out / "talk2car" / "train_commands.json").read_text())["commands"]
    val = json.loads((out / "talk2car" / "val_commands.json").read_text())["commands"]
    grammars = [meta[c["command_token"]]["grammar"] for c in train]
    assert set(grammars) == {"train", "paraphrase"}
    assert all("grammar" not in meta[c["command_token"]] for c in val)  # val: the default wording, as before
    own = {n for names in PARAPHRASE.nouns.values() for n in names} - {n for v in TRAIN.nouns.values() for n in v}
    uses_own = [any(f" {n}" in c["command"].lower() for n in own) for c in train]
    assert any(u for u, g in zip(uses_own, grammars) if g == "paraphrase")
    assert not any(u for u, g in zip(uses_own, grammars) if g == "train")
    with pytest.raises(ValueError, match="held-out grammar is for evaluation only"):
        generate_dataroot(tmp_path / "bad", n_train=4, n_val=1, workers=1, progress=False, train_wording=("heldout",))
