"""Sensor rig of the simulator: nuScenes LIDAR_TOP + CAM_FRONT calibration and timing.

The nominal numbers are those of the real nuScenes rig (log n015-2018-07-24-11-22-45+0800, as in
``../shared/data/nuscenes_samples/demo_*_info.json``): LIDAR_TOP sits 1.84 m above the rear axle and
is turned about -90 degrees about z (LiDAR x right, y forward); CAM_FRONT looks forward from 1.70 m
ahead of the rear axle. Each simulated log perturbs them slightly, like the real logs differ, so a
model cannot overfit one calibration.

Timing follows nuScenes too: the LiDAR spins at 20 Hz, its timestamp is the *end* of the sweep, and
the camera is triggered when the sweep passes the centre of the camera's field of view, i.e. tens of
milliseconds before the LiDAR timestamp.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pyquaternion import Quaternion

# --- nominal rig (real nuScenes values) --------------------------------------------------------
LIDAR_TRANSLATION = (0.943713, 0.0, 1.84023)
LIDAR_ROTATION = (0.7077955119163518, -0.006492242056004365, 0.010646214713995808, -0.7063073142877817)
CAM_TRANSLATION = (1.70079118954, 0.0159456324149, 1.51095763913)
CAM_ROTATION = (0.4998015430569128, -0.5030316162024876, 0.4997798114386805, -0.49737083824542755)
CAM_INTRINSIC = ((1266.417203046554, 0.0, 816.2670197447984),
                 (0.0, 1266.417203046554, 491.50706579294757),
                 (0.0, 0.0, 1.0))
IMAGE_WIDTH, IMAGE_HEIGHT = 1600, 900

# --- LiDAR: Velodyne HDL-32E as mounted on the nuScenes car ------------------------------------
N_RINGS = 32
# Ring 0 is the lowest beam, as in the real sweeps: -30.67 deg ... +10.67 deg in 1.33 deg steps.
RING_ELEVATION_DEG = -30.67 + np.arange(N_RINGS) * (41.34 / (N_RINGS - 1))
SWEEP_PERIOD_S = 0.05            # 20 Hz
AZIMUTH_STEPS = (1080, 1091)     # firings per sweep (real sweeps: 1084 and 1086)
MAX_RANGE_M = 100.0
MIN_RANGE_M = 1.0                # closer returns are reported as "no return" points near the origin
# The sweep starts pointing left (LiDAR -x) and turns clockwise seen from above, so it passes the
# front (LiDAR +y) a quarter of a sweep after its start; the camera fires then.
SWEEP_START_AZIMUTH_DEG = 180.0
CAMERA_TRIGGER_FRACTION = 0.25

KEYFRAME_PERIOD_S = 0.5          # 2 Hz annotated keyframes


@dataclass(frozen=True)
class Calibration:
    """One log's rig: extrinsics sensor -> ego (nuScenes calibrated_sensor) and CAM_FRONT intrinsics."""

    lidar_translation: tuple[float, float, float]
    lidar_rotation: tuple[float, float, float, float]   # w, x, y, z
    cam_translation: tuple[float, float, float]
    cam_rotation: tuple[float, float, float, float]
    cam_intrinsic: tuple[tuple[float, float, float], ...]

    @staticmethod
    def _matrix(translation, rotation) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] = Quaternion(rotation).rotation_matrix
        m[:3, 3] = translation
        return m

    @property
    def lidar2ego(self) -> np.ndarray:
        return self._matrix(self.lidar_translation, self.lidar_rotation)

    @property
    def cam2ego(self) -> np.ndarray:
        return self._matrix(self.cam_translation, self.cam_rotation)

    @property
    def K(self) -> np.ndarray:
        return np.asarray(self.cam_intrinsic, dtype=np.float64)


def _perturb_rotation(q: tuple, rng: np.random.Generator, sigma_rad: float) -> tuple:
    delta = Quaternion(axis=rng.normal(size=3), angle=float(rng.normal(0.0, sigma_rad)))
    out = (delta * Quaternion(q)).normalised
    return tuple(float(v) for v in out.elements)


def sample_calibration(rng: np.random.Generator) -> Calibration:
    """A log's rig: the real one, perturbed by ~0.2 deg / ~1 cm / ~1 % focal (log-to-log spread)."""
    lt = np.asarray(LIDAR_TRANSLATION) + rng.normal(0.0, 0.01, 3)
    ct = np.asarray(CAM_TRANSLATION) + rng.normal(0.0, 0.01, 3)
    f = CAM_INTRINSIC[0][0] * (1.0 + rng.normal(0.0, 0.006))
    cx = CAM_INTRINSIC[0][2] + rng.normal(0.0, 8.0)
    cy = CAM_INTRINSIC[1][2] + rng.normal(0.0, 6.0)
    return Calibration(
        lidar_translation=tuple(float(v) for v in lt),
        lidar_rotation=_perturb_rotation(LIDAR_ROTATION, rng, np.radians(0.2)),
        cam_translation=tuple(float(v) for v in ct),
        cam_rotation=_perturb_rotation(CAM_ROTATION, rng, np.radians(0.2)),
        cam_intrinsic=((float(f), 0.0, float(cx)), (0.0, float(f), float(cy)), (0.0, 0.0, 1.0)),
    )


def camera_offset_s(rng: np.random.Generator) -> float:
    """LiDAR timestamp minus CAM_FRONT timestamp (s): the trigger point plus a few ms of jitter."""
    return SWEEP_PERIOD_S * (1.0 - CAMERA_TRIGGER_FRACTION) + float(rng.normal(0.0, 0.002))
