"""Relative pose estimation (SPEC §5): synthetic matches with a known pose, failure paths,
and the paper mode against a direct transcription of the authors' released function."""
import cv2
import numpy as np
import pytest

from rubik_dataset import estimate_relative_pose
from rubik_dataset.evaluation.metrics import pose_errors
from rubik_dataset.evaluation.pose import PoseFailure, PoseResult
from rubik_dataset.testing import random_problem, relative_motion


def _errors(res, T):
    rot, _, ang = pose_errors(res.R, res.t, T)
    return float(rot), float(ang)


@pytest.mark.parametrize("mode", ["paper", "normalized", "pixel"])
def test_exact_matches_give_the_pose(mode):
    p = random_problem(300, seed=3)  # K1 != K2
    res = estimate_relative_pose(p.kpts1, p.kpts2, p.K1, p.K2, mode=mode)
    assert isinstance(res, PoseResult) and res
    rot, ang = _errors(res, p.T)
    assert rot < 0.02 and ang < 0.05
    assert np.isclose(np.linalg.norm(res.t), 1.0)
    # direction convention: t points like cam2_from_cam1's translation (not its negative)
    assert res.t @ p.T[:3, 3] > 0
    assert res.inliers.dtype == bool and res.inliers.shape == (300,) and res.n_inliers >= 290


@pytest.mark.parametrize("mode", ["paper", "pixel"])
def test_noise_and_outliers(mode):
    p = random_problem(500, noise_px=0.5, outliers=0.25, seed=5)
    res = estimate_relative_pose(p.kpts1, p.kpts2, p.K1, p.K2, mode=mode)
    rot, ang = _errors(res, p.T)
    assert rot < 0.5 and ang < 3.0
    # the kept inliers are mostly true matches
    assert (res.inliers & p.is_outlier).sum() < 0.05 * res.n_inliers


def test_failure_paths():
    p = random_problem(50, seed=0)
    few = estimate_relative_pose(p.kpts1[:4], p.kpts2[:4], p.K1, p.K2)
    assert isinstance(few, PoseFailure) and not few and "at least 5" in few.reason
    assert not hasattr(few, "R") and few.n_inliers == 0
    empty = estimate_relative_pose(np.zeros((0, 2)), np.zeros((0, 2)), p.K1, p.K2)
    assert not empty
    # NaN rows are dropped before OpenCV and come back as non-inliers
    k1 = p.kpts1.copy()
    k1[:46] = np.nan
    assert not estimate_relative_pose(k1, p.kpts2, p.K1, p.K2)
    k1 = p.kpts1.copy()
    k1[0] = np.nan
    res = estimate_relative_pose(k1, p.kpts2, p.K1, p.K2)
    assert res and not res.inliers[0]
    # degenerate: all matches identical
    same = np.repeat(p.kpts1[:1], 20, 0)
    assert not estimate_relative_pose(same, same, p.K1, p.K2)
    with pytest.raises(ValueError, match="same length"):
        estimate_relative_pose(p.kpts1, p.kpts2[:-1], p.K1, p.K2)
    with pytest.raises(ValueError, match="mode"):
        estimate_relative_pose(p.kpts1, p.kpts2, p.K1, p.K2, mode="ransac")
    with pytest.raises(ValueError, match="N×2"):
        estimate_relative_pose(p.kpts1[:, :1], p.kpts2[:, :1], p.K1, p.K2)


def test_pure_rotation_does_not_crash():
    T = relative_motion(yaw_deg=10, t=(0.0, 0.0, 0.0))
    T[:3, 3] = 0
    p = random_problem(200, seed=1, T=T)
    res = estimate_relative_pose(p.kpts1, p.kpts2, p.K1, p.K2, mode="pixel")
    # t is undefined; whatever comes back must be a valid object, and R should be close
    if res:
        assert np.isfinite(res.R).all() and np.isclose(np.linalg.norm(res.t), 1)


def _authors_estimate_pose(kpts0, kpts1, K0, K1, thresh, conf=0.99999):
    """The authors' estimate_pose_essential (RUBIK eval.py), transcribed."""
    if len(kpts0) < 5:
        return None
    kpts0 = (kpts0 - K0[[0, 1], [2, 2]][None]) / K0[[0, 1], [0, 1]][None]
    kpts1 = (kpts1 - K1[[0, 1], [2, 2]][None]) / K1[[0, 1], [0, 1]][None]
    ransac_thr = thresh / np.mean([K0[0, 0], K1[1, 1], K0[0, 0], K1[1, 1]])
    E, mask = cv2.findEssentialMat(kpts0, kpts1, np.eye(3), threshold=ransac_thr, prob=conf, method=cv2.USAC_MAGSAC)
    if E is None:
        return None
    best_num_inliers = 0
    ret = None
    for _E in np.split(E, len(E) / 3):
        n, R, t, _ = cv2.recoverPose(_E, kpts0, kpts1, np.eye(3), 1e9, mask=mask)
        if n > best_num_inliers:
            ret = (R, t[:, 0], mask.ravel() > 0)
            best_num_inliers = n
    return ret


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_paper_mode_matches_the_authors_code(seed):
    p = random_problem(300, noise_px=1.0, outliers=0.3, seed=seed)
    R, t, inl = _authors_estimate_pose(p.kpts1, p.kpts2, p.K1, p.K2, 0.5)
    res = estimate_relative_pose(p.kpts1, p.kpts2, p.K1, p.K2, mode="paper")
    np.testing.assert_allclose(res.R, R, atol=1e-12)
    np.testing.assert_allclose(res.t, t / np.linalg.norm(t), atol=1e-12)
    np.testing.assert_array_equal(res.inliers, inl)


