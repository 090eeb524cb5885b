"""Camera geometry in the project convention (SPEC §1).

- OpenCV camera frame, metres; pixel (u, v) = (column, row), centre of the
  top-left pixel at (0, 0).
- `cam_from_world` 4×4: x_cam = R x_world + t.  Relative pose of a pair:
  `cam2_from_cam1 = T2 @ inv(T1)`.

Pure functions. Torch in -> torch out (same device/dtype policy as documented);
NumPy in -> NumPy out. Leading batch dimensions are allowed everywhere.
"""
from __future__ import annotations

import numpy as np
import torch

Array = "np.ndarray | torch.Tensor"


# --------------------------------------------------------------------------- conversions
def to_torch(x, dtype=None, device=None) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.to(dtype=dtype or x.dtype, device=device or x.device)
    return torch.as_tensor(np.asarray(x), dtype=dtype, device=device)


def like_input(y: torch.Tensor, was_numpy: bool):
    """Return `y` as NumPy when the caller passed NumPy."""
    return y.detach().cpu().numpy() if was_numpy else y


def is_numpy(x) -> bool:
    return not isinstance(x, torch.Tensor)


# --------------------------------------------------------------------------- validation
# One place for the rules every public API applies to its inputs (co-visibility, pose, scale,
# loaders, importers): K is a pinhole matrix, a rotation is a rotation, a pose is rigid.
def check_intrinsics(K, name: str = "K", atol: float = 1e-9) -> None:
    """Raise ValueError unless K is (…,3,3), finite, [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with
    fx, fy > 0 (upper triangular, bottom row exactly [0, 0, 1] up to `atol`)."""
    shape = tuple(np.shape(K)) if not isinstance(K, torch.Tensor) else tuple(K.shape)
    if len(shape) < 2 or shape[-2:] != (3, 3):
        raise ValueError(f"{name}: expected a 3×3 intrinsics matrix (optionally batched), got shape {shape}")
    # numpy for numpy input: the evaluator checks every pair's K, a tensor round trip costs more
    # than the check (measured 0.25 ms against ~10 µs)
    k = np.asarray(K, dtype=np.float64) if is_numpy(K) else K.detach().double().cpu().numpy()
    if not np.isfinite(k).all():
        raise ValueError(f"{name}: intrinsics contain non-finite values")
    if (k[..., 0, 0] <= 0).any() or (k[..., 1, 1] <= 0).any():
        raise ValueError(f"{name}: focal lengths must be positive")
    if np.abs(k[..., 2, :] - (0.0, 0.0, 1.0)).max() > atol:
        raise ValueError(f"{name}: expected a pinhole matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]]; got bottom row "
                         f"{k.reshape(-1, 3, 3)[0, 2].tolist()} (a scaled K such as 2·K is not a camera)")
    if np.abs(k[..., 1, 0]).max() > atol:
        raise ValueError(f"{name}: expected a pinhole matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]]; K[1, 0] is "
                         f"{float(np.abs(k[..., 1, 0]).max()):.3g}, not 0 (a transposed K?)")


def check_rotation(R, name: str = "R", atol: float = 1e-4) -> None:
    """Raise ValueError unless R is (…,3,3), finite, orthonormal (max |RᵀR − I| <= atol) with det +1."""
    shape = tuple(np.shape(R)) if not isinstance(R, torch.Tensor) else tuple(R.shape)
    if len(shape) < 2 or shape[-2:] != (3, 3):
        raise ValueError(f"{name}: expected a 3×3 rotation matrix (optionally batched), got shape {shape}")
    # numpy for numpy input (the evaluator checks each pair; a tensor round trip costs more than
    # the check). RᵀR and det R written elementwise: a LAPACK/BLAS call would wake a thread pool
    # that then busy-waits beside the native co-visibility kernel (measured ~10 % slower)
    if is_numpy(R):
        r = np.asarray(R, dtype=np.float64)
        if not np.isfinite(r).all():
            raise ValueError(f"{name}: rotation contains non-finite values")
        gram = (r[..., :, :, None] * r[..., :, None, :]).sum(-3)
        det = (r[..., 0, :] * np.cross(r[..., 1, :], r[..., 2, :])).sum(-1)
        err = np.abs(gram - np.eye(3)).max()
    else:
        r = R.to(torch.float64)
        if not torch.isfinite(r).all():
            raise ValueError(f"{name}: rotation contains non-finite values")
        eye = torch.eye(3, dtype=torch.float64, device=r.device)
        gram = (r[..., :, :, None] * r[..., :, None, :]).sum(-3)
        det = (r[..., 0, :] * torch.linalg.cross(r[..., 1, :], r[..., 2, :], dim=-1)).sum(-1)
        err = (gram - eye).abs().amax()
    if err > atol or (det < 0).any():
        raise ValueError(f"{name}: not a rotation: orthonormal with det +1 expected (max |RᵀR−I| = {float(err):.2e}, "
                         f"min det = {float(det.min()):.3g})")


