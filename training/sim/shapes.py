"""Objects as composite primitives: class-typical sizes (nuScenes statistics) and shapes.

Every part lies inside the object's annotated box (local frame: x along the length / heading, y
along the width, z up, origin at the box centre), and the parts together reach within ``MARGIN_M``
of all its faces (``GROUND_GAP_M`` of the ground, the box bottom): the annotation is a tight box around the
geometry, with the few centimetres of slack real annotators leave, so that range noise does not
push surface points out of it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from training.sim import materials as M
from training.sim.raycast import BOX, CYLINDER, ELLIPSOID

# category -> (mean (w, l, h), std (w, l, h)): nuScenes annotation statistics (rounded).
SIZE_STATS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "vehicle.car": ((1.95, 4.62, 1.73), (0.12, 0.32, 0.16)),
    "vehicle.truck": ((2.45, 6.6, 2.8), (0.22, 1.3, 0.45)),
    "vehicle.bus.rigid": ((2.94, 11.2, 3.45), (0.1, 1.0, 0.2)),
    "vehicle.bus.bendy": ((2.95, 17.0, 3.4), (0.08, 0.8, 0.15)),
    "vehicle.trailer": ((2.8, 10.5, 3.7), (0.15, 2.0, 0.3)),
    "vehicle.construction": ((2.75, 6.2, 3.2), (0.3, 1.0, 0.4)),
    "vehicle.motorcycle": ((0.77, 2.11, 1.47), (0.08, 0.15, 0.1)),
    "vehicle.bicycle": ((0.6, 1.72, 1.28), (0.06, 0.1, 0.1)),
    "human.pedestrian.adult": ((0.67, 0.73, 1.76), (0.07, 0.1, 0.09)),
    "human.pedestrian.child": ((0.52, 0.52, 1.25), (0.05, 0.06, 0.1)),
    "human.pedestrian.construction_worker": ((0.7, 0.75, 1.78), (0.07, 0.1, 0.08)),
    "movable_object.trafficcone": ((0.41, 0.41, 0.85), (0.05, 0.05, 0.1)),
    "movable_object.barrier": ((2.4, 0.5, 1.0), (0.3, 0.06, 0.08)),
}
SIZE_LIMITS = (0.3, 2.5)  # sampled sizes stay within [0.3, 2.5] x the mean
MARGIN_M = 0.05           # gap between the geometry and the annotated box (sides and top)
GROUND_GAP_M = 0.03       # and between the ground (the box bottom) and the lowest part

# Plausible colours per category (name, weight); real car colours are mostly achromatic.
COLOUR_WEIGHTS: dict[str, dict[str, float]] = {
    "vehicle.car": {"white": 24, "black": 18, "silver": 14, "grey": 14, "red": 10, "blue": 10, "green": 3,
                    "yellow": 2, "orange": 2, "brown": 3},
    "vehicle.truck": {"white": 30, "red": 12, "blue": 12, "grey": 10, "green": 8, "yellow": 8, "orange": 6,
                      "black": 6, "silver": 6, "brown": 2},
    "vehicle.bus.rigid": {"white": 25, "red": 20, "blue": 18, "yellow": 12, "green": 15, "silver": 10},
    "vehicle.bus.bendy": {"white": 30, "red": 25, "blue": 25, "green": 20},
    "vehicle.trailer": {"white": 40, "silver": 20, "grey": 15, "blue": 10, "red": 10, "brown": 5},
    "vehicle.construction": {"yellow": 55, "orange": 35, "white": 10},
    "vehicle.motorcycle": {"black": 30, "red": 20, "blue": 15, "silver": 15, "white": 10, "green": 5,
                           "orange": 5},
    "vehicle.bicycle": {"black": 25, "red": 18, "blue": 18, "white": 12, "green": 10, "silver": 8,
                        "yellow": 5, "orange": 4},
    "human.pedestrian.adult": {"black": 22, "white": 14, "grey": 12, "blue": 14, "red": 12, "green": 8,
                               "yellow": 6, "brown": 8, "orange": 4},
    "human.pedestrian.child": {"red": 18, "blue": 18, "yellow": 14, "green": 14, "white": 12, "orange": 10,
                               "black": 8, "grey": 6},
    "human.pedestrian.construction_worker": {"orange": 60, "yellow": 40},
    "movable_object.trafficcone": {"orange": 100},
    "movable_object.barrier": {"white": 30, "red": 25, "yellow": 20, "orange": 15, "grey": 10},
}
# Trousers in colours of their own, so that a person's colour is their top's.
TROUSERS_RGB = np.array([(40, 50, 80), (70, 74, 52), (150, 130, 100)], dtype=np.float64)
RIDER_DARK_RGB = np.array((38, 38, 42.0))


@dataclass
class Parts:
    """Primitives of one object in its box frame (arrays over parts)."""

    kind: np.ndarray       # (K,)
    centre: np.ndarray     # (K, 3)
    yaw: np.ndarray        # (K,) relative to the object heading
    half: np.ndarray       # (K, 3)
    material: np.ndarray   # (K, 6)
    rgb: np.ndarray        # (K, 6, 3)


class _Builder:
    def __init__(self, w: float, l: float, h: float):
        self.w, self.l, self.h = w, l, h
        self.rows = []

    def add(self, kind, x0, x1, y0, y1, z0, z1, material, rgb, yaw=0.0):
        """Part spanning [x0, x1] x [y0, y1] x [z0, z1] with z measured from the ground.

        Coordinates are clamped to the box shrunk by MARGIN_M (sides and top).
        """
        hx, hy = self.l / 2 - MARGIN_M, self.w / 2 - MARGIN_M
        x0, x1 = np.clip([x0, x1], -hx, hx)
        y0, y1 = np.clip([y0, y1], -hy, hy)
        z0, z1 = np.clip([z0, z1], GROUND_GAP_M, self.h - MARGIN_M)
        z0, z1 = z0 - self.h / 2, z1 - self.h / 2
        c = ((x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2)
        half = ((x1 - x0) / 2, (y1 - y0) / 2, (z1 - z0) / 2)
        mat = np.broadcast_to(np.asarray(material, dtype=np.int64), (6,)).copy()
        col = np.broadcast_to(np.asarray(rgb, dtype=np.float64).reshape(-1, 3), (6, 3)).copy()
        self.rows.append((kind, c, yaw, half, mat, col))

    def parts(self) -> Parts:
        kind, c, yaw, half, mat, col = zip(*self.rows)
        return Parts(np.array(kind), np.array(c), np.array(yaw), np.array(half), np.stack(mat), np.stack(col))


def _faces(sides, top, front=None, back=None, bottom=None):
    """Per-face values in the order +x (front), -x (back), +y, -y, +z (top), -z (bottom)."""
    front = sides if front is None else front
    back = sides if back is None else back
    bottom = sides if bottom is None else bottom
    return [front, back, sides, sides, top, bottom]


def _car(b: _Builder, rgb):
    w, l, h = b.w, b.l, b.h
    body_top = 0.62 * h
    wheel_r = min(0.33, 0.2 * h)
    for x in (0.31 * l, -0.31 * l):
        b.add(BOX, x - wheel_r, x + wheel_r, -w / 2 + 0.02, w / 2 - 0.02, 0.0, 2 * wheel_r, M.TYRE, M.BASE_RGB[M.TYRE])
    b.add(BOX, -l / 2, l / 2, -w / 2, w / 2, wheel_r * 0.9, body_top,
          _faces(M.PAINT, M.PAINT, front=M.PLATE, back=M.PLATE), rgb)
    glass = M.BASE_RGB[M.GLASS]
    b.add(BOX, -0.36 * l, 0.2 * l, -w / 2 + 0.07, w / 2 - 0.07, body_top, h,
          _faces(M.GLASS, M.PAINT), np.stack(_faces(glass, rgb)))


def _truck(b: _Builder, rgb):
    w, l, h = b.w, b.l, b.h
    wheel_r = 0.45
    for x in (0.33 * l, -0.3 * l):
        b.add(BOX, x - wheel_r, x + wheel_r, -w / 2 + 0.03, w / 2 - 0.03, 0.0, 2 * wheel_r, M.TYRE, M.BASE_RGB[M.TYRE])
    cab_x = l / 2 - min(2.2, 0.3 * l)
    glass = M.BASE_RGB[M.GLASS]
    b.add(BOX, cab_x, l / 2, -w / 2 + 0.05, w / 2 - 0.05, 0.6, 0.5 * h, _faces(M.PAINT, M.PAINT, front=M.PLATE), rgb)
    b.add(BOX, cab_x + 0.1, l / 2, -w / 2 + 0.05, w / 2 - 0.05, 0.5 * h, 0.82 * h,
          _faces(M.PAINT, M.PAINT, front=M.GLASS), np.stack(_faces(rgb, rgb, front=glass)))
    b.add(BOX, -l / 2, cab_x - 0.15, -w / 2, w / 2, 0.8, h, _faces(M.PAINT, M.PAINT, back=M.PLATE), rgb)


def _bus(b: _Builder, rgb):
    w, l, h = b.w, b.l, b.h
    for x in (0.3 * l, -0.28 * l):
        b.add(BOX, x - 0.5, x + 0.5, -w / 2 + 0.05, w / 2 - 0.05, 0.0, 1.0, M.TYRE, M.BASE_RGB[M.TYRE])
    b.add(BOX, -l / 2, l / 2, -w / 2 + 0.02, w / 2 - 0.02, 0.35, h, _faces(M.PAINT, M.PAINT, back=M.PLATE), rgb)
    glass = M.BASE_RGB[M.GLASS]
    b.add(BOX, -l / 2 + 0.4, l / 2 - 0.2, -w / 2, w / 2, 0.55 * h, 0.86 * h, M.GLASS, glass)


def _trailer(b: _Builder, rgb):
    w, l, h = b.w, b.l, b.h
    b.add(BOX, -l / 2 + 0.6, -l / 2 + 2.6, -w / 2 + 0.05, w / 2 - 0.05, 0.0, 1.05, M.TYRE, M.BASE_RGB[M.TYRE])
    b.add(BOX, l / 2 - 2.6, l / 2 - 2.2, -w / 2 + 0.4, w / 2 - 0.4, 0.0, 1.2, M.METAL, M.BASE_RGB[M.METAL])
    b.add(BOX, -l / 2, l / 2, -w / 2, w / 2, 1.1, h, _faces(M.PAINT, M.PAINT, back=M.PLATE), rgb)


def _construction(b: _Builder, rgb):
    w, l, h = b.w, b.l, b.h
    b.add(BOX, -l / 2, 0.25 * l, -w / 2, w / 2, 0.0, 0.9, M.DARK_PLASTIC, M.BASE_RGB[M.DARK_PLASTIC])
    b.add(BOX, -0.45 * l, 0.2 * l, -w / 2 + 0.1, w / 2 - 0.1, 0.9, 0.62 * h, M.PAINT, rgb)
    glass = M.BASE_RGB[M.GLASS]
    b.add(BOX, -0.05 * l, 0.22 * l, -w / 2 + 0.1, 0.05 * w, 0.9, h, _faces(M.GLASS, M.PAINT),
          np.stack(_faces(glass, rgb)))
    b.add(BOX, 0.22 * l, l / 2, 0.1 * w, 0.3 * w, 0.4, 0.8 * h, M.PAINT, rgb)  # boom / bucket arm


def _two_wheeler(b: _Builder, rgb, rider: bool, frame_half_w: float, tyre_r: float, frame_z: tuple):
    w, l, h = b.w, b.l, b.h
    for x in (l / 2 - tyre_r, -l / 2 + tyre_r):
        b.add(BOX, x - tyre_r, x + tyre_r, -0.04, 0.04, 0.0, 2 * tyre_r, M.TYRE, M.BASE_RGB[M.TYRE])
    b.add(BOX, -0.3 * l, 0.3 * l, -frame_half_w, frame_half_w, frame_z[0], frame_z[1], M.PAINT, rgb)
    if rider:
        b.add(BOX, -0.2 * l, 0.05 * l, -w / 2, w / 2, frame_z[1], h - 0.26, M.CLOTH, rgb)
        b.add(ELLIPSOID, -0.08 * l - 0.11, -0.08 * l + 0.11, -0.11, 0.11, h - 0.26, h, M.SKIN, M.BASE_RGB[M.SKIN])
    else:  # handlebar post so the frame reaches the box top
        b.add(BOX, 0.25 * l, 0.3 * l, -w / 2, w / 2, frame_z[1], h, M.METAL, M.BASE_RGB[M.METAL])


def _pedestrian(b: _Builder, rgb, trousers):
    w, l, h = b.w, b.l, b.h
    hip, shoulder = 0.48 * h, 0.84 * h
    b.add(BOX, -l / 2, l / 2, -0.3 * w, 0.3 * w, 0.0, hip, M.CLOTH, trousers)       # legs (stride = l)
    b.add(BOX, -0.22 * l, 0.22 * l, -w / 2, w / 2, hip, shoulder, M.CLOTH, rgb)     # torso and arms
    head = (h - shoulder) / 2
    b.add(ELLIPSOID, -head * 0.85, head * 0.85, -head * 0.8, head * 0.8, shoulder, h, M.SKIN, M.BASE_RGB[M.SKIN])


def _cone(b: _Builder, rgb):
    w, l, h = b.w, b.l, b.h
    b.add(BOX, -l / 2, l / 2, -w / 2, w / 2, 0.0, 0.04, M.DARK_PLASTIC, M.BASE_RGB[M.DARK_PLASTIC])
    b.add(CYLINDER, -0.14, 0.14, -0.14, 0.14, 0.04, h, M.CONE_PLASTIC, rgb)
    b.add(CYLINDER, -0.145, 0.145, -0.145, 0.145, 0.55 * h, 0.72 * h, M.RETRO, M.BASE_RGB[M.RETRO])


def _barrier(b: _Builder, rgb):
    w, l, h = b.w, b.l, b.h
    for y in (w / 2 - 0.15, -w / 2 + 0.15):
        b.add(BOX, -l / 2, l / 2, y - 0.12, y + 0.12, 0.0, 0.5 * h, M.DARK_PLASTIC, M.BASE_RGB[M.DARK_PLASTIC])
    b.add(BOX, -0.08, 0.08, -w / 2, w / 2, 0.45 * h, h, M.BARRIER_PLASTIC, rgb)


def sample_size(category: str, rng: np.random.Generator) -> tuple[float, float, float]:
    mean, std = SIZE_STATS[category]
    size = np.asarray(mean) + rng.normal(size=3) * np.asarray(std)
    size = np.clip(size, np.asarray(mean) * SIZE_LIMITS[0], np.asarray(mean) * SIZE_LIMITS[1])
    return tuple(float(round(v, 3)) for v in size)


def sample_colour(category: str, rng: np.random.Generator) -> str:
    names, weights = zip(*COLOUR_WEIGHTS[category].items())
    p = np.asarray(weights, dtype=np.float64)
    return names[int(rng.choice(len(names), p=p / p.sum()))]


def build_parts(category: str, size, colour: str, rng: np.random.Generator, rider: bool = False) -> Parts:
    """The primitives of one object of this category, size (w, l, h) and colour name."""
    w, l, h = size
    rgb = np.asarray(M.COLOURS[colour], dtype=np.float64)
    b = _Builder(w, l, h)
    if category == "vehicle.car":
        _car(b, rgb)
    elif category == "vehicle.truck":
        _truck(b, rgb)
    elif category.startswith("vehicle.bus"):
        _bus(b, rgb)
    elif category == "vehicle.trailer":
        _trailer(b, rgb)
    elif category == "vehicle.construction":
        _construction(b, rgb)
    elif category == "vehicle.motorcycle":
        _two_wheeler(b, rgb, rider, frame_half_w=0.18, tyre_r=0.32, frame_z=(0.3, 0.85))
    elif category == "vehicle.bicycle":
        _two_wheeler(b, rgb, rider, frame_half_w=0.04, tyre_r=0.34, frame_z=(0.45, 0.8))
    elif category.startswith("human.pedestrian"):
        _pedestrian(b, rgb, TROUSERS_RGB[rng.integers(len(TROUSERS_RGB))])
    elif category == "movable_object.trafficcone":
        _cone(b, rgb)
    elif category == "movable_object.barrier":
        _barrier(b, rgb)
    else:
        raise ValueError(f"the simulator has no shape for category {category!r}")
    return b.parts()
