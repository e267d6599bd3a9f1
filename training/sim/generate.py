"""One simulated scene end to end: sensors, files, nuScenes records and Talk2Car commands.

:func:`simulate_scene` is a pure function of (seed, split, index, scene name): it writes its own
sample files and returns its table rows, so scenes can run in any process in any order and the
dataroot is still byte-identical for a seed.
"""
from __future__ import annotations

import datetime as dt
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from nuscenes.utils.data_classes import Box
from pyquaternion import Quaternion

from models.boxes import from_nuscenes_box, points_in_boxes
from training.sim import nuscenes_writer as W
from training.sim.calibration import IMAGE_HEIGHT, IMAGE_WIDTH, camera_offset_s, sample_calibration
from training.sim.camera import render
from training.sim.commands import ObjectView, make_commands
from training.sim.lidar import simulate_sweep
from training.sim.raycast import Primitives
from training.sim.scene import LOCATIONS, Scene, generate_scene
from training.sim.wording import DEFAULT_WORDING

SAMPLES_PER_SCENE = (10, 15)       # keyframes per scene, [lo, hi)
COMMANDS_PER_SAMPLE = (3, 7)       # commands asked of each keyframe, [lo, hi)
PRIMITIVE_RANGE_M = 110.0          # clutter farther than this from the ego is not cast against
JPEG_QUALITY = 90
# Who can be referred to: well visible in CAM_FRONT, hit by the LiDAR, fully in front of the camera.
REFER_MIN_PX = 400.0
REFER_MIN_VISIBLE = 0.4
REFER_MIN_POINTS = 5
REFER_MIN_POINTS_SMALL = 3         # cones and barriers are small for 32 beams: 3 points at 20 m
SMALL_CATEGORIES = ("movable_object.trafficcone", "movable_object.barrier")
REFER_DEPTH_M = (3.0, 55.0)


@dataclass(frozen=True)
class SceneJob:
    seed: int
    split: str          # "train" or "val"
    index: int          # position among the split's scenes
    name: str           # a real nuScenes scene name of that split
    commands_per_sample: tuple = COMMANDS_PER_SAMPLE  # commands asked of each keyframe, [lo, hi)
    grammars: tuple = DEFAULT_WORDING  # the wordings' grammars (training.sim.wording), one drawn per command


@dataclass
class SceneResult:
    job: SceneJob
    tables: dict = field(default_factory=dict)     # table name -> rows
    commands: list = field(default_factory=list)   # Talk2Car entries (t2c_img filled in later)
    meta: dict = field(default_factory=dict)       # sidecar: colours, visibility, programs
    location: str = ""
    log_token: str = ""
    road_polygon: np.ndarray = None
    n_points: list = field(default_factory=list)


def _log_name(rng: np.random.Generator, location: str, index: int, split: str) -> tuple[str, int, str]:
    """A nuScenes-like log name, e.g. ``n015-2018-07-24-11-22-45+0800``, its start (us) and date."""
    vehicle, tz, _ = LOCATIONS[location]
    day = dt.date(2018, 7, 2) + dt.timedelta(days=int(rng.integers(0, 90)))
    seconds = int(rng.integers(8 * 3600, 18 * 3600)) + (index * 7 + (split == "val") * 3) % 60
    local = dt.datetime(day.year, day.month, day.day) + dt.timedelta(seconds=seconds)
    offset = dt.timedelta(hours=int(tz[1:3]), minutes=int(tz[3:5])) * (1 if tz[0] == "+" else -1)
    utc = (local - offset).replace(tzinfo=dt.timezone.utc)
    name = f"{vehicle}-{local:%Y-%m-%d-%H-%M-%S}{tz}"
    return name, int(utc.timestamp() * 1_000_000), f"{local:%Y-%m-%d}"


def _sun(rng: np.random.Generator) -> np.ndarray:
    elev, azim = rng.uniform(math.radians(30), math.radians(70)), rng.uniform(-math.pi, math.pi)
    return np.array([math.cos(elev) * math.cos(azim), math.cos(elev) * math.sin(azim), math.sin(elev)])


def _global_box(obj, centre, yaw) -> Box:
    return Box(centre.tolist(), list(obj.size), Quaternion(axis=[0.0, 0.0, 1.0], angle=yaw))


def _into(box: Box, translation, rotation: Quaternion) -> Box:
    """The devkit's global -> sensor chain step: subtract the pose, rotate by its inverse."""
    b = box.copy()
    b.translate(-np.asarray(translation))
    b.rotate(rotation.inverse)
    return b


