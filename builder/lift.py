"""Stage: lift nuScenes' planar poses to metric 6-DoF (paper §3.1).

Per scene: pycolmap SfM of every camera image (`sfm.py`), then a robust Sim(3)
from the reconstruction to the planar nuScenes camera centres, with ground-plane
residuals, the calibrated mount heights for the vertical and the planar camera
orientations for the tilt (`sim3.py`). Images whose ground residual is below
1 m are inliers; only they are used downstream. A scene whose fit is degenerate,
or whose inlier ratio is too low, is recorded as rejected with its reason.

    rubik lift --root data/world --out work/lift
    rubik lift --root /data/nuscenes --scenes scene-0061 scene-0103 --out work/lift --workers 4

Outputs, per scene (`out/<scene>/`): `poses.parquet` (one row per image),
`stats.json` (written last: a scene with a `stats.json` of the same
`config_key` is done and skipped on reruns) and `colmap/` (the kept model).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import shutil
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import multiprocessing as mp
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from rubik_dataset.errors import InputDataError, RubikError
from rubik_dataset.caching import config_key, write_parquet_atomic, write_text_atomic
from rubik_dataset.geometry import camera_center
from rubik_dataset.schema import MAT3, MAT4, matrix

from .sfm import SfmOptions
from .sim3 import Sim3Options

LIFT_FORMAT = "1"  # bump when the outputs change meaning; part of config_key
POSES_FILE = "poses.parquet"
STATS_FILE = "stats.json"
MODEL_DIR = "colmap"
WORK_DIR = "_sfm"  # scratch (database, all models); removed when the scene is done

POSES_SCHEMA = pa.schema([
    pa.field("filename", pa.string()), pa.field("channel", pa.string()), pa.field("timestamp", pa.int64()),
    pa.field("width", pa.int32()), pa.field("height", pa.int32()), pa.field("K", MAT3),
    pa.field("cam_from_world", MAT4), pa.field("registered", pa.bool_()), pa.field("inlier", pa.bool_()),
    pa.field("planar_residual_m", pa.float64()),
])


# --------------------------------------------------------------------------- configuration
@dataclass(frozen=True)
class LiftConfig:
    """Everything that changes the lifted poses (hashed into `config_key`)."""

    sfm: SfmOptions = field(default_factory=SfmOptions)
    sim3: Sim3Options = field(default_factory=Sim3Options)
    channels: tuple[str, ...] | None = None  # None: the six CAM_* channels
    keyframes_only: bool = False  # only the 2 Hz samples (nuScenes keyframes), no sweeps
    min_inlier_ratio: float = 0.5  # inliers / images of the scene, else the scene is rejected

    # fields that do not change results and stay out of the key
    _UNKEYED = {"num_threads", "verbose", "device"}

    @classmethod
    def from_dict(cls, d: dict | None) -> "LiftConfig":
        """Nested ({"sfm": {...}, "sim3": {...}}) or flat overrides of the defaults."""
        if d is None:
            return cls()
        sfm_f = {f.name for f in dataclasses.fields(SfmOptions)}
        sim_f = {f.name for f in dataclasses.fields(Sim3Options)}
        top_f = {f.name for f in dataclasses.fields(cls)}
        top, sfm_kw, sim_kw = {}, dict(d.get("sfm") or {}), dict(d.get("sim3") or {})
        for k, v in d.items():
            if k in ("sfm", "sim3"):
                continue
            if k in top_f:
                top[k] = tuple(v) if k == "channels" and v is not None else v
            elif k in sfm_f:
                sfm_kw[k] = v
            elif k in sim_f:
                sim_kw[k] = v
            else:
                raise ValueError(f"unknown lift option {k!r}; valid: {sorted(top_f | sfm_f | sim_f)}")
        for name, kw, fields in (("sfm", sfm_kw, sfm_f), ("sim3", sim_kw, sim_f)):
            bad = sorted(set(kw) - fields)
            if bad:
                raise ValueError(f"unknown lift {name} option(s) {bad}; valid: {sorted(fields)}")
        return cls(sfm=SfmOptions(**sfm_kw), sim3=Sim3Options(**sim_kw), **top)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @property
    def config_key(self) -> str:
        d = self.to_dict()
        d["sfm"] = {k: v for k, v in d["sfm"].items() if k not in self._UNKEYED}
        d["format"] = LIFT_FORMAT
        return config_key(d)


def _resolve_conf(conf) -> LiftConfig:
    if conf is None or isinstance(conf, LiftConfig):
        return conf or LiftConfig()
    if isinstance(conf, dict):
        return LiftConfig.from_dict(conf)
    raise TypeError(f"lift conf must be a LiftConfig, a dict of overrides or None, got {type(conf).__name__}")


# --------------------------------------------------------------------------- reading results
@dataclass
class LiftedImage:
    """One row of `poses.parquet`."""

    filename: str
    channel: str
    timestamp: int
    width: int
    height: int
    K: np.ndarray  # (3,3)
    cam_from_world: np.ndarray | None  # (4,4) metric 6-DoF, None if not lifted
    registered: bool  # in the kept COLMAP model
    inlier: bool  # ground residual < threshold in an accepted scene: use it
    planar_residual_m: float | None  # ground-plane distance to the nuScenes centre


def load_lifted(out_dir: str | Path, scene: str) -> tuple[dict, list[LiftedImage]]:
    """(stats, images) of a lifted scene; raises InputDataError when it was not lifted."""
    d = Path(out_dir) / scene
    sp, pp = d / STATS_FILE, d / POSES_FILE
    if not sp.is_file() or not pp.is_file():
        raise InputDataError(f"no lifting result for scene {scene!r} in {out_dir} (missing {sp.name} or "
                             f"{pp.name}): run `rubik lift --root ... --scenes {scene} --out {out_dir}`")
    stats = json.loads(sp.read_text())
    table = pq.read_table(pp)
    images = []
    for r in table.to_pylist():
        T = r["cam_from_world"]
        images.append(LiftedImage(
            filename=r["filename"], channel=r["channel"], timestamp=int(r["timestamp"]),
            width=int(r["width"]), height=int(r["height"]), K=matrix(r["K"], 3),
            cam_from_world=None if T is None else matrix(T, 4), registered=bool(r["registered"]),
            inlier=bool(r["inlier"]), planar_residual_m=r["planar_residual_m"]))
    return stats, images


def _scene_done(scene_dir: Path, key: str) -> dict | None:
    sp = scene_dir / STATS_FILE
    if not (sp.is_file() and (scene_dir / POSES_FILE).is_file()):
        return None
    try:
        stats = json.loads(sp.read_text())
    except json.JSONDecodeError:
        return None
    return stats if stats.get("config_key") == key else None


# --------------------------------------------------------------------------- one scene
@dataclass
class Alignment:
    """The Sim(3) lifting of one scene's reconstruction, per input image (see `align_scene`)."""

    registered: np.ndarray  # (N,) bool
    inlier: np.ndarray  # (N,) bool (all False unless accepted)
    residual_xy_m: np.ndarray  # (N,) ground-plane residual, NaN if unregistered
    cam_from_world: list  # (N,) metric 4×4 or None (None for all when rejected)
    stats: dict  # status, reason, n_inliers, inlier_ratio, scale, sim3 diagnostics
    fit: object | None = None  # sim3.Sim3Fit

    @property
    def ok(self) -> bool:
        return self.stats["status"] == "ok"


