"""Throughput of `pair_criteria` (co-visibility maps + criteria) on CPU, against a
straightforward one-pair-at-a-time NumPy implementation of the same SPEC measured
in the same run (`rubik_dataset.covisibility.reference_pair_criteria`).

    python benchmarks/bench_covisibility.py                  # 400×225 and 800×450, B = 1, 8, 32, 64
    python benchmarks/bench_covisibility.py --sizes 400x225 --batches 32 --profile
    RUBIK_COVIS_BACKEND=compiled python benchmarks/bench_covisibility.py   # torch.compile instead of the C++ kernel
    RUBIK_COVIS_BACKEND=eager python benchmarks/bench_covisibility.py      # plain torch ops

Scene: a street canyon rendered analytically (ground, two façades, a far wall,
sky above), image 2 moved forward/sideways and turned by a random amount per pair,
so every pair of a batch has its own pose and its own co-visible set. Prints
pairs/s (wall clock and per CPU-second of this process, the latter being less
sensitive to other processes on a shared machine) and the ratio to NumPy; NumPy and the
kernel are timed in turn over --rounds rounds and the medians are compared.
"""
from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np
import torch

from rubik_dataset import covisibility as cv
from rubik_dataset.geometry import invert_pose, make_pose, normals_from_depth, yaw_rotation


def _planes():
    # world frame = camera-1 frame at the origin (OpenCV axes, y down); n·X = d
    return [(np.array([0.0, -1.0, 0.0]), -1.6, None),   # ground, 1.6 m below the camera
            (np.array([1.0, 0.0, 0.0]), -7.0, -9.0),    # left façade x = -7, up to 9 m
            (np.array([-1.0, 0.0, 0.0]), -6.0, -12.0),  # right façade x = 6, up to 12 m
            (np.array([0.0, 0.0, -1.0]), -90.0, None)]  # far wall z = 90


def render(cam_from_world, K, H, W):
    """Depth (float32, inf = sky) and normals of the street canyon seen from a camera."""
    T = np.asarray(cam_from_world, np.float64)
    world_from_cam = np.asarray(invert_pose(T))
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T  # z = 1
    Rw, c = world_from_cam[:3, :3], world_from_cam[:3, 3]
    dirs = rays @ Rw.T
    depth = np.full((H, W), np.inf)
    normal = np.zeros((H, W, 3))
    for n, d, top in _planes():
        denom = dirs @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (d - c @ n) / denom  # z-depth, since rays have z = 1 in the camera frame
        hit = (s > 0) & np.isfinite(s)
        if top is not None:
            hit &= (c[1] + s * dirs[..., 1]) > top
        closer = hit & (s < depth)
        depth = np.where(closer, s, depth)
        normal[closer] = T[:3, :3] @ (-n if (n @ c - d) < 0 else n)
    return depth.astype(np.float32), normal.astype(np.float32)


def make_batch(B, W, H, seed=0):
    rng = np.random.default_rng(seed)
    f = 0.8 * W
    K = np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]])
    T1 = np.eye(4)
    D1, N1 = render(T1, K, H, W)
    D2, N2, poses = [], [], []
    for _ in range(B):
        yaw = rng.uniform(-0.6, 0.6)
        R = np.asarray(yaw_rotation(yaw))[[0, 2, 1]][:, [0, 2, 1]]  # yaw about the camera's y axis
        centre = np.array([rng.uniform(-2, 2), 0.0, rng.uniform(0, 25)])
        T2 = np.asarray(make_pose(R, -R @ centre))
        d, n = render(T2, K, H, W)
        D2.append(d), N2.append(n), poses.append(T2)
    stack = lambda xs: torch.from_numpy(np.stack(xs))
    return (torch.from_numpy(D1).expand(B, H, W).contiguous(), stack(D2), torch.from_numpy(K),
            torch.from_numpy(K), stack(poses), torch.from_numpy(N1).expand(B, H, W, 3).contiguous(), stack(N2))


