"""The embedded world: exact depth/normals, the planar-vs-true pose design, determinism."""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from rubik_dataset import geometry as G
from rubik_dataset.conventions import CAMERA_CHANNELS
from rubik_dataset.testing import TEST_PRESET
from rubik_dataset.world import camera as CAM
from rubik_dataset.world import noise, plan, rig, synth, tables
from rubik_dataset.world import raycast as RC
from rubik_dataset.world import render as Rd
from rubik_dataset.world import scene as W
from rubik_dataset.world import traffic as TR

SIZE = (96, 54)


@pytest.fixture(scope="module")
def world():
    return W.make_world(0)


def _camera(world, channel, s, size=SIZE):
    xy, yaw = world.route.pose(np.array([s]))
    T = G.invert_pose(W.ego_on_terrain(world.terrain, xy, yaw)[0] @ rig.ego_from_camera(channel))
    return rig.intrinsics(channel, *size), T


def test_terrain_has_zero_mean_and_no_grade_along_route(world):
    s = np.linspace(0, world.route.length, 500)
    xy, _ = world.route.pose(s)
    h = world.terrain.height(xy[:, 0], xy[:, 1])
    A = np.stack([np.ones(len(h)), xy[:, 0], xy[:, 1]], -1)
    c = np.linalg.lstsq(A, h, rcond=None)[0]
    assert abs(h.mean()) < 2e-3 and np.abs(c[1:]).max() < 1e-5  # the mean plane is z = 0
    assert 0.05 < np.abs(h).max() < 0.25                           # but it is bumpy
    gx, gy = world.terrain.gradient(xy[:, 0], xy[:, 1])
    slope = np.degrees(np.arctan(np.hypot(gx, gy)))
    assert 0.3 < slope.max() < 2.5


def test_true_ego_differs_from_planar_by_terrain_height_and_tilt(world):
    s = np.linspace(0, world.route.length, 50)
    xy, yaw = world.route.pose(s)
    true, planar = W.ego_on_terrain(world.terrain, xy, yaw), W.planar_ego(xy, yaw)
    G.check_rigid(true)
    corr = G.invert_pose(planar) @ true  # planar_from_true
    assert np.allclose(corr[:, :2, 3], 0, atol=1e-12)                   # same x, y
    assert np.allclose(corr[:, 2, 3], true[:, 2, 3])                      # height = terrain under the car
    assert np.allclose(corr[:, 1, 0], 0, atol=1e-12)                      # no yaw: x axis stays in the x-z plane
    h_rear = world.terrain.height(xy[:, 0], xy[:, 1])
    assert np.abs(corr[:, 2, 3] - h_rear).max() < 0.1
    tilt = G.rotation_error_deg(np.eye(3), corr[:, :3, :3])
    assert tilt.max() > 0.1 and tilt.max() < 2.5 and abs(np.median(corr[:, 2, 3])) < 0.1