def align_scene(images, cam_from_model: dict[str, np.ndarray], conf: LiftConfig | None = None) -> Alignment:
    """Fit the Sim(3) from a reconstruction (`filename -> cam_from_model 4×4`) to the
    images' planar `cam_from_world` and lift the registered poses. Pure (no I/O)."""
    from . import sim3

    conf = conf or LiftConfig()
    n = len(images)
    registered = np.array([im.filename in cam_from_model for im in images], bool)
    inlier = np.zeros(n, bool)
    residual = np.full(n, np.nan)
    lifted: list = [None] * n
    idx = np.flatnonzero(registered)
    stats: dict = {"status": "rejected", "reason": None, "n_registered": int(len(idx)), "n_inliers": 0,
                   "inlier_ratio": 0.0, "scale": None}
    if len(idx) == 0:
        stats["reason"] = "SfM registered no image"
        return Alignment(registered, inlier, residual, lifted, stats)
    T_src = np.stack([np.asarray(cam_from_model[images[i].filename], np.float64) for i in idx])
    T_dst = np.stack([np.asarray(images[i].cam_from_world, np.float64) for i in idx])
    fit = sim3.fit_sim3_robust(camera_center(T_src), camera_center(T_dst), T_src, T_dst, conf.sim3)
    residual[idx] = fit.residual_xy_m
    n_in = int(fit.inliers.sum())
    ratio = n_in / n
    stats.update(n_inliers=n_in, inlier_ratio=ratio, scale=_finite(fit.scale), ransac_iterations=fit.n_iterations,
                 sim3={k: _finite(v) if isinstance(v, float) else v for k, v in fit.diagnostics.items()})
    if not fit.ok:
        stats["reason"] = fit.reason
    elif ratio < conf.min_inlier_ratio:
        stats["reason"] = (f"inlier ratio {ratio:.2f} < {conf.min_inlier_ratio} ({n_in} inliers of {n} "
                           f"images, {len(idx)} registered)")
    else:
        stats.update(status="ok", reason=None)
        poses = sim3.transform_cam_from_world(fit.scale, fit.R, fit.t, T_src).numpy()
        for k, i in enumerate(idx):
            lifted[i] = poses[k]
        inlier[idx[fit.inliers]] = True
    return Alignment(registered, inlier, residual, lifted, stats, fit)


