"""Vectorised ray casting of the embedded world: RGB, exact z-depth (inf = sky), exact normals.

Geometry is float64 (raycast.intersect) and includes the traffic at the frame's
timestamp (traffic.world_at); appearance comes from `materials.py` (procedural in
world coordinates, so every camera sees the same surfaces, anti-aliased by pixel
footprint). Shading is in linear light: sun and sky from the normals, darker wall
feet, mirror reflections of the sky on glass, paint and wet roads (view-dependent,
as in photographs), haze and weather; then each camera develops its own image
(`camera.py`: metering, exposure bias, white balance, vignetting, tone curve,
noise). Optional motion blur averages the radiance of several instants of the
exposure; depth and normals are always those at the timestamp. Torch on CPU or
CUDA; no per-pixel Python.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from rubik_dataset.world import camera as CAM
from rubik_dataset.world import materials as M
from rubik_dataset.world import raycast as RC
from rubik_dataset.world import scene as W
from rubik_dataset.world import traffic as TR
from rubik_dataset.world.noise import fbm

Tensor = torch.Tensor
__all__ = ["Rendered", "camera_rays", "render_camera", "trace", "shade", "sky_color"]


# --------------------------------------------------------------------------- light
def sky_color(world: W.World, d: Tensor) -> Tensor:
    """Linear sky radiance along unit directions d (R, 3)."""
    dz = d[:, 2].clamp(-1, 1)
    el = dz.clamp_min(0).sqrt()[:, None]
    if world.weather == "night":
        return (0.004 + 0.006 * (1 - el)) * M.rgb(0.6, 0.7, 1.0, d)
    if world.weather in ("rain", "overcast"):
        horizon, zenith = M.rgb(0.5, 0.52, 0.55, d), M.rgb(0.3, 0.32, 0.36, d)
    else:
        horizon, zenith = M.rgb(0.62, 0.72, 0.85, d), M.rgb(0.1, 0.24, 0.62, d)
    col = horizon * (1 - el) + zenith * el
    k = 1.0 / dz.clamp_min(0.05)  # clouds on a plane far above: soft, low contrast
    cl = fbm(d[:, 0] * k, d[:, 1] * k, 71, 0.8, 4, torch.full_like(dz, 1e-3))
    col = col + (0.12 * cl.clamp_min(0) * (dz > 0))[:, None]
    sun = torch.tensor(world.sun, dtype=torch.float32, device=d.device)
    if world.weather == "clear":  # a glow around the sun (seen in reflections)
        col = col + (2.0 * ((d @ sun).clamp_min(0) ** 64))[:, None] * M.rgb(1.0, 0.9, 0.75, d)
    below = (dz < 0)[:, None]
    return torch.where(below, M.rgb(0.08, 0.08, 0.08, d).expand_as(col), col)


def street_reflection(world: W.World, d: Tensor, P: Tensor) -> Tensor:
    """What a mirror at P sees along d: the sky above ~15° elevation, below it mostly the street's
    other side (buildings: a dim, streaky grey that changes along the street)."""
    sky = sky_color(world, d)
    dz = d[:, 2]
    walls = (0.035 + 0.03 * fbm(P[:, 0] + P[:, 1] + 8.0 * d[:, 0], 5.0 * dz, 74, 0.8, 2,
                                torch.full_like(dz, 1e-3)))[:, None] * M.rgb(1.0, 0.98, 0.95, d)
    if world.weather == "night":
        walls = walls * 0.1
    w = ((0.26 - dz) / 0.12).clamp(0, 1)[:, None] * (dz > -0.02)[:, None]
    return sky * (1 - w) + walls * w


def shade(world: W.World, hit: RC.Hit, o: Tensor, d: Tensor, focal: float) -> Tensor:
    """Linear RGB radiance for every ray (not clamped; the camera develops it)."""
    R = d.shape[0]
    d32 = d.float()
    rgb = torch.zeros((R, 3), dtype=torch.float32, device=d.device)
    sky = ~torch.isfinite(hit.t)
    rgb[sky] = sky_color(world, d32[sky])
    idx = torch.nonzero(~sky)[:, 0]
    if len(idx) == 0:
        return rgb
    t = hit.t[idx]
    # world positions: float32 keeps 0.1 mm at a few hundred metres
    P = (o[idx] + t[:, None] * d[idx]).float()
    N = hit.normal[idx].float()
    dv = d32[idx]
    mat, seed, anchor, size = hit.mat[idx], hit.seed[idx], hit.anchor[idx].float(), hit.size[idx].float()
    cos_i = (N * dv).sum(-1).abs().clamp_min(0.15)
    fp = (t.float() / focal) / cos_i  # metres per pixel on the surface
    albedo = torch.zeros_like(P)
    refl = torch.zeros_like(fp)
    emissive = torch.zeros_like(P)
    for m_ids, fn in (((W.MAT_GROUND,), "ground"), ((W.MAT_FACADE,), "facade"),
                      ((W.MAT_CAR, W.MAT_CAR_GLASS), "vehicle"), (None, "objects")):
        sel = mat >= W.MAT_POLE if m_ids is None else \
            torch.stack([mat == m for m in m_ids]).any(0)
        r = torch.nonzero(sel)[:, 0]
        if len(r) == 0:
            continue
        if fn == "ground":
            albedo[r], refl[r] = M.ground(world, P[r], fp[r])
        elif fn == "facade":
            e = torch.zeros((len(r), 3), device=P.device)
            albedo[r], refl[r] = M.facade(world, P[r], N[r], seed[r], anchor[r], size[r], fp[r], e)
            emissive[r] = e
        elif fn == "vehicle":
            albedo[r], refl[r] = M.vehicle(mat[r], P[r], N[r], seed[r], anchor[r], size[r], fp[r])
        else:
            albedo[r] = M.objects(mat[r], P[r], N[r], seed[r], anchor[r], size[r], fp[r])
    a_lin = CAM.to_linear(albedo)
    # sun + sky light from the normals, darker at the foot of walls
    sun = torch.tensor(world.sun, dtype=torch.float32, device=P.device)
    lam = (N @ sun).clamp_min(0)
    sky_term = 0.5 + 0.5 * N[:, 2]
    occl = 1 - 0.35 * torch.exp(-(P[:, 2] - world.terrain.lo) / 1.0) * (N[:, 2].abs() < 0.5).float()
    if world.weather == "clear":
        light = 0.28 + 0.32 * sky_term + 1.6 * lam
        haze_d, haze_c = 450.0, M.rgb(0.55, 0.65, 0.78, P)
    elif world.weather == "night":
        light = 0.012 + 0.008 * sky_term + 0.01 * lam
        haze_d, haze_c = 200.0, M.rgb(0.004, 0.005, 0.008, P)
    else:
        light = 0.45 + 0.4 * sky_term
        haze_d, haze_c = 140.0 if world.weather == "rain" else 250.0, M.rgb(0.45, 0.47, 0.5, P)
    col = a_lin * (light * occl)[:, None]
    # mirror reflection of the sky (Schlick Fresnel on top of each material's reflectivity)
    r_idx = torch.nonzero(refl > 0)[:, 0]
    if len(r_idx):
        n_r, d_r = N[r_idx], dv[r_idx]
        c = (n_r * d_r).sum(-1)
        n_r = torch.where((c > 0)[:, None], -n_r, n_r)
        c = c.abs()
        mirror = d_r - 2 * (n_r * d_r).sum(-1, keepdim=True) * n_r
        fres = refl[r_idx] + (1 - refl[r_idx]) * (1 - c) ** 5 * 0.5
        env = street_reflection(world, mirror, P[r_idx])
        col[r_idx] = col[r_idx] * (1 - fres[:, None]) + env * fres[:, None]
    if world.weather == "night":
        col = col + emissive * 0.3
    fog = (1 - torch.exp(-t.float() / haze_d))[:, None]
    rgb[idx] = col * (1 - fog) + haze_c * fog
    return rgb


# --------------------------------------------------------------------------- cameras
@dataclass
class Rendered:
    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 z-depth in metres, inf = sky
    normals: np.ndarray  # (H, W, 3) float32 unit normals, camera frame, facing the camera


def camera_rays(K: np.ndarray, cam_from_world: np.ndarray, height: int, width: int, device=None):
    """World ray origins/unit directions (H*W, 3) float64 and the z-component of each unit
    camera-frame ray (z-depth = t * dz). Pixel centres at integer (u, v) (SPEC §1)."""
    Kt = torch.as_tensor(K, dtype=torch.float64, device=device)
    T = torch.as_tensor(cam_from_world, dtype=torch.float64, device=device)
    v, u = torch.meshgrid(
        torch.arange(height, dtype=torch.float64, device=device),
        torch.arange(width, dtype=torch.float64, device=device),
        indexing="ij",
    )
    y = (v - Kt[1, 2]) / Kt[1, 1]
    x = (u - Kt[0, 2] - Kt[0, 1] * y) / Kt[0, 0]
    dc = torch.stack([x, y, torch.ones_like(x)], -1).reshape(-1, 3)
    dc = dc / dc.norm(dim=-1, keepdim=True)
    R, t = T[:3, :3], T[:3, 3]
    d = dc @ R  # = (R^T dc^T)^T
    o = (-R.T @ t).expand_as(d)
    return o, d, dc


def trace(world: W.World, K: np.ndarray, cam_from_world: np.ndarray, height: int, width: int, device=None,
          tile: int = 64) -> tuple[Tensor, Tensor, Tensor]:
    """Linear radiance (H*W, 3), z-depth (H*W,) and camera-frame normals (H*W, 3) of one pinhole
    camera, row-major, for a world as it is (static primitives plus whatever traffic it holds).

    Rays are intersected per image tile against only the objects inside the tile's
    pyramid (`raycast.cull_frustum`: typically 3-20 boxes), then against the terrain all
    at once, then shaded at once; each texture layer only on the pixels that show it."""
    o, d, dc = camera_rays(K, cam_from_world, height, width, device)
    R = torch.as_tensor(cam_from_world[:3, :3], dtype=torch.float64, device=d.device)
    centre = o[0].cpu().numpy()
    focal = float(min(K[0, 0], K[1, 1]))
    # reorder rays tile by tile
    v, u = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    tile_id = (v // tile) * ((width + tile - 1) // tile) + (u // tile)
    order = np.argsort(tile_id.reshape(-1), kind="stable")
    counts = np.bincount(tile_id.reshape(-1))
    order_t = torch.as_tensor(order, device=d.device)
    o, d, dc = o[order_t], d[order_t], dc[order_t]
    dn = d.cpu().numpy()
    # the four corner pixels of each tile (row-major inside the tile), in cyclic order:
    # every ray of the tile lies in the pyramid they span
    n_tx = (width + tile - 1) // tile
    hits = []
    start = 0
    for ti, n in enumerate(counts):
        if n == 0:
            continue
        tw = min(tile, width - (ti % n_tx) * tile)
        th = n // max(tw, 1)
        corners = np.array([0, tw - 1, th * tw - 1, (th - 1) * tw])
        sl = slice(start, start + n)
        vis = RC.cull_frustum(world, centre, dn[start + corners])
        hits.append(RC.intersect(world, o[sl], d[sl], vis, terrain=False))
        start += n
    hit = RC.Hit(*(torch.cat([getattr(h, f) for h in hits]) for f in ("t", "normal", "mat", "seed", "anchor", "size")))
    hit = RC.intersect_terrain(world, o, d, hit)  # the terrain needs no culling: all rays at once
    rgb = shade(world, hit, o, d, focal)
    depth = hit.t * dc[:, 2]
    n_cam = hit.normal @ R.T
    flip = (n_cam * dc).sum(-1) > 0  # face the camera: N · X < 0
    n_cam = torch.where(flip[:, None], -n_cam, n_cam)
    n_cam = torch.where(torch.isfinite(hit.t)[:, None], n_cam, torch.zeros_like(n_cam))
    inv = torch.empty_like(order_t)
    inv[order_t] = torch.arange(len(order_t), device=d.device)
    return rgb[inv], depth[inv], n_cam[inv]


def render_camera(
    world: W.World, K: np.ndarray, cam_from_world: np.ndarray, height: int, width: int, device=None, tile: int = 64,
    time_us: int | None = None, response: CAM.Response = CAM.NEUTRAL, blur: tuple = (),
) -> Rendered:
    """Render one camera (true pose) at `time_us` (None: the static world only) into RGB, z-depth
    and camera-frame normals. `blur`: extra (cam_from_world, time_us) instants of the exposure
    whose radiance is averaged with the timestamp's (motion blur); the truth is the timestamp's."""
    rad, depth, n_cam = trace(TR.world_at(world, time_us), K, cam_from_world, height, width, device, tile)
    if blur:
        for T_b, t_b in blur:
            rad = rad + trace(TR.world_at(world, t_b), K, T_b, height, width, device, tile)[0]
        rad = rad / (1 + len(blur))
    return Rendered(
        CAM.develop(rad, response, K, height, width),
        depth.reshape(height, width).float().cpu().numpy(),
        n_cam.reshape(height, width, 3).float().cpu().numpy(),
    )
