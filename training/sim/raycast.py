"""Vectorised ray casting against the scene's primitives, shared by the LiDAR and the camera.

A scene is a flat ground plane (z = 0, global frame) plus a few hundred simple primitives:
boxes turned about z, vertical cylinders and ellipsoids turned about z. Each primitive may move
with a constant velocity, so a ray fired at time ``t`` sees it at ``centre + velocity * (t - t_ref)``
(the LiDAR fires over 50 ms while objects and the ego move).

Cost is kept proportional to what each primitive covers: the caller passes, per primitive, the
indices of the rays that can possibly hit it (a window of LiDAR columns or image pixels), and the
loop runs over primitives only, never over rays.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BOX, CYLINDER, ELLIPSOID = 0, 1, 2
EPS = 1e-6

# Box faces: +x, -x, +y, -y, +z, -z (x along the primitive's heading). Cylinders use face 0 for the
# side and 4 / 5 for the caps; ellipsoids use face 0.
FACE_NORMALS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=np.float64)


@dataclass
class Primitives:
    """Structure of arrays, one row per primitive (global frame, at time ``t_ref``)."""

    kind: np.ndarray        # (P,) int
    centre: np.ndarray      # (P, 3)
    yaw: np.ndarray         # (P,)
    half: np.ndarray        # (P, 3) half extents (box), (r, r, h/2) (cylinder), radii (ellipsoid)
    velocity: np.ndarray    # (P, 3) m/s
    material: np.ndarray    # (P, 6) int, per face
    rgb: np.ndarray         # (P, 6, 3) float, per face camera colour
    owner: np.ndarray       # (P,) int: object index, or -1 for clutter, -2 for the ego vehicle
    t_ref: float = 0.0

    def __len__(self) -> int:
        return int(self.kind.shape[0])

    @property
    def radius(self) -> np.ndarray:
        """Bounding-sphere radius of each primitive."""
        return np.linalg.norm(self.half, axis=1)

    def centre_at(self, t) -> np.ndarray:
        return self.centre + self.velocity * (t - self.t_ref)

    def select(self, mask: np.ndarray) -> "Primitives":
        return Primitives(self.kind[mask], self.centre[mask], self.yaw[mask], self.half[mask],
                          self.velocity[mask], self.material[mask], self.rgb[mask], self.owner[mask],
                          self.t_ref)

    @staticmethod
    def concat(parts: list["Primitives"]) -> "Primitives":
        parts = [p for p in parts if len(p)]
        if not parts:
            return Primitives.empty()
        return Primitives(*(np.concatenate([getattr(p, k) for p in parts]) for k in
                            ("kind", "centre", "yaw", "half", "velocity", "material", "rgb", "owner")),
                          t_ref=parts[0].t_ref)

    @staticmethod
    def empty() -> "Primitives":
        return Primitives(np.zeros(0, int), np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)),
                          np.zeros((0, 6), int), np.zeros((0, 6, 3)), np.zeros(0, int))


def _rotation(yaw: float) -> np.ndarray:
    """Right-multiplying row vectors by this turns world axes into the primitive's (rotation by -yaw)."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _to_local(prims: Primitives, i: int, o: np.ndarray, d: np.ndarray, times):
    """Ray origins / directions into primitive i's frame (moving primitives shift the origins)."""
    v = prims.velocity[i]
    rel = np.atleast_2d(o - prims.centre[i])
    if times is not None and (v[0] or v[1] or v[2]):
        rel = rel - np.outer(times - prims.t_ref, v)
    rot = _rotation(prims.yaw[i])
    return rel @ rot, d @ rot


def box_distance(lo: np.ndarray, ld: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Slab test: distance to an axis-aligned box of half extents h centred at the origin (inf = miss)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / ld
        t1 = (-h - lo) * inv
        t2 = (h - lo) * inv
    tmin = np.fmax.reduce(np.fmin(t1, t2), axis=1)
    tmax = np.fmin.reduce(np.fmax(t1, t2), axis=1)
    hit = (tmax >= tmin) & (tmin > EPS)
    return np.where(hit, tmin, np.inf)


def _cylinder_t(lo: np.ndarray, ld: np.ndarray, h: np.ndarray) -> np.ndarray:
    r, hz = h[0], h[2]
    a = ld[:, 0] ** 2 + ld[:, 1] ** 2
    b = 2.0 * (lo[:, 0] * ld[:, 0] + lo[:, 1] * ld[:, 1])
    c = lo[:, 0] ** 2 + lo[:, 1] ** 2 - r * r
    disc = b * b - 4 * a * c
    with np.errstate(divide="ignore", invalid="ignore"):
        t_side = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2 * a)
    z = lo[:, 2] + t_side * ld[:, 2]
    side_ok = (disc >= 0) & (a > EPS) & (t_side > EPS) & (np.abs(z) <= hz)
    t = np.where(side_ok, t_side, np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for zc in (hz, -hz):
            tc = (zc - lo[:, 2]) / ld[:, 2]
            px = lo[:, 0] + tc * ld[:, 0]
            py = lo[:, 1] + tc * ld[:, 1]
            cap_ok = (tc > EPS) & (px * px + py * py <= r * r)
            t = np.where(cap_ok & (tc < t), tc, t)
    return t


def _ellipsoid_t(lo: np.ndarray, ld: np.ndarray, h: np.ndarray) -> np.ndarray:
    so, sd = lo / h, ld / h
    a = (sd * sd).sum(1)
    b = 2.0 * (so * sd).sum(1)
    c = (so * so).sum(1) - 1.0
    disc = b * b - 4 * a * c
    t = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2 * a)
    return np.where((disc >= 0) & (t > EPS), t, np.inf)


