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
MAT_SKY, MAT_GROUND, MAT_FACADE, MAT_ROOF, MAT_CAR, MAT_CAR_GLASS, MAT_POLE, MAT_TRUNK, MAT_CROWN = range(9)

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

    def ground_class(self, x, y):
        """0 road, 1 sidewalk, 2 lot (torch or NumPy); plus distances to the nearest street centre lines."""
        lib = torch if isinstance(x, torch.Tensor) else np
        xs = lib.as_tensor(self.xs, dtype=x.dtype, device=x.device) if lib is torch else self.xs
        ys = lib.as_tensor(self.ys, dtype=y.dtype, device=y.device) if lib is torch else self.ys
        dx = lib.abs(x[..., None] - xs).min(-1)
        dy = lib.abs(y[..., None] - ys).min(-1)
        if lib is torch:
            dx, dy = dx.values, dy.values
        d = lib.minimum(dx, dy)
        cls = lib.where(d < ROAD_HALF, 0, lib.where(d < ROAD_HALF + SIDEWALK, 1, 2))
        return cls, dx, dy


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
            pos += w + (rng.uniform(1.5, 4.0) if rng.random() < 0.2 else 0.0)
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
                    length, width = rng.uniform(3.9, 4.8), rng.uniform(1.7, 1.9)
                    hx, hy = (length / 2, width / 2) if along_x else (width / 2, length / 2)
                    hc = float(terrain.height(p[0], p[1]))
                    b.box((p[0] - hx, p[1] - hy, hc - 0.3), (p[0] + hx, p[1] + hy, hc + 0.95), MAT_CAR, sid)
                    cx, cy = 0.75 * hx if along_x else 0.9 * hx, 0.9 * hy if along_x else 0.75 * hy
                    off = rng.uniform(-0.3, 0.1) * (hx if along_x else hy)
                    ox, oy = (off, 0.0) if along_x else (0.0, off)
                    b.box((p[0] + ox - cx, p[1] + oy - cy, hc + 0.95), (p[0] + ox + cx, p[1] + oy + cy, hc + 1.5),
                          MAT_CAR_GLASS, sid)
                    sid += 1
                u += rng.uniform(5.5, 9.0)
            # street lights near the curb, trees further in
            u = rng.uniform(3.0, 12.0)
            while u < L:
                p = a + u * d + side * (ROAD_HALF + 0.5) * n
                near = np.abs(p[0] - xs).min() if along_x else np.abs(p[1] - ys).min()
                if near > inset + 1.0:
                    b.cylinder(p[0], p[1], 0.12, -1.0, rng.uniform(6.0, 8.0), MAT_POLE, sid)
                    sid += 1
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


# --------------------------------------------------------------------------- ray intersection
@dataclass
class Hit:
    t: torch.Tensor        # (R,) ray parameter (rays have unit direction: metres along the ray), inf = sky
    normal: torch.Tensor   # (R, 3) unit world normal (geometric, not yet oriented to the camera)
    mat: torch.Tensor      # (R,) material id
    seed: torch.Tensor     # (R,) object texture seed
    anchor: torch.Tensor   # (R, 3) object reference corner (facade texture origin)


def _t(a, like: torch.Tensor, dtype=None):
    return torch.as_tensor(a, dtype=dtype or like.dtype, device=like.device)


def cull(world: World, origin: np.ndarray, forward: np.ndarray, cos_half_fov: float,
         max_dist: float = 250.0) -> dict[str, np.ndarray]:
    """Indices of the primitives that can be seen from a camera (bounding-sphere cone test)."""
    p = world.prims
    out = {}
    for name, centres, radii in (
        ("box", (p.box_lo + p.box_hi) / 2, np.linalg.norm(p.box_hi - p.box_lo, axis=-1) / 2),
        ("cyl", np.stack([p.cyl[:, 0], p.cyl[:, 1], (p.cyl[:, 3] + p.cyl[:, 4]) / 2], -1) if len(p.cyl) else np.zeros((0, 3)),
         np.hypot(p.cyl[:, 2], (p.cyl[:, 4] - p.cyl[:, 3]) / 2) if len(p.cyl) else np.zeros(0)),
        ("sph", p.sph[:, :3], p.sph[:, 3]),
    ):
        v = centres - origin
        dist = np.linalg.norm(v, axis=-1)
        sin_half = math.sqrt(max(0.0, 1 - cos_half_fov ** 2))
        # inside the cone widened by the sphere radius: v·f >= |v| cos(a) - r sin(a)... conservative form
        along = v @ forward
        ok = (dist - radii < max_dist) & ((along >= dist * cos_half_fov - radii * (1 + sin_half)) | (dist <= radii))
        out[name] = np.nonzero(ok)[0]
    return out


