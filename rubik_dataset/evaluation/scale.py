"""Metric scale of a unit-translation pose from per-image metric depth (SPEC §5).

Both images' matches are back-projected with the depth at their nearest depth
pixel, X1 and X2, and the scale s >= 0 of `t = s t̂` is fitted so that
`R X1 + s t̂ ≈ X2`.

Methods:
- ``"paper"``: the authors' released code, transcribed: every match (not only the
  inliers), rounded pixel coordinates, `scipy.optimize.least_squares` started at
  s = 1 on the *Huber values* ρ(r_i) with bounds [0, ∞). least_squares squares
  what it is given, so this minimises Σ ρ(r_i)², a quartic-in-r cost that is
  flat near the optimum and stops early: biased even on exact depth (measured in
  benchmarks/bench_pose.py and docs/evaluation.md).
- ``"huber"``: the cost the paper describes, Σ ρ_δ(‖R X1 + s t̂ − X2‖), minimised
  exactly (the cost is convex in s: IRLS, then projection onto s >= 0), started
  from the median of the per-match scales.
- ``"ransac"``: 1-D RANSAC on the per-match closed-form scales (every candidate
  scored by the number of matches within δ), then the Huber fit on the consensus
  set; robust to wrong matches and wrong depth (e.g. sky, moving objects).

``"huber"`` and ``"ransac"`` use only the pose inliers when `inliers` is given and
back-project the sub-pixel keypoints. Every method ignores matches whose depth is
unknown (NaN / <= 0) in either image.
"""
from __future__ import annotations

import math

import numpy as np

from rubik_dataset.geometry import check_intrinsics, check_rotation

SCALE_METHODS = ("paper", "huber", "ransac")


def keypoints_to_depth(kpts, image_size: tuple[int, int], depth_shape: tuple[int, int]) -> np.ndarray:
    """Original-image pixels -> pixel coordinates of a depth map of shape (H_d, W_d) (SPEC §1:
    u -> s (u + 0.5) - 0.5). A map at the image's own size gets the keypoints unchanged (what the
    authors' code samples their native maps at)."""
    (w, h), (hd, wd) = image_size, depth_shape
    k = np.asarray(kpts, dtype=np.float64).reshape(-1, 2)
    if (wd, hd) == (w, h):
        return k.copy()
    return np.array([wd / w, hd / h]) * (k + 0.5) - 0.5


def sample_depth_nearest(depth: np.ndarray, uv: np.ndarray):
    """Depth at the nearest pixel (rounded, clipped to the map like the authors' code) and that pixel."""
    h, w = depth.shape
    uv_r = np.round(uv)
    uv_r[:, 0] = np.clip(uv_r[:, 0], 0, w - 1)
    uv_r[:, 1] = np.clip(uv_r[:, 1], 0, h - 1)
    ij = uv_r.astype(np.int64)
    return depth[ij[:, 1], ij[:, 0]].astype(np.float64), uv_r


def _backproject(uv: np.ndarray, d: np.ndarray, K: np.ndarray) -> np.ndarray:
    h = np.concatenate([uv, np.ones((len(uv), 1))], 1)
    return d[:, None] * (np.linalg.inv(K) @ h.T).T


def backproject_matches(kpts1, kpts2, depth1, depth2, K1, K2, rounded: bool):
    """3-D points of the matches with valid depth in both images: (X1, X2, valid mask)."""
    out = []
    for k, depth, K in ((kpts1, depth1, K1), (kpts2, depth2, K2)):
        d, uv_r = sample_depth_nearest(np.asarray(depth), k)
        out.append((d, uv_r if rounded else k, np.asarray(K, dtype=np.float64)))
    (d1, uv1, K1), (d2, uv2, K2) = out
    valid = np.isfinite(d1) & (d1 > 0) & np.isfinite(d2) & (d2 > 0)
    X1 = _backproject(uv1[valid], d1[valid], K1)
    X2 = _backproject(uv2[valid], d2[valid], K2)
    return X1, X2, valid


def huber(r: np.ndarray, delta: float) -> np.ndarray:
    return np.where(r <= delta, 0.5 * r ** 2, delta * (r - 0.5 * delta))


def per_match_scales(A: np.ndarray, t: np.ndarray) -> np.ndarray:
    """argmin_s ‖A_i + s t̂‖ for each row of A = R X1 − X2 (t̂ unit): s_i = −A_i · t̂."""
    return -(A @ t)


