"""Co-visibility maps and criteria (SPEC §2–3) on analytic scenes with closed-form answers."""
from __future__ import annotations

import contextlib
import math

import numpy as np
import pytest
import torch

from rubik_dataset import covisibility as cv
from rubik_dataset import native
from rubik_dataset.boxes import paper_boxes
from rubik_dataset.covisibility import (
    COVISIBLE,
    INVALID,
    OCCLUDED,
    OUTSIDE,
    api,
    backends,
    covisibility_maps,
    inputs,
    pair_criteria,
    torch_kernel,
)
from rubik_dataset.covisibility import native_kernel as native_mod
from rubik_dataset.geometry import invert_pose, make_pose

W, H, F = 64, 48, 50.0
K = np.array([[F, 0, (W - 1) / 2], [0, F, (H - 1) / 2], [0, 0, 1.0]])


def rays(K=K, h=H, w=W):
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    return np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T  # z = 1


def plane_depth(n, d, K=K, h=H, w=W):
    """z-depth of the plane n·X = d (camera frame), inf where the ray misses it."""
    with np.errstate(divide="ignore"):
        s = d / (rays(K, h, w) @ np.asarray(n, np.float64))
    return np.where(s > 0, s, np.inf)


def plane_normals(n, d, h=H, w=W):
    n = np.asarray(n, np.float64) / np.linalg.norm(n)
    n = -n if d > 0 else n  # facing the camera: n·X = d < 0
    return np.broadcast_to(n, (h, w, 3)).copy()


def plane_in_cam2(n, d, T):
    """Plane n·X1 = d in camera 1 -> (n2, d2) in camera 2 (x2 = R x1 + t)."""
    R, t = T[:3, :3], T[:3, 3]
    n2 = R @ np.asarray(n, np.float64)
    return n2, d + n2 @ t


def pose_from_centre(R, c):
    R = np.asarray(R, np.float64)
    return np.asarray(make_pose(R, -R @ np.asarray(c, np.float64)))


def rot_y(deg):
    a = math.radians(deg)
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def plane_pair(n, d, T):
    n2, d2 = plane_in_cam2(n, d, T)
    return (plane_depth(n, d), plane_depth(n2, d2), plane_normals(n, d), plane_normals(n2, d2))


def closed_form_criteria(X1_sets, c2):
    """Median scale ratio and angle over the given camera-1 points (SPEC §3)."""
    X1 = np.concatenate(X1_sets)
    d1 = np.linalg.norm(X1, axis=-1)
    d2 = np.linalg.norm(X1 - c2, axis=-1)
    ang = np.degrees(np.arccos(np.clip((X1 * (X1 - c2)).sum(-1) / (d1 * d2), -1, 1)))
    return np.median(np.maximum(d1 / d2, d2 / d1)), np.median(ang)


# --------------------------------------------------------------------------- analytic scenes
def test_fronto_parallel_plane_sideways_motion():
    b, Z = 2.1, 10.0  # image shift f b / Z = 10.5 px: no pixel lands on a border
    T = pose_from_centre(np.eye(3), [b, 0, 0])
    D1, D2, N1, N2 = plane_pair([0, 0, 1], Z, T)
    crit = pair_criteria(D1, D2, K, K, T, N1, N2)
    u = np.arange(W)
    cols1 = u - F * b / Z >= 0  # image-1 columns seen by camera 2
    cols2 = u + F * b / Z <= W - 1
    assert (crit.labels1 == np.where(cols1, COVISIBLE, OUTSIDE)[None, :]).all()
    assert (crit.labels2 == np.where(cols2, COVISIBLE, OUTSIDE)[None, :]).all()
    assert crit.overlap_pct == pytest.approx(100 * (53 + 53) / (2 * 64))
    X1a = (Z * rays())[:, cols1].reshape(-1, 3)
    X1b = (Z * rays())[:, cols2].reshape(-1, 3) + [b, 0, 0]  # image-2 points in camera-1 coordinates
    scale, angle = closed_form_criteria([X1a, X1b], np.array([b, 0, 0]))
    assert crit.scale_ratio == pytest.approx(scale, rel=1e-9)
    assert crit.viewpoint_deg == pytest.approx(angle, rel=1e-9)
    # the largest angle is seen at the point midway between the cameras: 2 atan(b / 2Z)
    assert 0.8 * math.degrees(2 * math.atan(b / 2 / Z)) < crit.viewpoint_deg < math.degrees(2 * math.atan(b / 2 / Z))


def test_pure_rotation_scale_one_angle_zero():
    T = np.asarray(make_pose(rot_y(12.0), np.zeros(3)))
    D1, D2, N1, N2 = plane_pair([0.1, 0, 1], 10.0, T)
    crit = pair_criteria(D1, D2, K, K, T, N1, N2)
    assert crit.scale_ratio == pytest.approx(1.0, abs=1e-12)
    assert crit.viewpoint_deg == pytest.approx(0.0, abs=1e-5)
    assert crit.overlap_pct > 40
    # under a pure rotation pixels move by the homography K R K⁻¹, whatever the depth
    p2 = rays() @ (K @ T[:3, :3]).T
    u2, v2 = p2[..., 0] / p2[..., 2], p2[..., 1] / p2[..., 2]
    seen = (u2 >= 0) & (u2 <= W - 1) & (v2 >= 0) & (v2 <= H - 1)
    assert (crit.labels1 == np.where(seen, COVISIBLE, OUTSIDE)).all()


def test_forward_motion_towards_wall():
    Z, fwd = 20.0, 5.0
    T = pose_from_centre(np.eye(3), [0, 0, fwd])
    D1, D2, N1, N2 = plane_pair([0, 0, 1], Z, T)
    crit = pair_criteria(D1, D2, K, K, T, N1, N2)
    # image 2 sees only the centre of image 1, magnified by Z / (Z - fwd)
    mag = Z / (Z - fwd)
    v, u = np.mgrid[0:H, 0:W]
    seen1 = (np.abs(u - K[0, 2]) * mag <= (W - 1) / 2) & (np.abs(v - K[1, 2]) * mag <= (H - 1) / 2)
    assert (crit.labels1 == np.where(seen1, COVISIBLE, OUTSIDE)).all()
    assert (crit.labels2 == COVISIBLE).all()
    assert crit.overlap_pct == pytest.approx(100 * (seen1.sum() + H * W) / (2 * H * W))
    X1a = (Z * rays())[seen1]
    X1b = ((Z - fwd) * rays()).reshape(-1, 3) + [0, 0, fwd]
    scale, angle = closed_form_criteria([X1a, X1b], np.array([0, 0, fwd]))
    assert crit.scale_ratio == pytest.approx(scale, rel=1e-9)
    assert crit.viewpoint_deg == pytest.approx(angle, rel=1e-9)
    # the ratio of the distances to the wall, Z / (Z - fwd), on the optical axis; less off-axis
    assert 0.95 * mag < crit.scale_ratio < mag


def _box_scene(c2x):
    """Background plane Z=10 and a square patch Z=5, |x|,|y| <= 0.5 (camera-1 frame); camera 2 at (c2x, 0, 0)."""
    def render(cx):
        r = rays()
        on_patch = (np.abs(cx + 5 * r[..., 0]) <= 0.5) & (np.abs(5 * r[..., 1]) <= 0.5)
        return np.where(on_patch, 5.0, 10.0), on_patch

    D1, patch1 = render(0.0)
    D2, patch2 = render(c2x)
    N = plane_normals([0, 0, 1], 10.0)
    return D1, D2, N, patch1, patch2