def test_depth_and_normals_match_the_analytic_surfaces(world):
    K, T = _camera(world, "CAM_FRONT_LEFT", world.route.corner_s[0] - 5)
    r = Rd.render_camera(world, K, T, SIZE[1], SIZE[0])
    assert r.rgb.shape == (SIZE[1], SIZE[0], 3) and r.rgb.dtype == np.uint8 and r.rgb.std() > 20
    o, d, dc = Rd.camera_rays(K, T, SIZE[1], SIZE[0])
    hit = RC.intersect(world, o, d)  # no culling: the culled render must agree with it
    assert np.allclose(r.depth.reshape(-1), (hit.t * dc[:, 2]).float().numpy(), rtol=1e-6)
    sky = ~np.isfinite(r.depth)
    assert 0.01 < sky.mean() < 0.6 and (r.normals[sky] == 0).all()
    X = G.backproject(np.where(sky, 0, r.depth).astype(np.float64), K)   # camera frame
    Xw = G.transform_points(G.invert_pose(T), X).reshape(-1, 3)
    mat = hit.mat.numpy()
    ground = mat == W.MAT_GROUND
    assert ground.mean() > 0.2
    # ground points lie on the height field, with its analytic normal
    h = world.terrain.height(Xw[ground, 0], Xw[ground, 1])
    assert np.abs(Xw[ground, 2] - h).max() < 1e-3
    n_world = world.terrain.normal(Xw[ground, 0], Xw[ground, 1])
    n_cam = n_world @ T[:3, :3].T
    assert np.abs(r.normals.reshape(-1, 3)[ground] - n_cam).max() < 1e-4
    # every normal is unit and faces its camera (N · X < 0)
    valid = ~sky.reshape(-1)
    N = r.normals.reshape(-1, 3)[valid]
    assert np.allclose(np.linalg.norm(N, axis=-1), 1, atol=1e-5)
    assert ((N * X.reshape(-1, 3)[valid]).sum(-1) < 0).all()
    # facade points lie on a face of their building, and the normal is that face's axis
    fac = np.nonzero(mat == W.MAT_FACADE)[0]
    assert len(fac) > 50
    P = Xw[fac]
    lo, hi = world.prims.box_lo, world.prims.box_hi
    inside = ((P[:, None] >= lo[None] - 1e-3) & (P[:, None] <= hi[None] + 1e-3)).all(-1)
    on_face = (np.minimum(np.abs(P[:, None] - lo[None]), np.abs(P[:, None] - hi[None])) < 1e-3).any(-1)
    assert (inside & on_face).any(-1).all()
    nf = r.normals.reshape(-1, 3)[fac] @ T[:3, :3]  # back to world
    assert np.allclose(np.sort(np.abs(nf), -1), [0, 0, 1], atol=1e-5)


def test_depth_reprojects_consistently_between_cameras(world):
    """Depth of one camera, moved into another with the true poses, matches that camera's depth."""
    s0 = world.route.corner_s[0] - 8
    K1, T1 = _camera(world, "CAM_FRONT", s0)
    K2, T2 = _camera(world, "CAM_FRONT", s0 + 2.0)
    r1 = Rd.render_camera(world, K1, T1, SIZE[1], SIZE[0])
    r2 = Rd.render_camera(world, K2, T2, SIZE[1], SIZE[0])
    rel = G.relative_pose(T1, T2)
    X1 = G.backproject(np.where(np.isfinite(r1.depth), r1.depth, 0).astype(np.float64), K1)
    X2 = G.transform_points(rel, X1)
    uv, z = G.project(X2, K2)
    ok = np.isfinite(r1.depth) & (z > 0)
    u, v = uv[..., 0], uv[..., 1]
    ok &= (u >= 0) & (u < SIZE[0] - 1) & (v >= 0) & (v < SIZE[1] - 1)
    u0, v0 = np.floor(np.where(ok, u, 0)).astype(int), np.floor(np.where(ok, v, 0)).astype(int)
    taps = np.stack([r2.depth[v0, u0], r2.depth[v0, u0 + 1], r2.depth[v0 + 1, u0], r2.depth[v0 + 1, u0 + 1]], -1)
    # inverse depth is affine in the pixel coordinates on a plane: interpolate it where all 4 taps
    # lie on one smooth surface
    inv = 1.0 / np.where(np.isfinite(taps), taps, 1)
    affine = np.abs(inv[..., 0] + inv[..., 3] - inv[..., 1] - inv[..., 2]) < 1e-3 * inv[..., 0]
    ok &= np.isfinite(taps).all(-1) & affine
    a, b = u - u0, v - v0
    w = np.stack([(1 - a) * (1 - b), a * (1 - b), (1 - a) * b, a * b], -1)
    d2 = 1.0 / (w * inv).sum(-1)
    rel_err = np.abs(d2[ok] - z[ok]) / z[ok]
    assert ok.mean() > 0.4
    # occluded points disagree (the other camera sees something nearer), every other one agrees
    assert np.median(rel_err) < 1e-3 and (rel_err < 0.01).mean() > 0.9