def test_pixel_mode_is_at_least_as_accurate_on_average():
    errs = {"paper": [], "pixel": []}
    for seed in range(6):
        p = random_problem(300, noise_px=1.0, outliers=0.3, seed=100 + seed)
        for mode in errs:
            errs[mode].append(max(_errors(estimate_relative_pose(p.kpts1, p.kpts2, p.K1, p.K2, mode=mode), p.T)))
    assert np.median(errs["pixel"]) <= np.median(errs["paper"]) * 1.1


def _authors_estimate_pose_fundamental(kpts0, kpts1, K0, K1, thresh, conf=0.99999):
    """The authors' estimate_pose_fundamental (RUBIK eval.py), transcribed."""
    if len(kpts0) < 7:
        return None
    F, mask = cv2.findFundamentalMat(kpts0, kpts1, ransacReprojThreshold=thresh, confidence=conf,
                                     method=cv2.USAC_MAGSAC)
    if F is None:
        return None
    E = K1.T @ F @ K0
    best_num_inliers = 0
    ret = None
    for _E in np.split(E, len(E) / 3):
        n, R, t, _ = cv2.recoverPose(_E, kpts0, kpts1, np.eye(3), 1e9, mask=mask)
        if n > best_num_inliers:
            ret = (R, t[:, 0], mask.ravel() > 0)
            best_num_inliers = n
    return ret


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fundamental_mode_matches_the_authors_code(seed):
    p = random_problem(400, noise_px=1.0, outliers=0.3, seed=seed)
    R, t, inl = _authors_estimate_pose_fundamental(p.kpts1, p.kpts2, p.K1, p.K2, 0.5)
    res = estimate_relative_pose(p.kpts1, p.kpts2, p.K1, p.K2, mode="fundamental")
    np.testing.assert_allclose(res.R, R, atol=1e-12)
    np.testing.assert_allclose(res.t, t / np.linalg.norm(t), atol=1e-12)
    np.testing.assert_array_equal(res.inliers, inl)
    rot, ang = _errors(res, p.T)
    assert rot < 0.5 and ang < 3.0
    assert not estimate_relative_pose(p.kpts1[:6], p.kpts2[:6], p.K1, p.K2, mode="fundamental")


def test_recover_pose_is_opencvs():
    """The vectorised recoverPose gives OpenCV's count, R, t and mask, in every way the modes call it."""
    from rubik_dataset.evaluation.pose import normalize_points, recover_pose
    from rubik_dataset.testing import street_problem

    rng = np.random.default_rng(0)
    calls = 0
    for k in range(16):
        T = relative_motion(rng.uniform(-20, 20), (rng.uniform(-2, 2), rng.uniform(-0.2, 0.2), rng.uniform(0.3, 8)))
        make = random_problem if k % 2 else street_problem
        p = make(600, noise_px=float(rng.choice([0.0, 1.0, 2.0])), outliers=float(rng.choice([0.0, 0.3])), seed=k, T=T)
        n1, n2 = normalize_points(p.kpts1, p.K1), normalize_points(p.kpts2, p.K2)
        E, mask = cv2.findEssentialMat(n1, n2, np.eye(3), method=cv2.USAC_MAGSAC, prob=0.99999,
                                       threshold=0.5 / p.K1[0, 0])
        f = p.K1[0, 0]
        for Ek in np.split(E, E.shape[0] // 3):
            for a, b, cam in ((n1, n2, np.eye(3)), (n1 * f, n2 * f, np.diag([f, f, 1.0])),
                              (p.kpts1, p.kpts2, np.eye(3))):  # normalised, pixel mode, the authors' F mode
                n_cv, R_cv, t_cv, m_cv = cv2.recoverPose(Ek, a, b, cam, mask=mask.copy())
                n, R, t, m = recover_pose(Ek, a, b, cam, mask)
                assert n == n_cv and np.array_equal(R, R_cv) and np.array_equal(t, t_cv)
                np.testing.assert_array_equal(m, m_cv.ravel() > 0)
                calls += 1
    assert calls >= 48


def test_pose_and_scale_apply_the_package_input_rules():
    """estimate_relative_pose and recover_metric_scale check K, R and t with geometry's rules
    (the ones co-visibility applies): a transposed or scaled K, a reflection, a zero direction."""
    from rubik_dataset.evaluation.scale import recover_metric_scale

    K = np.array([[300.0, 0, 200], [0, 300, 112], [0, 0, 1]])
    pts = np.random.default_rng(0).uniform(0, 200, (20, 2))
    for bad, what in ((K.T, "bottom row"), (2 * K, "scaled K"), (np.diag([-300.0, 300, 1]), "positive")):
        with pytest.raises(ValueError, match=what):
            estimate_relative_pose(pts, pts + 1, bad, K)
        with pytest.raises(ValueError, match=what):
            recover_metric_scale(pts, pts, np.ones((50, 50)), np.ones((50, 50)), K, bad, np.eye(3), [1, 0, 0])
    with pytest.raises(ValueError, match="not a rotation"):
        recover_metric_scale(pts, pts, np.ones((50, 50)), np.ones((50, 50)), K, K, np.diag([1.0, 1, -1]), [1, 0, 0])
    with pytest.raises(ValueError, match="non-zero translation"):
        recover_metric_scale(pts, pts, np.ones((50, 50)), np.ones((50, 50)), K, K, np.eye(3), [0, 0, 0])
