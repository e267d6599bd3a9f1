"""CAM_FRONT rendering: per-pixel ray casting at reduced resolution, shaded, upscaled to 1600x900.

The rays come from the real pinhole model (the calibration's intrinsics and the camera pose at the
camera's own timestamp), so a box projected with the same intrinsics lands on the object's pixels.
Objects carry their colour; sky, road markings, sidewalks, buildings (with windows) and trees give
the background. The renderer also reports, per object, how many pixels show it and how many it
would cover without occluders: the visibility used for annotations and for choosing referents.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

from training.sim import materials as M
from training.sim.calibration import IMAGE_HEIGHT, IMAGE_WIDTH, Calibration
from training.sim.raycast import Primitives, candidate_blocks, cast, surface
from training.sim.scene import Scene

RENDER_SCALE = 0.4           # rays per pixel side; the image is upscaled to full resolution
NEAR_M = 0.05
# Corners of a unit box and its 12 edges, to clip primitives against the near plane.
_UNIT = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
_EDGES = np.array([(a, b) for a in range(8) for b in range(a + 1, 8) if (np.abs(_UNIT[a] - _UNIT[b]) > 0).sum() == 1])


@dataclass
class Render:
    image: np.ndarray           # (900, 1600, 3) uint8 RGB
    visible_px: dict            # object index -> pixels showing it (full-resolution units)
    silhouette_px: dict         # object index -> pixels it would cover unoccluded
    owner: np.ndarray           # (h, w) at render resolution: object index per pixel, -1 elsewhere
    scale: float                # render pixels per image pixel


@functools.lru_cache(maxsize=8)
def _pixel_rays_cached(k: tuple, scale: float):
    K = np.asarray(k, dtype=np.float64).reshape(3, 3)
    h, w = int(round(IMAGE_HEIGHT * scale)), int(round(IMAGE_WIDTH * scale))
    u = (np.arange(w) + 0.5) / scale - 0.5
    v = (np.arange(h) + 0.5) / scale - 0.5
    uu, vv = np.meshgrid(u, v)
    pix = np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)], axis=1)
    d = pix @ np.linalg.inv(K).T
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d.flags.writeable = False
    return d, h, w


def _pixel_rays(K: np.ndarray, scale: float):
    """Unit camera-frame directions through the centres of the render pixels (row-major)."""
    return _pixel_rays_cached(tuple(np.asarray(K, dtype=np.float64).ravel()), scale)


@functools.lru_cache(maxsize=1)
def _noise_pattern(n: int) -> np.ndarray:
    """A fixed sensor-noise pattern, shifted per frame: cheaper than fresh noise, still deterministic."""
    return np.random.default_rng(1234).standard_normal(n).astype(np.float32)


def _noise(rng: np.random.Generator, n: int) -> np.ndarray:
    pattern = _noise_pattern(1 << 21)
    start = int(rng.integers(0, len(pattern) - n))
    return pattern[start:start + n]


def _windows(prims: Primitives, world2cam: np.ndarray, K: np.ndarray, h: int, w: int, scale: float) -> tuple:
    """Per primitive, the render-pixel indices inside its projected bounding box (near-plane clipped), as
    ``raycast.candidate_blocks``: one block of columns per row."""
    cy, sy = np.cos(prims.yaw), np.sin(prims.yaw)
    local = _UNIT[None] * prims.half[:, None, :]                        # (P, 8, 3)
    corners = np.stack([prims.centre[:, None, 0] + cy[:, None] * local[..., 0] - sy[:, None] * local[..., 1],
                        prims.centre[:, None, 1] + sy[:, None] * local[..., 0] + cy[:, None] * local[..., 1],
                        prims.centre[:, None, 2] + local[..., 2]], axis=-1)
    cam = corners @ world2cam[:3, :3].T + world2cam[:3, 3]              # (P, 8, 3)
    a, b = cam[:, _EDGES[:, 0]], cam[:, _EDGES[:, 1]]                   # (P, 12, 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        f = (NEAR_M - a[..., 2]) / (b[..., 2] - a[..., 2])
    crossing = (f > 0) & (f < 1)
    clip_pts = a + np.where(crossing, f, 0.0)[..., None] * (b - a)
    pts = np.concatenate([cam, clip_pts], axis=1)                       # (P, 20, 3)
    ok = np.concatenate([cam[..., 2] >= NEAR_M, crossing], axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = pts @ K.T
        uv = uv[..., :2] / uv[..., 2:3]
    big = 1e9
    umin = np.where(ok, uv[..., 0], big).min(1)
    umax = np.where(ok, uv[..., 0], -big).max(1)
    vmin = np.where(ok, uv[..., 1], big).min(1)
    vmax = np.where(ok, uv[..., 1], -big).max(1)
    with np.errstate(invalid="ignore"):
        c0 = np.maximum(0, np.floor((umin + 0.5) * scale - 0.5) - 1)
        c1 = np.minimum(w, np.ceil((umax + 0.5) * scale - 0.5) + 2)
        r0 = np.maximum(0, np.floor((vmin + 0.5) * scale - 0.5) - 1)
        r1 = np.minimum(h, np.ceil((vmax + 0.5) * scale - 0.5) + 2)
    seen = ok.any(1) & (c1 > c0) & (r1 > r0)
    c0, c1, r0, r1 = (np.where(seen, v, 0).astype(np.int64) for v in (c0, c1, r0, r1))
    return candidate_blocks(c0, c1 - c0, r0, r1, w, h)


def _sky(dirs_world: np.ndarray, tint: float) -> np.ndarray:
    up = np.clip(dirs_world[:, 2], 0.0, 1.0)[:, None]
    horizon = np.array([206.0, 218.0, 228.0]) * tint
    zenith = np.array([96.0, 140.0, 205.0]) * tint
    return horizon + (zenith - horizon) * np.sqrt(up)


def render(scene: Scene, prims: Primitives, calib: Calibration, cam2global: np.ndarray,
           rng: np.random.Generator, sun: np.ndarray, scale: float = RENDER_SCALE) -> Render:
    """Render CAM_FRONT for primitives posed at the camera's timestamp."""
    K = calib.K
    dirs_cam, h, w = _pixel_rays(K, scale)
    dirs = dirs_cam @ cam2global[:3, :3].T
    origins = cam2global[:3, 3].copy()
    world2cam = np.linalg.inv(cam2global)
    cand = _windows(prims, world2cam, K, h, w, scale)
    hits, silhouettes = cast(prims, origins, dirs, cand, want_silhouettes=True)
    hit, face, normal, local = surface(prims, hits, origins, dirs)

    rgb = np.empty((len(dirs), 3), dtype=np.float32)
    sky = np.nonzero(~np.isfinite(hits.t))[0]
    rgb[sky] = _sky(dirs[sky], float(rng.uniform(0.95, 1.05)))
    pi = hits.prim[hit]
    mat = prims.material[pi, face]
    half = prims.half[pi]
    fine = M.procedural(mat, local, half)
    col = prims.rgb[pi, face]
    changed = (fine != mat) & (fine != M.PAINT)
    col[changed] = M.BASE_RGB[fine[changed]]
    _windows_on_facades(col, prims, pi, local, half, face)
    shade = 0.8 + 0.2 * np.clip(normal @ sun, 0.0, 1.0)
    rgb[hit] = col * shade[:, None]

    g = np.nonzero(hits.ground)[0]
    gp = origins + hits.t[g, None] * dirs[g]
    s_road, d_road = scene.road.to_road(gp[:, 0], gp[:, 1])
    gmat = scene.road.ground_material(s_road, d_road)
    grgb = scene.road.ground_rgb(s_road, d_road, gmat) * (0.9 + 0.1 * sun[2])
    grgb *= 1.0 + 0.03 * _noise(rng, len(g))[:, None]                   # paving texture
    rgb[g] = grgb
    rgb += 2.0 * _noise(rng, rgb.size).reshape(rgb.shape)
    small = np.clip(rgb, 0, 255).astype(np.uint8).reshape(h, w, 3)
    image = cv2.resize(small, (IMAGE_WIDTH, IMAGE_HEIGHT), interpolation=cv2.INTER_LINEAR)

    px = 1.0 / (scale * scale)
    owner = prims.owner[pi]
    owner_map = np.full(h * w, -1, dtype=np.int64)
    owner_map[hit] = np.maximum(owner, -1)
    ids, counts = np.unique(owner[owner >= 0], return_counts=True)
    visible = {int(i): float(c * px) for i, c in zip(ids, counts)}
    sil = {int(k): float(len(v) * px) for k, v in silhouettes.items() if k >= 0}
    return Render(image, visible, sil, owner_map.reshape(h, w), scale)


def _windows_on_facades(col, prims: Primitives, pi, local, half, face):
    """Rows of windows on tall building side faces (camera only), painted into ``col`` in place."""
    facade_prim = ((prims.owner < 0) & (prims.half[:, 2] > 2.5)
                   & np.isin(prims.material[:, 2], (M.CONCRETE, M.BRICK_FACADE)))
    facade = np.nonzero(facade_prim[pi] & (face < 4))[0]
    if len(facade) == 0:
        return
    along = np.where(face[facade] < 2, local[facade, 1], local[facade, 0])
    height = local[facade, 2] + half[facade, 2]
    storey = np.mod(height, 3.2)
    win = (np.mod(along, 3.0) < 1.6) & (storey > 1.0) & (storey < 2.4) & (height > 2.8)
    col[facade[win]] = M.WINDOW_RGB
