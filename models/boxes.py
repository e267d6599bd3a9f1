"""Box geometry in the one convention of the project (see docs/ARCHITECTURE.md).

A box is ``(..., 7)``: ``[x, y, z, w, l, h, yaw]`` in the LiDAR frame, ``z`` the box centre, ``l``
along the heading ``(cos yaw, sin yaw)``. Everything here is vectorised torch (CPU and GPU); the
functions also take numpy arrays and then return numpy arrays, so data code and evaluation can
share one implementation of the geometry.

Rotated IoU uses the vertex-in-polygon + edge-intersection construction: the intersection of two
convex quadrilaterals is the convex hull of the corners of each that lie inside the other plus the
pairwise edge intersections (at most 24 candidates). The hull is ordered by angle around the mean
of the candidates (an interior point of a convex polygon) and measured with the shoelace formula.
Duplicate or collinear candidates add zero area, which is what makes identical, touching and
90-degree cases robust without special-casing them.
"""
from __future__ import annotations

import functools
import math

import numpy as np
import torch

__all__ = [
    "normalize_angle",
    "to_openpcdet",
    "from_openpcdet",
    "from_nuscenes_box",
    "to_nuscenes_box",
    "corners",
    "bev_corners",
    "bev_iou",
    "bev_iou_paired",
    "iou3d",
    "iou3d_paired",
    "points_in_boxes",
]

# Pairs processed at once by the pairwise IoUs: bounds the (pairs, 24, 2) candidate tensors to
# a few hundred MB whatever N x M is.
_PAIR_CHUNK = 1 << 18


