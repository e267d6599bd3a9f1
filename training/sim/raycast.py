"""Ray casting against the scene's primitives, compiled (numba), shared by the LiDAR and the camera.

A scene is a flat ground plane (z = 0, global frame) plus a few hundred simple primitives:
boxes turned about z, vertical cylinders and ellipsoids turned about z. Each primitive may move
with a constant velocity, so a ray fired at time ``t`` sees it at ``centre + velocity * (t - t_ref)``
(the LiDAR fires over 50 ms while objects and the ego move).

Cost is kept proportional to what each primitive covers: the caller passes, per primitive, the
indices of the rays that can possibly hit it (a window of LiDAR columns or image pixels), and a
compiled loop (numba) tests each primitive against those rays only.
"""
from __future__ import annotations

from dataclasses import dataclass

import math

import numpy as np
from numba import njit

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


# The per-ray work runs compiled (numba): a scene's casts visit ~200 primitives with a few hundred to a few
# thousand candidate rays each, where numpy paid ~10 array passes and their Python overhead per primitive.
# ``cache=True`` keeps the machine code in __pycache__, so later processes (the simulator's workers) load it.

@njit(cache=True, error_model="numpy", inline="always")
def _fmin(a, b):
    """numpy.fmin: the other value when one is NaN (a slab test's 0 * inf)."""
    if a != a:
        return b
    if b != b:
        return a
    return a if a < b else b


@njit(cache=True, error_model="numpy", inline="always")
def _fmax(a, b):
    if a != a:
        return b
    if b != b:
        return a
    return a if a > b else b


@njit(cache=True, error_model="numpy", inline="always")
def _slab(o, d, h):
    """The entry and exit distances of one axis' slab [-h, h] (numpy's 1/0 = signed inf, fmin/fmax skip NaN)."""
    inv = 1.0 / d if d != 0.0 else (-np.inf if math.copysign(1.0, d) < 0 else np.inf)
    t1 = (-h - o) * inv
    t2 = (h - o) * inv
    return _fmin(t1, t2), _fmax(t1, t2)


@njit(cache=True, error_model="numpy")
def _box_t(ox, oy, oz, dx, dy, dz, hx, hy, hz):
    """Slab test: distance to an axis-aligned box of half extents h centred at the origin (inf = miss)."""
    lo_x, hi_x = _slab(ox, dx, hx)
    lo_y, hi_y = _slab(oy, dy, hy)
    lo_z, hi_z = _slab(oz, dz, hz)
    tmin = _fmax(_fmax(lo_x, lo_y), lo_z)
    tmax = _fmin(_fmin(hi_x, hi_y), hi_z)
    if tmax >= tmin and tmin > EPS:
        return tmin
    return np.inf


@njit(cache=True, error_model="numpy")
def _cylinder_t(ox, oy, oz, dx, dy, dz, r, hz):
    """Vertical cylinder of radius r and half height hz: side, then the two caps."""
    a = dx * dx + dy * dy
    b = 2.0 * (ox * dx + oy * dy)
    c = ox * ox + oy * oy - r * r
    disc = b * b - 4 * a * c
    t = np.inf
    if disc >= 0 and a > EPS:
        t_side = (-b - math.sqrt(disc)) / (2 * a)
        if t_side > EPS and abs(oz + t_side * dz) <= hz:
            t = t_side
    if dz != 0.0:
        for zc in (hz, -hz):
            tc = (zc - oz) / dz
            px = ox + tc * dx
            py = oy + tc * dy
            if tc > EPS and px * px + py * py <= r * r and tc < t:
                t = tc
    return t


@njit(cache=True, error_model="numpy")
def _ellipsoid_t(ox, oy, oz, dx, dy, dz, hx, hy, hz):
    sox, soy, soz = ox / hx, oy / hy, oz / hz
    sdx, sdy, sdz = dx / hx, dy / hy, dz / hz
    a = sdx * sdx + sdy * sdy + sdz * sdz
    b = 2.0 * (sox * sdx + soy * sdy + soz * sdz)
    c = sox * sox + soy * soy + soz * soz - 1.0
    disc = b * b - 4 * a * c
    if disc < 0:
        return np.inf
    t = (-b - math.sqrt(disc)) / (2 * a)
    return t if t > EPS else np.inf