def _box_corners(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(N, 8, 3) corners of axis-aligned boxes."""
    sel = np.array([[i >> 2 & 1, i >> 1 & 1, i & 1] for i in range(8)], bool)
    return np.where(sel[None], hi[:, None], lo[:, None])


def cull_frustum(world: World, origin: np.ndarray, corner_dirs: np.ndarray,
                 max_dist: float = 250.0) -> dict[str, np.ndarray]:
    """Indices of the primitives that rays inside a convex pyramid can hit.

    `corner_dirs` (4, 3) are the directions of the pyramid's edges in cyclic order (the
    extreme rays of an image tile; every ray of the tile is a positive combination of
    them). A primitive is dropped when its bounding box (sphere) lies entirely outside
    one side plane, which is exact and much tighter than a bounding-sphere cone for long
    buildings; the distance limit is `cull`'s."""
    axis = corner_dirs.sum(0)
    normals = np.cross(corner_dirs, np.roll(corner_dirs, -1, axis=0))  # (4, 3), through the apex
    normals *= np.where(normals @ axis < 0, -1.0, 1.0)[:, None]
    normals /= np.maximum(np.linalg.norm(normals, axis=-1, keepdims=True), 1e-300)
    slack = 1e-6
    box_c, box_ctr, box_r, cyl_c, cyl_ctr, cyl_r = _cull_bounds(world.prims)
    s = world.prims.sph
    plane_off = normals @ origin  # a point X is outside side i when normals[i] · X < plane_off[i]

    def keep(corners, centres, radii):
        outside = ((corners @ normals.T) < plane_off - slack).all(1).any(-1)
        far = np.linalg.norm(centres - origin, axis=-1) - radii >= max_dist
        return np.nonzero(~(outside | far))[0]

    sd = s[:, :3] @ normals.T - plane_off  # (N, 4) signed distances of the sphere centres
    sph = np.nonzero(~((sd < -s[:, 3:4] - slack).any(-1)
                       | (np.linalg.norm(s[:, :3] - origin, axis=-1) - s[:, 3] >= max_dist)))[0]
    return {"box": keep(box_c, box_ctr, box_r), "cyl": keep(cyl_c, cyl_ctr, cyl_r), "sph": sph}


def _cull_bounds(p: Primitives):
    """Corners, bounding-sphere centres and radii of the boxes and cylinders (cached per Primitives)."""
    key = (len(p.box_lo), len(p.cyl))
    cached = p.__dict__.get("_cull_bounds")
    if cached is None or cached[0] != key:
        c = p.cyl.reshape(-1, 5)
        clo = np.stack([c[:, 0] - c[:, 2], c[:, 1] - c[:, 2], c[:, 3]], -1)
        chi = np.stack([c[:, 0] + c[:, 2], c[:, 1] + c[:, 2], c[:, 4]], -1)
        bounds = (_box_corners(p.box_lo, p.box_hi), (p.box_lo + p.box_hi) / 2,
                  np.linalg.norm(p.box_hi - p.box_lo, axis=-1) / 2,
                  _box_corners(clo, chi), np.stack([c[:, 0], c[:, 1], (c[:, 3] + c[:, 4]) / 2], -1),
                  np.hypot(c[:, 2], (c[:, 4] - c[:, 3]) / 2))
        cached = (key, bounds)
        p.__dict__["_cull_bounds"] = cached
    return cached[1]



def _keep_closer(best, rows, new) -> None:
    """In place: where a new hit distance is smaller, take the new (t, normal, material,
    seed, anchor) of those `rows`; `best` and `new` are such 5-tuples of tensors."""
    closer = new[0] < best[0][rows]
    for b, n in zip(best, new):
        mask = closer[:, None] if b.dim() == 2 else closer
        b[rows] = torch.where(mask, n, b[rows])

