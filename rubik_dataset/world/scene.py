"""Geometry of the embedded procedural world: terrain, street grid, buildings, occluders.

One world per scene, generated from a seed. Everything is analytic so that depth
and normals are exact: the ground is a smooth height field (a sum of a few plane
waves minus its best-fit plane along the driven route, so that z = 0 is the mean
ground plane where the car drives, as nuScenes' planar ego poses assume), and the
objects are axis-aligned boxes (buildings, parked cars), vertical cylinders
(poles, trunks) and spheres (tree crowns).

World frame: z up, metres, all coordinates positive (like nuScenes' map frames).
Ray intersection (`intersect`, `intersect_terrain`) is batched torch (float64), CPU or
CUDA; `cull_frustum` is the exact broad phase for the rays of an image tile.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

# Material ids (used by render.py to pick a texture).
(MAT_SKY, MAT_GROUND, MAT_FACADE, MAT_ROOF, MAT_CAR, MAT_CAR_GLASS, MAT_POLE, MAT_TRUNK, MAT_CROWN, MAT_SIGN,
 MAT_HEDGE) = range(11)

# Vehicle texture seeds: VEHICLE_SEED + 8 k + 2 kind + front, where `front` = 1 when the vehicle's
# front is at the high end of its long axis and kind is one of VEHICLE_KINDS (the shader reads both).
VEHICLE_SEED = 1 << 20
VEHICLE_KINDS = ("car", "van", "bus")

# Street cross-section (metres from the street centre line).
LANE_WIDTH = 3.5          # one driving lane per direction
PARKING_WIDTH = 2.2       # parking lane outside each driving lane
ROAD_HALF = LANE_WIDTH + PARKING_WIDTH
SIDEWALK = 3.0
EGO_LANE_OFFSET = LANE_WIDTH / 2  # the ego drives in the middle of the right lane


# --------------------------------------------------------------------------- terrain
@dataclass
class Terrain:
    """h(x, y) = sum_k a_k sin(w_k · (x, y) + phi_k) - (c0 + c1 x + c2 y)."""

    amp: np.ndarray     # (K,)
    wave: np.ndarray    # (K, 2) wave vectors, rad/m
    phase: np.ndarray   # (K,)
    plane: np.ndarray   # (3,) c0, c1, c2 (removed so that the route has zero mean height and grade)
    lo: float = 0.0     # bounds of h over the world extent (for ray marching)
    hi: float = 0.0

    def height(self, x, y):
        """Heights at world (x, y); NumPy or torch, any shape."""
        lib = torch if isinstance(x, torch.Tensor) else np
        c0, c1, c2 = (float(c) for c in self.plane)
        h = -(c0 + c1 * x + c2 * y)
        for a, wx, wy, p in self._waves():
            h = h + a * lib.sin(wx * x + wy * y + p)
        return h

    def _waves(self):
        return [(float(a), float(w[0]), float(w[1]), float(p)) for a, w, p in zip(self.amp, self.wave, self.phase)]

    def gradient(self, x, y):
        """(dh/dx, dh/dy) at world (x, y)."""
        lib = torch if isinstance(x, torch.Tensor) else np
        gx = -float(self.plane[1]) + 0 * x
        gy = -float(self.plane[2]) + 0 * y
        for a, wx, wy, p in self._waves():
            c = a * lib.cos(wx * x + wy * y + p)
            gx = gx + c * wx
            gy = gy + c * wy
        return gx, gy

    def height_grad(self, x: torch.Tensor, y: torch.Tensor, grad: bool = True):
        """Torch fast path for ray casting: h and (optionally) dh/dx, dh/dy with all waves
        in one (N, K) product instead of a Python loop of scalar ops (same formula)."""
        w = torch.as_tensor(self.wave, dtype=x.dtype, device=x.device)           # (K, 2)
        amp = torch.as_tensor(self.amp, dtype=x.dtype, device=x.device)
        arg = torch.addmm(torch.as_tensor(self.phase, dtype=x.dtype, device=x.device), torch.stack([x, y], -1), w.T)
        c0, c1, c2 = (float(c) for c in self.plane)
        h = torch.sin(arg) @ amp - (c0 + c1 * x + c2 * y)
        if not grad:
            return h, None
        g = torch.cos(arg) @ (amp[:, None] * w)                                     # (N, 2)
        return h, (g[:, 0] - c1, g[:, 1] - c2)

    def max_slope(self) -> float:
        """Upper bound of |grad h| anywhere (for ray marching)."""
        return float(np.sum(np.abs(self.amp) * np.linalg.norm(self.wave, axis=-1)) + np.hypot(*self.plane[1:]))

    def normal(self, x, y):
        """Unit upward normals (..., 3) of the height field."""
        lib = torch if isinstance(x, torch.Tensor) else np
        gx, gy = self.gradient(x, y)
        n = lib.stack([-gx, -gy, lib.ones_like(gx)], -1)
        return n / (n * n).sum(-1)[..., None] ** 0.5


def make_terrain(rng: np.random.Generator, route_xy: np.ndarray, extent: tuple[float, float],
                 amplitude: float = 0.08) -> Terrain:
    """Gentle bumps: wavelengths 9-45 m, peak slopes of about 1-2 degrees, zero mean and
    zero grade along the route (least-squares plane over `route_xy` removed)."""
    wavelengths = np.array([45.0, 27.0, 16.0, 9.5])
    weights = np.array([1.0, 0.8, 0.5, 0.3])
    amp = amplitude * weights / weights.sum() * 2.0 * rng.uniform(0.8, 1.2, size=4)
    theta = rng.uniform(0, 2 * np.pi, size=4)
    wave = (2 * np.pi / wavelengths)[:, None] * np.stack([np.cos(theta), np.sin(theta)], -1)
    phase = rng.uniform(0, 2 * np.pi, size=4)
    t = Terrain(amp, wave, phase, np.zeros(3))
    h = t.height(route_xy[:, 0], route_xy[:, 1])
    A = np.stack([np.ones(len(h)), route_xy[:, 0], route_xy[:, 1]], -1)
    t.plane = np.linalg.lstsq(A, h, rcond=None)[0]
    _set_bounds(t, extent)
    return t


def _set_bounds(t: Terrain, extent: tuple[float, float]) -> None:
    corners = np.array([[0, 0], [extent[0], 0], [0, extent[1]], [extent[0], extent[1]]], float)
    plane_max = np.abs(t.plane[0] + corners @ t.plane[1:]).max()
    t.hi = float(t.amp.sum() + plane_max + 1e-3)
    t.lo = -t.hi


def _wheel_heights(terrain: Terrain, xy: np.ndarray, yaw: np.ndarray):
    f = np.stack([np.cos(yaw), np.sin(yaw)], -1)
    l = np.stack([-np.sin(yaw), np.cos(yaw)], -1)
    wheels = [(0.0, 1), (0.0, -1), (WHEELBASE, 1), (WHEELBASE, -1)]
    return np.stack([terrain.height(*(xy + a * f + s * TRACK / 2 * l).T) for a, s in wheels], -1), f, l


def level_terrain(terrain: Terrain, xy: np.ndarray, yaw: np.ndarray, extent: tuple[float, float]) -> None:
    """Adjust the terrain's plane so that a car at these planar poses has zero mean height
    and zero mean ground slope under it (the slope seen by the wheels is linear in the
    plane, so one correction is exact), i.e. the driven ground's mean plane is z = 0 and
    the body's mean pitch/roll vanish."""
    xy = np.asarray(xy, float).reshape(-1, 2)
    yaw = np.asarray(yaw, float).reshape(-1)
    h, f, l = _wheel_heights(terrain, xy, yaw)
    dz_front = (h[:, 2] + h[:, 3] - h[:, 0] - h[:, 1]) / 2 / WHEELBASE
    dz_left = (h[:, 0] + h[:, 2] - h[:, 1] - h[:, 3]) / 2 / TRACK
    grad = (dz_front[:, None] * f + dz_left[:, None] * l).mean(0)  # mean world gradient under the car
    terrain.plane = terrain.plane + np.array([0.0, grad[0], grad[1]])
    h, _, _ = _wheel_heights(terrain, xy, yaw)
    terrain.plane = terrain.plane + np.array([h.mean(), 0.0, 0.0])
    _set_bounds(terrain, extent)


