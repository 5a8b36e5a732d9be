"""Procedural street scenes for the synthetic LiDAR world.

A :class:`Scene` is one log's world: a road of constant curvature with lanes, a bike lane,
parking lanes and sidewalks; the ego driving along one lane; actors (vehicles, pedestrians,
cyclists) that are parked, standing or moving along the road; and static background (building
blocks, street lights, traffic signs, trees, bushes, small street furniture). Everything is an
oriented box: actors are made of a few part boxes (a car's rounded body, sill and tapering
cabin, a pedestrian's legs, torso and head, a bicycle and its rider) and their ground-truth box
encloses the parts.

World frame: the road starts at the origin heading +x; the ground is the plane
``z = grade_x * x + grade_y * y``. Road coordinates ``(s, d)``: arc length along the centreline and
lateral offset (positive to the left of the driving direction of the right-hand lanes).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

LABELS = ("vehicle", "pedestrian", "cyclist")

# Part templates in the actor frame, as fractions of (l, w, h): centre x, centre y, bottom z, top z,
# length, width. The ground-truth box is the actor's full (l, w, h).
#
# A car's plan view is a rounded rectangle, not a box: on the real Argoverse 2 sample (28 vehicles
# within 35 m, docs/data.md) the points at a car's ends reach 0.47 l from the centre near the middle
# of the width but only 0.40 l in the outer tenth of it; the body below the bumper line is tucked
# in (below 0.3 h the sides reach 0.37 w from the centre line, the ends 0.42 l), and the greenhouse
# narrows to the roof (0.33 w above 0.8 h). ``_CAR_ROUNDED`` builds that outline from stacked
# boxes: three body slabs, the wider the shorter, give the rounded corners, a narrower sill the
# tuck, and the cabin tapers in two steps. ``_CAR_CUBOID`` is the world of format version 1 (a
# body box under a cabin box), kept to reproduce the tables made with it.
_CAR_CUBOID = np.array([[0.0, 0.0, 0.15, 0.60, 1.00, 1.00],      # body, above the ground clearance
                        [-0.06, 0.0, 0.60, 1.00, 0.52, 0.90]])   # cabin
_CAR_ROUNDED = np.array([[0.0, 0.0, 0.15, 0.32, 0.84, 0.86],     # sill and bumpers' lower curve
                         [0.0, 0.0, 0.32, 0.60, 1.00, 0.70],     # body: nose-to-tail centre slab
                         [0.0, 0.0, 0.32, 0.60, 0.88, 0.90],     #   the corners' middle step
                         [0.0, 0.0, 0.32, 0.60, 0.74, 1.00],     #   doors, the widest part
                         [-0.10, 0.0, 0.60, 0.82, 0.58, 0.88],   # greenhouse (windows, pillars)
                         [-0.12, 0.0, 0.82, 1.00, 0.46, 0.74]])  # roof
_TRUCK = np.array([[-0.10, 0.0, 0.12, 1.00, 0.80, 1.00],  # cargo box
                   [0.41, 0.0, 0.12, 0.78, 0.18, 0.96]])  # cab
_PED = np.array([[0.0, 0.0, 0.00, 0.47, 0.55, 0.65],       # legs
                 [0.0, 0.0, 0.47, 0.87, 1.00, 1.00],       # torso and arms
                 [0.05, 0.0, 0.87, 1.00, 0.45, 0.40]])     # head
_CYC = np.array([[0.0, 0.0, 0.02, 0.58, 1.00, 0.25],       # bicycle
                 [-0.12, 0.0, 0.45, 1.00, 0.30, 0.85]])    # rider
TEMPLATES = {"car": _CAR_ROUNDED, "truck": _TRUCK, "pedestrian": _PED, "cyclist": _CYC}
VEHICLE_SHAPES = {"rounded": _CAR_ROUNDED, "cuboid": _CAR_CUBOID}
KINDS = ("car", "truck", "pedestrian", "cyclist")
KIND_LABEL = {"car": "vehicle", "truck": "vehicle", "pedestrian": "pedestrian",
              "cyclist": "cyclist"}


@dataclass
class Road:
    """A road of constant curvature; lane geometry in metres."""

    curvature: float          # 1/m, signed (positive turns left)
    lanes_per_side: int
    lane_width: float
    bike_lane: float          # width of the bike lane on each side (0 = none)
    parking: float            # width of the parking lane on each side (0 = none)
    sidewalk: float

    @property
    def curb(self) -> float:
        """Lateral distance from the centreline to the curb."""
        return self.lanes_per_side * self.lane_width + self.bike_lane + self.parking

    def pose(self, s: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World ``x, y, heading`` of road coordinates ``(s, d)`` (broadcast arrays)."""
        s = np.asarray(s, dtype=np.float64)
        d = np.asarray(d, dtype=np.float64)
        k = self.curvature
        # Closed-form arc: x = sin(ks)/k, y = (1 - cos(ks))/k, written with sinc so k = 0 works.
        x = s * np.sinc(k * s / np.pi)
        y = s * (k * s / 2.0) * np.sinc(k * s / (2.0 * np.pi)) ** 2
        theta = k * s
        return x - d * np.sin(theta), y + d * np.cos(theta), theta