def _step_taps(c2x):
    """The depth step of _box_scene seen from camera 2 at (c2x, 0, 0): per image-1 pixel, whether
    it projects inside image 2, its bilinear weights and, for each of its four taps, whether
    the tap is on the patch."""
    D1, D2, N, patch1, patch2 = _box_scene(c2x)
    X2 = D1[..., None] * rays() - [c2x, 0, 0]
    u2 = F * X2[..., 0] / X2[..., 2] + K[0, 2]
    v2 = F * X2[..., 1] / X2[..., 2] + K[1, 2]
    inside = (u2 >= 0) & (u2 <= W - 1)
    u0 = np.clip(np.floor(np.where(inside, u2, 0)), 0, W - 2).astype(int)
    v0 = np.clip(np.floor(v2), 0, H - 2).astype(int)
    fu, fv = np.where(inside, u2, 0) - u0, v2 - v0
    taps = np.stack([patch2[v0, u0], patch2[v0, u0 + 1], patch2[v0 + 1, u0], patch2[v0 + 1, u0 + 1]])
    weights = np.stack([(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv])
    return D1, D2, N, patch1, inside, taps, weights, X2


def test_occluding_box_labels():
    c2x = 1.05  # shifts of 5.25 px (background) and 10.5 px (patch): no pixel lands on a border
    T = pose_from_centre(np.eye(3), [c2x, 0, 0])
    D1, D2, N, patch1, inside, taps, _, _ = _step_taps(c2x)  # where each pixel lands, what its 4 taps see
    lab1, lab2 = covisibility_maps(D1, D2, K, K, T, N, N)
    all_patch, no_patch = taps.all(0), ~taps.any(0)
    bg = ~patch1
    expect_occluded = inside & bg & all_patch  # background hidden behind the patch from camera 2
    expect_covisible = inside & ((bg & no_patch) | (patch1 & all_patch))
    assert expect_occluded.sum() > 20
    assert (lab1[expect_occluded] == OCCLUDED).all()
    assert (lab1[expect_covisible] == COVISIBLE).all()
    assert (lab1[~inside] == OUTSIDE).all()
    # only patch rows are occluded: the background left of the patch (camera 2 is to the right),
    # and the patch's right edge column, whose bilinear sample in image 2 straddles the silhouette
    occ_v, occ_u = np.nonzero(lab1 == OCCLUDED)
    pv, pu = np.nonzero(patch1)
    assert pv.min() <= occ_v.min() and occ_v.max() <= pv.max()
    assert set(occ_u[occ_u >= pu.min()]) <= {pu.max()}
    assert OCCLUDED in lab2  # and symmetrically behind the patch seen from camera 1


def test_back_facing_plane_fails_the_normal_test():
    # camera 2 looks back at the plane Z = 10 from behind it (Z = 20): depths agree, normals do not
    T = pose_from_centre(np.diag([-1.0, 1.0, -1.0]), [0, 0, 20])
    D1, D2, N1, N2 = plane_pair([0, 0, 1], 10.0, T)  # each normal faces its own camera, so away from the other
    crit = pair_criteria(D1, D2, K, K, T, N1, N2)
    assert (crit.labels1 == OCCLUDED).all() and (crit.labels2 == OCCLUDED).all()
    assert crit.overlap_pct == 0.0 and math.isnan(crit.scale_ratio) and math.isnan(crit.viewpoint_deg)
    # with normals seen edge-on by both cameras the same depths are co-visible
    sideways = np.broadcast_to([1.0, 0.0, 0.0], N1.shape).copy()
    lab1, _ = covisibility_maps(D1, D2, K, K, T, sideways, sideways)
    assert (lab1 == COVISIBLE).all()
    # normals computed from depth (not given) face their own camera and fail the same way
    lab1, lab2 = covisibility_maps(D1, D2, K, K, T)
    assert (lab1 == OCCLUDED).all() and (lab2 == OCCLUDED).all()


def test_grazing_normal_threshold():
    # (R N1).z = sin(angle); occluded iff > sin(eps)
    T = pose_from_centre(np.eye(3), [0.5, 0, 0])
    D1, D2, N1, N2 = plane_pair([0, 0, 1], 10.0, T)
    for deg, expected in ((4.0, COVISIBLE), (6.0, OCCLUDED)):
        a = math.radians(deg)
        n = np.broadcast_to([math.cos(a), 0.0, math.sin(a)], N1.shape).copy()
        lab1, _ = covisibility_maps(D1, D2, K, K, T, n, N2)
        assert (lab1[:, 20:] == expected).all(), deg


def test_sky_and_invalid_depth_are_label_3_and_count_in_the_overlap():
    T = np.eye(4)
    D1, D2, N1, N2 = plane_pair([0, 0, 1], 10.0, T)
    D1 = D1.copy()
    D1[:12] = np.inf  # sky: a quarter of the rows
    D1[12, :4] = [0.0, -1.0, np.nan, -np.inf]
    crit = pair_criteria(D1, D2, K, K, T, N1, N2)
    assert (crit.labels1[:12] == INVALID).all() and (crit.labels1[12, :4] == INVALID).all()
    assert (crit.labels1[13:] == COVISIBLE).all()
    # image-2 pixels over the sky find an invalid sample: occluded
    assert (crit.labels2[:11] == OCCLUDED).all() and (crit.labels2[14:] == COVISIBLE).all()
    n1 = (crit.labels1 == COVISIBLE).sum()
    n2 = (crit.labels2 == COVISIBLE).sum()
    assert crit.overlap_pct == pytest.approx(100 * (n1 + n2) / (2 * H * W))
    assert crit.scale_ratio == pytest.approx(1.0) and crit.viewpoint_deg == pytest.approx(0.0, abs=1e-6)
    assert not math.isnan(crit.scale_ratio)


def test_camera_looking_away_sees_nothing():
    T = np.asarray(make_pose(rot_y(180.0), np.zeros(3)))
    D1, _, N1, _ = plane_pair([0, 0, 1], 10.0, np.eye(4))
    crit = pair_criteria(D1, D1, K, K, T, N1, N1)
    assert (crit.labels1 == OUTSIDE).all() and (crit.labels2 == OUTSIDE).all()
    assert crit.overlap_pct == 0.0
    assert math.isnan(crit.scale_ratio) and math.isnan(crit.viewpoint_deg)


# --------------------------------------------------------------------------- against the literal SPEC transcription
def _random_scene(seed, K2=K, h2=H, w2=W):
    rng = np.random.default_rng(seed)
    T = pose_from_centre(rot_y(rng.uniform(-15, 15)), [rng.uniform(-1, 1), rng.uniform(-0.2, 0.2), rng.uniform(-1, 3)])
    n, d = np.array([rng.uniform(-0.3, 0.3), -0.2, 1.0]), 8.0
    D1 = plane_depth(n, d) * (1 + 0.03 * np.sin(np.arange(W) / 3.0))[None]  # bumps: some depth tests fail
    D1[:5] = np.inf
    n2, d2 = plane_in_cam2(n, d, T)
    D2 = plane_depth(n2, d2, K2, h2, w2)
    D2[h2 // 2: h2 // 2 + 4, w2 // 3: w2 // 2] = 3.0  # an occluder only image 2 sees
    return D1, D2, T, plane_normals(n, d), plane_normals(n2, d2, h2, w2)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_reference_transcription(seed):
    D1, D2, T, N1, N2 = _random_scene(seed)
    ref = cv.reference_pair_criteria(D1, D2, K, K, T, N1, N2)
    crit = pair_criteria(D1, D2, K, K, T, N1, N2)
    assert (crit.labels1 == ref[3]).all() and (crit.labels2 == ref[4]).all()
    assert len(np.unique(ref[3])) >= 3
    assert crit.overlap_pct == pytest.approx(ref[0], abs=1e-12)
    assert crit.scale_ratio == pytest.approx(ref[1], rel=1e-12)
    assert crit.viewpoint_deg == pytest.approx(ref[2], rel=1e-10)


def test_different_sizes_and_intrinsics():
    w2, h2 = 90, 40
    K2 = np.array([[70.0, 0, 44.0], [0, 65.0, 20.5], [0, 0, 1]])
    D1, D2, T, N1, N2 = _random_scene(3, K2, h2, w2)
    ref = cv.reference_pair_criteria(D1, D2, K, K2, T, N1, N2)
    crit = pair_criteria(D1, D2, K, K2, T, N1, N2)
    assert crit.labels1.shape == (H, W) and crit.labels2.shape == (h2, w2)
    assert (crit.labels1 == ref[3]).all() and (crit.labels2 == ref[4]).all()
    assert crit.overlap_pct == pytest.approx(ref[0]) and crit.scale_ratio == pytest.approx(ref[1], rel=1e-12)


def test_float32_labels_agree_with_float64():
    D1, D2, T, N1, N2 = _random_scene(4)
    c64 = pair_criteria(D1, D2, K, K, T, N1, N2)
    f = np.float32
    c32 = pair_criteria(D1.astype(f), D2.astype(f), K, K, T, N1.astype(f), N2.astype(f))
    assert (c64.labels1 == c32.labels1).all() and (c64.labels2 == c32.labels2).all()
    assert c32.scale_ratio == pytest.approx(c64.scale_ratio, rel=1e-6)
    assert c32.viewpoint_deg == pytest.approx(c64.viewpoint_deg, rel=1e-5)


# --------------------------------------------------------------------------- properties
def test_swapping_images_swaps_maps_and_keeps_criteria():
    D1, D2, T, N1, N2 = _random_scene(5)
    a = pair_criteria(D1, D2, K, K, T, N1, N2)
    b = pair_criteria(D2, D1, K, K, np.asarray(invert_pose(T)), N2, N1)
    assert (a.labels1 == b.labels2).all() and (a.labels2 == b.labels1).all()
    assert a.overlap_pct == pytest.approx(b.overlap_pct, abs=1e-12)
    assert a.scale_ratio == pytest.approx(b.scale_ratio, rel=1e-9)
    assert a.viewpoint_deg == pytest.approx(b.viewpoint_deg, rel=1e-9)


def test_batching_invariance_and_torch_io():
    scenes = [_random_scene(s) for s in (6, 7, 8)]
    D1, D2, T, N1, N2 = (torch.from_numpy(np.stack(x)) for x in zip(*scenes))
    batch = pair_criteria(D1, D2, torch.from_numpy(K), torch.from_numpy(K), T, N1, N2)
    assert isinstance(batch.overlap_pct, torch.Tensor) and batch.overlap_pct.shape == (3,)
    assert batch.labels1.dtype == torch.uint8 and batch.labels1.shape == (3, H, W)
    for i, s in enumerate(scenes):
        one = pair_criteria(*s[:2], K, K, *s[2:])
        assert isinstance(one.overlap_pct, float) and isinstance(one.labels1, np.ndarray)
        assert (batch.labels1[i].numpy() == one.labels1).all() and (batch.labels2[i].numpy() == one.labels2).all()
        assert float(batch.overlap_pct[i]) == one.overlap_pct
        assert float(batch.scale_ratio[i]) == one.scale_ratio
        assert float(batch.viewpoint_deg[i]) == one.viewpoint_deg
    # per-pair K and a NumPy batch give NumPy arrays
    Kb = np.stack([K] * 3)
    nb = pair_criteria(D1.numpy(), D2.numpy(), Kb, Kb, T.numpy(), N1.numpy(), N2.numpy())
    assert isinstance(nb.scale_ratio, np.ndarray) and nb.scale_ratio.dtype == np.float64
    np.testing.assert_array_equal(nb.scale_ratio, batch.scale_ratio.numpy())


def test_exact_median():
    rng = np.random.default_rng(0)
    rows = [rng.uniform(1, 1.001, 501),            # concentrated: many values per bin
            np.full(64, 1.25),                     # ties only
            rng.lognormal(0.5, 1.0, 1000) + 1,     # wide, with values beyond the last bin (> 64)
            np.array([2.0, 3.0]),                  # even count: mean of the middle two
            np.array([], dtype=np.float64)]        # empty: NaN
    M = 1200
    x = np.full((len(rows), M), np.nan)
    for i, r in enumerate(rows):
        x[i, rng.permutation(M)[: r.size]] = r
    xt = torch.from_numpy(x)
    left, right = xt[:, :700], xt[:, 700:]  # the union of two parts, as for C12 ∪ C21
    parts = [(p, torch_kernel.hist_keys(p.float(), torch_kernel.NB_RATIO)) for p in (left, right)]
    med, n = torch_kernel.nanmedian_rows(parts, torch_kernel.NB_RATIO)
    assert n.tolist() == [r.size for r in rows]
    med = med.numpy()
    for i, r in enumerate(rows):
        if r.size:
            assert med[i] == np.median(r), i
        else:
            assert math.isnan(med[i])


# --------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("kwargs, match", [
    ({"depth1": np.ones((H, W), np.int32)}, "depth1: expected floating-point"),
    ({"depth2": np.ones((2, H, W))}, "depth1 .* and depth2"),
    ({"depth1": np.ones(W)}, "depth1: expected a depth map"),
    ({"K1": np.eye(2)}, "K1: expected a 3×3"),
    ({"K2": np.array([[50.0, 0, 30], [0, 50, 20], [0.1, 0, 1]])}, "K2: expected a pinhole"),
    ({"cam2_from_cam1": np.diag([2.0, 1, 1, 1])}, "cam2_from_cam1: rotation part is not orthonormal"),
    ({"cam2_from_cam1": np.eye(3)}, "cam2_from_cam1: expected a 4×4"),
    ({"normals1": np.zeros((H, W))}, "normals1: expected shape"),
    ({"tau": -0.1}, "tau"),
    ({"eps_deg": 95}, "eps_deg"),
])
def test_bad_input_names_the_argument(kwargs, match):
    D = plane_depth([0, 0, 1], 10.0)
    args = dict(depth1=D, depth2=D, K1=K, K2=K, cam2_from_cam1=np.eye(4), normals1=None, normals2=None)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        pair_criteria(**args)