def _box_2d(corners_cam: np.ndarray, K: np.ndarray) -> list[int]:
    """Talk2Car's ``2d_box``: the projected 3D box extent [x, y, w, h], clipped to the image."""
    uv = corners_cam.T @ K.T
    uv = uv[:, :2] / uv[:, 2:3]
    x0, y0 = np.clip(uv.min(0), 0, [IMAGE_WIDTH, IMAGE_HEIGHT])
    x1, y1 = np.clip(uv.max(0), 0, [IMAGE_WIDTH, IMAGE_HEIGHT])
    return [int(round(x0)), int(round(y0)), int(round(x1 - x0)), int(round(y1 - y0))]


def _count_points(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """num_lidar_pts: points in each (LiDAR-frame) box, testing each box only on the points near it."""
    radius = np.linalg.norm(boxes[:, 3:6], axis=1) / 2
    xyz = points[:, :3].astype(np.float64)
    counts = np.zeros(len(boxes), dtype=np.int64)
    for i, ((x, y), r) in enumerate(zip(boxes[:, :2], radius)):
        near = np.nonzero((np.abs(xyz[:, 0] - x) < r) & (np.abs(xyz[:, 1] - y) < r))[0]
        if len(near):
            counts[i] = int(points_in_boxes(xyz[near], boxes[i:i + 1]).sum())
    return counts


def _road_polygon(scene: Scene, s_lo: float, s_hi: float) -> np.ndarray:
    """The drivable area (curb to curb) of the scene's road as a global polygon."""
    s = np.linspace(s_lo, s_hi, 80)
    right = scene.road.signed(1, scene.road.bands(1)["curb"][0])
    left = scene.road.signed(-1, scene.road.bands(-1)["curb"][0])
    a = scene.road.point(s, np.full_like(s, right))
    b = scene.road.point(s[::-1], np.full_like(s, left))
    return np.concatenate([a, b])


def simulate_scene(job: SceneJob, dataroot: Path) -> SceneResult:
    """Simulate one scene, write its LiDAR sweeps and images, return its records."""
    rng = np.random.default_rng([job.seed, 0 if job.split == "train" else 1, job.index])
    tok = lambda *parts: W.token(job.seed, job.split, job.index, *parts)  # noqa: E731
    n_samples = int(rng.integers(*SAMPLES_PER_SCENE))
    scene = generate_scene(rng, n_samples)
    calib = sample_calibration(rng)
    sun = _sun(rng)
    logfile, t0_us, date = _log_name(rng, scene.location, job.index, job.split)
    t0_us += int(rng.integers(30, 600)) * 1_000_000

    res = SceneResult(job, location=scene.location)
    T = {name: [] for name in ("log", "scene", "sample", "sample_data", "ego_pose", "calibrated_sensor",
                               "instance", "sample_annotation")}
    log_token, scene_token = tok("log"), tok("scene")
    res.log_token = log_token
    T["log"].append({"token": log_token, "logfile": logfile, "vehicle": logfile[:4], "date_captured": date,
                     "location": scene.location})
    cs_lidar, cs_cam = tok("cs", "LIDAR_TOP"), tok("cs", "CAM_FRONT")
    T["calibrated_sensor"] += [
        {"token": cs_lidar, "sensor_token": W.sensor_token("LIDAR_TOP"),
         "translation": list(calib.lidar_translation), "rotation": list(calib.lidar_rotation), "camera_intrinsic": []},
        {"token": cs_cam, "sensor_token": W.sensor_token("CAM_FRONT"),
         "translation": list(calib.cam_translation), "rotation": list(calib.cam_rotation),
         "camera_intrinsic": [list(r) for r in calib.cam_intrinsic]},
    ]
    cam_rot, cam_trans = Quaternion(calib.cam_rotation), np.asarray(calib.cam_translation)
    K = calib.K
    ann_by_obj: dict[int, list[dict]] = {}
    meta_ann, meta_cmd = {}, {}
    taken_texts: set = set()

    for k, t_lidar in enumerate(scene.keyframe_times):
        t_cam = float(t_lidar - camera_offset_s(rng))
        ts_lidar = t0_us + int(round(t_lidar * 1e6))
        ts_cam = t0_us + int(round(t_cam * 1e6))
        sample_token = tok("sample", k)
        ego_xy = scene.ego_state(t_lidar)[:2]

        # --- sensors ---------------------------------------------------------------------------
        near = np.hypot(scene.clutter.centre[:, 0] - ego_xy[0], scene.clutter.centre[:, 1] - ego_xy[1]) \
            < PRIMITIVE_RANGE_M + scene.clutter.radius
        clutter = scene.clutter.select(near)
        prims_l = Primitives.concat([scene.object_primitives(t_lidar), clutter])
        prims_l.t_ref = float(t_lidar)
        sweep = simulate_sweep(scene, prims_l, calib, float(t_lidar), rng)
        prims_c = Primitives.concat([scene.object_primitives(t_cam), clutter])
        prims_c.t_ref = t_cam
        cam2global = scene.ego_matrix(t_cam) @ calib.cam2ego
        image = render(scene, prims_c, calib, cam2global, rng, sun)

        lidar_file = W.sample_data_filename(logfile, "LIDAR_TOP", ts_lidar)
        cam_file = W.sample_data_filename(logfile, "CAM_FRONT", ts_cam)
        (dataroot / lidar_file).parent.mkdir(parents=True, exist_ok=True)
        (dataroot / cam_file).parent.mkdir(parents=True, exist_ok=True)
        sweep.points.tofile(dataroot / lidar_file)
        # cv2 wants BGR; a contiguous copy, since encoding the reversed-channel view cost 3x the encode itself
        bgr = cv2.cvtColor(image.image, cv2.COLOR_RGB2BGR)
        ok, jpg = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        if not ok:
            raise RuntimeError(f"could not encode {cam_file}")
        (dataroot / cam_file).write_bytes(jpg.tobytes())
        res.n_points.append(len(sweep.points))

        # --- records -----------------------------------------------------------------------------
        poses = {}
        for channel, t, ts, cs, fname in (("LIDAR_TOP", float(t_lidar), ts_lidar, cs_lidar, lidar_file),
                                           ("CAM_FRONT", t_cam, ts_cam, cs_cam, cam_file)):
            lidar = channel == "LIDAR_TOP"
            trans, rot = scene.ego_pose(t)
            pose_token = tok("ego_pose", channel, k)
            T["ego_pose"].append({"token": pose_token, "timestamp": ts, "rotation": list(rot.elements),
                                  "translation": trans.tolist()})
            sd = tok("sd", channel, k)
            T["sample_data"].append({
                "token": sd, "sample_token": sample_token, "ego_pose_token": pose_token,
                "calibrated_sensor_token": cs, "timestamp": ts,
                "fileformat": "pcd" if lidar else "jpg", "is_key_frame": True,
                "height": 0 if lidar else IMAGE_HEIGHT, "width": 0 if lidar else IMAGE_WIDTH, "filename": fname,
                "prev": tok("sd", channel, k - 1) if k > 0 else "",
                "next": tok("sd", channel, k + 1) if k + 1 < n_samples else ""})
            poses[channel] = (trans, rot, sd)
        T["sample"].append({"token": sample_token, "timestamp": ts_lidar,
                            "prev": tok("sample", k - 1) if k > 0 else "",
                            "next": tok("sample", k + 1) if k + 1 < n_samples else "", "scene_token": scene_token})

        # Moving objects are annotated where the LiDAR saw them (as annotators fit boxes to the
        # points): at the firing time of the azimuth they are at, within the 50 ms sweep.
        world2lidar = np.linalg.inv(sweep.lidar2global)
        anns = []
        for obj, centre, yaw in scene.annotations(float(t_lidar)):
            if obj.moving:
                c = world2lidar[:3, :3] @ centre + world2lidar[:3, 3]
                centre, yaw, _ = obj.pose(scene.road, float(sweep.firing_time(math.atan2(c[1], c[0]))))
            anns.append((obj, centre, yaw))
        lidar_q = Quaternion(matrix=sweep.lidar2global[:3, :3], atol=1e-6)
        boxes_l = []
        for obj, centre, yaw in anns:
            b = _into(_global_box(obj, centre, yaw), sweep.lidar2global[:3, 3], lidar_q)
            boxes_l.append(from_nuscenes_box(b))
        counts = _count_points(sweep.points, np.array(boxes_l)) if anns else []
        cam_trans_e, cam_rot_e, cam_sd = poses["CAM_FRONT"]
        views, referable = [], []
        for (obj, centre, yaw), n_pts in zip(anns, counts):
            ann_token = tok("ann", obj.index, k)
            vis_px = image.visible_px.get(obj.index, 0.0)
            sil_px = image.silhouette_px.get(obj.index, 0.0)
            if sil_px > 0:
                vis = vis_px / sil_px
            else:
                rays = sweep.silhouettes.get(obj.index)
                vis = float((sweep.owner == obj.index).sum() / len(rays)) if rays is not None and len(rays) else 0.0
            row = {"token": ann_token, "sample_token": sample_token, "instance_token": tok("instance", obj.index),
                   "visibility_token": W.visibility_token(vis),
                   "attribute_tokens": [W.attribute_token(obj.attribute)] if obj.attribute else [],
                   "translation": centre.tolist(), "size": list(obj.size),
                   "rotation": list(Quaternion(axis=[0.0, 0.0, 1.0], angle=yaw).elements),
                   "prev": "", "next": "", "num_lidar_pts": int(n_pts), "num_radar_pts": 0}
            T["sample_annotation"].append(row)
            ann_by_obj.setdefault(obj.index, []).append(row)
            meta_ann[ann_token] = {"colour": obj.colour, "visible_px": round(vis_px, 1),
                                   "silhouette_px": round(sil_px, 1)}
            # The Talk2Car view: global -> ego (camera time) -> CAM_FRONT.
            cam_box = _into(_into(_global_box(obj, centre, yaw), cam_trans_e, cam_rot_e), cam_trans, cam_rot)
            corners = cam_box.corners()
            view = ObjectView(ann_token, obj.category, obj.colour, tuple(float(v) for v in cam_box.center),
                              tuple(obj.size), vis_px)
            views.append(view)
            if (vis_px >= REFER_MIN_PX and (sil_px and vis_px / sil_px >= REFER_MIN_VISIBLE)
                    and n_pts >= (REFER_MIN_POINTS_SMALL if obj.category in SMALL_CATEGORIES else REFER_MIN_POINTS)
                    and corners[2].min() > 0.5
                    and REFER_DEPTH_M[0] <= cam_box.center[2] and view.distance <= REFER_DEPTH_M[1]):
                referable.append((view, cam_box, corners))

        n_cmd = int(rng.integers(*job.commands_per_sample))
        by_token = {v.token: (cb, cr) for v, cb, cr in referable}
        # more commands than the default ask re-word each target as often as needed (the default keeps two)
        wordings = 2 if tuple(job.commands_per_sample) == COMMANDS_PER_SAMPLE else max(2, job.commands_per_sample[1])
        for c in make_commands([v for v, _, _ in referable], views, n_cmd, rng, taken_texts, wordings,
                               job.grammars):
            cam_box, corners = by_token[c.target.token]
            cmd_token = tok("command", k, c.target.token, c.text)
            res.commands.append(W.talk2car_entry(
                scene_token=scene_token, sample_token=cam_sd, translation=cam_box.center, size=cam_box.wlh,
                rotation=cam_box.orientation.elements, command=c.text, obj_name=c.target.category,
                box_token=c.target.token, command_token=cmd_token, **{"2d_box": _box_2d(corners, K)},
                t2c_img="", tags=c.tags))
            meta_cmd[cmd_token] = {"program": c.program.to_dict()}
            if job.grammars != DEFAULT_WORDING:  # the default wording keeps the sidecar as it was
                meta_cmd[cmd_token]["grammar"] = c.grammar

    # --- instances and annotation chains --------------------------------------------------------
    for idx in sorted(ann_by_obj):
        rows = ann_by_obj[idx]
        for a, b in zip(rows[:-1], rows[1:]):
            a["next"], b["prev"] = b["token"], a["token"]
        obj = scene.objects[idx]
        T["instance"].append({"token": tok("instance", idx), "category_token": W.category_token(obj.category),
                              "nbr_annotations": len(rows), "first_annotation_token": rows[0]["token"],
                              "last_annotation_token": rows[-1]["token"]})
    T["scene"].append({"token": scene_token, "log_token": log_token, "nbr_samples": n_samples,
                       "first_sample_token": tok("sample", 0), "last_sample_token": tok("sample", n_samples - 1),
                       "name": job.name, "description": scene.description})
    res.tables = T
    res.meta = {"annotations": meta_ann, "commands": meta_cmd}
    s_ego = scene.ego_s0 + scene.ego_speed * np.array([0.0, scene.keyframe_times[-1]])
    res.road_polygon = _road_polygon(scene, s_ego[0] - 80.0, s_ego[1] + 120.0)
    return res