def huber_scale(A: np.ndarray, t: np.ndarray, delta: float = 1.0, s0: float | None = None,
                iters: int = 100, tol: float = 1e-10) -> float:
    """Exact minimiser over s >= 0 of Σ ρ_δ(‖A_i + s t̂‖) by IRLS.

    r_i(s) is convex in s and ρ_δ is convex and increasing on r >= 0, so the cost
    is convex: IRLS converges to the global minimum and clipping the
    unconstrained minimiser to 0 gives the constrained one."""
    if len(A) == 0:
        return math.nan
    b = A @ t                        # A_i · t̂
    c = np.einsum("ij,ij->i", A, A)  # ‖A_i‖²
    s = float(np.median(-b)) if s0 is None else float(s0)
    for _ in range(iters):
        r = np.sqrt(np.maximum(c + 2 * s * b + s * s, 0.0))
        w = np.where(r <= delta, 1.0, delta / np.maximum(r, 1e-300))
        s_new = float(-(w * b).sum() / w.sum())
        if abs(s_new - s) <= tol * max(1.0, abs(s)):
            s = s_new
            break
        s = s_new
    return max(s, 0.0)


def ransac_scale(A: np.ndarray, t: np.ndarray, delta: float = 1.0, max_candidates: int = 256,
                 seed: int = 0) -> float:
    """1-D RANSAC over per-match scales (score: matches within δ), then the Huber fit on the consensus set."""
    if len(A) == 0:
        return math.nan
    cand = np.maximum(per_match_scales(A, t), 0.0)
    if len(cand) > max_candidates:  # deterministic subsample keeps the cost O(N · max_candidates)
        cand = np.random.default_rng(seed).choice(cand, max_candidates, replace=False)
    b = A @ t
    c = np.einsum("ij,ij->i", A, A)
    r = np.sqrt(np.maximum(c[None] + 2 * cand[:, None] * b[None] + cand[:, None] ** 2, 0.0))  # (C, N)
    inl = r < delta
    count = inl.sum(1)
    # most inliers; among ties the smallest truncated cost
    cost = np.minimum(r, delta).sum(1)
    best = np.lexsort((cost, -count))[0]
    keep = inl[best]
    if keep.sum() == 0:
        return huber_scale(A, t, delta, s0=float(cand[best]))
    return huber_scale(A[keep], t, delta, s0=float(cand[best]))


def _paper_scale(X1, X2, R, t, delta: float) -> float:
    from scipy.optimize import least_squares

    RX1 = (R @ X1.T).T  # the authors compute it at every call; once gives the same numbers

    def huber_values(s):  # the authors' cost function: Huber *values*, which least_squares then squares
        res = np.linalg.norm(RX1 + s * t - X2, axis=1)
        return huber(res, delta)

    return float(least_squares(huber_values, 1.0, bounds=(0, np.inf)).x[0])


def recover_metric_scale(kpts1, kpts2, depth1, depth2, K1, K2, R, t_unit, method: str = "paper",
                         inliers=None, delta: float = 1.0, min_points: int = 1) -> float:
    """Scale s >= 0 such that t = s * t_unit is metric; NaN when it cannot be recovered.

    `kpts1`/`kpts2` are N×2 pixel coordinates *of the depth maps* (map keypoints of
    the original images with `keypoints_to_depth`), `K1`/`K2` the intrinsics of
    the depth maps; depth is z in metres, NaN or <= 0 where unknown. NaN is
    returned when fewer than `min_points` matches have valid depth in both images."""
    if method not in SCALE_METHODS:
        raise ValueError(f"method: expected one of {SCALE_METHODS}, got {method!r}")
    k1 = np.asarray(kpts1, dtype=np.float64).reshape(-1, 2)
    k2 = np.asarray(kpts2, dtype=np.float64).reshape(-1, 2)
    if len(k1) != len(k2):
        raise ValueError(f"kpts1 and kpts2 must have the same length, got {len(k1)} and {len(k2)}")
    for d, name in ((depth1, "depth1"), (depth2, "depth2")):
        if np.ndim(d) != 2:
            raise ValueError(f"{name}: expected an H×W depth map, got shape {np.shape(d)}")
    check_intrinsics(K1, "K1")  # the package's one set of input rules (geometry.py)
    check_intrinsics(K2, "K2")
    check_rotation(R, "R")
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t_unit, dtype=np.float64).reshape(3)
    norm = np.linalg.norm(t)
    if not np.isfinite(norm) or norm == 0:
        raise ValueError(f"t_unit: expected a finite, non-zero translation direction, got {t.tolist()}")
    t = t / norm
    use = np.isfinite(k1).all(1) & np.isfinite(k2).all(1)
    if method != "paper" and inliers is not None:
        inliers = np.asarray(inliers, dtype=bool).reshape(-1)
        if len(inliers) != len(k1):
            raise ValueError(f"inliers: expected {len(k1)} flags, got {len(inliers)}")
        use &= inliers
    k1, k2 = k1[use], k2[use]
    X1, X2, _ = backproject_matches(k1, k2, depth1, depth2, K1, K2, rounded=(method == "paper"))
    if len(X1) < max(1, min_points):
        return math.nan
    if method == "paper":
        return _paper_scale(X1, X2, R, t, delta)
    A = (R @ X1.T).T - X2
    if method == "huber":
        return huber_scale(A, t, delta)
    return ransac_scale(A, t, delta)