_INTERSECT = {BOX: box_distance, CYLINDER: _cylinder_t, ELLIPSOID: _ellipsoid_t}


def intersect(prims: Primitives, i: int, o: np.ndarray, d: np.ndarray, times=None) -> np.ndarray:
    """Distance along each ray (``d`` unit) to primitive i, ``inf`` where it misses."""
    lo, ld = _to_local(prims, i, o, d, times)
    return _INTERSECT[int(prims.kind[i])](lo, ld, prims.half[i])


def local_hit(prims: Primitives, i: int, o, d, t, times=None):
    """Hit points in primitive i's frame, the hit face and the world-frame normal."""
    lo, ld = _to_local(prims, i, o, d, times)
    p = lo + t[:, None] * ld
    h = prims.half[i]
    kind = int(prims.kind[i])
    if kind == BOX:
        q = np.abs(p) / h
        axis = q.argmax(1)
        sign = np.sign(p[np.arange(len(p)), axis])
        face = axis * 2 + (sign < 0)
        n_local = FACE_NORMALS[face]
    elif kind == CYLINDER:
        on_cap = np.abs(np.abs(p[:, 2]) - h[2]) < 1e-4 * max(1.0, h[2])
        face = np.where(on_cap, np.where(p[:, 2] > 0, 4, 5), 0)
        n_side = np.stack([p[:, 0], p[:, 1], np.zeros(len(p))], 1) / h[0]
        n_local = np.where(on_cap[:, None], FACE_NORMALS[face], n_side)
    else:
        face = np.zeros(len(p), dtype=int)
        n_local = p / (h * h)
        n_local /= np.linalg.norm(n_local, axis=1, keepdims=True)
    return p, face, n_local @ _rotation(prims.yaw[i]).T


@dataclass
class Hits:
    """Nearest hit per ray: distance (inf = nothing), primitive index (-1 = ground or nothing)."""

    t: np.ndarray
    prim: np.ndarray
    ground: np.ndarray   # bool: the nearest surface is the ground plane


def cast(prims: Primitives, origins: np.ndarray, dirs: np.ndarray, candidates: list, times=None,
         max_range: float = np.inf, want_silhouettes: bool = False):
    """Nearest hit of every ray. ``candidates[i]`` are the ray indices that may hit primitive i.

    ``origins`` is (R, 3), or (3,) when all rays start at one point (a camera).

    With ``want_silhouettes`` also returns, per owner, the ray indices its primitives would hit
    if nothing were in front (used for visibility fractions).
    """
    n = dirs.shape[0]
    shared = origins.ndim == 1  # one origin for all rays (a camera)
    with np.errstate(divide="ignore", invalid="ignore"):
        tg = -(origins[2] if shared else origins[:, 2]) / dirs[:, 2]
    tg = np.where((dirs[:, 2] < -EPS) & (tg > EPS), tg, np.inf)
    t_best = np.where(tg <= max_range, tg, np.inf)
    prim_best = np.full(n, -1, dtype=np.int64)
    silhouettes: dict[int, list] = {}
    # Near to far, so that rays already stopped closer than a primitive's bounding sphere skip it
    # (the ground in front of a building, a car in front of a wall). Objects are always tested in
    # full when their silhouettes are wanted.
    centre = prims.centre if times is None else prims.centre_at(np.median(times))
    ref = origins if shared else origins.mean(0)
    near = np.linalg.norm(centre - ref, axis=1) - prims.radius
    if not shared:
        near -= np.ptp(origins, axis=0).max() + np.linalg.norm(prims.velocity, axis=1) * np.ptp(times) + 0.1
    for i in np.argsort(near, kind="stable"):
        idx = candidates[i]
        if idx is None or len(idx) == 0:
            continue
        if not (want_silhouettes and prims.owner[i] >= 0) and near[i] > 0:
            idx = idx[t_best[idx] > near[i]]
            if len(idx) == 0:
                continue
        t = intersect(prims, i, origins if shared else origins[idx], dirs[idx], None if times is None else times[idx])
        hit = np.isfinite(t)
        if not hit.any():
            continue
        if want_silhouettes:
            silhouettes.setdefault(int(prims.owner[i]), []).append(idx[hit])
        closer = t < t_best[idx]
        closer &= t <= max_range
        sel = idx[closer]
        t_best[sel] = t[closer]
        prim_best[sel] = i
    ground = np.isfinite(t_best) & (prim_best < 0)
    hits = Hits(t_best, prim_best, ground)
    if want_silhouettes:
        return hits, {k: np.unique(np.concatenate(v)) for k, v in silhouettes.items()}
    return hits


def surface(prims: Primitives, hits: Hits, origins, dirs, times=None):
    """Hit face, world normal and primitive-frame hit point of the rays whose nearest hit is a primitive.

    Returns ``(rays, face, normal, local)``: the ray indices (grouped by primitive) and, aligned with
    them, the per-hit values.
    """
    hit_rays = np.nonzero(hits.prim >= 0)[0]
    order = hit_rays[np.argsort(hits.prim[hit_rays], kind="stable")]
    sorted_prim = hits.prim[order]
    bounds = np.searchsorted(sorted_prim, np.arange(len(prims) + 1), side="left")
    face = np.empty(len(order), dtype=np.int64)
    normal = np.empty((len(order), 3))
    local = np.empty((len(order), 3))
    for i in np.nonzero(bounds[1:] > bounds[:-1])[0]:
        a, b = bounds[i], bounds[i + 1]
        idx = order[a:b]
        o = origins if origins.ndim == 1 else origins[idx]
        local[a:b], face[a:b], normal[a:b] = local_hit(prims, i, o, dirs[idx], hits.t[idx],
                                                       None if times is None else times[idx])
    return order, face, normal, local