def _numpy_compatible(fn):
    """Let a torch function take numpy arrays (returned as numpy) as well as tensors."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        was_numpy = any(isinstance(a, np.ndarray) for a in args)
        args = tuple(torch.from_numpy(np.ascontiguousarray(a)) if isinstance(a, np.ndarray) else a for a in args)
        out = fn(*args, **kwargs)
        if was_numpy and isinstance(out, torch.Tensor):
            return out.cpu().numpy()
        return out

    return wrapper


def _check_boxes(b: torch.Tensor, name: str) -> torch.Tensor:
    if not isinstance(b, torch.Tensor):
        raise TypeError(f"{name} must be a torch tensor or numpy array, got {type(b).__name__}")
    if b.ndim == 0 or b.shape[-1] != 7:
        raise ValueError(f"{name} must have shape (..., 7) [x, y, z, w, l, h, yaw], got {tuple(b.shape)}")
    if not b.is_floating_point():
        b = b.double()
    return b


def _check_box_list(b: torch.Tensor, name: str) -> torch.Tensor:
    b = _check_boxes(b, name)
    if b.ndim != 2:
        raise ValueError(f"{name} must have shape (N, 7), got {tuple(b.shape)}")
    return b


@_numpy_compatible
def normalize_angle(yaw):
    """Wrap angles to ``[-pi, pi)``."""
    if not isinstance(yaw, torch.Tensor):
        yaw = torch.as_tensor(yaw, dtype=torch.float64)
    out = torch.remainder(yaw + math.pi, 2 * math.pi) - math.pi
    # remainder can round up to exactly 2*pi for tiny negative inputs, which would give +pi.
    return torch.where(out >= math.pi, out - 2 * math.pi, out)


# [x, y, z, w, l, h, yaw] <-> [x, y, z, dx=l, dy=w, dz=h, yaw]: the same swap both ways.
_SWAP_WL = [0, 1, 2, 4, 3, 5, 6]


@_numpy_compatible
def to_openpcdet(b):
    """Our boxes -> OpenPCDet / mmdet3d LiDAR boxes ``[x, y, z, dx, dy, dz, yaw]`` (dx = l)."""
    return _check_boxes(b, "boxes")[..., _SWAP_WL]


@_numpy_compatible
def from_openpcdet(b):
    """OpenPCDet / mmdet3d LiDAR boxes ``[x, y, z, dx, dy, dz, yaw]`` (z = centre) -> our boxes."""
    return _check_boxes(b, "OpenPCDet boxes")[..., _SWAP_WL]


def from_nuscenes_box(box) -> np.ndarray:
    """nuscenes-devkit ``Box`` (in whatever frame it is) -> ``(7,)`` float64 array.

    The yaw is that of the box's x axis (its length direction) projected on the xy plane, the
    same definition as the devkit's ``quaternion_yaw``.
    """
    for attr in ("center", "wlh", "orientation"):
        if not hasattr(box, attr):
            raise TypeError(f"expected a nuscenes Box with .{attr}, got {type(box).__name__}")
    heading = box.orientation.rotation_matrix[:, 0]
    yaw = math.atan2(heading[1], heading[0])
    return np.array([*np.asarray(box.center, dtype=np.float64), *np.asarray(box.wlh, dtype=np.float64), yaw])


def to_nuscenes_box(b, name=None, score=float("nan")):
    """``(7,)`` box -> nuscenes-devkit ``Box`` (rotation about +z by yaw)."""
    from nuscenes.utils.data_classes import Box  # lazy: models/ must not need the devkit to import
    from pyquaternion import Quaternion

    b = np.asarray(b.detach().cpu().numpy() if isinstance(b, torch.Tensor) else b, dtype=np.float64)
    if b.shape != (7,):
        raise ValueError(f"to_nuscenes_box takes one box of shape (7,), got {b.shape}")
    return Box(b[:3].tolist(), b[3:6].tolist(), Quaternion(axis=[0.0, 0.0, 1.0], angle=float(b[6])),
               name=name, score=score)


# Unit BEV corners in the box frame (x along l, y along w): front-left, rear-left, rear-right,
# front-right, which is counter-clockwise seen from +z.
_UNIT_BEV = ((0.5, 0.5), (-0.5, 0.5), (-0.5, -0.5), (0.5, -0.5))


def _bev_corners(b: torch.Tensor) -> torch.Tensor:
    unit = torch.tensor(_UNIT_BEV, dtype=b.dtype, device=b.device)  # (4, 2)
    local_x = unit[:, 0] * b[..., 4:5]  # (..., 4), along l
    local_y = unit[:, 1] * b[..., 3:4]  # along w
    cos, sin = torch.cos(b[..., 6:7]), torch.sin(b[..., 6:7])
    x = b[..., 0:1] + local_x * cos - local_y * sin
    y = b[..., 1:2] + local_x * sin + local_y * cos
    return torch.stack([x, y], dim=-1)


@_numpy_compatible
def bev_corners(b):
    """``(..., 7)`` -> ``(..., 4, 2)`` BEV corners, counter-clockwise, starting front-left."""
    return _bev_corners(_check_boxes(b, "boxes"))


@_numpy_compatible
def corners(b):
    """``(..., 7)`` -> ``(..., 8, 3)``: bottom face (0-3) then top face (4-7), each in the
    counter-clockwise BEV order of :func:`bev_corners`."""
    b = _check_boxes(b, "boxes")
    bev = _bev_corners(b)
    bottom = torch.cat([bev, (b[..., 2:3] - b[..., 5:6] / 2)[..., None, :].expand(*bev.shape[:-1], 1)], dim=-1)
    top = torch.cat([bev, (b[..., 2:3] + b[..., 5:6] / 2)[..., None, :].expand(*bev.shape[:-1], 1)], dim=-1)
    return torch.cat([bottom, top], dim=-2)


def _cross(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def _inside(points: torch.Tensor, poly: torch.Tensor, tol: torch.Tensor) -> torch.Tensor:
    """points (K, P, 2) inside convex CCW poly (K, 4, 2), boundary included within tol -> (K, P)."""
    edge = torch.roll(poly, -1, dims=1) - poly  # (K, 4, 2)
    edge = edge / edge.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(poly.dtype).tiny)
    rel = points[:, :, None, :] - poly[:, None, :, :]  # (K, P, 4, 2)
    dist = _cross(edge[:, None], rel)  # signed distance to each edge line, > 0 inside
    return (dist >= -tol[:, None, None]).all(dim=-1)


def _bev_intersection_area(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Paired intersection area of BEV footprints: a, b (K, 7) -> (K,)."""
    # Work relative to a's centre so far-away pairs keep float32 precision.
    origin = a[:, None, :2]
    ca = _bev_corners(a) - origin  # (K, 4, 2)
    cb = _bev_corners(b) - origin
    scale = 1.0 + torch.maximum(ca.abs().amax(dim=(1, 2)), cb.abs().amax(dim=(1, 2)))
    tol = 64 * torch.finfo(a.dtype).eps * scale  # (K,)

    a_in_b = _inside(ca, cb, tol)  # (K, 4)
    b_in_a = _inside(cb, ca, tol)

    # Edge i of a: p + t r; edge j of b: q + u s.
    p, r = ca, torch.roll(ca, -1, dims=1) - ca
    q, s = cb, torch.roll(cb, -1, dims=1) - cb
    p, r = p[:, :, None], r[:, :, None]  # (K, 4, 1, 2)
    q, s = q[:, None], s[:, None]  # (K, 1, 4, 2)
    denom = _cross(r, s)  # (K, 4, 4)
    qp = q - p
    nonparallel = denom.abs() > torch.finfo(a.dtype).eps * (r.norm(dim=-1) * s.norm(dim=-1))
    safe = torch.where(nonparallel, denom, torch.ones_like(denom))
    t = _cross(qp, s) / safe
    u = _cross(qp, r) / safe
    t_tol = 64 * torch.finfo(a.dtype).eps
    hit = nonparallel & (t >= -t_tol) & (t <= 1 + t_tol) & (u >= -t_tol) & (u <= 1 + t_tol)
    cross_pts = (p + t[..., None].clamp(0, 1) * r).flatten(1, 2)  # (K, 16, 2)
    # Nearly collinear edges give ill-conditioned t that can land anywhere on the edge: keep an
    # intersection only if it really is on both boundaries, i.e. inside both boxes within tol.
    hit = hit.flatten(1, 2) & _inside(cross_pts, ca, tol) & _inside(cross_pts, cb, tol)

    pts = torch.cat([ca, cb, cross_pts], dim=1)  # (K, 24, 2)
    valid = torch.cat([a_in_b, b_in_a, hit], dim=1)  # (K, 24)

    count = valid.sum(dim=1, keepdim=True)
    weights = valid.to(pts.dtype)
    centre = (pts * weights[..., None]).sum(dim=1) / count.clamp_min(1).to(pts.dtype)
    rel = pts - centre[:, None]
    angle = torch.atan2(rel[..., 1], rel[..., 0])
    angle = torch.where(valid, angle, torch.full_like(angle, 10.0))  # invalid ones sort last
    order = angle.argsort(dim=1)
    rel = torch.gather(rel, 1, order[..., None].expand(-1, -1, 2))
    valid = torch.gather(valid, 1, order)
    # Pad with the first hull point: the padded closing edges then contribute zero area.
    rel = torch.where(valid[..., None], rel, rel[:, :1])
    area = 0.5 * _cross(rel, torch.roll(rel, -1, dims=1)).sum(dim=1)
    return torch.where(count.squeeze(1) >= 3, area.clamp_min(0), torch.zeros_like(area))


