"""Benchmark of the lift stage on the embedded world: wall time per scene, images/s, accuracy.

    python benchmarks/bench_lift.py                       # 2 scenes at 400×225 (synth defaults)
    python benchmarks/bench_lift.py --scenes 1 --test-preset --baseline exhaustive
    python benchmarks/bench_lift.py --test-preset --scenes 1 --ablation            # every variant below
    python benchmarks/bench_lift.py --test-preset --scenes 1 --ablation --variants default,priors-off
    python benchmarks/bench_lift.py --test-preset --scenes 1 --ablation --set prior_sigma_xy_m=0.1
    python benchmarks/bench_lift.py --test-preset --scenes 1 --ablation --base final_ba=none   # the old defaults

Prints, per scene, the SfM/alignment wall time, images per second, registered and
inlier counts and the median rotation / camera-centre errors against the world's
true 6-DoF poses, for the lifted poses and for the planar (nuScenes-like) poses
they replace (the accuracy baseline). With `--baseline exhaustive` the same
scenes are also lifted with exhaustive image pairs, and the time and accuracy
ratios of the default (sequential + spatial) pairing against it are printed.

`--ablation` lifts the same world under variations of `LiftConfig` (`VARIANTS`:
SfM image size and features, matching pairs, bundle adjustment and its position
priors, the Sim(3) fit) and prints, per variant, the lift wall time and the
median / p90 *relative* pose error (cam2_from_cam1 against the truth, rotation in
degrees and translation in metres) of near pairs (inlier images whose true centres
are within `--near-m` metres and whose optical axes differ by less than 90°, like
released pairs), the same over all inlier pairs, and the median absolute errors.
Relative error is what the co-visibility labels see. Variants that change only the
Sim(3) re-align the default variant's reconstruction (no SfM rerun; their time is
the default's SfM time plus the alignment). `--json FILE` writes the rows.
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from rubik_dataset.builder import lift
from rubik_dataset.builder.nuscenes import NuScenesTree
from rubik_dataset.geometry import camera_center, relative_pose, rotation_error_deg
from rubik_dataset.testing import TEST_PRESET
from rubik_dataset.world import synth

# every pair of images (the exhaustive-matching baseline)
EXHAUSTIVE = {"sequential_overlap": 100_000, "spatial_neighbors": 100_000, "spatial_max_distance_m": 1e9,
              "max_view_angle_deg": 180.0}

# name -> LiftConfig overrides (flat keys, see LiftConfig.from_dict); "default" is the current defaults
VARIANTS: dict[str, dict] = {
    "default": {},
    # the final robust bundle adjustment (default: free, Cauchy at 0.5 px)
    "final-ba-none": {"final_ba": "none"},  # the defaults before issue 18.4
    "final-ba-trivial": {"final_ba_loss": "trivial"},
    "final-ba-cauchy-1px": {"final_ba_loss_scale_px": 1.0},
    "final-ba-cauchy-0.25px": {"final_ba_loss_scale_px": 0.25},
    # SfM image resolution and features (the world's images are smaller than max_image_size)
    "octave0": {"first_octave": 0},
    "features-2048": {"max_num_features": 2048},
    "features-4096": {"max_num_features": 4096},
    # matching pairs
    "pairs-x2": {"sequential_overlap": 20, "spatial_neighbors": 16},
    "exhaustive": EXHAUSTIVE,
    # two-view / mapping reprojection thresholds
    "max-error-2px": {"max_error_px": 2.0},
    # bundle adjustment during mapping: position priors and their weight, intrinsics
    "priors-off": {"position_priors": False},
    "prior-sigma-0.1": {"prior_sigma_xy_m": 0.1, "prior_sigma_z_m": 0.5},
    "prior-sigma-0.3": {"prior_sigma_xy_m": 0.3, "prior_sigma_z_m": 1.0},
    "refine-intrinsics": {"refine_intrinsics": True},
    # the final Sim(3) (re-aligns the default reconstruction)
    "sim3-threshold-0.3": {"inlier_threshold_m": 0.3},
    "sim3-3d": {"vertical": "3d"},
}


def errors(poses, truth):
    rot = np.median(rotation_error_deg(poses[:, :3, :3], truth[:, :3, :3]))
    ctr = np.median(np.linalg.norm(camera_center(poses) - camera_center(truth), axis=-1))
    return float(rot), float(ctr)


def read_truth(root: Path) -> dict[str, np.ndarray]:
    return {r["filename"]: np.asarray(r["cam_from_world"], np.float64) for r in
            pq.read_table(root / "truth" / "cameras.parquet", columns=["filename", "cam_from_world"]).to_pylist()}


def run(root: Path, out: Path, conf: lift.LiftConfig, label: str) -> dict:
    truth = read_truth(root)
    tree = NuScenesTree(root)
    t0 = time.perf_counter()
    stats = lift.main(root, out, conf=conf, overwrite=True)
    total = time.perf_counter() - t0
    rows = {}
    print(f"\n[{label}] {len(stats)} scene(s) in {total:.1f} s")
    print(f"{'scene':<14} {'status':<8} {'images':>6} {'reg':>4} {'inl':>4} {'pairs':>6} {'wall s':>7} {'img/s':>6} "
          f"{'extract':>7} {'match':>6} {'map':>6}  rot° lifted/planar   centre m lifted/planar")
    for scene, st in stats.items():
        _, images = lift.load_lifted(out, scene)
        planar = {im.filename: im.cam_from_world for im in tree.camera_images(scene)}
        inl = [im for im in images if im.inlier]
        acc = ""
        if inl:
            gt = np.stack([truth[im.filename] for im in inl])
            rl, cl = errors(np.stack([im.cam_from_world for im in inl]), gt)
            rp, cp = errors(np.stack([planar[im.filename] for im in inl]), gt)
            acc = f"{rl:.3f}/{rp:.3f} (×{rp / max(rl, 1e-9):.0f})   {cl:.3f}/{cp:.3f} (×{cp / max(cl, 1e-9):.1f})"
            rows[scene] = dict(wall=st["wall_s"], rot=rl, ctr=cl)
        t = st.get("sfm_time_s", {})
        print(f"{scene:<14} {st['status']:<8} {st['n_images']:>6} {st['n_registered']:>4} {st['n_inliers']:>4} "
              f"{st.get('n_pairs', 0):>6} {st['wall_s']:>7.1f} {st['n_images'] / st['wall_s']:>6.2f} "
              f"{t.get('extract', 0):>7.1f} {t.get('match', 0):>6.1f} {t.get('map', 0):>6.1f}  {acc}"
              + ("" if st["status"] == "ok" else f"  ({st['reason']})"))
    return rows


# --------------------------------------------------------------------------- ablation
def _sim3_only(overrides: dict) -> bool:
    sim_f = set(lift.Sim3Options.__dataclass_fields__)
    return bool(overrides) and set(overrides) <= sim_f


def _realign(root: Path, base_out: Path, conf: lift.LiftConfig) -> tuple[dict, list]:
    """Scene -> (filenames, poses, inlier) of the default reconstruction re-aligned under `conf`."""
    import pycolmap

    from rubik_dataset.builder.sfm import model_poses

    tree = NuScenesTree(root)
    res = {}
    for scene in lift.lifted_scene_names(base_out):
        images = tree.camera_images(scene)
        model = model_poses(pycolmap.Reconstruction(str(base_out / scene / lift.MODEL_DIR)))
        t0 = time.perf_counter()
        a = lift.align_scene(images, model, conf)
        res[scene] = (a, images, time.perf_counter() - t0)
    return res


def ablation(root: Path, work: Path, names: list[str], extra: dict, threads: int, near_m: float,
             base: dict | None = None) -> list[dict]:
    truth = read_truth(root)
    variants = {n: VARIANTS[n] for n in names}
    if extra:
        variants["custom"] = extra
    rows = []
    base_out = work / "ablation" / "default"
    base_stats = None
    for name, over in variants.items():
        conf = lift.LiftConfig.from_dict({"num_threads": threads, **(base or {}), **over})
        per_scene = []
        if _sim3_only(over):
            if base_stats is None:
                base_stats = lift.main(root, base_out, progress=False, refresh=True,
                                       conf=lift.LiftConfig.from_dict({"num_threads": threads, **(base or {})}))
            wall = 0.0
            for scene, (a, images, dt) in _realign(root, base_out, conf).items():
                wall += base_stats[scene]["wall_s"] - base_stats[scene].get("align_s", 0.0) + dt
                keep = [k for k in range(len(images)) if a.inlier[k]]
                per_scene.append((a.stats["status"], [images[k].filename for k in keep],
                                  [a.cam_from_world[k] for k in keep], len(images)))
        else:
            out = work / "ablation" / name
            # a variant already lifted with the same settings into `work` is read back, with its
            # recorded wall time (`--work` keeps a partial ablation resumable)
            stats = lift.main(root, out, conf=conf, progress=False, refresh=True)
            wall = sum(st["wall_s"] for st in stats.values())
            if name == "default":
                base_stats = stats
            for scene, st in stats.items():
                _, images = lift.load_lifted(out, scene)
                keep = [im for im in images if im.inlier]
                per_scene.append((st["status"], [im.filename for im in keep], [im.cam_from_world for im in keep],
                                  len(images)))
        # pairs never cross scenes: pool the per-pair errors of every scene
        near, allp, rot_a, ctr_a, n_in, n_img, status = [], [], [], [], 0, 0, []
        for st, files, poses, n in per_scene:
            status.append(st)
            n_img += n
            n_in += len(files)
            if len(files) < 2:
                continue
            P, G = np.stack(poses), np.stack([truth[f] for f in files])
            near.append(_pair_arrays(P, G, near_m))
            allp.append(_pair_arrays(P, G, None))
            rot_a.append(rotation_error_deg(P[:, :3, :3], G[:, :3, :3]))
            ctr_a.append(np.linalg.norm(camera_center(P) - camera_center(G), axis=-1))
        row = {"variant": name, "overrides": over, "wall_s": wall, "status": status, "n_inliers": n_in,
               "n_images": n_img}
        if near:
            row["near"] = _summary(near)
            row["all"] = _summary(allp)
            row["abs_rot_med"] = float(np.median(np.concatenate(rot_a)))
            row["abs_ctr_med"] = float(np.median(np.concatenate(ctr_a)))
        rows.append(row)
        print(format_row(row, rows[0]["wall_s"]), flush=True)
    return rows


def _pair_arrays(P, G, near_m):
    i, j = np.triu_indices(len(P), 1)
    if near_m is not None:
        c, ax = camera_center(G), G[:, 2, :3]
        keep = (np.linalg.norm(c[i] - c[j], axis=-1) <= near_m) & ((ax[i] * ax[j]).sum(-1) > 0)
        i, j = i[keep], j[keep]
    rel, gt = relative_pose(P[i], P[j]), relative_pose(G[i], G[j])
    return rotation_error_deg(rel[:, :3, :3], gt[:, :3, :3]), np.linalg.norm(rel[:, :3, 3] - gt[:, :3, 3], axis=-1)


def _summary(parts) -> dict:
    rot = np.concatenate([p[0] for p in parts])
    tr = np.concatenate([p[1] for p in parts])
    if len(rot) == 0:
        return {"n": 0}
    return {"n": int(len(rot)), "rot_med": float(np.median(rot)), "rot_p90": float(np.percentile(rot, 90)),
            "t_med": float(np.median(tr)), "t_p90": float(np.percentile(tr, 90))}


HEADER = (f"{'variant':<20} {'wall s':>7} {'×def':>5} {'inl/img':>9} | near: {'rot° med':>8} {'p90':>6} "
          f"{'t cm med':>8} {'p90':>6} | all: {'rot° med':>8} {'t cm med':>8} | abs: {'rot°':>6} {'ctr cm':>6}")


def format_row(row: dict, base_wall: float) -> str:
    head = f"{row['variant']:<20} {row['wall_s']:>7.1f} {row['wall_s'] / max(base_wall, 1e-9):>5.2f} " \
           f"{row['n_inliers']:>4}/{row['n_images']:<4}"
    if "near" not in row or not row["near"].get("n"):
        return head + f" | no inliers ({', '.join(row['status'])})"
    n, a = row["near"], row["all"]
    return (head + f" | {'':>5} {n['rot_med']:>8.4f} {n['rot_p90']:>6.3f} {100 * n['t_med']:>8.2f} "
            f"{100 * n['t_p90']:>6.2f} | {'':>4} {a['rot_med']:>8.4f} {100 * a['t_med']:>8.2f} | "
            f"{'':>4} {row['abs_rot_med']:>6.3f} {100 * row['abs_ctr_med']:>6.2f}")


def _parse_set(items: list[str]) -> dict:
    out = {}
    for it in items:
        k, _, v = it.partition("=")
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            out[k] = v
    return out


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenes", type=int, default=2, help="scenes of the generated world")
    p.add_argument("--test-preset", action="store_true", help="the tiny CI world (TEST_PRESET)")
    p.add_argument("--baseline", choices=("none", "exhaustive"), default="none")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--work", type=Path, default=None, help="keep the world and outputs here")
    p.add_argument("--ablation", action="store_true", help="lift under the VARIANTS of LiftConfig (see above)")
    p.add_argument("--variants", default=None, help=f"comma-separated subset of {', '.join(VARIANTS)}")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                   help="an extra 'custom' variant (flat LiftConfig keys, JSON values)")
    p.add_argument("--base", nargs="*", default=[], metavar="KEY=VALUE",
                   help="overrides under every variant (e.g. final_ba=none: the variants of the old defaults)")
    p.add_argument("--near-m", type=float, default=5.0, help="near pairs: true centres within this distance")
    p.add_argument("--json", type=Path, default=None, help="write the ablation rows here")
    p.add_argument("--world", type=Path, default=None,
                   help="an existing world root to use as is (synth rewrites the tables, which makes cached "
                        "lifts of that world stale)")
    a = p.parse_args()
    work = a.work or Path(tempfile.mkdtemp(prefix="bench_lift_"))
    kw = dict(TEST_PRESET) if a.test_preset else {}
    kw["scenes"] = a.scenes
    t0 = time.perf_counter()
    root = a.world or synth.main(work / "world", **kw)
    print(f"world: {root} ({time.perf_counter() - t0:.1f} s to generate)")
    if a.ablation:
        names = a.variants.split(",") if a.variants else list(VARIANTS)
        unknown = [n for n in names if n not in VARIANTS]
        if unknown:
            p.error(f"unknown variants {unknown}; valid: {list(VARIANTS)}")
        if "default" in names:
            names = ["default"] + [n for n in names if n != "default"]
        print(f"near pairs: true centres within {a.near_m} m, optical axes < 90° apart; errors of cam2_from_cam1")
        print(HEADER, flush=True)
        rows = ablation(root, work, names, _parse_set(a.set), a.threads, a.near_m, _parse_set(a.base))
        if a.json:
            a.json.write_text(json.dumps(rows, indent=1))
        return
    conf = lift.LiftConfig.from_dict({"num_threads": a.threads})
    ours = run(root, work / "lift", conf, "default: sequential + spatial pairs")
    if a.baseline == "exhaustive":
        exh = lift.LiftConfig.from_dict({"num_threads": a.threads, **EXHAUSTIVE})  # every pair of images
        base = run(root, work / "lift_exhaustive", exh, "baseline: exhaustive pairs")
        for s in ours:
            if s in base:
                print(f"{s}: default/exhaustive wall time ×{ours[s]['wall'] / base[s]['wall']:.2f}, "
                      f"rotation error ×{ours[s]['rot'] / max(base[s]['rot'], 1e-9):.2f}, "
                      f"centre error ×{ours[s]['ctr'] / max(base[s]['ctr'], 1e-9):.2f}")


if __name__ == "__main__":
    main()
