"""The embedded procedural world, written exactly like a nuScenes tree (plus exact truth).

    rubik synth --out data/world --scenes 2 --seed 0
    python -m rubik_dataset.builder.synth --out data/world --scenes 1 --duration 2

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

import datetime as _dt
import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rubik_dataset import geometry as G
from rubik_dataset.caching import config_key
from rubik_dataset.errors import RubikError

from . import world as W
from .nuscenes import CAMERA_CHANNELS

VERSION = "v1.0-synth"
TABLES = ("attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map", "sample",
          "sample_annotation", "sample_data", "scene", "sensor", "visibility")

# nuScenes-like rig (ego frame: x forward, y left, z up; origin at the rear axle on the ground).
# channel: translation (m), yaw, pitch (down +), roll (deg), horizontal FoV (deg), principal point
# as a fraction of the 1600×900 nuScenes image, trigger offset in the 12 Hz cycle (µs).
RIG = {
    "CAM_FRONT": ((1.70, 0.016, 1.511), 0.0, 0.4, 0.2, 70.0, (816.3, 491.5), 0),
    "CAM_FRONT_RIGHT": ((1.551, -0.493, 1.496), -55.0, 0.8, -0.3, 70.0, (808.0, 495.3), 8333),
    "CAM_BACK_RIGHT": ((1.015, -0.481, 1.562), -110.0, 0.5, 0.4, 70.0, (807.3, 501.2), 16667),
    "CAM_BACK": ((0.028, 0.003, 1.579), 180.0, 0.3, -0.2, 110.0, (829.2, 481.8), 25000),
    "CAM_BACK_LEFT": ((1.036, 0.485, 1.591), 110.0, 0.6, 0.3, 70.0, (792.1, 492.8), 33333),
    "CAM_FRONT_LEFT": ((1.524, 0.495, 1.509), 55.0, 0.7, -0.4, 70.0, (826.6, 479.8), 41667),
}
REF_SIZE = (1600, 900)
BAD_WEATHER_EVERY = 3  # scene i with i % 3 == 2 is rainy or at night (exercises the weather filter)

# A tiny CI world: one scene, 320×180, about 2 s at 12 Hz around the first turn.
# Scale of the terrain's bumps (m): the true camera heights, pitch and roll deviate from
# nuScenes' planar poses by about this much / 1-2 degrees.
TERRAIN_AMPLITUDE_M = 0.15
TEST_PRESET = {"scenes": 1, "seed": 0, "width": 480, "height": 270, "duration": 2.0, "workers": 2}


# --------------------------------------------------------------------------- rig
def ego_from_camera(channel: str) -> np.ndarray:
    """Nominal 4×4 ego_from_cam of a channel (OpenCV camera: x right, y down, z forward)."""
    (tx, ty, tz), yaw, pitch, roll, *_ = RIG[channel]
    a = math.radians(yaw)
    # level camera looking along yaw: columns are the camera axes in the ego frame
    R0 = np.array([[math.sin(a), 0.0, math.cos(a)],
                   [-math.cos(a), 0.0, math.sin(a)],
                   [0.0, -1.0, 0.0]])
    # small mounting tilts about the camera's own x (pitch down) and z (roll) axes
    p, r = -math.radians(pitch), math.radians(roll)  # rotating about +x by -p tilts the view down
    Rx = np.array([[1, 0, 0], [0, math.cos(p), -math.sin(p)], [0, math.sin(p), math.cos(p)]])
    Rz = np.array([[math.cos(r), -math.sin(r), 0], [math.sin(r), math.cos(r), 0], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = R0 @ Rx @ Rz
    T[:3, 3] = (tx, ty, tz)
    return T


def intrinsics(channel: str, width: int, height: int) -> np.ndarray:
    """K at (width, height): the nuScenes-size K (FoV, principal point) rescaled per SPEC §1."""
    hfov, (cx, cy) = RIG[channel][4], RIG[channel][5]
    f = (REF_SIZE[0] / 2) / math.tan(math.radians(hfov) / 2)
    K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
    return G.resize_intrinsics(K, REF_SIZE, (width, height))


# --------------------------------------------------------------------------- scene plan
@dataclass
class Frame:
    channel: str
    timestamp: int
    is_key_frame: bool
    sample_index: int           # the sample (keyframe) the frame belongs to
    world_from_ego_planar: np.ndarray
    world_from_ego_true: np.ndarray
    filename: str


@dataclass
class ScenePlan:
    index: int
    name: str
    world_seed: int
    weather: str
    description: str
    logfile: str
    date: str
    sample_times: list[int]
    frames: list[Frame]
    world: W.World


def _token(*parts) -> str:
    return hashlib.md5("/".join(str(p) for p in parts).encode()).hexdigest()


def _weather(i: int) -> str:
    if i % BAD_WEATHER_EVERY != BAD_WEATHER_EVERY - 1:
        return "clear"
    return "rain" if (i // BAD_WEATHER_EVERY) % 2 == 0 else "night"


def plan_scene(i: int, seed: int, duration: float, fps: int, keyframe_hz: float,
               weather: str | None = None, speed: float | None = None,
               terrain_amplitude: float = TERRAIN_AMPLITUDE_M) -> ScenePlan:
    """Trajectory, timestamps and file names of scene i (no rendering)."""
    world_seed = seed * 1000 + i
    weather = weather or _weather(i)
    world = W.make_world(world_seed, terrain_amplitude=terrain_amplitude, weather=weather)
    rng = np.random.default_rng(np.random.SeedSequence([world_seed, 0x74726A]))
    v = float(speed if speed is not None else rng.uniform(6.0, 9.0))
    if fps % keyframe_hz:
        raise ValueError(f"fps={fps} must be a multiple of keyframe_hz={keyframe_hz}")
    step = int(round(fps / keyframe_hz))
    n_frames = int(round(duration * fps)) + 1
    travel = v * (n_frames - 1) / fps
    if travel > world.route.length - 1.0:
        raise ValueError(f"duration={duration} s at {v:.1f} m/s needs {travel:.0f} m but the route of scene {i} is "
                         f"{world.route.length:.0f} m long; use a shorter --duration")
    s_start = float(np.clip(world.route.corner_s[0] - 0.5 * travel, 0.0, world.route.length - travel))
    # Level the ground under the frames this scene drives: zero mean ego height and zero
    # mean pitch/roll, so that the planar ego poses are unbiased over the scene.
    s_all = s_start + v * (np.arange(n_frames) / fps)
    world = W.make_world(world_seed, terrain_amplitude=terrain_amplitude, weather=weather,
                         level_poses=world.route.pose(s_all))
    t0 = 1534567890000000 + (seed * 97 + i) * 3_600_000_000  # µs; scenes one hour apart
    when = _dt.datetime.fromtimestamp(t0 / 1e6, tz=_dt.timezone.utc)
    logfile = f"n000-{when:%Y-%m-%d-%H-%M-%S}+0000"
    frame_us = [int(round(k * 1e6 / fps)) for k in range(n_frames)]
    sample_times = [t0 + frame_us[k] for k in range(0, n_frames, step)]
    frames = []
    for ch in CAMERA_CHANNELS:
        offset = RIG[ch][6]
        ts = np.array([t0 + frame_us[k] + offset for k in range(n_frames)])
        s = s_start + v * (ts - t0) / 1e6
        xy, yaw = world.route.pose(s)
        planar = W.planar_ego(xy, yaw)
        true = W.ego_on_terrain(world.terrain, xy, yaw)
        for k in range(n_frames):
            key = k % step == 0
            folder = "samples" if key else "sweeps"
            frames.append(Frame(ch, int(ts[k]), key, int(round(k / step)) if not key else k // step,
                                planar[k], true[k], f"{folder}/{ch}/{logfile}__{ch}__{int(ts[k])}.jpg"))
    for f in frames:  # sweeps after the last keyframe belong to the last sample
        f.sample_index = min(f.sample_index, len(sample_times) - 1)
    frames.sort(key=lambda f: (f.timestamp, f.channel))
    turn = world.route.pieces[1][-1]
    parts = {"rain": ["Rain"], "night": ["Night"], "overcast": ["Overcast"]}.get(weather, [])
    parts += ["parked cars", f"turn {'left' if turn > 0 else 'right'} at intersection", "buildings",
              "trees", "street lights"]
    description = ", ".join(parts)
    description = description[0].upper() + description[1:]
    return ScenePlan(i, f"synth-{i:04d}", world_seed, weather, description, logfile, f"{when:%Y-%m-%d}",
                     sample_times, frames, world)


# --------------------------------------------------------------------------- tables
def _quat(R: np.ndarray) -> list[float]:
    return [float(x) for x in G.matrix_to_quaternion(np.asarray(R, float))]


def build_tables(plans: list[ScenePlan], seed: int, width: int, height: int) -> dict[str, list[dict]]:
    tables: dict[str, list[dict]] = {name: [] for name in TABLES}
    sensor_tok = {ch: _token(seed, "sensor", ch) for ch in CAMERA_CHANNELS}
    tables["sensor"] = [{"token": sensor_tok[ch], "channel": ch, "modality": "camera"} for ch in CAMERA_CHANNELS]
    for plan in plans:
        log_tok = _token(seed, "log", plan.index)
        tables["log"].append({"token": log_tok, "logfile": plan.logfile, "vehicle": "n000",
                              "date_captured": plan.date, "location": "synth-city"})
        tables["map"].append({"category": "semantic_prior", "token": _token(seed, "map", plan.index),
                              "filename": f"maps/{_token(seed, 'map', plan.index)}.png", "log_tokens": [log_tok]})
        cs_tok = {}
        for ch in CAMERA_CHANNELS:
            T = ego_from_camera(ch)
            cs_tok[ch] = _token(seed, "calibrated_sensor", plan.index, ch)
            tables["calibrated_sensor"].append({
                "token": cs_tok[ch], "sensor_token": sensor_tok[ch],
                "translation": [float(x) for x in T[:3, 3]], "rotation": _quat(T[:3, :3]),
                "camera_intrinsic": intrinsics(ch, width, height).tolist()})
        sample_toks = [_token(seed, "sample", plan.index, k) for k in range(len(plan.sample_times))]
        scene_tok = _token(seed, "scene", plan.index)
        for k, (tok, ts) in enumerate(zip(sample_toks, plan.sample_times)):
            tables["sample"].append({"token": tok, "timestamp": ts,
                                     "prev": sample_toks[k - 1] if k else "",
                                     "next": sample_toks[k + 1] if k + 1 < len(sample_toks) else "",
                                     "scene_token": scene_tok})
        tables["scene"].append({"token": scene_tok, "log_token": log_tok, "nbr_samples": len(sample_toks),
                                "first_sample_token": sample_toks[0], "last_sample_token": sample_toks[-1],
                                "name": plan.name, "description": plan.description})
        by_channel: dict[str, list[Frame]] = {ch: [] for ch in CAMERA_CHANNELS}
        for f in plan.frames:
            by_channel[f.channel].append(f)
        for ch in CAMERA_CHANNELS:
            chain = by_channel[ch]
            toks = [_token(seed, "sample_data", plan.index, ch, f.timestamp) for f in chain]
            for k, f in enumerate(chain):
                ep_tok = _token(seed, "ego_pose", plan.index, ch, f.timestamp)
                tables["ego_pose"].append({"token": ep_tok, "timestamp": f.timestamp,
                                           "rotation": _quat(f.world_from_ego_planar[:3, :3]),
                                           "translation": [float(f.world_from_ego_planar[0, 3]),
                                                           float(f.world_from_ego_planar[1, 3]), 0.0]})
                tables["sample_data"].append({
                    "token": toks[k], "sample_token": sample_toks[f.sample_index], "ego_pose_token": ep_tok,
                    "calibrated_sensor_token": cs_tok[ch], "timestamp": f.timestamp, "fileformat": "jpg",
                    "is_key_frame": f.is_key_frame, "height": height, "width": width, "filename": f.filename,
                    "prev": toks[k - 1] if k else "", "next": toks[k + 1] if k + 1 < len(toks) else ""})
    return tables


def _write_map(world: W.World, path: Path, resolution: float = 0.1) -> None:
    """nuScenes semantic prior: 255 on road and sidewalk; row 0 is the map's top (max y)."""
    from PIL import Image

    w, h = int(math.ceil(world.extent[0] / resolution)), int(math.ceil(world.extent[1] / resolution))
    x = (np.arange(w) + 0.5) * resolution
    y = (h - np.arange(h) - 0.5) * resolution
    dx = np.abs(x[:, None] - world.xs[None]).min(-1)
    dy = np.abs(y[:, None] - world.ys[None]).min(-1)
    lim = W.ROAD_HALF + W.SIDEWALK
    mask = (dy[:, None] < lim) | (dx[None, :] < lim)
    Image.fromarray((mask * 255).astype(np.uint8)).save(path, optimize=False)


