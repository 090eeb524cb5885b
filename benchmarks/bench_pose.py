"""Pose-estimation benchmark on synthetic data (known answers), printed as tables.

1. USAC_MAGSAC on unit-normalised coordinates (the authors' `paper` mode and its
   mask-fixed `normalized` twin) vs pixel-scale coordinates (`pixel` mode).
2. Bias of the metric-scale estimators on exact depth: the authors' least_squares
   on Huber values (`paper`) vs the exact Huber fit (`huber`) vs 1-D RANSAC (`ransac`).
3. Time per pair of pose + scale at 2,000 matches in every mode (native 1600×900 depth, the
   evaluator's eval_depth, and 400×225), next to the SIFT matcher on a 1600×900 pair and
   OpenCV's recoverPose next to the vectorised one, measured in the same run.

    python benchmarks/bench_pose.py [--trials 40]
"""
from __future__ import annotations

import argparse
import time

import cv2
import numpy as np

from rubik_dataset.evaluation.matchers import SIFTMatcher
from rubik_dataset.evaluation.metrics import error_auc, pose_errors
from rubik_dataset.evaluation.pose import estimate_relative_pose, normalize_points, recover_pose
from rubik_dataset.evaluation.scale import keypoints_to_depth, recover_metric_scale
from rubik_dataset.testing import random_problem, relative_motion, street_problem

cv2.setNumThreads(1)


def bench_modes(trials: int):
    print("\n## 1. essential matrix: normalised vs pixel-scale coordinates (USAC_MAGSAC, 0.5 px, 400 matches)")
    print(f"{'noise px':>8} {'outl.':>5} {'mode':>10} {'med R°':>8} {'med t°':>8} {'AUC@5':>6} {'AUC@10':>6} "
          f"{'fail':>4} {'ms':>6}")
    rng = np.random.default_rng(0)
    for noise, outl in ((0.5, 0.0), (1.0, 0.3), (2.0, 0.5)):
        problems = []
        for k in range(trials):
            T = relative_motion(rng.uniform(-20, 20), (rng.uniform(-2, 2), rng.uniform(-0.2, 0.2), rng.uniform(1, 8)))
            problems.append(random_problem(400, noise_px=noise, outliers=outl, seed=1000 + k, T=T))
        for mode in ("paper", "normalized", "pixel"):
            rot, ang, ms, fail = [], [], [], 0
            for p in problems:
                t0 = time.perf_counter()
                r = estimate_relative_pose(p.kpts1, p.kpts2, p.K1, p.K2, mode=mode)
                ms.append(1e3 * (time.perf_counter() - t0))
                if not r:
                    fail += 1
                    rot.append(np.inf)
                    ang.append(np.inf)
                    continue
                e = pose_errors(r.R, r.t, p.T)
                rot.append(float(e[0]))
                ang.append(float(e[2]))
            err = np.maximum(rot, ang)
            a5, a10 = 100 * error_auc(err, [5, 10])
            print(f"{noise:8.1f} {outl:5.1f} {mode:>10} {np.median(rot):8.3f} {np.median(ang):8.3f} {a5:6.1f} "
                  f"{a10:6.1f} {fail:4d} {np.median(ms):6.1f}")


def bench_scale(trials: int):
    print("\n## 2. metric scale on exact depth (street scene, 1600×900 images, 400×225 depth, 500 matches)")
    print("relative scale error in %; `paper` uses every match, `huber`/`ransac` the inliers")
    print(f"{'|t| m':>7} {'matches':>14} {'method':>7} {'mean (bias)':>11} {'median |e|':>10} {'p90 |e|':>8} {'ms':>6}")
    rng = np.random.default_rng(1)
    for lo, hi in ((0.5, 2.0), (2.0, 6.0), (6.0, 15.0)):
        for noise, outl in ((0.0, 0.0), (1.0, 0.2)):
            probs = []
            for k in range(trials):
                T = relative_motion(rng.uniform(-15, 15), (rng.uniform(-1.0, 1.0), 0.0, rng.uniform(lo, hi)))
                probs.append(street_problem(500, noise_px=noise, outliers=outl, seed=2000 + k, T=T))
            kind = "exact" if not noise else f"{noise:g}px+{int(100 * outl)}%out"
            for method in ("paper", "huber", "ransac"):
                errs, ms = [], []
                for p in probs:
                    k1 = keypoints_to_depth(p.kpts1, p.size, p.depth1.shape)
                    k2 = keypoints_to_depth(p.kpts2, p.size, p.depth2.shape)
                    s_true = np.linalg.norm(p.T[:3, 3])
                    t0 = time.perf_counter()
                    s = recover_metric_scale(k1, k2, p.depth1, p.depth2, p.K_depth1, p.K_depth2, p.T[:3, :3],
                                             p.T[:3, 3], method=method, inliers=~p.is_outlier)
                    ms.append(1e3 * (time.perf_counter() - t0))
                    errs.append(100 * (s / s_true - 1))
                e = np.asarray(errs)
                print(f"{lo:3g}-{hi:<3g} {kind:>14} {method:>7} {e.mean():+11.2f} {np.median(np.abs(e)):10.2f} "
                      f"{np.percentile(np.abs(e), 90):8.2f} {np.median(ms):6.2f}")


