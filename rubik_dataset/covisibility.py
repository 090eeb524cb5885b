"""Co-visibility maps and difficulty criteria of image pairs (SPEC §2–3, paper §3.3–3.4).

    labels1, labels2 = covisibility_maps(D1, D2, K1, K2, cam2_from_cam1)
    crit = pair_criteria(D1, D2, K1, K2, cam2_from_cam1, N1, N2)
    crit.overlap_pct, crit.scale_ratio, crit.viewpoint_deg

Inputs are one pair (`D` of shape (H, W)) or a batch of pairs ((B, H, W)); the two
sides of a pair may differ in size and intrinsics. NumPy in -> NumPy out, torch in
-> torch out on the input's device. `K` may be (3, 3) (shared by the batch) or
(B, 3, 3), the pose (4, 4) or (B, 4, 4).

How it is computed (and why it is fast). A direct transcription of SPEC §2 makes a
few dozen memory-bound passes over (B, H, W, 3) tensors. Here the per-pixel work of one direction
is reduced algebraically to a handful of scalars:

- X2 = D1 · (R K1⁻¹) p1 + t: one 3×3 matrix per pair, precomputed in float64.
- The warped-back depth needs no second back-projection: p12 is the projection
  of X2, so X2' = (D2s / X2.z) X2 and D̂1 = (D2s / X2.z) (D1 + c) − c with
  c = (Rᵀ t).z. The relative test is evaluated as |D̂1 − D1| > tau · D1 (no division).
- Distances and angles need no change of frame: ‖X1‖ = ‖X2 − t‖,
  ‖X1 − c2‖ = ‖X2‖ and angle(X1, X1 − c2) = angle(X2 − t, X2).
- Pixel coordinates come from broadcast aranges and the four bilinear taps are
  indexed loads, so a compiled kernel derives everything from its loop indices.
- The medians are exact without sorting everything: a per-pair histogram finds the
  bin(s) holding the middle rank(s); only the few values in those bins are sorted.

Backends (`RUBIK_COVIS_BACKEND=auto|native|compiled|eager`):

- `native` (CPU default): `csrc/covisibility.cpp`, built on first use by
  `rubik_dataset.native` and run on torch's thread budget, in the input's precision.
  float32 runs an AVX-512 or AVX2 kernel where the CPU has one (`RUBIK_NATIVE_KERNEL=
  auto|avx512|avx2|portable`, see `native_float32_kernels()`), else portable C++.
  Per pixel it keeps only monotone keys of the criteria, so no square root or atan2
  is taken per pixel, and it takes exact medians from a per-pair histogram.
- `compiled`: the torch kernel below through `torch.compile` (CPU fallback when no
  C++ compiler is present and a call is large enough to pay for compiling).
- `eager`: the same torch code, op by op; always used on CUDA.
All backends give the same labels; criteria agree to float rounding.
"""
from __future__ import annotations

import ctypes
import math
import numbers
import os
import threading
import warnings
from dataclasses import dataclass

import numpy as np
import torch

from . import native
from .geometry import check_intrinsics, check_rigid, is_numpy, normals_from_depth, to_torch

# label values (SPEC §2)
OUTSIDE, OCCLUDED, COVISIBLE, INVALID = 0, 1, 2, 3
LABEL_NAMES = {OUTSIDE: "outside FoV", OCCLUDED: "occluded", COVISIBLE: "co-visible", INVALID: "no valid depth"}

# A point that projects within this many pixels of the image border counts as inside
# (and is sampled on the border): it absorbs rounding, so that e.g. the identity pose
# keeps the last row and column co-visible.
BORDER_TOL_PX = 1e-3


@dataclass(frozen=True)
class PairCriteria:
    """Difficulty criteria of a pair (SPEC §3) and its two co-visibility maps.

    Unbatched input: Python floats. Batched input: (B,) float64 arrays / tensors.
    `scale_ratio` and `viewpoint_deg` are NaN when the pair has no co-visible pixel."""

    overlap_pct: "float | np.ndarray | torch.Tensor"
    scale_ratio: "float | np.ndarray | torch.Tensor"
    viewpoint_deg: "float | np.ndarray | torch.Tensor"
    labels1: "np.ndarray | torch.Tensor"
    labels2: "np.ndarray | torch.Tensor"


# --------------------------------------------------------------------------- input checks
class _Inputs:
    """Validated, batched torch inputs of one call."""

    __slots__ = ("d1", "d2", "K1", "K2", "T", "n1", "n2", "tau", "sin_eps", "batched", "numpy", "dtype", "device")


def _check_depth(d, name: str) -> None:
    if d.dim() not in (2, 3):
        raise ValueError(f"{name}: expected a depth map (H, W) or a batch (B, H, W), got shape {tuple(d.shape)}")
    if not d.is_floating_point():
        raise ValueError(f"{name}: expected floating-point depth in metres (float32/float64), got dtype {d.dtype}")
    if d.shape[-1] < 2 or d.shape[-2] < 2:
        raise ValueError(f"{name}: images must be at least 2×2 pixels, got shape {tuple(d.shape)}")


