"""`rubik build`: nuScenes tree (or the embedded world) -> versioned RUBIK release.

Stages, each a cached `StageDir` under the work folder, keyed by its configuration and the
identity of what it reads (a changed config gets a new folder; changed inputs make a folder
stale, which is refused unless `refresh`; a killed build resumes):

    reader   select_scenes(tree, split | scenes, good weather)
    lift     work/lift/<lift key>/<scene>/       (lift.main: one unit per scene)
    depth    work/depth/<provider key>/          (depth.main: batches, one model per worker)
    pairs    work/pairs/<key>/<scene>/           candidate pairs + conservative pruning
    dense    work/dense/<key>/<scene>/           co-visibility criteria, one unit per chunk
    sample   bins/boxes, per-box uniform sampling (seeded, order independent)
    release  <out>/ (labels of the sampled pairs recomputed, Parquet, card, manifest)

    from rubik_dataset.builder import build
    conf = build.BuildConfig(split="test", pairs_per_box=500, depth="paper", resolution=(400, 225))
    build.main("/data/nuscenes", "releases/rubik-1.0.0", conf, work_dir="work")

Units run on an executor (`executor="local"` by default, or `"ray"`); sampling and writing
the release always run here, on the driver.
"""
from __future__ import annotations

import argparse
import dataclasses
import resource
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rubik_dataset import schema
from rubik_dataset.boxes import load_box_set
from rubik_dataset.builder import criteria, lift, pairs, release, sample, stability
from rubik_dataset.builder.depth import stage as depth_stage
from rubik_dataset.builder.depth.registry import provider_names
from rubik_dataset.builder.executors import add_executor_arguments, make_executor
from rubik_dataset.builder.nuscenes import NuScenesTree, select_scenes, tree_fingerprint
from rubik_dataset.builder.splits import scene_split
from rubik_dataset.caching import config_key
from rubik_dataset.config import arg_int, arg_resolution, format_resolution, parse_options, resolve_device
from rubik_dataset.conventions import DEFAULT_RESOLUTION
from rubik_dataset.errors import ConfigError, RubikError
from rubik_dataset.release_io import output_lock, update_manifest, write_release
from rubik_dataset.schema import sha256_file
from rubik_dataset.stage import lock

PAIRS_FORMAT = pairs.PAIRS_FORMAT
DENSE_FORMAT = criteria.DENSE_FORMAT
# fields that change where or how fast the build runs, never what it writes: left out of the
# release's card (so a Ray build and a local one, or two chunk sizes, give the same files) and
# recorded in the manifest's build section instead
RUNTIME_FIELDS = ("chunk_pairs", "batch_size", "device", "workers", "executor", "ray_address")


