"""Moving vehicles: cars, vans and buses driving straight along the streets at constant speed.

As in nuScenes, they are not static world geometry: each camera frame adds them at
their positions at its own timestamp (`world_at`), so the exact truth depth of every
frame includes them while the static world (`World.prims`) does not. Vehicles stay
axis-aligned boxes (they never turn), keep to their lane (one speed per lane, so they
never catch up with each other), and any vehicle that would come close to the ego or
cross another one's path at the same time is dropped when the traffic is made.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from rubik_dataset.world import scene as W

NEAR_STREET_M = 90.0    # lanes of streets this close to the ego's path get traffic
NEAR_EGO_M = 140.0      # vehicles that never come this close to the ego are left out
CLEARANCE_M = 1.0       # minimum gap to the ego and between vehicles
EGO_CIRCLES = (-0.4, 1.35, 3.1)  # the ego's footprint as circles of radius 1 m along its heading
EGO_RADIUS = 1.0


@dataclass(frozen=True)
class Mover:
    start: tuple[float, float]       # centre (x, y) at scene time 0
    direction: tuple[float, float]   # unit, along x or y
    speed: float                     # m/s
    length: float
    width: float
    height: float
    kind: str                        # scene.VEHICLE_KINDS
    seed: int

    def centre(self, t: np.ndarray) -> np.ndarray:
        """(N, 2) centres at scene times t (s)."""
        t = np.asarray(t, float).reshape(-1, 1)
        return np.asarray(self.start) + t * self.speed * np.asarray(self.direction)

    def circles(self, t: np.ndarray) -> tuple[np.ndarray, float]:
        """Footprint as circles: centres (N, k, 2) and their radius."""
        r = self.width / 2
        k = max(2, int(np.ceil(self.length / self.width)) + 1)
        along = np.linspace(-self.length / 2 + r, self.length / 2 - r, k)
        c = self.centre(t)[:, None, :] + along[None, :, None] * np.asarray(self.direction)
        return c, r


@dataclass
class Traffic:
    t0_us: int                 # scene time 0 (µs): the first frame's nominal time
    movers: list[Mover]

    def boxes(self, time_us: int, terrain: W.Terrain) -> list[tuple]:
        """(lo, hi, material, seed) of every vehicle at `time_us`."""
        t = (int(time_us) - self.t0_us) / 1e6
        out = []
        for m in self.movers:
            c = m.centre(np.array([t]))[0]
            along_x = abs(m.direction[0]) > 0.5
            front = (m.direction[0] if along_x else m.direction[1]) > 0
            hc = float(terrain.height(c[0], c[1]))
            for lo, hi, mat in W.vehicle_boxes(c, hc, along_x, m.length, m.width, m.height, m.kind, front):
                out.append((lo, hi, mat, m.seed))
        return out


def world_at(world: W.World, time_us: int | None) -> W.World:
    """The world as a camera sees it at `time_us`: the static primitives plus the traffic."""
    traffic = getattr(world, "traffic", None)
    if traffic is None or time_us is None or not traffic.movers:
        return world
    boxes = traffic.boxes(time_us, world.terrain)
    p = world.prims
    prims = dataclasses.replace(
        p,
        box_lo=np.concatenate([p.box_lo, np.array([b[0] for b in boxes], float)]),
        box_hi=np.concatenate([p.box_hi, np.array([b[1] for b in boxes], float)]),
        box_mat=np.concatenate([p.box_mat, np.array([b[2] for b in boxes], np.int64)]),
        box_seed=np.concatenate([p.box_seed, np.array([b[3] for b in boxes], np.int64)]),
    )
    return dataclasses.replace(world, prims=prims)


def _ego_circles(xy: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    f = np.stack([np.cos(yaw), np.sin(yaw)], -1)
    return xy[:, None, :] + np.asarray(EGO_CIRCLES)[None, :, None] * f[:, None, :]


def _min_gap(a: np.ndarray, ra: float, b: np.ndarray, rb: float) -> float:
    """Smallest distance between the circle sets a (N, i, 2) and b (N, j, 2) at equal times."""
    d = np.linalg.norm(a[:, :, None, :] - b[:, None, :, :], axis=-1)
    return float(d.min()) - ra - rb


def _lanes(world: W.World, ego_xy: np.ndarray, ego_dirs: set[tuple]) -> list[tuple]:
    """(lane centre line at the world's upstream edge, unit direction) of every lane near the
    ego's path, except the lanes the ego itself drives in."""
    lanes = []
    for along_x, lines in ((True, world.ys), (False, world.xs)):
        for c in lines:
            dist = np.abs((ego_xy[:, 1] if along_x else ego_xy[:, 0]) - c).min()
            if dist > NEAR_STREET_M:
                continue
            for sign in (1.0, -1.0):
                d = (sign, 0.0) if along_x else (0.0, sign)
                right = np.array([d[1], -d[0]])
                entry = 0.0 if sign > 0 else (world.extent[0] if along_x else world.extent[1])  # upstream edge
                p = (np.array([entry, c]) if along_x else np.array([c, entry])) + W.EGO_LANE_OFFSET * right
                key = (round(float(c), 3), d)
                if key not in ego_dirs:
                    lanes.append((p, d))
    return lanes


def make_traffic(world: W.World, rng: np.random.Generator, ego_xy: np.ndarray, ego_yaw: np.ndarray,
                 times: np.ndarray, t0_us: int) -> Traffic:
    """Vehicles on the lanes near the ego's path during the scene's frames (`times`, s since
    `t0_us`, with the ego's planar poses `ego_xy`, `ego_yaw` at those times)."""
    ego_dirs = set()
    for piece in world.route.pieces:
        if piece[0] == "line":
            hd = piece[4]
            d = (round(float(np.cos(hd))), round(float(np.sin(hd))))
            along_x = abs(d[0]) > 0.5
            lines = world.ys if along_x else world.xs
            q = piece[3][1] if along_x else piece[3][0]
            ego_dirs.add((round(float(lines[np.argmin(np.abs(lines - q))]), 3), (float(d[0]), float(d[1]))))
    ego = _ego_circles(ego_xy, ego_yaw)
    extent = max(world.extent)
    kept: list[Mover] = []
    k = 0
    for p, d in _lanes(world, ego_xy, ego_dirs):
        if rng.random() < 0.25:
            continue
        speed = float(rng.uniform(5.0, 11.0))
        u = float(rng.uniform(0.0, 30.0))
        while u < extent:
            kind = str(rng.choice(W.VEHICLE_KINDS, p=[0.8, 0.13, 0.07]))
            length, width, height = W.vehicle_size(rng, kind)
            # the lane's coordinate runs from the world's edge; start upstream so vehicles enter the view
            start = p + (u - speed * times[-1] / 2) * np.asarray(d)
            front = (d[0] if abs(d[0]) > 0.5 else d[1]) > 0
            m = Mover((float(start[0]), float(start[1])), (float(d[0]), float(d[1])), speed, length, width, height,
                      kind, W.vehicle_seed(1000 + k, kind, front))
            k += 1
            u += length + float(rng.uniform(12.0, 55.0))
            c, r = m.circles(times)
            if np.linalg.norm(c[:, :, None, :] - ego_xy[:, None, None, :], axis=-1).min() > NEAR_EGO_M:
                continue
            if _min_gap(c, r, ego, EGO_RADIUS) < CLEARANCE_M:
                continue
            crossing = [o for o in kept if abs(float(np.dot(o.direction, m.direction))) < 0.5]
            if any(_min_gap(c, r, *o.circles(times)) < CLEARANCE_M for o in crossing):
                continue
            kept.append(m)
    return Traffic(int(t0_us), kept)