def _batch_matrix(M, name: str, B: int, batched: bool, size: int, device) -> torch.Tensor:
    """(size, size) or (B, size, size) -> float64 (B, size, size)."""
    m = to_torch(M, dtype=torch.float64, device=device)
    if m.dim() == 2:
        return m.expand(B, size, size)
    if m.dim() == 3 and batched and m.shape[0] in (1, B):
        return m.expand(B, size, size)
    raise ValueError(f"{name}: expected shape ({size}, {size})" + (f" or ({B}, {size}, {size})" if batched else "")
                     + f" to match the depth maps, got {tuple(m.shape)}")


def _prepare(depth1, depth2, K1, K2, cam2_from_cam1, normals1, normals2, tau, eps_deg) -> _Inputs:
    inp = _Inputs()
    inp.numpy = is_numpy(depth1)
    for name, arr in (("depth1", depth1), ("depth2", depth2)):
        if not isinstance(arr, torch.Tensor):
            a = np.asarray(arr)
            if not (np.issubdtype(a.dtype, np.floating)):
                raise ValueError(f"{name}: expected floating-point depth in metres (float32/float64), got dtype {a.dtype}")
    d1 = to_torch(depth1)
    d2 = to_torch(depth2, device=d1.device)
    _check_depth(d1, "depth1")
    _check_depth(d2, "depth2")
    if d1.dim() != d2.dim() or (d1.dim() == 3 and d1.shape[0] != d2.shape[0]):
        raise ValueError(f"depth1 {tuple(d1.shape)} and depth2 {tuple(d2.shape)}: expected both (H, W) or both "
                         "(B, H, W) with the same batch size B")
    inp.batched = d1.dim() == 3
    if not inp.batched:
        d1, d2 = d1[None], d2[None]
    B = d1.shape[0]
    inp.device = d1.device
    inp.dtype = torch.float64 if torch.float64 in (d1.dtype, d2.dtype) else torch.float32
    inp.d1, inp.d2 = d1.to(inp.dtype), d2.to(inp.dtype)
    check_intrinsics(K1, "K1")
    check_intrinsics(K2, "K2")
    check_rigid(cam2_from_cam1, "cam2_from_cam1")
    inp.K1 = _batch_matrix(K1, "K1", B, inp.batched, 3, inp.device)
    inp.K2 = _batch_matrix(K2, "K2", B, inp.batched, 3, inp.device)
    inp.T = _batch_matrix(cam2_from_cam1, "cam2_from_cam1", B, inp.batched, 4, inp.device)
    for name, K in (("K1", inp.K1), ("K2", inp.K2)):
        bottom = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64, device=inp.device)
        if (K[:, 2] - bottom).abs().amax() > 1e-9 or K[:, 1, 0].abs().amax() > 1e-9:
            raise ValueError(f"{name}: expected a pinhole matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]]")
    inp.n1 = _prepare_normals(normals1, "normals1", inp.d1, inp)
    inp.n2 = _prepare_normals(normals2, "normals2", inp.d2, inp)
    if not (isinstance(tau, numbers.Real) and math.isfinite(tau) and tau > 0):
        raise ValueError(f"tau: expected a positive relative depth tolerance (SPEC: 0.05), got {tau!r}")
    if not (isinstance(eps_deg, numbers.Real) and 0 <= eps_deg < 90):
        raise ValueError(f"eps_deg: expected an angle in [0, 90) degrees (SPEC: 5), got {eps_deg!r}")
    inp.tau = float(tau)
    inp.sin_eps = math.sin(math.radians(eps_deg))
    return inp


def _prepare_normals(normals, name, depth, inp: _Inputs):
    if normals is None:
        return None  # computed lazily from depth (see _normals)
    n = to_torch(normals, device=inp.device)
    if not n.is_floating_point():
        raise ValueError(f"{name}: expected floating-point unit normals, got dtype {n.dtype}")
    expected = tuple(depth.shape) + (3,)
    if not inp.batched:
        if tuple(n.shape) != expected[1:]:
            raise ValueError(f"{name}: expected shape {expected[1:]} (H, W, 3) matching the depth map, got {tuple(n.shape)}")
        n = n[None]
    elif tuple(n.shape) != expected:
        raise ValueError(f"{name}: expected shape {expected} (B, H, W, 3) matching the depth maps, got {tuple(n.shape)}")
    return n.to(inp.dtype)


# --------------------------------------------------------------------------- per-pixel kernel
def _pinhole_inverse(K):
    """Closed-form inverse of (B, 3, 3) [[fx, s, cx], [0, fy, cy], [0, 0, 1]]."""
    fx, s, cx, fy, cy = K[:, 0, 0], K[:, 0, 1], K[:, 0, 2], K[:, 1, 1], K[:, 1, 2]
    o, z = torch.ones_like(fx), torch.zeros_like(fx)
    return torch.stack([1 / fx, -s / (fx * fy), (s * cy - cx * fy) / (fx * fy),
                        z, 1 / fy, -cy / fy, z, z, o], -1).reshape(-1, 3, 3)


