"""Scene layout: a road through a town, the ego's drive along it, the objects and the clutter.

The road is a circular arc (or a straight line) with analytic road coordinates ``(s, d)``: ``s``
along the centre line, ``d`` to its left. Lanes, bike lane, parking lanes, curbs and sidewalks are
bands of ``d``; the driving side follows the location (Boston drives on the right, Singapore on the
left). Objects live on *lines* (a lane, a parking lane, a sidewalk strip): everything on a line
moves at the line's speed, so objects placed without overlap never collide, the ego included.

Times are seconds from the scene start; the writer adds the log's absolute timestamp.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional

import numpy as np
from pyquaternion import Quaternion

from training.sim import materials as M
from training.sim.calibration import KEYFRAME_PERIOD_S
from training.sim.raycast import BOX, CYLINDER, ELLIPSOID, Primitives
from training.sim.shapes import build_parts, sample_colour, sample_size

LOCATIONS = {  # location -> (vehicle, UTC offset string, drives on the left)
    "boston-seaport": ("n008", "-0400", False),
    "singapore-onenorth": ("n015", "+0800", True),
    "singapore-queenstown": ("n015", "+0800", True),
    "singapore-hollandvillage": ("n015", "+0800", True),
}
ANNOTATION_RADIUS_M = 60.0       # objects within this distance of the ego are annotated in a sample
# The ego car (a Renault Zoe) in its own frame (origin at the rear axle): lower body and cabin as
# (x, y, z) ranges in metres. The LiDAR sits on a rack ~0.3 m above the cabin roof.
EGO_BODY = (((-0.95, 3.15), (-0.88, 0.88), (0.0, 1.0)),
            ((0.15, 1.75), (-0.72, 0.72), (1.0, 1.52)))
WORLD_MIN_XY = 60.0              # global coordinates stay positive (the map masks start at 0)


@dataclass
class Road:
    origin: np.ndarray            # (2,) centre line at s = 0
    heading0: float
    curvature: float              # 1/m, + turns left
    ego_side: int                 # sign of d of the ego's lanes: -1 drives on the right, +1 on the left
    lane_width: float
    n_ego_lanes: int
    n_oncoming_lanes: int
    bike_lane: bool               # on the ego side, outside the ego lanes
    parking: tuple[bool, bool]    # (ego side, far side)
    sidewalk: tuple[float, float]  # widths (ego side, far side)
    yellow_centre: bool
    crosswalk_s: Optional[float]

    # ---- geometry ----------------------------------------------------------------------------
    def heading(self, s):
        return self.heading0 + self.curvature * np.asarray(s, dtype=np.float64)

    def point(self, s, d):
        s = np.asarray(s, dtype=np.float64)
        d = np.asarray(d, dtype=np.float64)
        th0, k = self.heading0, self.curvature
        if abs(k) < 1e-9:
            cx = self.origin[0] + s * math.cos(th0)
            cy = self.origin[1] + s * math.sin(th0)
        else:
            th = th0 + k * s
            cx = self.origin[0] + (np.sin(th) - math.sin(th0)) / k
            cy = self.origin[1] - (np.cos(th) - math.cos(th0)) / k
        th = self.heading(s)
        return np.stack([cx - d * np.sin(th), cy + d * np.cos(th)], axis=-1)

    def to_road(self, x, y):
        """Global (x, y) -> road coordinates (s, d), vectorised."""
        k = self.curvature
        if abs(k) < 1e-9:
            rx, ry = x - self.origin[0], y - self.origin[1]
            c, s_ = math.cos(self.heading0), math.sin(self.heading0)
            return rx * c + ry * s_, -rx * s_ + ry * c
        r_signed = 1.0 / k
        centre = self.origin + r_signed * np.array([-math.sin(self.heading0), math.cos(self.heading0)])
        vx, vy = centre[0] - x, centre[1] - y
        dist = np.hypot(vx, vy)
        # (centre - p) = (R - d) n(s), with R - d of the sign of R.
        nx, ny = np.sign(r_signed) * vx / dist, np.sign(r_signed) * vy / dist
        th = np.arctan2(-nx, ny)
        ds = np.mod(th - self.heading0 + math.pi, 2 * math.pi) - math.pi
        return ds / k, r_signed - np.sign(r_signed) * dist

    # ---- lateral layout ----------------------------------------------------------------------
    def bands(self, side: int) -> dict[str, tuple[float, float]]:
        """Named |d| ranges on one side (side = +1 ego side, -1 far side)."""
        ego = side > 0
        w = self.lane_width
        out = {}
        edge = (self.n_ego_lanes if ego else self.n_oncoming_lanes) * w
        out["lanes"] = (0.0, edge)
        if ego and self.bike_lane:
            out["bike"] = (edge, edge + 1.6)
            edge += 1.6
        if self.parking[0 if ego else 1]:
            out["parking"] = (edge, edge + 2.4)
            edge += 2.4
        out["curb"] = (edge, edge + 0.25)
        edge += 0.25
        walk = self.sidewalk[0 if ego else 1]
        out["sidewalk"] = (edge, edge + walk)
        out["beyond"] = (edge + walk, edge + walk + 60.0)
        return out

    def signed(self, side: int, magnitude):
        """|d| on a side -> signed d."""
        return self.ego_side * side * np.asarray(magnitude)

    def ground_material(self, s: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Material of the ground at road coordinates (lane paint, asphalt, curb, sidewalk, verge)."""
        mat = np.full(s.shape, M.GRASS, dtype=np.int64)
        side = np.where(d * self.ego_side >= 0, 1, -1)
        a = np.abs(d)
        for sd in (1, -1):
            on = side == sd
            b = self.bands(sd)
            road_end = b["curb"][0]
            mat[on & (a < road_end)] = M.ASPHALT
            mat[on & (a >= b["curb"][0]) & (a < b["curb"][1])] = M.CURB
            mat[on & (a >= b["sidewalk"][0]) & (a < b["sidewalk"][1])] = M.SIDEWALK
            lanes_end = b["lanes"][1]
            n = self.n_ego_lanes if sd > 0 else self.n_oncoming_lanes
            for i in range(1, n):  # dashed lines between lanes of one direction
                dashed = (np.abs(a - i * self.lane_width) < 0.075) & (np.mod(s, 9.0) < 3.0)
                mat[on & dashed] = M.LANE_PAINT
            mat[on & (np.abs(a - (lanes_end - 0.12)) < 0.075)] = M.LANE_PAINT  # edge line
            if "bike" in b:
                mat[on & (np.abs(a - (b["bike"][1] - 0.1)) < 0.075)] = M.LANE_PAINT
        centre = np.abs(d) < 0.2
        if self.yellow_centre:
            mat[centre & (np.abs(np.abs(d) - 0.12) < 0.06)] = M.LANE_PAINT
        else:
            mat[(np.abs(d) < 0.075) & (np.mod(s, 6.0) < 3.0)] = M.LANE_PAINT
        if self.crosswalk_s is not None:
            road_half = np.where(side > 0, self.bands(1)["curb"][0], self.bands(-1)["curb"][0])
            zebra = (np.abs(s - self.crosswalk_s) < 2.0) & (a < road_half - 0.3) & (np.mod(d, 1.2) < 0.6)
            mat[zebra] = M.LANE_PAINT
        return mat

    def ground_rgb(self, s, d, mat):
        rgb = M.BASE_RGB[mat].copy()
        if self.yellow_centre:
            rgb[(mat == M.LANE_PAINT) & (np.abs(d) < 0.2)] = M.YELLOW_LINE_RGB
        return rgb