def intersect(world: World, o: torch.Tensor, d: torch.Tensor, visible: dict[str, np.ndarray] | None = None,
              t_max: float = 400.0, march_steps: int = 10, refine_steps: int = 8, box_group: int = 16,
              terrain: bool = True) -> Hit:
    """First hit of rays o + t d (R,3) float64 (unit d) with the world.

    Objects first (their nearest hit bounds the terrain search), then, unless
    `terrain=False`, the terrain on the downward rays that can still reach it
    (`intersect_terrain`: the first crossing of z(t) = h(x(t), y(t)) to ~1e-11 m)."""
    R = o.shape[0]
    dev, f64 = o.device, o.dtype
    inf = torch.full((R,), math.inf, dtype=f64, device=dev)
    best_t = inf.clone()
    normal = torch.zeros((R, 3), dtype=f64, device=dev)
    normal[:, 2] = 1
    mat = torch.full((R,), MAT_SKY, dtype=torch.int64, device=dev)
    seed = torch.zeros((R,), dtype=torch.int64, device=dev)
    anchor = torch.zeros((R, 3), dtype=f64, device=dev)
    p = world.prims
    vis = visible or {"box": np.arange(len(p.box_lo)), "cyl": np.arange(len(p.cyl)), "sph": np.arange(len(p.sph))}

    def take(t_new, n_new, m_new, s_new, a_new, rows=None):
        _keep_closer((best_t, normal, mat, seed, anchor), slice(None) if rows is None else rows,
                     (t_new, n_new, m_new, s_new, a_new))

    eps = 1e-6
    # boxes, nearest first in groups: a ray already hit closer than the next group's
    # nearest box is done (street canyons stop most rays within the first groups)
    idx = vis["box"]
    if len(idx):
        o0 = o[0].cpu().numpy()
        spread = float((o - o[0]).norm(dim=-1).max())
        gap = np.maximum(np.maximum(p.box_lo[idx] - o0, o0 - p.box_hi[idx]), 0.0)
        near = np.linalg.norm(gap, axis=-1) - spread
        order = np.argsort(near, kind="stable")
        # a downward ray is under the terrain beyond t_under: nothing there can be seen
        dz = d[:, 2]
        t_under = torch.where(dz < -1e-9, (o[:, 2] - world.terrain.lo) / -dz.clamp(max=-1e-9), _t(math.inf, dz))
        for g0 in range(0, len(order), box_group):
            grp = order[g0:g0 + box_group]
            g_near = float(near[grp].min())
            g_top = float(p.box_hi[idx[grp], 2].max())
            # skip rays already stopped before this group, under the ground, or above its roofs
            live = (torch.minimum(best_t, t_under) > g_near) & ~((dz >= 0) & (o[:, 2] + g_near * dz > g_top))
            rows = torch.nonzero(live)[:, 0]
            if len(rows) == 0:
                continue
            _boxes(p, idx[grp], o[rows], d[rows], rows, take, eps)

    # vertical cylinders (side surface only; their tops are above the cameras or under crowns)
    idx = vis["cyl"]
    if len(idx):
        c = _t(p.cyl[idx], o)
        oc = o[:, None, :2] - c[None, :, :2]
        a = (d[:, None, :2] ** 2).sum(-1).clamp_min(1e-12)
        bq = 2 * (oc * d[:, None, :2]).sum(-1)
        cq = (oc ** 2).sum(-1) - c[None, :, 2] ** 2
        disc = bq ** 2 - 4 * a * cq
        tc = (-bq - disc.clamp_min(0).sqrt()) / (2 * a)
        zc = o[:, None, 2] + tc * d[:, None, 2]
        ok = (disc >= 0) & (tc > eps) & (zc >= c[None, :, 3]) & (zc <= c[None, :, 4])
        tc = torch.where(ok, tc, _t(math.inf, tc))
        tbest, j = tc.min(-1)
        cj = c[j]
        qp = o + tbest.nan_to_num(0, 0, 0)[:, None] * d
        n = torch.stack([(qp[:, 0] - cj[:, 0]) / cj[:, 2], (qp[:, 1] - cj[:, 1]) / cj[:, 2], torch.zeros_like(tbest)], -1)
        n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        jj = _t(idx, j, torch.int64)[j]
        anc = torch.stack([cj[:, 0], cj[:, 1], cj[:, 3]], -1)
        take(tbest, n, _t(p.cyl_mat, j)[jj], _t(p.cyl_seed, j)[jj], anc)

    # spheres
    idx = vis["sph"]
    if len(idx):
        s = _t(p.sph[idx], o)
        oc = o[:, None] - s[None, :, :3]
        bq = (oc * d[:, None]).sum(-1)
        cq = (oc ** 2).sum(-1) - s[None, :, 3] ** 2
        disc = bq ** 2 - cq
        ts = -bq - disc.clamp_min(0).sqrt()
        ok = (disc >= 0) & (ts > eps)
        ts = torch.where(ok, ts, _t(math.inf, ts))
        tbest, j = ts.min(-1)
        sj = s[j]
        qp = o + tbest.nan_to_num(0, 0, 0)[:, None] * d
        n = (qp - sj[:, :3]) / sj[:, 3:4]
        jj = _t(idx, j, torch.int64)[j]
        take(tbest, n, _t(p.sph_mat, j)[jj], _t(p.sph_seed, j)[jj], sj[:, :3])

    far = best_t > t_max
    best_t = torch.where(far, inf, best_t)
    mat = torch.where(far, torch.full_like(mat, MAT_SKY), mat)
    hit = Hit(best_t, normal, mat, seed, anchor)
    return intersect_terrain(world, o, d, hit, t_max, march_steps, refine_steps) if terrain else hit