def _direction_params(K_src, K_dst, R, t) -> torch.Tensor:
    """Per-pair constants of one direction src -> dst (x_dst = R x_src + t), float64 (B, 21):
    A = R K_src⁻¹ (9), t (3), fx, s, cx, fy, cy of K_dst (5), c = (Rᵀ t).z (1) and the
    third row of R (3, for the normal test)."""
    A = R @ _pinhole_inverse(K_src)
    c = (R[:, :, 2] * t).sum(-1, keepdim=True)
    kd = torch.stack([K_dst[:, 0, 0], K_dst[:, 0, 1], K_dst[:, 0, 2], K_dst[:, 1, 1], K_dst[:, 1, 2]], -1)
    return torch.cat([A.reshape(-1, 9), t, kd, c, R[:, 2, :]], -1)


# Histogram keys for the exact medians. The bit pattern of a non-negative float32,
# read as an int32, is monotone in its value; its top bits are a log-spaced histogram
# bin with 2**(23 - _SHIFT) bins per octave (0.05 % wide) that needs no min/max pass.
_SHIFT = 12
_ONE_BITS = 0x3F800000 >> _SHIFT  # key of 1.0
_NB_RATIO = 6 << (23 - _SHIFT)  # scale ratios in [1, 64); larger ones share the last bin
_NB_ANGLE = 8 << (23 - _SHIFT)  # 1 + angle in [1, 256)


def _hist_keys(x, nbins: int):
    """Per-row histogram key of each value x >= 1 (NaN = missing): row * (nbins + 1) + bin,
    with bin = nbins for a missing value. Non-decreasing in x within a row."""
    b = torch.clamp((x.view(torch.int32) >> _SHIFT) - _ONE_BITS, 0, nbins - 1)
    b = torch.where(torch.isnan(x), torch.full_like(b, nbins), b)
    rows = torch.arange(x.shape[0], device=x.device, dtype=torch.int32).reshape((-1,) + (1,) * (x.dim() - 1))
    return b + rows * (nbins + 1)


def _valid(d):
    return (d > 0) & (d < float("inf"))  # False for NaN too


def _direction_kernel(d_src, d_dst, n_src, P, tau: float, sin_eps: float):
    """One direction of SPEC §2 for a batch of pairs: pure pointwise over the source
    pixels with same-shape outputs, so that `torch.compile` makes it a single loop
    (pixel coordinates come from the loop indices, taps are indirect loads).

    d_src (B, Hs, Ws), d_dst (B, Hd, Wd): depth maps as given (invalid = <= 0, NaN, inf);
    n_src (B, Hs, Ws, 3) or None; P (B, 21) from `_direction_params` (compute dtype).
    Returns (B, Hs, Ws): labels (uint8); off the co-visible pixels NaN, else the scale
    ratio r = max(d1/d2, d2/d1) and the angle (°) between the two lines of sight;
    and the histogram keys of both (`_hist_keys`)."""
    B, Hs, Ws = d_src.shape
    H_dst, W_dst = d_dst.shape[1], d_dst.shape[2]
    dev = d_src.device
    u = torch.arange(Ws, device=dev).to(d_src.dtype)[None, None, :]
    v = torch.arange(Hs, device=dev).to(d_src.dtype)[None, :, None]
    p = P[:, :, None, None]  # (B, 21, 1, 1): broadcasts over pixels
    valid = _valid(d_src)
    d = torch.where(valid, d_src, torch.ones_like(d_src))  # keeps the arithmetic finite on invalid pixels
    x = d * (p[:, 0] * u + p[:, 1] * v + p[:, 2]) + p[:, 9]
    y = d * (p[:, 3] * u + p[:, 4] * v + p[:, 5]) + p[:, 10]
    z = d * (p[:, 6] * u + p[:, 7] * v + p[:, 8]) + p[:, 11]
    iz = 1.0 / z
    u2 = (p[:, 12] * x + p[:, 13] * y) * iz + p[:, 14]
    v2 = p[:, 15] * y * iz + p[:, 16]
    e = BORDER_TOL_PX
    inside = valid & (z > 0) & (u2 >= -e) & (u2 <= W_dst - 1 + e) & (v2 >= -e) & (v2 <= H_dst - 1 + e)
    uc = torch.where(inside, u2, torch.zeros_like(u2)).clamp(0, W_dst - 1)
    vc = torch.where(inside, v2, torch.zeros_like(v2)).clamp(0, H_dst - 1)
    # taps (u0, v0), (u0+1, v0), ...; clamped so that a sample on the last row/column stays inside
    u0 = torch.clamp(torch.floor(uc), max=W_dst - 2)
    v0 = torch.clamp(torch.floor(vc), max=H_dst - 2)
    fu = uc - u0
    fv = vc - v0
    b = torch.arange(B, device=dev)[:, None, None]
    iu, iv = u0.long(), v0.long()
    g00, g01 = d_dst[b, iv, iu], d_dst[b, iv, iu + 1]
    g10, g11 = d_dst[b, iv + 1, iu], d_dst[b, iv + 1, iu + 1]
    taps = _valid(g00) & _valid(g01) & _valid(g10) & _valid(g11)
    d2s = (1 - fv) * ((1 - fu) * g00 + fu * g01) + fv * ((1 - fu) * g10 + fu * g11)
    c = p[:, 17]
    d_hat = d2s * (d + c) * iz - c
    covis = inside & taps & ((d_hat - d).abs() <= tau * d)
    if n_src is not None:
        rn = p[:, 18] * n_src[..., 0] + p[:, 19] * n_src[..., 1] + p[:, 20] * n_src[..., 2]
        covis = covis & ~(rn > sin_eps)  # a NaN normal does not fail the test
    labels = torch.where(~valid, INVALID, torch.where(inside, torch.where(covis, COVISIBLE, OCCLUDED), OUTSIDE))
    # distances to the two camera centres and the angle between the lines of sight
    tx, ty, tz = p[:, 9], p[:, 10], p[:, 11]
    dist2 = torch.sqrt(x * x + y * y + z * z)
    ex, ey, ez = x - tx, y - ty, z - tz
    dist1 = torch.sqrt(ex * ex + ey * ey + ez * ez)
    ratio = torch.maximum(dist1, dist2) / torch.minimum(dist1, dist2)
    cx_, cy_, cz_ = y * tz - z * ty, z * tx - x * tz, x * ty - y * tx
    angle = torch.rad2deg(torch.atan2(torch.sqrt(cx_ * cx_ + cy_ * cy_ + cz_ * cz_), x * ex + y * ey + z * ez))
    nan = torch.full_like(ratio, float("nan"))
    ratio = torch.where(covis, ratio, nan)
    angle = torch.where(covis, angle, nan)
    # keys from the float32-rounded values: rounding is monotone, so keys stay ordered for float64 too
    return (labels.to(torch.uint8), ratio, angle,
            _hist_keys(ratio.float(), _NB_RATIO), _hist_keys(angle.float() + 1, _NB_ANGLE))