@dataclass
class Line:
    """A strip at constant d on which objects move together (speed in centre-line s per second)."""

    name: str
    d: float
    speed: float
    heading_offset: float          # 0: facing +s, pi: facing -s
    occupied: list = field(default_factory=list)

    def free(self, s: float, half_len: float, gap: float) -> bool:
        return all(s + half_len + gap <= a or s - half_len - gap >= b for a, b in self.occupied)

    def take(self, s: float, half_len: float):
        self.occupied.append((s - half_len, s + half_len))


@dataclass
class SimObject:
    """An annotated object: nuScenes category, colour, size (w, l, h) and its motion on a line."""

    index: int
    category: str
    colour: str
    size: tuple[float, float, float]
    line: Line
    s0: float                      # position on the line at t = 0
    yaw_jitter: float
    d_jitter: float
    attribute: Optional[str]
    parts: object = None

    @property
    def moving(self) -> bool:
        return abs(self.line.speed) > 1e-3

    def pose(self, road: Road, t: float):
        """Box centre (3,), yaw and velocity (3,) in the global frame at time t."""
        def at(tt):
            s = self.s0 + self.line.speed * tt
            xy = road.point(s, self.line.d + self.d_jitter)
            return xy, float(road.heading(s)) + self.line.heading_offset + self.yaw_jitter

        xy, yaw = at(t)
        if self.moving:
            xa, _ = at(t - 0.01)
            xb, _ = at(t + 0.01)
            vel = np.array([*(xb - xa) / 0.02, 0.0])
        else:
            vel = np.zeros(3)
        return np.array([xy[0], xy[1], self.size[2] / 2]), yaw, vel