def timed(fn, repeat):
    """Median wall and CPU seconds of one call over `repeat` calls (after one warm-up)."""
    fn()  # warm-up (and compile)
    walls, cpus = [], []
    for _ in range(repeat):
        w, c = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - w), cpus.append(time.process_time() - c)
    return statistics.median(walls), statistics.median(cpus)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="400x225,800x450")
    ap.add_argument("--batches", default="1,8,32,64")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--numpy-pairs", type=int, default=8, help="pairs timed for the NumPy baseline per round")
    ap.add_argument("--rounds", type=int, default=3,
                    help="NumPy and the kernel are timed in turn this many times; medians are reported")
    ap.add_argument("--profile", action="store_true", help="print a torch.profiler table of one call")
    ap.add_argument("--no-normals", action="store_true", help="let pair_criteria compute normals from depth")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    backend = cv.backend_for(torch.device("cpu"), 64 * 2 * 400 * 225, 400 * 225)
    kernel = ""
    if backend == "native":
        kernel = f", float32 kernel {os.environ.get('RUBIK_NATIVE_KERNEL', 'auto')} of {cv.native_float32_kernels()}"
    print(f"torch {torch.__version__}, {args.threads} threads, RUBIK_COVIS_BACKEND="
          f"{os.environ.get('RUBIK_COVIS_BACKEND', 'auto')} -> {backend}{kernel}")
    for size in args.sizes.split(","):
        W, H = map(int, size.split("x"))
        batches = [int(b) for b in args.batches.split(",")]
        D1, D2, K1, K2, T, N1, N2 = make_batch(max(batches + [args.numpy_pairs]), W, H)
        if args.no_normals:
            N1 = N2 = None
        npy = [tuple(x[i].numpy() if x is not None and x.dim() > 2 else (x.numpy() if x is not None else None)
                     for x in (D1, D2, K1, K2, T, N1, N2)) for i in range(args.numpy_pairs)]

        def numpy_run():
            for p in npy:
                d1, d2, k1, k2, t, n1, n2 = p
                if n1 is None:
                    n1, n2 = (np.asarray(normals_from_depth(d, k)) for d, k in ((d1, k1), (d2, k2)))
                cv.reference_pair_criteria(d1, d2, k1, k2, t, n1, n2)

        crit = cv.pair_criteria(D1[:8], D2[:8], K1, K2, T[:8], None if N1 is None else N1[:8],
                                None if N2 is None else N2[:8])
        print(f"\n{W}×{H}: sample criteria: overlap % " + " ".join(f"{x:.1f}" for x in crit.overlap_pct.tolist())
              + " | scale " + " ".join(f"{x:.2f}" for x in crit.scale_ratio.tolist())
              + " | angle " + " ".join(f"{x:.1f}" for x in crit.viewpoint_deg.tolist()))
        sl = lambda x, B: None if x is None else x[:B]
        np_times, times = [], {B: [] for B in batches}
        for _ in range(args.rounds):  # in turn, so that a slow spell of a shared machine hits both
            np_times.append(timed(numpy_run, 1))
            time.sleep(0.3)  # NumPy's BLAS threads busy-wait a while after a call; let them sleep
            for B in batches:
                run = lambda B=B: cv.pair_criteria(sl(D1, B), sl(D2, B), K1, K2, sl(T, B), sl(N1, B), sl(N2, B))
                times[B].append(timed(run, max(3, min(15, 256 // B))))
        np_rate = args.numpy_pairs / statistics.median(w for w, _ in np_times)
        np_rate_cpu = args.numpy_pairs / statistics.median(c for _, c in np_times)
        print(f"  NumPy one pair at a time: {np_rate:8.1f} pairs/s wall, {np_rate_cpu:8.1f} pairs/CPU-s")
        for B in batches:
            w, c = statistics.median(w for w, _ in times[B]), statistics.median(c for _, c in times[B])
            print(f"  B={B:3d}: {B / w:8.1f} pairs/s wall ({B / w / np_rate:6.1f}× NumPy), "
                  f"{B / c:8.1f} pairs/CPU-s ({B / c / np_rate_cpu:6.1f}× NumPy)")
        if args.profile:
            from torch.profiler import profile

            B = batches[-1]
            with profile() as prof:
                cv.pair_criteria(D1[:B], D2[:B], K1, K2, T[:B], sl(N1, B), sl(N2, B))
            print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=15))


if __name__ == "__main__":
    main()
