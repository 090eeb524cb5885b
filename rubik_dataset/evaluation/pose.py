"""Relative pose from 2-D matches: MAGSAC++ essential matrix + cheirality (SPEC §5).

    res = estimate_relative_pose(kpts1, kpts2, K1, K2, mode="paper")
    if res:                       # PoseFailure is falsy and has no R / t
        R, t_unit = res.R, res.t  # cam2_from_cam1: x2 = R x1 + s * t_unit

Modes (all use cv2.USAC_MAGSAC, confidence 0.99999, `recoverPose` on every
candidate E, keeping the one with the most cheirality inliers):

- ``"paper"``: the authors' released call, transcribed: keypoints normalised by
  their own K, threshold divided by mean(fx1, fy2, fx1, fy2), one mask array
  shared by every `recoverPose` call (OpenCV writes the cheirality mask into it
  in place, so candidate k sees the mask left by candidate k-1).
- ``"normalized"``: the same coordinates, but each candidate gets a fresh copy of
  MAGSAC's inlier mask (the in-place aliasing fixed).
- ``"pixel"``: both images normalised by their own K, then multiplied by one
  common focal f = mean(fx1, fy1, fx2, fy2): pixel-scale coordinates, threshold in
  pixels, K = diag(f, f, 1). USAC's internal tolerances and scoring are tuned
  for pixel units; see benchmarks/bench_pose.py for the measured difference.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

POSE_MODES = ("paper", "normalized", "pixel")
MIN_MATCHES = 5


@dataclass(frozen=True)
class PoseResult:
    """A relative pose cam2_from_cam1 with a unit translation direction."""

    R: np.ndarray          # (3, 3) float64
    t: np.ndarray          # (3,) float64, unit norm
    inliers: np.ndarray    # (N,) bool over the input matches (cheirality inliers of the kept E)
    n_inliers: int
    mode: str
    ok: bool = field(default=True, init=False)

    def __bool__(self) -> bool:
        return True


@dataclass(frozen=True)
class PoseFailure:
    """No pose: falsy, and has no R / t attribute, so it cannot be used as one."""

    reason: str
    n_matches: int = 0
    ok: bool = field(default=False, init=False)

    def __bool__(self) -> bool:
        return False

    @property
    def n_inliers(self) -> int:
        return 0


def _as_points(kpts, name: str) -> np.ndarray:
    k = np.asarray(kpts, dtype=np.float64)
    if k.size == 0:
        return k.reshape(0, 2)
    if k.ndim != 2 or k.shape[1] != 2:
        raise ValueError(f"{name}: expected an N×2 array of (u, v) pixel coordinates, got shape {k.shape}")
    return np.ascontiguousarray(k)


def normalize_points(kpts: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels -> normalised image coordinates ((u - cx)/fx, (v - cy)/fy), as the authors do (skew ignored)."""
    return (kpts - K[[0, 1], [2, 2]][None]) / K[[0, 1], [0, 1]][None]


def estimate_relative_pose(kpts1, kpts2, K1, K2, mode: str = "paper", threshold_px: float = 0.5,
                           confidence: float = 0.99999, max_iters: int = 1000) -> PoseResult | PoseFailure:
    """Relative pose (R, unit t) of camera 2 from camera 1 from N matches in original-image pixels.

    Returns a `PoseResult`, or a `PoseFailure` (falsy) when there are fewer than 5
    finite matches, OpenCV finds no essential matrix, or no candidate has a
    cheirality inlier. Raises ValueError for malformed inputs."""
    if mode not in POSE_MODES:
        raise ValueError(f"mode: expected one of {POSE_MODES}, got {mode!r}")
    k1, k2 = _as_points(kpts1, "kpts1"), _as_points(kpts2, "kpts2")
    if len(k1) != len(k2):
        raise ValueError(f"kpts1 and kpts2 must have the same length (one row per match), got {len(k1)} and {len(k2)}")
    K1, K2 = np.asarray(K1, dtype=np.float64), np.asarray(K2, dtype=np.float64)
    for K, name in ((K1, "K1"), (K2, "K2")):
        if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError(f"{name}: expected a finite 3×3 intrinsics matrix with positive focals")
    n = len(k1)
    finite = np.isfinite(k1).all(1) & np.isfinite(k2).all(1)
    if finite.sum() < MIN_MATCHES:
        return PoseFailure(f"{int(finite.sum())} finite matches, need at least {MIN_MATCHES}", n)
    # OpenCV must never see NaN; rows are dropped here and restored in the inlier mask.
    a, b = k1[finite], k2[finite]

    n1, n2 = normalize_points(a, K1), normalize_points(b, K2)
    if mode == "pixel":
        f = float(np.mean([K1[0, 0], K1[1, 1], K2[0, 0], K2[1, 1]]))
        p1, p2 = n1 * f, n2 * f
        cam = np.diag([f, f, 1.0])
        thr = float(threshold_px)
    else:
        p1, p2 = n1, n2
        cam = np.eye(3)
        thr = float(threshold_px) / np.mean([K1[0, 0], K2[1, 1], K1[0, 0], K2[1, 1]])

    try:
        # maxIters 1000 is OpenCV's default, i.e. what the authors' call used
        E, mask = cv2.findEssentialMat(p1, p2, cam, method=cv2.USAC_MAGSAC, prob=confidence,
                                       threshold=thr, maxIters=int(max_iters))
    except cv2.error as e:  # degenerate inputs (e.g. all points identical)
        return PoseFailure(f"findEssentialMat failed: {str(e).strip().splitlines()[-1]}", n)
    if E is None or mask is None or E.size == 0 or E.shape[0] % 3 != 0:
        return PoseFailure("no essential matrix found", n)
    mask = np.ascontiguousarray(mask, dtype=np.uint8).reshape(-1, 1)

    best, best_n = None, 0
    for Ek in np.split(E, E.shape[0] // 3):  # MAGSAC may stack several 3×3 solutions
        m = mask if mode == "paper" else mask.copy()
        try:
            if mode == "paper":  # the authors' exact call, including the ignored 1e9 positional
                n_in, R, t, m_out = cv2.recoverPose(Ek, p1, p2, cam, 1e9, mask=m)
            else:
                n_in, R, t, m_out = cv2.recoverPose(Ek, p1, p2, cam, mask=m)
        except cv2.error:
            continue
        if n_in > best_n:
            best_n = int(n_in)
            best = (R.copy(), t[:, 0].copy(), np.asarray(m_out).ravel() > 0)
    if best is None:
        return PoseFailure("no essential-matrix candidate has a point in front of both cameras", n)
    R, t, inl = best
    inliers = np.zeros(n, dtype=bool)
    inliers[np.flatnonzero(finite)] = inl
    return PoseResult(R=R, t=t / np.linalg.norm(t), inliers=inliers, n_inliers=int(inliers.sum()), mode=mode)
