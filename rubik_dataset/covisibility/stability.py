"""Box stability: how often a pair stays in its difficulty box when its poses and depth maps
are as wrong as their error model says.

    st = box_stability(D1, D2, K1, K2, cam2_from_cam1, N1, N2, rot_sigma_deg=0.1, trans_sigma_m=0.05,
                       depth_scale_sigma=0.02, n_draws=16, seed=0)
    st.box_stability        # (B,) fraction of the draws whose box is the unperturbed pair's box
    st.std["overlap_pct"]   # (B,) spread of each criterion over the draws (also st.iqr)

Each draw k of pair b perturbs the pair, then runs the criteria (`compute`, same label
options) and the box assignment (`boxes.assign_bins` / `assign_box`):
- pose: cam2_from_cam1 -> [Exp(ω) R, Exp(ω) t + δt], ω ~ N(0, σ_rot² I₃) (radians; σ_rot per
  axis, so the rotation angle has RMS √3 σ_rot), δt ~ N(0, σ_t² I₃) metres;
- depth, per image: a global scale exp(σ_s z), z ~ N(0, 1); optionally smooth noise, the
  depth multiplied by the bilinear interpolation of exp(σ_n z) over a grid of values
  z ~ N(0, 1) at most `depth_noise_px` pixels apart, spanning the image (normals are kept:
  a global scale leaves them unchanged, smooth noise changes them little).
The draws come from numpy.random.default_rng(seed) in a fixed order (ω, δt, z, then the noise
grids of image 1 and 2, each (B, N, ...)), so results depend on the seed and the batch, not
on the backend or how the draws are split over kernel calls. With one seed per pair
(`seed=` a sequence of B ints) pair b's draws come from its own default_rng(seed[b]) in the
same order, so a batch gives each pair exactly what a call on that pair alone gives (the
builder seeds each pair by its pair id and batches them).

Cost: the draws of many pairs share one kernel call (`max_pairs_per_call` draws each). The
draws reuse the pair's depth maps and normals (kernel row indices), and a global depth scale
is a constant of the pair (no copied maps); only smooth noise writes perturbed depth maps.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
import torch

from rubik_dataset.boxes import CRITERIA, assign_bins, assign_box
from rubik_dataset.covisibility.api import compute, normals_of
from rubik_dataset.covisibility.inputs import Inputs, for_rows, prepare
from rubik_dataset.covisibility.options import LabelOptions, resolve_options


@dataclass(frozen=True)
class BoxStability:
    """Box stability of B pairs under N draws (numpy; an unbatched pair is a batch of one)."""

    box: np.ma.MaskedArray          # (B,) box id of the unperturbed pair (masked: in no box)
    box_stability: np.ndarray       # (B,) fraction of the draws in that box ("no box" counts as one)
    criteria: dict                  # criterion -> (B,) of the unperturbed pair
    draws: dict                     # criterion -> (B, N) per draw
    draw_box: np.ma.MaskedArray     # (B, N) box id per draw
    std: dict                       # criterion -> (B,) standard deviation over the draws (ddof 0)
    iqr: dict                       # criterion -> (B,) 75th - 25th percentile over the draws
    # (std and iqr leave out draws with a NaN criterion, i.e. without co-visible pixels; NaN if none is left)


def _sigma(value, name: str, B: int, per_image: bool = False) -> np.ndarray:
    """A sigma as float64 (B,) or, per image, (B, 2): from a number, (B,) or (B, 2)."""
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    a = np.asarray(value, dtype=np.float64)
    shapes = [(), (B,)] + ([(B, 2)] if per_image else [])
    if a.shape not in shapes or not (np.isfinite(a) & (a >= 0)).all():
        raise ValueError(f"{name}: expected finite values >= 0 of shape " + " or ".join(map(str, shapes))
                         + f", got {value!r}")
    if per_image:
        return np.broadcast_to(a[:, None] if a.shape == (B,) else a, (B, 2)).copy()
    return np.broadcast_to(a, (B,)).copy()


def _rotations(w: np.ndarray) -> np.ndarray:
    """Exp of rotation vectors (..., 3), radians: Rodrigues' formula."""
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    k = w / np.where(theta[..., 0] > 0, theta[..., 0], 1.0)
    Kx = np.zeros(w.shape[:-1] + (3, 3))
    Kx[..., 0, 1], Kx[..., 0, 2], Kx[..., 1, 2] = -k[..., 2], k[..., 1], -k[..., 0]
    Kx = Kx - np.swapaxes(Kx, -1, -2)
    return np.eye(3) + np.sin(theta) * Kx + (1 - np.cos(theta)) * (Kx @ Kx)