# --------------------------------------------------------------------------- route
@dataclass
class Route:
    """Piecewise path of straight segments and circular arcs, parametrised by arc length."""

    pieces: list[tuple]  # ("line", s0, L, p0 (2,), heading) | ("arc", s0, L, centre (2,), radius, a0, sign)
    length: float
    corner_s: list[float]  # arc length at the middle of each turn

    def pose(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Planar positions (N, 2) and headings (N,) (yaw about +z, rad) at arc lengths s."""
        s = np.clip(np.asarray(s, float), 0.0, self.length)
        xy = np.zeros(s.shape + (2,))
        yaw = np.zeros(s.shape)
        for piece in self.pieces:
            kind, s0, L = piece[:3]
            m = (s >= s0) & (s <= s0 + L)
            u = s[m] - s0
            if kind == "line":
                p0, hd = piece[3], piece[4]
                xy[m] = p0 + u[:, None] * np.array([math.cos(hd), math.sin(hd)])
                yaw[m] = hd
            else:
                c, r, a0, sign = piece[3:]
                a = a0 + sign * u / r
                xy[m] = c + r * np.stack([np.cos(a), np.sin(a)], -1)
                yaw[m] = a + sign * np.pi / 2
        return xy, np.arctan2(np.sin(yaw), np.cos(yaw))


def make_route(corners: np.ndarray, radius: float) -> Route:
    """Fillet a rectilinear polyline (already offset to the driving lane) with arcs of `radius`."""
    pieces, s, corner_s = [], 0.0, []
    start = corners[0].astype(float)
    for i in range(1, len(corners) - 1):
        a, b, c = corners[i - 1], corners[i], corners[i + 1]
        d_in = (b - a) / np.linalg.norm(b - a)
        d_out = (c - b) / np.linalg.norm(c - b)
        turn = float(np.sign(d_in[0] * d_out[1] - d_in[1] * d_out[0]))  # +1 left, -1 right
        t_in = b - radius * d_in
        L = float(np.linalg.norm(t_in - start))
        pieces.append(("line", s, L, start, math.atan2(d_in[1], d_in[0])))
        s += L
        normal_left = np.array([-d_in[1], d_in[0]])
        centre = t_in + turn * radius * normal_left
        a0 = math.atan2(*(t_in - centre)[::-1])
        arc = radius * math.pi / 2
        pieces.append(("arc", s, arc, centre, radius, a0, turn))
        corner_s.append(s + arc / 2)
        s += arc
        start = b + radius * d_out
    d = corners[-1] - start
    pieces.append(("line", s, float(np.linalg.norm(d)), start, math.atan2(d[1], d[0])))
    s += float(np.linalg.norm(d))
    return Route(pieces, s, corner_s)


# --------------------------------------------------------------------------- primitives
@dataclass
class Primitives:
    """Axis-aligned boxes, vertical cylinders and spheres, as float64 NumPy arrays.

    `*_mat` is the material id, `*_seed` an integer that varies the texture per object."""

    box_lo: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    box_hi: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    box_mat: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    box_seed: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    cyl: np.ndarray = field(default_factory=lambda: np.zeros((0, 5)))  # cx, cy, r, z0, z1
    cyl_mat: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    cyl_seed: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    sph: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))  # cx, cy, cz, r
    sph_mat: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    sph_seed: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))


class _Builder:
    def __init__(self):
        self.boxes, self.cyls, self.sphs = [], [], []

    def box(self, lo, hi, mat, seed):
        self.boxes.append((np.asarray(lo, float), np.asarray(hi, float), mat, seed))

    def cylinder(self, cx, cy, r, z0, z1, mat, seed):
        self.cyls.append(((cx, cy, r, z0, z1), mat, seed))

    def sphere(self, c, r, mat, seed):
        self.sphs.append(((*c, r), mat, seed))

    def build(self) -> Primitives:
        p = Primitives()
        if self.boxes:
            p.box_lo = np.stack([b[0] for b in self.boxes])
            p.box_hi = np.stack([b[1] for b in self.boxes])
            p.box_mat = np.array([b[2] for b in self.boxes], np.int64)
            p.box_seed = np.array([b[3] for b in self.boxes], np.int64)
        if self.cyls:
            p.cyl = np.array([c[0] for c in self.cyls], float)
            p.cyl_mat = np.array([c[1] for c in self.cyls], np.int64)
            p.cyl_seed = np.array([c[2] for c in self.cyls], np.int64)
        if self.sphs:
            p.sph = np.array([s[0] for s in self.sphs], float)
            p.sph_mat = np.array([s[1] for s in self.sphs], np.int64)
            p.sph_seed = np.array([s[2] for s in self.sphs], np.int64)
        return p


# --------------------------------------------------------------------------- vehicles and signs
VEHICLE_SIZES = {"car": ((3.9, 4.8), (1.7, 1.9), (1.45, 1.6)), "van": ((4.8, 5.8), (1.9, 2.05), (1.95, 2.3)),
                 "bus": ((10.5, 12.0), (2.45, 2.55), (2.9, 3.2))}
SIGN_SEED = 1 << 22  # + 4 k + kind: 0 traffic sign, 1 bin, 2 poster board


def vehicle_seed(k: int, kind: str, front: bool) -> int:
    return VEHICLE_SEED + 8 * k + 2 * VEHICLE_KINDS.index(kind) + int(front)


def sign_seed(k: int, kind: int) -> int:
    return SIGN_SEED + 4 * k + kind


def vehicle_size(rng: np.random.Generator, kind: str) -> tuple[float, float, float]:
    (l0, l1), (w0, w1), (h0, h1) = VEHICLE_SIZES[kind]
    return float(rng.uniform(l0, l1)), float(rng.uniform(w0, w1)), float(rng.uniform(h0, h1))


def vehicle_boxes(xy, ground_z: float, along_x: bool, length: float, width: float, height: float, kind: str,
                  front: bool, cabin_back: float = 0.12) -> list[tuple]:
    """(lo, hi, material) boxes of a vehicle centred at `xy` with its long axis along x or y.

    The body starts 0.3 m under the ground (the terrain is bumpy); a car has a glass cabin on
    its body, `cabin_back` (fraction of the half length) towards its rear; vans and buses are
    one box whose windows the shader paints."""
    x, y = float(xy[0]), float(xy[1])
    hx, hy = (length / 2, width / 2) if along_x else (width / 2, length / 2)
    if kind != "car":
        return [((x - hx, y - hy, ground_z - 0.3), (x + hx, y + hy, ground_z + height), MAT_CAR)]
    top = ground_z + 0.95
    cx, cy = (0.72 * hx, 0.9 * hy) if along_x else (0.9 * hx, 0.72 * hy)
    off = -cabin_back * (1 if front else -1)
    ox, oy = (off * hx, 0.0) if along_x else (0.0, off * hy)
    return [((x - hx, y - hy, ground_z - 0.3), (x + hx, y + hy, top), MAT_CAR),
            ((x + ox - cx, y + oy - cy, top), (x + ox + cx, y + oy + cy, ground_z + height), MAT_CAR_GLASS)]


# --------------------------------------------------------------------------- the world
@dataclass
class World:
    seed: int
    xs: np.ndarray          # x of the streets running along y
    ys: np.ndarray          # y of the streets running along x
    extent: tuple[float, float]
    terrain: Terrain
    route: Route
    prims: Primitives
    weather: str            # "clear", "overcast", "rain", "night"
    sun: np.ndarray         # unit vector towards the sun (world frame)
    traffic: object = None  # traffic.Traffic: vehicles added per frame (traffic.world_at), not static geometry


def _block_buildings(b: _Builder, rng, x0, x1, y0, y1, seed_base):
    """Rows of buildings along the four street-facing sides of the lot [x0,x1]×[y0,y1]."""
    sid = seed_base
    for side in range(4):
        horizontal = side < 2  # facing a street along x (bottom/top)
        a0, a1 = (x0, x1) if horizontal else (y0 + 6.0, y1 - 6.0)
        pos = a0 + rng.uniform(0, 2.0)
        while pos < a1 - 4.0:
            w = min(rng.uniform(8.0, 20.0), a1 - pos)
            depth = rng.uniform(8.0, 15.0)
            height = rng.choice([rng.uniform(5.0, 10.0), rng.uniform(9.0, 18.0), rng.uniform(15.0, 30.0)],
                                p=[0.35, 0.45, 0.2])
            setback = rng.uniform(0.0, 1.5) if rng.random() < 0.5 else 0.0
            if side == 0:
                lo, hi = (pos, y0 + setback, -2.0), (pos + w, y0 + setback + depth, height)
            elif side == 1:
                lo, hi = (pos, y1 - setback - depth, -2.0), (pos + w, y1 - setback, height)
            elif side == 2:
                lo, hi = (x0 + setback, pos, -2.0), (x0 + setback + depth, pos + w, height)
            else:
                lo, hi = (x1 - setback - depth, pos, -2.0), (x1 - setback, pos + w, height)
            b.box(lo, hi, MAT_FACADE, sid)
            sid += 1
            gap = rng.uniform(1.5, 4.0) if rng.random() < 0.2 else 0.0
            if gap > 2.0:  # a hedge along the sidewalk in front of the gap
                a, c, hh = pos + w + 0.3, pos + w + gap - 0.3, rng.uniform(0.8, 1.4)
                edge, inward = ((y0, 1), (y1, -1), (x0, 1), (x1, -1))[side]
                across = sorted((edge + inward * 0.1, edge + inward * 0.8))
                lo, hi = ((a, across[0]), (c, across[1])) if horizontal else ((across[0], a), (across[1], c))
                b.box((*lo, -1.0), (*hi, hh), MAT_HEDGE, sid)
                sid += 1
            pos += w + gap
    return sid


def make_world(seed: int, terrain_amplitude: float = 0.08, weather: str = "clear",
               level_poses: tuple[np.ndarray, np.ndarray] | None = None) -> World:
    """A small street grid (4×4 blocks) with an S- or L-shaped route through it.

    The terrain's least-squares plane along the route is removed (zero mean height and
    grade). With `level_poses` = (xy (N,2), yaw (N,)), the planar ego poses a scene
    actually drives, the plane is instead set so that the car has zero mean height
    and zero mean pitch/roll over them (`level_terrain`)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x52554249]))  # "RUBI"
    blocks_x = rng.uniform(48.0, 68.0, size=4)
    blocks_y = rng.uniform(48.0, 68.0, size=4)
    xs = 60.0 + np.concatenate([[0.0], np.cumsum(blocks_x)])
    ys = 60.0 + np.concatenate([[0.0], np.cumsum(blocks_y)])
    extent = (float(xs[-1] + 60.0), float(ys[-1] + 60.0))

    # Route: east along ys[2], turn at xs[1] (left or right), then east again at ys[2±1] (S) or
    # keep going north/south (L).
    turn = 1 if rng.random() < 0.5 else -1
    s_shape = rng.random() < 0.7
    j2 = 2 + turn
    centre_line = [(xs[0] - 20.0, ys[2]), (xs[1], ys[2])]
    centre_line += [(xs[1], ys[j2]), (xs[4] + 20.0, ys[j2])] if s_shape else [(xs[1], ys[2 + 2 * turn] - 20.0 * -turn)]
    centre_line = np.array(centre_line, float)
    # offset every segment to the right-hand lane and re-intersect consecutive segments
    lanes = []
    for a, c in zip(centre_line[:-1], centre_line[1:]):
        d = (c - a) / np.linalg.norm(c - a)
        right = np.array([d[1], -d[0]])
        lanes.append((a + EGO_LANE_OFFSET * right, c + EGO_LANE_OFFSET * right, d))
    corners = [lanes[0][0]]
    for (a0, _, d0), (a1, _, d1) in zip(lanes[:-1], lanes[1:]):
        # a0 + s d0 = a1 + u d1 (perpendicular segments)
        A = np.stack([d0, -d1], 1)
        s = np.linalg.solve(A, a1 - a0)[0]
        corners.append(a0 + s * d0)
    corners.append(lanes[-1][1])
    route = make_route(np.array(corners), radius=float(rng.uniform(7.0, 10.0)))

    s_samples = np.linspace(0.0, route.length, 400)
    route_xy, _ = route.pose(s_samples)
    terrain = make_terrain(rng, route_xy, extent, amplitude=terrain_amplitude)
    if level_poses is not None:
        level_terrain(terrain, level_poses[0], level_poses[1], extent)

    b = _Builder()
    sid = 1000
    n_vehicles = n_signs = 0
    inset = ROAD_HALF + SIDEWALK
    for i in range(len(xs) - 1):
        for j in range(len(ys) - 1):
            sid = _block_buildings(b, rng, xs[i] + inset, xs[i + 1] - inset, ys[j] + inset, ys[j + 1] - inset, sid)
    # Occluders along the route's streets: parked cars, street lights, trees.
    for a, c in zip(centre_line[:-1], centre_line[1:]):
        d = (c - a) / np.linalg.norm(c - a)
        n = np.array([-d[1], d[0]])
        L = float(np.linalg.norm(c - a))
        along_x = abs(d[0]) > 0.5
        for side in (-1, 1):
            # parked cars in the parking lane, away from intersections
            u = rng.uniform(2.0, 8.0)
            while u < L:
                p = a + u * d + side * (LANE_WIDTH + PARKING_WIDTH / 2) * n
                near = np.abs(p[0] - xs).min() if along_x else np.abs(p[1] - ys).min()
                if near > inset + 4.0 and rng.random() < 0.6:
                    kind = "van" if rng.random() < 0.15 else "car"
                    length, width, height = vehicle_size(rng, kind)
                    # parked in the travel direction of its side (right-hand traffic), a few the other way
                    ahead = (d[0] if along_x else d[1]) * (1 if side < 0 else -1) > 0
                    front = ahead != (rng.random() < 0.1)
                    hc = float(terrain.height(p[0], p[1]))
                    for lo, hi, m in vehicle_boxes(p, hc, along_x, length, width, height, kind, front,
                                                   rng.uniform(0.04, 0.2)):
                        b.box(lo, hi, m, vehicle_seed(n_vehicles, kind, front))
                    n_vehicles += 1
                u += rng.uniform(5.5, 9.0)
            # street lights near the curb, trees further in
            u = rng.uniform(3.0, 12.0)
            while u < L:
                p = a + u * d + side * (ROAD_HALF + 0.5) * n
                near = np.abs(p[0] - xs).min() if along_x else np.abs(p[1] - ys).min()
                if near > inset + 1.0:
                    b.cylinder(p[0], p[1], 0.12, -1.0, rng.uniform(6.0, 8.0), MAT_POLE, sid)
                    sid += 1
                    if rng.random() < 0.45:  # a traffic sign on the pole, facing along the street
                        z0 = float(terrain.height(p[0], p[1])) + rng.uniform(2.1, 2.6)
                        hw, ht, c = rng.uniform(0.3, 0.4), rng.uniform(0.55, 0.8), p + 0.14 * d
                        ext = np.array([0.02, hw]) if along_x else np.array([hw, 0.02])
                        b.box((*(c - ext), z0), (*(c + ext), z0 + ht), MAT_SIGN, sign_seed(n_signs, 0))
                        n_signs += 1
                    if rng.random() < 0.3:  # a bin or a poster board on the sidewalk
                        kind = 1 if rng.random() < 0.6 else 2
                        c = p + rng.uniform(1.5, 3.0) * d + side * 0.6 * n
                        half = np.array([0.3, 0.3]) if kind == 1 else (
                            np.array([0.7, 0.06]) if along_x else np.array([0.06, 0.7]))
                        top = 0.95 if kind == 1 else 2.1
                        z0 = float(terrain.height(c[0], c[1]))
                        b.box((*(c - half), z0 - 0.3), (*(c + half), z0 + top), MAT_SIGN, sign_seed(n_signs, kind))
                        n_signs += 1
                q = a + (u + rng.uniform(6.0, 10.0)) * d + side * (ROAD_HALF + SIDEWALK - 0.9) * n
                near = np.abs(q[0] - xs).min() if along_x else np.abs(q[1] - ys).min()
                if near > inset + 2.0 and rng.random() < 0.7:
                    trunk = rng.uniform(2.2, 3.5)
                    r = rng.uniform(1.3, 2.3)
                    b.cylinder(q[0], q[1], rng.uniform(0.15, 0.25), -1.0, trunk + 0.5 * r, MAT_TRUNK, sid)
                    b.sphere((q[0], q[1], trunk + 0.8 * r), r, MAT_CROWN, sid)
                    sid += 1
                u += rng.uniform(18.0, 30.0)
    if weather in ("clear", "night"):
        az, el = rng.uniform(0, 2 * np.pi), np.deg2rad(rng.uniform(30.0, 60.0))
    else:
        az, el = 0.0, np.pi / 2
    sun = np.array([math.cos(az) * math.cos(el), math.sin(az) * math.cos(el), math.sin(el)])
    return World(seed, xs, ys, extent, terrain, route, b.build(), weather, sun)


