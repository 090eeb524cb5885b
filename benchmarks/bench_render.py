"""Rendering throughput of the embedded world (images/s), and what it costs per stage.

    python benchmarks/bench_render.py                      # 320×180 and 400×225, CPU
    python benchmarks/bench_render.py --sizes 320x180 --device cuda --threads 2

Baseline measured in the same run: the same camera rendered without per-tile
culling and nearest-first box groups (every ray against every primitive), so the
ratio shows what the broad phase buys. Prints one line per setting.
"""
from __future__ import annotations

import argparse
import time

import torch

from rubik_dataset import geometry as G
from rubik_dataset.builder import render as Rd
from rubik_dataset.builder import synth
from rubik_dataset.builder import world as W


def _cameras(plan, n):
    frames = plan.frames[:: max(1, len(plan.frames) // n)][:n]
    return [(f.channel, G.invert_pose(f.world_from_ego_true @ synth.ego_from_camera(f.channel))) for f in frames]


def _naive(world, K, T, h, w, device):
    o, d, dc = Rd.camera_rays(K, T, h, w, device)
    hit = W.intersect(world, o, d, None, box_group=10 ** 9)
    Rd.shade(world, hit, o, d, float(K[0, 0]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="320x180,400x225")
    ap.add_argument("--images", type=int, default=6, help="images per size")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    plan = synth.plan_scene(0, 0, 2.0, 12, 2.0)
    cams = _cameras(plan, args.images)
    print(f"device={args.device} threads={args.threads} primitives: {len(plan.world.prims.box_lo)} boxes, "
          f"{len(plan.world.prims.cyl)} cylinders, {len(plan.world.prims.sph)} spheres")
    for size in args.sizes.split(","):
        w, h = (int(x) for x in size.split("x"))
        Rd.render_camera(plan.world, synth.intrinsics(cams[0][0], w, h), cams[0][1], h, w, device=args.device)
        t, c = time.perf_counter(), time.process_time()
        for ch, T in cams:
            Rd.render_camera(plan.world, synth.intrinsics(ch, w, h), T, h, w, device=args.device)
        fast = (time.perf_counter() - t) / len(cams)
        cpu = (time.process_time() - c) / len(cams)  # robust to other load on a shared machine
        t = time.perf_counter()
        for ch, T in cams[:2]:
            _naive(plan.world, synth.intrinsics(ch, w, h), T, h, w, args.device)
        naive = (time.perf_counter() - t) / 2
        n_test = len(plan.frames)
        print(f"{w}x{h}: {1 / fast:6.2f} images/s ({fast * 1000:.0f} ms/image wall, {cpu * 1000:.0f} ms CPU; "
              f"{w * h / fast / 1e6:.2f} Mrays/s); "
              f"no broad phase {1 / naive:6.2f} images/s -> speed-up x{naive / fast:.1f}; "
              f"TEST_PRESET-sized scene ({n_test} images) ~{n_test * fast:.0f} s wall, {n_test * cpu:.0f} CPU-s")



if __name__ == "__main__":
    main()