def intersect_terrain(world: World, o: torch.Tensor, d: torch.Tensor, hit: Hit, t_max: float = 400.0,
                      march_steps: int = 10, refine_steps: int = 8) -> Hit:
    """`hit` (objects only) with the terrain added where it is nearer.

    The terrain needs no culling, so a renderer intersects it once for all rays of an
    image after the per-tile object passes. Downward rays steeper than the terrain's
    steepest slope cross it once in its height band: bracketed directly; grazing rays
    march `march_steps` to bracket the first crossing; then safeguarded Newton."""
    dev = o.device
    best_t, normal, mat, seed, anchor = (x.clone() for x in (hit.t, hit.normal, hit.mat, hit.seed, hit.anchor))

    def take(t_new, n_new, m_new, s_new, a_new, rows):
        _keep_closer((best_t, normal, mat, seed, anchor), rows, (t_new, n_new, m_new, s_new, a_new))

    # terrain, on the downward rays that reach the terrain's height band before any object
    ter = world.terrain
    dz_all = d[:, 2]
    down = dz_all < -1e-9
    t0_all = ((o[:, 2] - ter.hi) / -torch.where(down, dz_all, _t(-1.0, dz_all))).clamp_min(0.0)
    rows = torch.nonzero(down & (t0_all < torch.minimum(best_t, _t(t_max, best_t))))[:, 0]
    if len(rows):
        oo, dd = o[rows], d[rows]
        t0 = t0_all[rows]
        t1 = torch.minimum(((oo[:, 2] - ter.lo) / -dd[:, 2]), torch.minimum(best_t[rows], _t(t_max, t0)))

        def g(t, oo, dd):  # height of the ray above the terrain at t
            q = oo + t[:, None] * dd
            return q[:, 2] - ter.height_grad(q[:, 0], q[:, 1], grad=False)[0]

        # Rays steeper than the terrain's steepest slope cross it exactly once in [t0, t1]
        # (g is strictly decreasing): bracket directly. Only grazing rays need the march.
        ga = g(t0, oo, dd)
        g1 = g(t1, oo, dd)
        hyp = dd[:, :2].norm(dim=-1)
        mono = dd[:, 2] + ter.max_slope() * hyp * (1 + 1e-6) + 1e-12 < 0
        lo_t, hi_t, g_lo, g_hi = t0.clone(), t1.clone(), ga.clone(), g1.clone()
        found = mono & (ga > 0) & (g1 <= 0)
        sub = torch.nonzero(~mono)[:, 0]
        if len(sub):
            s0, s1, ta, gs = t0[sub], t1[sub], t0[sub], ga[sub]
            lo_s, hi_s, glo_s, ghi_s = s0.clone(), s1.clone(), gs.clone(), torch.zeros_like(gs)
            fs = torch.zeros(len(sub), dtype=torch.bool, device=dev)
            os_, ds_ = oo[sub], dd[sub]
            for k in range(1, march_steps + 1):
                tb = s0 + (s1 - s0) * (k / march_steps)
                gb = g(tb, os_, ds_)
                new = (~fs) & (gs > 0) & (gb <= 0)
                lo_s, hi_s = torch.where(new, ta, lo_s), torch.where(new, tb, hi_s)
                glo_s, ghi_s = torch.where(new, gs, glo_s), torch.where(new, gb, ghi_s)
                fs |= new
                ta, gs = tb, gb
            lo_t[sub], hi_t[sub], g_lo[sub], g_hi[sub], found[sub] = lo_s, hi_s, glo_s, ghi_s, fs
        # Newton on the bracketed rays from the secant point of the bracket, falling back to
        # bisection whenever a step leaves the bracket (g is smooth and nearly linear along
        # a ray: 3-4 steps reach rounding level); a ray leaves once its residual is < 1e-11 m
        act = torch.nonzero(found)[:, 0]
        if len(act):
            oa, da = oo[act], dd[act]
            lt, ht, gl, gh = lo_t[act], hi_t[act], g_lo[act], g_hi[act]
            denom = gl - gh
            t = torch.where(denom > 0, (lt * -gh + ht * gl) / torch.where(denom > 0, denom, _t(1.0, denom)),
                            (lt + ht) / 2)
            t_fin = t.clone()
            live = torch.arange(len(act), device=dev)  # rays not yet converged
            for _ in range(refine_steps + 4):
                q = oa + t[:, None] * da
                hq, (gx, gy) = ter.height_grad(q[:, 0], q[:, 1])
                gm = q[:, 2] - hq
                t_fin[live] = t
                todo = gm.abs() >= 1e-11
                if not bool(todo.any()):
                    break
                pos = gm > 0
                lt = torch.where(pos, t, lt)
                ht = torch.where(pos, ht, t)
                slope = da[:, 2] - gx * da[:, 0] - gy * da[:, 1]
                tn = t - gm / torch.where(slope < 0, slope, _t(-1.0, slope))
                ok = (slope < 0) & (tn >= lt) & (tn <= ht)
                t = torch.where(ok, tn, (lt + ht) / 2)
                keep = torch.nonzero(todo)[:, 0]
                live, oa, da, lt, ht, t = live[keep], oa[keep], da[keep], lt[keep], ht[keep], t[keep]
            lo_t[act], hi_t[act] = t_fin, t_fin
            g_lo[act], g_hi[act] = 0.0, 0.0
        t_ground = torch.where(found, torch.where(g_lo.abs() < g_hi.abs(), lo_t, hi_t), _t(math.inf, t0))
        q = oo + t_ground.nan_to_num(0, 0, 0)[:, None] * dd
        m = torch.full((len(rows),), MAT_GROUND, dtype=torch.int64, device=dev)
        _, (gx, gy) = ter.height_grad(q[:, 0], q[:, 1])
        n = torch.stack([-gx, -gy, torch.ones_like(gx)], -1)
        take(t_ground, n / n.norm(dim=-1, keepdim=True), m, torch.zeros_like(m), torch.zeros_like(q), rows)

    return Hit(best_t, normal, mat, seed, anchor)