@dataclass
class Scene:
    road: Road
    objects: list[SimObject]
    clutter: Primitives
    ego_speed: float
    ego_lane_d: float
    ego_s0: float
    wiggle: tuple[float, float, float]    # lateral wiggle amplitude (m), angular frequency, phase
    tilt: tuple[float, float, float, float]  # pitch / roll amplitudes (rad) and phases
    keyframe_times: np.ndarray
    location: str
    description: str

    # ---- ego -----------------------------------------------------------------------------------
    def ego_state(self, t):
        """Ego (x, y, yaw, pitch, roll) at time(s) t."""
        t = np.asarray(t, dtype=np.float64)
        amp, omega, phase = self.wiggle
        s = self.ego_s0 + self.ego_speed * t
        d = self.ego_lane_d + amp * np.sin(omega * t + phase)
        xy = self.road.point(s, d)
        dd = amp * omega * np.cos(omega * t + phase)
        ds = max(self.ego_speed, 1e-3) * (1.0 - self.road.curvature * d)
        yaw = self.road.heading(s) + (np.arctan2(dd, ds) if self.ego_speed > 0.5 else 0.0 * t)
        pa, ra, pp, rp = self.tilt
        pitch = pa * np.sin(1.3 * t + pp)
        roll = ra * np.sin(0.9 * t + rp)
        return xy[..., 0], xy[..., 1], yaw, pitch, roll

    def ego_pose(self, t: float) -> tuple[np.ndarray, Quaternion]:
        x, y, yaw, pitch, roll = (float(v) for v in self.ego_state(t))
        q = (Quaternion(axis=[0, 0, 1], angle=yaw) * Quaternion(axis=[0, 1, 0], angle=pitch)
             * Quaternion(axis=[1, 0, 0], angle=roll))
        return np.array([x, y, 0.0]), q

    def ego_matrix(self, t) -> np.ndarray:
        """ego -> global 4x4 at time(s) t: (4, 4) or (T, 4, 4)."""
        x, y, yaw, pitch, roll = self.ego_state(t)
        cy, sy = np.cos(yaw), np.sin(yaw)
        cp, sp = np.cos(pitch), np.sin(pitch)
        cr, sr = np.cos(roll), np.sin(roll)
        r = np.stack([
            np.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
            np.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1),
            np.stack([-sp, cp * sr, cp * cr], -1),
        ], -2)
        m = np.zeros(r.shape[:-2] + (4, 4))
        m[..., :3, :3] = r
        m[..., 0, 3] = x
        m[..., 1, 3] = y
        m[..., 3, 3] = 1.0
        return m

    # ---- objects -------------------------------------------------------------------------------
    def object_primitives(self, t: float, objects: Optional[list] = None) -> Primitives:
        """Primitives of the objects at time t (velocities for the LiDAR's intra-sweep motion)."""
        rows = []
        for obj in self.objects if objects is None else objects:
            centre, yaw, vel = obj.pose(self.road, t)
            p = obj.parts
            c, s = math.cos(yaw), math.sin(yaw)
            world = np.stack([centre[0] + c * p.centre[:, 0] - s * p.centre[:, 1],
                              centre[1] + s * p.centre[:, 0] + c * p.centre[:, 1],
                              centre[2] + p.centre[:, 2]], 1)
            k = len(p.kind)
            rows.append(Primitives(p.kind, world, yaw + p.yaw, p.half, np.tile(vel, (k, 1)), p.material,
                                   p.rgb, np.full(k, obj.index), t_ref=t))
        prims = Primitives.concat(rows)
        prims.t_ref = t
        return prims

    def annotations(self, t: float, radius: float = ANNOTATION_RADIUS_M) -> list[tuple[SimObject, np.ndarray, float]]:
        """(object, centre, yaw) of the objects within ``radius`` of the ego at time t."""
        ex, ey = (float(v) for v in self.ego_state(t)[:2])
        out = []
        for obj in self.objects:
            centre, yaw, _ = obj.pose(self.road, t)
            if math.hypot(centre[0] - ex, centre[1] - ey) <= radius:
                out.append((obj, centre, yaw))
        return out