# --------------------------------------------------------------------------- backends
_BACKEND_ENV = "RUBIK_COVIS_BACKEND"  # auto | native | compiled | eager
_COMPILE_MIN_PIXELS = 2_000_000  # below this, a call is too small to amortise a compile
_compiled: dict = {}
_compile_failed = False
_native_warned = False


def backend_for(device: torch.device, n_pixels: int, largest_image: int = 0) -> str:
    """The backend of a call on `device` with `n_pixels` source pixels in all (and
    `largest_image` pixels in its largest map): native, compiled or eager."""
    global _native_warned
    mode = os.environ.get(_BACKEND_ENV, "auto").lower()
    if mode not in ("auto", "native", "compiled", "eager"):
        raise ValueError(f"{_BACKEND_ENV}: expected auto, native, compiled or eager, got {mode!r}")
    if device.type != "cpu" or mode == "eager":
        return "eager"
    if mode in ("auto", "native") and largest_image < 2**31:  # the kernel indexes a map with int32
        try:
            _native_lib()
            return "native"
        except native.NativeUnavailable as err:
            if mode == "native":
                raise RuntimeError(f"{_BACKEND_ENV}=native: the native kernel is unavailable: {err}") from err
            if not _native_warned:
                _native_warned = True
                warnings.warn(f"rubik_dataset.covisibility: native kernel unavailable ({err}); using torch "
                              f"(set {_BACKEND_ENV}=compiled or eager to silence)", RuntimeWarning)
    if _compile_failed:
        return "eager"
    return "compiled" if mode == "compiled" or n_pixels >= _COMPILE_MIN_PIXELS else "eager"


_KERNEL_ENV = "RUBIK_NATIVE_KERNEL"  # auto | avx512 | avx2 | portable: the float32 native kernel
_FLOAT32_KERNELS = ("avx512", "avx2", "portable")  # best first


def _native_lib():
    lib = native.load("covisibility")
    if not getattr(lib, "_rubik_typed", False):
        ptr, i64, f64 = ctypes.c_void_p, ctypes.c_int64, ctypes.c_double
        names = ["rubik_pair_criteria_f32", "rubik_pair_criteria_f64"]
        names += [f"rubik_pair_criteria_f32_{k}" for k in _FLOAT32_KERNELS if hasattr(lib, f"rubik_pair_criteria_f32_{k}")]
        for name in names:
            fn = getattr(lib, name)
            fn.argtypes = [ptr] * 6 + [i64] * 6 + [f64] * 2 + [ptr] * 5
            fn.restype = ctypes.c_int
        for k in _FLOAT32_KERNELS:  # one direction of one pair (SIMD kernels)
            if hasattr(lib, f"rubik_direction_f32_{k}"):
                fn = getattr(lib, f"rubik_direction_f32_{k}")
                fn.argtypes = [ptr] * 4 + [i64] * 4 + [f64] * 2 + [ptr] * 4
                fn.restype = i64
        if hasattr(lib, "rubik_medians_f32"):
            lib.rubik_medians_f32.argtypes = [ptr, ptr, i64, ptr, ptr, i64, ptr, ptr, ptr, ptr]
            lib.rubik_medians_f32.restype = ctypes.c_int
            lib.rubik_hist_size.restype = i64
        lib._rubik_typed = True
    return lib