# --------------------------------------------------------------------------- rendering
def _render_one(world: W.World, job, root: Path, width: int, height: int, jpeg_quality: int, device) -> None:
    from PIL import Image

    from . import render as Rd

    filename, K, T, depth_rel, normals_rel = job
    img = Rd.render_camera(world, K, T, height, width, device=device)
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
         terrain_amplitude: float = TERRAIN_AMPLITUDE_M) -> Path:
    """Write the embedded world as a nuScenes tree at `out_dir` and return `out_dir`.

    Scenes already rendered with the same settings (truth/progress/<scene>.json) are
    skipped, so an interrupted run resumes; the tables are rewritten every time.
    `workers` > 1 renders images in that many processes (one torch thread each): the
    renderer runs many small tensor ops, so processes scale better than threads."""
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
                     threads or 1, workers, progress, terrain_amplitude)
    finally:
        torch.set_num_threads(previous_threads)


def _main(out_dir, scenes, seed, width, height, duration, fps, keyframe_hz, jpeg_quality, device, threads,
          workers, progress, terrain_amplitude) -> Path:
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = Path(out_dir)
    root.mkdir(parents=True, exist_ok=True)
    key = _config_key(seed=seed, width=width, height=height, duration=duration, fps=fps,
                      keyframe_hz=keyframe_hz, jpeg_quality=jpeg_quality, terrain=terrain_amplitude, format=1)
    plans = [plan_scene(i, seed, duration, fps, keyframe_hz, terrain_amplitude=terrain_amplitude)
             for i in range(scenes)]
    truth = root / "truth"
    (truth / "progress").mkdir(parents=True, exist_ok=True)
    (root / "maps").mkdir(exist_ok=True)
    rows = []
    Ks = {ch: intrinsics(ch, width, height) for ch in CAMERA_CHANNELS}
    cams = {ch: ego_from_camera(ch) for ch in CAMERA_CHANNELS}
    for plan in plans:
        marker = truth / "progress" / f"{plan.name}.json"
        done = marker.exists() and json.loads(marker.read_text()).get("config_key") == key
        jobs = []
        for f in plan.frames:
            stem = Path(f.filename).stem
            depth_rel = f"depth/{f.channel}/{stem}.npy"
            normals_rel = f"normals/{f.channel}/{stem}.npy"
            T = G.invert_pose(f.world_from_ego_true @ cams[f.channel])
            rows.append({"filename": f.filename, "scene": plan.name, "channel": f.channel,
                         "timestamp": f.timestamp, "is_key_frame": f.is_key_frame, "width": width, "height": height,
                         "K": Ks[f.channel].tolist(), "cam_from_world": T.tolist(),
                         "world_from_ego": f.world_from_ego_true.tolist(),
                         "depth": depth_rel, "normals": normals_rel})
            jobs.append((f.filename, Ks[f.channel], T, depth_rel, normals_rel))
        if done:
            continue
        _render_jobs(plan.world, jobs, root, width, height, jpeg_quality, device, threads, workers,
                     progress and f"synth {plan.name}")
        _write_map(plan.world, root / "maps" / f"{_token(seed, 'map', plan.index)}.png")
        marker.write_text(json.dumps({"config_key": key, "n_images": len(plan.frames)}) + "\n")

    tables = build_tables(plans, seed, width, height)
    vdir = root / VERSION
    vdir.mkdir(exist_ok=True)
    for name, records in tables.items():
        (vdir / f"{name}.json").write_text(json.dumps(records, indent=1) + "\n")
    mat = pa.list_(pa.list_(pa.float64()))
    schema = pa.schema([("filename", pa.string()), ("scene", pa.string()), ("channel", pa.string()),
                        ("timestamp", pa.int64()), ("is_key_frame", pa.bool_()), ("width", pa.int32()),
                        ("height", pa.int32()), ("K", mat), ("cam_from_world", mat), ("world_from_ego", mat),
                        ("depth", pa.string()), ("normals", pa.string())])
    pq.write_table(pa.Table.from_pylist(rows, schema=schema), truth / "cameras.parquet")
    scenes_info = {p.name: {"world_seed": p.world_seed, "weather": p.weather, "description": p.description,
                            "route_length_m": p.world.route.length,
                            "terrain_amplitude_m": float(np.sum(p.world.terrain.amp))} for p in plans}
    (truth / "scenes.json").write_text(json.dumps(scenes_info, indent=1, sort_keys=True) + "\n")
    return root