# --------------------------------------------------------------------------- ego on the terrain
WHEELBASE = 2.7
TRACK = 1.6


def ego_on_terrain(terrain: Terrain, xy: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """True world_from_ego (N,4,4) of a car at planar (xy, yaw) resting on the terrain.

    The ego origin (rear axle centre, nuScenes) sits at the mean height of the four
    wheel contacts; the body's x axis follows the front/rear height difference and
    its y axis the left/right one, so the true pose differs from the planar
    nuScenes pose (z = 0, yaw only) by exactly a height offset and a pitch/roll."""
    xy = np.asarray(xy, float).reshape(-1, 2)
    yaw = np.asarray(yaw, float).reshape(-1)
    h, f, l = _wheel_heights(terrain, xy, yaw)  # (N, 4)
    z = h.mean(-1)
    dz_front = (h[:, 2] + h[:, 3] - h[:, 0] - h[:, 1]) / 2
    dz_left = (h[:, 0] + h[:, 2] - h[:, 1] - h[:, 3]) / 2
    x_axis = np.concatenate([f * WHEELBASE, dz_front[:, None]], -1)
    x_axis /= np.linalg.norm(x_axis, axis=-1, keepdims=True)
    y_axis = np.concatenate([l * TRACK, dz_left[:, None]], -1)
    z_axis = np.cross(x_axis, y_axis)
    z_axis /= np.linalg.norm(z_axis, axis=-1, keepdims=True)
    y_axis = np.cross(z_axis, x_axis)
    T = np.zeros((len(z), 4, 4))
    T[:, :3, 0], T[:, :3, 1], T[:, :3, 2] = x_axis, y_axis, z_axis
    T[:, :2, 3] = xy
    T[:, 2, 3] = z
    T[:, 3, 3] = 1.0
    return T


def planar_ego(xy: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """The nuScenes-style ego pose world_from_ego (N,4,4): z = 0, rotation about +z only."""
    xy = np.asarray(xy, float).reshape(-1, 2)
    yaw = np.asarray(yaw, float).reshape(-1)
    T = np.zeros((len(yaw), 4, 4))
    c, s = np.cos(yaw), np.sin(yaw)
    T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = c, -s, s, c
    T[:, 2, 2] = 1.0
    T[:, :2, 3] = xy
    T[:, 3, 3] = 1.0
    return T