def test_rig_layout_and_intrinsics():
    yaws = {}
    for ch in CAMERA_CHANNELS:
        T = rig.ego_from_camera(ch)
        G.check_rigid(T)
        z = T[:3, 2]
        yaws[ch] = np.degrees(np.arctan2(z[1], z[0]))
        assert -0.03 < z[2] < 0  # level, slightly down
        assert 1.4 < T[2, 3] < 1.7
    assert abs(yaws["CAM_FRONT"]) < 1 and abs(abs(yaws["CAM_BACK"]) - 180) < 1
    assert yaws["CAM_FRONT_LEFT"] > 40 and yaws["CAM_FRONT_RIGHT"] < -40
    K = rig.intrinsics("CAM_FRONT", 320, 180)
    Kb = rig.intrinsics("CAM_BACK", 320, 180)
    fov = lambda k: 2 * np.degrees(np.arctan(160 / k[0, 0]))  # noqa: E731
    assert abs(fov(K) - 70) < 0.5 and abs(fov(Kb) - 110) < 0.5
    assert np.allclose(rig.intrinsics("CAM_FRONT", 1600, 900)[0, 2], 816.3)


def test_test_preset_plan_covers_a_turn():
    p = plan.plan_scene(0, **{k: TEST_PRESET[k] for k in ("seed", "duration")}, fps=12, keyframe_hz=2)
    assert len(p.frames) == 25 * 6 and len(p.sample_times) == 5
    key = [f for f in p.frames if f.is_key_frame]
    assert len(key) == 5 * 6 and all(f.filename.startswith("samples/") for f in key)
    yaw = [np.arctan2(f.world_from_ego_planar[1, 0], f.world_from_ego_planar[0, 0]) for f in p.frames
           if f.channel == "CAM_FRONT"]
    assert abs(np.degrees(np.angle(np.exp(1j * (yaw[-1] - yaw[0]))))) > 30  # the car turns
    assert set(np.diff(sorted({f.timestamp for f in p.frames if f.channel == 'CAM_BACK'}))) <= {83333, 83334}
    # the ground is levelled under the driven frames: no mean height, no mean tilt in the world frame
    E = np.array([f.world_from_ego_true for f in p.frames])
    P = np.array([f.world_from_ego_planar for f in p.frames])
    assert abs(E[:, 2, 3].mean()) < 1e-3 and np.abs(E[:, 2, 3]).max() > 0.01
    Rw = np.einsum("nij,nkj->nik", E[:, :3, :3], P[:, :3, :3])  # world-frame tilt of each frame
    U, _, Vt = np.linalg.svd(Rw.mean(0))
    assert G.rotation_error_deg(np.eye(3), U @ Vt) < 0.05
    assert G.rotation_error_deg(np.eye(3), Rw).max() > 0.5  # while each frame is tilted


