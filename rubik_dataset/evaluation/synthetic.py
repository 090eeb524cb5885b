"""Synthetic two-view problems with known answers, for tests and benchmarks/bench_pose.py.

`random_problem` gives matches of random 3-D points seen by two cameras with
different intrinsics; `street_problem` ray-casts a street-like scene (ground,
façades, a far wall) into exact depth maps at a lower working resolution, as in
a release, and draws matches from image-1 pixels that camera 2 sees.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import make_pose, project, rescale_intrinsics, yaw_rotation

NUSC_K = np.array([[1266.4, 0.0, 816.3], [0.0, 1266.4, 491.5], [0.0, 0.0, 1.0]])


@dataclass
class Problem:
    kpts1: np.ndarray
    kpts2: np.ndarray
    K1: np.ndarray
    K2: np.ndarray
    T: np.ndarray              # cam2_from_cam1 (4×4, metres)
    size: tuple[int, int]      # (W, H) of both images
    depth1: np.ndarray | None = None   # exact z-depth at the working resolution
    depth2: np.ndarray | None = None
    K_depth1: np.ndarray | None = None
    K_depth2: np.ndarray | None = None
    is_outlier: np.ndarray | None = None


def relative_motion(yaw_deg: float = 8.0, t=(0.8, 0.05, 4.0)) -> np.ndarray:
    """cam2_from_cam1 for a camera that turns by `yaw_deg` about its y axis and moves by t (camera-1 frame)."""
    # yaw_rotation turns about z; conjugate to the camera's vertical (y) axis
    P = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])
    R12 = P.T @ np.asarray(yaw_rotation(np.deg2rad(yaw_deg))) @ P   # camera 2 orientation in camera-1 frame
    c2 = np.asarray(t, dtype=np.float64)                            # camera 2 centre in camera-1 frame
    R = R12.T
    return np.asarray(make_pose(R, -R @ c2))


def _add_noise(rng, k1, k2, size, noise_px, outliers):
    k1 = k1 + rng.normal(0, noise_px, k1.shape) if noise_px else k1.copy()
    k2 = k2 + rng.normal(0, noise_px, k2.shape) if noise_px else k2.copy()
    bad = rng.random(len(k1)) < outliers
    k2[bad] = rng.uniform([0, 0], [size[0] - 1, size[1] - 1], (int(bad.sum()), 2))
    return k1, k2, bad


def random_problem(n: int = 400, noise_px: float = 0.0, outliers: float = 0.0, seed: int = 0,
                   T: np.ndarray | None = None, K2_scale: float = 0.8, size=(1600, 900)) -> Problem:
    """Random points 4-40 m in front of camera 1 that project into both images."""
    rng = np.random.default_rng(seed)
    T = relative_motion() if T is None else np.asarray(T, dtype=np.float64)
    K1 = NUSC_K.copy()
    K2 = NUSC_K.copy()
    K2[0, 0] *= K2_scale
    K2[1, 1] *= K2_scale * 1.01
    K2[0, 2] += 12.0
    k1s, k2s = [], []
    while sum(len(k) for k in k1s) < n:
        u = rng.uniform(0, size[0] - 1, 4 * n)
        v = rng.uniform(0, size[1] - 1, 4 * n)
        z = rng.uniform(4, 40, 4 * n)
        X1 = np.stack([(u - K1[0, 2]) / K1[0, 0] * z, (v - K1[1, 2]) / K1[1, 1] * z, z], 1)
        X2 = X1 @ T[:3, :3].T + T[:3, 3]
        uv2, z2 = (np.asarray(a) for a in project(X2, K2))
        ok = (z2 > 0.5) & (uv2[:, 0] >= 0) & (uv2[:, 0] <= size[0] - 1) & (uv2[:, 1] >= 0) & (uv2[:, 1] <= size[1] - 1)
        k1s.append(np.stack([u, v], 1)[ok])
        k2s.append(uv2[ok])
    k1, k2 = np.concatenate(k1s)[:n], np.concatenate(k2s)[:n]
    k1, k2, bad = _add_noise(rng, k1, k2, size, noise_px, outliers)
    return Problem(k1, k2, K1, K2, T, tuple(size), is_outlier=bad)


# street scene: planes n·X = d in camera-1 coordinates (OpenCV: y down)
STREET_PLANES = (
    (np.array([0.0, 1.0, 0.0]), 1.6),     # ground, 1.6 m below the camera
    (np.array([1.0, 0.0, 0.0]), 7.0),     # right façade
    (np.array([-1.0, 0.0, 0.0]), 6.0),    # left façade
    (np.array([0.0, 0.0, 1.0]), 45.0),    # far wall
)


def raycast_depth(K: np.ndarray, cam_from_cam1: np.ndarray, size: tuple[int, int], planes=STREET_PLANES) -> np.ndarray:
    """Exact z-depth of the first plane hit by each pixel's ray (NaN where none)."""
    w, h = size
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    best = raycast_depth_points(K, cam_from_cam1, np.stack([u.ravel(), v.ravel()], 1), planes).reshape(h, w)
    return np.where(np.isfinite(best), best, np.nan)