def check_rigid(T, name: str = "pose", atol: float = 1e-4) -> None:
    """Raise ValueError unless T is (…,4,4) with an orthonormal, det=+1 rotation and a last row
    [0, 0, 0, 1]."""
    shape = tuple(np.shape(T)) if not isinstance(T, torch.Tensor) else tuple(T.shape)
    if len(shape) < 2 or shape[-2:] != (4, 4):
        raise ValueError(f"{name}: expected a 4×4 rigid transform (optionally batched), got shape {shape}")
    t = to_torch(T, dtype=torch.float64)
    if not torch.isfinite(t).all():
        raise ValueError(f"{name}: pose contains non-finite values")
    try:
        check_rotation(t[..., :3, :3], name, atol)
    except ValueError as e:
        detail = str(e).split("(", 1)[-1].rstrip(")")
        raise ValueError(f"{name}: rotation part is not orthonormal with det +1 ({detail}); "
                         "expected a rigid cam_from_world / cam2_from_cam1 transform") from None
    bottom = torch.tensor([0, 0, 0, 1], dtype=torch.float64, device=t.device)
    if (t[..., 3, :] - bottom).abs().amax() > atol:
        raise ValueError(f"{name}: last row must be [0, 0, 0, 1]")


# --------------------------------------------------------------------------- poses
def make_pose(R, t):
    """(…,3,3), (…,3) -> (…,4,4)."""
    np_in = is_numpy(R)
    R = to_torch(R, dtype=torch.float64)
    t = to_torch(t, dtype=torch.float64, device=R.device)
    T = torch.zeros(R.shape[:-2] + (4, 4), dtype=R.dtype, device=R.device)
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1
    return like_input(T, np_in)


def invert_pose(T):
    """Inverse of a rigid (…,4,4) transform (exact, no general matrix inverse)."""
    np_in = is_numpy(T)
    T = to_torch(T)
    R = T[..., :3, :3]
    t = T[..., :3, 3:]
    Rt = R.transpose(-1, -2)
    out = torch.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3:] = -Rt @ t
    out[..., 3, 3] = 1
    return like_input(out, np_in)


def relative_pose(cam1_from_world, cam2_from_world):
    """cam2_from_cam1 = T2 @ inv(T1)."""
    np_in = is_numpy(cam1_from_world)
    T1 = to_torch(cam1_from_world, dtype=torch.float64)
    T2 = to_torch(cam2_from_world, dtype=torch.float64, device=T1.device)
    return like_input(T2 @ invert_pose(T1), np_in)


def camera_center(cam_from_world):
    """World position of the camera centre: -Rᵀ t."""
    np_in = is_numpy(cam_from_world)
    T = to_torch(cam_from_world)
    R, t = T[..., :3, :3], T[..., :3, 3:]
    return like_input((-R.transpose(-1, -2) @ t)[..., 0], np_in)


def quaternion_to_matrix(q):
    """Unit quaternion(s) in w-x-y-z order (nuScenes / pyquaternion) -> rotation matrices."""
    np_in = is_numpy(q)
    q = to_torch(q, dtype=torch.float64)
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    R = torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], dim=-1).reshape(q.shape[:-1] + (3, 3))
    return like_input(R, np_in)


def matrix_to_quaternion(R):
    """Rotation matrices -> unit quaternions w-x-y-z with w >= 0 (Shepperd's method)."""
    np_in = is_numpy(R)
    R = to_torch(R, dtype=torch.float64)
    m = R.reshape(-1, 3, 3)
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    cands = torch.stack(
        [
            torch.stack([1 + tr, m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]], -1),
            torch.stack(
                [
                    m[:, 2, 1] - m[:, 1, 2],
                    1 + m[:, 0, 0] - m[:, 1, 1] - m[:, 2, 2],
                    m[:, 0, 1] + m[:, 1, 0],
                    m[:, 0, 2] + m[:, 2, 0],
                ],
                -1,
            ),
            torch.stack(
                [
                    m[:, 0, 2] - m[:, 2, 0],
                    m[:, 0, 1] + m[:, 1, 0],
                    1 - m[:, 0, 0] + m[:, 1, 1] - m[:, 2, 2],
                    m[:, 1, 2] + m[:, 2, 1],
                ],
                -1,
            ),
            torch.stack(
                [
                    m[:, 1, 0] - m[:, 0, 1],
                    m[:, 0, 2] + m[:, 2, 0],
                    m[:, 1, 2] + m[:, 2, 1],
                    1 - m[:, 0, 0] - m[:, 1, 1] + m[:, 2, 2],
                ],
                -1,
            ),
        ],
        1,
    )  # (N, 4 candidates, 4)
    diag = torch.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], -1)
    best = diag.argmax(-1)
    q = cands[torch.arange(m.shape[0]), best]
    q = q / q.norm(dim=-1, keepdim=True)
    q = torch.where(q[:, :1] < 0, -q, q)
    return like_input(q.reshape(R.shape[:-2] + (4,)), np_in)


