"""Talk2Car commands on a nuScenes dataroot, in the LiDAR frame (the one data path).

Talk2Car gives each referred box in the CAM_FRONT camera frame. As in the MSSG paper it is taken
camera -> ego (camera timestamp) -> global -> ego (LiDAR timestamp) -> LIDAR_TOP of the same sample,
as one rigid transform per keyframe (the devkit's ``transform_matrix`` of each pose and calibration) applied to
every box at once (:func:`boxes_to_frame`; the tests hold it to the devkit's ``Box`` chain), so the result can be
cross-checked against the ``box_token`` sample_annotation taken global -> LiDAR (:func:`lidar_box_both_ways`).

All calibration is resolved once in the constructor (per LiDAR keyframe, shared by the commands on
it), so ``__getitem__`` is one ``.pcd.bin`` read (plus past sweeps), a vectorised frustum test and,
optionally, one JPEG decode.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np
import torch
from nuscenes.nuscenes import NuScenes
from nuscenes.utils.geometry_utils import transform_matrix
from PIL import Image
from pyquaternion import Quaternion

from models.inputs import GroundingSample, front_camera_mask, paint_points
from training.data.talk2car import Talk2CarCommand, load_commands, split_by_super_class

log = logging.getLogger(__name__)

LIDAR_CHANNEL = "LIDAR_TOP"
CAMERA_CHANNEL = "CAM_FRONT"
LIDAR_COLUMNS = 5  # x, y, z, intensity, ring
# Past-sweep points this close to the sensor (|x| and |y| below it, as the devkit's remove_close)
# hit the ego car itself; CenterPoint drops them from the sweeps.
SWEEP_MIN_DISTANCE = 1.0

Augment = Callable[[GroundingSample, np.random.Generator], GroundingSample]


def find_version(dataroot: str | Path) -> str:
    """The single ``v1.0-*`` table folder of a nuScenes dataroot (v1.0-mini, v1.0-trainval, v1.0-sim...)."""
    root = Path(dataroot)
    if not root.is_dir():
        raise FileNotFoundError(f"nuScenes dataroot not found: {root}")
    found = sorted(p.name for p in root.iterdir() if p.is_dir() and p.name.startswith("v1.0-"))
    if len(found) != 1:
        raise ValueError(f"nuScenes dataroot {root}: expected exactly one v1.0-* table folder, found "
                         f"{found or 'none'}; pass the version explicitly")
    return found[0]


def load_nuscenes(dataroot: str | Path, version: Optional[str] = None) -> NuScenes:
    """Open a dataroot with nuscenes-devkit (version defaults to :func:`find_version`)."""
    version = version or find_version(dataroot)
    table_root = Path(dataroot) / version
    if not table_root.is_dir():
        raise FileNotFoundError(f"nuScenes tables not found: {table_root} (version {version!r} of dataroot {dataroot})")
    return NuScenes(version=version, dataroot=str(dataroot), verbose=False)


def _sensor_from_ego(nusc: NuScenes, sd: dict) -> np.ndarray:
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    return transform_matrix(cs["translation"], Quaternion(cs["rotation"]), inverse=True)


def _global_from_sensor(nusc: NuScenes, sd: dict) -> np.ndarray:
    """sensor -> ego (at the sample_data's own timestamp) -> global."""
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    pose = nusc.get("ego_pose", sd["ego_pose_token"])
    return (transform_matrix(pose["translation"], Quaternion(pose["rotation"]))
            @ transform_matrix(cs["translation"], Quaternion(cs["rotation"])))


def _sensor_from_global(nusc: NuScenes, sd: dict) -> np.ndarray:
    pose = nusc.get("ego_pose", sd["ego_pose_token"])
    return _sensor_from_ego(nusc, sd) @ transform_matrix(pose["translation"], Quaternion(pose["rotation"]),
                                                         inverse=True)


def command_sample_data(nusc: NuScenes, command: Talk2CarCommand) -> tuple[dict, dict]:
    """(CAM_FRONT sample_data, LIDAR_TOP sample_data of the same sample) of a command."""
    where = f"command {command.command_token}"
    try:
        cam_sd = nusc.get("sample_data", command.cam_token)
    except KeyError:
        raise KeyError(f"{where}: CAM_FRONT sample_data {command.cam_token} is not in "
                       f"{nusc.dataroot}/{nusc.version}") from None
    if cam_sd.get("channel") != CAMERA_CHANNEL:
        raise ValueError(f"{where}: sample_data {command.cam_token} is {cam_sd.get('channel')}, not {CAMERA_CHANNEL}")
    sample = nusc.get("sample", cam_sd["sample_token"])
    if LIDAR_CHANNEL not in sample["data"]:
        raise KeyError(f"{where}: sample {sample['token']} has no {LIDAR_CHANNEL} sample_data")
    return cam_sd, nusc.get("sample_data", sample["data"][LIDAR_CHANNEL])


def boxes_to_frame(transform: np.ndarray, centers, sizes, rotations) -> np.ndarray:
    """Boxes (centres (N, 3), wlh (N, 3), wxyz rotations (N, 4)) through a rigid 4x4 ``transform`` (or one per box,
    (N, 4, 4)): (N, 7) float64, the yaw as :func:`models.boxes.from_nuscenes_box`'s (the rotated x axis on the
    xy plane). One vectorised pass: with the devkit's ``Box`` chain per box, a 16,000-command index took 24.7 s
    (4.2 s now)."""
    centers = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
    sizes = np.asarray(sizes, dtype=np.float64).reshape(-1, 3)
    q = np.asarray(rotations, dtype=np.float64).reshape(-1, 4)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)  # as pyquaternion's rotation_matrix
    w, x, y, z = q.T
    heading = np.stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)], axis=1)
    transform = np.asarray(transform, dtype=np.float64)
    rotation, translation = transform[..., :3, :3], transform[..., :3, 3]
    centers = (rotation @ centers[:, :, None])[:, :, 0] + translation
    heading = (rotation @ heading[:, :, None])[:, :, 0]
    return np.concatenate([centers, sizes, np.arctan2(heading[:, 1], heading[:, 0])[:, None]], axis=1)