def _digest(root: Path) -> str:
    h = hashlib.sha1()
    for p in sorted(root.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def test_synth_tree_layout_truth_and_determinism(tmp_path):
    kw = dict(scenes=1, seed=3, width=32, height=18, duration=0.5, progress=False)
    a = synth.main(tmp_path / "a", **kw)
    b = synth.main(tmp_path / "b", **kw, workers=2)  # same bytes whatever the parallelism
    assert _digest(a) == _digest(b)
    assert _digest(a) != _digest(synth.main(tmp_path / "c", **{**kw, "seed": 4}))
    rows = pq.read_table(a / "truth" / "cameras.parquet").to_pylist()
    sd = json.loads((a / "v1.0-synth" / "sample_data.json").read_text())
    assert sorted(r["filename"] for r in rows) == sorted(s["filename"] for s in sd)
    assert len(rows) == 7 * 6 and sum(s["is_key_frame"] for s in sd) == 2 * 6
    for r in rows[:6]:
        assert (a / r["filename"]).is_file() and r["filename"].split("/")[-1].split("__")[1] == r["channel"]
        depth = np.load(a / "truth" / r["depth"])
        normals = np.load(a / "truth" / r["normals"])
        assert depth.dtype == np.float32 and depth.shape == (18, 32) and np.isinf(depth).any()
        assert normals.dtype == np.float32 and normals.shape == (18, 32, 3)
        G.check_rigid(np.array(r["cam_from_world"]))
    for name in tables.TABLES:
        assert isinstance(json.loads((a / "v1.0-synth" / f"{name}.json").read_text()), list)
    ego = json.loads((a / "v1.0-synth" / "ego_pose.json").read_text())
    assert all(e["translation"][2] == 0.0 and e["rotation"][1] == 0.0 == e["rotation"][2] for e in ego)
    # resume: a finished scene is not re-rendered (its images keep their mtime)
    jpg = a / rows[0]["filename"]
    before = jpg.stat().st_mtime_ns
    synth.main(a, **kw)
    assert jpg.stat().st_mtime_ns == before


def test_synth_rejects_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="scenes"):
        synth.main(tmp_path, scenes=0)
    with pytest.raises(ValueError, match="duration"):
        synth.main(tmp_path, scenes=1, duration=500.0, width=32, height=18)
    with pytest.raises(ValueError, match="keyframe_hz"):
        plan.plan_scene(0, 0, 1.0, 12, 5.0)


def test_noise_is_deterministic_and_band_limited():
    x = torch.linspace(0, 50, 2000)
    y = torch.zeros_like(x)
    fine = torch.full_like(x, 1e-3)
    coarse = torch.full_like(x, 10.0)
    n = noise.fbm(x, y, 5, 1.0, 5, fine)
    assert torch.equal(n, noise.fbm(x, y, 5, 1.0, 5, fine)) and n.std() > 0.1
    assert noise.fbm(x, y, 5, 1.0, 5, coarse).abs().max() == 0  # all octaves under 2 px footprint fade out


# --------------------------------------------------------------------------- the realism features
@pytest.fixture(scope="module")
def long_plan():
    """A scene window long enough to reach back into the stop at the first intersection."""
    return plan.plan_scene(0, 0, 8.0, 12, 2.0)


def test_the_ego_stops_and_starts(long_plan):
    front = [f for f in long_plan.frames if f.channel == "CAM_FRONT"]
    xy = np.array([f.world_from_ego_planar[:2, 3] for f in front])
    step = np.linalg.norm(np.diff(xy, axis=0), axis=-1)
    stopped = step < 1e-6
    assert stopped.sum() >= 12            # at least a second at rest (12 Hz): zero-baseline pairs exist
    assert step.max() > 0.3               # and it drives before and after (> 3.6 m/s)
    # one stop, contiguous: rest, then it drives off through the turn
    runs = np.flatnonzero(np.diff(stopped.astype(int)))
    assert len(runs) <= 2 and not stopped[-1]
    # the kinematics: s(t) is continuous and never goes backwards
    d = long_plan.drive
    t = np.linspace(-10, 20, 3001)
    s = d.s(t)
    assert (np.diff(s) >= -1e-12).all() and np.abs(np.diff(s)).max() < d.speed * 0.011
    assert abs(float(d.s(np.array([d.time_at(d.s_stop + 7.0)]))[0]) - (d.s_stop + 7.0)) < 1e-9
    assert "wait at intersection" in long_plan.description
    # the true 6-DoF poses of the stopped frames are identical too (the car rests on the terrain)
    E = np.array([f.world_from_ego_true for f in front])[:-1][stopped]
    assert np.abs(E - E[0]).max() < 1e-9


