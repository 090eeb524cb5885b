"""Geometry helpers (SPEC §1) and normals_from_depth."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from rubik_dataset import geometry as g

K = np.array([[60.0, 0, 31.5], [0, 55.0, 23.5], [0, 0, 1]])
H, W = 48, 64


def plane_depth(n, d):
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    r = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    return d / (r @ n)


def test_backproject_project_round_trip_and_pixel_centre_convention():
    D = np.full((H, W), 4.0)
    X = g.backproject(D, K)
    assert X.shape == (H, W, 3)
    np.testing.assert_allclose(X[23, 31], [-0.5 * 4 / 60, -0.5 * 4 / 55, 4.0])  # (31, 23) is half a pixel off centre
    uv, z = g.project(X, K[None, None])
    np.testing.assert_allclose(uv, g.pixel_grid(H, W, dtype=torch.float64).numpy(), atol=1e-12)
    np.testing.assert_allclose(z, 4.0)


def test_rescale_intrinsics_spec_formula():
    K2 = g.rescale_intrinsics(K, 0.5, 0.25)
    assert K2[0, 0] == 30.0 and K2[1, 1] == 55.0 / 4
    assert K2[0, 2] == 0.5 * (31.5 + 0.5) - 0.5 and K2[1, 2] == 0.25 * (23.5 + 0.5) - 0.5
    np.testing.assert_allclose(g.resize_intrinsics(K, (64, 48), (32, 12)), K2)
    # a pixel centre maps to the same scene ray before and after resizing
    uv = np.array([[10.0, 7.0]])
    uv2 = g.scale_pixels(uv, 0.5, 0.25)
    ray = np.linalg.inv(K) @ [10.0, 7.0, 1.0]
    ray2 = np.linalg.inv(K2) @ [uv2[0, 0], uv2[0, 1], 1.0]
    np.testing.assert_allclose(ray, ray2, atol=1e-12)


def test_relative_pose_and_inverse():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(2, 4))
    R = g.quaternion_to_matrix(q)
    T1 = g.make_pose(R[0], rng.normal(size=3))
    T2 = g.make_pose(R[1], rng.normal(size=3))
    rel = g.relative_pose(T1, T2)
    np.testing.assert_allclose(rel, T2 @ np.linalg.inv(T1), atol=1e-12)
    np.testing.assert_allclose(g.invert_pose(rel) @ rel, np.eye(4), atol=1e-12)
    Xw = rng.normal(size=(5, 3))
    X1 = g.transform_points(T1, Xw)
    np.testing.assert_allclose(g.transform_points(rel, X1), g.transform_points(T2, Xw), atol=1e-12)
    np.testing.assert_allclose(g.transform_points(T1, g.camera_center(T1)[None]), 0, atol=1e-12)
    np.testing.assert_allclose(np.abs(g.matrix_to_quaternion(R)), np.abs(q / np.linalg.norm(q, axis=1, keepdims=True)),
                               atol=1e-12)
    assert g.rotation_error_deg(R[0], R[0]) == pytest.approx(0.0, abs=1e-6)


def test_check_rigid_and_intrinsics():
    g.check_rigid(np.eye(4), "pose")
    with pytest.raises(ValueError, match="pose: rotation part"):
        g.check_rigid(np.diag([1.0, 1.0, -1.0, 1.0]), "pose")  # a reflection
    with pytest.raises(ValueError, match="last row"):
        g.check_rigid(np.vstack([np.eye(4)[:3], [0, 0, 1, 1]]), "pose")
    with pytest.raises(ValueError, match="K: focal lengths"):
        g.check_intrinsics(np.diag([-1.0, 1.0, 1.0]), "K")
    with pytest.raises(ValueError, match="K: intrinsics contain non-finite"):
        g.check_intrinsics(np.full((3, 3), np.nan), "K")


@pytest.mark.parametrize("n", [[0.0, 0.0, 1.0], [0.3, -0.2, 1.0], [-0.5, 0.4, 0.8]])
def test_normals_of_a_plane(n):
    n = np.asarray(n) / np.linalg.norm(n)
    D = plane_depth(n, 5.0)
    N = g.normals_from_depth(D, K)
    assert N.shape == (H, W, 3)
    np.testing.assert_allclose(N, np.broadcast_to(-n, N.shape), atol=1e-9)  # facing the camera (d > 0)
    X = g.backproject(D, K)
    assert ((N * X).sum(-1) < 0).all()


def test_normals_at_depth_edges_and_invalid_pixels():
    # left half: a wall at z = 5; right half: a tilted plane far behind; a sky row; one NaN pixel
    D = plane_depth(np.array([0.0, 0.0, 1.0]), 5.0)
    n_far = np.array([0.4, 0.0, 1.0]) / np.linalg.norm([0.4, 0.0, 1.0])
    far = plane_depth(n_far, 20.0)
    D[:, 32:] = far[:, 32:]
    D[0] = np.inf
    D[10, 10] = np.nan
    N = g.normals_from_depth(D.astype(np.float32), K.astype(np.float32))
    assert N.dtype == np.float32 and np.isfinite(N).all()
    # pixels right next to the step keep the normal of their own surface (one-sided differences)
    np.testing.assert_allclose(N[2:-1, 31], np.broadcast_to([0.0, 0.0, -1.0], (H - 3, 3)), atol=1e-4)
    np.testing.assert_allclose(N[2:-1, 32], np.broadcast_to(-n_far, (H - 3, 3)), atol=1e-3)
    # invalid pixels get zeros; unit length everywhere else
    assert (N[0] == 0).all() and (N[10, 10] == 0).all()
    valid = np.isfinite(D) & (D > 0)
    np.testing.assert_allclose(np.linalg.norm(N[valid], axis=-1), 1.0, atol=1e-5)


def test_normals_batched_torch_matches_numpy():
    D = np.stack([plane_depth(np.array([0.1, 0.2, 1.0]), 5.0), plane_depth(np.array([0.0, -0.3, 1.0]), 8.0)])
    Nt = g.normals_from_depth(torch.from_numpy(D), torch.from_numpy(K))
    assert isinstance(Nt, torch.Tensor) and Nt.shape == (2, H, W, 3)
    np.testing.assert_allclose(Nt[1].numpy(), g.normals_from_depth(D[1], K), atol=1e-12)


def test_transform_points_broadcasts_batched_poses_over_points():
    import numpy as np

    from rubik_dataset.geometry import make_pose, quaternion_to_matrix, transform_points

    rng = np.random.default_rng(0)
    q = rng.normal(size=(4, 4))
    T = make_pose(quaternion_to_matrix(q), rng.normal(size=(4, 3)))  # (N, 4, 4)
    X = rng.normal(size=(4, 7, 3))                                   # (N, M, 3)
    Y = transform_points(T, X)
    expect = np.einsum("nij,nmj->nmi", T[:, :3, :3], X) + T[:, None, :3, 3]
    assert Y.shape == (4, 7, 3)
    np.testing.assert_allclose(Y, expect, atol=1e-12)
    # one pose applied to a map of points
    Ymap = transform_points(T[0], X.reshape(2, 14, 3))
    np.testing.assert_allclose(Ymap.reshape(4 * 7, 3)[:7], expect[0], atol=1e-12)
