"""A spinning 32-beam LiDAR (nuScenes LIDAR_TOP, Velodyne HDL-32E) by vectorised ray casting.

Like the real sensor:
- 32 rings from -30.67 to +10.67 degrees (ring 0 lowest), ~1085 firings per 50 ms sweep, one point
  per ray, stored firing by firing (32 rings per azimuth step), so every sweep has 32 x steps points;
- rays with no return (sky, beyond 100 m, lost, or closer than 1 m: the ego's own roof) are reported
  near the sensor origin, as in the real files;
- the ego moves during the sweep: each firing is cast from the sensor pose at its own time and
  every point is then expressed in the LiDAR frame at the sweep's timestamp (its end), i.e. ego
  motion compensated, with moving objects seen where they were at the firing time;
- range noise, dropout by surface (glass, foliage, grazing incidence, weak far returns) and an
  intensity in 0..255 from the surface's reflectivity and incidence angle, never from its colour.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from training.sim import materials as M
from training.sim.calibration import (AZIMUTH_STEPS, MAX_RANGE_M, MIN_RANGE_M, N_RINGS, RING_ELEVATION_DEG,
                                      SWEEP_PERIOD_S, SWEEP_START_AZIMUTH_DEG, Calibration)
from training.sim.raycast import Primitives, box_distance, candidate_blocks, cast, surface
from training.sim.scene import EGO_BODY, Scene

RANGE_NOISE_M = 0.012
ANGLE_MARGIN_RAD = math.radians(1.0)


@dataclass
class Sweep:
    points: np.ndarray            # (N, 5) float32: x, y, z, intensity, ring (LiDAR frame at t_lidar)
    owner: np.ndarray             # (N,) int: object index of the surface hit, -1 clutter/ground, -3 no return
    lidar2global: np.ndarray      # (4, 4) at the sweep timestamp
    silhouettes: dict             # object index -> ray indices it would cover without occluders
    t_lidar: float                # sweep timestamp (its end), scene seconds
    start_azimuth: float          # azimuth of the first firing, LiDAR frame (rad)
    n_steps: int

    def firing_time(self, azimuth) -> np.ndarray:
        """When the sweep pointed at ``azimuth`` (LiDAR frame at t_lidar, rad): scene seconds."""
        step = 2 * math.pi / self.n_steps
        j = np.floor(np.mod(self.start_azimuth - np.asarray(azimuth), 2 * math.pi) / step)
        return self.t_lidar - SWEEP_PERIOD_S + (j + 0.5) * (SWEEP_PERIOD_S / self.n_steps)


def _ray_directions(n_steps: int, az_offset: float) -> tuple[np.ndarray, np.ndarray]:
    """Sensor-frame unit directions (n_steps, 32, 3) and the azimuth of each step (rad)."""
    az = np.radians(SWEEP_START_AZIMUTH_DEG) + az_offset - np.arange(n_steps) * (2 * math.pi / n_steps)
    el = np.radians(RING_ELEVATION_DEG)
    ce, se = np.cos(el), np.sin(el)
    d = np.stack([np.cos(az)[:, None] * ce[None], np.sin(az)[:, None] * ce[None],
                  np.broadcast_to(se[None], (n_steps, N_RINGS))], axis=-1)
    return d, az


def _candidates(prims: Primitives, world2lidar: np.ndarray, az0: float, n_steps: int, pad: np.ndarray) -> tuple:
    """Per primitive, the ray indices (step * 32 + ring) whose direction can reach it: the rings within its
    elevation window and the firing steps within its azimuth window (``raycast.candidate_blocks``)."""
    c = prims.centre @ world2lidar[:3, :3].T + world2lidar[:3, 3]
    dist_xy = np.hypot(c[:, 0], c[:, 1])
    rad = prims.radius + pad
    az = np.arctan2(c[:, 1], c[:, 0])
    dist = np.hypot(dist_xy, c[:, 2])
    half = np.where(dist_xy > rad, np.arcsin(np.clip(rad / np.maximum(dist_xy, 1e-9), 0, 1)), math.pi)
    half += ANGLE_MARGIN_RAD
    el = np.arctan2(c[:, 2], dist_xy)
    el_half = np.where(dist > rad, np.arcsin(np.clip(rad / np.maximum(dist, 1e-9), 0, 1)), math.pi)
    el_half += ANGLE_MARGIN_RAD
    step = 2 * math.pi / n_steps
    ring_el = np.radians(RING_ELEVATION_DEG)                        # ascending
    ring_lo = np.searchsorted(ring_el, el - el_half, side="left")
    ring_hi = np.searchsorted(ring_el, el + el_half, side="right")
    j_c = np.mod(az0 - az, 2 * math.pi) / step
    n_half = np.ceil(np.minimum(half, math.pi) / step).astype(np.int64) + 1
    col_lo = np.floor(j_c).astype(np.int64) - n_half
    col_hi = np.ceil(j_c).astype(np.int64) + n_half + 1
    whole = (half >= math.pi) | (col_hi - col_lo >= n_steps)        # every column
    col_lo, col_hi = np.where(whole, 0, col_lo), np.where(whole, n_steps, col_hi)
    out_of_range = dist - rad > MAX_RANGE_M
    return candidate_blocks(ring_lo, np.where(out_of_range, 0, ring_hi - ring_lo), col_lo, col_hi, N_RINGS, n_steps)


def _intensity(mat: np.ndarray, cos_inc: np.ndarray, rng_m: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    refl = M.REFLECTIVITY[mat]
    retro = M.RETROREFLECTIVE[mat]
    diffuse = refl * (0.55 + 0.45 * cos_inc)
    retro_val = refl * (0.75 + 0.25 * cos_inc) * np.clip(1.0 - rng_m / 200.0, 0.3, 1.0)
    value = np.where(retro, retro_val, diffuse) * 255.0 * rng.lognormal(0.0, 0.6, mat.shape)
    return np.clip(np.round(value), 0, 255)


def simulate_sweep(scene: Scene, prims: Primitives, calib: Calibration, t_lidar: float,
                   rng: np.random.Generator) -> Sweep:
    """One LIDAR_TOP sweep ending at ``t_lidar`` (scene seconds) over ``prims`` (objects + clutter)."""
    n_steps = int(rng.integers(*AZIMUTH_STEPS))
    az_offset = float(rng.uniform(-0.01, 0.01))
    dirs_s, az = _ray_directions(n_steps, az_offset)
    step_t = t_lidar - SWEEP_PERIOD_S + (np.arange(n_steps) + 0.5) * (SWEEP_PERIOD_S / n_steps)
    lidar2ego = calib.lidar2ego
    l2g = scene.ego_matrix(step_t) @ lidar2ego                      # (S, 4, 4) per firing
    lidar2global = scene.ego_matrix(t_lidar) @ lidar2ego
    world2lidar = np.linalg.inv(lidar2global)

    origins = np.repeat(l2g[:, :3, 3], N_RINGS, axis=0)            # (R, 3)
    dirs = np.einsum("sij,srj->sri", l2g[:, :3, :3], dirs_s).reshape(-1, 3)
    times = np.repeat(step_t, N_RINGS)

    ego_disp = scene.ego_speed * SWEEP_PERIOD_S
    pad = np.linalg.norm(prims.velocity, axis=1) * SWEEP_PERIOD_S + ego_disp + 0.05
    cand = _candidates(prims, world2lidar, float(az[0]), n_steps, pad)
    hits, silhouettes = cast(prims, origins, dirs, cand, times=times, max_range=MAX_RANGE_M, want_silhouettes=True)

    # The ego's own body, fixed in the ego frame (the LiDAR sits just above the roof).
    lo_e = np.broadcast_to(lidar2ego[:3, 3], (len(dirs), 3))
    ld_e = (dirs_s.reshape(-1, 3) @ lidar2ego[:3, :3].T)
    t_ego = np.full(len(dirs), np.inf)
    for box in np.asarray(EGO_BODY):
        centre, half = box.mean(1), (box[:, 1] - box[:, 0]) / 2
        t_ego = np.minimum(t_ego, box_distance(lo_e - centre, ld_e, half))
    ego_hit = t_ego < hits.t

    hit, face, normal_hit, local = surface(prims, hits, origins, dirs, times)
    t = hits.t.copy()
    valid = np.isfinite(t)
    mat = np.full(len(t), M.ASPHALT, dtype=np.int64)
    normal = np.zeros((len(t), 3))
    normal[:, 2] = 1.0
    normal[hit] = normal_hit
    pi = hits.prim[hit]
    mat[hit] = M.procedural(prims.material[pi, face], local, prims.half[pi])
    ground = valid & hits.ground
    gp = origins[ground] + t[ground, None] * dirs[ground]
    s_road, d_road = scene.road.to_road(gp[:, 0], gp[:, 1])
    mat[ground] = scene.road.ground_material(s_road, d_road)
    t = np.where(ego_hit, t_ego, t)
    mat[ego_hit] = M.EGO_BODY
    valid |= ego_hit
    normal[ego_hit] = (0.0, 0.0, 1.0)

    # Foliage is porous: returns come from inside the crown.
    foliage = valid & (mat == M.FOLIAGE)
    t[foliage] += rng.uniform(0.0, 0.7, int(foliage.sum()))
    t = t + rng.normal(0.0, RANGE_NOISE_M, len(t))
    cos_inc = np.abs((normal * dirs).sum(1))
    intensity = np.zeros(len(t))
    intensity[valid] = _intensity(mat[valid], cos_inc[valid], t[valid], rng)
    keep = valid & (t >= MIN_RANGE_M) & (t <= MAX_RANGE_M)
    p_drop = M.DROPOUT[mat] + np.where(cos_inc < 0.06, 0.5, 0.0) + np.where((intensity < 2) & (t > 45.0), 0.5, 0.0)
    keep &= rng.random(len(t)) >= p_drop

    world = origins + np.where(keep, t, 0.0)[:, None] * dirs        # no return: the firing's origin
    xyz = world @ world2lidar[:3, :3].T + world2lidar[:3, 3]
    no_return_intensity = np.minimum(rng.geometric(0.08, len(t)) - 1, 255)
    intensity = np.where(keep, intensity, no_return_intensity)
    ring = np.tile(np.arange(N_RINGS), n_steps)
    points = np.concatenate([xyz, intensity[:, None], ring[:, None]], axis=1).astype(np.float32)
    owner = np.where(keep, np.where(hits.prim >= 0, prims.owner[np.maximum(hits.prim, 0)], -1), -3)
    owner[ego_hit & keep] = -2
    return Sweep(points, owner, lidar2global, silhouettes, float(t_lidar), float(az[0]), n_steps)