def _mover_in_view(p):
    """A frame, a moving vehicle and its box at that frame's time, with the vehicle in the camera's view."""
    for f in p.frames[::6]:
        T = G.invert_pose(f.world_from_ego_true @ rig.ego_from_camera(f.channel))
        boxes = p.world.traffic.boxes(f.timestamp, p.world.terrain)
        for lo, hi, mat, seed in boxes:
            c = (np.asarray(lo) + np.asarray(hi)) / 2
            Xc = G.transform_points(T, c[None])[0]
            if 6.0 < Xc[2] < 25.0 and abs(Xc[0]) < 0.4 * Xc[2] and mat == W.MAT_CAR:
                return f, T, seed
    raise AssertionError("no moving vehicle in front of any camera")


def test_moving_vehicles_are_in_each_frames_exact_depth(long_plan):
    p = long_plan
    assert len(p.world.traffic.movers) >= 5
    f, T, seed = _mover_in_view(p)
    K = rig.intrinsics(f.channel, *SIZE)
    at = Rd.render_camera(p.world, K, T, SIZE[1], SIZE[0], time_us=f.timestamp)
    static = Rd.render_camera(p.world, K, T, SIZE[1], SIZE[0])           # the static world: no traffic
    later = Rd.render_camera(p.world, K, T, SIZE[1], SIZE[0], time_us=f.timestamp + 600_000)
    scene_t = TR.world_at(p.world, f.timestamp)
    o, d, dc = Rd.camera_rays(K, T, SIZE[1], SIZE[0])
    hit = RC.intersect(scene_t, o, d)
    on_car = (hit.seed.numpy() == seed).reshape(SIZE[1], SIZE[0])
    assert on_car.sum() >= 10
    assert np.allclose(at.depth, (hit.t * dc[:, 2]).float().numpy().reshape(at.depth.shape), rtol=1e-6)
    # the vehicle is in this frame's depth, not in the static world's, and has moved 0.6 s later
    assert (at.depth[on_car] < static.depth[on_car] - 0.5).mean() > 0.9
    assert (np.abs(later.depth[on_car] - at.depth[on_car]) > 0.05).mean() > 0.5
    # exact: its pixels lie on a face of its box at that time, normals unit and facing the camera
    X = G.backproject(np.where(on_car, at.depth, 0).astype(np.float64), K)
    Xw = G.transform_points(G.invert_pose(T), X)[on_car]
    lo, hi = scene_t.prims.box_lo, scene_t.prims.box_hi
    mine = scene_t.prims.box_seed == seed
    lo, hi = lo[mine], hi[mine]
    inside = ((Xw[:, None] >= lo[None] - 1e-3) & (Xw[:, None] <= hi[None] + 1e-3)).all(-1)
    on_face = (np.minimum(np.abs(Xw[:, None] - lo[None]), np.abs(Xw[:, None] - hi[None])) < 1e-3).any(-1)
    assert (inside & on_face).any(-1).all()
    N = at.normals[on_car]
    assert np.allclose(np.linalg.norm(N, axis=-1), 1, atol=1e-5) and ((N * X[on_car]).sum(-1) < 0).all()


def test_traffic_keeps_clear_of_the_ego(long_plan):
    p = long_plan
    for f in p.frames[::3]:
        ego = f.world_from_ego_true[:2, 3]
        for lo, hi, _, _ in p.world.traffic.boxes(f.timestamp, p.world.terrain):
            gap = np.maximum(np.maximum(np.asarray(lo[:2]) - ego, ego - np.asarray(hi[:2])), 0)
            assert np.linalg.norm(gap) > 0.5  # no camera inside a vehicle