def street_problem(n: int = 500, noise_px: float = 0.0, outliers: float = 0.0, seed: int = 0,
                   T: np.ndarray | None = None, size=(1600, 900), depth_size=(400, 225),
                   max_range: float = 60.0) -> Problem:
    """Matches with exact depth maps at `depth_size` (like a release's working resolution)."""
    rng = np.random.default_rng(seed)
    T = relative_motion() if T is None else np.asarray(T, dtype=np.float64)
    K = np.asarray(rescale_intrinsics(NUSC_K, size[0] / 1600, size[1] / 900))
    s = depth_size[0] / size[0], depth_size[1] / size[1]
    Kd = np.asarray(rescale_intrinsics(K, *s))
    D1 = raycast_depth(Kd, np.eye(4), depth_size)
    D2 = raycast_depth(Kd, T, depth_size)
    # sample image-1 points at full resolution with depth from the same scene (exact)
    u = rng.uniform(0, size[0] - 1, 8 * n)
    v = rng.uniform(0, size[1] - 1, 8 * n)
    full1 = raycast_depth_points(K, np.eye(4), np.stack([u, v], 1))
    X1 = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], 1) * full1[:, None]
    X2 = X1 @ T[:3, :3].T + T[:3, 3]
    uv2, z2 = (np.asarray(a) for a in project(X2, K))
    inside = (z2 > 0.5) & (uv2[:, 0] >= 0) & (uv2[:, 0] <= size[0] - 1) & (uv2[:, 1] >= 0) & (uv2[:, 1] <= size[1] - 1)
    vis = np.zeros_like(inside)
    vis[inside] = np.abs(raycast_depth_points(K, T, uv2[inside]) - z2[inside]) < 1e-6 * z2[inside] + 1e-6
    ok = vis & (full1 < max_range)
    k1, k2 = np.stack([u, v], 1)[ok][:n], uv2[ok][:n]
    k1, k2, bad = _add_noise(rng, k1, k2, size, noise_px, outliers)
    return Problem(k1, k2, K, K.copy(), T, tuple(size), D1, D2, Kd, Kd.copy(), bad)


def raycast_depth_points(K, cam_from_cam1, uv, planes=STREET_PLANES) -> np.ndarray:
    """z-depth of the first plane hit by the rays of pixels uv (N,2); inf where none."""
    rays = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(uv))], 1)
    R, t = cam_from_cam1[:3, :3], cam_from_cam1[:3, 3]
    best = np.full(len(uv), np.inf)
    for n1, d1 in planes:
        # plane in this camera: n = R n1, n·X = d1 + n·t
        nn = R @ n1
        d = d1 + nn @ t
        denom = rays @ nn
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = d / denom
        best = np.minimum(best, np.where((denom != 0) & (lam > 0), lam, np.inf))
    return best


def covisible_labels(K_depth: np.ndarray, T: np.ndarray, depth_size, planes=STREET_PLANES) -> tuple[np.ndarray, np.ndarray]:
    """Exact SPEC §2 labels of the street scene at the depth resolution (2 co-visible, 0 outside, 1 occluded)."""
    from ..geometry import invert_pose

    out = []
    for src, dst in ((np.eye(4), T), (T, np.eye(4))):
        w, h = depth_size
        D = raycast_depth(K_depth, src, depth_size, planes)
        v, u = np.mgrid[0:h, 0:w].astype(np.float64)
        X = np.stack([(u - K_depth[0, 2]) / K_depth[0, 0], (v - K_depth[1, 2]) / K_depth[1, 1], np.ones_like(u)], -1) * D[..., None]
        rel = dst @ invert_pose(src)
        Y = X.reshape(-1, 3) @ rel[:3, :3].T + rel[:3, 3]
        uv, z = (np.asarray(a) for a in project(Y, K_depth))
        inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)
        lab = np.zeros(len(Y), dtype=np.uint8)
        zz = np.full(len(Y), np.nan)
        zz[inside] = raycast_depth_points(K_depth, dst, uv[inside], planes)
        lab[inside] = 1
        lab[inside & (np.abs(zz - z) < 1e-6 * np.abs(z) + 1e-6)] = 2
        lab[~np.isfinite(D.reshape(-1))] = 3
        out.append(lab.reshape(h, w))
    return out[0], out[1]