@njit(cache=True, error_model="numpy")
def _primitive_t(kind, ox, oy, oz, dx, dy, dz, h):
    if kind == BOX:
        return _box_t(ox, oy, oz, dx, dy, dz, h[0], h[1], h[2])
    if kind == CYLINDER:
        return _cylinder_t(ox, oy, oz, dx, dy, dz, h[0], h[2])
    return _ellipsoid_t(ox, oy, oz, dx, dy, dz, h[0], h[1], h[2])


@njit(cache=True, error_model="numpy", inline="always")
def _local_ray(centre, velocity, c, s, t_ref, origins, dirs, times, r):
    """Ray r in the primitive's frame (moving primitives shift the origin by their motion since t_ref)."""
    o = origins[0] if origins.shape[0] == 1 else origins[r]
    rx, ry, rz = o[0] - centre[0], o[1] - centre[1], o[2] - centre[2]
    if times.shape[0] > 0:
        dt = times[r] - t_ref
        rx, ry, rz = rx - dt * velocity[0], ry - dt * velocity[1], rz - dt * velocity[2]
    d = dirs[r]
    return (rx * c + ry * s, -rx * s + ry * c, rz,
            d[0] * c + d[1] * s, -d[0] * s + d[1] * c, d[2])


@njit(cache=True, error_model="numpy")
def _cast_kernel(kind, centre, yaw, half, velocity, t_ref, order, near, full, offsets, rays, origins, dirs, times,
                 max_range, t_best, prim_best, hit_flag):
    """Primitives in ``order`` over their candidate rays ``rays[offsets[i]:offsets[i + 1]]``; ``t_best`` /
    ``prim_best`` updated in place; ``hit_flag[k]`` marks the candidate entries that hit (silhouettes). A
    primitive not ``full`` skips the rays already stopped closer than its bounding sphere (``near``)."""
    for i in order:
        a, b = offsets[i], offsets[i + 1]
        if a == b:
            continue
        c, s = math.cos(yaw[i]), math.sin(yaw[i])
        skip = (not full[i]) and near[i] > 0
        for k in range(a, b):
            r = rays[k]
            if skip and not t_best[r] > near[i]:
                continue
            ox, oy, oz, dx, dy, dz = _local_ray(centre[i], velocity[i], c, s, t_ref, origins, dirs, times, r)
            t = _primitive_t(kind[i], ox, oy, oz, dx, dy, dz, half[i])
            if t == np.inf:
                continue
            hit_flag[k] = True
            if t < t_best[r] and t <= max_range:
                t_best[r] = t
                prim_best[r] = i