def yaw_rotation(yaw_rad):
    """Rotation about +z (nuScenes ego/world frames are z-up)."""
    np_in = is_numpy(yaw_rad)
    a = to_torch(yaw_rad, dtype=torch.float64)
    c, s = torch.cos(a), torch.sin(a)
    o, z = torch.ones_like(a), torch.zeros_like(a)
    R = torch.stack([c, -s, z, s, c, z, z, z, o], -1).reshape(a.shape + (3, 3))
    return like_input(R, np_in)


# --------------------------------------------------------------------------- errors between poses
def rotation_error_deg(R_est, R_gt):
    """Geodesic angle arccos((tr(Rᵀ R_gt) - 1)/2) in degrees (SPEC §5)."""
    np_in = is_numpy(R_est)
    Ra = to_torch(R_est, dtype=torch.float64)
    Rb = to_torch(R_gt, dtype=torch.float64, device=Ra.device)
    tr = (Ra.transpose(-1, -2) @ Rb).diagonal(dim1=-2, dim2=-1).sum(-1)
    c = ((tr - 1) / 2).clamp(-1.0, 1.0)
    return like_input(torch.rad2deg(torch.arccos(c)), np_in)


def angle_between_deg(a, b):
    """Angle between vectors (last dim), degrees; robust atan2 form."""
    np_in = is_numpy(a)
    a = to_torch(a, dtype=torch.float64)
    b = to_torch(b, dtype=torch.float64, device=a.device)
    cross = torch.linalg.cross(a, b, dim=-1).norm(dim=-1)
    dot = (a * b).sum(-1)
    return like_input(torch.rad2deg(torch.atan2(cross, dot)), np_in)


# --------------------------------------------------------------------------- intrinsics
def rescale_intrinsics(K, sx: float, sy: float | None = None):
    """Intrinsics after resizing an image by (sx, sy) (SPEC §1):
    fx -> sx fx, cx -> sx (cx + 0.5) - 0.5 (same for y)."""
    sy = sx if sy is None else sy
    np_in = is_numpy(K)
    K = to_torch(K, dtype=torch.float64).clone()
    K[..., 0, 0] *= sx
    K[..., 0, 1] *= sx
    K[..., 0, 2] = sx * (K[..., 0, 2] + 0.5) - 0.5
    K[..., 1, 1] *= sy
    K[..., 1, 2] = sy * (K[..., 1, 2] + 0.5) - 0.5
    return like_input(K, np_in)


def resize_intrinsics(K, from_size: tuple[int, int], to_size: tuple[int, int]):
    """Intrinsics for an image resized from (W, H) to (W', H')."""
    (w0, h0), (w1, h1) = from_size, to_size
    return rescale_intrinsics(K, w1 / w0, h1 / h0)


def scale_pixels(uv, sx: float, sy: float | None = None):
    """Pixel coordinates after resizing by (sx, sy): u -> sx (u + 0.5) - 0.5."""
    sy = sx if sy is None else sy
    np_in = is_numpy(uv)
    uv = to_torch(uv, dtype=torch.float64)
    s = torch.tensor([sx, sy], dtype=uv.dtype, device=uv.device)
    return like_input(s * (uv + 0.5) - 0.5, np_in)


# --------------------------------------------------------------------------- projection
def pixel_grid(height: int, width: int, dtype=torch.float32, device=None) -> torch.Tensor:
    """(H, W, 2) pixel coordinates (u, v); the top-left pixel centre is (0, 0)."""
    v, u = torch.meshgrid(
        torch.arange(height, dtype=dtype, device=device), torch.arange(width, dtype=dtype, device=device), indexing="ij"
    )
    return torch.stack([u, v], -1)


def backproject(depth, K, uv=None):
    """Depth (…,H,W) z-metres and K (…,3,3) -> points (…,H,W,3) in the camera frame.

    With `uv` (…,N,2) and `depth` (…,N), back-projects those pixels instead."""
    np_in = is_numpy(depth)
    d = to_torch(depth)
    if not d.is_floating_point():
        d = d.float()
    K = to_torch(K, dtype=d.dtype, device=d.device)
    if uv is None:
        H, W = d.shape[-2:]
        uv = pixel_grid(H, W, dtype=d.dtype, device=d.device)
        Kx = K[..., None, None, :, :]
    else:
        uv = to_torch(uv, dtype=d.dtype, device=d.device)
        Kx = K[..., None, :, :]
    fx, fy = Kx[..., 0, 0], Kx[..., 1, 1]
    cx, cy, s = Kx[..., 0, 2], Kx[..., 1, 2], Kx[..., 0, 1]
    y = (uv[..., 1] - cy) / fy
    x = (uv[..., 0] - cx - s * y) / fx
    X = torch.stack([x * d, y * d, d], -1)
    return like_input(X, np_in)