# ------------------------------------------------------------------------------------------------
# Generation
# ------------------------------------------------------------------------------------------------

def _clutter_prims(rows) -> Primitives:
    if not rows:
        return Primitives.empty()
    kind, centre, yaw, half, mat, rgb = zip(*rows)
    n = len(kind)
    return Primitives(np.array(kind), np.array(centre, dtype=np.float64), np.array(yaw, dtype=np.float64),
                      np.array(half, dtype=np.float64), np.zeros((n, 3)),
                      np.stack([np.broadcast_to(np.asarray(m), (6,)) for m in mat]).astype(np.int64),
                      np.stack([np.broadcast_to(np.asarray(c, dtype=np.float64).reshape(-1, 3), (6, 3)) for c in rgb]),
                      np.full(n, -1))


class _Placer:
    """Places objects on lines without overlap (in line coordinates at t = 0)."""

    def __init__(self, rng: np.random.Generator, road: Road, s_lo: float, s_hi: float, t_mid: float):
        self.rng, self.road, self.s_lo, self.s_hi, self.t_mid = rng, road, s_lo, s_hi, t_mid
        self.objects: list[SimObject] = []

    def add(self, category: str, line: Line, s_mid: Optional[float] = None, gap: float = 0.6,
            colour: Optional[str] = None, attribute: Optional[str] = None, rider: bool = False,
            yaw_jitter: float = 0.0, d_jitter: float = 0.0, tries: int = 12, size=None) -> Optional[SimObject]:
        """Put one object on the line; ``s_mid`` is where it should be at mid-scene (random if None)."""
        rng = self.rng
        size = size or sample_size(category, rng)
        if category in ("vehicle.bicycle", "vehicle.motorcycle") and not rider:
            size = (size[0], size[1], round(min(size[2], 1.12 if category == "vehicle.bicycle" else 1.2), 3))
        half_len = size[1] / 2 if category != "movable_object.barrier" else size[0] / 2
        for _ in range(tries if s_mid is None else 1):
            sm = rng.uniform(self.s_lo, self.s_hi) if s_mid is None else s_mid
            s0 = sm - line.speed * self.t_mid
            if line.free(s0, half_len, gap):
                line.take(s0, half_len)
                colour = colour or sample_colour(category, rng)
                obj = SimObject(len(self.objects), category, colour, size, line, s0, yaw_jitter, d_jitter,
                                attribute)
                obj.parts = build_parts(category, size, colour, rng, rider=rider)
                self.objects.append(obj)
                return obj
        return None


def _moving_attribute(line: Line) -> str:
    return "vehicle.moving" if abs(line.speed) > 1e-3 else "vehicle.stopped"


def _traffic_category(rng) -> str:
    return str(rng.choice(["vehicle.car", "vehicle.truck", "vehicle.bus.rigid", "vehicle.motorcycle"],
                          p=[0.74, 0.14, 0.05, 0.07]))


def _parked_category(rng) -> str:
    return str(rng.choice(["vehicle.car", "vehicle.truck", "vehicle.trailer", "vehicle.motorcycle"],
                          p=[0.78, 0.11, 0.05, 0.06]))