def test_exposure_and_white_balance_differ_per_camera():
    responses = {ch: CAM.camera_response(7, ch, 1_000_000) for ch in CAMERA_CHANNELS}
    assert len({r.ev for r in responses.values()}) == 6 and len({r.white_balance for r in responses.values()}) == 6
    assert CAM.camera_response(7, "CAM_FRONT", 5).ev == responses["CAM_FRONT"].ev       # fixed per camera and scene
    assert CAM.camera_response(8, "CAM_FRONT", 5).ev != responses["CAM_FRONT"].ev       # but not across scenes
    rad = torch.rand(SIZE[0] * SIZE[1], 3, generator=torch.Generator().manual_seed(0)) * 0.4
    K = rig.intrinsics("CAM_FRONT", *SIZE)
    imgs = {ch: CAM.develop(rad, r, K, SIZE[1], SIZE[0]) for ch, r in responses.items()}
    means = np.array([im.reshape(-1, 3).mean(0) for im in imgs.values()])
    assert np.ptp(means.mean(1)) > 5                       # brightness differs between cameras
    assert np.ptp(means[:, 0] / means[:, 2]) > 0.05        # and so does the colour balance
    again = CAM.develop(rad, responses["CAM_BACK"], K, SIZE[1], SIZE[0])
    assert np.array_equal(again, imgs["CAM_BACK"])          # deterministic, noise included
    # metering: a darker scene is brightened towards the same key, not fully
    dark = CAM.develop(rad * 0.25, CAM.NEUTRAL, K, SIZE[1], SIZE[0]).mean()
    bright = CAM.develop(rad, CAM.NEUTRAL, K, SIZE[1], SIZE[0]).mean()
    assert dark < bright < dark * 1.6


def test_textures_have_energy_at_several_scales(world):
    """A street view at 480×270 (the CI size): many SIFT keypoints, and band-pass energy at
    every scale from 2 to 32 pixels (the old blotchy world had ~300 keypoints at this size)."""
    import cv2

    size = (480, 270)
    K, T = _camera(world, "CAM_FRONT_LEFT", world.route.corner_s[0] - 15, size)
    r = Rd.render_camera(world, K, T, size[1], size[0], response=CAM.camera_response(0, "CAM_FRONT_LEFT", 0))
    gray = cv2.cvtColor(r.rgb, cv2.COLOR_RGB2GRAY)
    n_kp = len(cv2.SIFT_create().detect(gray, None))
    assert n_kp > 400, n_kp
    g = gray.astype(np.float32)
    solid = np.isfinite(r.depth)
    bands = []
    for sigma in (1, 2, 4, 8, 16):
        dog = cv2.GaussianBlur(g, (0, 0), sigma) - cv2.GaussianBlur(g, (0, 0), 2 * sigma)
        bands.append(float(np.abs(dog[solid]).mean()))
    assert min(bands) > 1.0, bands  # grey levels of band-pass contrast at each octave


def test_motion_blur_changes_pixels_not_truth(long_plan):
    p = long_plan
    f = next(f for f in p.frames if f.channel == "CAM_FRONT_LEFT" and f.timestamp > p.sample_times[-1] - 500_000)
    cam = rig.ego_from_camera(f.channel)
    T = G.invert_pose(f.world_from_ego_true @ cam)
    assert np.allclose(G.invert_pose(p.ego_true_at(f.timestamp) @ cam), T)
    K = rig.intrinsics(f.channel, *SIZE)
    times = CAM.exposure_times(f.timestamp, 30.0, 3)
    assert times[1] == f.timestamp and times[2] - times[0] == 30_000
    blur = tuple((G.invert_pose(p.ego_true_at(t) @ cam), t) for t in times if t != f.timestamp)
    sharp = Rd.render_camera(p.world, K, T, SIZE[1], SIZE[0], time_us=f.timestamp)
    blurred = Rd.render_camera(p.world, K, T, SIZE[1], SIZE[0], time_us=f.timestamp, blur=blur)
    assert np.array_equal(sharp.depth, blurred.depth) and np.array_equal(sharp.normals, blurred.normals)
    assert np.abs(sharp.rgb.astype(int) - blurred.rgb).mean() > 0.5