def lidar_from_camera(nusc: NuScenes, cam_sd: dict, lidar_sd: dict) -> np.ndarray:
    """The paper's chain as one 4x4: camera -> ego (camera timestamp) -> global -> ego (LiDAR timestamp) -> LiDAR."""
    return _sensor_from_global(nusc, lidar_sd) @ _global_from_sensor(nusc, cam_sd)


def command_box_in_lidar(nusc: NuScenes, command: Talk2CarCommand,
                         sample_data: Optional[tuple[dict, dict]] = None) -> np.ndarray:
    """The command's camera-frame box in LIDAR_TOP, by the paper's chain: (7,) float64."""
    cam_sd, lidar_sd = sample_data or command_sample_data(nusc, command)
    return boxes_to_frame(lidar_from_camera(nusc, cam_sd, lidar_sd), command.translation, command.size,
                          command.rotation)[0]


def annotation_boxes_in_lidar(nusc: NuScenes, box_tokens: Sequence[str], lidar_sd: dict) -> np.ndarray:
    """sample_annotations (global frame) in the LIDAR_TOP frame of ``lidar_sd``: (N, 7) float64."""
    records = [nusc.get("sample_annotation", token) for token in box_tokens]
    return boxes_to_frame(_sensor_from_global(nusc, lidar_sd), [r["translation"] for r in records],
                          [r["size"] for r in records], [r["rotation"] for r in records])


def annotation_box_in_lidar(nusc: NuScenes, box_token: str, lidar_sd: dict) -> np.ndarray:
    """One sample_annotation in the LIDAR_TOP frame of ``lidar_sd``: (7,) float64."""
    return annotation_boxes_in_lidar(nusc, [box_token], lidar_sd)[0]