def _vertical_overlap(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    top = torch.minimum(a[:, 2] + a[:, 5] / 2, b[:, 2] + b[:, 5] / 2)
    bottom = torch.maximum(a[:, 2] - a[:, 5] / 2, b[:, 2] - b[:, 5] / 2)
    return (top - bottom).clamp_min(0)


def _paired_iou(a: torch.Tensor, b: torch.Tensor, three_d: bool) -> torch.Tensor:
    inter = _bev_intersection_area(a, b)
    vol_a = a[:, 3] * a[:, 4]
    vol_b = b[:, 3] * b[:, 4]
    if three_d:
        inter = inter * _vertical_overlap(a, b)
        vol_a = vol_a * a[:, 5]
        vol_b = vol_b * b[:, 5]
    union = vol_a + vol_b - inter
    return torch.where(union > 0, inter / union.clamp_min(torch.finfo(a.dtype).tiny), torch.zeros_like(inter))


def _check_pair(a, b, paired: bool):
    a = _check_box_list(a, "boxes a")
    b = _check_box_list(b, "boxes b")
    if a.device != b.device:
        raise ValueError(f"boxes a and b are on different devices ({a.device} vs {b.device})")
    if paired and a.shape[0] != b.shape[0]:
        raise ValueError(f"paired IoU needs as many boxes in a as in b, got {a.shape[0]} and {b.shape[0]}")
    dtype = torch.promote_types(a.dtype, b.dtype)
    return a.to(dtype), b.to(dtype)


def _may_overlap(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Paired test by circumscribed circles: pairs that fail it certainly have zero BEV overlap."""
    radius_a = 0.5 * torch.hypot(a[:, 3], a[:, 4])
    radius_b = 0.5 * torch.hypot(b[:, 3], b[:, 4])
    distance = torch.hypot(a[:, 0] - b[:, 0], a[:, 1] - b[:, 1])
    return distance <= (radius_a + radius_b) * (1 + 1e-6)


def _paired(a: torch.Tensor, b: torch.Tensor, three_d: bool) -> torch.Tensor:
    """Paired IoU, clipping polygons only for pairs whose footprints can touch (most pairs in a
    scene are far apart), in chunks of pairs to bound memory."""
    out = torch.zeros(a.shape[0], dtype=a.dtype, device=a.device)
    idx = _may_overlap(a, b).nonzero().squeeze(1)
    for start in range(0, idx.numel(), _PAIR_CHUNK):
        chunk = idx[start:start + _PAIR_CHUNK]
        out[chunk] = _paired_iou(a[chunk], b[chunk], three_d).clamp(0, 1)
    return out


def _pairwise(a: torch.Tensor, b: torch.Tensor, three_d: bool) -> torch.Tensor:
    n, m = a.shape[0], b.shape[0]
    out = torch.zeros(n, m, dtype=a.dtype, device=a.device)
    if n == 0 or m == 0:
        return out
    rows = max(1, _PAIR_CHUNK // m)
    for start in range(0, n, rows):  # chunks of rows, only to bound memory
        chunk = a[start:start + rows]
        k = chunk.shape[0]
        out[start:start + k] = _paired(
            chunk[:, None].expand(k, m, 7).reshape(-1, 7), b[None].expand(k, m, 7).reshape(-1, 7), three_d
        ).view(k, m)
    return out


@_numpy_compatible
def bev_iou(a, b):
    """Rotated bird's-eye-view IoU of every pair: (N, 7), (M, 7) -> (N, M)."""
    a, b = _check_pair(a, b, paired=False)
    return _pairwise(a, b, three_d=False)


@_numpy_compatible
def bev_iou_paired(a, b):
    """Rotated BEV IoU of a[i] with b[i]: (N, 7), (N, 7) -> (N,)."""
    a, b = _check_pair(a, b, paired=True)
    return _paired(a, b, three_d=False)


@_numpy_compatible
def iou3d(a, b):
    """3D IoU (BEV intersection x vertical overlap / union volume) of every pair -> (N, M)."""
    a, b = _check_pair(a, b, paired=False)
    return _pairwise(a, b, three_d=True)


@_numpy_compatible
def iou3d_paired(a, b):
    """3D IoU of a[i] with b[i]: (N, 7), (N, 7) -> (N,)."""
    a, b = _check_pair(a, b, paired=True)
    return _paired(a, b, three_d=True)


@_numpy_compatible
def points_in_boxes(points, boxes):
    """Which points lie in which box (faces included): points (N, >=3), boxes (M, 7) -> bool (M, N)."""
    if not isinstance(points, torch.Tensor) or points.ndim != 2 or points.shape[1] < 3:
        shape = tuple(points.shape) if hasattr(points, "shape") else type(points).__name__
        raise ValueError(f"points must have shape (N, >=3) [x, y, z, ...], got {shape}")
    boxes = _check_box_list(boxes, "boxes")
    dtype = torch.promote_types(points.dtype, boxes.dtype)
    xyz = points[:, :3].to(dtype=dtype, device=boxes.device)
    boxes = boxes.to(dtype)
    rel = xyz[None, :, :] - boxes[:, None, :3]  # (M, N, 3)
    cos, sin = torch.cos(boxes[:, 6:7]), torch.sin(boxes[:, 6:7])
    along_l = rel[..., 0] * cos + rel[..., 1] * sin
    along_w = -rel[..., 0] * sin + rel[..., 1] * cos
    return (
        (along_l.abs() <= boxes[:, 4:5] / 2)
        & (along_w.abs() <= boxes[:, 3:4] / 2)
        & (rel[..., 2].abs() <= boxes[:, 5:6] / 2)
    )