def lift_scene(root: str | Path, scene: str, out_dir: str | Path, conf: LiftConfig | None = None) -> dict:
    """SfM + robust Sim(3) of one scene; writes `out_dir/<scene>/` and returns its stats."""
    from . import sfm
    from .nuscenes import CAMERA_CHANNELS, NuScenesTree

    conf = conf or LiftConfig()
    t_start = time.perf_counter()
    root = Path(root)
    scene_dir = Path(out_dir) / scene
    scene_dir.mkdir(parents=True, exist_ok=True)
    for stale in (STATS_FILE, POSES_FILE):  # never leave an old result beside a new attempt
        (scene_dir / stale).unlink(missing_ok=True)
    shutil.rmtree(scene_dir / MODEL_DIR, ignore_errors=True)
    tree = NuScenesTree(root)
    channels = tuple(conf.channels) if conf.channels else tuple(CAMERA_CHANNELS)
    images = tree.camera_images(scene, channels=channels, keyframes_only=conf.keyframes_only)
    n = len(images)
    stats: dict = {"status": "rejected", "reason": None, "n_images": n, "n_registered": 0, "n_inliers": 0,
                   "inlier_ratio": 0.0, "scale": None, "reproj_error_px": None, "config_key": conf.config_key,
                   "scene": scene, "channels": list(channels)}
    registered = np.zeros(n, bool)
    inlier = np.zeros(n, bool)
    residual = np.full(n, np.nan)
    lifted: list[np.ndarray | None] = [None] * n

    if n < conf.sim3.min_inliers:
        stats["reason"] = f"scene has {n} camera images (channels {', '.join(channels)}), fewer than {conf.sim3.min_inliers}"
        result = None
    else:
        try:
            result = sfm.reconstruct(root, images, scene_dir / WORK_DIR, conf.sfm)
        except RubikError:
            raise
        except (RuntimeError, ValueError) as e:  # a COLMAP failure on one scene must not stop the others
            result = None
            stats["reason"] = f"SfM failed: {type(e).__name__}: {e}"
    if result is not None:
        sfm.write_model(result, scene_dir / MODEL_DIR)
        stats.update(n_registered=len(result.cam_from_model), n_points3D=result.n_points3D,
                     n_models=result.n_models, n_pairs=result.n_pairs, n_verified_pairs=result.n_verified_pairs,
                     reproj_error_px=_finite(result.reproj_error_px),
                     sfm_time_s={k: round(v, 3) for k, v in result.timings_s.items()})
        if not result.cam_from_model:
            stats["reason"] = f"SfM built no model ({result.n_verified_pairs} verified pairs of {result.n_pairs})"
        else:
            a = align_scene(images, result.cam_from_model, conf)
            stats.update(a.stats)  # a rejected scene keeps its residuals as diagnostics, never poses
            registered, residual, lifted, inlier = a.registered, a.residual_xy_m, a.cam_from_world, a.inlier

    _write_poses(scene_dir / POSES_FILE, images, lifted, registered, inlier, residual)
    shutil.rmtree(scene_dir / WORK_DIR, ignore_errors=True)
    stats["wall_s"] = round(time.perf_counter() - t_start, 3)
    write_text_atomic(scene_dir / STATS_FILE, json.dumps(stats, indent=2))  # last: the scene is done
    return stats


