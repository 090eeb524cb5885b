"""Stage: lift nuScenes' planar poses to metric 6-DoF (paper §3.1).

Per scene: pycolmap SfM of every camera image (`sfm.py`, ending with a robust global
bundle adjustment), then a robust Sim(3) from the reconstruction to the planar
nuScenes camera centres, with ground-plane
residuals, the calibrated mount heights for the vertical and the planar camera
orientations for the tilt (`sim3.py`). Images whose ground residual is below
1 m are inliers; only they are used downstream. A scene whose fit is degenerate,
or whose inlier ratio is too low, is recorded as rejected with its reason.

    rubik lift --root data/world --out work/lift
    rubik lift --root /data/nuscenes --scenes scene-0061 scene-0103 --out work/lift --workers 4

Outputs, per scene (`out/<scene>/`, a `rubik_dataset.stage.StageDir`): `config.json`
(the lift configuration and the fingerprint of the scene's inputs: the tree's tables and
every image file), `poses.parquet` (one row per image), `colmap/` (the kept model) and
`done.json` (the scene's stats, status ok|rejected and the reason; written last). A scene
whose folder has the same config.json and a done.json is skipped on reruns; one computed
from other inputs (a re-synthesised world, another tree under the same names) is refused
as stale unless `refresh`.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from rubik_dataset.builder import sfm as sfm_stage
from rubik_dataset.builder import sim3 as sim3_fit
from rubik_dataset.builder.executors import LocalExecutor, add_executor_arguments, executor_from_args
from rubik_dataset.builder.nuscenes import NuScenesTree, select_scenes, tree_fingerprint
from rubik_dataset.builder.sfm import SfmOptions
from rubik_dataset.builder.sim3 import Sim3Options
from rubik_dataset.caching import config_key, fingerprint_files, write_parquet_atomic
from rubik_dataset.config import merge
from rubik_dataset.conventions import CAMERA_CHANNELS
from rubik_dataset.errors import ConfigError, InputDataError, RubikError
from rubik_dataset.geometry import camera_center
from rubik_dataset.schema import MAT3, MAT4, matrices_from_arrow
from rubik_dataset.stage import DONE_FILE, StageDir

LIFT_FORMAT = "4"  # bump when the outputs change meaning; part of config_key (4: points filtered after the final BA)
POSES_FILE = "poses.parquet"
STATS_FILE = DONE_FILE  # a scene's stats are its done marker
MODEL_DIR = "colmap"
WORK_DIR = "_sfm"  # scratch (database, all models); removed when the scene is done

POSES_SCHEMA = pa.schema([
    pa.field("filename", pa.string()), pa.field("channel", pa.string()), pa.field("timestamp", pa.int64()),
    pa.field("width", pa.int32()), pa.field("height", pa.int32()), pa.field("K", MAT3),
    pa.field("cam_from_world", MAT4), pa.field("registered", pa.bool_()), pa.field("inlier", pa.bool_()),
    pa.field("planar_residual_m", pa.float64()),
    # per-image SfM quality (null unless registered): keypoints with a 3-D point, their mean
    # reprojection error (px) and mean track length; a weakly constrained pose has few points,
    # a large error or short tracks
    pa.field("sfm_points", pa.int32()), pa.field("sfm_reproj_px", pa.float64()),
    pa.field("sfm_track_length", pa.float64()),
])
QUALITY_COLUMNS = ("sfm_points", "sfm_reproj_px", "sfm_track_length")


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
        """Nested ({"sfm": {...}, "sim3": {...}}) or flat overrides of the defaults (a flat key
        of SfmOptions or Sim3Options goes to its group); strict (`rubik_dataset.config.merge`)."""
        if d is None:
            return cls()
        if isinstance(d, LiftConfig):
            return d
        sfm_f = {f.name for f in dataclasses.fields(SfmOptions)}
        sim_f = {f.name for f in dataclasses.fields(Sim3Options)}
        top_f = {f.name for f in dataclasses.fields(cls)}
        nested: dict = {"sfm": dict(d.get("sfm") or {}), "sim3": dict(d.get("sim3") or {})}
        for k, v in d.items():
            if k in ("sfm", "sim3"):
                continue
            if k in top_f:
                nested[k] = tuple(v) if k == "channels" and v is not None else v
            elif k in sfm_f:
                nested["sfm"][k] = v
            elif k in sim_f:
                nested["sim3"][k] = v
            else:
                raise ConfigError(f"unknown lift option {k!r}; valid: {sorted(top_f | sfm_f | sim_f)}")
        return merge(cls(), nested, "lift")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @property
    def config_key(self) -> str:
        return config_key(self.keyed())

    def keyed(self) -> dict:
        """The fields that define the outputs (what `config_key` hashes)."""
        d = self.to_dict()
        d["sfm"] = {k: v for k, v in d["sfm"].items() if k not in self._UNKEYED}
        d["format"] = LIFT_FORMAT
        return d


def resolve_conf(conf) -> LiftConfig:
    if conf is None or isinstance(conf, (LiftConfig, dict)):
        return LiftConfig.from_dict(conf)
    raise ConfigError(f"lift conf must be a LiftConfig, a dict of overrides or None, got {type(conf).__name__}")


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
    sfm_points: int | None = None  # keypoints with a 3-D point in the kept model (None: unregistered)
    sfm_reproj_px: float | None = None  # their mean reprojection error, pixels
    sfm_track_length: float | None = None  # mean track length (images per 3-D point) of those points


def load_lifted(out_dir: str | Path, scene: str) -> tuple[dict, list[LiftedImage]]:
    """(stats, images) of a lifted scene; raises InputDataError when it was not lifted."""
    d = Path(out_dir) / scene
    sp, pp = d / STATS_FILE, d / POSES_FILE
    stats = StageDir(d, "lift", {}).done() if sp.is_file() else None
    if stats is None or not pp.is_file():
        raise InputDataError(f"no lifting result for scene {scene!r} in {out_dir} (missing {sp.name} or "
                             f"{pp.name}): run `rubik lift --root ... --scenes {scene} --out {out_dir}`")
    try:
        t = pq.read_table(pp)
    except Exception as e:  # noqa: BLE001 - any pyarrow failure means a damaged file
        raise InputDataError(f"{pp} is damaged ({e}): delete the scene folder {d} and rerun the lift") from None
    n = t.num_rows
    K = matrices_from_arrow(t.column("K")).reshape(n, 3, 3)
    T = matrices_from_arrow(t.column("cam_from_world"))
    lifted = t.column("cam_from_world").is_valid().to_numpy(zero_copy_only=False)
    cols = {c: t.column(c).to_pylist() for c in ("filename", "channel", "timestamp", "width", "height",
                                                  "registered", "inlier", "planar_residual_m")}
    for c in QUALITY_COLUMNS:
        cols[c] = t.column(c).to_pylist() if c in t.column_names else [None] * n
    images = [LiftedImage(filename=cols["filename"][i], channel=cols["channel"][i], timestamp=int(cols["timestamp"][i]),
                          width=int(cols["width"][i]), height=int(cols["height"][i]), K=K[i],
                          cam_from_world=T[i].reshape(4, 4) if lifted[i] else None,
                          registered=bool(cols["registered"][i]), inlier=bool(cols["inlier"][i]),
                          planar_residual_m=cols["planar_residual_m"][i], sfm_points=cols["sfm_points"][i],
                          sfm_reproj_px=cols["sfm_reproj_px"][i], sfm_track_length=cols["sfm_track_length"][i])
              for i in range(n)]
    return stats, images


def lifted_scene_names(out_dir: str | Path) -> list[str]:
    """Scenes of a lift folder whose lift finished (ok or rejected)."""
    return sorted(p.parent.name for p in Path(out_dir).glob(f"*/{STATS_FILE}") if (p.parent / POSES_FILE).is_file())


def scene_inputs(tree: NuScenesTree, scene: str, images) -> dict:
    """What a scene's lift reads: the tree's tables and every image file (size, mtime)."""
    return {"tables": tree_fingerprint(tree), "images": fingerprint_files(tree.root, [im.filename for im in images]),
            "n_images": len(images)}


def scene_stage(out_dir: str | Path, scene: str, conf: LiftConfig, inputs: dict, refresh: bool = False) -> StageDir:
    return StageDir(Path(out_dir) / scene, "lift", {"stage": "lift", "conf": conf.keyed(), "inputs": inputs},
                    refresh=refresh)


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
    fit = sim3_fit.fit_sim3_robust(camera_center(T_src), camera_center(T_dst), T_src, T_dst, conf.sim3)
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
        poses = sim3_fit.transform_cam_from_world(fit.scale, fit.R, fit.t, T_src).numpy()
        for k, i in enumerate(idx):
            lifted[i] = poses[k]
        inlier[idx[fit.inliers]] = True
    return Alignment(registered, inlier, residual, lifted, stats, fit)


def _scene_images(tree: NuScenesTree, scene: str, conf: LiftConfig):
    channels = tuple(conf.channels) if conf.channels else tuple(CAMERA_CHANNELS)
    return channels, tree.camera_images(scene, channels=channels, keyframes_only=conf.keyframes_only)


def lift_scene(root: str | Path, scene: str, out_dir: str | Path, conf: LiftConfig | None = None,
               refresh: bool = False) -> dict:
    """SfM + robust Sim(3) of one scene; writes `out_dir/<scene>/` and returns its stats.

    Self-contained (reads the tree itself), so any worker of a cluster can run it."""
    conf = resolve_conf(conf)
    t_start = time.perf_counter()
    root = Path(root)
    tree = NuScenesTree(root)
    channels, images = _scene_images(tree, scene, conf)
    sd = scene_stage(out_dir, scene, conf, scene_inputs(tree, scene, images), refresh).open()
    scene_dir = sd.path
    for stale in (STATS_FILE, POSES_FILE):  # never leave an old result beside a new attempt
        (scene_dir / stale).unlink(missing_ok=True)
    shutil.rmtree(scene_dir / MODEL_DIR, ignore_errors=True)
    n = len(images)
    stats: dict = {"status": "rejected", "reason": None, "n_images": n, "n_registered": 0, "n_inliers": 0,
                   "inlier_ratio": 0.0, "scale": None, "reproj_error_px": None, "config_key": conf.config_key,
                   "scene": scene, "channels": list(channels)}
    registered = np.zeros(n, bool)
    inlier = np.zeros(n, bool)
    residual = np.full(n, np.nan)
    lifted: list[np.ndarray | None] = [None] * n
    quality: dict = {}

    if n < conf.sim3.min_inliers:
        stats["reason"] = (f"scene has {n} camera images (channels {', '.join(channels)}), "
                           f"fewer than {conf.sim3.min_inliers}")
        result = None
    else:
        try:
            result = sfm_stage.reconstruct(root, images, scene_dir / WORK_DIR, conf.sfm)
        except RubikError:
            raise
        except (RuntimeError, ValueError) as e:  # a COLMAP failure on one scene must not stop the others
            result = None
            stats["reason"] = f"SfM failed: {type(e).__name__}: {e}"
    if result is not None:
        sfm_stage.write_model(result, scene_dir / MODEL_DIR)
        quality = result.image_quality
        stats.update(
            n_registered=len(result.cam_from_model),
            n_points3D=result.n_points3D,
            n_models=result.n_models,
            n_pairs=result.n_pairs,
            n_verified_pairs=result.n_verified_pairs,
            reproj_error_px=_finite(result.reproj_error_px),
            sfm_time_s={k: round(v, 3) for k, v in result.timings_s.items()},
        )
        if not result.cam_from_model:
            stats["reason"] = f"SfM built no model ({result.n_verified_pairs} verified pairs of {result.n_pairs})"
        else:
            t_align = time.perf_counter()
            a = align_scene(images, result.cam_from_model, conf)
            stats["align_s"] = round(time.perf_counter() - t_align, 3)
            stats.update(a.stats)  # a rejected scene keeps its residuals as diagnostics, never poses
            registered, residual, lifted, inlier = a.registered, a.residual_xy_m, a.cam_from_world, a.inlier

    _write_poses(scene_dir / POSES_FILE, images, lifted, registered, inlier, residual, quality)
    shutil.rmtree(scene_dir / WORK_DIR, ignore_errors=True)
    stats["wall_s"] = round(time.perf_counter() - t_start, 3)
    return sd.finish(stats)  # last: the scene is done


def _finite(x):
    return None if x is None or not math.isfinite(float(x)) else float(x)


def _write_poses(path: Path, images, lifted, registered, inlier, residual, quality: dict | None = None) -> None:
    quality = quality or {}
    q = [quality.get(im.filename) if reg else None for im, reg in zip(images, registered)]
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
        "sfm_points": [None if x is None else int(x[0]) for x in q],
        "sfm_reproj_px": [None if x is None else _finite(x[1]) for x in q],
        "sfm_track_length": [None if x is None else _finite(x[2]) for x in q],
    }
    write_parquet_atomic(pa.table(cols, schema=POSES_SCHEMA), path)


def _lift_job(job) -> tuple[str, dict]:
    root, scene, out_dir, conf, refresh = job
    return scene, lift_scene(root, scene, out_dir, conf, refresh)


# --------------------------------------------------------------------------- stage
def main(
    root: str | Path,
    out_dir: str | Path,
    scenes: Sequence[str] | str | None = None,
    conf: LiftConfig | dict | None = None,
    workers: int = 1,
    overwrite: bool = False,
    progress: bool = True,
    refresh: bool = False,
    executor=None,
) -> dict[str, dict]:
    """Lift every scene (default: all scenes of the tree); returns scene -> stats.

    Scenes already lifted with the same configuration from the same inputs are read back,
    not recomputed (unless `overwrite`); a scene folder computed from other inputs is
    stale: an error, or recomputed with `refresh`. Scenes run on `executor` (default:
    `workers` local processes), each with `conf.sfm.num_threads` COLMAP threads.
    """
    conf = resolve_conf(conf)
    root, out_dir = Path(root), Path(out_dir)
    tree = NuScenesTree(root)
    # every scene of the tree by default, bad weather included: the lift judges scenes by their
    # reconstruction, and the build stage chooses which lifted scenes to use
    names = select_scenes(tree, scenes="all" if scenes is None else scenes, good_weather=False)
    out_dir.mkdir(parents=True, exist_ok=True)
    results: dict[str, dict] = {}
    todo = []
    for s in names:  # stale folders are found (or cleared) here, before any compute
        _, images = _scene_images(tree, s, conf)
        sd = scene_stage(out_dir, s, conf, scene_inputs(tree, s, images), refresh).open()
        done = None if overwrite else sd.done()
        if done is not None and (sd.path / POSES_FILE).is_file():
            results[s] = done
        else:
            todo.append(s)
    executor = executor or LocalExecutor(workers=workers)
    bar = tqdm(total=len(names), initial=len(names) - len(todo), desc="lift", unit="scene", disable=not progress)
    jobs = [(str(root), s, str(out_dir), conf, False) for s in todo]
    try:
        for s, st in executor.map(_lift_job, jobs, cpus=conf.sfm.num_threads, stage="lift"):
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
        "fixed and a final robust (Cauchy) bundle adjustment, "
        "then an LO-RANSAC Sim(3) to the planar camera centres (ground-plane residuals, 1 m inliers). "
        "Scenes already lifted with the same settings are skipped."
    )
    parser.epilog = (
        "examples:\n"
        "  rubik lift --root data/world --out work/lift\n"
        "  rubik lift --root /data/nuscenes --scenes scene-0061 scene-0103 --out work/lift --workers 4\n"
        "  rubik lift --root /data/nuscenes --scenes scene-0061 --out work/lift --keyframes-only --max-features 4096\n"
        "\noutputs: OUT/<scene>/poses.parquet, stats.json (status ok|rejected and the reason), colmap/"
    )
    d = LiftConfig()
    parser.add_argument("--root", required=True, type=Path, help="nuScenes root (holds v1.0-*/, samples/, sweeps/)")
    parser.add_argument("--out", required=True, type=Path, help="output folder (one sub-folder per scene)")
    parser.add_argument(
        "--scenes",
        nargs="+",
        default=None,
        help="scene names (space or comma separated) or 'all' (default: every scene of the tree)",
    )
    parser.add_argument("--workers", type=int, default=1, help="scenes lifted in parallel (default: %(default)s)")
    parser.add_argument(
        "--threads", type=int, default=d.sfm.num_threads, help="COLMAP threads per worker (default: %(default)s)"
    )
    parser.add_argument("--channels", default=None, help="comma-separated camera channels (default: the six CAM_*)")
    parser.add_argument("--keyframes-only", action="store_true", help="only the 2 Hz keyframes, no sweeps")
    parser.add_argument(
        "--max-features",
        type=int,
        default=d.sfm.max_num_features,
        help="SIFT features per image (default: %(default)s)",
    )
    parser.add_argument(
        "--min-inlier-ratio",
        type=float,
        default=d.min_inlier_ratio,
        help="reject a scene below this inliers/images ratio (default: %(default)s)",
    )
    parser.add_argument(
        "--device",
        choices=("auto", "cpu", "cuda"),
        default="auto",
        help="COLMAP feature extraction/matching device (default: %(default)s)",
    )
    parser.add_argument("--overwrite", action="store_true", help="recompute scenes even if cached")
    parser.add_argument(
        "--refresh",
        action="store_true",
        help="recompute scenes whose cached result was computed from other inputs (else: an error)",
    )
    parser.add_argument("--verbose", action="store_true", help="show COLMAP's log")
    add_executor_arguments(parser)


def run_cli(args: argparse.Namespace) -> int:
    scenes = None
    if args.scenes:
        scenes = [s for a in args.scenes for s in a.split(",") if s]
        if scenes == ["all"]:
            scenes = None
    conf = LiftConfig.from_dict(
        {
            "channels": args.channels.split(",") if args.channels else None,
            "keyframes_only": args.keyframes_only,
            "min_inlier_ratio": args.min_inlier_ratio,
            "max_num_features": args.max_features,
            "num_threads": args.threads,
            "device": args.device,
            "verbose": args.verbose,
        }
    )
    with executor_from_args(args, workers=args.workers) as ex:
        stats = main(
            args.root, args.out, scenes=scenes, conf=conf, overwrite=args.overwrite, refresh=args.refresh, executor=ex
        )
    print(format_summary(stats))
    print(f"wrote {args.out}/<scene>/{{{POSES_FILE}, {STATS_FILE}, {MODEL_DIR}/}}")
    return 0


def format_summary(stats: dict[str, dict]) -> str:
    lines = [
        f"{'scene':<16} {'status':<9} {'reg/img':>9} {'inliers':>7} {'scale':>8} {'reproj':>7} {'wall s':>7}  reason"
    ]
    for s, st in stats.items():
        scale = "-" if st.get("scale") is None else f"{st['scale']:.4g}"
        rep = "-" if st.get("reproj_error_px") is None else f"{st['reproj_error_px']:.2f}"
        wall = "-" if st.get("wall_s") is None else f"{st['wall_s']:.1f}"
        lines.append(
            f"{s:<16} {st['status']:<9} {st.get('n_registered', 0):>4}/{st.get('n_images', 0):<4} "
            f"{st.get('n_inliers', 0):>7} {scale:>8} {rep:>7} {wall:>7}  {st.get('reason') or ''}"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    from rubik_dataset.cli import run_module

    run_module(__name__)
