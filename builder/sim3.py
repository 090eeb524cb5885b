"""Robust similarity (Sim(3)) alignment of a reconstruction to planar metric poses.

Pure math, no I/O. Everything is float64 torch internally; inputs may be NumPy or
torch, and the hypothesis fits are batched (leading dims) so that one LO-RANSAC
round scores a whole batch of minimal samples at once, on CPU or CUDA.

The transform maps the reconstruction ("src", e.g. COLMAP's arbitrary frame) to
the metric world ("dst", nuScenes): x_dst = s R x_src + t. A camera pose then
moves as cam_from_dst = cam_from_src · S⁻¹ (see `transform_cam_from_world`).

Why not a plain Umeyama fit: a driving trajectory is nearly a line, so camera
centres leave the rotation about the driving direction almost unobservable
(the six cameras of a car span only ~1 m across the road). The planar poses
also carry orientations (yaw + the calibrated mount), which constrain that
rotation directly: for image i, R ≈ M_i = R_dstᵢᵀ R_srcᵢ. The fit therefore
minimises, in closed form per iteration,

    Σ wᵢ ‖s R aᵢ + t − bᵢ‖²  +  λ Σ vᵢ ‖R − Mᵢ‖²_F

(the second term is a chordal rotation average; λ in m² trades one image's
orientation against positions; Huber weights w, v make both robust). Positions
dominate yaw and pitch (long baselines along the road), orientations dominate
roll; their disagreement is checked, not averaged away.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from rubik_dataset.geometry import make_pose, rotation_error_deg, to_torch

_F64 = torch.float64


# --------------------------------------------------------------------------- options / results
@dataclass(frozen=True)
class Sim3Options:
    """LO-RANSAC and acceptance settings (distances in metres, angles in degrees)."""

    inlier_threshold_m: float = 1.0  # ground-plane (xy) residual of an inlier (paper §3.1)
    rotation_weight_m2: float = 5.0  # λ: one image's orientation term, in m² of position residual
    min_sample: int = 3  # images per minimal sample
    max_iterations: int = 2000
    min_iterations: int = 50
    batch_size: int = 256  # hypotheses scored together
    confidence: float = 0.9999
    lo_iterations: int = 4  # local optimisation rounds on the inliers of a new best model
    refine_iterations: int = 8  # final IRLS rounds
    huber_position_m: float = 0.25  # Huber scale of 3-D position residuals in the refinement
    # Huber scale of orientation residuals: wide, because per-frame pitch/roll on bumpy
    # ground vary by a few degrees and only their plain mean is unbiased
    huber_rotation_deg: float = 5.0
    # "mean": heights fix only the vertical offset (mean camera height = mean mount height)
    # and the tilt comes from positions in the ground plane and the camera orientations;
    # "3d": heights enter the position term like x and y. nuScenes heights are the mount
    # heights on a flat road, so over bumpy ground "3d" tilts the fit (see polish_sim3).
    vertical: str = "mean"
    polish_iterations: int = 6  # IRLS rounds of the "mean" refinement
    seed: int = 0
    # acceptance (degeneracy) checks
    min_inliers: int = 8
    min_extent_m: float = 2.0  # std of the inlier centres along the trajectory
    min_lateral_m: float = 0.15  # std across it: collinear centres cannot fix the tilt independently
    max_rotation_disagreement_deg: float = 2.0  # fitted rotation vs the orientation-only average


@dataclass
class Sim3Fit:
    """Result of `fit_sim3_robust` (NumPy arrays)."""

    scale: float
    R: np.ndarray  # (3,3) src -> dst rotation
    t: np.ndarray  # (3,)
    inliers: np.ndarray  # (N,) bool
    residual_xy_m: np.ndarray  # (N,) ground-plane residual of every input
    residual_rot_deg: np.ndarray | None  # (N,) angle(R, Mᵢ) or None without orientations
    n_iterations: int
    diagnostics: dict = field(default_factory=dict)
    reason: str | None = None  # why the fit is not trustworthy (None: accepted)

    @property
    def ok(self) -> bool:
        return self.reason is None

    @property
    def matrix(self) -> np.ndarray:
        """4×4 similarity [[sR, t], [0, 1]] mapping src to dst points."""
        T = np.eye(4)
        T[:3, :3] = self.scale * self.R
        T[:3, 3] = self.t
        return T


# --------------------------------------------------------------------------- small helpers
def _t(x, device=None) -> torch.Tensor:
    return to_torch(x, dtype=_F64, device=device)


def project_to_rotation(C: torch.Tensor) -> torch.Tensor:
    """argmax_R tr(Rᵀ C) over SO(3), batched: R = U diag(1, 1, det(UVᵀ)) Vᵀ."""
    U, _, Vh = torch.linalg.svd(C)
    d = torch.sign(torch.linalg.det(U @ Vh))
    d = torch.where(d == 0, torch.ones_like(d), d)
    D = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], -1))
    return U @ D @ Vh


def huber_weights(r: torch.Tensor, delta: float) -> torch.Tensor:
    """IRLS weights of the Huber loss: 1 inside delta, delta/|r| outside."""
    a = r.abs()
    return torch.where(a <= delta, torch.ones_like(a), delta / a.clamp_min(1e-12))


def relative_rotations(rot_src, rot_dst) -> torch.Tensor:
    """Mᵢ = R_dstᵢᵀ R_srcᵢ: each image's own estimate of the src -> dst rotation.

    `rot_src`, `rot_dst` are (…,N,3,3) cam_from_src / cam_from_dst rotations (or 4×4 poses)."""
    Rs = _t(rot_src)[..., :3, :3]
    Rd = _t(rot_dst, Rs.device)[..., :3, :3]
    return Rd.transpose(-1, -2) @ Rs


# --------------------------------------------------------------------------- the closed-form fit
def fit_sim3(src, dst, weights=None, rotations=None, rotation_weights=None,
             rotation_weight: float = 0.0, iterations: int = 6):
    """Weighted similarity src -> dst with an optional chordal orientation prior, batched.

    src, dst: (…,N,3); weights: (…,N) (default 1); rotations: (…,N,3,3) per-point
    estimates Mᵢ of R (see `relative_rotations`); rotation_weights: (…,N);
    rotation_weight: λ (m²). Returns (s (…), R (…,3,3), t (…,3)) as torch float64.

    With λ = 0 this is Umeyama's solution. With λ > 0 the optimal R for a given s is
    the projection of s·H + λ Σ vᵢ Mᵢ onto SO(3) and the optimal s for a given R is
    tr(RᵀH) / Σ wᵢ‖aᵢ‖²; a few alternations converge (each step decreases the cost).
    Degenerate inputs (all src points coincident, all weights zero) give s = NaN.
    """
    a = _t(src)
    b = _t(dst, a.device)
    w = torch.ones(a.shape[:-1], dtype=_F64, device=a.device) if weights is None else _t(weights, a.device)
    wsum = w.sum(-1, keepdim=True)
    wn = w / wsum.clamp_min(1e-300)
    mu_a = (wn[..., None] * a).sum(-2)
    mu_b = (wn[..., None] * b).sum(-2)
    ac, bc = a - mu_a[..., None, :], b - mu_b[..., None, :]
    H = torch.einsum("...n,...ni,...nj->...ij", w, bc, ac)  # Σ w b aᵀ (dst × src)
    var_a = (w * (ac * ac).sum(-1)).sum(-1)

    R = project_to_rotation(H)
    s = torch.einsum("...ij,...ij->...", R, H) / var_a
    if rotations is not None and rotation_weight > 0:
        M = _t(rotations, a.device)
        v = w if rotation_weights is None else _t(rotation_weights, a.device)
        Msum = rotation_weight * torch.einsum("...n,...nij->...ij", v, M)
        s = s.clamp_min(0)  # a reflected fit is never better than s = 0 with the prior
        for _ in range(iterations):
            R = project_to_rotation(s[..., None, None] * H + Msum)
            s = (torch.einsum("...ij,...ij->...", R, H) / var_a).clamp_min(0)
    bad = ~(var_a > 1e-12 * wsum[..., 0].clamp_min(1e-300)) | ~(wsum[..., 0] > 0)
    s = torch.where(bad, torch.full_like(s, float("nan")), s)
    t = mu_b - s[..., None] * (R @ mu_a[..., None])[..., 0]
    return s, R, t


def apply_sim3(s, R, t, points):
    """x_dst = s R x + t for points (…,N,3); s (…), R (…,3,3), t (…,3)."""
    X = _t(points)
    s, R, t = _t(s, X.device), _t(R, X.device), _t(t, X.device)
    return s[..., None, None] * (X @ R.transpose(-1, -2)) + t[..., None, :]


def transform_cam_from_world(s, R, t, cam_from_src):
    """Poses cam_from_src (…,4,4) -> metric cam_from_dst (…,4,4) under x_dst = s R x_src + t.

    x_cam = R_c x_src + t_c and x_src = Rᵀ (x_dst − t) / s give
    R_c' = R_c Rᵀ and t_c' = t_c − R_c' t / s, then the metric translation is s·t_c'."""
    T = _t(cam_from_src)
    s, R, t = _t(s, T.device), _t(R, T.device), _t(t, T.device)
    Rc, tc = T[..., :3, :3], T[..., :3, 3]
    Rn = Rc @ R.transpose(-1, -2)
    tn = s[..., None] * tc - (Rn @ t[..., None])[..., 0]
    out = make_pose(Rn, tn)
    return out


def ground_residuals(s, R, t, src, dst):
    """Ground-plane (xy) and 3-D residual norms of every point, batched over hypotheses."""
    d = apply_sim3(s, R, t, src) - _t(dst)
    return d[..., :2].norm(dim=-1), d.norm(dim=-1)


def rotation_residuals_deg(R, rotations):
    """angle(R, Mᵢ) in degrees, (…,N)."""
    R = _t(R)
    M = _t(rotations, R.device)
    return rotation_error_deg(R[..., None, :, :].expand_as(M), M)


def robust_rotation_mean(rotations, weights=None, delta_deg: float = 1.0, iterations: int = 10):
    """Huber-robust chordal mean of rotations (…,N,3,3) by IRLS; returns (…,3,3)."""
    M = _t(rotations)
    w = torch.ones(M.shape[:-2], dtype=_F64, device=M.device) if weights is None else _t(weights, M.device)
    R = project_to_rotation(torch.einsum("...n,...nij->...ij", w, M))
    for _ in range(iterations):
        r = rotation_residuals_deg(R, M)
        R = project_to_rotation(torch.einsum("...n,...nij->...ij", w * huber_weights(r, delta_deg), M))
    return R


def principal_spreads(points_xy, weights=None):
    """Standard deviations (σ₁ ≥ σ₂) of 2-D points along their principal axes."""
    P = _t(points_xy)[..., :2]
    w = torch.ones(P.shape[:-1], dtype=_F64, device=P.device) if weights is None else _t(weights, P.device)
    wn = w / w.sum(-1, keepdim=True).clamp_min(1e-300)
    mu = (wn[..., None] * P).sum(-2, keepdim=True)
    C = torch.einsum("...n,...ni,...nj->...ij", wn, P - mu, P - mu)
    ev = torch.linalg.eigvalsh(C).clamp_min(0).sqrt()  # ascending
    return ev[..., 1], ev[..., 0]


# --------------------------------------------------------------------------- LO-RANSAC
def _msac_cost(r: torch.Tensor, thr: float) -> torch.Tensor:
    return torch.minimum(r * r, torch.full_like(r, thr * thr)).sum(-1)


def _needed_iterations(inlier_ratio: float, sample: int, confidence: float) -> float:
    p = inlier_ratio ** sample
    if p <= 0:
        return math.inf
    if p >= 1:
        return 0.0
    return math.log(1 - confidence) / math.log(1 - p)


def _refine(a, b, M, inl, opts: Sim3Options, iterations: int):
    """IRLS on the current inliers: Huber on 3-D positions and on orientation angles."""
    lam = opts.rotation_weight_m2 if M is not None else 0.0
    w = inl.to(_F64)
    s, R, t = fit_sim3(a, b, w, M, w, lam)
    for _ in range(iterations):
        if not torch.isfinite(s):
            break
        _, r3 = ground_residuals(s, R, t, a, b)
        wp = w * huber_weights(r3, opts.huber_position_m)
        wr = w * huber_weights(rotation_residuals_deg(R, M), opts.huber_rotation_deg) if M is not None else None
        s, R, t = fit_sim3(a, b, wp, M, wr, lam)
    return s, R, t


def polish_sim3(a, b, M, inl, s, R, t, o: Sim3Options):
    """Refine (s, R, t) with heights constraining only the vertical offset.

    Minimises, by IRLS with Huber weights, Σ wᵢ‖[s R aᵢ + t − bᵢ]_xy‖² + 2λ Σ vᵢ θᵢ²
    (θᵢ the angle between R and image i's orientation estimate Mᵢ; 2θ² ≈ ‖R − Mᵢ‖²_F,
    the closed-form fit's orientation term) subject to the mean height of the inliers
    matching the mean mount height. Why: planar poses put every camera at its mount
    height, so a 3-D position term makes the reconstructed trajectory flat and, over a
    short bumpy stretch, tilts the whole scene by the slope of its height profile; the
    orientations average the true pitch/roll instead. Local Gauss-Newton in (log s,
    rotation vector, t) around the current fit, solved by scipy.optimize.least_squares.
    """
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    A = a[inl].cpu().numpy()
    B = b[inl].cpu().numpy()
    Ms = M[inl].cpu().numpy() if M is not None else None
    lam = o.rotation_weight_m2 if M is not None else 0.0
    R0 = R.cpu().numpy()
    x0 = np.concatenate([[math.log(float(s))], np.zeros(3), t.cpu().numpy()])
    wp = np.ones(len(A))
    wr = np.ones(len(A))

    def unpack(x):
        return math.exp(x[0]), R0 @ Rotation.from_rotvec(x[1:4]).as_matrix(), x[4:7]

    def residuals(x):
        sc, Rc, tc = unpack(x)
        d = sc * A @ Rc.T + tc - B
        parts = [(np.sqrt(wp)[:, None] * d[:, :2]).ravel(),
                 # the mean height offset, weighted like all inliers together
                 [np.sum(wp * d[:, 2]) / np.sqrt(wp.sum())]]
        if Ms is not None:
            rv = Rotation.from_matrix(np.einsum("nji,jk->nik", Ms, Rc)).as_rotvec()  # Mᵢᵀ R
            parts.append((np.sqrt(2 * lam * wr)[:, None] * rv).ravel())
        return np.concatenate(parts)

    x = x0
    for _ in range(o.polish_iterations):
        x = least_squares(residuals, x, method="lm", xtol=1e-12, ftol=1e-12).x
        sc, Rc, tc = unpack(x)
        d = sc * A @ Rc.T + tc - B
        wp = huber_weights(torch.from_numpy(np.linalg.norm(d[:, :2], axis=1)), o.huber_position_m).numpy()
        if Ms is not None:
            ang = np.rad2deg(np.linalg.norm(Rotation.from_matrix(np.einsum("nji,jk->nik", Ms, Rc)).as_rotvec(), axis=1))
            wr = huber_weights(torch.from_numpy(ang), o.huber_rotation_deg).numpy()
    sc, Rc, tc = unpack(x)
    dev = a.device
    return (torch.tensor(sc, dtype=_F64, device=dev), torch.from_numpy(Rc).to(dev, _F64),
            torch.from_numpy(np.asarray(tc)).to(dev, _F64))


def fit_sim3_robust(src, dst, rot_src=None, rot_dst=None, options: Sim3Options | None = None) -> Sim3Fit:
    """LO-RANSAC Sim(3) from src to dst centres with ground-plane residuals.

    src, dst: (N,3) camera centres (reconstruction, metric world); rot_src, rot_dst:
    optional (N,3,3) cam_from_src / cam_from_dst rotations (or 4×4 poses) that
    constrain the rotation (see the module docstring). Inliers: xy residual below
    `inlier_threshold_m`. The returned fit carries `reason` when it is degenerate or
    unreliable (too few inliers, a static or collinear trajectory, positions and
    orientations that disagree); callers must reject such fits.
    """
    o = options or Sim3Options()
    a = _t(src)
    b = _t(dst, a.device)
    if a.ndim != 2 or a.shape[-1] != 3 or b.shape != a.shape:
        raise ValueError(f"fit_sim3_robust: src and dst must both be (N,3), got {tuple(a.shape)} and {tuple(b.shape)}")
    if (rot_src is None) != (rot_dst is None):
        raise ValueError("fit_sim3_robust: pass both rot_src and rot_dst, or neither")
    n = a.shape[0]
    M = relative_rotations(rot_src, rot_dst) if rot_src is not None else None
    if M is not None and M.shape[0] != n:
        raise ValueError(f"fit_sim3_robust: {M.shape[0]} rotations for {n} centres")
    lam = o.rotation_weight_m2 if M is not None else 0.0
    m = o.min_sample
    empty = np.zeros(n, dtype=bool)
    if n < max(m, o.min_inliers):
        return Sim3Fit(float("nan"), np.eye(3), np.zeros(3), empty, np.full(n, np.nan), None, 0,
                       {}, f"too few registered images to fit a Sim(3): {n} < {max(m, o.min_inliers)}")

    gen = torch.Generator(device="cpu").manual_seed(o.seed)
    thr = o.inlier_threshold_m
    best_cost, best = math.inf, None
    it = 0
    needed = float(o.max_iterations)
    while it < min(needed, o.max_iterations) or it < o.min_iterations:
        B = o.batch_size
        # m distinct indices per hypothesis: the first m of a random permutation
        idx = torch.argsort(torch.rand(B, n, generator=gen), dim=1)[:, :m].to(a.device)
        Ms = M[idx] if M is not None else None
        s, R, t = fit_sim3(a[idx], b[idx], rotations=Ms, rotation_weight=lam)
        rxy, _ = ground_residuals(s, R, t, a, b)
        cost = _msac_cost(rxy, thr)
        cost = torch.where(torch.isfinite(cost), cost, torch.full_like(cost, math.inf))
        k = int(torch.argmin(cost))
        it += B
        if float(cost[k]) < best_cost:
            best_cost, best = float(cost[k]), (s[k], R[k], t[k])
            # local optimisation: refit on the inliers until the cost stops improving
            for _ in range(o.lo_iterations):
                inl = ground_residuals(*best, a, b)[0] < thr
                if int(inl.sum()) < m:
                    break
                cand = _refine(a, b, M, inl, o, iterations=2)
                if not torch.isfinite(cand[0]):
                    break
                c = float(_msac_cost(ground_residuals(*cand, a, b)[0], thr))
                if c >= best_cost - 1e-12:
                    break
                best_cost, best = c, cand
            ratio = float((ground_residuals(*best, a, b)[0] < thr).to(_F64).mean())
            needed = _needed_iterations(ratio, m, o.confidence)

    if best is None:
        return Sim3Fit(float("nan"), np.eye(3), np.zeros(3), empty, np.full(n, np.nan), None, it,
                       {}, "no finite Sim(3) hypothesis (all sampled centres coincide)")

    # final robust refinement, re-selecting inliers twice
    s, R, t = best
    for _ in range(2):
        inl = ground_residuals(s, R, t, a, b)[0] < thr
        if int(inl.sum()) < m:
            break
        s, R, t = _refine(a, b, M, inl, o, iterations=o.refine_iterations)
    if o.vertical == "mean":
        inl = ground_residuals(s, R, t, a, b)[0] < thr
        if int(inl.sum()) >= m and torch.isfinite(s):
            s, R, t = polish_sim3(a, b, M, inl, s, R, t, o)
    elif o.vertical != "3d":
        raise ValueError(f"Sim3Options.vertical={o.vertical!r}: expected 'mean' or '3d'")
    rxy, r3 = ground_residuals(s, R, t, a, b)
    inl = rxy < thr
    rrot = rotation_residuals_deg(R, M) if M is not None else None

    diag = _diagnostics(a, b, M, s, R, inl, rxy, r3, rrot, o)
    fit = Sim3Fit(float(s), R.cpu().numpy(), t.cpu().numpy(), inl.cpu().numpy(), rxy.cpu().numpy(),
                  None if rrot is None else rrot.cpu().numpy(), it, diag)
    fit.reason = acceptance_reason(diag, o)
    return fit


def _diagnostics(a, b, M, s, R, inl, rxy, r3, rrot, o: Sim3Options) -> dict:
    n_in = int(inl.sum())
    d: dict = {"n": int(a.shape[0]), "n_inliers": n_in, "scale": float(s)}
    if n_in == 0:
        return d
    w = inl.to(_F64)
    ext, lat = principal_spreads(b, w)
    d.update(extent_m=float(ext), lateral_m=float(lat),
             rms_xy_m=float(((rxy[inl] ** 2).mean()).sqrt()),
             median_xyz_m=float(r3[inl].median()))
    if M is not None:
        R_o = robust_rotation_mean(M[inl], delta_deg=o.huber_rotation_deg)
        d["rotation_disagreement_deg"] = float(rotation_error_deg(R, R_o))
        d["median_rotation_residual_deg"] = float(rrot[inl].median())
        if n_in >= 3:  # position-only estimate, for information (its roll is weak on straight roads)
            _, R_p, _ = fit_sim3(a[inl], b[inl])
            d["position_vs_orientation_deg"] = float(rotation_error_deg(R_p, R_o))
    return d


def acceptance_reason(diag: dict, o: Sim3Options) -> str | None:
    """Why a fit must be rejected, or None. Checks, in order: inliers, scale,
    trajectory extent, lateral spread, position/orientation agreement."""
    n_in = diag.get("n_inliers", 0)
    if n_in < o.min_inliers:
        return f"too few Sim(3) inliers: {n_in} < {o.min_inliers} (ground residual < {o.inlier_threshold_m} m)"
    s = diag.get("scale", float("nan"))
    if not (math.isfinite(s) and s > 0):
        return f"degenerate Sim(3): scale {s} is not positive"
    if diag["extent_m"] < o.min_extent_m:
        return (f"degenerate trajectory: inlier camera centres span only {diag['extent_m']:.2f} m "
                f"(std, < {o.min_extent_m} m); a static vehicle does not fix the scale")
    if diag["lateral_m"] < o.min_lateral_m:
        return (f"degenerate trajectory: inlier camera centres are collinear (lateral std "
                f"{diag['lateral_m']:.3f} m < {o.min_lateral_m} m); the tilt about the driving "
                "direction would rest on the planar orientations alone")
    dis = diag.get("rotation_disagreement_deg")
    if dis is not None and dis > o.max_rotation_disagreement_deg:
        return (f"inconsistent Sim(3): the fitted rotation differs from the orientation-only average by "
                f"{dis:.2f}° (> {o.max_rotation_disagreement_deg}°)")
    return None