def native_float32_kernels() -> list[str]:
    """The float32 native kernels built for this CPU, best first (e.g. ['avx512', 'avx2',
    'portable']); `RUBIK_NATIVE_KERNEL` picks one (default: the first). Raises
    native.NativeUnavailable without a native build."""
    lib = _native_lib()
    if not hasattr(lib, "_rubik_float32_kernels"):  # a failed symbol lookup is slow: once per library
        lib._rubik_float32_kernels = [k for k in _FLOAT32_KERNELS if hasattr(lib, f"rubik_pair_criteria_f32_{k}")]
    return list(lib._rubik_float32_kernels)


def _float32_kernel_name() -> str:
    want = os.environ.get(_KERNEL_ENV, "auto").lower()
    built = native_float32_kernels()
    if want == "auto":
        return built[0]
    if want not in built:
        raise ValueError(f"{_KERNEL_ENV}={want!r}: expected auto or one of the kernels built for this CPU: "
                         + ", ".join(built))
    return want


_scratch = threading.local()  # per calling thread: key buffers of the split-direction path
# Below this many pixels per pair, handing one direction to another thread costs about what
# it saves (measured: 400×225 no gain, 800×450 1.4× for a single pair).
_SPLIT_MIN_PIXELS = 2**18


def _scratch_int32(n: int) -> torch.Tensor:
    buf = getattr(_scratch, "buf", None)
    if buf is None or buf.numel() < n:
        buf = _scratch.buf = torch.empty(n, dtype=torch.int32)
    return buf[:n]


def _native_criteria(inp: _Inputs, P12, P21, n1, n2):
    """Labels and criteria of all pairs with the native kernel (pairs split over threads;
    with fewer pairs than threads and large maps, the two directions of each pair run on
    two threads).
    Returns labels1 (B, H1, W1), labels2 (B, H2, W2) uint8, |C12| + |C21| (B,) int64,
    scale ratio and angle (B,) float64."""
    lib = _native_lib()
    B, H1, W1 = inp.d1.shape
    _, H2, W2 = inp.d2.shape
    kernel = _float32_kernel_name() if inp.dtype == torch.float32 else "f64"
    d1, d2 = inp.d1.contiguous(), inp.d2.contiguous()
    n1 = None if n1 is None else n1.to(inp.dtype).contiguous()
    n2 = None if n2 is None else n2.to(inp.dtype).contiguous()
    P12, P21 = P12.double().contiguous(), P21.double().contiguous()
    lab1 = torch.empty((B, H1, W1), dtype=torch.uint8)
    lab2 = torch.empty((B, H2, W2), dtype=torch.uint8)
    count = torch.empty(B, dtype=torch.int64)
    scale, angle = torch.empty(B, dtype=torch.float64), torch.empty(B, dtype=torch.float64)
    ptr = lambda x: None if x is None else x.data_ptr()
    if (B < torch.get_num_threads() and H1 * W1 + H2 * W2 >= _SPLIT_MIN_PIXELS
            and kernel in ("avx512", "avx2")):  # the SIMD kernels export one direction
        _native_directions(lib, kernel, inp, (d1, d2, n1, n2, P12, P21), (lab1, lab2, count, scale, angle))
        return lab1, lab2, count, scale, angle
    fn = getattr(lib, f"rubik_pair_criteria_{'f64' if kernel == 'f64' else 'f32_' + kernel}")
    args = [ptr(x) for x in (d1, d2, n1, n2, P12, P21)]
    outs = [ptr(x) for x in (lab1, lab2, count, scale, angle)]

    def chunk(b0: int, b1: int) -> None:
        if fn(*args, b0, b1, H1, W1, H2, W2, inp.tau, inp.sin_eps, *outs) != 0:
            raise MemoryError(f"rubik_dataset.covisibility: no memory for the scratch of pairs {b0}..{b1 - 1}")

    native.parallel_chunks(chunk, B)
    return lab1, lab2, count, scale, angle