@njit(cache=True, error_model="numpy")
def _surface_kernel(kind, centre, yaw, half, velocity, t_ref, prim_of, rays, t_hit, origins, dirs, times,
                    face, normal, local):
    """Hit point in the primitive's frame, the hit face and the world-frame normal of each ray in ``rays``."""
    for k in range(rays.shape[0]):
        r, i = rays[k], prim_of[k]
        c, s = math.cos(yaw[i]), math.sin(yaw[i])
        ox, oy, oz, dx, dy, dz = _local_ray(centre[i], velocity[i], c, s, t_ref, origins, dirs, times, r)
        t = t_hit[k]
        px, py, pz = ox + t * dx, oy + t * dy, oz + t * dz
        h = half[i]
        if kind[i] == BOX:
            qx, qy, qz = abs(px) / h[0], abs(py) / h[1], abs(pz) / h[2]
            axis, p = 0, px
            if qy > qx:
                axis, p = 1, py
            if qz > max(qx, qy):
                axis, p = 2, pz
            f = axis * 2 + (1 if p < 0 else 0)
            nx, ny, nz = FACE_NORMALS[f, 0], FACE_NORMALS[f, 1], FACE_NORMALS[f, 2]
        elif kind[i] == CYLINDER:
            if abs(abs(pz) - h[2]) < 1e-4 * max(1.0, h[2]):
                f = 4 if pz > 0 else 5
                nx, ny, nz = FACE_NORMALS[f, 0], FACE_NORMALS[f, 1], FACE_NORMALS[f, 2]
            else:
                f = 0
                nx, ny, nz = px / h[0], py / h[0], 0.0
        else:
            f = 0
            nx, ny, nz = px / (h[0] * h[0]), py / (h[1] * h[1]), pz / (h[2] * h[2])
            norm = math.sqrt(nx * nx + ny * ny + nz * nz)
            nx, ny, nz = nx / norm, ny / norm, nz / norm
        face[k] = f
        local[k, 0], local[k, 1], local[k, 2] = px, py, pz
        # back to the world frame: the rotation by +yaw
        normal[k, 0], normal[k, 1], normal[k, 2] = nx * c - ny * s, nx * s + ny * c, nz


@njit(cache=True, error_model="numpy")
def _boxes_t(lo, ld, h):
    out = np.empty(lo.shape[0])
    for r in range(lo.shape[0]):
        out[r] = _box_t(lo[r, 0], lo[r, 1], lo[r, 2], ld[r, 0], ld[r, 1], ld[r, 2], h[0], h[1], h[2])
    return out