def lidar_box_both_ways(nusc: NuScenes, command: Talk2CarCommand) -> tuple[np.ndarray, Optional[np.ndarray]]:
    """(camera-chain box, box_token annotation box) in LIDAR_TOP; the second is None when the
    dataroot lacks that annotation. Both are (7,) float64; they should agree to float precision."""
    sample_data = command_sample_data(nusc, command)
    from_camera = command_box_in_lidar(nusc, command, sample_data)
    if command.box_token is None:
        return from_camera, None
    try:
        nusc.get("sample_annotation", command.box_token)
    except KeyError:
        return from_camera, None
    return from_camera, annotation_box_in_lidar(nusc, command.box_token, sample_data[1])


def read_lidar_points(path: str | Path, token: str) -> np.ndarray:
    """A nuScenes ``.pcd.bin`` as float32 (N, 5): x, y, z, intensity, ring (the devkit drops the ring)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"LiDAR file not found: {path} (sample_data {token})")
    raw = np.fromfile(path, dtype=np.float32)
    if raw.size % LIDAR_COLUMNS:
        raise ValueError(f"LiDAR file {path} (sample_data {token}) holds {raw.size} floats, "
                         f"not a multiple of {LIDAR_COLUMNS} (x, y, z, intensity, ring)")
    return raw.reshape(-1, LIDAR_COLUMNS)


# Painting without load_image reads the JPEG at 1/4 scale (the decoder's DCT scaling: 3 ms against 9 for a
# 1600 x 900 frame, a data-loading third of the painted step's extra cost on 2 threads); the colours at the points
# differ from the full frame's by 0.011 on average (r, g, b in [0, 1]; 0.0055 at 1/2) on simulated frames.
PAINT_REDUCE = 4


def read_image(path: str | Path, token: str, reduce: int = 1) -> np.ndarray:
    """A camera image as uint8 (H, W, 3) RGB; ``reduce`` > 1 lets a JPEG decode at about 1/reduce of each side."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"camera image not found: {path} (sample_data {token})")
    with Image.open(path) as image:
        if reduce > 1:
            image.draft("RGB", (image.width // reduce, image.height // reduce))
        return np.asarray(image.convert("RGB"), dtype=np.uint8)


@dataclass(frozen=True)
class _Sweep:
    token: str
    path: Path
    key_from_sweep: np.ndarray  # (4, 4): sweep LiDAR frame -> keyframe LiDAR frame
    time_lag: float             # seconds before the keyframe


@dataclass(frozen=True)
class _Keyframe:
    """Everything a sample needs from the tables, resolved once per LiDAR keyframe."""

    sample_token: str
    lidar_token: str
    cam_token: str
    timestamp: int
    lidar_path: Path
    image_path: Path
    image_size: tuple[int, int]  # width, height
    cam_intrinsic: np.ndarray
    lidar2cam: np.ndarray
    sweeps: tuple[_Sweep, ...]
    all_boxes: Optional[np.ndarray] = None   # (M, 7) every annotated object (with_all_boxes)
    all_labels: Optional[np.ndarray] = None  # (M,) SUPER_CLASSES indices


class Talk2CarDataset(torch.utils.data.Dataset):
    """Talk2Car v1.1 commands on a nuScenes dataroot, as :class:`GroundingSample` in the LiDAR frame.

    ``commands`` is a command file path or a list of :class:`Talk2CarCommand`. Commands whose object
    maps to no detection super class are dropped (``dropped`` counts them). ``n_sweeps`` past sweeps
    are motion-compensated into the keyframe and a time-lag channel (s) is appended, as CenterPoint
    does (a scene's first frames simply have fewer). ``augment(sample, rng)`` runs in
    ``__getitem__``; with ``seed`` the rng depends only on (seed, epoch, index) — see
    :meth:`set_epoch` — otherwise it is freshly seeded from the OS on each call. ``rewording(epoch)``
    gives the commands worded for an epoch (``data.train_rewording``): each kept command takes the
    text of its token, nothing else changes.

    For the detector: ``with_all_boxes`` fills ``sample.all_boxes`` / ``all_labels`` with every
    sample_annotation of the keyframe that maps to a super class and has LiDAR points, in the LiDAR
    frame (with the front-camera filter, only those whose centre projects into CAM_FRONT: the others
    lost their points); ``unique_keyframes`` keeps one command (the first) per keyframe, so an epoch
    visits each annotated keyframe once instead of once per command.
    """

    def __init__(self, dataroot: str | Path, commands: str | Path | Sequence[Talk2CarCommand],
                 version: Optional[str] = None, nusc: Optional[NuScenes] = None,
                 front_camera_filter: bool = True, load_image: bool = False, n_sweeps: int = 0,
                 augment: Optional[Augment] = None, seed: Optional[int] = None, with_all_boxes: bool = False,
                 unique_keyframes: bool = False, paint_points: bool = False,
                 rewording: Optional[Callable[[int], Sequence[Talk2CarCommand]]] = None):
        if not isinstance(n_sweeps, int) or n_sweeps < 0:
            raise ValueError(f"n_sweeps must be a non-negative int, got {n_sweeps!r}")
        if augment is not None and not callable(augment):
            raise TypeError(f"augment must be a callable (sample, rng) -> sample, got {type(augment).__name__}")
        self.dataroot = Path(dataroot)
        self.nusc = nusc if nusc is not None else load_nuscenes(dataroot, version)
        self.version = self.nusc.version
        source = commands if isinstance(commands, (str, Path)) else "<list>"
        all_commands = load_commands(commands) if isinstance(commands, (str, Path)) else list(commands)
        self.commands, dropped = split_by_super_class(all_commands)
        if unique_keyframes:
            first: dict[str, Talk2CarCommand] = {}
            for c in self.commands:
                first.setdefault(self.nusc.get("sample_data", c.cam_token)["sample_token"], c)
            self.commands = list(first.values())
        self.dropped = len(dropped)
        self.dropped_commands = dropped
        log.info("%s: kept %d of %d commands; dropped %d whose object maps to no detection class (%s)",
                 source, len(self.commands), len(all_commands), self.dropped,
                 ", ".join(sorted({c.obj_name for c in dropped})) or "none")
        self.front_camera_filter = front_camera_filter
        self.load_image = load_image
        self.paint_points = bool(paint_points)
        self.n_sweeps = n_sweeps
        self.with_all_boxes = bool(with_all_boxes)
        self.augment = augment
        self.seed = seed
        self.epoch = 0
        self.rewording = rewording
        if rewording is not None:
            self._reword(0)

        keyframes: dict[str, tuple[_Keyframe, np.ndarray]] = {}
        self._keyframes: list[_Keyframe] = []
        transforms = []
        for command in self.commands:
            cam_sd, lidar_sd = command_sample_data(self.nusc, command)
            if lidar_sd["token"] not in keyframes:
                keyframes[lidar_sd["token"]] = (self._resolve_keyframe(cam_sd, lidar_sd),
                                                lidar_from_camera(self.nusc, cam_sd, lidar_sd))
            keyframe, transform = keyframes[lidar_sd["token"]]
            self._keyframes.append(keyframe)
            transforms.append(transform)
        # LiDAR frame, full precision
        self.boxes = boxes_to_frame(np.array(transforms).reshape(-1, 4, 4), [c.translation for c in self.commands],
                                    [c.size for c in self.commands], [c.rotation for c in self.commands])
        self.categories = [c.super_class for c in self.commands]
        self._index = {c.command_token: i for i, c in enumerate(self.commands)}

    def _resolve_keyframe(self, cam_sd: dict, lidar_sd: dict) -> _Keyframe:
        nusc = self.nusc
        cs = nusc.get("calibrated_sensor", cam_sd["calibrated_sensor_token"])
        intrinsic = np.asarray(cs["camera_intrinsic"], dtype=np.float64)
        if intrinsic.shape != (3, 3):
            raise ValueError(f"calibrated_sensor {cs['token']} of CAM_FRONT sample_data {cam_sd['token']} has "
                             f"camera_intrinsic of shape {intrinsic.shape}, expected (3, 3)")
        image_path = self.dataroot / cam_sd["filename"]
        width, height = cam_sd.get("width") or 0, cam_sd.get("height") or 0
        if not (width and height):  # tables without image sizes: read the JPEG header only
            if not image_path.is_file():
                raise FileNotFoundError(f"camera image not found: {image_path} (sample_data {cam_sd['token']})")
            with Image.open(image_path) as image:
                width, height = image.size
        lidar_from_global = _sensor_from_global(nusc, lidar_sd)
        sweeps = []
        sd = lidar_sd
        for _ in range(self.n_sweeps):
            if not sd["prev"]:
                break
            sd = nusc.get("sample_data", sd["prev"])
            sweeps.append(_Sweep(sd["token"], self.dataroot / sd["filename"],
                                 lidar_from_global @ _global_from_sensor(nusc, sd),
                                 1e-6 * (lidar_sd["timestamp"] - sd["timestamp"])))
        all_boxes, all_labels = self._keyframe_objects(lidar_sd) if self.with_all_boxes else (None, None)
        return _Keyframe(
            sample_token=lidar_sd["sample_token"], lidar_token=lidar_sd["token"], cam_token=cam_sd["token"],
            timestamp=int(lidar_sd["timestamp"]), lidar_path=self.dataroot / lidar_sd["filename"],
            image_path=image_path, image_size=(int(width), int(height)), cam_intrinsic=intrinsic,
            lidar2cam=_sensor_from_global(nusc, cam_sd) @ _global_from_sensor(nusc, lidar_sd),
            sweeps=tuple(sweeps), all_boxes=all_boxes, all_labels=all_labels)

    def _keyframe_objects(self, lidar_sd: dict) -> tuple[np.ndarray, np.ndarray]:
        """Every annotation of the sample with a super class and >= 1 LiDAR point, LiDAR frame."""
        from models.classes import class_index
        from training.classes import to_super_class

        tokens, labels = [], []
        for token in self.nusc.get("sample", lidar_sd["sample_token"])["anns"]:
            ann = self.nusc.get("sample_annotation", token)
            super_class = to_super_class(ann["category_name"])
            if super_class is None or ann.get("num_lidar_pts", 1) == 0:
                continue
            tokens.append(token)
            labels.append(class_index(super_class))
        return (annotation_boxes_in_lidar(self.nusc, tokens, lidar_sd).astype(np.float32),
                np.array(labels, dtype=np.int64))

    def __len__(self) -> int:
        return len(self.commands)

    def index_of(self, command_token: str) -> int:
        try:
            return self._index[command_token]
        except KeyError:
            raise KeyError(f"command_token {command_token} is not in this dataset") from None

    def image_path(self, index: int) -> Path:
        """The CAM_FRONT image file of a command (it may be absent from a dataroot without images)."""
        return self._keyframes[index].image_path

    def keyframe(self, index: int) -> "_Keyframe":
        """The LiDAR keyframe a command refers to (sample and sensor tokens, calibration), without loading
        its points: the detector tools group commands by keyframe to run once per frame."""
        return self._keyframes[index]

    def keyframe_of_sample(self, sample_token: str) -> "_Keyframe":
        """Any keyframe of the dataroot by its sample token, resolved as a command's (calibration, sweeps,
        ``all_boxes`` with ``with_all_boxes``), e.g. the later keyframes of a command's scene; cached."""
        cache = self.__dict__.setdefault("_by_sample", {})
        if sample_token not in cache:
            sample = self.nusc.get("sample", sample_token)
            for channel in (LIDAR_CHANNEL, CAMERA_CHANNEL):
                if channel not in sample["data"]:
                    raise KeyError(f"sample {sample_token} has no {channel} sample_data")
            cache[sample_token] = self._resolve_keyframe(self.nusc.get("sample_data", sample["data"][CAMERA_CHANNEL]),
                                                         self.nusc.get("sample_data", sample["data"][LIDAR_CHANNEL]))
        return cache[sample_token]

    def points_of(self, key: "_Keyframe", image: Optional[np.ndarray] = None) -> np.ndarray:
        """A keyframe's points as ``__getitem__`` gives them (sweeps, the front-camera filter, with
        ``paint_points`` the colours of ``image``, read when not given; no augmentation)."""
        points = self._read_points(key)
        if self.front_camera_filter:
            points = points[front_camera_mask(points, key.lidar2cam, key.cam_intrinsic, key.image_size)]
        if self.paint_points:
            if image is None:
                image = read_image(key.image_path, key.cam_token, reduce=PAINT_REDUCE)
            points = paint_points(points, image, key.lidar2cam, key.cam_intrinsic, key.image_size)
        return points

    def set_epoch(self, epoch: int) -> None:
        """Reseed the augmentation for a new epoch (only matters when ``seed`` is set); with ``rewording``,
        word the commands for that epoch."""
        if self.rewording is not None and int(epoch) != self.epoch:
            self._reword(int(epoch))
        self.epoch = int(epoch)

    def _reword(self, epoch: int) -> None:
        text = {c.command_token: c.command for c in self.rewording(epoch)}
        self.commands = [replace(c, command=text[c.command_token]) for c in self.commands]

    def _rng(self, index: int) -> np.random.Generator:
        if self.seed is None:
            return np.random.default_rng()
        return np.random.default_rng((self.seed, self.epoch, index))

    def _read_points(self, key: _Keyframe) -> np.ndarray:
        points = read_lidar_points(key.lidar_path, key.lidar_token)
        if self.n_sweeps == 0:
            return points
        parts = [np.hstack([points, np.zeros((len(points), 1), np.float32)])]
        for sweep in key.sweeps:
            raw = read_lidar_points(sweep.path, sweep.token)
            raw = raw[~((np.abs(raw[:, 0]) < SWEEP_MIN_DISTANCE) & (np.abs(raw[:, 1]) < SWEEP_MIN_DISTANCE))]
            xyz = raw[:, :3] @ sweep.key_from_sweep[:3, :3].T + sweep.key_from_sweep[:3, 3]
            lag = np.full((len(raw), 1), sweep.time_lag)
            parts.append(np.hstack([xyz, raw[:, 3:], lag]).astype(np.float32))
        return np.concatenate(parts, axis=0)

    def __getitem__(self, index: int) -> GroundingSample:
        if not -len(self) <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} commands")
        index %= len(self)
        command, key = self.commands[index], self._keyframes[index]
        try:
            image = read_image(key.image_path, key.cam_token) if self.load_image else None
            points = self.points_of(key, image)
        except FileNotFoundError as exc:
            raise FileNotFoundError(f"{exc}, needed by command {command.command_token}") from None
        sample = GroundingSample(
            command_token=command.command_token, command=command.command, points=points,
            box=self.boxes[index].astype(np.float32), category=self.categories[index], tags=list(command.tags),
            sample_token=key.sample_token, lidar_token=key.lidar_token, cam_token=key.cam_token,
            timestamp=key.timestamp, image=image, cam_intrinsic=key.cam_intrinsic.copy(),
            lidar2cam=key.lidar2cam.copy(), aug=np.eye(4), **self._objects(key))
        if self.augment is not None:
            sample = self.augment(sample, self._rng(index))
        return sample


    def _objects(self, key: _Keyframe) -> dict:
        if key.all_boxes is None:
            return {}
        keep = np.ones(len(key.all_boxes), dtype=bool)
        if self.front_camera_filter:
            keep = front_camera_mask(key.all_boxes[:, :3], key.lidar2cam, key.cam_intrinsic, key.image_size)
        return {"all_boxes": key.all_boxes[keep].copy(), "all_labels": key.all_labels[keep].copy()}
