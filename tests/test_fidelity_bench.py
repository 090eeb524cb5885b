"""Smoke test of the fidelity benchmark's exact visibility on an analytic scene (no world, no build)."""
from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import numpy as np
import torch

_SPEC = importlib.util.spec_from_file_location(
    "bench_fidelity", Path(__file__).resolve().parents[1] / "benchmarks" / "bench_fidelity.py")
bench = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(bench)

W, H = 64, 36
K = np.array([[40.0, 0, (W - 1) / 2], [0, 40.0, (H - 1) / 2], [0, 0, 1]])


def _wall_points():
    """Camera 1 = world frame; the points of a wall z = 10 seen by its pixel centres."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3)
    return rays * 10.0


def _hits(c, dirs):
    """First hit along unit rays from c: the wall z = 10 and a screen z = 5 over x > 1.5."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t_wall = (10.0 - c[2]) / dirs[:, 2]
        t_scr = (5.0 - c[2]) / dirs[:, 2]
        x_scr = c[0] + t_scr * dirs[:, 0]
    t_wall = np.where(t_wall > 0, t_wall, np.inf)
    t_scr = np.where((t_scr > 0) & (x_scr > 1.5), t_scr, np.inf)
    return np.minimum(t_wall, t_scr)


def test_visible_from_matches_the_analytic_occlusion():
    X = _wall_points()
    X[5] = math.nan  # a sky pixel
    T2 = np.eye(4)
    T2[0, 3] = -1.0  # camera 2 centred at x = +1
    lab = bench.visible_from(None, X, K, T2, W, H, hit_fn=_hits)
    # camera 2 sees the wall point X through the screen plane at x = 1 + (X.x - 1) / 2: hidden iff X.x > 2
    u2 = K[0, 0] * (X[:, 0] - 1.0) / X[:, 2] + K[0, 2]
    v2 = K[1, 1] * X[:, 1] / X[:, 2] + K[1, 2]
    inside = (u2 >= 0) & (u2 <= W - 1) & (v2 >= 0) & (v2 <= H - 1)
    want = np.where(inside, np.where(X[:, 0] > 2.0, 1, 2), 0)
    want[5] = 3
    assert (lab == want).all()
    assert (lab == 1).sum() > 50 and (lab == 2).sum() > 500 and (lab == 0).sum() > 50


def test_exact_criteria_of_identical_and_moved_cameras():
    X = _wall_points()
    full = np.full((H, W), 2, np.uint8)
    assert bench.exact_criteria(X, X, full, full, np.eye(4), np.eye(4)) == (100.0, 1.0, 0.0)
    T2 = np.eye(4)
    T2[2, 3] = -5.0  # camera 2 five metres closer to the wall: distances 10 vs 5 on the axis
    half = full.copy()
    half[:, : W // 2] = 0
    ov, ratio, angle = bench.exact_criteria(X, X, half, half, np.eye(4), T2)
    assert ov == 50.0 and 1.3 < ratio < 2.0 and 0 < angle < 30
    assert bench.exact_criteria(X, X, 0 * full, 0 * full, np.eye(4), T2)[0] == 0.0


def test_iou():
    a = np.zeros((2, 2), bool)
    b = a.copy()
    b[0, 0] = True
    assert bench.iou(a, a, a, a) == 1.0
    assert bench.iou(b, a, b, b) == 0.5


def test_a_point_with_nothing_at_it_is_not_covisible():
    """Camera 2 finds no surface at X (the car X was on has moved by its timestamp; here: the
    wall is gone): X is not co-visible, as it is not when something stands before it."""
    X = _wall_points()
    gone = bench.visible_from(None, X, K, np.eye(4), W, H, hit_fn=lambda c, d: np.full(len(d), np.inf))
    assert set(np.unique(gone)) == {1}
    beyond = bench.visible_from(None, X, K, np.eye(4), W, H, hit_fn=lambda c, d: 1.1 * _hits(c, d))
    assert set(np.unique(beyond)) == {1}  # the first surface 10 % behind X: X is not there


def test_cast_reproduces_the_truth_depth_of_a_world_with_traffic(tmp_path):
    """The benchmark's exact cast, in each image's world at its timestamp (moving traffic
    included), gives the world's own truth depth: what `check_world` asserts before a run."""
    import pyarrow.parquet as pq

    from rubik_dataset.world import synth
    from rubik_dataset.world.plan import plan_scene

    root = synth.main(tmp_path / "w", scenes=1, seed=0, width=96, height=54, duration=0.5, workers=1,
                      progress=False)
    truth = {r["filename"]: r for r in pq.read_table(root / "truth" / "cameras.parquet").to_pylist()}
    plan = plan_scene(0, 0, 0.5, 12, 2.0)
    assert plan.world.traffic is not None and plan.world.traffic.movers
    assert bench.check_world(root, {plan.name: plan.world}, truth) < 1e-6
    empty = bench.cast(plan.world, np.zeros(3), torch.zeros((0, 3), dtype=torch.float64), K, np.eye(4),
                       np.zeros((0, 2)))
    assert empty.t.shape == (0,) and empty.size.shape == (0, 3)