def _finite(x):
    return None if x is None or not math.isfinite(float(x)) else float(x)


def _write_poses(path: Path, images, lifted, registered, inlier, residual) -> None:
    cols = {
        "filename": [im.filename for im in images],
        "channel": [im.channel for im in images],
        "timestamp": [int(im.timestamp) for im in images],
        "width": [int(im.width) for im in images],
        "height": [int(im.height) for im in images],
        "K": [np.asarray(im.K, np.float64).tolist() for im in images],
        "cam_from_world": [None if T is None else np.asarray(T).tolist() for T in lifted],
        "registered": registered.tolist(),
        "inlier": inlier.tolist(),
        "planar_residual_m": [None if not np.isfinite(r) else float(r) for r in residual],
    }
    write_parquet_atomic(pa.table(cols, schema=POSES_SCHEMA), path)


def _lift_scene_job(args):
    root, scene, out_dir, conf = args
    return scene, lift_scene(root, scene, out_dir, conf)


# --------------------------------------------------------------------------- stage
def main(root: str | Path, out_dir: str | Path, scenes: Sequence[str] | str | None = None,
         conf: LiftConfig | dict | None = None, workers: int = 1, overwrite: bool = False,
         progress: bool = True) -> dict[str, dict]:
    """Lift every scene (default: all scenes of the tree); returns scene -> stats.

    Scenes already lifted with the same `config_key` are read back, not recomputed
    (unless `overwrite`). `workers` scenes run in parallel processes, each with
    `conf.sfm.num_threads` COLMAP threads.
    """
    from tqdm import tqdm

    from .nuscenes import NuScenesTree, select_scenes

    conf = _resolve_conf(conf)
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    root, out_dir = Path(root), Path(out_dir)
    tree = NuScenesTree(root)
    # every scene of the tree by default, bad weather included: the lift judges scenes by their
    # reconstruction, and the build stage chooses which lifted scenes to use
    names = select_scenes(tree, scenes="all" if scenes is None else scenes, good_weather=False)
    out_dir.mkdir(parents=True, exist_ok=True)
    key = conf.config_key
    results: dict[str, dict] = {}
    todo = []
    for s in names:
        done = None if overwrite else _scene_done(out_dir / s, key)
        if done is not None:
            results[s] = done
        else:
            todo.append(s)
    bar = tqdm(total=len(names), initial=len(names) - len(todo), desc="lift", unit="scene", disable=not progress)
    jobs = [(str(root), s, str(out_dir), conf) for s in todo]
    try:
        if workers == 1 or len(todo) <= 1:
            for job in jobs:
                s, st = _lift_scene_job(job)
                results[s] = st
                bar.set_postfix_str(f"{s}: {st['status']}")
                bar.update()
        else:
            with ProcessPoolExecutor(max_workers=min(workers, len(todo)), mp_context=mp.get_context("spawn")) as ex:
                futures = [ex.submit(_lift_scene_job, j) for j in jobs]
                for f in as_completed(futures):
                    s, st = f.result()
                    results[s] = st
                    bar.set_postfix_str(f"{s}: {st['status']}")
                    bar.update()
    finally:
        bar.close()
    return {s: results[s] for s in names}