@dataclass(frozen=True)
class BuildConfig:
    split: str | None = "test"            # nuScenes split (test/train/val/...), or None with `scenes`
    scenes: tuple[str, ...] | str | None = None  # explicit scene list, or "all" (every scene of the tree)
    good_weather: bool = True             # drop rain / night scenes (paper)
    pairs_per_box: int = 500
    seed: int = 0
    depth: str = "paper"                  # depth provider or preset (depth.registry.provider_names())
    provider_conf: dict | None = None
    resolution: tuple[int, int] | None = DEFAULT_RESOLUTION  # working (W, H) of depth and labels; None = native
    version: str = "1.0.0"                # release version
    lift: dict | None = None              # lift configuration (None = lift's default)
    prune: bool = True                    # conservative frustum test before the dense stage
    tau: float = 0.05                     # SPEC §2 depth tolerance
    eps_deg: float = 5.0                  # SPEC §2 normal tolerance
    # label preset: "robust" (the default for new builds: 95 % of released pairs in their exact box on
    # the embedded world against 79 % for the paper's test, docs/core.md) or "paper" (SPEC §2 exactly)
    labels: str = "robust"
    stability: dict | None = None         # box stability error model and draws (stability.StabilityConf)
    min_box_stability: float = 0.0        # sample only pairs at least this stable (0: every pair)
    boxes: str = "paper"                  # "paper" or the path of a boxes.json
    chunk_pairs: int = 4096               # dense stage: pairs per chunk file (resume granularity)
    batch_size: int = 16                  # pairs per pair_criteria call
    device: str = "auto"                  # "cpu", "cuda" or "auto"
    workers: int = 1                      # local executor: scenes lifted in parallel processes
    executor: str = "local"               # "local" or "ray"
    ray_address: str | None = None        # Ray cluster ("auto", host:port); None starts a local instance

    def __post_init__(self):
        if self.scenes is None and self.split is None:
            raise ConfigError("BuildConfig: give a split (test/train/val) or a scene list (scenes=...)")
        if isinstance(self.scenes, list):
            object.__setattr__(self, "scenes", tuple(self.scenes))
        if self.resolution is not None:
            object.__setattr__(self, "resolution", tuple(int(x) for x in self.resolution))
        for name, lo in (("pairs_per_box", 1), ("chunk_pairs", 1), ("batch_size", 1), ("workers", 1)):
            if int(getattr(self, name)) < lo:
                raise ConfigError(f"BuildConfig: {name} must be >= {lo}, got {getattr(self, name)}")
        if not (self.tau > 0 and 0 <= self.eps_deg < 90):
            raise ConfigError(f"BuildConfig: tau must be > 0 and eps_deg in [0, 90), got {self.tau}, {self.eps_deg}")
        if self.labels not in criteria.LABEL_PRESETS:
            raise ConfigError(f"BuildConfig: labels must be one of {sorted(criteria.LABEL_PRESETS)}, "
                              f"got {self.labels!r}")
        st = self.stability_conf  # validates
        if not (isinstance(self.min_box_stability, (int, float)) and 0 <= self.min_box_stability <= 1):
            raise ConfigError(f"BuildConfig: min_box_stability must be in [0, 1], got {self.min_box_stability!r}")
        if self.min_box_stability > 0 and st.draws == 0:
            raise ConfigError("BuildConfig: min_box_stability needs stability draws (stability={'draws': 16})")

    def to_json(self) -> dict:
        """The configuration as the release records it (runtime-only fields left out)."""
        d = dataclasses.asdict(self)
        for k in RUNTIME_FIELDS:
            d.pop(k)
        d["scenes"] = list(self.scenes) if isinstance(self.scenes, tuple) else self.scenes
        d["resolution"] = list(self.resolution) if self.resolution else None
        d["stability"] = self.stability_conf.to_json()
        return d

    @property
    def label_params(self) -> criteria.LabelParams:
        return criteria.LabelParams.preset(self.labels, tau=self.tau, eps_deg=self.eps_deg)

    @property
    def stability_conf(self) -> stability.StabilityConf:
        return stability.StabilityConf.from_dict(self.stability)


def release_split(conf: BuildConfig) -> str:
    return conf.split if conf.scenes is None else "custom"


class _Timer:
    def __init__(self):
        self.times: dict[str, float] = {}

    def __call__(self, name: str):
        timer = self

        class _T:
            def __enter__(self):
                self.t0 = time.perf_counter()

            def __exit__(self, *exc):
                timer.times[name] = round(time.perf_counter() - self.t0, 3)

        return _T()


def lift_folder(work: Path, conf: BuildConfig) -> Path:
    """Where a build keeps its lift: one folder per lift configuration."""
    return Path(work) / "lift" / lift.resolve_conf(conf.lift).config_key


def _sha16(path: Path) -> str:
    return sha256_file(path)[:16]