def generate_scene(rng: np.random.Generator, n_samples: int) -> Scene:
    """A random street scene with ``n_samples`` keyframes at 2 Hz."""
    location = str(rng.choice(list(LOCATIONS), p=[0.5, 0.2, 0.15, 0.15]))
    left_hand = LOCATIONS[location][2]
    two_lanes = rng.random() < 0.45
    road = Road(
        origin=np.zeros(2),  # set below, once the extent is known
        heading0=float(rng.uniform(-math.pi, math.pi)),
        curvature=0.0 if rng.random() < 0.3 else float(rng.choice([-1, 1]) / rng.uniform(70.0, 250.0)),
        ego_side=1 if left_hand else -1,
        lane_width=float(rng.uniform(3.1, 3.6)),
        n_ego_lanes=2 if two_lanes else 1,
        n_oncoming_lanes=int(rng.choice([1, 2], p=[0.6, 0.4])) if two_lanes else 1,
        bike_lane=bool(rng.random() < 0.35),
        parking=(bool(rng.random() < 0.75), bool(rng.random() < 0.6)),
        sidewalk=(float(rng.uniform(3.0, 5.0)), float(rng.uniform(3.0, 5.0))),
        yellow_centre=not left_hand,
        crosswalk_s=None,
    )
    r = rng.random()
    ego_speed = 0.0 if r < 0.12 else float(rng.uniform(1.5, 5.0) if r < 0.35 else rng.uniform(5.0, 10.0))
    duration = (n_samples - 1) * KEYFRAME_PERIOD_S + 0.1
    t_mid = duration / 2
    ego_lane = int(rng.integers(road.n_ego_lanes))
    ego_lane_d = float(road.signed(1, (ego_lane + 0.5) * road.lane_width))
    ego_s0 = 0.0
    s_lo = ego_s0 - 15.0  # mostly ahead: the objects of interest are in front of the camera
    s_hi = ego_s0 + ego_speed * duration + 75.0
    if rng.random() < 0.35:
        road.crosswalk_s = float(rng.uniform(ego_s0 + 15.0, s_hi - 20.0))
    # Place the road in the world so that every global coordinate is positive (map masks start at 0).
    probe = road.point(np.linspace(s_lo - 80, s_hi + 80, 60), np.zeros(60))
    lo = probe.min(0)
    road.origin = np.array([WORLD_MIN_XY + 80.0 - lo[0] + rng.uniform(0, 300.0),
                            WORLD_MIN_XY + 80.0 - lo[1] + rng.uniform(0, 300.0)])

    lines = _make_lines(rng, road, ego_lane, ego_speed)
    ego_line = lines[f"lane{ego_lane}"]
    ego_line.take(ego_s0 + 1.1, 2.6)  # the ego itself (its box is ~4.1 m long, origin at the rear axle)
    trees = {side: rng.random() < 0.7 for side in (1, -1)}
    clutter = _generate_clutter(rng, road, s_lo - 40.0, s_hi + 40.0, lines, trees)
    placer = _Placer(rng, road, s_lo, s_hi, t_mid)
    _place_traffic(rng, placer, lines, ego_line, ego_s0 + ego_speed * t_mid)
    _place_curbside(rng, placer, road, lines, s_lo, s_hi)
    if any(road.parking) and rng.random() < 0.5:
        _place_construction_zone(rng, placer, road, lines, ego_s0 + 5.0, s_hi - 35.0)
    for i, obj in enumerate(placer.objects):
        obj.index = i

    times = np.arange(n_samples) * KEYFRAME_PERIOD_S + rng.uniform(0.0, 0.004, n_samples)
    desc = _describe(road, placer.objects, ego_speed)
    return Scene(road, placer.objects, clutter, ego_speed, ego_lane_d, ego_s0,
                 (float(rng.uniform(0.0, 0.15)), float(rng.uniform(0.3, 0.9)), float(rng.uniform(0, 6.28))),
                 (float(rng.uniform(0.0, 0.004)), float(rng.uniform(0.0, 0.003)), float(rng.uniform(0, 6.28)),
                  float(rng.uniform(0, 6.28))),
                 times, location, desc)