@pytest.fixture
def native_kernel():
    """The C++ kernel; skipped only where no compiler exists (a failing build fails)."""
    try:
        return native.load("covisibility")
    except native.NativeUnavailable as err:
        if "no C++ compiler" in str(err):
            pytest.skip(str(err))
        raise


@contextlib.contextmanager
def torch_threads(n: int):
    """torch.set_num_threads(n) for the duration of the block."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _backend_run(monkeypatch, backend, *args, **kwargs):
    monkeypatch.setenv("RUBIK_COVIS_BACKEND", backend)
    return pair_criteria(*args, **kwargs)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("with_normals", [True, False])
def test_native_backend_matches_eager(native_kernel, monkeypatch, dtype, with_normals):
    """The C++ kernel (CPU default) gives the torch path's labels and criteria, for
    pairs of different sizes, intrinsics, NaN / negative depth and normals from depth."""
    w2, h2 = 90, 40
    K2 = np.array([[70.0, 0, 44.0], [0, 65.0, 20.5], [0, 0, 1]])
    scenes = [_random_scene(s, K2, h2, w2) for s in (13, 14, 15)]
    D1, D2, T, N1, N2 = (torch.from_numpy(np.stack(x)) for x in zip(*scenes))
    D1[0, 10, 3:9] = float("nan")
    D2[1, 20, :7] = -1.0
    D1, D2, N1, N2 = D1.to(dtype), D2.to(dtype), N1.to(dtype), N2.to(dtype)
    if not with_normals:
        N1 = N2 = None
    args = (D1, D2, torch.from_numpy(K), torch.from_numpy(K2), T, N1, N2)
    eager = _backend_run(monkeypatch, "eager", *args)
    nat = _backend_run(monkeypatch, "native", *args)
    assert cv.backend_for(torch.device("cpu"), 1) == "native"
    assert torch.equal(eager.labels1, nat.labels1) and torch.equal(eager.labels2, nat.labels2)
    assert len(torch.unique(nat.labels1)) == 4
    torch.testing.assert_close(eager.overlap_pct, nat.overlap_pct, rtol=0, atol=0)
    rtol = 1e-6 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(eager.scale_ratio, nat.scale_ratio, rtol=rtol, atol=0)
    torch.testing.assert_close(eager.viewpoint_deg, nat.viewpoint_deg, rtol=10 * rtol, atol=1e-9)


def test_native_medians_are_exact_on_ties_and_wide_spreads(native_kernel, monkeypatch):
    """Pure rotation (every ratio exactly 1, every angle 0: one histogram bin holds all
    values) and a wide-baseline pair, against the float64 SPEC transcription."""
    T = pose_from_centre(rot_y(10.0), [0, 0, 0])
    D1, D2, N1, N2 = plane_pair([0.1, 0, 1], 10.0, T)
    monkeypatch.setenv("RUBIK_COVIS_BACKEND", "native")
    crit = pair_criteria(D1, D2, K, K, T, N1, N2)
    assert crit.scale_ratio == pytest.approx(1.0, abs=1e-12) and crit.viewpoint_deg == pytest.approx(0.0, abs=1e-5)
    T = pose_from_centre(rot_y(-40.0), [3.0, 0.5, 4.0])
    D1, D2, N1, N2 = plane_pair([0.3, 0.1, 1], 12.0, T)
    ref = cv.reference_pair_criteria(D1, D2, K, K, T, N1, N2)
    crit = pair_criteria(D1, D2, K, K, T, N1, N2)
    assert ref[0] > 5 and (crit.labels1 == ref[3]).all() and (crit.labels2 == ref[4]).all()
    assert crit.scale_ratio == pytest.approx(ref[1], rel=1e-12)
    assert crit.viewpoint_deg == pytest.approx(ref[2], rel=1e-10)


@pytest.fixture(params=["avx512", "avx2", "portable"])
def float32_kernel(request, native_kernel, monkeypatch):
    """Each float32 native kernel in turn (RUBIK_NATIVE_KERNEL); a SIMD kernel that this
    CPU lacks (no AVX-512 or AVX2 under -march=native) is skipped."""
    if request.param not in cv.native_float32_kernels():
        pytest.skip(f"this CPU has no {request.param} kernel (built: {cv.native_float32_kernels()})")
    monkeypatch.setenv("RUBIK_COVIS_BACKEND", "native")
    monkeypatch.setenv("RUBIK_NATIVE_KERNEL", request.param)
    return request.param


@pytest.mark.parametrize("with_normals", [True, False])
def test_native_float32_kernels_match_eager(float32_kernel, monkeypatch, with_normals):
    """AVX-512, AVX2 and portable float32 kernels: the torch path's labels and criteria,
    with widths that are not multiples of 8 or 16 (the SIMD tails), two sizes and
    intrinsics, NaN / negative depth, a sky band and an occluder."""
    w2, h2 = 90, 40
    K2 = np.array([[70.0, 0, 44.0], [0, 65.0, 20.5], [0, 0, 1]])
    scenes = [_random_scene(s, K2, h2, w2) for s in (13, 14, 15, 16)]
    D1, D2, T, N1, N2 = (torch.from_numpy(np.stack(x)).float() for x in zip(*scenes))
    D1[0, 10, 3:9] = float("nan")
    D2[1, 20, :7] = -1.0
    D2[2, 30, 5:9] = 0.0
    if not with_normals:
        N1 = N2 = None
    args = (D1, D2, torch.from_numpy(K), torch.from_numpy(K2), T.double(), N1, N2)
    nat = pair_criteria(*args)
    eager = _backend_run(monkeypatch, "eager", *args)
    assert torch.equal(eager.labels1, nat.labels1) and torch.equal(eager.labels2, nat.labels2)
    assert len(torch.unique(nat.labels1)) == 4 and len(torch.unique(nat.labels2)) == 4
    torch.testing.assert_close(eager.overlap_pct, nat.overlap_pct, rtol=0, atol=0)
    torch.testing.assert_close(eager.scale_ratio, nat.scale_ratio, rtol=1e-6, atol=0)
    torch.testing.assert_close(eager.viewpoint_deg, nat.viewpoint_deg, rtol=1e-5, atol=1e-6)


def test_native_float32_kernels_exact_cases(float32_kernel):
    """Every pixel co-visible (identity pose: the packed keys fill their buffers), pure
    rotation (all keys tie in one bin) and a wide baseline, against closed forms and the
    float64 SPEC transcription."""
    f32 = lambda *xs: [np.asarray(x, np.float32) for x in xs]
    w, h = 77, 29  # neither a multiple of 8 nor of 16
    Kw = np.array([[60.0, 0, (w - 1) / 2], [0, 60.0, (h - 1) / 2], [0, 0, 1]])
    D = np.asarray(plane_depth([0.1, 0.05, 1], 9.0, Kw, h, w), np.float32)
    N = np.asarray(plane_normals([0.1, 0.05, 1], 9.0, h, w), np.float32)
    crit = pair_criteria(D, D, Kw, Kw, np.eye(4), N, N)
    assert (crit.labels1 == COVISIBLE).all() and (crit.labels2 == COVISIBLE).all()
    assert crit.overlap_pct == 100.0 and crit.scale_ratio == 1.0 and crit.viewpoint_deg == 0.0
    T = pose_from_centre(rot_y(10.0), [0, 0, 0])
    scene = plane_pair([0.1, 0, 1], 10.0, T)
    crit = pair_criteria(*f32(*scene[:2]), K, K, T, *f32(*scene[2:]))
    assert crit.scale_ratio == pytest.approx(1.0, abs=1e-6) and crit.viewpoint_deg == pytest.approx(0.0, abs=1e-3)
    T = pose_from_centre(rot_y(-40.0), [3.0, 0.5, 4.0])
    D1, D2, N1, N2 = plane_pair([0.3, 0.1, 1], 12.0, T)
    ref = cv.reference_pair_criteria(D1, D2, K, K, T, N1, N2)
    crit = pair_criteria(*f32(D1, D2), K, K, T, *f32(N1, N2))
    assert ref[0] > 5 and (crit.labels1 == ref[3]).all() and (crit.labels2 == ref[4]).all()
    assert crit.scale_ratio == pytest.approx(ref[1], rel=2e-6)
    assert crit.viewpoint_deg == pytest.approx(ref[2], rel=2e-6)


def test_native_float32_kernels_obtuse_viewpoints(float32_kernel):
    """Two cameras facing each other over a ground plane: the co-visible ground between
    them is seen from opposite sides, so most viewpoint angles exceed 90° (the second
    half of the angle key, cot²θ), and the median is > 90°."""
    ground_n, ground_d = [0.0, -1.0, 0.0], -1.6  # y = 1.6 m below camera 1 (y down)
    T = pose_from_centre(rot_y(180.0), [0.0, 0.0, 14.0])  # camera 2 at z = 14 m, looking back
    n2, d2 = plane_in_cam2(ground_n, ground_d, T)
    D1, D2 = plane_depth(ground_n, ground_d), plane_depth(n2, d2)
    N1, N2 = plane_normals(ground_n, ground_d), plane_normals(n2, d2)
    ref = cv.reference_pair_criteria(D1, D2, K, K, T, N1, N2)
    crit = pair_criteria(
        *(np.asarray(x, np.float32) for x in (D1, D2)), K, K, T, *(np.asarray(x, np.float32) for x in (N1, N2))
    )
    assert ref[0] > 10 and ref[2] > 120
    assert (crit.labels1 == ref[3]).all() and (crit.labels2 == ref[4]).all()
    assert crit.scale_ratio == pytest.approx(ref[1], rel=2e-6)
    assert crit.viewpoint_deg == pytest.approx(ref[2], rel=2e-6)


@pytest.mark.parametrize("w1,h1,w2,h2", [(2, 2, 2, 2), (3, 2, 17, 5), (17, 5, 3, 2), (33, 3, 15, 9)])
def test_native_float32_kernels_tiny_images(float32_kernel, monkeypatch, w1, h1, w2, h2):
    """Images narrower than one SIMD block, or one block and a bit: the masked / scalar
    tails and a destination only two pixels tall or wide."""
    K1 = np.array([[2.0 * w1, 0, (w1 - 1) / 2], [0, 2.0 * w1, (h1 - 1) / 2], [0, 0, 1]])
    K2 = np.array([[2.0 * w2, 0, (w2 - 1) / 2], [0, 2.0 * w2, (h2 - 1) / 2], [0, 0, 1]])
    T = pose_from_centre(np.eye(3), [0.02, 0.0, -0.3])  # backwards: image 1 lands inside image 2
    n, d = [0.05, -0.1, 1.0], 6.0
    n2, d2 = plane_in_cam2(n, d, T)
    D1 = np.asarray(plane_depth(n, d, K1, h1, w1), np.float32)
    D2 = np.asarray(plane_depth(n2, d2, K2, h2, w2), np.float32)
    D1[0, 0] = np.nan
    if min(h2, w2) > 2:  # (in a 2×2 map every sample would use this tap)
        D2[-1, -1] = -1.0
    args = (
        D1,
        D2,
        K1,
        K2,
        T,
        np.asarray(plane_normals(n, d, h1, w1), np.float32),
        np.asarray(plane_normals(n2, d2, h2, w2), np.float32),
    )
    nat = pair_criteria(*args)
    eager = _backend_run(monkeypatch, "eager", *args)
    assert (nat.labels1 == eager.labels1).all() and (nat.labels2 == eager.labels2).all()
    assert nat.overlap_pct == eager.overlap_pct and nat.overlap_pct > 0
    assert nat.scale_ratio == pytest.approx(eager.scale_ratio, rel=1e-6)
    assert nat.viewpoint_deg == pytest.approx(eager.viewpoint_deg, rel=1e-5, abs=1e-6)


def test_native_kernel_choice_is_checked(native_kernel, monkeypatch):
    assert cv.native_float32_kernels()[-1] == "portable"
    monkeypatch.setenv("RUBIK_COVIS_BACKEND", "native")
    monkeypatch.setenv("RUBIK_NATIVE_KERNEL", "sse9")
    D = np.asarray(plane_depth([0, 0, 1], 10.0), np.float32)
    with pytest.raises(ValueError, match="RUBIK_NATIVE_KERNEL='sse9': expected auto or one of .*portable"):
        pair_criteria(D, D, K, K, np.eye(4))


def test_native_threads_do_not_change_results(native_kernel, monkeypatch):
    scenes = [_random_scene(s) for s in range(16, 23)]
    D1, D2, T, N1, N2 = (torch.from_numpy(np.stack(x)).float() for x in zip(*scenes))
    args = (D1, D2, torch.from_numpy(K), torch.from_numpy(K), T.double(), N1, N2)
    monkeypatch.setenv("RUBIK_COVIS_BACKEND", "native")
    with torch_threads(1):
        one = pair_criteria(*args)
    with torch_threads(3):
        three = pair_criteria(*args)
    for f in ("labels1", "labels2", "overlap_pct", "scale_ratio", "viewpoint_deg"):
        assert torch.equal(getattr(one, f), getattr(three, f)), f


def test_native_small_batches_split_directions_over_threads(native_kernel, monkeypatch):
    """Fewer pairs than threads: each pair's two directions run as separate tasks; the
    results are bit-identical to the one-task-per-pair path."""
    scenes = [_random_scene(s) for s in (26, 27, 28)]
    D1, D2, T, N1, N2 = (torch.from_numpy(np.stack(x)).float() for x in zip(*scenes))
    args = (D1, D2, torch.from_numpy(K), torch.from_numpy(K), T.double(), N1, N2)
    monkeypatch.setenv("RUBIK_COVIS_BACKEND", "native")
    monkeypatch.setattr(native_mod, "SPLIT_MIN_PIXELS", 0)  # these maps are small
    calls = []
    split = native_mod.native_directions
    monkeypatch.setattr(native_mod, "native_directions", lambda *a: (calls.append(1), split(*a)))
    with torch_threads(1):
        whole = pair_criteria(*args)
    with torch_threads(4):
        halves = pair_criteria(*args)
        single = pair_criteria(*(x[1] for x in args[:2]), K, K, T[1].double(), N1[1], N2[1])
    simd = cv.native_float32_kernels()[0] != "portable"
    assert len(calls) == (2 if simd else 0)
    for f in ("labels1", "labels2", "overlap_pct", "scale_ratio", "viewpoint_deg"):
        assert torch.equal(getattr(whole, f), getattr(halves, f)), f
    assert single.scale_ratio == float(whole.scale_ratio[1]) and single.viewpoint_deg == float(whole.viewpoint_deg[1])
    assert (single.labels1 == whole.labels1[1].numpy()).all()


def _in_forked_child(args):
    # as a DataLoader worker does (torch's OpenMP pool does not survive a fork)
    torch.set_num_threads(1)
    chunks = []
    native.parallel_chunks(lambda a, b: chunks.append((a, b)), 8, threads=2)
    return sorted(chunks), pair_criteria(*args).scale_ratio


def test_native_runs_in_forked_workers(native_kernel, monkeypatch):
    """A fork after the parent used the native thread pool: the child gets a fresh pool."""
    import multiprocessing as mp

    scenes = [_random_scene(s) for s in (23, 24, 25)]
    D1, D2, T, N1, N2 = (torch.from_numpy(np.stack(x)) for x in zip(*scenes))
    args = (D1, D2, torch.from_numpy(K), torch.from_numpy(K), T, N1, N2)
    monkeypatch.setenv("RUBIK_COVIS_BACKEND", "native")
    parent = pair_criteria(*args).scale_ratio
    native.parallel_chunks(lambda a, b: None, 8, threads=2)
    with mp.get_context("fork").Pool(1) as pool:
        chunks, child = pool.apply_async(_in_forked_child, (args,)).get(timeout=120)
    assert chunks == [(i, i + 1) for i in range(8)]
    assert torch.equal(parent, child)


def test_without_native_kernel_falls_back_with_a_warning(monkeypatch):
    def unavailable(name):
        raise native.NativeUnavailable("no C++ compiler found (set $CXX, or install g++)")

    monkeypatch.setattr(native, "load", unavailable)
    monkeypatch.setattr(backends, "_native_warned", False)
    monkeypatch.setenv("RUBIK_COVIS_BACKEND", "auto")
    D1, D2, T, N1, N2 = _random_scene(26)
    with pytest.warns(RuntimeWarning, match="native kernel unavailable .*no C\\+\\+ compiler"):
        crit = pair_criteria(D1, D2, K, K, T, N1, N2)
    ref = cv.reference_pair_criteria(D1, D2, K, K, T, N1, N2)
    assert (crit.labels1 == ref[3]).all() and crit.scale_ratio == pytest.approx(ref[1], rel=1e-12)
    assert cv.backend_for(torch.device("cpu"), 10) == "eager"
    monkeypatch.setenv("RUBIK_COVIS_BACKEND", "native")
    with pytest.raises(RuntimeError, match="RUBIK_COVIS_BACKEND=native: the native kernel is unavailable"):
        pair_criteria(D1, D2, K, K, T, N1, N2)
    monkeypatch.setenv("RUBIK_COVIS_BACKEND", "fast")
    with pytest.raises(ValueError, match="expected auto, native or eager"):
        pair_criteria(D1, D2, K, K, T, N1, N2)


def test_native_build_is_cached_and_build_errors_are_reported(native_kernel, monkeypatch, tmp_path):
    monkeypatch.setenv("RUBIK_NATIVE_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(native, "_libs", {})
    monkeypatch.setattr(native, "_failed", {})
    lib = native.load("covisibility")
    assert lib.rubik_native_abi_version() == native_mod.ABI_VERSION
    (built,) = (tmp_path / "cache").glob("covisibility-*.so")
    stamp = built.stat().st_mtime_ns
    native._libs.clear()
    native.load("covisibility")
    assert [p.name for p in (tmp_path / "cache").iterdir()] == [built.name]  # reused, no temp files left
    assert built.stat().st_mtime_ns == stamp
    # a damaged cache entry (never loaded in this process) is rebuilt, not fatal
    monkeypatch.setenv("RUBIK_NATIVE_CACHE", str(tmp_path / "damaged"))
    damaged = native._build("covisibility")
    damaged.write_bytes(b"not a shared library")
    native._libs.clear()
    assert native.load("covisibility").rubik_native_abi_version() == native_mod.ABI_VERSION
    assert damaged.read_bytes()[:4] == b"\x7fELF"
    src = tmp_path / "src"
    src.mkdir()
    # a compiler that fails on the SIMD code: the portable build is kept, with a warning
    (src / "simd.cpp").write_text(
        '#ifndef RUBIK_NO_SIMD\n#error "no such intrinsic"\n#endif\nextern "C" int simd_built() { return 0; }\n'
    )
    monkeypatch.setattr(native, "SOURCE_DIR", src)
    with pytest.warns(RuntimeWarning, match=r"simd\.cpp built without its SIMD kernels .*no such intrinsic"):
        assert native.load("simd").simd_built() == 0
    (src / "broken.cpp").write_text("int f( {\n")
    monkeypatch.setattr(native, "SOURCE_DIR", src)
    with pytest.raises(native.NativeUnavailable, match=r"compiling .*broken\.cpp .* failed"):
        native.load("broken")
    with pytest.raises(native.NativeUnavailable):  # the failure is remembered, not retried
        native.load("broken")


@pytest.mark.parametrize("march", ["x86-64", "x86-64-v3"])
def test_native_builds_for_older_cpus(native_kernel, monkeypatch, tmp_path, march):
    """Built for a baseline x86-64 CPU (no SIMD kernel: the portable one serves float32)
    or for AVX2 only (x86-64-v3), the library gives the labels and criteria of the torch
    path, including the split-direction path where it exists."""
    if native._cpu_signature().split("\n")[0] != "x86_64":
        pytest.skip("x86-64 builds")
    flags = set(" ".join(l for l in native._cpu_signature().split("\n") if l.startswith("flags")).split())
    if march == "x86-64-v3" and not {"avx2", "fma", "bmi2", "popcnt"} <= flags:
        pytest.skip("this CPU cannot run an AVX2 build")
    monkeypatch.setenv("RUBIK_NATIVE_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(native, "FLAGS", [f"-march={march}" if f == "-march=native" else f for f in native.FLAGS])
    monkeypatch.setattr(native, "_libs", {})
    monkeypatch.setattr(native, "_failed", {})
    monkeypatch.setattr(native_mod, "SPLIT_MIN_PIXELS", 0)
    expected = ["portable"] if march == "x86-64" else ["avx2", "portable"]
    assert cv.native_float32_kernels() == expected
    assert native.load("covisibility").rubik_native_isa() == (0 if march == "x86-64" else 2)
    scenes = [_random_scene(s) for s in (29, 30)]
    D1, D2, T, N1, N2 = (torch.from_numpy(np.stack(x)).float() for x in zip(*scenes))
    args = (D1, D2, torch.from_numpy(K), torch.from_numpy(K), T.double(), N1, N2)
    eager = _backend_run(monkeypatch, "eager", *args)
    for threads in (1, 4):  # one task per pair; one per direction (B < threads)
        with torch_threads(threads):
            nat = _backend_run(monkeypatch, "native", *args)
        assert torch.equal(eager.labels1, nat.labels1) and torch.equal(eager.labels2, nat.labels2)
        torch.testing.assert_close(eager.scale_ratio, nat.scale_ratio, rtol=1e-6, atol=0)
        torch.testing.assert_close(eager.viewpoint_deg, nat.viewpoint_deg, rtol=1e-5, atol=1e-6)


@pytest.mark.cuda
def test_cpu_and_cuda_agree():
    scenes = [_random_scene(s) for s in (11, 12)]
    D1, D2, T, N1, N2 = (torch.from_numpy(np.stack(x)) for x in zip(*scenes))
    Kt = torch.from_numpy(K)
    cpu = pair_criteria(D1, D2, Kt, Kt, T, N1, N2)
    gpu = pair_criteria(*(x.cuda() for x in (D1, D2, Kt, Kt, T, N1, N2)))
    assert gpu.labels1.device.type == "cuda" and gpu.scale_ratio.device.type == "cuda"
    assert torch.equal(cpu.labels1, gpu.labels1.cpu()) and torch.equal(cpu.labels2, gpu.labels2.cpu())
    torch.testing.assert_close(cpu.scale_ratio, gpu.scale_ratio.cpu())
    torch.testing.assert_close(cpu.viewpoint_deg, gpu.viewpoint_deg.cpu())
    torch.testing.assert_close(cpu.overlap_pct, gpu.overlap_pct.cpu())


# --------------------------------------------------------------------------- label options (beyond the paper)
def test_label_options_defaults_validation_and_precedence():
    paper = cv.LabelOptions()
    assert paper.is_paper and paper.mode == 0 and (paper.tau, paper.eps_deg) == (0.05, 5.0)
    assert hash(paper) == hash(cv.LabelOptions()) and paper == cv.LabelOptions()
    opts = cv.LabelOptions(normal_test="ray", depth_sampling="nearest", abs_tol_m=np.array([0.1, 0.2]))
    assert opts.abs_tol_m == (0.1, 0.2) and opts.mode == 1 | (2 << 1) and not opts.is_paper
    assert opts.to_dict() == {"tau": 0.05, "eps_deg": 5.0, "normal_test": "ray", "depth_sampling": "nearest",
                              "abs_tol_m": [0.1, 0.2], "rot_tol_deg": 0.0}
    for kwargs, match in [({"normal_test": "axis"}, "normal_test: expected one of"),
                          ({"depth_sampling": "bicubic"}, "depth_sampling: expected one of"),
                          ({"abs_tol_m": -0.1}, "abs_tol_m: expected values in"),
                          ({"abs_tol_m": [[0.1]]}, "abs_tol_m: expected a number or one number per pair"),
                          ({"rot_tol_deg": 90}, "rot_tol_deg"), ({"tau": 0}, "tau"), ({"eps_deg": -1}, "eps_deg")]:
        with pytest.raises(ValueError, match=match):
            cv.LabelOptions(**kwargs)
    D1, D2, T, N1, N2 = _random_scene(40)
    with pytest.raises(ValueError, match="abs_tol_m: expected one value or one per pair \\(1\\)"):
        pair_criteria(D1, D2, K, K, T, N1, N2, abs_tol_m=[0.1, 0.2])
    with pytest.raises(ValueError, match="options: expected a LabelOptions"):
        pair_criteria(D1, D2, K, K, T, N1, N2, options="robust")
    # keyword arguments apply on top of `options`; the positional tau, eps_deg keep working
    a = pair_criteria(D1, D2, K, K, T, N1, N2, 0.02, 3.0, options=opts.__class__(normal_test="ray"), abs_tol_m=0.05)
    b = pair_criteria(D1, D2, K, K, T, N1, N2, options={"tau": 0.02, "eps_deg": 3.0, "normal_test": "ray",
                                                        "abs_tol_m": 0.05})
    ref = cv.reference_pair_criteria(D1, D2, K, K, T, N1, N2, 0.02, 3.0, "ray", abs_tol_m=0.05)
    assert (a.labels1 == b.labels1).all() and (a.labels1 == ref[3]).all() and (a.labels2 == ref[4]).all()
    assert a.overlap_pct == b.overlap_pct == pytest.approx(ref[0], abs=1e-12)


def _facade_pair():
    """A façade x = 3 m right of camera 1 (up to z = 30 m) seen by a wide-angle camera 2
    (f = 20 px, 116° field of view) turned 45° left, 0.5 m right and 1 m ahead: camera 2 sees
    the façade obliquely near the right edge of its image, from the front."""
    K2 = np.array([[20.0, 0, (W - 1) / 2], [0, 20.0, (H - 1) / 2], [0, 0, 1]])
    T = pose_from_centre(rot_y(45.0), [0.5, 0.0, 1.0])
    R, t = T[:3, :3], T[:3, 3]
    n, d = [1.0, 0, 0], 3.0
    D1 = plane_depth(n, d)
    D1 = np.where(D1 <= 30, D1, np.inf)
    n2, d2 = plane_in_cam2(n, d, T)
    D2 = plane_depth(n2, d2, K2)
    with np.errstate(invalid="ignore"):
        z1 = ((D2[..., None] * rays(K2) - t) @ R)[..., 2]  # camera-1 depth of the façade seen by camera 2
    D2 = np.where(np.isfinite(D2) & (z1 <= 30), D2, np.inf)
    return D1, D2, K2, T, plane_normals(n, d), plane_normals(n2, d2)


def test_ray_normal_test_keeps_an_obliquely_seen_facade():
    """The paper's test compares the normal with camera 2's optical axis: (R N1).z = sin 45°
    > sin 5° on the whole façade, so all of it is 'facing away' from camera 2, although camera
    2 sees its front. Along the line of sight the façade faces camera 2 everywhere, and the
    labels are the closed form: co-visible wherever camera 2 sees it (its four taps on the façade)."""
    D1, D2, K2, T, N1, N2 = _facade_pair()
    R, t = T[:3, :3], T[:3, 3]
    # closed form for image 1: where each pixel lands in image 2 and what its taps see
    valid = np.isfinite(D1)
    X2 = np.where(valid, D1, 0)[..., None] * rays() @ R.T + t
    p = X2 @ K2.T
    u2, v2 = p[..., 0] / p[..., 2], p[..., 1] / p[..., 2]
    inside = valid & (X2[..., 2] > 0) & (u2 >= 0) & (u2 <= W - 1) & (v2 >= 0) & (v2 <= H - 1)
    u0 = np.clip(np.floor(np.where(inside, u2, 0)), 0, W - 2).astype(int)
    v0 = np.clip(np.floor(np.where(inside, v2, 0)), 0, H - 2).astype(int)
    seen = np.isfinite(D2)
    taps = seen[v0, u0] & seen[v0, u0 + 1] & seen[v0 + 1, u0] & seen[v0 + 1, u0 + 1]
    RN = N1 @ R.T
    assert np.allclose(RN[..., 2], math.sin(math.radians(45)))  # optical axis: facing away
    facing = (RN * X2).sum(-1) / np.linalg.norm(X2, axis=-1)
    assert facing[inside].max() < -0.05  # line of sight: facing camera 2
    axis = pair_criteria(D1, D2, K, K2, T, N1, N2)
    ray = pair_criteria(D1, D2, K, K2, T, N1, N2, normal_test="ray")
    assert (inside & taps).sum() > 250
    assert (axis.labels1 == np.where(~valid, INVALID, np.where(inside, OCCLUDED, OUTSIDE))).all()
    seen_by_2 = np.where(taps, COVISIBLE, OCCLUDED)
    assert (ray.labels1 == np.where(~valid, INVALID, np.where(inside, seen_by_2, OUTSIDE))).all()
    # image 2 -> 1: camera 1's axis is parallel to the façade ((Rᵀ N2).z = 0): both tests keep it
    assert (axis.labels2 == ray.labels2).all() and (ray.labels2 == COVISIBLE).sum() > 200
    assert ray.overlap_pct > 2 * axis.overlap_pct
    for crit, nt in ((axis, "optical_axis"), (ray, "ray")):
        ref = cv.reference_pair_criteria(D1, D2, K, K2, T, N1, N2, normal_test=nt)
        assert (crit.labels1 == ref[3]).all() and (crit.labels2 == ref[4]).all()


def test_ray_normal_threshold():
    """Normals built at a known angle to camera 2's line of sight, (R N1) · X2/|X2| = sin(a):
    co-visible for a = 4° < eps, occluded for 6°; the optical-axis test on the same normals
    follows (R N1).z instead."""
    T = pose_from_centre(rot_y(25.0), [1.5, 0.0, 0.5])
    R, t = T[:3, :3], T[:3, 3]
    D1, D2, N1, N2 = plane_pair([0, 0, 1], 10.0, T)
    X2 = D1[..., None] * rays() @ R.T + t
    x2 = X2 / np.linalg.norm(X2, axis=-1, keepdims=True)
    w = np.cross(x2, [0.0, 1.0, 0.0])
    w /= np.linalg.norm(w, axis=-1, keepdims=True)  # ⊥ the line of sight
    crit = pair_criteria(D1, D2, K, K, T, N1, N2)
    inside = crit.labels1 == COVISIBLE
    assert inside.sum() > 1000
    for deg, expected in ((4.0, COVISIBLE), (6.0, OCCLUDED)):
        a = math.radians(deg)
        n1 = (math.sin(a) * x2 + math.cos(a) * w) @ R  # Rᵀ of the normal in camera 2
        ray, _ = covisibility_maps(D1, D2, K, K, T, n1, N2, normal_test="ray")
        assert (ray[inside] == expected).all(), deg
        axis, _ = covisibility_maps(D1, D2, K, K, T, n1, N2)
        rn_z = (n1 @ R.T)[..., 2]
        assert (axis[inside] == np.where(rn_z > math.sin(math.radians(5)), OCCLUDED, COVISIBLE)[inside]).all()
        assert len(np.unique(axis[inside])) == 2  # the two tests disagree on part of the image


def test_depth_sampling_at_a_depth_step():
    """A fronto-parallel patch (Z = 5) over a background plane (Z = 10), camera 2 moved
    sideways: labels of image 1 under each sampling against their closed forms. 'taps' keeps
    the patch's edge pixels that the bilinear sample (mixing 5 and 10 m) drops; no sampling
    marks as co-visible a background pixel hidden by the patch at all four taps."""
    c2x = 1.03  # shifts of 5.15 px (background) and 10.3 px (patch): no sample on a border or midway
    T = pose_from_centre(np.eye(3), [c2x, 0, 0])
    D1, D2, N, patch1, inside, on_patch, weights, X2 = _step_taps(c2x)
    bg1 = ~patch1
    # each tap's depth as camera 2 sees it, and D̂1 = that depth (pure x translation: c = 0, z2 = z1)
    tap_depth = np.where(on_patch, 5.0, 10.0)
    tap_ok = np.abs(tap_depth - D1) <= 0.05 * D1
    d2s = (weights * tap_depth).sum(0)
    fu, fv = weights[1] + weights[3], weights[2] + weights[3]
    nearest = 2 * (fv >= 0.5) + (fu >= 0.5)  # the tap (u0 + [fu >= .5], v0 + [fv >= .5])
    expected = {
        "bilinear": inside & (np.abs(d2s - D1) <= 0.05 * D1),
        "taps": inside & tap_ok.any(0),
        "nearest": inside & np.take_along_axis(tap_ok, nearest[None], 0)[0],
    }
    labels = {}
    for sampling, cov in expected.items():
        lab1, lab2 = covisibility_maps(D1, D2, K, K, T, N, N, depth_sampling=sampling)
        assert (lab1 == np.where(inside, np.where(cov, COVISIBLE, OCCLUDED), OUTSIDE)).all(), sampling
        ref = cv.reference_pair_criteria(D1, D2, K, K, T, N, N, depth_sampling=sampling)
        assert (lab1 == ref[3]).all() and (lab2 == ref[4]).all(), sampling
        labels[sampling] = lab1
    dropped = patch1 & inside & (labels["bilinear"] == OCCLUDED)  # the patch's edge: its sample mixes 5 and 10 m
    assert dropped.sum() >= 5 and (on_patch.any(0) & ~on_patch.all(0))[dropped].all()
    assert (labels["taps"][dropped] == COVISIBLE).all()
    hidden = bg1 & inside & on_patch.all(0)  # background behind the patch at all four taps
    assert hidden.sum() > 20
    for lab in labels.values():
        assert (lab[hidden] == OCCLUDED).all()
    # against exact visibility (the segment from camera 2 to the point crosses the patch or not):
    # bilinear misses the edges; 'taps' misses nothing and errs only within one pixel of the
    # silhouette (where a tap sees background); 'nearest' is exact on this scene (its errors
    # are within half a pixel of the silhouette)
    s = 5.0 / D1  # the segment camera 2 -> X crosses Z = 5 at c2 + s (X - c2)
    cross = np.array([c2x, 0, 0]) + s[..., None] * (D1[..., None] * rays() - [c2x, 0, 0])
    truly_hidden = bg1 & (np.abs(cross[..., 0]) <= 0.5) & (np.abs(cross[..., 1]) <= 0.5)
    visible = inside & ~truly_hidden
    missed = {k: int((visible & (lab != COVISIBLE)).sum()) for k, lab in labels.items()}
    false = {k: int((~visible & (lab == COVISIBLE)).sum()) for k, lab in labels.items()}
    assert missed == {"bilinear": 10, "taps": 0, "nearest": 0} and false == {"bilinear": 0, "taps": 14, "nearest": 0}
    assert (~on_patch.all(0))[(labels["taps"] == COVISIBLE) & truly_hidden].all()


def test_absolute_and_rotation_tolerance_on_a_plane_with_a_known_pose_error():
    """Camera 2 is really 0.3 m further forward than its pose says: every predicted depth is
    off by exactly 0.3 m (the wall is fronto-parallel, the motion sideways). With tau = 1 %
    (0.1 m at 10 m) the pixels pass iff tau D + abs_tol_m + D tan(rot_tol) >= 0.3 m."""
    Z, err = 10.0, 0.3
    T = pose_from_centre(np.eye(3), [1.05, 0, 0])  # what the pose says
    D1 = plane_depth([0, 0, 1], Z)
    D2 = plane_depth([0, 0, 1], Z - err)  # what camera 2 really sees
    N1 = N2 = plane_normals([0, 0, 1], Z)
    base = pair_criteria(D1, D2, K, K, T, N1, N2, tau=0.01)
    inside1, inside2 = base.labels1 != OUTSIDE, base.labels2 != OUTSIDE
    assert (base.labels1[inside1] == OCCLUDED).all() and (base.labels2[inside2] == OCCLUDED).all()
    # image 1: tol = 0.1 + abs (+ 10 tan rot); image 2 (D = 9.7): 0.097 + abs (+ 9.7 tan rot)
    for kwargs, expected in (({"abs_tol_m": 0.15}, OCCLUDED), ({"abs_tol_m": 0.25}, COVISIBLE),
                             ({"rot_tol_deg": 1.0}, OCCLUDED), ({"rot_tol_deg": 1.3}, COVISIBLE)):
        crit = pair_criteria(D1, D2, K, K, T, N1, N2, tau=0.01, **kwargs)
        assert (crit.labels1[inside1] == expected).all() and (crit.labels2[inside2] == expected).all(), kwargs
        ref = cv.reference_pair_criteria(D1, D2, K, K, T, N1, N2, tau=0.01, **kwargs)
        assert (crit.labels1 == ref[3]).all() and (crit.labels2 == ref[4]).all()
    # one tolerance per pair (NumPy or torch), on a batch
    stack = lambda x: np.stack([x, x])  # noqa: E731
    for tol in (np.array([0.15, 0.25]), torch.tensor([0.15, 0.25])):
        crit = pair_criteria(stack(D1), stack(D2), K, K, stack(T), stack(N1), stack(N2), tau=0.01, abs_tol_m=tol)
        assert (crit.labels1[0][inside1] == OCCLUDED).all() and (crit.labels1[1][inside1] == COVISIBLE).all()
        assert crit.overlap_pct[0] == 0 and crit.overlap_pct[1] > 80


def _options_scene(dtype=torch.float64):
    """Four random pairs (two sizes and intrinsics) with noisy normals, so that both normal
    tests and every sampling label part of each image differently; NaN, negative and zero depth."""
    w2, h2 = 90, 40
    K2 = np.array([[70.0, 0, 44.0], [0, 65.0, 20.5], [0, 0, 1]])
    scenes = [_random_scene(s, K2, h2, w2) for s in (13, 14, 15, 16)]
    D1, D2, T, N1, N2 = (torch.from_numpy(np.stack(x)) for x in zip(*scenes))
    g = torch.Generator().manual_seed(0)
    N1 = torch.nn.functional.normalize(N1 + 0.6 * torch.randn(N1.shape, generator=g, dtype=N1.dtype), dim=-1)
    N2 = torch.nn.functional.normalize(N2 + 0.6 * torch.randn(N2.shape, generator=g, dtype=N2.dtype), dim=-1)
    N1[2, 7, :9] = float("nan")
    D1[0, 10, 3:9] = float("nan")
    D2[1, 20, :7] = -1.0
    D2[2, 30, 5:9] = 0.0
    return (D1.to(dtype), D2.to(dtype), torch.from_numpy(K), torch.from_numpy(K2), T, N1.to(dtype), N2.to(dtype))


OPTION_CASES = [dict(normal_test=nt, depth_sampling=ds) for nt in cv.NORMAL_TESTS for ds in cv.DEPTH_SAMPLINGS]
PER_PAIR = dict(abs_tol_m=(0.0, 0.3, 0.1, 1.0), rot_tol_deg=(0.0, 0.0, 1.5, 0.5))


@pytest.mark.parametrize("opts", OPTION_CASES, ids=lambda o: f"{o['normal_test']}-{o['depth_sampling']}")
def test_options_native_eager_and_reference_agree(native_kernel, monkeypatch, opts):
    """float64: the native kernel, eager torch and the literal transcription give the same labels
    for every option, with per-pair tolerances; the options change the labels."""
    args = _options_scene()
    eager = _backend_run(monkeypatch, "eager", *args, **opts, **PER_PAIR)
    nat = _backend_run(monkeypatch, "native", *args, **opts, **PER_PAIR)
    paper = _backend_run(monkeypatch, "native", *args)
    assert torch.equal(eager.labels1, nat.labels1) and torch.equal(eager.labels2, nat.labels2)
    assert not torch.equal(paper.labels1, nat.labels1) or opts == OPTION_CASES[0]
    torch.testing.assert_close(eager.scale_ratio, nat.scale_ratio, rtol=1e-12, atol=0)
    torch.testing.assert_close(eager.viewpoint_deg, nat.viewpoint_deg, rtol=1e-10, atol=1e-9)
    for b in range(4):
        one = [x[b].numpy() if x.dim() > 2 else x.numpy() for x in args]
        ref = cv.reference_pair_criteria(*one, **opts, **{k: v[b] for k, v in PER_PAIR.items()})
        assert (nat.labels1[b].numpy() == ref[3]).all() and (nat.labels2[b].numpy() == ref[4]).all()
        assert float(nat.overlap_pct[b]) == pytest.approx(ref[0], abs=1e-12)
        assert float(nat.scale_ratio[b]) == pytest.approx(ref[1], rel=1e-12)


@pytest.mark.parametrize("opts", OPTION_CASES, ids=lambda o: f"{o['normal_test']}-{o['depth_sampling']}")
def test_options_float32_kernels_match_eager(float32_kernel, monkeypatch, opts):
    """Each float32 kernel (AVX-512, AVX2, portable) against eager torch, for every option, with
    widths that are not multiples of 8 or 16."""
    args = _options_scene(torch.float32)
    nat = pair_criteria(*args, **opts, **PER_PAIR)
    eager = _backend_run(monkeypatch, "eager", *args, **opts, **PER_PAIR)
    assert torch.equal(eager.labels1, nat.labels1) and torch.equal(eager.labels2, nat.labels2)
    torch.testing.assert_close(eager.overlap_pct, nat.overlap_pct, rtol=0, atol=0)
    torch.testing.assert_close(eager.scale_ratio, nat.scale_ratio, rtol=1e-6, atol=0)
    torch.testing.assert_close(eager.viewpoint_deg, nat.viewpoint_deg, rtol=1e-5, atol=1e-6)


def test_native_maps_shared_by_rows_and_skipped_labels(native_kernel, monkeypatch):
    """The stability path's kernel inputs: pairs that read shared map rows with their own depth
    scales, and no label output, give what copied, scaled maps give."""
    D1, D2, K1, K2, T, N1, N2 = _options_scene(torch.float32)
    rows = torch.tensor([2, 0, 2, 3, 1])
    s1, s2 = torch.tensor([1.0, 1.5, 0.8, 1.0, 1.1]), torch.tensor([1.0, 1.5, 1.0, 0.9, 1.2])
    monkeypatch.setenv("RUBIK_COVIS_BACKEND", "native")
    for opts in (cv.LabelOptions(), cv.LabelOptions(normal_test="ray", depth_sampling="taps")):
        inp = inputs.prepare(D1, D2, K1, K2, T, N1, N2, opts)
        shared = api.compute(inputs.for_rows(inp, rows, T[rows], s1.double(), s2.double()), labels=False)
        assert shared[0] is None and shared[1] is None
        copied = pair_criteria(D1[rows] * s1[:, None, None], D2[rows] * s2[:, None, None], K1, K2, T[rows],
                               N1[rows], N2[rows], options=opts)
        n_cov = (copied.labels1 == COVISIBLE).sum((1, 2)) + (copied.labels2 == COVISIBLE).sum((1, 2))
        assert torch.equal(shared[2], n_cov)
        torch.testing.assert_close(shared[3], copied.scale_ratio, rtol=1e-6, atol=0, equal_nan=True)
        with pytest.raises(IndexError):
            api.compute(inputs.for_rows(inp, rows + 2, T[rows], s1.double(), s2.double()))


@pytest.mark.cuda
def test_options_cpu_and_cuda_agree():
    args = _options_scene()
    for opts in OPTION_CASES:
        cpu = pair_criteria(*args, **opts, **PER_PAIR)
        gpu = pair_criteria(*(x.cuda() for x in args), **opts, **PER_PAIR)
        assert torch.equal(cpu.labels1, gpu.labels1.cpu()) and torch.equal(cpu.labels2, gpu.labels2.cpu()), opts
        torch.testing.assert_close(cpu.scale_ratio, gpu.scale_ratio.cpu())
        torch.testing.assert_close(cpu.viewpoint_deg, gpu.viewpoint_deg.cpu())


# --------------------------------------------------------------------------- box stability
def _wall_pair(fwd):
    """Camera 2 moved `fwd` m towards a fronto-parallel wall 20 m ahead (test_forward_motion_towards_wall)."""
    T = pose_from_centre(np.eye(3), [0, 0, fwd])
    D1, D2, N1, N2 = plane_pair([0, 0, 1], 20.0, T)
    return D1, D2, T, N1, N2


def test_box_stability_deep_inside_a_box():
    """Sideways motion in front of a wall: overlap 91 %, scale 1.0, angle 6°, far from every bin
    edge: every draw stays in the box, and the spreads are small."""
    T = pose_from_centre(np.eye(3), [1.05, 0, 0])
    D1, D2, N1, N2 = plane_pair([0, 0, 1], 10.0, T)
    st = cv.box_stability(D1, D2, K, K, T, N1, N2, rot_sigma_deg=0.05, trans_sigma_m=0.02, depth_scale_sigma=0.005)
    crit = pair_criteria(D1, D2, K, K, T, N1, N2)
    assert st.criteria["overlap_pct"][0] == crit.overlap_pct and st.criteria["scale_ratio"][0] == crit.scale_ratio
    assert 85 < crit.overlap_pct < 95 and crit.scale_ratio < 1.1 and crit.viewpoint_deg < 10
    assert st.box.tolist() == [next(b.id for b in paper_boxes() if b.bins == (4, 0, 0))]
    assert st.box_stability.tolist() == [1.0] and (st.draw_box == st.box[0]).all()
    assert st.draws["overlap_pct"].shape == (1, 16) and len(np.unique(st.draws["scale_ratio"])) > 1
    assert 0 < st.std["overlap_pct"][0] < 2 and 0 < st.std["scale_ratio"][0] < 0.01 and st.iqr["viewpoint_deg"][0] < 1


def test_box_stability_at_a_bin_edge():
    """Forward motion towards a wall with the median scale ratio at the 1.5 bin edge: about half
    the draws fall on each side (box 1 = (60-80 %, 1.0-1.5, 0-30°), or no box), so the stability
    is about 0.5; the box of the unperturbed pair is one of them."""
    lo, hi = 5.0, 8.0  # median ratio 1.5 lies between (ratio ~ 20 / (20 - fwd) on the axis)
    for _ in range(30):
        mid = (lo + hi) / 2
        D1, D2, T, N1, N2 = _wall_pair(mid)
        lo, hi = (mid, hi) if pair_criteria(D1, D2, K, K, T, N1, N2).scale_ratio < 1.5 else (lo, mid)
    D1, D2, T, N1, N2 = _wall_pair(lo)  # just below the edge
    crit = pair_criteria(D1, D2, K, K, T, N1, N2)
    assert 1.5 - 1e-6 < crit.scale_ratio < 1.5 and 60 < crit.overlap_pct < 80
    st = cv.box_stability(D1, D2, K, K, T, N1, N2, trans_sigma_m=0.2, n_draws=64, seed=1)
    assert st.box.tolist() == [1]
    draws = st.draws["scale_ratio"][0]
    assert ((draws >= 1.5) == np.ma.getmaskarray(st.draw_box[0])).all()  # above the edge: (3, 1, 0) is no box
    assert 0.35 < st.box_stability[0] < 0.65 and st.box_stability[0] == (draws < 1.5).mean()
    assert 0.005 < st.std["scale_ratio"][0] < 0.1


def _draw_inputs(B, N, seed, rot, trans, scale_sigma):
    """The perturbations of box_stability, drawn as its docstring says (ω, δt, z in that order)."""
    rng = np.random.default_rng(seed)
    omega = rng.standard_normal((B, N, 3)) * np.radians(rot)
    dt = rng.standard_normal((B, N, 3)) * trans
    scale = np.exp(rng.standard_normal((B, N, 2)) * scale_sigma)
    return omega, dt, scale


def test_box_stability_draws_are_the_documented_perturbations(monkeypatch):
    """Each draw's criteria are those of pair_criteria on the perturbed pair (rotated and moved
    camera 2, scaled depth maps); the results do not depend on the backend or on how the
    draws are split over kernel calls; the same seed gives the same draws."""
    scenes = [_random_scene(s) for s in (41, 42)]
    D1, D2, T, N1, N2 = (np.stack(x) for x in zip(*scenes))
    kw = dict(rot_sigma_deg=np.array([0.5, 1.0]), trans_sigma_m=0.1, depth_scale_sigma=0.01, n_draws=4, seed=7,
              options=cv.LabelOptions(normal_test="ray", abs_tol_m=0.05))
    st = cv.box_stability(D1, D2, K, K, T, N1, N2, **kw)
    omega, dt, scale = _draw_inputs(2, 4, 7, kw["rot_sigma_deg"][:, None, None], 0.1, 0.01)
    for b in range(2):
        for k in range(4):
            w = omega[b, k]
            dR = torch.linalg.matrix_exp(torch.tensor([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])).numpy()
            Tk = np.eye(4)
            Tk[:3, :3], Tk[:3, 3] = dR @ T[b, :3, :3], dR @ T[b, :3, 3] + dt[b, k]
            c = pair_criteria(D1[b] * scale[b, k, 0], D2[b] * scale[b, k, 1], K, K, Tk, N1[b], N2[b],
                              options=kw["options"])
            assert st.draws["overlap_pct"][b, k] == pytest.approx(c.overlap_pct, abs=1e-12)
            assert st.draws["scale_ratio"][b, k] == pytest.approx(c.scale_ratio, rel=1e-9)
            assert st.draws["viewpoint_deg"][b, k] == pytest.approx(c.viewpoint_deg, rel=1e-9)
    one_per_call = cv.box_stability(D1, D2, K, K, T, N1, N2, **kw, max_pairs_per_call=4)
    monkeypatch.setenv("RUBIK_COVIS_BACKEND", "eager")
    eager = cv.box_stability(D1, D2, K, K, T, N1, N2, **kw)
    for other in (one_per_call, eager):
        for c in ("overlap_pct", "scale_ratio", "viewpoint_deg"):
            np.testing.assert_allclose(other.draws[c], st.draws[c], rtol=1e-12)
        assert (other.box_stability == st.box_stability).all()
    assert not np.array_equal(cv.box_stability(D1, D2, K, K, T, N1, N2, **{**kw, "seed": 8}).draws["scale_ratio"],
                              st.draws["scale_ratio"])


def test_box_stability_per_pair_seeds_do_not_depend_on_the_batch():
    """With one seed per pair, a batch gives each pair exactly what a call on it alone gives
    (the builder seeds each pair by its pair id and batches the pairs of a scene)."""
    scenes = [_random_scene(s) for s in (41, 42, 43)]
    D1, D2, T, N1, N2 = (np.stack(x) for x in zip(*scenes))
    kw = dict(rot_sigma_deg=0.5, trans_sigma_m=0.1, depth_scale_sigma=0.02, depth_noise_sigma=0.02,
              depth_noise_px=16, n_draws=5)
    seeds = [2**63 + 11, 5, 2**40]
    batch = cv.box_stability(D1, D2, K, K, T, N1, N2, seed=seeds, **kw)
    for b, seed in enumerate(seeds):
        alone = cv.box_stability(D1[b:b + 1], D2[b:b + 1], K, K, T[b:b + 1], N1[b:b + 1], N2[b:b + 1],
                                 seed=seed, **kw)
        for c in ("overlap_pct", "scale_ratio", "viewpoint_deg"):
            np.testing.assert_allclose(batch.draws[c][b], alone.draws[c][0], rtol=1e-12, atol=1e-12)
        assert batch.box_stability[b] == alone.box_stability[0]
    shared = cv.box_stability(D1, D2, K, K, T, N1, N2, seed=5, **kw)  # one generator for the batch
    assert not np.array_equal(shared.draws["scale_ratio"][0], batch.draws["scale_ratio"][0])
    with pytest.raises(ValueError, match="one per pair"):
        cv.box_stability(D1, D2, K, K, T, N1, N2, seed=[1, 2], **kw)


def test_box_stability_smooth_depth_noise_and_bad_input():
    D1, D2, T, N1, N2 = _random_scene(44)
    f = np.float32
    args = (D1.astype(f), D2.astype(f), K, K, T, N1.astype(f), N2.astype(f))
    still = cv.box_stability(*args, n_draws=4)  # no error model: every draw is the pair itself
    assert (still.box_stability == 1).all() and (still.std["overlap_pct"] == 0).all()
    assert (still.draws["scale_ratio"] == still.criteria["scale_ratio"][:, None]).all()
    a = cv.box_stability(*args, depth_noise_sigma=[[0.05, 0.0]], depth_noise_px=8, n_draws=4)
    b = cv.box_stability(*args, depth_noise_sigma=[[0.05, 0.0]], depth_noise_px=8, n_draws=4)
    assert np.array_equal(a.draws["overlap_pct"], b.draws["overlap_pct"])
    assert (a.std["overlap_pct"] > 0).all() and (a.draws["overlap_pct"] < still.criteria["overlap_pct"][0]).all()
    for kwargs, match in [({"n_draws": 0}, "n_draws"), ({"rot_sigma_deg": -1}, "rot_sigma_deg"),
                          ({"trans_sigma_m": [0.1, 0.2]}, "trans_sigma_m: expected finite values >= 0 of shape"),
                          ({"depth_scale_sigma": np.nan}, "depth_scale_sigma"),
                          ({"depth_noise_px": 0}, "depth_noise_px")]:
        with pytest.raises(ValueError, match=match):
            cv.box_stability(*args, **kwargs)
