"""A command's referred object through the following keyframes of its scene (the temporal benchmark's GT).

A Talk2Car command is attached to one keyframe; its object's ``sample_annotation`` chain (``next``, same
``instance_token``) gives the box in the later keyframes. For a command, the **evaluated frames** are the
command's own keyframe (offset 0, the command's box exactly as ``training.annotations`` gives it) and the next
``frames`` keyframes of its scene where the instance is annotated and its centre projects into that
keyframe's CAM_FRONT image (offset k = the k-th such keyframe); a later box is the annotation taken global ->
LIDAR_TOP of that keyframe (``annotation_box_in_lidar``, the conversion of the annotation export). The
**sequence** a tracker runs on is every keyframe of the scene from the command's to its last evaluated one
(also those where the object is hidden), as a car's node sees every cloud.

The per-frame GT JSON (``python -m training.annotations ... --frames-out FRAMES.json``, the input of
``python -m training.evaluate_temporal --annotations``)::

    {"format": "lidar_grounding_temporal/1", "frames": K,
     "commands": [{"command_token", "command", "category", "tags", "instance_token",
                   "frames": [{"offset", "sample_token", "timestamp", "annotation_token",
                               "center": [x, y, z], "size": [w, l, h], "yaw"}, ...]}],
     "keyframe_objects": {sample_token: [{"instance_token", "category", "center", "size", "yaw"}, ...]}}

boxes in the LiDAR frame of each frame's own keyframe (our box convention); ``keyframe_objects`` lists every
annotated object (with a detection super class) of each evaluated keyframe, which the switch rate matches
predictions against. ``annotation_token`` / ``instance_token`` are null for a command whose ``box_token`` is
not in the tables (it has offset 0 only).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from models.inputs import front_camera_mask
from models.tracking import pose_matrix
from training.data.nuscenes import (LIDAR_CHANNEL, Talk2CarDataset, annotation_box_in_lidar,
                                     annotation_boxes_in_lidar)

FORMAT = "lidar_grounding_temporal/1"
DEFAULT_FRAMES = 6


@dataclass(frozen=True)
class SequenceFrame:
    """One keyframe a command is tracked on; ``offset`` is None when it is not evaluated (object hidden)."""

    sample_token: str
    timestamp: int                   # LiDAR, microseconds
    pose: np.ndarray                 # (4, 4) world <- LIDAR_TOP (ego pose x calibration)
    offset: Optional[int] = None
    annotation_token: Optional[str] = None
    box: Optional[np.ndarray] = None  # (7,) float64 GT in this keyframe's LiDAR frame (evaluated frames)


@dataclass(frozen=True)
class TemporalCommand:
    index: int                       # in the dataset
    command_token: str
    command: str
    category: str
    tags: tuple
    instance_token: Optional[str]
    sequence: tuple                  # SequenceFrame, from the command's keyframe on

    @property
    def frames(self) -> list[SequenceFrame]:
        """The evaluated frames, offset 0, 1, ..."""
        return [f for f in self.sequence if f.offset is not None]


def lidar_pose(nusc, lidar_sd: dict) -> np.ndarray:
    """world <- LIDAR_TOP of a sample_data: ego pose (global <- ego) x calibration (ego <- LiDAR), built with
    ``models.tracking.pose_matrix`` as the node builds odometry x ``lidar_to_base`` (so both agree to the bit)."""
    pose = nusc.get("ego_pose", lidar_sd["ego_pose_token"])
    calibration = nusc.get("calibrated_sensor", lidar_sd["calibrated_sensor_token"])
    return pose_matrix(pose["translation"], pose["rotation"]) @ \
        pose_matrix(calibration["translation"], calibration["rotation"])


def _lidar_sd(nusc, sample_token: str) -> dict:
    return nusc.get("sample_data", nusc.get("sample", sample_token)["data"][LIDAR_CHANNEL])


def _in_camera(dataset: Talk2CarDataset, sample_token: str, box: np.ndarray) -> bool:
    key = dataset.keyframe_of_sample(sample_token)
    return bool(front_camera_mask(box[None, :3], key.lidar2cam, key.cam_intrinsic, key.image_size)[0])


def temporal_commands(dataset: Talk2CarDataset, frames: int = DEFAULT_FRAMES,
                      indices=None) -> list[TemporalCommand]:
    """The evaluated frames and the tracking sequence of each command (see the module docstring)."""
    if not isinstance(frames, int) or frames < 0:
        raise ValueError(f"frames must be a non-negative int, got {frames!r}")
    nusc = dataset.nusc
    out = []
    for i in (range(len(dataset)) if indices is None else indices):
        command = dataset.commands[i]
        key = dataset.keyframe(i)
        lidar_sd = nusc.get("sample_data", key.lidar_token)
        annotation, instance = None, None
        if command.box_token is not None:
            try:
                annotation = nusc.get("sample_annotation", command.box_token)
                instance = annotation["instance_token"]
            except KeyError:
                annotation = None
        sequence = [SequenceFrame(key.sample_token, key.timestamp, lidar_pose(nusc, lidar_sd), 0,
                                  command.box_token if annotation else None, dataset.boxes[i].copy())]
        # the later annotations of the instance, by sample
        later = {}
        token = annotation["next"] if annotation else ""
        while token:
            record = nusc.get("sample_annotation", token)
            later[record["sample_token"]] = record
            token = record["next"]
        found = 0
        sample = nusc.get("sample", key.sample_token)
        pending = []
        while found < frames and sample["next"] and later:
            sample = nusc.get("sample", sample["next"])
            sd = _lidar_sd(nusc, sample["token"])
            record = later.pop(sample["token"], None)
            frame = SequenceFrame(sample["token"], int(sd["timestamp"]), lidar_pose(nusc, sd))
            if record is not None:
                box = annotation_box_in_lidar(nusc, record["token"], sd)
                if _in_camera(dataset, sample["token"], box):
                    found += 1
                    frame = SequenceFrame(frame.sample_token, frame.timestamp, frame.pose, found, record["token"], box)
            pending.append(frame)
            if frame.offset is not None:  # keep hidden keyframes only between evaluated ones
                sequence += pending
                pending = []
        out.append(TemporalCommand(i, command.command_token, command.command, dataset.categories[i],
                                   tuple(command.tags), instance, tuple(sequence)))
    return out


def keyframe_objects(dataset: Talk2CarDataset, sample_token: str) -> list[dict]:
    """Every annotated object with a detection super class of a keyframe, in its LiDAR frame (JSON records)."""
    from training.classes import to_super_class
    from training.inference import box_record

    nusc = dataset.nusc
    annotations = [nusc.get("sample_annotation", token) for token in nusc.get("sample", sample_token)["anns"]]
    records = [(r, to_super_class(r["category_name"])) for r in annotations]
    records = [(r, category) for r, category in records if category is not None]
    boxes = annotation_boxes_in_lidar(nusc, [r["token"] for r, _ in records], _lidar_sd(nusc, sample_token))
    objects = []
    for (record, category), box in zip(records, boxes):
        geometry = box_record("", box)
        objects.append({"instance_token": record["instance_token"], "category": category,
                        **{k: geometry[k] for k in ("center", "size", "yaw")}})
    return objects


def frames_json(dataset: Talk2CarDataset, commands: list[TemporalCommand], frames: int) -> dict:
    """The per-frame GT JSON (module docstring) of ``temporal_commands``."""
    from training.inference import box_record

    records, objects = [], {}
    for tc in commands:
        rows = []
        for f in tc.frames:
            geometry = box_record("", f.box)
            rows.append({"offset": f.offset, "sample_token": f.sample_token, "timestamp": f.timestamp,
                         "annotation_token": f.annotation_token,
                         **{k: geometry[k] for k in ("center", "size", "yaw")}})
            if f.sample_token not in objects:
                objects[f.sample_token] = keyframe_objects(dataset, f.sample_token)
        records.append({"command_token": tc.command_token, "command": tc.command, "category": tc.category,
                        "tags": list(tc.tags), "instance_token": tc.instance_token, "frames": rows})
    return {"format": FORMAT, "frames": frames, "commands": records, "keyframe_objects": objects}
