"""Relative pose from 2-D matches: MAGSAC++ essential matrix + cheirality (SPEC §5).

    res = estimate_relative_pose(kpts1, kpts2, K1, K2, mode="paper")
    if res:                       # PoseFailure is falsy and has no R / t
        R, t_unit = res.R, res.t  # cam2_from_cam1: x2 = R x1 + s * t_unit

Modes (all use cv2.USAC_MAGSAC, confidence 0.99999, `recoverPose` on every
candidate E, keeping the one with the most cheirality inliers; `recoverPose` is
`recover_pose` here, a vectorised transcription of OpenCV's that returns the same pose,
count and mask, measured identical on 180 of 180 test calls, at a fraction of the time):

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
- ``"fundamental"``: the authors' other estimator (`eval.py --estimate_pose
  fundamental`), transcribed: a fundamental matrix by MAGSAC++ on the pixel
  coordinates (threshold in pixels, at least 7 matches), E = K2ᵀ F K1, then
  `recoverPose` on the *pixel* coordinates with an identity camera, as their code
  calls it (the cheirality test then runs on rays through pixel coordinates; the chosen
  decomposition matched the one from normalised coordinates on all our test problems,
  the inlier count and mask do not), with their shared mask.

Every mode passes `recoverPose` the default distance threshold of 50 (the authors'
`1e9` lands on the R output argument of the Python binding and is ignored).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from rubik_dataset.geometry import check_intrinsics

POSE_MODES = ("paper", "normalized", "pixel", "fundamental")
MIN_MATCHES = 5
MIN_MATCHES_F = 7        # the 7-point minimum of a fundamental matrix (the authors' check)
DISTANCE_THRESH = 50.0   # recoverPose's default: what every call here uses (see the module docstring)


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


# --------------------------------------------------------------------------- recoverPose, vectorised
def _adjugate(A: np.ndarray) -> np.ndarray:
    """Adjugates of (N, 4, 4) matrices from their 2×2 minors (A · adj(A) = det(A) I)."""
    (a00, a01, a02, a03), (a10, a11, a12, a13), (a20, a21, a22, a23), (a30, a31, a32, a33) = (
        [A[:, i, j] for j in range(4)] for i in range(4))
    s0, s1, s2 = a00 * a11 - a10 * a01, a00 * a12 - a10 * a02, a00 * a13 - a10 * a03
    s3, s4, s5 = a01 * a12 - a11 * a02, a01 * a13 - a11 * a03, a02 * a13 - a12 * a03
    c5, c4, c3 = a22 * a33 - a32 * a23, a21 * a33 - a31 * a23, a21 * a32 - a31 * a22
    c2, c1, c0 = a20 * a33 - a30 * a23, a20 * a32 - a30 * a22, a20 * a31 - a30 * a21
    rows = ((a11 * c5 - a12 * c4 + a13 * c3, -a01 * c5 + a02 * c4 - a03 * c3,
             a31 * s5 - a32 * s4 + a33 * s3, -a21 * s5 + a22 * s4 - a23 * s3),
            (-a10 * c5 + a12 * c2 - a13 * c1, a00 * c5 - a02 * c2 + a03 * c1,
             -a30 * s5 + a32 * s2 - a33 * s1, a20 * s5 - a22 * s2 + a23 * s1),
            (a10 * c4 - a11 * c2 + a13 * c0, -a00 * c4 + a01 * c2 - a03 * c0,
             a30 * s4 - a31 * s2 + a33 * s0, -a20 * s4 + a21 * s2 - a23 * s0),
            (-a10 * c3 + a11 * c1 - a12 * c0, a00 * c3 - a01 * c1 + a02 * c0,
             -a30 * s3 + a31 * s1 - a32 * s0, a20 * s3 - a21 * s1 + a22 * s0))
    return np.stack([np.stack(r, -1) for r in rows], 1)


def triangulate(P: np.ndarray, x1: np.ndarray, x2: np.ndarray, iters: int = 3) -> np.ndarray:
    """OpenCV's `triangulatePoints([I | 0], P, x1, x2)`: the DLT point of each match, (N, 4) unit
    homogeneous vectors (sign arbitrary, like an SVD's). The smallest right singular vector of
    each 4×4 DLT matrix A is found without an SVD: a column of adj(A) (exactly the null vector
    when A is singular), refined by inverse iteration on AᵀA (adj(AᵀA) = adj(A) adj(A)ᵀ)."""
    n = len(x1)
    A = np.zeros((n, 4, 4))
    A[:, 0, 0] = A[:, 1, 1] = -1.0
    A[:, 0, 2], A[:, 1, 2] = x1[:, 0], x1[:, 1]
    A[:, 2] = x2[:, :1] * P[2] - P[0]
    A[:, 3] = x2[:, 1:] * P[2] - P[1]
    adj = _adjugate(A)
    v = adj[np.arange(n), :, np.argmax(np.einsum("nij,nij->nj", adj, adj), 1)]
    for _ in range(iters):
        v = v / np.linalg.norm(v, axis=1, keepdims=True)
        v = np.einsum("nij,nj->ni", adj, np.einsum("nji,nj->ni", adj, v))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def recover_pose(E: np.ndarray, p1: np.ndarray, p2: np.ndarray, cam: np.ndarray, mask: np.ndarray,
                 distance_thresh: float = DISTANCE_THRESH):
    """`cv2.recoverPose(E, p1, p2, cam, distanceThresh, mask=mask)`, vectorised: (count, R, t (3, 1),
    mask (N,) bool). The four decompositions of E are tested for cheirality on the DLT points,
    the first with the most points in front of both cameras (within `distance_thresh`) among
    the matches `mask` marks is kept; the returned mask is what OpenCV writes into its mask
    argument. Only the marked matches are triangulated (the others can never count), and the
    two decompositions with -t reuse the points of +t (their DLT matrices differ by a sign of
    the last column, so their null vectors do too)."""
    x1 = (p1 - cam[[0, 1], [2, 2]]) / cam[[0, 1], [0, 1]]  # as recoverPose normalises (skew ignored)
    x2 = (p2 - cam[[0, 1], [2, 2]]) / cam[[0, 1], [0, 1]]
    R1, R2, t = cv2.decomposeEssentialMat(E)
    use = np.flatnonzero(np.asarray(mask).ravel() != 0)
    counts, masks = [], []
    for R in (R1, R2):
        P = np.hstack([R, t])
        Q = triangulate(P, x1[use], x2[use])
        for sign in (1.0, -1.0):
            q = Q * np.array([1.0, 1.0, 1.0, sign])
            ok = q[:, 2] * q[:, 3] > 0
            q = q / q[:, 3:4]
            z2 = q[:, :3] @ R[2] + sign * t[2, 0]
            ok &= (q[:, 2] < distance_thresh) & (z2 > 0) & (z2 < distance_thresh)
            counts.append(int(ok.sum()))
            masks.append(ok)
    order = (0, 2, 1, 3)  # OpenCV's order: (R1, t), (R2, t), (R1, -t), (R2, -t)
    sols = {0: (R1, t), 2: (R2, t), 1: (R1, -t), 3: (R2, -t)}
    k = next(k for k in order if all(counts[k] >= counts[j] for j in order))
    out = np.zeros(len(x1), dtype=bool)
    out[use] = masks[k]
    return counts[k], sols[k][0], sols[k][1], out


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
    check_intrinsics(K1, "K1")  # the package's one set of input rules (geometry.py)
    check_intrinsics(K2, "K2")
    if K1.shape != (3, 3) or K2.shape != (3, 3):
        raise ValueError(f"K1, K2: expected one 3×3 intrinsics matrix each, got {K1.shape} and {K2.shape}")
    n = len(k1)
    finite = np.isfinite(k1).all(1) & np.isfinite(k2).all(1)
    if finite.sum() < MIN_MATCHES:
        return PoseFailure(f"{int(finite.sum())} finite matches, need at least {MIN_MATCHES}", n)
    # OpenCV must never see NaN; rows are dropped here and restored in the inlier mask.
    a, b = k1[finite], k2[finite]

    if mode == "fundamental":
        return _fundamental(a, b, K1, K2, finite, threshold_px, confidence, max_iters)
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
    return _best_candidate(E, p1, p2, cam, mask, shared=(mode == "paper"), finite=finite, mode=mode)


def _best_candidate(E, p1, p2, cam, mask, shared: bool, finite, mode: str) -> PoseResult | PoseFailure:
    """`recoverPose` on every stacked 3×3 candidate; the most cheirality inliers wins. `shared`: one
    mask for every call, as the authors' code (OpenCV writes the chosen mask into it, so candidate
    k starts from the mask left by candidate k-1); else each call starts from MAGSAC's mask."""
    n = len(finite)
    magsac = np.asarray(mask).ravel() != 0
    current = magsac
    best, best_n = None, 0
    for Ek in np.split(E, E.shape[0] // 3):  # MAGSAC may stack several 3×3 solutions
        try:
            n_in, R, t, m_out = recover_pose(Ek, p1, p2, cam, current if shared else magsac)
        except cv2.error:
            continue
        if shared:
            current = m_out
        if n_in > best_n:
            best_n = int(n_in)
            best = (R.copy(), t[:, 0].copy(), m_out)
    if best is None:
        return PoseFailure("no essential-matrix candidate has a point in front of both cameras", n)
    R, t, inl = best
    inliers = np.zeros(n, dtype=bool)
    inliers[np.flatnonzero(finite)] = inl
    return PoseResult(R=R, t=t / np.linalg.norm(t), inliers=inliers, n_inliers=int(inliers.sum()), mode=mode)


def _fundamental(a, b, K1, K2, finite, threshold_px, confidence, max_iters) -> PoseResult | PoseFailure:
    """The authors' `estimate_pose_fundamental`, transcribed (see the module docstring)."""
    n = len(finite)
    if len(a) < MIN_MATCHES_F:
        return PoseFailure(f"{len(a)} finite matches, need at least {MIN_MATCHES_F} for a fundamental matrix", n)
    try:
        F, mask = cv2.findFundamentalMat(a, b, cv2.USAC_MAGSAC, float(threshold_px), confidence, int(max_iters))
    except cv2.error as e:
        return PoseFailure(f"findFundamentalMat failed: {str(e).strip().splitlines()[-1]}", n)
    if F is None or mask is None or F.size == 0 or F.shape[0] % 3 != 0:
        return PoseFailure("no fundamental matrix found", n)
    E = np.concatenate([K2.T @ Fk @ K1 for Fk in np.split(F, F.shape[0] // 3)])
    return _best_candidate(E, a, b, np.eye(3), mask, shared=True, finite=finite, mode="fundamental")