def _boxes(p: Primitives, idx: np.ndarray, o: torch.Tensor, d: torch.Tensor, rows, take, eps: float) -> None:
    """Slab test in float32 (relative to the ray origin), exact float64 t for the winning face."""
    lo64 = _t(p.box_lo[idx], o)
    hi64 = _t(p.box_hi[idx], o)
    d32 = d.float()
    inv = 1.0 / torch.where(d32.abs() < 1e-12, torch.full_like(d32, 1e-12), d32)
    o32 = o.float()
    ta_ = (lo64.float()[None] - o32[:, None]) * inv[:, None]
    tb_ = (hi64.float()[None] - o32[:, None]) * inv[:, None]
    tn, axis = torch.minimum(ta_, tb_).max(-1)
    tfar = torch.maximum(ta_, tb_).amin(-1)
    tn = torch.where((tfar >= tn) & (tn > eps), tn, torch.full_like(tn, math.inf))
    tbest, j = tn.min(-1)
    hitb = torch.isfinite(tbest)
    ax = axis.gather(1, j[:, None])
    d_ax = d.gather(1, ax)[:, 0]
    plane = torch.where(d_ax > 0, lo64[j].gather(1, ax)[:, 0], hi64[j].gather(1, ax)[:, 0])
    t64 = (plane - o.gather(1, ax)[:, 0]) / torch.where(d_ax == 0, _t(1e-300, d_ax), d_ax)
    t64 = torch.where(hitb, t64, _t(math.inf, t64))
    n = torch.zeros_like(d)
    n.scatter_(1, ax, -torch.sign(d_ax)[:, None])
    jj = _t(idx, j, torch.int64)[j]
    take(t64, n, _t(p.box_mat, j)[jj], _t(p.box_seed, j)[jj], lo64[j], rows)
