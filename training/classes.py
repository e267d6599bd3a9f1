"""nuScenes category -> detection super class, and the paper's IoU thresholds (MSSG, Table 1).

The classes themselves (``SUPER_CLASSES``, ``class_index``) are the models' (``models.classes``). The paper
merges Talk2Car's fine-grained nuScenes categories into the detection super classes "following the
nuScenes detection task", so the mapping is the devkit's own.
"""
from __future__ import annotations

from nuscenes.eval.detection.utils import category_to_detection_name

from models.classes import class_index

_VEHICLES = ("car", "truck", "construction_vehicle", "bus", "trailer")

# Table 1: two threshold types, because object sizes differ too much for one threshold to be fair.
# A prediction is correct when IoU > threshold (strictly).
IOU_THRESHOLDS = {
    "A": {**{c: 0.5 for c in _VEHICLES}, "barrier": 0.25, "motorcycle": 0.25, "bicycle": 0.25,
          "pedestrian": 0.25, "traffic_cone": 0.25},
    "B": {**{c: 0.7 for c in _VEHICLES}, "barrier": 0.5, "motorcycle": 0.5, "bicycle": 0.5,
          "pedestrian": 0.3, "traffic_cone": 0.3},
}
IOU_TYPES = tuple(IOU_THRESHOLDS)


def to_super_class(category_name: str) -> str | None:
    """nuScenes category (e.g. ``vehicle.bus.rigid``) -> super class, or None (e.g. ``animal``)."""
    if not isinstance(category_name, str):
        raise TypeError(f"category_name must be a str, got {type(category_name).__name__}")
    return category_to_detection_name(category_name)


def iou_threshold(super_class: str, iou_type: str) -> float:
    """Table 1 threshold for a class and threshold type ("A" or "B")."""
    if iou_type not in IOU_THRESHOLDS:
        raise ValueError(f"unknown IoU threshold type {iou_type!r}; expected one of {', '.join(IOU_TYPES)}")
    class_index(super_class)  # clear error for unknown classes
    return IOU_THRESHOLDS[iou_type][super_class]