def _native_directions(lib, kernel: str, inp: _Inputs, ins, outs) -> None:
    """The native float32 path with each pair's two directions as separate tasks (for
    batches smaller than the thread count): every task fills its own keys and histogram,
    then one call per pair merges them into the medians."""
    d1, d2, n1, n2, P12, P21 = ins
    lab1, lab2, count, scale, angle = outs
    B, H1, W1 = d1.shape
    _, H2, W2 = d2.shape
    direction = getattr(lib, f"rubik_direction_f32_{kernel}")
    nh, nk = lib.rubik_hist_size(), max(H1 * W1, H2 * W2) + 16
    per_task = 2 * nk + nh  # keys r², keys θ, histogram
    scratch = _scratch_int32(2 * B * per_task)
    base, item = scratch.data_ptr(), scratch.element_size()
    at = lambda t, k: base + (t * per_task + k) * item  # task t's buffer k (0: r², nk: θ, 2 nk: histogram)
    found = [0] * (2 * B)

    def task(t0: int, t1: int) -> None:
        for t in range(t0, t1):
            b, second = divmod(t, 2)
            if second:
                src, dst, nrm, P, lab, Hs, Ws, Hd, Wd = d2, d1, n2, P21, lab2, H2, W2, H1, W1
            else:
                src, dst, nrm, P, lab, Hs, Ws, Hd, Wd = d1, d2, n1, P12, lab1, H1, W1, H2, W2
            n = direction(src[b].data_ptr(), dst[b].data_ptr(), None if nrm is None else nrm[b].data_ptr(),
                          P[b].data_ptr(), Hs, Ws, Hd, Wd, inp.tau, inp.sin_eps, lab[b].data_ptr(),
                          at(t, 0), at(t, nk), at(t, 2 * nk))
            if n < 0:
                raise MemoryError(f"rubik_dataset.covisibility: no memory for the scratch of pair {b}")
            found[t] = n

    native.parallel_chunks(task, 2 * B)
    for b in range(B):
        t, u = 2 * b, 2 * b + 1
        if lib.rubik_medians_f32(at(t, 0), at(t, nk), found[t], at(u, 0), at(u, nk), found[u], at(t, 2 * nk),
                                 at(u, 2 * nk), scale.data_ptr() + 8 * b, angle.data_ptr() + 8 * b) != 0:
            raise MemoryError(f"rubik_dataset.covisibility: no memory for the medians of pair {b}")
        count[b] = found[t] + found[u]


def _run(fn, *args):
    """Run `fn` compiled (cached per function) and fall back to eager once and for all on failure."""
    global _compile_failed
    try:
        if fn not in _compiled:
            _compiled[fn] = torch.compile(fn, dynamic=True)
        return _compiled[fn](*args)
    except Exception as err:  # no C++ compiler, unsupported platform, ...
        _compile_failed = True
        warnings.warn(f"rubik_dataset.covisibility: torch.compile failed ({type(err).__name__}: {err}); "
                      f"using the eager implementation (set {_BACKEND_ENV}=eager to silence)", RuntimeWarning)
        return fn(*args)