# Smooth noise writes one perturbed copy of each depth map per draw: at most this many pixels per call.
NOISE_PIXELS_PER_CALL = 2**24


def _grid(size: int, px: float) -> int:
    return max(2, math.ceil((size - 1) / px) + 1)


def _interpolation(n: int, g: int, dtype, device) -> torch.Tensor:
    """(n, g) weights of the linear interpolation at n points of g values spanning the same
    interval (first and last points coincide)."""
    x = torch.arange(n, dtype=torch.float64) * ((g - 1) / (n - 1))
    i0 = x.floor().clamp(max=g - 2).long()
    w = x - i0
    A = torch.zeros(n, g, dtype=torch.float64)
    A[torch.arange(n), i0] = 1 - w
    A[torch.arange(n), i0 + 1] = w
    return A.to(dtype=dtype, device=device)


def _noised(d: torch.Tensor, z: np.ndarray, sigma: np.ndarray, N: int) -> torch.Tensor:
    """Depth maps d (b, H, W) times the bilinear interpolation of exp(sigma z) for the N
    draws of each, z (b, N, gh, gw) the grid values. Returns (b N, H, W). (Interpolating the
    factors rather than their logarithm saves a pass over the full maps.)"""
    b, H, W = d.shape
    m = torch.from_numpy(np.exp(sigma[:, None, None, None] * z)).to(dtype=d.dtype, device=d.device)
    m = _interpolation(H, z.shape[2], d.dtype, d.device) @ (m @ _interpolation(W, z.shape[3], d.dtype, d.device).T)
    return m.mul_(d[:, None]).reshape(b * N, H, W)


def _standard_normals(seed, B: int, shapes: dict) -> dict:
    """Standard normal arrays (B, *shape) in the order of `shapes`: from one generator for an
    int seed, or from one generator per pair for B seeds (each pair's arrays are then those
    of a batch of one with its seed)."""
    if np.ndim(seed) == 0:
        rng = np.random.default_rng(int(seed))
        return {k: rng.standard_normal((B, *shape)) for k, shape in shapes.items()}
    # not via np.asarray: seeds >= 2**63 mixed with small ones would become float64
    seeds = [int(x) for x in (seed.tolist() if isinstance(seed, (np.ndarray, torch.Tensor)) else seed)]
    if len(seeds) != B or np.ndim(seed) != 1:
        raise ValueError(f"seed: expected an int or one per pair ({B},), got {len(seeds)} of them")
    rngs = [np.random.default_rng(x) for x in seeds]
    per_pair = [{k: rng.standard_normal((1, *shape)) for k, shape in shapes.items()} for rng in rngs]
    return {k: np.concatenate([d[k] for d in per_pair]) for k in shapes}


def _spreads(x: np.ndarray):
    with warnings.catch_warnings(), np.errstate(invalid="ignore"):
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN rows give NaN
        q75, q25 = np.nanpercentile(x, [75, 25], axis=1)
        return np.nanstd(x, axis=1), q75 - q25


def _criteria(inp: Inputs):
    """overlap_pct, scale_ratio, viewpoint_deg (numpy (B,)) of the pairs of inp."""
    _, _, n_cov, scale, angle = compute(inp, labels=False)
    pixels = inp.d1.shape[1] * inp.d1.shape[2] + inp.d2.shape[1] * inp.d2.shape[2]
    return [(n_cov.double() * (100.0 / pixels)).cpu().numpy(), scale.cpu().numpy(), angle.cpu().numpy()]