def main(root, out, conf: BuildConfig | None = None, work_dir=None, progress: bool = True, *,
         overwrite: bool = False, refresh: bool = False, executor=None) -> Path:
    """Build a release at `out` from the nuScenes tree at `root`; returns `out`.

    `overwrite` allows replacing an existing release at `out`; `refresh` recomputes stage
    caches that were computed from other inputs (else they are an error); `executor`
    overrides `conf.executor` (an executor from `rubik_dataset.builder.executors`)."""
    conf = conf or BuildConfig()
    root, out = Path(root), Path(out)
    work = Path(work_dir) if work_dir is not None else out.with_name(out.name + ".work")
    device = resolve_device(conf.device)
    boxes = load_box_set(conf.boxes)
    with output_lock(out, overwrite), lock(work, "work folder"):
        work.mkdir(parents=True, exist_ok=True)
        own = executor is None
        executor = executor or make_executor(conf.executor, conf.ray_address, workers=conf.workers)
        try:
            return _build(root, out, conf, work, device, boxes, progress, refresh, executor)
        finally:
            if own:
                executor.close()


def _build(root: Path, out: Path, conf: BuildConfig, work: Path, device: str, boxes, progress: bool, refresh: bool,
           executor) -> Path:
    timer, t_start = _Timer(), time.time()
    with timer("reader"):
        tree = NuScenesTree(root)
        scenes = list(select_scenes(tree, split=conf.split if conf.scenes is None else None,
                                    scenes=list(conf.scenes) if isinstance(conf.scenes, tuple) else conf.scenes,
                                    good_weather=conf.good_weather))
        if not scenes:
            raise RubikError(f"no scene of {root} matches split={conf.split!r} scenes={conf.scenes!r} "
                             f"(good_weather={conf.good_weather}): check --split/--scenes")
    lift_conf = lift.resolve_conf(conf.lift)
    lift_dir = lift_folder(work, conf)
    with timer("lift"):
        lift_stats = lift.main(root, lift_dir, scenes=scenes, conf=lift_conf, progress=progress, refresh=refresh,
                               executor=executor)
    kept = [s for s in scenes if lift_stats.get(s, {}).get("status") == "ok"]
    rejected = {s: lift_stats.get(s, {}).get("reason") for s in scenes if s not in kept}
    if not kept:
        raise RubikError(f"every scene was rejected by the lift stage ({', '.join(scenes[:5])}…): "
                         f"see {lift_dir}/<scene>/{lift.STATS_FILE} for the reasons")
    with timer("depth"):
        depth_cache = Path(depth_stage.main(root, lift_dir, work / "depth", provider=conf.depth,
                                            provider_conf=conf.provider_conf, resolution=conf.resolution,
                                            scenes=kept, progress=progress, refresh=refresh, executor=executor))
    lift_ids = {s: _sha16(lift_dir / s / lift.POSES_FILE) for s in kept}
    depth_id = _sha16(depth_cache / depth_stage.INDEX_FILE)
    pairs_key = config_key({"format": PAIRS_FORMAT, "depth": depth_cache.name, "depth_index": depth_id,
                            "prune": conf.prune, "lift": lift_ids})
    pairs_dir = work / "pairs" / pairs_key
    with timer("pairs"):
        pair_stats = pairs.main(lift_dir, depth_cache, pairs_dir, kept, prune=conf.prune, progress=progress,
                                refresh=refresh, executor=executor)
    params = conf.label_params
    dense_key = config_key({"format": DENSE_FORMAT, "pairs": pairs_key, "labels": params.key(),
                            "chunk_pairs": conf.chunk_pairs})
    dense_dir = work / "dense" / dense_key
    with timer("dense"):
        criteria.main(pairs_dir, depth_cache, dense_dir, kept, chunk_pairs=conf.chunk_pairs,
                      batch_size=conf.batch_size, params=params, device=device, progress=progress,
                      executor=executor, refresh=refresh)

    with timer("sample"):
        st_conf = conf.stability_conf
        reserve = st_conf.reserve if conf.min_box_stability > 0 else 1
        sampler = sample.BoxSampler(boxes, conf.pairs_per_box, conf.seed, reserve=reserve)
        scene_images = {}
        for s in kept:
            if pairs.scene_done(pairs_dir / s) is None:
                continue
            scene_images[s] = pairs.read_scene_images(pairs_dir / s / pairs.IMAGES_FILE)
            for t in criteria.iter_results(dense_dir / s):
                sampler.add(s, t.column("i").to_numpy(), t.column("j").to_numpy(), scene_images[s].filenames,
                            t.column("overlap_pct").to_numpy(zero_copy_only=False),
                            t.column("scale_ratio").to_numpy(zero_copy_only=False),
                            t.column("viewpoint_deg").to_numpy(zero_copy_only=False))
        picked = sampler.result()
    if len(picked["pair_id"]) == 0:
        raise RubikError(f"no candidate pair of {len(kept)} scene(s) falls in any box: the scenes are too small "
                         "or the depth is invalid (check the depth cache); nothing to release")

    with timer("stability"):
        def evaluate(rows):
            return stability.stability_of(rows, scene_images, depth_cache, params, st_conf, boxes, device=device,
                                          progress=progress)
        stable_report = {}
        if conf.min_box_stability > 0:
            picked, stable_report = stability.select_stable(picked, conf.pairs_per_box, conf.min_box_stability,
                                                            evaluate)
        else:
            picked.update(evaluate(picked))

    with timer("release"):
        split = release_split(conf)
        rows = criteria.label_sampled(picked, scene_images, depth_cache, params, batch_size=conf.batch_size,
                                      device=device, progress=progress)
        n_rebinned = criteria.rebin(rows, boxes)
        order = np.lexsort((rows["pair_id"].astype(str), rows["box"]))
        rows = {k: v[order] for k, v in rows.items()}
        per_scene_split = {s: (split if conf.scenes is None else (scene_split(s) or "custom")) for s in kept}
        tables = release.release_tables(rows, scene_images, depth_cache, depth_cache.name, per_scene_split)
        box_counts = sampler.counts_json()
        in_release = {int(b): int(n) for b, n in zip(*np.unique(rows["box"], return_counts=True))}
        median_stab = {int(b): float(np.nanmedian(rows["box_stability"][rows["box"] == b]))
                       for b in in_release if np.isfinite(rows["box_stability"][rows["box"] == b]).any()}
        for c in box_counts:
            c["in_release"] = in_release.get(c["box"], 0)
            c["median_box_stability"] = median_stab.get(c["box"])
            if conf.min_box_stability > 0:  # the reserve stands in for `available`: what was looked at
                rep = stable_report.get(c["box"], {"evaluated": 0, "unstable": 0})
                c["sampled"] = min(c["requested"], rep["evaluated"] - rep["unstable"])
                c["shortfall"] = c["requested"] - c["sampled"]
                c.update({"stability_evaluated": rep["evaluated"], "unstable": rep["unstable"]})
        totals = {
            "n_pairs_total": sum(v.get("n_pairs", 0) for v in pair_stats.values()),
            "n_candidates": sum(v.get("n_candidates", 0) for v in pair_stats.values()),
            "n_eligible": sum(c["available"] for c in box_counts),
            "n_binned": sampler.n_binned,
        }
        manifest = {
            "source": {"dataset": "nuScenes", "root": str(root.resolve()), "version": getattr(tree, "version", None),
                       "tables": tree_fingerprint(tree)},
            "split": split,
            "scenes": kept,
            "scenes_rejected": [s for s in scenes if s not in kept],
            "scenes_rejected_reasons": rejected,
            "scene_splits": per_scene_split,
            "config": conf.to_json(),
            "stages": {"lift": {"key": lift_conf.config_key, "poses_sha256": lift_ids},
                       "depth": {"key": depth_cache.name, "index_sha256": depth_id},
                       "pairs": pairs_key, "dense": dense_key},
            "labels": {"preset": conf.labels, "options": params.options().to_dict()},
            "stability": {**st_conf.to_json(), "min_box_stability": conf.min_box_stability},
            "counts": {**totals, "rebinned_on_release": n_rebinned},
            "boxes": box_counts,
            "build": {"device": device, "executor": executor.describe(),
                      "runtime": {k: getattr(conf, k) for k in RUNTIME_FIELDS},
                      "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)},
        }
        out = write_release(out, tables, split=split, boxes=boxes, box_counts=box_counts, version=conf.version,
                            card_config=conf.to_json(), card_stats=totals, scenes=kept, manifest_extra=manifest,
                            progress=progress)
    summary = executor.summary()
    update_manifest(out, build={"stage_seconds": timer.times, "created_utc": time.strftime(
        "%Y-%m-%dT%H:%M:%SZ", time.gmtime(t_start)), "executor_stages": summary})
    if progress:
        print(build_summary(tables[schema.PAIRS_CONFIG].num_rows, box_counts, totals, rejected, out, timer.times,
                            summary), file=sys.stderr)
    return out


def build_summary(n_pairs: int, box_counts: list[dict], totals: dict, rejected: dict, out: Path,
                  times: dict | None = None, executor_stats: dict | None = None) -> str:
    """What a build wrote, with every shortfall named (never just the size of the box set)."""
    filled = [c for c in box_counts if c["in_release"] > 0]
    short = [c for c in box_counts if c["shortfall"] > 0]
    lines = [f"rubik build: {n_pairs} pairs in {len(filled)} of {len(box_counts)} boxes "
             f"({totals['n_candidates']} candidates of {totals['n_pairs_total']} pairs) -> {out}"]
    empty = [c["box"] for c in box_counts if c["in_release"] == 0]
    if empty:
        lines.append(f"  {len(empty)} box(es) have no pair: {', '.join(map(str, empty))}")
    partial = [c for c in short if c["in_release"] > 0]
    if partial:
        lines.append(f"  {len(partial)} box(es) fell short of {box_counts[0]['requested']} pairs: "
                     + ", ".join(f"{c['box']} ({c['in_release']})" for c in partial))
    if rejected:
        lines.append(f"  {len(rejected)} scene(s) rejected by the lift: "
                     + "; ".join(f"{s}: {r}" for s, r in list(rejected.items())[:5]))
    if times:
        lines.append("  stages: " + ", ".join(f"{k} {v:.1f} s" for k, v in times.items()))
    for stage, st in (executor_stats or {}).items():
        lines.append(f"  {stage}: {st['units']} units, {st['wall_s']:.1f} s wall, {st['cpu_s']:.1f} CPU-s, "
                     f"{st['workers']} worker(s), {st['retries']} retries")
    return "\n".join(lines)


# --------------------------------------------------------------------------- CLI
def configure_cli(parser: argparse.ArgumentParser) -> None:
    d = BuildConfig()
    parser.epilog = (
        "examples:\n"
        "  rubik build --root /data/nuscenes --out releases/rubik-test --split test\n"
        "  rubik build --root /data/nuscenes --out releases/rubik-paper --split test --labels paper\n"
        "  rubik build --root /data/nuscenes --out releases/rubik-train --split train --pairs-per-box 5000\n"
        "  rubik build --root data/world --out releases/synth --scenes all --depth truth --resolution 200x113\n"
        "  rubik build --root /data/nuscenes --out releases/rubik-test --executor ray --ray-address auto\n"
        "Stage caches live in --work (default: <out>.work); rerun the same command to resume."
    )
    parser.add_argument(
        "--root", required=True, type=Path, help="nuScenes root (or an embedded world from `rubik synth`)"
    )
    parser.add_argument("--out", required=True, type=Path, help="release directory to write")
    g = parser.add_mutually_exclusive_group()
    g.add_argument("--split", default=None, help=f"nuScenes split: test, train or val (default: {d.split})")
    g.add_argument(
        "--scenes", nargs="+", default=None, help="explicit scene names, or 'all' for every scene of the tree"
    )
    parser.add_argument("--all-weather", action="store_true", help="keep rain and night scenes (the paper drops them)")
    parser.add_argument(
        "--pairs-per-box", type=arg_int(1), default=d.pairs_per_box, help="pairs sampled per box (default: %(default)s)"
    )
    parser.add_argument("--seed", type=arg_int(0), default=d.seed, help="sampling seed (default: %(default)s)")
    parser.add_argument(
        "--depth", default=d.depth, choices=provider_names(), help="depth provider or preset (default: %(default)s)"
    )
    parser.add_argument(
        "--depth-conf",
        nargs="+",
        default=None,
        metavar="OPTION",
        help="provider options: a JSON object, @file.json or key=value pairs",
    )
    parser.add_argument(
        "--resolution",
        type=arg_resolution,
        default=d.resolution,
        help=f"working resolution WxH of depth and labels, or 'native' (default: {format_resolution(d.resolution)})",
    )
    parser.add_argument("--version", default=d.version, help="release version X.Y.Z (default: %(default)s)")
    parser.add_argument(
        "--work", "--work-dir", dest="work", type=Path, default=None, help="stage cache directory (default: <out>.work)"
    )
    parser.add_argument("--boxes", default=d.boxes, help="'paper' (33 boxes) or a boxes.json (default: %(default)s)")
    parser.add_argument("--no-prune", action="store_true", help="skip the conservative frustum pruning")
    parser.add_argument(
        "--labels", default=d.labels, choices=sorted(criteria.LABEL_PRESETS),
        help="co-visibility test: 'robust' (line-of-sight normal test, per-tap depth test, pose tolerance: "
             "95 %% of released pairs in their exact box on the embedded world, docs/core.md) or 'paper' (SPEC §2, "
             "the paper's method exactly: 79 %%) (default: %(default)s)")
    parser.add_argument(
        "--stability", nargs="+", default=None, metavar="OPTION",
        help="box stability: draws, rot_sigma_deg, trans_sigma_m, depth_scale_sigma, reserve as key=value, "
             "a JSON object or @file.json (default: draws=16 rot_sigma_deg=0.1 trans_sigma_m=0.05 "
             "depth_scale_sigma=0.02; draws=0 leaves the columns null)")
    parser.add_argument(
        "--min-box-stability", type=float, default=d.min_box_stability, metavar="FRACTION",
        help="sample only pairs whose box survives at least this fraction of the draws, e.g. 0.8 "
             "(default: %(default)s = every pair)")
    parser.add_argument(
        "--chunk-pairs",
        type=arg_int(1),
        default=d.chunk_pairs,
        help="pairs per dense chunk file, the unit of work and of resume (default: %(default)s)",
    )
    parser.add_argument(
        "--batch-size",
        type=arg_int(1),
        default=d.batch_size,
        help="pairs per batched co-visibility call (default: %(default)s)",
    )
    parser.add_argument("--device", default=d.device, help="cpu, cuda or auto (default: %(default)s)")
    parser.add_argument(
        "--workers",
        type=arg_int(1),
        default=d.workers,
        help="local executor: scenes lifted in parallel processes (default: %(default)s)",
    )
    parser.add_argument("--overwrite", action="store_true", help="replace an existing release at --out")
    parser.add_argument(
        "--refresh",
        action="store_true",
        help="recompute stage caches computed from other inputs (a changed tree); else an error",
    )
    add_executor_arguments(parser)


def run_cli(args: argparse.Namespace) -> int:
    scenes = None
    if args.scenes:
        scenes = "all" if args.scenes == ["all"] else tuple(s for a in args.scenes for s in a.split(",") if s)
    conf = BuildConfig(
        split=None if scenes else (args.split or "test"),
        scenes=scenes,
        good_weather=not args.all_weather,
        pairs_per_box=args.pairs_per_box,
        seed=args.seed,
        depth=args.depth,
        provider_conf=parse_options(args.depth_conf, "--depth-conf") or None,
        resolution=args.resolution,
        version=args.version,
        prune=not args.no_prune,
        boxes=args.boxes,
        labels=args.labels,
        stability=parse_options(args.stability, "--stability") or None,
        min_box_stability=args.min_box_stability,
        chunk_pairs=args.chunk_pairs,
        batch_size=args.batch_size,
        device=args.device,
        workers=args.workers,
        executor=args.executor,
        ray_address=args.ray_address,
    )
    out = main(args.root, args.out, conf, work_dir=args.work, overwrite=args.overwrite, refresh=args.refresh)
    print(out)
    return 0


if __name__ == "__main__":
    from rubik_dataset.cli import run_module

    run_module(__name__)