# --------------------------------------------------------------------------- CLI
def configure_cli(parser) -> None:
    parser.description = (
        "Generate the embedded procedural world as a nuScenes tree (v1.0-synth) with exact truth/ "
        "(6-DoF poses, depth, normals).\n\nexample:\n  rubik synth --out data/world --scenes 2 --seed 0\n"
        "  rubik synth --out data/tiny --scenes 1 --width 320 --height 180 --duration 2")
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
    parser.add_argument("--terrain-amplitude", type=float, default=TERRAIN_AMPLITUDE_M,
                        help=f"scale of the ground's bumps in metres (default {TERRAIN_AMPLITUDE_M}); "
                             "0 gives flat ground, where planar poses are exact")


def run_cli(args) -> int:
    try:
        root = main(args.out, scenes=args.scenes, seed=args.seed, width=args.width, height=args.height,
                    duration=args.duration, fps=args.fps, keyframe_hz=args.keyframe_hz, device=args.device,
                    threads=args.threads, workers=args.workers, terrain_amplitude=args.terrain_amplitude)
    except ValueError as e:
        raise RubikError(str(e)) from e
    print(f"wrote {root} ({VERSION}, truth in {root / 'truth'})")
    return 0


if __name__ == "__main__":
    from rubik_dataset.cli import run_module

    run_module(__name__)