def box_stability(depth1, depth2, K1, K2, cam2_from_cam1, normals1=None, normals2=None, *,
                  rot_sigma_deg=0.0, trans_sigma_m=0.0, depth_scale_sigma=0.0, depth_noise_sigma=0.0,
                  depth_noise_px: float = 32.0, n_draws: int = 16, seed=0, boxes=None,
                  options: LabelOptions | None = None, max_pairs_per_call: int = 256) -> BoxStability:
    """Box stability and criteria spreads of each pair under `n_draws` random perturbations
    (module docstring). Inputs as `pair_criteria` (normals computed from depth when not
    given); rot_sigma_deg, trans_sigma_m: a number or one per pair (B,); depth_scale_sigma,
    depth_noise_sigma: a number, one per pair (B,) or one per image (B, 2); seed: an int, or
    one per pair (B,) for draws independent of the batch (module docstring); boxes: the box
    set (default: the paper's); options: the label options (default: the paper's)."""
    if isinstance(n_draws, bool) or not isinstance(n_draws, (int, np.integer)) or n_draws < 1:
        raise ValueError(f"n_draws: expected a positive int, got {n_draws!r}")
    if not (isinstance(depth_noise_px, (int, float)) and depth_noise_px > 0):
        raise ValueError(f"depth_noise_px: expected a positive grid spacing in pixels, got {depth_noise_px!r}")
    inp = prepare(depth1, depth2, K1, K2, cam2_from_cam1, normals1, normals2, resolve_options(options))
    inp.n1, inp.n2 = normals_of(inp, 1), normals_of(inp, 2)  # once, shared by the draws
    B, N = inp.batch_size, int(n_draws)
    (_, H1, W1), (_, H2, W2) = inp.d1.shape, inp.d2.shape
    rot, trans = _sigma(rot_sigma_deg, "rot_sigma_deg", B), _sigma(trans_sigma_m, "trans_sigma_m", B)
    s_scale = _sigma(depth_scale_sigma, "depth_scale_sigma", B, per_image=True)
    s_noise = _sigma(depth_noise_sigma, "depth_noise_sigma", B, per_image=True)
    shapes = {"omega": (N, 3), "dt": (N, 3), "scale": (N, 2)}
    if bool((s_noise > 0).any()):
        shapes.update(z1=(N, _grid(H1, depth_noise_px), _grid(W1, depth_noise_px)),
                      z2=(N, _grid(H2, depth_noise_px), _grid(W2, depth_noise_px)))
    z = _standard_normals(seed, B, shapes)
    omega = z["omega"] * np.radians(rot)[:, None, None]
    dt = z["dt"] * trans[:, None, None]
    scale = np.exp(z["scale"] * s_scale[:, None, :])
    noisy = "z1" in z
    if noisy:
        z1, z2 = z["z1"], z["z2"]
    # perturbed poses, float64: x2 = dR (R x1 + t) + dt
    T = inp.T.cpu().numpy()
    dR = _rotations(omega)
    Tp = np.broadcast_to(np.eye(4), (B, N, 4, 4)).copy()
    Tp[..., :3, :3] = dR @ T[:, None, :3, :3]
    Tp[..., :3, 3] = (dR @ T[:, None, :3, 3, None])[..., 0] + dt
    dev = inp.device
    as_t = lambda a: torch.from_numpy(np.ascontiguousarray(a)).to(dev)  # noqa: E731

    base = _criteria(inp)
    draws = [np.empty((B, N)) for _ in CRITERIA]
    per_call = int(max_pairs_per_call)
    if noisy:
        per_call = min(per_call, max(N, NOISE_PIXELS_PER_CALL // (H1 * W1 + H2 * W2)))
    step = max(1, per_call // N)  # pairs per kernel call
    for b0 in range(0, B, step):
        b1 = min(B, b0 + step)
        rows = torch.arange(b0, b1, device=dev).repeat_interleave(N)
        depth = None
        if noisy:
            depth = (_noised(inp.d1[b0:b1], z1[b0:b1], s_noise[b0:b1, 0], N),
                     _noised(inp.d2[b0:b1], z2[b0:b1], s_noise[b0:b1, 1], N))
        sc = scale[b0:b1].reshape(-1, 2)
        part = for_rows(inp, rows, as_t(Tp[b0:b1].reshape(-1, 4, 4)), as_t(sc[:, 0]), as_t(sc[:, 1]), depth)
        for out, values in zip(draws, _criteria(part)):
            out[b0:b1] = values.reshape(b1 - b0, N)

    box = assign_box(assign_bins(*base), boxes)
    draw_box = assign_box(assign_bins(*draws), boxes)
    same_box = np.ma.getdata(draw_box) == np.ma.getdata(box)[:, None]
    no_box, draw_no_box = np.ma.getmaskarray(box)[:, None], np.ma.getmaskarray(draw_box)
    same = np.where(no_box, draw_no_box, ~draw_no_box & same_box)
    spreads = [_spreads(x) for x in draws]
    return BoxStability(
        box=box,
        box_stability=same.mean(axis=1),
        criteria=dict(zip(CRITERIA, base)),
        draws=dict(zip(CRITERIA, draws)),
        draw_box=draw_box,
        std={c: s[0] for c, s in zip(CRITERIA, spreads)},
        iqr={c: s[1] for c, s in zip(CRITERIA, spreads)},
    )
