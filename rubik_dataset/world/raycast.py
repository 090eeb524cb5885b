"""Ray casting of the embedded world: first hits of batched rays with its terrain and primitives.

`intersect` (objects, then terrain) and `intersect_terrain` are batched torch
(float64), CPU or CUDA; `cull` and `cull_frustum` are the exact broad phase for the
rays of a camera or of an image tile. Hits carry the geometric normal, material and
texture seed that `render.py` shades.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from rubik_dataset.world.scene import MAT_GROUND, MAT_SKY, Primitives, World


# --------------------------------------------------------------------------- ray intersection
@dataclass
class Hit:
    t: torch.Tensor        # (R,) ray parameter (rays have unit direction: metres along the ray), inf = sky
    normal: torch.Tensor   # (R, 3) unit world normal (geometric, not yet oriented to the camera)
    mat: torch.Tensor      # (R,) material id
    seed: torch.Tensor     # (R,) object texture seed
    anchor: torch.Tensor   # (R, 3) object reference corner (facade texture origin)
    size: torch.Tensor     # (R, 3) object extent: box hi - lo, (r, r, height) of a cylinder, (r, r, r) of a sphere


def _t(a, like: torch.Tensor, dtype=None):
    return torch.as_tensor(a, dtype=dtype or like.dtype, device=like.device)


def cull(world: World, origin: np.ndarray, forward: np.ndarray, cos_half_fov: float,
         max_dist: float = 250.0) -> dict[str, np.ndarray]:
    """Indices of the primitives that can be seen from a camera (bounding-sphere cone test)."""
    p = world.prims
    out = {}
    for name, centres, radii in (
        ("box", (p.box_lo + p.box_hi) / 2, np.linalg.norm(p.box_hi - p.box_lo, axis=-1) / 2),
        (
            "cyl",
            np.stack([p.cyl[:, 0], p.cyl[:, 1], (p.cyl[:, 3] + p.cyl[:, 4]) / 2], -1)
            if len(p.cyl)
            else np.zeros((0, 3)),
            np.hypot(p.cyl[:, 2], (p.cyl[:, 4] - p.cyl[:, 3]) / 2) if len(p.cyl) else np.zeros(0),
        ),
        ("sph", p.sph[:, :3], p.sph[:, 3]),
    ):
        v = centres - origin
        dist = np.linalg.norm(v, axis=-1)
        sin_half = math.sqrt(max(0.0, 1 - cos_half_fov**2))
        # inside the cone widened by the sphere radius: v·f >= |v| cos(a) - r sin(a)... conservative form
        along = v @ forward
        ok = (dist - radii < max_dist) & ((along >= dist * cos_half_fov - radii * (1 + sin_half)) | (dist <= radii))
        out[name] = np.nonzero(ok)[0]
    return out


def _box_corners(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(N, 8, 3) corners of axis-aligned boxes."""
    sel = np.array([[i >> 2 & 1, i >> 1 & 1, i & 1] for i in range(8)], bool)
    return np.where(sel[None], hi[:, None], lo[:, None])


def cull_frustum(
    world: World, origin: np.ndarray, corner_dirs: np.ndarray, max_dist: float = 250.0
) -> dict[str, np.ndarray]:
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
    sph = np.nonzero(
        ~((sd < -s[:, 3:4] - slack).any(-1) | (np.linalg.norm(s[:, :3] - origin, axis=-1) - s[:, 3] >= max_dist))
    )[0]
    return {"box": keep(box_c, box_ctr, box_r), "cyl": keep(cyl_c, cyl_ctr, cyl_r), "sph": sph}


def _cull_bounds(p: Primitives):
    """Corners, bounding-sphere centres and radii of the boxes and cylinders (cached per Primitives)."""
    key = (len(p.box_lo), len(p.cyl))
    cached = p.__dict__.get("_cull_bounds")
    if cached is None or cached[0] != key:
        c = p.cyl.reshape(-1, 5)
        clo = np.stack([c[:, 0] - c[:, 2], c[:, 1] - c[:, 2], c[:, 3]], -1)
        chi = np.stack([c[:, 0] + c[:, 2], c[:, 1] + c[:, 2], c[:, 4]], -1)
        bounds = (
            _box_corners(p.box_lo, p.box_hi),
            (p.box_lo + p.box_hi) / 2,
            np.linalg.norm(p.box_hi - p.box_lo, axis=-1) / 2,
            _box_corners(clo, chi),
            np.stack([c[:, 0], c[:, 1], (c[:, 3] + c[:, 4]) / 2], -1),
            np.hypot(c[:, 2], (c[:, 4] - c[:, 3]) / 2),
        )
        cached = (key, bounds)
        p.__dict__["_cull_bounds"] = cached
    return cached[1]


def _keep_closer(best, rows, new) -> None:
    """In place: where a new hit distance is smaller, take the new (t, normal, material,
    seed, anchor, size) of those `rows`; `best` and `new` are such 6-tuples of tensors."""
    closer = new[0] < best[0][rows]
    for b, n in zip(best, new):
        mask = closer[:, None] if b.dim() == 2 else closer
        b[rows] = torch.where(mask, n, b[rows])