def _make_lines(rng, road: Road, ego_lane: int, ego_speed: float) -> dict[str, Line]:
    """Traffic lanes (with their speeds), parking lanes, the bike lane and the sidewalk strips."""
    lines: dict[str, Line] = {}
    w = road.lane_width
    for i in range(road.n_ego_lanes):
        speed = ego_speed if i == ego_lane else max(0.0, ego_speed + float(rng.uniform(-3.0, 4.0)))
        if ego_speed == 0.0 and i != ego_lane and rng.random() < 0.5:
            speed = float(rng.uniform(3.0, 9.0))
        lines[f"lane{i}"] = Line(f"lane{i}", float(road.signed(1, (i + 0.5) * w)), speed, 0.0)
    for i in range(road.n_oncoming_lanes):
        speed = -float(rng.uniform(4.0, 11.0)) if rng.random() < 0.85 else 0.0
        lines[f"oncoming{i}"] = Line(f"oncoming{i}", float(road.signed(-1, (i + 0.5) * w)), speed, math.pi)
    for side in (1, -1):
        b = road.bands(side)
        heading = 0.0 if side > 0 else math.pi
        if "parking" in b:
            lines[f"parking{side}"] = Line(f"parking{side}", float(road.signed(side, sum(b["parking"]) / 2)), 0.0,
                                           heading)
        if "bike" in b:
            lines["bike"] = Line("bike", float(road.signed(side, sum(b["bike"]) / 2)), float(rng.uniform(3.0, 6.0)),
                                 heading)
        sw0, sw1 = b["sidewalk"]
        walk = float(rng.uniform(1.0, 1.6))
        # Strips across the sidewalk: curb furniture (lights, signs, parked bikes, people waiting),
        # then walking one way and the other.
        lines[f"curbside{side}"] = Line(f"curbside{side}", float(road.signed(side, sw0 + 0.45)), 0.0, heading)
        lines[f"walk_in{side}"] = Line(f"walk_in{side}", float(road.signed(side, sw0 + 1.35)), walk, 0.0)
        lines[f"walk_out{side}"] = Line(f"walk_out{side}", float(road.signed(side, sw1 - 0.65)), -walk, math.pi)
    return lines


def _place_traffic(rng, placer: _Placer, lines: dict, ego_line: Line, ego_s_mid: float):
    for name, line in lines.items():
        if not (name.startswith("lane") or name.startswith("oncoming")):
            continue
        mean = 2.6 if name.startswith("oncoming") else 3.2
        n = int(rng.integers(0, 3)) if line is ego_line else int(rng.poisson(mean))
        for _ in range(n):
            cat = _traffic_category(rng)
            if cat == "vehicle.bus.rigid" and rng.random() < 0.15:
                cat = "vehicle.bus.bendy"
            attribute = "cycle.with_rider" if cat == "vehicle.motorcycle" else _moving_attribute(line)
            gap = 4.0 + abs(line.speed) * 0.8
            s_mid = ego_s_mid + float(rng.uniform(10.0, 45.0)) if line is ego_line else None
            placer.add(cat, line, s_mid=s_mid, gap=gap, attribute=attribute, rider=True)