# --------------------------------------------------------------------------- CLI
def configure_cli(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Lift nuScenes' planar poses to metric 6-DoF per scene: pycolmap SfM with the calibrated intrinsics "
        "fixed, then an LO-RANSAC Sim(3) to the planar camera centres (ground-plane residuals, 1 m inliers). "
        "Scenes already lifted with the same settings are skipped.")
    parser.epilog = (
        "examples:\n"
        "  rubik lift --root data/world --out work/lift\n"
        "  rubik lift --root /data/nuscenes --scenes scene-0061 scene-0103 --out work/lift --workers 4\n"
        "  rubik lift --root /data/nuscenes --scenes scene-0061 --out work/lift --keyframes-only --max-features 4096\n"
        "\noutputs: OUT/<scene>/poses.parquet, stats.json (status ok|rejected and the reason), colmap/")
    d = LiftConfig()
    parser.add_argument("--root", required=True, type=Path, help="nuScenes root (holds v1.0-*/, samples/, sweeps/)")
    parser.add_argument("--out", required=True, type=Path, help="output folder (one sub-folder per scene)")
    parser.add_argument("--scenes", nargs="+", default=None,
                        help="scene names (space or comma separated) or 'all' (default: every scene of the tree)")
    parser.add_argument("--workers", type=int, default=1, help="scenes lifted in parallel (default: %(default)s)")
    parser.add_argument("--threads", type=int, default=d.sfm.num_threads,
                        help="COLMAP threads per worker (default: %(default)s)")
    parser.add_argument("--channels", default=None, help="comma-separated camera channels (default: the six CAM_*)")
    parser.add_argument("--keyframes-only", action="store_true", help="only the 2 Hz keyframes, no sweeps")
    parser.add_argument("--max-features", type=int, default=d.sfm.max_num_features,
                        help="SIFT features per image (default: %(default)s)")
    parser.add_argument("--min-inlier-ratio", type=float, default=d.min_inlier_ratio,
                        help="reject a scene below this inliers/images ratio (default: %(default)s)")
    parser.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto",
                        help="COLMAP feature extraction/matching device (default: %(default)s)")
    parser.add_argument("--overwrite", action="store_true", help="recompute scenes even if cached")
    parser.add_argument("--verbose", action="store_true", help="show COLMAP's log")


def run_cli(args: argparse.Namespace) -> int:
    scenes = None
    if args.scenes:
        scenes = [s for a in args.scenes for s in a.split(",") if s]
        if scenes == ["all"]:
            scenes = None
    conf = LiftConfig.from_dict({
        "channels": args.channels.split(",") if args.channels else None,
        "keyframes_only": args.keyframes_only, "min_inlier_ratio": args.min_inlier_ratio,
        "max_num_features": args.max_features, "num_threads": args.threads, "device": args.device,
        "verbose": args.verbose})
    stats = main(args.root, args.out, scenes=scenes, conf=conf, workers=args.workers, overwrite=args.overwrite)
    print(format_summary(stats))
    print(f"wrote {args.out}/<scene>/{{{POSES_FILE}, {STATS_FILE}, {MODEL_DIR}/}}")
    return 0


def format_summary(stats: dict[str, dict]) -> str:
    lines = [f"{'scene':<16} {'status':<9} {'reg/img':>9} {'inliers':>7} {'scale':>8} {'reproj':>7} {'wall s':>7}  reason"]
    for s, st in stats.items():
        scale = "-" if st.get("scale") is None else f"{st['scale']:.4g}"
        rep = "-" if st.get("reproj_error_px") is None else f"{st['reproj_error_px']:.2f}"
        wall = "-" if st.get("wall_s") is None else f"{st['wall_s']:.1f}"
        lines.append(f"{s:<16} {st['status']:<9} {st.get('n_registered', 0):>4}/{st.get('n_images', 0):<4} "
                     f"{st.get('n_inliers', 0):>7} {scale:>8} {rep:>7} {wall:>7}  {st.get('reason') or ''}")
    return "\n".join(lines)


if __name__ == "__main__":
    from rubik_dataset.cli import run_module

    run_module(__name__)