def intersect(
    world: World,
    o: torch.Tensor,
    d: torch.Tensor,
    visible: dict[str, np.ndarray] | None = None,
    t_max: float = 400.0,
    march_steps: int = 10,
    refine_steps: int = 8,
    box_group: int = 16,
    terrain: bool = True,
) -> Hit:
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
    size = torch.zeros((R, 3), dtype=f64, device=dev)
    p = world.prims
    vis = visible or {"box": np.arange(len(p.box_lo)), "cyl": np.arange(len(p.cyl)), "sph": np.arange(len(p.sph))}

    def take(t_new, n_new, m_new, s_new, a_new, z_new, rows=None):
        _keep_closer(
            (best_t, normal, mat, seed, anchor, size),
            slice(None) if rows is None else rows,
            (t_new, n_new, m_new, s_new, a_new, z_new),
        )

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
            grp = order[g0 : g0 + box_group]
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
        cq = (oc**2).sum(-1) - c[None, :, 2] ** 2
        disc = bq**2 - 4 * a * cq
        tc = (-bq - disc.clamp_min(0).sqrt()) / (2 * a)
        zc = o[:, None, 2] + tc * d[:, None, 2]
        ok = (disc >= 0) & (tc > eps) & (zc >= c[None, :, 3]) & (zc <= c[None, :, 4])
        tc = torch.where(ok, tc, _t(math.inf, tc))
        tbest, j = tc.min(-1)
        cj = c[j]
        qp = o + tbest.nan_to_num(0, 0, 0)[:, None] * d
        n = torch.stack(
            [(qp[:, 0] - cj[:, 0]) / cj[:, 2], (qp[:, 1] - cj[:, 1]) / cj[:, 2], torch.zeros_like(tbest)], -1
        )
        n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        jj = _t(idx, j, torch.int64)[j]
        anc = torch.stack([cj[:, 0], cj[:, 1], cj[:, 3]], -1)
        ext = torch.stack([cj[:, 2], cj[:, 2], cj[:, 4] - cj[:, 3]], -1)
        take(tbest, n, _t(p.cyl_mat, j)[jj], _t(p.cyl_seed, j)[jj], anc, ext)

    # spheres
    idx = vis["sph"]
    if len(idx):
        s = _t(p.sph[idx], o)
        oc = o[:, None] - s[None, :, :3]
        bq = (oc * d[:, None]).sum(-1)
        cq = (oc**2).sum(-1) - s[None, :, 3] ** 2
        disc = bq**2 - cq
        ts = -bq - disc.clamp_min(0).sqrt()
        ok = (disc >= 0) & (ts > eps)
        ts = torch.where(ok, ts, _t(math.inf, ts))
        tbest, j = ts.min(-1)
        sj = s[j]
        qp = o + tbest.nan_to_num(0, 0, 0)[:, None] * d
        n = (qp - sj[:, :3]) / sj[:, 3:4]
        jj = _t(idx, j, torch.int64)[j]
        take(tbest, n, _t(p.sph_mat, j)[jj], _t(p.sph_seed, j)[jj], sj[:, :3], sj[:, 3:4].expand(-1, 3))

    far = best_t > t_max
    best_t = torch.where(far, inf, best_t)
    mat = torch.where(far, torch.full_like(mat, MAT_SKY), mat)
    hit = Hit(best_t, normal, mat, seed, anchor, size)
    return intersect_terrain(world, o, d, hit, t_max, march_steps, refine_steps) if terrain else hit


def intersect_terrain(
    world: World,
    o: torch.Tensor,
    d: torch.Tensor,
    hit: Hit,
    t_max: float = 400.0,
    march_steps: int = 10,
    refine_steps: int = 8,
) -> Hit:
    """`hit` (objects only) with the terrain added where it is nearer.

    The terrain needs no culling, so a renderer intersects it once for all rays of an
    image after the per-tile object passes. Downward rays steeper than the terrain's
    steepest slope cross it once in its height band: bracketed directly; grazing rays
    march `march_steps` to bracket the first crossing; then safeguarded Newton."""
    dev = o.device
    best_t, normal, mat, seed, anchor, size = (
        x.clone() for x in (hit.t, hit.normal, hit.mat, hit.seed, hit.anchor, hit.size))

    def take(t_new, n_new, m_new, s_new, a_new, z_new, rows):
        _keep_closer((best_t, normal, mat, seed, anchor, size), rows, (t_new, n_new, m_new, s_new, a_new, z_new))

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
            t = torch.where(
                denom > 0, (lt * -gh + ht * gl) / torch.where(denom > 0, denom, _t(1.0, denom)), (lt + ht) / 2
            )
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
        zero = torch.zeros_like(q)
        take(t_ground, n / n.norm(dim=-1, keepdim=True), m, torch.zeros_like(m), zero, zero, rows)

    return Hit(best_t, normal, mat, seed, anchor, size)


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
    take(t64, n, _t(p.box_mat, j)[jj], _t(p.box_seed, j)[jj], lo64[j], hi64[j] - lo64[j], rows)