# --------------------------------------------------------------------------- exact median
def _nanmedian_rows(parts, nbins: int) -> torch.Tensor:
    """Exact median per row of the non-NaN values of several (B, ...) arrays taken
    together (mean of the two middle values for an even count, as numpy.median);
    NaN for an empty row. Returns the medians (B,) float64 and the counts (B,) int64.

    `parts` = [(values, keys)] with keys from `_hist_keys`: one histogram per row
    gives the bin(s) holding the middle rank(s); only the values in those bins are
    gathered and sorted."""
    B = parts[0][0].shape[0]
    device = parts[0][0].device
    # index_add_ rather than bincount: bincount scans its input twice more for min and max
    counts = torch.zeros(B * (nbins + 1), dtype=torch.int64, device=device)
    one = torch.ones((), dtype=torch.int64, device=device)
    for _, keys in parts:
        flat = keys.reshape(-1)
        counts.index_add_(0, flat, one.expand(flat.numel()))
    cum = counts.reshape(B, nbins + 1)[:, :nbins].cumsum(1)
    n = cum[:, -1]
    last = (n - 1).clamp_min(0)
    k_lo = last // 2  # 0-based ranks of the two middle values
    k_hi = torch.minimum(n // 2, last)
    b_lo = torch.searchsorted(cum, k_lo[:, None], right=True)  # first bin whose cumulative count exceeds the rank
    b_hi = torch.searchsorted(cum, k_hi[:, None], right=True)
    before = torch.where(b_lo > 0, cum.gather(1, (b_lo - 1).clamp_min(0)), torch.zeros_like(b_lo))[:, 0]
    offset = torch.arange(B, device=device)[:, None] * (nbins + 1)
    vals, rows = [], []
    for x, keys in parts:
        shape = (B,) + (1,) * (keys.dim() - 1)
        lo, hi = (b_lo + offset).to(keys.dtype).reshape(shape), (b_hi + offset).to(keys.dtype).reshape(shape)
        idx = ((keys >= lo) & (keys <= hi)).reshape(-1).nonzero()[:, 0]
        vals.append(x.reshape(-1)[idx])
        rows.append(idx // x[0].numel())
    vals, row = torch.cat(vals), torch.cat(rows)
    if vals.numel() == 0:
        return torch.full((B,), float("nan"), dtype=torch.float64, device=device), n
    # sort the candidates by (row, value): a value sort, then a stable sort by row
    order = torch.argsort(vals, stable=True)
    vals, row = vals[order], row[order]
    vals = vals[torch.argsort(row, stable=True)]
    per_row = torch.bincount(row, minlength=B)
    start = per_row.cumsum(0) - per_row
    top = vals.numel() - 1
    v_lo = vals[(start + k_lo - before).clamp(0, top)].double()
    v_hi = vals[(start + k_hi - before).clamp(0, top)].double()
    med = (v_lo + v_hi) / 2
    return torch.where(n == 0, torch.full_like(med, float("nan")), med), n


# --------------------------------------------------------------------------- public API
def _normals(inp: _Inputs, which: int):
    n = inp.n1 if which == 1 else inp.n2
    if n is None:
        d, K = (inp.d1, inp.K1) if which == 1 else (inp.d2, inp.K2)
        n = normals_from_depth(d, K.to(d.dtype))
    return n


def _compute(inp: _Inputs):
    """Labels of both images and the criteria of every pair, on the chosen backend.
    Returns labels1, labels2 (uint8), |C12| + |C21| (B,) int64, scale ratio, angle (B,) float64."""
    B, H1, W1 = inp.d1.shape
    _, H2, W2 = inp.d2.shape
    R, t = inp.T[:, :3, :3], inp.T[:, :3, 3]
    Rt = R.transpose(1, 2)
    P12 = _direction_params(inp.K1, inp.K2, R, t)
    P21 = _direction_params(inp.K2, inp.K1, Rt, -(Rt @ t[..., None])[..., 0])
    n1, n2 = _normals(inp, 1), _normals(inp, 2)
    backend = backend_for(inp.device, B * (H1 * W1 + H2 * W2), max(H1 * W1, H2 * W2))
    if backend == "native":
        return _native_criteria(inp, P12, P21, n1, n2)
    kernel = (lambda *a: _run(_direction_kernel, *a)) if backend == "compiled" else _direction_kernel
    l1, r1, a1, kr1, ka1 = kernel(inp.d1, inp.d2, n1, P12.to(inp.dtype), inp.tau, inp.sin_eps)
    l2, r2, a2, kr2, ka2 = kernel(inp.d2, inp.d1, n2, P21.to(inp.dtype), inp.tau, inp.sin_eps)
    scale, n_cov = _nanmedian_rows([(r1, kr1), (r2, kr2)], _NB_RATIO)  # over C12 ∪ C21; n_cov = |C12| + |C21|
    angle, _ = _nanmedian_rows([(a1, ka1), (a2, ka2)], _NB_ANGLE)
    return l1, l2, n_cov, scale, angle


def _finish_labels(lab, inp: _Inputs, H: int, W: int):
    lab = lab.reshape(-1, H, W)
    if not inp.batched:
        lab = lab[0]
    return lab.cpu().numpy() if inp.numpy else lab


def covisibility_maps(depth1, depth2, K1, K2, cam2_from_cam1, normals1=None, normals2=None,
                      tau: float = 0.05, eps_deg: float = 5.0):
    """Co-visibility label maps of both images (SPEC §2), uint8:
    0 outside FoV, 1 occluded, 2 co-visible, 3 no valid depth.

    depth1/depth2: (H, W) or (B, H, W) metres along z (<= 0, NaN, inf = invalid);
    K1/K2: (3, 3) or (B, 3, 3) at the depth resolution; cam2_from_cam1: (4, 4) or
    (B, 4, 4), x2 = R x1 + t; normals: (…, H, W, 3) unit, camera frame, facing the
    camera; computed from depth with `normals_from_depth` when not given."""
    inp = _prepare(depth1, depth2, K1, K2, cam2_from_cam1, normals1, normals2, tau, eps_deg)
    l1, l2, *_ = _compute(inp)
    return (_finish_labels(l1, inp, *inp.d1.shape[1:]), _finish_labels(l2, inp, *inp.d2.shape[1:]))


def pair_criteria(depth1, depth2, K1, K2, cam2_from_cam1, normals1=None, normals2=None,
                  tau: float = 0.05, eps_deg: float = 5.0) -> PairCriteria:
    """Overlap (%), scale ratio and viewpoint angle (°) of each pair (SPEC §3), with
    the two co-visibility maps. Same inputs as `covisibility_maps`."""
    inp = _prepare(depth1, depth2, K1, K2, cam2_from_cam1, normals1, normals2, tau, eps_deg)
    l1, l2, n_cov, scale, angle = _compute(inp)
    B, H1, W1 = inp.d1.shape
    _, H2, W2 = inp.d2.shape
    overlap = n_cov.double() * (100.0 / (H1 * W1 + H2 * W2))
    if inp.batched:
        conv = (lambda x: x.cpu().numpy()) if inp.numpy else (lambda x: x)
        values = [conv(overlap), conv(scale), conv(angle)]
    else:
        values = [float(overlap[0]), float(scale[0]), float(angle[0])]
    return PairCriteria(*values, _finish_labels(l1, inp, H1, W1), _finish_labels(l2, inp, H2, W2))


# --------------------------------------------------------------------------- reference
def reference_pair_criteria(depth1, depth2, K1, K2, cam2_from_cam1, normals1, normals2,
                            tau: float = 0.05, eps_deg: float = 5.0):
    """One pair, NumPy float64, a literal step-by-step transcription of SPEC §2–3.

    Slow (dozens of full-image passes); it is the oracle of the tests and the
    baseline of benchmarks/bench_covisibility.py. Returns
    (overlap_pct, scale_ratio, viewpoint_deg, labels1, labels2)."""
    D = [np.asarray(depth1, np.float64), np.asarray(depth2, np.float64)]
    Ks = [np.asarray(K1, np.float64), np.asarray(K2, np.float64)]
    Ns = [np.asarray(normals1, np.float64), np.asarray(normals2, np.float64)]
    T = np.asarray(cam2_from_cam1, np.float64)
    R, t = T[:3, :3], T[:3, 3]
    poses = [(R, t), (R.T, -R.T @ t)]
    labels, ratios, angles = [], [], []
    for i in (0, 1):
        j = 1 - i
        Di, Dj, Ki, Kj, (Rij, tij) = D[i], D[j], Ks[i], Ks[j], poses[i]
        H, W = Di.shape
        Hj, Wj = Dj.shape
        valid_i = np.isfinite(Di) & (Di > 0)
        valid_j = np.isfinite(Dj) & (Dj > 0)
        v, u = np.mgrid[0:H, 0:W].astype(np.float64)
        p = np.stack([u, v, np.ones_like(u)], -1)
        Xi = np.where(valid_i, Di, 0)[..., None] * (p @ np.linalg.inv(Ki).T)
        Xj = Xi @ Rij.T + tij
        with np.errstate(divide="ignore", invalid="ignore"):
            pj = Xj @ Kj.T
            uj, vj = pj[..., 0] / pj[..., 2], pj[..., 1] / pj[..., 2]
        e = BORDER_TOL_PX
        inside = valid_i & (Xj[..., 2] > 0) & (uj >= -e) & (uj <= Wj - 1 + e) & (vj >= -e) & (vj <= Hj - 1 + e)
        uc, vc = np.clip(np.where(inside, uj, 0), 0, Wj - 1), np.clip(np.where(inside, vj, 0), 0, Hj - 1)
        u0 = np.minimum(np.floor(uc), Wj - 2).astype(int)
        v0 = np.minimum(np.floor(vc), Hj - 2).astype(int)
        fu, fv = uc - u0, vc - v0
        taps_ok = valid_j[v0, u0] & valid_j[v0, u0 + 1] & valid_j[v0 + 1, u0] & valid_j[v0 + 1, u0 + 1]
        Dz = np.where(valid_j, Dj, 0)
        Ds = ((1 - fv) * ((1 - fu) * Dz[v0, u0] + fu * Dz[v0, u0 + 1])
              + fv * ((1 - fu) * Dz[v0 + 1, u0] + fu * Dz[v0 + 1, u0 + 1]))
        pjh = np.stack([uc, vc, np.ones_like(uc)], -1)
        Xj2 = Ds[..., None] * (pjh @ np.linalg.inv(Kj).T)
        Xi2 = (Xj2 - tij) @ Rij  # Rᵀ (X' − t), row-vector form
        Dhat = Xi2[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            rel = np.abs(Dhat - Di) / Di
        RN = Ns[i] @ Rij.T
        back = RN[..., 2] > math.sin(math.radians(eps_deg))
        occluded = ~taps_ok | (rel > tau) | back
        lab = np.where(~valid_i, INVALID, np.where(~inside, OUTSIDE, np.where(occluded, OCCLUDED, COVISIBLE)))
        labels.append(lab.astype(np.uint8))
        cov = lab == COVISIBLE
        # criteria in camera-1 coordinates (SPEC §3): X1 and c2
        c2 = -R.T @ t
        X1 = Xi[cov] if i == 0 else (Xi[cov] - t) @ R
        d1 = np.linalg.norm(X1, axis=-1)
        d2 = np.linalg.norm(X1 - c2, axis=-1)
        ratios.append(np.maximum(d1 / d2, d2 / d1))
        cos = np.sum(X1 * (X1 - c2), -1) / (d1 * d2)
        angles.append(np.degrees(np.arccos(np.clip(cos, -1, 1))))
    n = sum(int((lab == COVISIBLE).sum()) for lab in labels)
    overlap = 100.0 * n / (labels[0].size + labels[1].size)
    r, a = np.concatenate(ratios), np.concatenate(angles)
    scale = float(np.median(r)) if r.size else float("nan")
    angle = float(np.median(a)) if a.size else float("nan")
    return overlap, scale, angle, labels[0], labels[1]
