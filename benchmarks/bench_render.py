"""Rendering throughput of the embedded world (images/s), against a baseline measured in the same run.

    python benchmarks/bench_render.py                          # 400×225 and 800×450, CPU, 1 thread
    python benchmarks/bench_render.py --reference-rev cf80ab4  # baseline = rubik_dataset/world/ at that commit
    python benchmarks/bench_render.py --sizes 480x270 --device cuda --threads 2 --json

Baseline (same run, interleaved with the current code so that load on a shared
machine hits both alike):
  * with --reference-rev REV: the world package `rubik_dataset/world/` as committed at
    REV (`git archive`), imported as a throw-away package `rubik_world_ref`; each
    renderer draws its own world's TEST_PRESET scene (same seed, the same frame indices):
    the exact old-vs-new cost per image;
  * otherwise: the current world and shading with the simplest intersection (every ray
    against every primitive, no tiles, no culling, no nearest-first groups), i.e. what
    the broad phase buys.
The current renderer runs as `rubik synth` does: traffic at the frame's timestamp and
the camera's response (metering, white balance, vignetting, noise). Times are CPU
seconds (time.process_time), robust to other jobs on the machine; wall times are
printed too. Without --reference-rev it also prints how far the baseline's depth and
RGB are from the current ones. `--json` prints a last line of JSON for other scripts.
"""
from __future__ import annotations

import argparse
import importlib
import io
import json
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from rubik_dataset import geometry as G
from rubik_dataset.world import camera as CAM
from rubik_dataset.world import raycast as RC
from rubik_dataset.world import render as Rd
from rubik_dataset.world import rig
from rubik_dataset.world import traffic as TR
from rubik_dataset.world.plan import plan_scene

REPO = Path(__file__).resolve().parents[1]
REF_PACKAGE = "rubik_world_ref"


def reference_world(rev: str, tmp: Path) -> Path:
    """Extract `rubik_dataset/world/` at git revision `rev` into tmp/rubik_world_ref (its imports of
    itself rewritten) and return `tmp`, the folder to put on sys.path."""
    tar = subprocess.run(["git", "-C", str(REPO), "archive", rev, "rubik_dataset/world"], check=True,
                         capture_output=True).stdout
    pkg = tmp / REF_PACKAGE
    pkg.mkdir(parents=True)
    with tarfile.open(fileobj=io.BytesIO(tar)) as tf:
        for m in tf.getmembers():
            if m.isfile() and m.name.endswith(".py"):
                src = tf.extractfile(m).read().decode()
                (pkg / Path(m.name).name).write_text(src.replace("rubik_dataset.world", REF_PACKAGE))
    if not (pkg / "render.py").is_file():
        raise SystemExit(f"{rev} has no rubik_dataset/world/render.py (older layouts are not supported)")
    return tmp


