"""The lift stage on the embedded world, against its true 6-DoF poses (truth/cameras.parquet)."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from rubik_dataset.builder import lift
from rubik_dataset.builder.nuscenes import NuScenesTree
from rubik_dataset.geometry import camera_center, relative_pose, rotation_error_deg


def _truth(world_root: Path) -> dict[str, np.ndarray]:
    t = pq.read_table(world_root / "truth" / "cameras.parquet", columns=["filename", "cam_from_world"]).to_pylist()
    return {r["filename"]: np.asarray(r["cam_from_world"], np.float64) for r in t}


def _scenes(lifted_dir: Path) -> list[str]:
    return lift.lifted_scene_names(lifted_dir)


def _errors(poses: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    rot = np.median(rotation_error_deg(poses[:, :3, :3], truth[:, :3, :3]))
    ctr = np.median(np.linalg.norm(camera_center(poses) - camera_center(truth), axis=-1))
    return float(rot), float(ctr)


def _relative_errors(poses: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """Median rotation (deg) / translation (m) errors of cam2_from_cam1 over all image pairs."""
    i, j = np.triu_indices(len(poses), 1)
    rel, gt = relative_pose(poses[i], poses[j]), relative_pose(truth[i], truth[j])
    rot = np.median(rotation_error_deg(rel[:, :3, :3], gt[:, :3, :3]))
    return float(rot), float(np.median(np.linalg.norm(rel[:, :3, 3] - gt[:, :3, 3], axis=-1)))


def test_lifted_poses_match_truth_and_beat_planar(world_root, lifted_dir):
    truth = _truth(world_root)
    tree = NuScenesTree(world_root)
    scenes = _scenes(lifted_dir)
    assert scenes, "the lift stage wrote no scene"
    for scene in scenes:
        stats, images = lift.load_lifted(lifted_dir, scene)
        assert stats["status"] == "ok", stats["reason"]
        assert stats["config_key"] == lift.LiftConfig().config_key
        assert stats["n_images"] == len(images) > 0
        assert stats["n_inliers"] == sum(im.inlier for im in images)
        assert stats["inlier_ratio"] >= 0.9 and stats["reproj_error_px"] < 1.5
        assert 0 < stats["scale"] < np.inf
        assert (lifted_dir / scene / "colmap" / "images.bin").is_file()
        planar = {im.filename: im for im in tree.camera_images(scene)}
        assert set(planar) == {im.filename for im in images}
        inl = [im for im in images if im.inlier]
        for im in inl:
            assert im.registered and im.cam_from_world is not None and im.planar_residual_m < 1.0
            assert np.allclose(im.K, planar[im.filename].K)
        lifted = np.stack([im.cam_from_world for im in inl])
        gt = np.stack([truth[im.filename] for im in inl])
        flat = np.stack([planar[im.filename].cam_from_world for im in inl])
        rot_l, ctr_l = _errors(lifted, gt)
        rot_p, ctr_p = _errors(flat, gt)
        rrot_l, rt_l = _relative_errors(lifted, gt)
        rrot_p, rt_p = _relative_errors(flat, gt)
        print(f"\n{scene}: {len(inl)}/{len(images)} inliers, scale {stats['scale']:.4f}, "
              f"reproj {stats['reproj_error_px']:.2f} px\n"
              f"  absolute: median rotation error lifted {rot_l:.3f}° vs planar {rot_p:.3f}°, "
              f"centre error lifted {ctr_l:.3f} m vs planar {ctr_p:.3f} m\n"
              f"  relative (all pairs): rotation lifted {rrot_l:.3f}° vs planar {rrot_p:.3f}°, "
              f"translation lifted {rt_l:.3f} m vs planar {rt_p:.3f} m")
        # clearly better than the planar poses (by terrain height, pitch, roll). Absolute rotation:
        # 0.23° measured on the CI world with its stop-and-go drive (10.7 m, a 69° turn) against
        # 0.11° on the earlier 16 m steady drive: a short drive pins the global tilt of the Sim(3)
        # less; relative poses, what labels use, stay at 0.04° (asserted below)
        assert rot_l < 0.3 and ctr_l < 0.1
        assert rot_l < rot_p / 2 and ctr_l < 0.75 * ctr_p
        assert rrot_l < 0.2 and rrot_l < rrot_p / 2.5 and rt_l < 0.1


def test_cache_is_reused(world_root, lifted_dir):
    scene = _scenes(lifted_dir)[0]
    stats_file = lifted_dir / scene / lift.STATS_FILE
    before = stats_file.stat().st_mtime_ns
    again = lift.main(world_root, lifted_dir, scenes=[scene], progress=False)
    assert again[scene] == json.loads(stats_file.read_text())
    assert stats_file.stat().st_mtime_ns == before


def _corrupted_copy(world_root: Path, dst: Path, n_bad: int, offset=(6.0, -4.0, 0.0)) -> set[str]:
    """A copy of the tree (images linked) with `n_bad` camera ego poses moved by `offset` metres.

    Returns the camera image filenames whose ego pose was moved."""
    dst.mkdir()
    for p in world_root.iterdir():
        if p.name.startswith("v1.0-"):
            shutil.copytree(p, dst / p.name)
            version = dst / p.name
        else:
            (dst / p.name).symlink_to(p.resolve())
    sd = json.loads((version / "sample_data.json").read_text())
    cams = sorted((r for r in sd if "/CAM_" in r["filename"]), key=lambda r: r["timestamp"])
    picks = [cams[int(k)] for k in np.linspace(len(cams) * 0.2, len(cams) * 0.8, n_bad)]
    tokens = {r["ego_pose_token"] for r in picks}
    ego = json.loads((version / "ego_pose.json").read_text())
    for e in ego:
        if e["token"] in tokens:
            e["translation"] = [float(a + b) for a, b in zip(e["translation"], offset)]
    (version / "ego_pose.json").write_text(json.dumps(ego))
    return {r["filename"] for r in sd if r["ego_pose_token"] in tokens and "/CAM_" in r["filename"]}


def test_corrupted_ego_poses_are_exactly_the_outliers(world_root, lifted_dir, tmp_path):
    """Ego poses moved by 7 m in a copy of the tree: the alignment of the scene's reconstruction
    to the corrupted planar poses flags exactly those images as outliers."""
    scene = _scenes(lifted_dir)[0]
    bad = _corrupted_copy(world_root, tmp_path / "corrupt", n_bad=3)
    images = NuScenesTree(tmp_path / "corrupt").camera_images(scene)
    a = lift.align_scene(images, _model(lifted_dir, scene))
    assert a.ok, a.stats["reason"]
    outliers = {im.filename for im, reg, inl in zip(images, a.registered, a.inlier) if reg and not inl}
    registered_bad = {im.filename for im, reg in zip(images, a.registered) if reg and im.filename in bad}
    assert len(registered_bad) >= 3
    assert outliers == registered_bad
    res = {im.filename: r for im, r in zip(images, a.residual_xy_m)}
    assert min(res[f] for f in registered_bad) > 3.0
    assert max(r for f, r in res.items() if f not in bad and np.isfinite(r)) < 0.5


def _model(lifted_dir: Path, scene: str) -> dict[str, np.ndarray]:
    """filename -> cam_from_model of the kept COLMAP model."""
    import pycolmap

    from rubik_dataset.builder.sfm import model_poses

    return model_poses(pycolmap.Reconstruction(lifted_dir / scene / "colmap"))


def test_low_inlier_ratio_is_rejected(world_root, lifted_dir):
    scene = _scenes(lifted_dir)[0]
    images = NuScenesTree(world_root).camera_images(scene)
    a = lift.align_scene(images, _model(lifted_dir, scene), lift.LiftConfig(min_inlier_ratio=1.01))
    assert not a.ok and "inlier ratio" in a.stats["reason"]
    assert all(T is None for T in a.cam_from_world) and not a.inlier.any()
    assert np.isfinite(a.residual_xy_m[a.registered]).all()  # kept as diagnostics


def test_rejected_scene_is_recorded(world_root, tmp_path):
    # more inliers than images: every scene is rejected before its SfM (cheap), and recorded
    conf = lift.LiftConfig.from_dict({"min_inliers": 100_000})
    out = lift.main(world_root, tmp_path / "lift", conf=conf, progress=False)
    assert out
    for scene, stats in out.items():
        assert stats["status"] == "rejected" and "fewer than 100000" in stats["reason"]
        saved, images = lift.load_lifted(tmp_path / "lift", scene)
        assert saved["reason"] == stats["reason"]
        assert not any(im.inlier for im in images)
        assert all(im.cam_from_world is None for im in images)


def test_config_and_errors(world_root, tmp_path):
    c = lift.LiftConfig.from_dict({"max_num_features": 256, "sim3": {"inlier_threshold_m": 0.5}, "num_threads": 1})
    assert c.sfm.max_num_features == 256 and c.sim3.inlier_threshold_m == 0.5
    assert c.config_key != lift.LiftConfig().config_key
    # threads do not change results, so they do not change the cache key
    assert lift.LiftConfig.from_dict({"num_threads": 1}).config_key == lift.LiftConfig().config_key
    with pytest.raises(ValueError, match="unknown lift option"):
        lift.LiftConfig.from_dict({"max_features": 3})
    with pytest.raises(Exception, match="not in"):
        lift.main(world_root, tmp_path / "x", scenes=["scene-does-not-exist"], progress=False)
    with pytest.raises(Exception, match="no lifting result"):
        lift.load_lifted(tmp_path / "x", "scene-0000")


# --------------------------------------------------------------------------- SfM helpers (no world needed)
def _fake_images(n_steps=6, yaws=(0.0, 90.0, 180.0)):
    from types import SimpleNamespace

    from rubik_dataset.geometry import make_pose, yaw_rotation

    cv = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])  # ego -> OpenCV
    out = []
    for k in range(n_steps):
        for c, yaw in enumerate(yaws):
            R = (yaw_rotation(np.deg2rad(yaw)) @ cv.T).T
            centre = np.array([2.0 * k, 0.0, 1.5])
            out.append(SimpleNamespace(filename=f"samples/CAM_{c}/{k}.jpg", channel=f"CAM_{c}", timestamp=k * 100_000,
                                       width=320, height=180, K=np.eye(3), cam_from_world=make_pose(R, -R @ centre)))
    return out


def test_select_pairs_sequential_and_spatial():
    from rubik_dataset.builder.sfm import SfmOptions, select_pairs

    ims = _fake_images()
    seq_only = select_pairs(ims, SfmOptions(sequential_overlap=2, spatial_neighbors=0))
    # within each of the 3 channels: (k, k+1), (k, k+2) -> 5 + 4 pairs
    assert len(seq_only) == 3 * 9
    assert all(ims[i].channel == ims[j].channel for i, j in seq_only)
    both = select_pairs(ims, SfmOptions(sequential_overlap=2, spatial_neighbors=3, max_view_angle_deg=100.0))
    # spatial pairs link channels 90° apart, never cameras looking opposite ways (0° and 180°)
    cross = {frozenset((ims[i].channel, ims[j].channel)) for i, j in both if ims[i].channel != ims[j].channel}
    assert cross == {frozenset(("CAM_0", "CAM_1")), frozenset(("CAM_1", "CAM_2"))}
    assert all(i < j for i, j in both) and len(set(both)) == len(both)


def test_colmap_principal_point_convention():
    from rubik_dataset.builder.sfm import colmap_camera_params

    K = np.array([[200.0, 0, 159.5], [0, 210.0, 89.5], [0, 0, 1]])
    assert [float(v) for v in colmap_camera_params(K).split(",")] == [200.0, 210.0, 160.0, 90.0]
    K[0, 1] = 1.0
    with pytest.raises(Exception, match="skew"):
        colmap_camera_params(K)


# --------------------------------------------------------------------------- accuracy of near pairs
# measured on the CI world with the defaults (docs/lift.md), plus about 30 % headroom for
# other machines' COLMAP / BLAS builds
# (measured 0.032° / 0.086° and 1.08 cm / 2.9 cm; the defaults before the final robust bundle
# adjustment gave 0.057° / 0.125° and 1.72 cm / 3.78 cm)
# measured on the CI world (moving traffic, stop-and-go drive): 0.0315° / 0.064°, 1.68 / 3.28 cm
# (the earlier static world: 0.032° / 0.086°, 1.08 / 2.90 cm), with about 30 % headroom
NEAR_ROT_MEDIAN_DEG, NEAR_ROT_P90_DEG = 0.042, 0.115
NEAR_T_MEDIAN_M, NEAR_T_P90_M = 0.022, 0.045


def _near_pair_errors(poses: np.ndarray, truth: np.ndarray, near_m: float = 5.0) -> tuple[np.ndarray, np.ndarray]:
    """Rotation (deg) / translation (m) errors of cam2_from_cam1 over pairs whose true centres are
    within `near_m` and whose optical axes differ by less than 90° (like released pairs;
    benchmarks/bench_lift.py --ablation measures the same)."""
    i, j = np.triu_indices(len(poses), 1)
    c, ax = camera_center(truth), truth[:, 2, :3]
    keep = (np.linalg.norm(c[i] - c[j], axis=-1) <= near_m) & ((ax[i] * ax[j]).sum(-1) > 0)
    i, j = i[keep], j[keep]
    rel, gt = relative_pose(poses[i], poses[j]), relative_pose(truth[i], truth[j])
    return rotation_error_deg(rel[:, :3, :3], gt[:, :3, :3]), np.linalg.norm(rel[:, :3, 3] - gt[:, :3, 3], axis=-1)


def test_near_pairs_meet_the_measured_accuracy_bound(world_root, lifted_dir):
    """The default lift of the CI world, on pairs like released ones: the bounds are the values
    measured in docs/lift.md ("What limits the lift's accuracy") with about 30 % headroom."""
    truth = _truth(world_root)
    for scene in _scenes(lifted_dir):
        _, images = lift.load_lifted(lifted_dir, scene)
        inl = [im for im in images if im.inlier]
        rot, tr = _near_pair_errors(np.stack([im.cam_from_world for im in inl]),
                                    np.stack([truth[im.filename] for im in inl]))
        assert len(rot) > 1000
        print(f"\n{scene}: {len(rot)} near pairs, rotation median {np.median(rot):.4f}° p90 "
              f"{np.percentile(rot, 90):.4f}°, translation median {100 * np.median(tr):.2f} cm p90 "
              f"{100 * np.percentile(tr, 90):.2f} cm")
        assert np.median(rot) < NEAR_ROT_MEDIAN_DEG and np.percentile(rot, 90) < NEAR_ROT_P90_DEG
        assert np.median(tr) < NEAR_T_MEDIAN_M and np.percentile(tr, 90) < NEAR_T_P90_M


def test_per_image_sfm_quality_is_recorded(lifted_dir):
    from rubik_dataset.builder.sfm import SfmOptions

    for scene in _scenes(lifted_dir):
        _, images = lift.load_lifted(lifted_dir, scene)
        for im in images:
            if not im.registered:
                assert im.sfm_points is None and im.sfm_reproj_px is None and im.sfm_track_length is None
                continue
            assert im.sfm_points > 0 and im.sfm_track_length >= 2
            assert 0 < im.sfm_reproj_px < SfmOptions().max_error_px
        # the table carries the columns with their documented types
        t = pq.read_table(lifted_dir / scene / lift.POSES_FILE)
        assert {c: str(t.schema.field(c).type) for c in lift.QUALITY_COLUMNS} == {
            "sfm_points": "int32", "sfm_reproj_px": "double", "sfm_track_length": "double"}


def test_accuracy_knobs_are_keyed_and_checked():
    from rubik_dataset.errors import ConfigError

    base = lift.LiftConfig().config_key
    keys = {base}
    for over in ({"final_ba": "none" if lift.LiftConfig().sfm.final_ba != "none" else "free"},
                 {"final_ba_loss": "huber"}, {"final_ba_loss_scale_px": 1.0}, {"final_ba_iterations": 7},
                 {"refine_intrinsics": True},
                 {"prior_sigma_xy_m": 0.5}, {"max_num_features": 333}):
        k = lift.LiftConfig.from_dict(over).config_key
        assert k not in keys, over
        keys.add(k)
    with pytest.raises(ConfigError, match="final_ba"):
        lift.LiftConfig.from_dict({"final_ba": "sometimes"})
    with pytest.raises(ConfigError, match="final_ba_loss"):
        lift.LiftConfig.from_dict({"final_ba_loss": "l2"})
    with pytest.raises(ConfigError, match="final_ba_loss_scale_px"):
        lift.LiftConfig.from_dict({"final_ba_loss_scale_px": 0.0})
    with pytest.raises(ConfigError, match="final_ba_iterations"):
        lift.LiftConfig.from_dict({"final_ba_iterations": 0})


def test_final_bundle_adjustment_keeps_a_converged_model(lifted_dir):
    """A free final BA of the kept model (a few iterations) keeps every image, does not raise the
    reprojection error and moves the cameras by far less than the lift's error."""
    import pycolmap

    from rubik_dataset.builder.sfm import SfmOptions, final_bundle_adjustment, mapping_options, model_poses

    scene = _scenes(lifted_dir)[0]
    stats, _ = lift.load_lifted(lifted_dir, scene)
    rec = pycolmap.Reconstruction(lifted_dir / scene / "colmap")
    before, err0 = model_poses(rec), rec.compute_mean_reprojection_error()
    opts = SfmOptions(final_ba="free", final_ba_iterations=5, num_threads=2)
    final_bundle_adjustment(rec, mapping_options(opts), opts)
    after = model_poses(rec)
    assert set(after) == set(before)
    # a Cauchy-loss BA minimises a robust cost, not the mean squared error: the plain mean may
    # move by a hair (measured +2e-6 px of 0.596) but must not grow
    assert rec.compute_mean_reprojection_error() <= err0 * (1 + 1e-4)
    moved = [np.linalg.norm(camera_center(after[f]) - camera_center(before[f])) * stats["scale"] for f in before]
    assert np.median(moved) < 0.01
