"""What a full build costs: unit costs measured here, local vs Ray on a multi-scene world, and
the projection of the paper's test split and a train-split curriculum.

    python benchmarks/bench_scale.py                       # everything (~25-40 min on 2 cores)
    python benchmarks/bench_scale.py --parts executors     # local vs Ray only
    python benchmarks/bench_scale.py --parts projection --from results/scale.json   # re-project saved numbers

Parts:
1. `units` — per-unit costs on this machine:
   - lift: seconds per image of one short embedded-world scene rendered at nuScenes' native
     1600×900 (and at 400×225 for comparison), wall and CPU, with the default lift settings;
   - depth: seconds per image per provider on CPU: `truth` (read + edge-preserving resize +
     normals, 1600×900 -> 400×225) and Depth Anything V2 *Large*-sized (the real architecture,
     ViT-L/14 backbone, randomly initialised from its config since no weights can be
     downloaded here: the compute is the real one) at its 518-px input;
   - co-visibility: pairs/s per core (1 thread) at 400×225 with the native kernel, B = 64;
   - release bytes per pair (pairs config, and all configs), from a release built at 400×225.
2. `executors` — one world of 6 tiny scenes built from scratch with the local executor and with
   Ray with 1 and with 2 CPUs: wall time per stage and the speed-up of the per-scene stages.
3. `projection` — from those figures: wall time per stage of the test split (85 scenes ×
   ~1,400 images, 4.2 M candidate pairs after pruning) and of a 700-scene train split
   (~1 M images, ~35 M candidates) on (a) this machine and (b) 16 nodes × 32 cores with 8
   GPUs, and what bounds each stage. GPU depth throughput is not measured here (no GPU): it
   is an assumption (`--gpu-images-per-s`), printed as such.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from rubik_dataset.builder import build, lift
from rubik_dataset.builder.depth import stage as depth_stage
from rubik_dataset.builder.depth.registry import make_provider
from rubik_dataset.builder.executors import LocalExecutor
from rubik_dataset.covisibility import pair_criteria
from rubik_dataset.geometry import relative_pose
from rubik_dataset.world import synth

TEST_SPLIT = {"scenes": 85, "images_per_scene": 1400, "candidates": 4.2e6, "released_pairs": 33 * 500}
TRAIN_SPLIT = {"scenes": 700, "images_per_scene": 1400, "candidates": 4.2e6 * 700 / 85, "released_pairs": 33 * 5000}
CLUSTER = {"nodes": 16, "cores_per_node": 32, "gpus": 8}
UNIT_LIFT = {"min_extent_m": 0.5}  # the default lift otherwise
LIFT_THREADS = 2  # COLMAP threads per scene (SfmOptions.num_threads): a lift task's CPU request


def _timed(fn):
    t, c = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - t, time.process_time() - c


def _children_cpu() -> float:
    r = os.times()
    return r.children_user + r.children_system


# --------------------------------------------------------------------------- 1. units
def unit_lift(tmp: Path, duration: float) -> dict:
    out = {}
    for w, h in ((1600, 900), (400, 225)):
        world, t_render, _ = _timed(lambda: synth.main(tmp / f"world-{w}", scenes=1, seed=3, width=w, height=h,
                                                       duration=duration, workers=2, progress=False))
        n = len(json.loads((world / "v1.0-synth" / "sample_data.json").read_text()))
        c0 = _children_cpu()
        # a 0.5 s scene spans ~1.3 m (the ego may be stopping): below the lift's 2 m gate against
        # static vehicles, which is about fixing the scale, not about cost; the units below need the scene
        stats, wall, cpu = _timed(lambda: lift.main(world, tmp / f"lift-{w}", conf=UNIT_LIFT, progress=False))
        st = next(iter(stats.values()))
        out[f"{w}x{h}"] = {"images": n, "render_s_per_image": t_render / n, "lift_s_per_image": wall / n,
                           "lift_cpu_s_per_image": (cpu + _children_cpu() - c0) / n, "status": st["status"],
                           "registered": st.get("n_registered"), "sfm_time_s": st.get("sfm_time_s")}
        print(f"[lift] {w}×{h}: {n} images, render {t_render / n:.2f} s/img, lift {wall / n:.2f} s/img wall "
              f"({st['status']}, {st.get('n_registered')} registered)", flush=True)
    return out


def _dav2_large_config():
    from transformers import DepthAnythingConfig, Dinov2Config

    backbone = Dinov2Config(hidden_size=1024, num_hidden_layers=24, num_attention_heads=16, intermediate_size=4096,
                            patch_size=14, image_size=518, out_features=["stage5", "stage12", "stage18", "stage24"],
                            reshape_hidden_states=False)
    return DepthAnythingConfig(backbone_config=backbone, reassemble_hidden_size=1024,
                               neck_hidden_sizes=[256, 512, 1024, 1024], fusion_hidden_size=256,
                               head_hidden_size=32, depth_estimation_type="relative")


def unit_depth(world: Path, lifted: Path, reps: int) -> dict:
    out = {}
    items = depth_stage.lifted_images(world, lifted)[:reps]
    prov = make_provider("truth", None, world)
    res = (400, 225)
    _, wall, cpu = _timed(lambda: [prov.predict([it.request], res) for it in items])
    out["truth"] = {"s_per_image": wall / len(items), "cpu_s_per_image": cpu / len(items)}
    print(f"[depth] truth (1600×900 -> 400×225): {wall / len(items):.3f} s/img", flush=True)
    try:
        from transformers import DepthAnythingForDepthEstimation
    except ImportError:
        print("[depth] transformers missing: Depth Anything V2 skipped")
        return out
    torch.manual_seed(0)
    model = DepthAnythingForDepthEstimation(_dav2_large_config()).eval()
    n_params = sum(p.numel() for p in model.parameters())
    x = torch.randn(1, 3, 518, 924)  # DAv2's processor: short side 518, sides multiple of 14, 16:9 kept
    with torch.no_grad():
        model(pixel_values=x)  # warm-up
        times = []
        for _ in range(3):
            t = time.perf_counter()
            model(pixel_values=x)
            times.append(time.perf_counter() - t)
    s = statistics.median(times)
    out["depth-anything-v2-large (random init)"] = {"s_per_image": s, "params_m": n_params / 1e6,
                                                    "threads": torch.get_num_threads()}
    print(f"[depth] Depth Anything V2 Large architecture ({n_params / 1e6:.0f} M params, random weights), "
          f"518×924 input, {torch.get_num_threads()} threads: {s:.2f} s/img", flush=True)
    return out


def unit_covisibility(world: Path, lifted: Path, tmp: Path, batch: int = 64, rounds: int = 3) -> dict:
    cache = depth_stage.main(world, lifted, tmp / "depth-cov", provider="truth", resolution=(400, 225), progress=False)
    items = depth_stage.lifted_images(world, lifted)
    recs = [depth_stage.load_depth(cache, it.request.filename) for it in items]
    _, images = lift.load_lifted(lifted, items[0].scene)
    pose = {im.filename: im.cam_from_world for im in images if im.cam_from_world is not None}
    rng = np.random.default_rng(0)
    n = len(recs)
    i = rng.integers(0, n, batch)
    j = np.minimum(i + rng.integers(1, 12, batch), n - 1)
    D1 = torch.from_numpy(np.stack([recs[k].depth for k in i]))
    D2 = torch.from_numpy(np.stack([recs[k].depth for k in j]))
    N1 = torch.from_numpy(np.stack([recs[k].normals for k in i]))
    N2 = torch.from_numpy(np.stack([recs[k].normals for k in j]))
    K1 = torch.from_numpy(np.stack([recs[k].K for k in i]))
    K2 = torch.from_numpy(np.stack([recs[k].K for k in j]))
    T = torch.from_numpy(relative_pose(np.stack([pose[items[k].request.filename] for k in i]),
                                       np.stack([pose[items[k].request.filename] for k in j])))
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        pair_criteria(D1, D2, K1, K2, T, N1, N2)  # warm-up (builds the kernel once)
        rates = []
        for _ in range(rounds):
            _, wall, cpu = _timed(lambda: pair_criteria(D1, D2, K1, K2, T, N1, N2))
            rates.append(batch / cpu)
    finally:
        torch.set_num_threads(before)
    r = statistics.median(rates)
    print(f"[co-visibility] 400×225, B = {batch}, 1 thread: {r:.0f} pairs per CPU-second "
          f"(range {min(rates):.0f}-{max(rates):.0f})", flush=True)
    return {"pairs_per_core_s": r, "range": [min(rates), max(rates)]}


def unit_release_bytes(world: Path, lifted: Path, tmp: Path) -> dict:
    work = tmp / "work-bytes"
    conf = build.BuildConfig(split=None, scenes="all", depth="truth", resolution=(400, 225), pairs_per_box=20,
                             device="cpu", version="0.0.0-bench", lift=UNIT_LIFT)
    shutil.copytree(lifted, build.lift_folder(work, conf))
    rel = build.main(world, tmp / "release-bytes", conf, work_dir=work, progress=False, overwrite=True)
    man = json.loads((rel / "manifest.json").read_text())
    n = man["counts"]["pairs"]
    size = {c: sum(v["bytes"] for k, v in man["files"].items() if k.startswith(f"data/{c}/"))
            for c in ("pairs", "images", "depth")}
    out = {"pairs": n, "bytes_per_pair_pairs_config": size["pairs"] / n,
           "bytes_per_pair_all": sum(size.values()) / n}
    print(f"[release] 400×225 maps: {out['bytes_per_pair_pairs_config']:.0f} B/pair (pairs config), "
          f"{out['bytes_per_pair_all']:.0f} B/pair (all configs), {n} pairs", flush=True)
    return out


# --------------------------------------------------------------------------- 2. executors
def executors(tmp: Path, scenes: int, size: tuple[int, int], duration: float) -> dict:
    world = synth.main(tmp / "world-multi", scenes=scenes, seed=11, width=size[0], height=size[1],
                       duration=duration, workers=2, progress=False)
    conf = build.BuildConfig(split=None, scenes="all", good_weather=False, depth="truth",
                             resolution=(size[0] // 2, size[1] // 2), pairs_per_box=10, chunk_pairs=256,
                             lift={"num_threads": 1}, device="cpu", version="0.0.0-scale")
    out = {}
    runs = [("local, 1 worker", "local", 1), ("ray, 1 CPU", "ray", 1), ("ray, 2 CPUs", "ray", 2)]
    releases = {}
    for label, kind, cpus in runs:
        work = tmp / f"work-{kind}-{cpus}"
        shutil.rmtree(work, ignore_errors=True)
        if kind == "local":
            ex = LocalExecutor(workers=cpus)
        else:
            from rubik_dataset.builder.ray_executor import RayExecutor

            ex = RayExecutor(num_cpus=cpus, object_store_memory=300 * 1024 * 1024)
        try:
            t0 = time.perf_counter()
            rel = build.main(world, tmp / f"release-{kind}-{cpus}", conf, work_dir=work, progress=False,
                             overwrite=True, executor=ex)
            wall = time.perf_counter() - t0
        finally:
            ex.close()
        man = json.loads((rel / "manifest.json").read_text())
        out[label] = {"wall_s": wall, "stages": man["build"]["stage_seconds"],
                      "units": man["build"]["executor_stages"]}
        releases[label] = {k: v["sha256"] for k, v in man["files"].items()}
        st = man["build"]["stage_seconds"]
        print(f"[executors] {label}: {wall:.1f} s (" + ", ".join(f"{k} {v:.1f}" for k, v in st.items()) + ")",
              flush=True)
    one, two = out["ray, 1 CPU"]["stages"], out["ray, 2 CPUs"]["stages"]
    speed = {k: one[k] / max(two[k], 1e-9) for k in ("lift", "depth", "pairs", "dense")}
    out["speedup_ray_1_to_2"] = speed
    print("[executors] Ray 1 -> 2 CPUs speed-up per stage: " + ", ".join(f"{k} {v:.2f}×" for k, v in speed.items()))
    print(f"[executors] lift of {scenes} scenes: per-scene scaling {speed['lift']:.2f}× "
          f"(target >= 1.7×: {'met' if speed['lift'] >= 1.7 else 'NOT met'})")
    print("[executors] lifts differ run to run (COLMAP's threads), so the releases are compared per stage: "
          "see tests/test_ray.py for byte-identity given one lift cache")
    return out


# --------------------------------------------------------------------------- 3. projection
def _fmt_h(s: float) -> str:
    return f"{s / 3600:.1f} h" if s >= 3600 else f"{s / 60:.1f} min" if s >= 60 else f"{s:.0f} s"


def projection(units: dict, gpu_rate: float, lift_scaling: float) -> dict:
    lift_cpu = units["lift"]["1600x900"]["lift_cpu_s_per_image"]  # CPU-seconds per image at native size
    lift_wall = units["lift"]["1600x900"]["lift_s_per_image"]  # wall per image of one scene, LIFT_THREADS threads
    truth = units["depth"]["truth"]["s_per_image"]
    dav2_entry = units["depth"].get("depth-anything-v2-large (random init)", {})
    dav2, dav2_threads = dav2_entry.get("s_per_image"), dav2_entry.get("threads", 1)
    cov = units["covisibility"]["pairs_per_core_s"]
    out = {}
    print("\n[projection] wall time per stage (CPU-seconds / usable cores; GPU rate assumed)")
    print(f"{'split':<8} {'machine':<28} {'lift':>10} {'depth (2 models)':>17} {'co-visibility':>14} {'total':>10}  "
          "bound by")
    for name, split in (("test", TEST_SPLIT), ("train", TRAIN_SPLIT)):
        images = split["scenes"] * split["images_per_scene"]
        cluster = f"{CLUSTER['nodes']} × {CLUSTER['cores_per_node']} cores + {CLUSTER['gpus']} GPUs"
        for machine, cores, gpus in (("this machine (2 cores)", 2, 0),
                                     (cluster, CLUSTER["nodes"] * CLUSTER["cores_per_node"], CLUSTER["gpus"])):
            # lift: scenes are independent tasks of LIFT_THREADS threads each; the measured 1 -> 2 worker
            # speed-up gives the efficiency. A scene is one task, so the stage takes at least
            # ceil(scenes / task slots) scene lifts one after the other, each at the measured wall time
            # per image (with fewer scenes than slots the cluster waits for its longest scene)
            cpu_bound = images * lift_cpu / (cores * lift_scaling / 2)
            waves = math.ceil(split["scenes"] / max(1, cores // LIFT_THREADS))
            lift_s = max(cpu_bound, waves * split["images_per_scene"] * lift_wall)
            if gpus:
                depth_s = images * 2 / (gpus * gpu_rate)  # UniDepth + DAv2 per image
            else:  # two ViT-L models per image, CPU-seconds = wall × the threads it ran on
                depth_s = images * 2 * (dav2 or truth) * dav2_threads / cores
            cov_s = split["candidates"] / (cov * cores)
            total = lift_s + depth_s + cov_s
            bound = max((("lift (CPU)", lift_s), ("depth (GPU)" if gpus else "depth (CPU)", depth_s),
                         ("co-visibility (CPU)", cov_s)), key=lambda x: x[1])[0]
            out[f"{name} / {machine}"] = {"lift_s": lift_s, "depth_s": depth_s, "covisibility_s": cov_s,
                                          "total_s": total, "bound": bound}
            print(f"{name:<8} {machine:<28} {_fmt_h(lift_s):>10} {_fmt_h(depth_s):>17} {_fmt_h(cov_s):>14} "
                  f"{_fmt_h(total):>10}  {bound}")
    print(f"(lift: {lift_cpu:.2f} CPU-s/image and {lift_wall:.2f} s/image wall per scene at 1600×900 measured on a "
          f"{units['lift']['1600x900']['images']}-image scene, one scene per {LIFT_THREADS}-thread task, linear in "
          "images: a lower bound, mapping grows faster than linearly with a scene's size; "
          "depth on CPU: the ViT-L cost measured here ×2 "
          f"models; depth on GPU: ASSUMED {gpu_rate:g} images/s per GPU per model, not measured; co-visibility: "
          f"{cov:.0f} pairs per core-second measured; sampling and writing the release (driver, ~16.5 k / "
          f"165 k pairs) take seconds to minutes and are left out)")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--parts", default="units,executors,projection")
    ap.add_argument("--out", type=Path, default=None, help="keep the worlds/releases here (default: a temp folder)")
    ap.add_argument("--save", type=Path, default=Path("benchmarks/results/scale.json"), help="measured numbers (JSON)")
    ap.add_argument("--from", dest="load", type=Path, default=None, help="re-project numbers saved by an earlier run")
    ap.add_argument("--native-duration", type=float, default=0.5, help="seconds of the 1600×900 scene (default 0.5)")
    ap.add_argument("--scenes", type=int, default=6, help="scenes of the executors' world (default 6)")
    ap.add_argument("--gpu-images-per-s", type=float, default=10.0,
                    help="ASSUMED depth-model throughput per GPU at 1600×900 (no GPU here to measure it)")
    args = ap.parse_args()
    parts = set(args.parts.split(","))
    tmp = args.out or Path(tempfile.mkdtemp(prefix="bench_scale_"))
    tmp.mkdir(parents=True, exist_ok=True)
    results = json.loads(args.load.read_text()) if args.load else {}
    if "units" in parts:
        lift_units = unit_lift(tmp, args.native_duration)
        world, lifted = tmp / "world-1600", tmp / "lift-1600"
        results["units"] = {"lift": lift_units, "depth": unit_depth(world, lifted, 6),
                            "covisibility": unit_covisibility(world, lifted, tmp),
                            "release": unit_release_bytes(tmp / "world-400", tmp / "lift-400", tmp)}
    if "executors" in parts:
        results["executors"] = executors(tmp, args.scenes, (160, 90), 1.5)
    if "projection" in parts and "units" in results:
        scaling = results.get("executors", {}).get("speedup_ray_1_to_2", {}).get("lift", 1.8)
        results["projection"] = projection(results["units"], args.gpu_images_per_s, scaling)
    args.save.parent.mkdir(parents=True, exist_ok=True)
    args.save.write_text(json.dumps(results, indent=1, default=float))
    print(f"\nsaved {args.save}")
    if args.out is None:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
