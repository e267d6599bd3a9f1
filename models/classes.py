"""The 10 nuScenes detection super classes, in the index order of every class heatmap and class id.

Below both the models (the detector's heatmap channels) and the data path (labels), so it exists once.
The devkit's category -> class mapping and the paper's IoU thresholds stay with the data and the
metrics (``training.classes``): a model needs neither.
"""
from __future__ import annotations

SUPER_CLASSES = (
    "car",
    "truck",
    "construction_vehicle",
    "bus",
    "trailer",
    "barrier",
    "motorcycle",
    "bicycle",
    "pedestrian",
    "traffic_cone",
)
NUM_CLASSES = len(SUPER_CLASSES)


def class_index(super_class: str) -> int:
    """Position of a super class in SUPER_CLASSES (the heatmap channel)."""
    try:
        return SUPER_CLASSES.index(super_class)
    except ValueError:
        raise ValueError(f"unknown super class {super_class!r}; expected one of {', '.join(SUPER_CLASSES)}") from None