def _frames(plan, n):
    frames = plan.frames[:: max(1, len(plan.frames) // n)][:n]
    return [(f, G.invert_pose(f.world_from_ego_true @ rig.ego_from_camera(f.channel))) for f in frames]


def _current(plan, f, T, h, w, device):
    K = rig.intrinsics(f.channel, w, h)
    return Rd.render_camera(plan.world, K, T, h, w, device=device, time_us=f.timestamp,
                            response=CAM.camera_response(plan.world_seed, f.channel, f.timestamp))


def _naive(plan, f, T, h, w, device):
    """Every ray against every primitive (no tiles, no culling), current shading."""
    K = rig.intrinsics(f.channel, w, h)
    world = TR.world_at(plan.world, f.timestamp)
    o, d, dc = Rd.camera_rays(K, T, h, w, device)
    hit = RC.intersect(world, o, d, None, box_group=10 ** 9)
    rad = Rd.shade(world, hit, o, d, float(min(K[0, 0], K[1, 1])))
    rgb = CAM.develop(rad, CAM.camera_response(plan.world_seed, f.channel, f.timestamp), K, h, w)
    return Rd.Rendered(rgb, (hit.t * dc[:, 2]).reshape(h, w).float().cpu().numpy(), None)


def _timed(fn, *args):
    t, c = time.perf_counter(), time.process_time()
    out = fn(*args)
    return out, time.perf_counter() - t, time.process_time() - c


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="400x225,800x450", help="comma-separated WxH (default: %(default)s)")
    ap.add_argument("--images", type=int, default=6, help="images per size (default: %(default)s)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (default: %(default)s)")
    ap.add_argument("--reference-rev", default=None,
                    help="git revision whose rubik_dataset/world/ is the baseline (default: no-broad-phase path)")
    ap.add_argument("--no-baseline", action="store_true", help="time the current renderer only")
    ap.add_argument("--json", action="store_true", help="print a JSON summary as the last line")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    plan = plan_scene(0, 0, 2.0, 12, 2.0)  # the TEST_PRESET scene
    cams = _frames(plan, args.images)
    summary = {}
    with tempfile.TemporaryDirectory() as tmp:
        if args.reference_rev:
            sys.path.insert(0, str(reference_world(args.reference_rev, Path(tmp))))
            ref_render = importlib.import_module(f"{REF_PACKAGE}.render")
            ref_plan = importlib.import_module(f"{REF_PACKAGE}.plan").plan_scene(0, 0, 2.0, 12, 2.0)
            ref_cams = _frames(ref_plan, args.images)

            def base(k, h, w):
                f, T = ref_cams[k]
                return ref_render.render_camera(ref_plan.world, rig.intrinsics(f.channel, w, h), T, h, w,
                                                device=args.device)
            base_name = f"rubik_dataset/world@{args.reference_rev} (its own world)"
        elif args.no_baseline:
            def base(k, h, w):
                return None
            base_name = "none"
        else:
            def base(k, h, w):
                return _naive(plan, *cams[k], h, w, args.device)
            base_name = "no broad phase"
        p = plan.world.prims
        print(f"device={args.device} threads={args.threads} baseline={base_name}; primitives: {len(p.box_lo)} "
              f"boxes (+{len(plan.world.traffic.movers)} moving vehicles), {len(p.cyl)} cylinders, "
              f"{len(p.sph)} spheres")
        for size in args.sizes.split(","):
            w, h = (int(x) for x in size.split("x"))
            _current(plan, *cams[0], h, w, args.device)  # warm-up
            base(0, h, w)
            new_w = new_c = old_w = old_c = 0.0
            d_depth, d_rgb = [], []
            for k in range(len(cams)):  # interleaved: both see the same machine load
                a, tw, tc = _timed(_current, plan, *cams[k], h, w, args.device)
                new_w, new_c = new_w + tw, new_c + tc
                b, tw, tc = _timed(base, k, h, w)
                old_w, old_c = old_w + tw, old_c + tc
                if b is not None and not args.reference_rev:
                    fin = np.isfinite(a.depth) & np.isfinite(b.depth)
                    d_depth.append(float(np.median(np.abs(a.depth[fin] - b.depth[fin]) / a.depth[fin])))
                    d_rgb.append(float(np.abs(a.rgb.astype(np.int16) - b.rgb).mean()))
            n = len(cams)
            old_c, old_w = max(old_c, 1e-9), max(old_w, 1e-9)
            diff = (f"; vs baseline: median depth rel. diff {np.median(d_depth):.1e}, mean |RGB diff| "
                    f"{np.mean(d_rgb):.2f}/255" if d_depth else "")
            print(
                f"{w}x{h}: {n / new_c:6.2f} images/s CPU ({new_c / n * 1000:.0f} ms CPU, "
                f"{new_w / n * 1000:.0f} ms wall per image); baseline {n / old_c:6.2f} images/s CPU "
                f"({old_c / n * 1000:.0f} ms CPU) -> current/baseline cost x{new_c / old_c:.2f} CPU, "
                f"x{new_w / old_w:.2f} wall{diff}; TEST_PRESET scene ({len(plan.frames)} images) "
                f"~{len(plan.frames) * new_c / n:.0f} CPU-s", flush=True
            )
            summary[size] = {"new_ms": new_c / n * 1000, "ref_ms": old_c / n * 1000, "new_wall_ms": new_w / n * 1000,
                             "ref_wall_ms": old_w / n * 1000}
    if args.json:
        print(json.dumps(summary))


if __name__ == "__main__":
    main()