def _place_curbside(rng, placer: _Placer, road: Road, lines: dict, s_lo: float, s_hi: float):
    """Parked vehicles, a bus at its stop, cyclists, pedestrians, parked bikes, curb barriers."""
    for side in (1, -1):
        park = lines.get(f"parking{side}")
        if park is not None:
            fill = float(rng.uniform(0.3, 0.7))
            for _ in range(int((s_hi - s_lo) / 6.5 * fill)):
                cat = _parked_category(rng)
                attribute = "cycle.without_rider" if cat == "vehicle.motorcycle" else "vehicle.parked"
                placer.add(cat, park, gap=float(rng.uniform(0.6, 2.0)), attribute=attribute,
                           yaw_jitter=float(rng.normal(0, 0.03)), d_jitter=float(rng.normal(0, 0.1)))
            if rng.random() < 0.3:
                placer.add("vehicle.bus.rigid", park, gap=1.0, attribute="vehicle.stopped")
        if side > 0 and "bike" in lines:
            for _ in range(int(rng.integers(0, 4))):
                placer.add("vehicle.bicycle", lines["bike"], gap=2.0, attribute="cycle.with_rider", rider=True)
        curb = lines[f"curbside{side}"]
        for _ in range(int(rng.poisson(7.0))):
            cat = "human.pedestrian.child" if rng.random() < 0.08 else "human.pedestrian.adult"
            r = rng.random()
            if r < 0.38:
                placer.add(cat, lines[f"walk_in{side}"], gap=0.8, attribute="pedestrian.moving")
            elif r < 0.76:
                placer.add(cat, lines[f"walk_out{side}"], gap=0.8, attribute="pedestrian.moving")
            else:
                placer.add(cat, curb, gap=0.4, attribute="pedestrian.standing",
                           yaw_jitter=float(rng.uniform(-math.pi, math.pi)))
        for _ in range(int(rng.poisson(0.8))):
            placer.add("vehicle.bicycle", curb, gap=0.4, attribute="cycle.without_rider",
                       yaw_jitter=float(rng.normal(0, 0.08)))
        if rng.random() < 0.15:  # pedestrian barriers along the curb
            s_mid = float(rng.uniform(s_lo + 10, s_hi - 10))
            for k in range(int(rng.integers(2, 5))):
                placer.add("movable_object.barrier", curb, s_mid=s_mid + k * 2.7, gap=0.05, yaw_jitter=math.pi / 2)


def _place_construction_zone(rng, placer: _Placer, road: Road, lines: dict, s_min: float, s_max: float):
    """Cones along a closed stretch of a parking lane, barriers at its ends, a machine and workers."""
    sides = [side for side in (1, -1) if f"parking{side}" in lines]
    side = int(rng.choice(sides))
    park = lines[f"parking{side}"]
    band = road.bands(side)["parking"]
    start = float(rng.uniform(s_min, max(s_min + 1.0, s_max)))
    length = float(rng.uniform(14.0, 28.0))
    lo, hi = start - 3.0, start + length + 3.0
    placer.objects = [o for o in placer.objects if not (o.line is park and lo < o.s0 < hi)]
    park.occupied = [(a, c) for a, c in park.occupied if c < lo or a > hi]
    edge = Line("zone_edge", float(road.signed(side, band[0] + 0.3)), 0.0, 0.0)
    lines["zone_edge"] = edge
    for s in np.arange(start, start + length, float(rng.uniform(2.5, 4.0))):
        placer.add("movable_object.trafficcone", edge, s_mid=float(s), gap=0.05)
    for s in (start - 1.0, start + length + 1.0):
        placer.add("movable_object.barrier", park, s_mid=s, gap=0.05,
                   colour=str(rng.choice(["orange", "white", "red"])))
    placer.add("vehicle.construction", park, s_mid=start + length * float(rng.uniform(0.3, 0.7)), gap=0.3,
               attribute="vehicle.parked")
    for _ in range(int(rng.integers(1, 3))):
        placer.add("human.pedestrian.construction_worker", park,
                   s_mid=start + length * float(rng.uniform(0.05, 0.95)), gap=0.3,
                   attribute="pedestrian.standing", yaw_jitter=float(rng.uniform(-math.pi, math.pi)))


def _describe(road: Road, objects: list, ego_speed: float) -> str:
    parts = ["Sim", "two lanes each way" if road.n_ego_lanes == 2 else "one lane each way"]
    if road.curvature:
        parts.append("curve")
    if any(o.category == "vehicle.construction" for o in objects):
        parts.append("construction zone")
    if road.crosswalk_s is not None:
        parts.append("crosswalk")
    parts.append("ego stopped" if ego_speed == 0 else f"ego {ego_speed:.0f} m/s")
    return ", ".join(parts)


