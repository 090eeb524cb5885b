"""The embedded procedural world, written exactly like a nuScenes tree (plus exact truth).

    rubik synth --out data/world --scenes 2 --seed 0
    python -m rubik_dataset.world.synth --out data/world --scenes 1 --duration 2

Layout (as nuScenes, version folder `v1.0-synth`):

    samples/CAM_*/<log>__CAM_*__<µs>.jpg     keyframes (2 Hz)
    sweeps/CAM_*/<log>__CAM_*__<µs>.jpg      the other camera frames (12 Hz in all)
    maps/<token>.png                         semantic prior (road + sidewalk), 0.1 m/pixel
    v1.0-synth/*.json                        the 13 nuScenes tables (empty where nothing applies)
    truth/cameras.parquet                    exact K, 6-DoF cam_from_world, depth/normal paths
    truth/depth/CAM_*/<stem>.npy             float32 z-depth in metres, inf = sky
    truth/normals/CAM_*/<stem>.npy           float32 H×W×3 unit normals, camera frame, facing it
    truth/scenes.json                        per scene: world seed, weather, terrain statistics

As in nuScenes, `ego_pose` is planar (z = 0, yaw-only quaternion w-x-y-z) and
`calibrated_sensor` holds the nominal rig. The true camera pose is the ego resting
on the bumpy terrain (height, pitch, roll under the car) composed with the same
rig: `cam_from_world = inv(world_from_ego_true @ ego_from_cam)`. The ground's
mean plane along the route is z = 0 with no net grade, so the planar poses are
unbiased. Output is deterministic for a seed (byte-identical files).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa

from rubik_dataset import geometry as G
from rubik_dataset.caching import config_key, write_parquet_atomic, write_text_atomic
from rubik_dataset.conventions import CAMERA_CHANNELS
from rubik_dataset.errors import RubikError
from rubik_dataset.stage import StageDir
from rubik_dataset.world import camera as CAM
from rubik_dataset.world import render as Rd
from rubik_dataset.world import scene as W
from rubik_dataset.world.plan import TERRAIN_AMPLITUDE_M, plan_scene
from rubik_dataset.world.rig import ego_from_camera, intrinsics
from rubik_dataset.world.tables import VERSION, build_tables, token, write_map


# --------------------------------------------------------------------------- rendering
def _render_one(world: W.World, job, root: Path, width: int, height: int, jpeg_quality: int, device) -> None:
    from PIL import Image

    filename, K, T, depth_rel, normals_rel, time_us, response, blur = job
    img = Rd.render_camera(world, K, T, height, width, device=device, time_us=time_us, response=response, blur=blur)
    jpg = root / filename
    jpg.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(img.rgb).save(jpg, quality=jpeg_quality)
    for rel, arr in ((depth_rel, img.depth), (normals_rel, img.normals)):
        p = root / "truth" / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        np.save(p, arr.astype(np.float32))


def _worker_init(threads: int) -> None:
    import torch

    torch.set_num_threads(threads)


def _worker_run(args) -> str:
    _render_one(*args)
    return args[1][0]


def _render_jobs(world, jobs, root, width, height, jpeg_quality, device, threads, workers, desc) -> None:
    from tqdm import tqdm

    bar = tqdm(total=len(jobs), desc=desc, unit="img", disable=not desc)
    if workers <= 1:
        for job in jobs:
            _render_one(world, job, root, width, height, jpeg_quality, device)
            bar.update()
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        ctx = mp.get_context("spawn" if device and str(device).startswith("cuda") else None)
        with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_worker_init, initargs=(threads or 1,)) as ex:
            args = [(world, job, root, width, height, jpeg_quality, device) for job in jobs]
            for _ in ex.map(_worker_run, args, chunksize=4):
                bar.update()
    bar.close()


# --------------------------------------------------------------------------- main
def _config_key(**kw) -> str:
    return config_key(kw, length=16)


def main(out_dir, scenes: int = 2, seed: int = 0, width: int = 400, height: int = 225, *,
         duration: float = 6.0, fps: int = 12, keyframe_hz: float = 2.0, jpeg_quality: int = 92,
         device: str | None = None, threads: int | None = None, workers: int = 1, progress: bool = True,
         terrain_amplitude: float = TERRAIN_AMPLITUDE_M, motion_blur_ms: float = 0.0, blur_samples: int = 3,
         noise_dn: float = 1.2) -> Path:
    """Write the embedded world as a nuScenes tree at `out_dir` and return `out_dir`.

    Scenes already rendered with the same settings (truth/progress/<scene>/, a StageDir) are
    skipped, so an interrupted run resumes; the tables are rewritten every time.
    `workers` > 1 renders images in that many processes (one torch thread each): the
    renderer runs many small tensor ops, so processes scale better than threads.
    `motion_blur_ms` > 0 averages `blur_samples` instants of an exposure that long (costs
    `blur_samples` renders per image; off by default); `noise_dn` is the sensor noise."""
    import torch

    if scenes < 1:
        raise ValueError(f"scenes={scenes}: need at least one scene")
    if width < 16 or height < 16:
        raise ValueError(f"image size {width}×{height} is too small (minimum 16×16)")
    # One thread by default: the renderer issues many small tensor ops, for which
    # intra-op threads mostly wait on each other (10× slower on a busy machine).
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(int(threads or 1))
    try:
        return _main(out_dir, scenes, seed, width, height, duration, fps, keyframe_hz, jpeg_quality, device,
                     threads or 1, workers, progress, terrain_amplitude, float(motion_blur_ms), int(blur_samples),
                     float(noise_dn))
    finally:
        torch.set_num_threads(previous_threads)


def _main(out_dir, scenes, seed, width, height, duration, fps, keyframe_hz, jpeg_quality, device, threads,
          workers, progress, terrain_amplitude, motion_blur_ms, blur_samples, noise_dn) -> Path:
    root = Path(out_dir)
    root.mkdir(parents=True, exist_ok=True)
    if motion_blur_ms < 0 or blur_samples < 1:
        raise ValueError(f"motion_blur_ms={motion_blur_ms} must be >= 0 and blur_samples={blur_samples} >= 1")
    blur_on = motion_blur_ms > 0 and blur_samples > 1
    key = _config_key(seed=seed, width=width, height=height, duration=duration, fps=fps,
                      keyframe_hz=keyframe_hz, jpeg_quality=jpeg_quality, terrain=terrain_amplitude, format=2,
                      blur=[motion_blur_ms, blur_samples] if blur_on else None, noise=noise_dn)
    plans = [plan_scene(i, seed, duration, fps, keyframe_hz, terrain_amplitude=terrain_amplitude)
             for i in range(scenes)]
    truth = root / "truth"
    (root / "maps").mkdir(exist_ok=True)
    rows = []
    Ks = {ch: intrinsics(ch, width, height) for ch in CAMERA_CHANNELS}
    cams = {ch: ego_from_camera(ch) for ch in CAMERA_CHANNELS}
    for plan in plans:
        # a scene rendered with other settings is re-rendered (the output folder is the world itself)
        sd = StageDir(truth / "progress" / plan.name, "synth", {"stage": "synth", "config_key": key},
                      refresh=True).open()
        done = sd.done() is not None
        jobs = []
        for f in plan.frames:
            stem = Path(f.filename).stem
            depth_rel = f"depth/{f.channel}/{stem}.npy"
            normals_rel = f"normals/{f.channel}/{stem}.npy"
            T = G.invert_pose(f.world_from_ego_true @ cams[f.channel])
            rows.append(
                {
                    "filename": f.filename,
                    "scene": plan.name,
                    "channel": f.channel,
                    "timestamp": f.timestamp,
                    "is_key_frame": f.is_key_frame,
                    "width": width,
                    "height": height,
                    "K": Ks[f.channel].tolist(),
                    "cam_from_world": T.tolist(),
                    "world_from_ego": f.world_from_ego_true.tolist(),
                    "depth": depth_rel,
                    "normals": normals_rel,
                }
            )
            blur = ()
            if blur_on:  # the other instants of the exposure (the timestamp itself is the truth's)
                times = [t for t in CAM.exposure_times(f.timestamp, motion_blur_ms, blur_samples) if t != f.timestamp]
                blur = tuple((G.invert_pose(plan.ego_true_at(t) @ cams[f.channel]), t) for t in times)
            response = CAM.camera_response(plan.world_seed, f.channel, f.timestamp, noise_dn)
            jobs.append((f.filename, Ks[f.channel], T, depth_rel, normals_rel, f.timestamp, response, blur))
        if done:
            continue
        _render_jobs(
            plan.world,
            jobs,
            root,
            width,
            height,
            jpeg_quality,
            device,
            threads,
            workers,
            progress and f"synth {plan.name}",
        )
        write_map(plan.world, root / "maps" / f"{token(seed, 'map', plan.index)}.png")
        sd.finish({"config_key": key, "n_images": len(plan.frames)})

    tables = build_tables(plans, seed, width, height)
    vdir = root / VERSION
    vdir.mkdir(exist_ok=True)
    for name, records in tables.items():  # atomic: a reader never sees a half-written table
        write_text_atomic(vdir / f"{name}.json", json.dumps(records, indent=1) + "\n")
    mat = pa.list_(pa.list_(pa.float64()))
    schema = pa.schema(
        [
            ("filename", pa.string()),
            ("scene", pa.string()),
            ("channel", pa.string()),
            ("timestamp", pa.int64()),
            ("is_key_frame", pa.bool_()),
            ("width", pa.int32()),
            ("height", pa.int32()),
            ("K", mat),
            ("cam_from_world", mat),
            ("world_from_ego", mat),
            ("depth", pa.string()),
            ("normals", pa.string()),
        ]
    )
    write_parquet_atomic(pa.Table.from_pylist(rows, schema=schema), truth / "cameras.parquet")
    scenes_info = {
        p.name: {
            "world_seed": p.world_seed,
            "weather": p.weather,
            "description": p.description,
            "route_length_m": p.world.route.length,
            "terrain_amplitude_m": float(np.sum(p.world.terrain.amp)),
            "ego_wait_s": p.drive.wait,
            "stopped_s_in_window": float(max(0.0, min(p.drive.wait, p.t_first + duration) - max(0.0, p.t_first))),
            "moving_vehicles": len(p.world.traffic.movers),
        }
        for p in plans
    }
    write_text_atomic(truth / "scenes.json", json.dumps(scenes_info, indent=1, sort_keys=True) + "\n")
    return root


# --------------------------------------------------------------------------- CLI
def configure_cli(parser) -> None:
    parser.description = (
        "Generate the embedded procedural world as a nuScenes tree (v1.0-synth) with exact truth/ "
        "(6-DoF poses, depth, normals).\n\nexample:\n  rubik synth --out data/world --scenes 2 --seed 0\n"
        "  rubik synth --out data/tiny --scenes 1 --width 320 --height 180 --duration 2"
    )
    parser.add_argument("--out", required=True, help="output folder (the nuScenes root)")
    parser.add_argument("--scenes", type=int, default=2, help="number of scenes (every third one is rain/night)")
    parser.add_argument("--seed", type=int, default=0, help="world seed; outputs are byte-identical per seed")
    parser.add_argument("--width", type=int, default=400, help="image width in pixels (default 400)")
    parser.add_argument("--height", type=int, default=225, help="image height in pixels (default 225)")
    parser.add_argument("--duration", type=float, default=6.0, help="seconds of driving per scene (default 6)")
    parser.add_argument("--fps", type=int, default=12, help="camera frame rate (default 12, as nuScenes)")
    parser.add_argument("--keyframe-hz", type=float, default=2.0, help="keyframe (sample) rate (default 2)")
    parser.add_argument("--device", default=None, help="torch device for rendering (cpu, cuda)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads per process (default 1)")
    parser.add_argument("--workers", type=int, default=1, help="rendering processes (default 1)")
    parser.add_argument(
        "--terrain-amplitude",
        type=float,
        default=TERRAIN_AMPLITUDE_M,
        help=f"scale of the ground's bumps in metres (default {TERRAIN_AMPLITUDE_M}); "
        "0 gives flat ground, where planar poses are exact",
    )
    parser.add_argument("--motion-blur-ms", type=float, default=0.0,
                        help="exposure time for motion blur in ms (default 0: off; costs --blur-samples renders/image)")
    parser.add_argument("--blur-samples", type=int, default=3, help="instants averaged per blurred image (default 3)")
    parser.add_argument("--noise-dn", type=float, default=1.2, help="sensor noise in 8-bit steps (default 1.2)")


def run_cli(args) -> int:
    try:
        root = main(
            args.out,
            scenes=args.scenes,
            seed=args.seed,
            width=args.width,
            height=args.height,
            duration=args.duration,
            fps=args.fps,
            keyframe_hz=args.keyframe_hz,
            device=args.device,
            threads=args.threads,
            workers=args.workers,
            terrain_amplitude=args.terrain_amplitude,
            motion_blur_ms=args.motion_blur_ms,
            blur_samples=args.blur_samples,
            noise_dn=args.noise_dn,
        )
    except ValueError as e:
        raise RubikError(str(e)) from e
    print(f"wrote {root} ({VERSION}, truth in {root / 'truth'})")
    return 0


if __name__ == "__main__":
    from rubik_dataset.cli import run_module

    run_module(__name__)