def bench_time(repeats: int = 5, n_matches: int = 2000):
    print(f"\n## 3. time per pair at {n_matches} matches (1600×900, one thread): pose + scale next to matching")
    print("street scene, 0.5 px noise, 20 % outliers; depth at native 1600×900 (eval_depth) and 400×225 (depth);")
    print(f"medians over the calls of each of {repeats} interleaved rounds, ranges over the rounds")
    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur(rng.uniform(0, 255, (900, 1600)).astype(np.float32), (0, 0), 2.5)
    for _ in range(400):
        c = tuple(int(x) for x in rng.integers(0, [1600, 900]))
        cv2.circle(base, c, int(rng.integers(4, 30)), float(rng.uniform(0, 255)), -1)
    im1 = np.repeat(np.clip(base, 0, 255).astype(np.uint8)[..., None], 3, 2)
    H = np.array([[1.03, 0.02, 8.0], [-0.01, 1.02, -5.0], [1e-5, 1e-5, 1.0]])
    im2 = cv2.warpPerspective(im1, H, (1600, 900))
    m = SIFTMatcher()
    q = street_problem(n_matches, noise_px=0.5, outliers=0.2, seed=3, depth_size=(1600, 900))
    qs = street_problem(n_matches, noise_px=0.5, outliers=0.2, seed=3)  # the same matches, 400×225 depth
    runs = [("paper", "paper", q), ("paper", "paper", qs), ("normalized", "paper", q), ("pixel", "paper", q),
            ("pixel", "huber", q), ("pixel", "ransac", q), ("fundamental", "paper", q)]
    times = {k: [] for k in ["match", "cv_recover", "our_recover"] + [(a, b, id(c)) for a, b, c in runs]}
    n_sift = 0
    for _ in range(repeats):
        t0 = time.perf_counter()
        n_sift = len(m.match(im1, im2).kpts1)
        times["match"].append(1e3 * (time.perf_counter() - t0))
        for mode, scale, p in runs:
            ms = []
            for _ in range(3):
                t0 = time.perf_counter()
                r = estimate_relative_pose(p.kpts1, p.kpts2, p.K1, p.K2, mode=mode)
                t1 = time.perf_counter()
                k1 = keypoints_to_depth(p.kpts1, p.size, p.depth1.shape)
                k2 = keypoints_to_depth(p.kpts2, p.size, p.depth2.shape)
                recover_metric_scale(k1, k2, p.depth1, p.depth2, p.K_depth1, p.K_depth2, r.R, r.t, method=scale,
                                     inliers=r.inliers)
                ms.append((1e3 * (t1 - t0), 1e3 * (time.perf_counter() - t1)))
            times[(mode, scale, id(p))].append(np.median(np.asarray(ms), 0))
        n1, n2 = normalize_points(q.kpts1, q.K1), normalize_points(q.kpts2, q.K2)
        E, mask = cv2.findEssentialMat(n1, n2, np.eye(3), method=cv2.USAC_MAGSAC, prob=0.99999,
                                       threshold=0.5 / q.K1[0, 0])
        for key, fn in (("cv_recover", lambda: cv2.recoverPose(E, n1, n2, np.eye(3), mask=mask.copy())),
                        ("our_recover", lambda: recover_pose(E, n1, n2, np.eye(3), mask))):
            ms = []
            for _ in range(5):
                t0 = time.perf_counter()
                fn()
                ms.append(1e3 * (time.perf_counter() - t0))
            times[key].append(np.median(ms))

    def rng_(v):
        return f"{min(v):7.1f}-{max(v):<7.1f}"

    tm = times["match"]
    print(f"SIFT matching ({n_sift} matches), the baseline: {rng_(tm)} ms")
    print(f"{'pose mode':>11} {'scale':>7} {'depth':>9} {'pose ms':>15} {'scale ms':>15} {'total ms':>15} "
          f"{'× matching':>12}")
    for mode, scale, p in runs:
        v = np.asarray(times[(mode, scale, id(p))])
        tot = v.sum(1)
        frac = tot / np.asarray(tm)
        depth = f"{p.depth1.shape[1]}×{p.depth1.shape[0]}"
        print(f"{mode:>11} {scale:>7} {depth:>9} {rng_(v[:, 0])} {rng_(v[:, 1])} {rng_(tot)} "
              f"{frac.min():5.3f}-{frac.max():.3f}")
    a, b = np.asarray(times["cv_recover"]), np.asarray(times["our_recover"])
    print(f"recoverPose of one candidate: OpenCV {rng_(a)} ms, ours (vectorised, same output) {rng_(b)} ms "
          f"({(a / b).min():.1f}-{(a / b).max():.1f}× faster)")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=30, help="synthetic problems per setting")
    ap.add_argument("--only-time", action="store_true", help="section 3 only")
    args = ap.parse_args()
    if not args.only_time:
        bench_modes(args.trials)
        bench_scale(args.trials)
    bench_time()


if __name__ == "__main__":
    main()