def _generate_clutter(rng: np.random.Generator, road: Road, s_lo: float, s_hi: float, lines: dict,
                      trees: dict) -> Primitives:
    """Buildings, walls, trees, bushes, street lights and signs along both sides.

    Curb furniture reserves its place on the curbside strip so that objects placed later keep clear.
    """
    rows = []

    def at(s, d):
        xy = road.point(s, d)
        return float(xy[0]), float(xy[1]), float(road.heading(s))

    for side in (1, -1):
        b = road.bands(side)
        sw0, sw1 = b["sidewalk"]
        curb = lines[f"curbside{side}"]
        kind = rng.choice(["buildings", "wall", "park"], p=[0.65, 0.15, 0.2])
        min_setback = 3.2 if trees[side] else 0.4
        s = s_lo
        while s < s_hi:  # buildings / walls / gaps, block by block
            length = float(rng.uniform(8.0, 28.0))
            if kind == "park" or rng.random() < 0.1:
                s += length
                continue
            setback = min_setback + float(rng.uniform(0.0, 4.0))
            rgb = M.FACADE_RGB[rng.integers(len(M.FACADE_RGB))]
            if kind == "wall":
                depth, height, mat = 0.3, float(rng.uniform(1.2, 2.6)), M.CONCRETE
            else:
                depth, height = float(rng.uniform(8.0, 18.0)), float(rng.uniform(6.0, 30.0))
                mat = int(rng.choice([M.CONCRETE, M.BRICK_FACADE]))
            x, y, th = at(s + length / 2, float(road.signed(side, sw1 + setback + depth / 2)))
            rows.append((BOX, (x, y, height / 2), th, (length / 2, depth / 2, height / 2),
                         [mat, mat, mat, mat, M.CONCRETE, mat], rgb))
            s += length + float(rng.uniform(0.0, 6.0))
        if trees[side]:  # a row of trees just beyond the sidewalk
            spacing = float(rng.uniform(7.0, 14.0))
            s = s_lo + float(rng.uniform(0, 6))
            while s < s_hi:
                x, y, _ = at(s, float(road.signed(side, sw1 + 0.8)))
                trunk_h = float(rng.uniform(2.3, 3.2))
                crown = float(rng.uniform(1.3, 2.3))
                rows.append((CYLINDER, (x, y, trunk_h / 2), 0.0, (0.15, 0.15, trunk_h / 2), M.BARK,
                             M.BASE_RGB[M.BARK]))
                rows.append((ELLIPSOID, (x, y, trunk_h + crown * 0.8), 0.0, (crown, crown, crown * 0.9), M.FOLIAGE,
                             M.BASE_RGB[M.FOLIAGE] * float(rng.uniform(0.8, 1.2))))
                s += spacing * float(rng.uniform(0.8, 1.2))
        if kind == "park":
            for _ in range(int(rng.integers(3, 8))):
                s = float(rng.uniform(s_lo, s_hi))
                x, y, th = at(s, float(road.signed(side, sw1 + 2.5 + rng.uniform(0.0, 8.0))))
                r = float(rng.uniform(0.6, 1.6))
                rows.append((ELLIPSOID, (x, y, r * 0.6), th, (r * 1.3, r, r * 0.8), M.FOLIAGE,
                             M.BASE_RGB[M.FOLIAGE] * float(rng.uniform(0.8, 1.2))))
        # street lights at the curb, now and then a sign
        s = s_lo + float(rng.uniform(0, 10))
        while s < s_hi:
            x, y, th = at(s, curb.d)
            height = float(rng.uniform(6.0, 8.0))
            rows.append((CYLINDER, (x, y, height / 2), 0.0, (0.1, 0.1, height / 2), M.METAL, M.BASE_RGB[M.METAL]))
            ax, ay, _ = at(s, float(road.signed(side, sw0 - 0.55)))
            rows.append((BOX, (ax, ay, height - 0.1), th + math.pi / 2, (1.0, 0.12, 0.08), M.METAL,
                         M.BASE_RGB[M.METAL]))
            curb.take(s, 0.15)
            if rng.random() < 0.35:
                s_sign = s + float(rng.uniform(4.0, 8.0))
                x, y, th = at(s_sign, curb.d)
                rows.append((CYLINDER, (x, y, 1.25), 0.0, (0.04, 0.04, 1.25), M.METAL, M.BASE_RGB[M.METAL]))
                rows.append((BOX, (x, y, 2.8), th, (0.03, 0.35, 0.35), M.SIGN, M.BASE_RGB[M.SIGN]))
                curb.take(s_sign, 0.36)
            s += float(rng.uniform(22.0, 35.0))
    return _clutter_prims(rows)