@dataclass
class Scene:
    """One log's world. Actor arrays have one row per actor; static boxes one row per box.

    Attributes:
        road: the road geometry.
        grade: ``(gx, gy)`` ground slope in world frame (``z = gx * x + gy * y``).
        sensor_height: metres above the ground.
        ego_s0, ego_d, ego_speed: ego start arc length, lateral offset (m) and speed (m/s).
        kind: ``(A,)`` actor kinds (indices into ``KINDS``).
        dims: ``(A, 3)`` actor ``l, w, h``.
        s0, d, speed, direction, yaw_jitter: ``(A,)`` actor motion along the road: arc length at
            ``t = 0``, lateral offset, speed (m/s, >= 0), ``+1`` with / ``-1`` against ``s``, and a
            constant heading offset (radians).
        static: ``(K, 7)`` background boxes in world frame ``[cx, cy, cz, l, w, h, yaw]``.
        track_base: first track id of this log (track ids are ``track_base + actor index``).
    """

    road: Road
    grade: tuple[float, float]
    sensor_height: float
    ego_s0: float
    ego_d: float
    ego_speed: float
    kind: np.ndarray
    dims: np.ndarray
    s0: np.ndarray
    d: np.ndarray
    speed: np.ndarray
    direction: np.ndarray
    yaw_jitter: np.ndarray
    static: np.ndarray
    track_base: int

    def ground_z(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return self.grade[0] * x + self.grade[1] * y

    def ego_pose(self, t: np.ndarray) -> np.ndarray:
        """``(T, 4, 4)`` ``world_from_ego`` at times ``t`` (s): level, on the ground."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        x, y, th = self.road.pose(self.ego_s0 + self.ego_speed * t, self.ego_d)
        x, y, th = np.broadcast_arrays(x, y, th)
        out = np.zeros((len(t), 4, 4))
        c, s = np.cos(th), np.sin(th)
        out[:, 0, 0], out[:, 0, 1], out[:, 1, 0], out[:, 1, 1] = c, -s, s, c
        out[:, 2, 2] = out[:, 3, 3] = 1.0
        out[:, 0, 3], out[:, 1, 3], out[:, 2, 3] = x, y, self.ground_z(x, y)
        return out

    def actor_boxes(self, t: float) -> np.ndarray:
        """``(A, 7)`` actor ground-truth boxes in world frame at time ``t`` (box centre)."""
        s = self.s0 + self.direction * self.speed * t
        x, y, th = self.road.pose(s, self.d)
        yaw = th + np.where(self.direction > 0, 0.0, np.pi) + self.yaw_jitter
        z = self.ground_z(x, y) + self.dims[:, 2] / 2
        return np.stack([x, y, z, self.dims[:, 0], self.dims[:, 1], self.dims[:, 2], yaw], axis=1)


def actor_parts(boxes: np.ndarray, kind: np.ndarray, inset: float = 0.04,
                vehicle_shape: str = "rounded") -> tuple[np.ndarray, np.ndarray]:
    """Part boxes ``(P, 7)`` of actors ``boxes (A, 7)`` and each part's actor index ``(P,)``.

    The parts fill the actor's box shrunk by ``inset`` metres on every side but the bottom, so
    returns with a few centimetres of range noise still fall inside the ground-truth box (as a
    human annotator's tight box would include them). ``vehicle_shape`` picks the car template:
    ``"rounded"`` (the default) or ``"cuboid"`` (format version 1), see ``VEHICLE_SHAPES``.
    """
    if vehicle_shape not in VEHICLE_SHAPES:
        raise ValueError(f"vehicle_shape must be one of {sorted(VEHICLE_SHAPES)}, got "
                         f"{vehicle_shape!r}")
    templates = {**TEMPLATES, "car": VEHICLE_SHAPES[vehicle_shape]}
    boxes = np.asarray(boxes, dtype=np.float64).copy()
    shrink = np.minimum(2 * inset, boxes[:, 3:5] * 0.2)
    boxes[:, 3:5] -= shrink
    dz = np.minimum(inset, boxes[:, 5] * 0.1)
    boxes[:, 5] -= dz
    boxes[:, 2] -= dz / 2
    parts, owner = [], []
    for ki, name in enumerate(KINDS):
        idx = np.flatnonzero(kind == ki)
        if len(idx) == 0:
            continue
        tpl = templates[name]
        b = boxes[idx]
        l, w, h = b[:, 3:4], b[:, 4:5], b[:, 5:6]
        px, py = tpl[None, :, 0] * l, tpl[None, :, 1] * w
        c, s = np.cos(b[:, 6:7]), np.sin(b[:, 6:7])
        bottom = b[:, 2:3] - h / 2
        z0, z1 = bottom + tpl[None, :, 2] * h, bottom + tpl[None, :, 3] * h
        p = np.stack(np.broadcast_arrays(
            b[:, 0:1] + c * px - s * py, b[:, 1:2] + s * px + c * py, (z0 + z1) / 2,
            tpl[None, :, 4] * l, tpl[None, :, 5] * w, z1 - z0, b[:, 6:7]), axis=2)
        parts.append(p.reshape(-1, 7))
        owner.append(np.repeat(idx, len(tpl)))
    if not parts:
        return np.zeros((0, 7)), np.zeros(0, np.int64)
    return np.concatenate(parts), np.concatenate(owner)


def make_scene(
    rng: np.random.Generator,
    duration: float,
    log_index: int,
    sensor_height: float = 1.8,
    vehicle_density: float = 2.0,
    pedestrian_density: float = 3.0,
    cyclist_density: float = 0.6,
    parked_fraction: float = 0.6,
    background: float = 1.0,
    view_behind: float = 120.0,
    view_ahead: float = 200.0,
) -> Scene:
    """Draw one log's scene.

    Args:
        rng: the log's generator (same generator state → same scene).
        duration: log length in seconds (the ego's travel decides how much road is built).
        log_index: used for globally unique track ids.
        sensor_height: metres.
        vehicle_density: moving vehicles per 100 m per lane.
        pedestrian_density: pedestrians per 100 m per sidewalk.
        cyclist_density: cyclists per 100 m per side.
        parked_fraction: occupancy of the parking lanes' slots.
        background: multiplier on the number of trees, bushes, signs and street furniture.
        view_behind, view_ahead: road built this far behind the ego's start / ahead of its end, m.
    """
    road = Road(
        curvature=float(rng.choice([0.0, 1.0]) * rng.uniform(-1 / 250, 1 / 250)),
        lanes_per_side=int(rng.choice([1, 2, 2, 3])),
        lane_width=float(rng.uniform(3.2, 3.7)),
        bike_lane=float(rng.choice([0.0, 1.6, 1.6, 1.6])),
        parking=float(rng.choice([0.0, 2.4, 2.4])),
        sidewalk=float(rng.uniform(2.5, 5.0)),
    )
    grade = (float(rng.uniform(-0.02, 0.02)), float(rng.uniform(-0.015, 0.015)))
    ego_lane = int(rng.integers(road.lanes_per_side))
    ego_d = -(ego_lane + 0.5) * road.lane_width
    ego_speed = float(rng.choice([0.0, 1.0, 1.0, 1.0, 1.0]) * rng.uniform(4.0, 14.0))
    ego_s0 = 0.0
    s_lo = ego_s0 - view_behind
    s_hi = ego_s0 + ego_speed * duration + view_ahead

    actors: list[tuple] = []  # (kind, l, w, h, s0, d, speed, direction, yaw_jitter)

    def vehicle_dims(n: int) -> tuple[np.ndarray, np.ndarray]:
        big = rng.random(n) < 0.1
        van = rng.random(n) < 0.15
        l = np.where(big, rng.uniform(7.0, 12.0, n),
                     np.where(van, rng.uniform(4.8, 5.4, n),
                              np.clip(rng.normal(4.5, 0.35, n), 3.6, 5.3)))
        w = np.where(big, rng.uniform(2.3, 2.6, n),
                     np.where(van, rng.uniform(1.9, 2.1, n),
                              np.clip(rng.normal(1.83, 0.08, n), 1.6, 2.05)))
        h = np.where(big, rng.uniform(2.8, 3.6, n),
                     np.where(van, rng.uniform(1.8, 2.1, n),
                              np.clip(rng.normal(1.5, 0.1, n), 1.3, 1.8)))
        kind = np.where(big, KINDS.index("truck"), KINDS.index("car"))
        return kind, np.stack([l, w, h], axis=1)

    def fill_lane(d: float, direction: int, speed: float, density: float, lo: float, hi: float,
                  exclude: tuple[float, float] | None = None) -> None:
        # Vehicles in one lane all keep the lane's speed, so they never run into each other.
        s = lo + rng.exponential(100.0 / max(density, 1e-6))
        while s < hi:
            kind, dims = vehicle_dims(1)
            l = dims[0, 0]
            if exclude is None or not (exclude[0] - l < s < exclude[1] + l):
                actors.append((int(kind[0]), *dims[0], s, d, speed, direction, 0.0))
            s += l + 6.0 + rng.exponential(100.0 / max(density, 1e-6))

    span = 20.0 * duration + 20.0  # moving actors start this much beyond the built road
    for side in (-1, 1):
        direction = 1 if side < 0 else -1
        for lane in range(road.lanes_per_side):
            d = side * (lane + 0.5) * road.lane_width
            if side < 0 and lane == ego_lane:
                # The ego's lane moves at the ego's speed; keep 10 m clear around the ego.
                fill_lane(d, 1, ego_speed, vehicle_density, s_lo - span, s_hi + span,
                          exclude=(ego_s0 - 10.0, ego_s0 + 10.0))
            else:
                v = float(rng.uniform(3.0, 15.0)) * float(rng.random() > 0.1)
                fill_lane(d, direction, v, vehicle_density, s_lo - span, s_hi + span)
        if road.parking > 0:
            d = side * (road.curb - road.parking / 2)
            s = s_lo
            while s < s_hi:
                kind, dims = vehicle_dims(1)
                # Parked: cars and vans only (a truck is wider than the parking lane).
                if rng.random() < parked_fraction and kind[0] == KINDS.index("car"):
                    l, w = dims[0, 0], dims[0, 1]
                    jitter = float(np.clip(rng.normal(0, 0.02), -0.03, 0.03))
                    # The whole (slightly turned) car stays inside the parking lane.
                    swing = abs(math.sin(jitter)) * l / 2 + w / 2 + 0.05
                    lo, hi = road.curb - road.parking + swing, road.curb - swing
                    off = float(np.clip(abs(d) + rng.normal(0, 0.1), lo, max(lo, hi)))
                    actors.append((int(kind[0]), *dims[0], s + l / 2, side * off, 0.0, direction,
                                   jitter))
                s += dims[0, 0] + rng.uniform(0.8, 3.0)
        # Cyclists with the traffic, in the bike lane (roads without one have none, so that no
        # car drives through a cyclist).
        edge = road.lanes_per_side * road.lane_width
        d_cyc = side * (edge + road.bike_lane / 2)
        n_cyc = rng.poisson(cyclist_density * (s_hi - s_lo + 2 * span) / 100.0
                            * (road.bike_lane > 0))
        # The leader rides fastest, and starts are >= 2.5 m apart, so no one rides through another.
        speeds = np.sort(rng.uniform(3.0, 7.0, n_cyc))[:: 1 if direction > 0 else -1]
        starts = np.sort(rng.uniform(s_lo - span, s_hi + span, n_cyc)) + 2.5 * np.arange(n_cyc)
        for s0, v in zip(starts, speeds, strict=True):
            l, w, h = rng.uniform(1.6, 1.9), rng.uniform(0.55, 0.8), rng.uniform(1.6, 1.85)
            actors.append((KINDS.index("cyclist"), l, w, h, s0, d_cyc + rng.uniform(-0.2, 0.2),
                           v, direction, 0.0))
        # Pedestrians on the sidewalk: some standing, most walking either way.
        n_ped = rng.poisson(pedestrian_density * (s_hi - s_lo) / 100.0)
        for s0 in rng.uniform(s_lo, s_hi, n_ped):
            h = float(np.clip(rng.normal(1.72, 0.09), 1.45, 1.95))
            walk = rng.random() < 0.7
            actors.append((KINDS.index("pedestrian"), rng.uniform(0.45, 0.75),
                           rng.uniform(0.5, 0.8), h, s0,
                           side * (road.curb + rng.uniform(0.5, max(road.sidewalk - 0.5, 0.6))),
                           rng.uniform(0.8, 1.6) if walk else 0.0,
                           int(rng.choice([-1, 1])),
                           0.0 if walk else float(rng.uniform(-np.pi, np.pi))))

    arr = np.array([a[:4] + a[4:] for a in actors], dtype=np.float64).reshape(-1, 9)
    static = _background(rng, road, grade, s_lo, s_hi, background)
    return Scene(
        road=road, grade=grade, sensor_height=float(sensor_height),
        ego_s0=ego_s0, ego_d=ego_d, ego_speed=ego_speed,
        kind=arr[:, 0].astype(np.int64), dims=arr[:, 1:4].copy(), s0=arr[:, 4].copy(),
        d=arr[:, 5].copy(), speed=arr[:, 6].copy(), direction=arr[:, 7].copy(),
        yaw_jitter=arr[:, 8].copy(), static=static, track_base=int(log_index) * 100_000,
    )


def _background(rng: np.random.Generator, road: Road, grade: tuple[float, float],
                s_lo: float, s_hi: float, density: float) -> np.ndarray:
    """Static boxes ``(K, 7)`` in world frame: buildings, poles, signs, trees, bushes, furniture.

    Each item is drawn in road coordinates ``(s, d, z_bottom, l, w, h, yaw offset)`` and mapped to
    world at the end.
    """
    rows: list[np.ndarray] = []  # each (n, 7): s, d, z_bottom, l, w, h, yaw offset

    def add(s, d, z0, l, w, h, yaw=0.0):
        rows.append(np.stack(np.broadcast_arrays(*(np.atleast_1d(np.asarray(v, float))
                                                  for v in (s, d, z0, l, w, h, yaw))), axis=1))

    outer = road.curb + road.sidewalk
    for side in (-1, 1):
        # Building blocks with alleys and open lots between them.
        s = s_lo - 30.0
        while s < s_hi + 30.0:
            front = rng.uniform(10.0, 40.0)
            if rng.random() > 0.15:
                setback = rng.uniform(0.0, 4.0) if rng.random() < 0.6 else rng.uniform(6.0, 15.0)
                depth = rng.uniform(10.0, 20.0)
                add(s + front / 2, side * (outer + setback + depth / 2), 0.0, front, depth,
                    rng.uniform(4.0, 25.0))
                if setback > 3.0 and rng.random() < 0.7:  # a hedge or fence in front
                    add(s + front / 2, side * (outer + 0.5), 0.0, front * rng.uniform(0.5, 1.0),
                        rng.uniform(0.3, 0.8), rng.uniform(0.6, 1.6))
            s += front + (rng.uniform(3.0, 10.0) if rng.random() < 0.4 else 0.5)
        # Street lights: a pole and an arm over the road.
        n = int((s_hi - s_lo) / rng.uniform(25.0, 35.0))
        ss = np.linspace(s_lo, s_hi, max(n, 1)) + rng.uniform(-2, 2, max(n, 1))
        pole_h = rng.uniform(7.0, 9.0, len(ss))
        add(ss, side * (road.curb + 0.5), 0.0, 0.22, 0.22, pole_h)
        add(ss, side * (road.curb + 0.5 - 0.8), pole_h - 0.2, 0.15, 1.6, 0.15)
        # Traffic signs: a thin post and a plate facing the road.
        n = rng.poisson(3.0 * density * (s_hi - s_lo) / 100.0)
        ss = rng.uniform(s_lo, s_hi, n)
        post = rng.uniform(2.0, 2.6, n)
        dd = side * (road.curb + rng.uniform(0.3, 1.0, n))
        add(ss, dd, 0.0, 0.08, 0.08, post)
        size = rng.uniform(0.5, 0.9, n)
        add(ss, dd, post, 0.05, size, size)
        # Trees: trunk plus an irregular canopy of random boxes.
        n = rng.poisson(6.0 * density * (s_hi - s_lo) / 100.0)
        for s0 in rng.uniform(s_lo, s_hi, n):
            d0 = side * (road.curb + rng.uniform(1.0, max(road.sidewalk - 0.5, 1.2)))
            trunk = rng.uniform(1.8, 3.0)
            add(s0, d0, 0.0, 0.3, 0.3, trunk)
            m = int(rng.integers(5, 10))
            r = rng.uniform(1.2, 2.5)
            size = rng.uniform(0.8, 1.8, (m, 3)) * r / 1.5
            add(s0 + rng.normal(0, r / 2, m), d0 + rng.normal(0, r / 2, m),
                trunk + rng.uniform(0.0, r, m), size[:, 0], size[:, 1], size[:, 2],
                rng.uniform(-np.pi, np.pi, m))
        # Bushes: clusters of small boxes near the buildings.
        n = rng.poisson(5.0 * density * (s_hi - s_lo) / 100.0)
        for s0 in rng.uniform(s_lo, s_hi, n):
            d0 = side * (outer + rng.uniform(-0.5, 2.5))
            m = int(rng.integers(3, 9))
            size = rng.uniform(0.3, 1.2, (m, 3))
            add(s0 + rng.normal(0, 0.8, m), d0 + rng.normal(0, 0.5, m), 0.0,
                size[:, 0], size[:, 1], size[:, 2] * 1.3, rng.uniform(-np.pi, np.pi, m))
        # Street furniture: bins, hydrants, boxes, bollards.
        n = rng.poisson(4.0 * density * (s_hi - s_lo) / 100.0)
        ss = rng.uniform(s_lo, s_hi, n)
        size = rng.uniform(0.3, 0.9, (n, 2))
        add(ss, side * (road.curb + rng.uniform(0.3, road.sidewalk, n)), 0.0,
            size[:, 0], size[:, 1], rng.uniform(0.6, 1.3, n), rng.uniform(-0.3, 0.3, n))

    r = np.concatenate(rows) if rows else np.zeros((0, 7))
    x, y, th = road.pose(r[:, 0], r[:, 1])
    z = grade[0] * x + grade[1] * y + r[:, 2] + r[:, 5] / 2
    return np.stack([x, y, z, r[:, 3], r[:, 4], r[:, 5], th + r[:, 6]], axis=1)


def to_ego(boxes_world: np.ndarray, world_from_ego: np.ndarray) -> np.ndarray:
    """``(K, 7)`` boxes moved from world frame into the ego frame of a level ``world_from_ego``."""
    inv_r = world_from_ego[:3, :3].T
    c = (boxes_world[:, :3] - world_from_ego[:3, 3]) @ inv_r.T
    yaw = boxes_world[:, 6] - math.atan2(world_from_ego[1, 0], world_from_ego[0, 0])
    out = boxes_world.copy()
    out[:, :3] = c
    out[:, 6] = yaw
    return out