def project(X, K, eps: float = 1e-9):
    """Points (…,3) in the camera frame and K (…,3,3) -> (uv (…,2), z (…)).

    K broadcasts over the point dimensions: pass K[..., None, None, :, :] for maps."""
    np_in = is_numpy(X)
    X = to_torch(X)
    K = to_torch(K, dtype=X.dtype, device=X.device)
    z = X[..., 2]
    zs = torch.where(z.abs() < eps, torch.full_like(z, eps), z)
    x, y = X[..., 0] / zs, X[..., 1] / zs
    u = K[..., 0, 0] * x + K[..., 0, 1] * y + K[..., 0, 2]
    v = K[..., 1, 1] * y + K[..., 1, 2]
    uv = torch.stack([u, v], -1)
    return like_input(uv, np_in), like_input(z, np_in)


def transform_points(T, X):
    """Apply (…,4,4) to points (…,N,3) or maps (…,H,W,3); T broadcasts from the left."""
    np_in = is_numpy(X)
    X = to_torch(X)
    T = to_torch(T, dtype=X.dtype, device=X.device)
    # X = (T's batch dims) + (point dims) + (3,): insert one axis per point dim into R and t
    extra = X.dim() - T.dim() + 1
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    for _ in range(extra):
        R = R.unsqueeze(-3)
        t = t.unsqueeze(-2)
    Y = (R @ X.unsqueeze(-1)).squeeze(-1) + t
    return like_input(Y, np_in)


# --------------------------------------------------------------------------- normals
def normals_from_depth(depth, K, max_rel_jump: float = 0.05):
    """Unit surface normals (…,H,W,3) in the camera frame, oriented towards the camera.

    Central differences smear normals across depth edges; instead, for each axis
    we take the one-sided difference (left or right, up or down) whose neighbour
    is closer in depth, which keeps each pixel on its own surface. A neighbour
    whose relative depth jump exceeds `max_rel_jump` on both sides, or that is
    invalid, gives no tangent along that axis; such pixels (and invalid ones) get
    the normal facing the camera (−X/‖X‖), which never fails the normal test.
    """
    np_in = is_numpy(depth)
    d = to_torch(depth)
    if not d.is_floating_point():
        d = d.float()
    valid = torch.isfinite(d) & (d > 0)
    dz = torch.where(valid, d, torch.zeros_like(d))
    X = backproject(dz, K)  # (…,H,W,3)

    def tangent(dim: int):
        # dim = -2 (along v, rows) or -1 (along u, cols) of the depth map
        n = d.shape[dim]
        idx = torch.arange(n, device=d.device)
        fwd = torch.clamp(idx + 1, max=n - 1)
        bwd = torch.clamp(idx - 1, min=0)

        def take(t, index, tdim):
            return t.index_select(tdim, index)

        xdim = dim - 1  # in X, the map dims are shifted by the trailing 3
        Xf, Xb = take(X, fwd, xdim) - X, X - take(X, bwd, xdim)
        df = (take(dz, fwd, dim) - dz).abs() / dz.clamp_min(1e-6)
        db = (dz - take(dz, bwd, dim)).abs() / dz.clamp_min(1e-6)
        vf = take(valid, fwd, dim) & valid & (df <= max_rel_jump)
        vb = take(valid, bwd, dim) & valid & (db <= max_rel_jump)
        # at the border the clamped index equals itself: a zero vector, treat as missing
        shape = [1] * d.dim()
        shape[dim] = n
        vf = vf & (fwd != idx).reshape(shape)
        vb = vb & (bwd != idx).reshape(shape)
        use_f = vf & (~vb | (df <= db))
        T = torch.where(use_f[..., None], Xf, Xb)
        ok = vf | vb
        return T, ok

    Tv, okv = tangent(-2)
    Tu, oku = tangent(-1)
    N = torch.linalg.cross(Tu, Tv, dim=-1)
    norm = N.norm(dim=-1, keepdim=True)
    ok = okv & oku & (norm[..., 0] > 0)
    N = N / norm.clamp_min(1e-12)
    # orient towards the camera: N · X < 0
    flip = (N * X).sum(-1, keepdim=True) > 0
    N = torch.where(flip, -N, N)
    ray = X / X.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    fallback = torch.where(valid[..., None], -ray, torch.zeros_like(ray))
    N = torch.where(ok[..., None], N, fallback)
    return like_input(N, np_in)