def box_distance(lo: np.ndarray, ld: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Slab test of rays (lo, ld: (R, 3)) against an axis-aligned box of half extents h at the origin (inf = miss)."""
    lo, ld = np.broadcast_arrays(np.asarray(lo, dtype=np.float64), np.asarray(ld, dtype=np.float64))
    return _boxes_t(np.ascontiguousarray(lo), np.ascontiguousarray(ld), np.asarray(h, dtype=np.float64))


def _soa(prims: Primitives):
    return (np.ascontiguousarray(prims.kind, dtype=np.int64), np.ascontiguousarray(prims.centre, dtype=np.float64),
            np.ascontiguousarray(prims.yaw, dtype=np.float64), np.ascontiguousarray(prims.half, dtype=np.float64),
            np.ascontiguousarray(prims.velocity, dtype=np.float64), float(prims.t_ref))


def _ray_arrays(origins: np.ndarray, dirs: np.ndarray, times):
    origins = np.ascontiguousarray(np.atleast_2d(origins), dtype=np.float64)
    times = np.zeros(0) if times is None else np.ascontiguousarray(times, dtype=np.float64)
    return origins, np.ascontiguousarray(dirs, dtype=np.float64), times


@dataclass
class Hits:
    """Nearest hit per ray: distance (inf = nothing), primitive index (-1 = ground or nothing)."""

    t: np.ndarray
    prim: np.ndarray
    ground: np.ndarray   # bool: the nearest surface is the ground plane


@njit(cache=True, error_model="numpy")
def _fill_blocks(offsets, starts, counts, groups, stride, n_groups, rays):
    """Each primitive's candidate rays as blocks: ``counts[i]`` consecutive rays from ``starts[i]`` in each of
    ``groups[i]`` groups, group g (mod ``n_groups``) starting at g * ``stride`` (image rows, LiDAR columns)."""
    for i in range(offsets.shape[0] - 1):
        k = offsets[i]
        for g in range(groups[i][0], groups[i][1]):
            base = (g % n_groups) * stride
            for j in range(starts[i], starts[i] + counts[i]):
                rays[k] = base + j
                k += 1


def candidate_blocks(starts: np.ndarray, counts: np.ndarray, group_lo: np.ndarray, group_hi: np.ndarray,
                     stride: int, n_groups: int) -> tuple[np.ndarray, np.ndarray]:
    """Candidates in the form :func:`cast` takes, ``(offsets (P + 1,), rays)``: primitive i may hit the rays
    ``(g % n_groups) * stride + j`` for g in [group_lo[i], group_hi[i]) and j in [starts[i], starts[i] +
    counts[i]) (a camera's pixel rectangle, a LiDAR's azimuth columns x rings); empty where a range is empty."""
    groups = np.stack([group_lo, np.maximum(group_hi, group_lo)], 1).astype(np.int64)
    counts = np.maximum(np.asarray(counts, dtype=np.int64), 0)
    sizes = (groups[:, 1] - groups[:, 0]) * counts
    offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    rays = np.empty(int(offsets[-1]), dtype=np.int64)
    _fill_blocks(offsets, np.asarray(starts, dtype=np.int64), counts, groups, int(stride), int(n_groups), rays)
    return offsets, rays


def cast(prims: Primitives, origins: np.ndarray, dirs: np.ndarray, candidates: tuple, times=None,
         max_range: float = np.inf, want_silhouettes: bool = False):
    """Nearest hit of every ray. ``candidates`` = ``(offsets, rays)`` (:func:`candidate_blocks`): the ray
    indices ``rays[offsets[i]:offsets[i + 1]]`` may hit primitive i.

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
    # Near to far, so that rays already stopped closer than a primitive's bounding sphere skip it
    # (the ground in front of a building, a car in front of a wall). Objects are always tested in
    # full when their silhouettes are wanted.
    centre = prims.centre if times is None else prims.centre_at(np.median(times))
    ref = origins if shared else origins.mean(0)
    near = np.linalg.norm(centre - ref, axis=1) - prims.radius
    if not shared:
        near -= np.ptp(origins, axis=0).max() + np.linalg.norm(prims.velocity, axis=1) * np.ptp(times) + 0.1
    offsets, rays = candidates
    sizes = np.diff(offsets)
    full = np.asarray(want_silhouettes & (prims.owner >= 0), dtype=np.bool_)
    hit_flag = np.zeros(len(rays), dtype=np.bool_)
    o, d, tt = _ray_arrays(origins, dirs, times)
    order = np.argsort(near, kind="stable")
    _cast_kernel(*_soa(prims), order, near, full, offsets, rays, o, d, tt,
                 float(max_range), t_best, prim_best, hit_flag)
    ground = np.isfinite(t_best) & (prim_best < 0)
    hits = Hits(t_best, prim_best, ground)
    if want_silhouettes:  # per owner, in the order the cast first hit one of its primitives
        prim = np.repeat(np.arange(len(prims)), sizes)[hit_flag]
        rank = np.empty(len(prims), dtype=np.int64)
        rank[order] = np.arange(len(prims))
        owner, hit_rays = prims.owner[prim], rays[hit_flag]
        owners, which = np.unique(owner, return_inverse=True)
        first = np.full(len(owners), len(prims), dtype=np.int64)
        np.minimum.at(first, which, rank[prim])
        silhouettes = {int(owners[j]): np.unique(hit_rays[which == j]) for j in np.argsort(first, kind="stable")}
        return hits, silhouettes
    return hits


def surface(prims: Primitives, hits: Hits, origins, dirs, times=None):
    """Hit face, world normal and primitive-frame hit point of the rays whose nearest hit is a primitive.

    Returns ``(rays, face, normal, local)``: the ray indices (grouped by primitive) and, aligned with
    them, the per-hit values.
    """
    hit_rays = np.nonzero(hits.prim >= 0)[0]
    order = hit_rays[np.argsort(hits.prim[hit_rays], kind="stable")]
    face = np.empty(len(order), dtype=np.int64)
    normal = np.empty((len(order), 3))
    local = np.empty((len(order), 3))
    o, d, tt = _ray_arrays(origins, dirs, times)
    _surface_kernel(*_soa(prims), hits.prim[order], order, hits.t[order], o, d, tt, face, normal, local)
    return order, face, normal, local
