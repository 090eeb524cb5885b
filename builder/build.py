"""`rubik build`: nuScenes tree (or the embedded world) -> versioned RUBIK release.

Stages, each cached under the work directory and keyed by its configuration
(a changed config recomputes, an unchanged one is reused; a killed build resumes):

    reader   select_scenes(tree, split | scenes, good weather)
    lift     work/lift/<scene>/            (lift.main, keyed by its own config_key)
    depth    work/depth/<provider key>/    (depth.main)
    pairs    work/pairs/<key>/<scene>/     candidate pairs + conservative pruning
    dense    work/dense/<key>/<scene>/     co-visibility criteria, chunk files
    sample   bins/boxes, per-box uniform sampling (seeded, order independent)
    release  <out>/ (labels of the sampled pairs recomputed, Parquet, card, manifest)

    from rubik_dataset.builder import build
    conf = build.BuildConfig(split="test", pairs_per_box=500, depth="paper", resolution=(400, 225))
    build.main("/data/nuscenes", "releases/rubik-1.0.0", conf, work_dir="work")
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import resource
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import __version__, schema
from ..caching import config_key
from ..errors import RubikError

PAIRS_FORMAT = 1   # bump when the candidate files change meaning
DENSE_FORMAT = 1   # bump when the dense chunk files change meaning


@dataclass(frozen=True)
class BuildConfig:
    split: str | None = "test"            # nuScenes split (test/train/val/...), or None with `scenes`
    scenes: tuple[str, ...] | str | None = None  # explicit scene list, or "all" (every scene of the tree)
    good_weather: bool = True             # drop rain / night scenes (paper)
    pairs_per_box: int = 500
    seed: int = 0
    depth: str = "paper"                  # depth provider or preset (depth_providers.provider_names())
    provider_conf: dict | None = None
    resolution: tuple[int, int] | None = (400, 225)  # working (W, H) of depth and labels; None = native
    version: str = "1.0.0"                # release version
    lift: dict | None = None              # lift configuration (None = lift's default)
    prune: bool = True                    # conservative frustum test before the dense stage
    tau: float = 0.05                     # SPEC §2 depth tolerance
    eps_deg: float = 5.0                  # SPEC §2 normal tolerance
    boxes: str = "paper"                  # "paper" or the path of a boxes.json
    chunk_pairs: int = 4096               # dense stage: pairs per chunk file (resume granularity)
    batch_size: int = 16                  # pairs per pair_criteria call
    device: str = "auto"                  # "cpu", "cuda" or "auto"
    workers: int = 1                      # lift workers

    def __post_init__(self):
        if self.scenes is None and self.split is None:
            raise ValueError("BuildConfig: give a split (test/train/val) or a scene list (scenes=...)")
        if isinstance(self.scenes, list):
            object.__setattr__(self, "scenes", tuple(self.scenes))
        if self.resolution is not None:
            object.__setattr__(self, "resolution", tuple(int(x) for x in self.resolution))
        if self.pairs_per_box < 1:
            raise ValueError(f"pairs_per_box must be >= 1, got {self.pairs_per_box}")

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["scenes"] = list(self.scenes) if isinstance(self.scenes, tuple) else self.scenes
        d["resolution"] = list(self.resolution) if self.resolution else None
        return d


# CI: the conftest world (1 scene of 320×180 images), exact depth, maps at 1/4 (like 400×225
# for nuScenes' 1600×900), few pairs.
TEST_CONFIG = BuildConfig(split=None, scenes="all", depth="truth", resolution=(80, 45), pairs_per_box=8,
                          chunk_pairs=512, batch_size=32, device="cpu", version="0.0.0-test")
# `rubik demo` (kwargs, see rubik_dataset/demo.py).
DEMO_CONFIG = dict(split=None, scenes="all", depth="truth", resolution=(200, 113), pairs_per_box=20,
                   version="0.0.0-demo")


def stage_key(obj) -> str:
    return config_key(obj)


def _device(name: str) -> str:
    if name != "auto":
        return name
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def _load_boxes(spec: str):
    from ..boxes import boxes_from_json, paper_boxes

    if spec == "paper":
        return paper_boxes()
    p = Path(spec)
    if not p.exists():
        raise RubikError(f"boxes file {p} not found: pass 'paper' or the path of a boxes.json")
    data = json.loads(p.read_text())
    return boxes_from_json(data["boxes"] if isinstance(data, dict) else data)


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


def main(root, out, conf: BuildConfig | None = None, work_dir=None, progress: bool = True) -> Path:
    """Build a release at `out` from the nuScenes tree at `root`; returns `out`."""
    from . import card, dense, lift, pairs, release, sample
    from . import depth as depth_stage
    from .nuscenes import NuScenesTree, select_scenes
    from .splits import scene_split

    conf = conf or BuildConfig()
    root, out = Path(root), Path(out)
    work = Path(work_dir) if work_dir is not None else out.with_name(out.name + ".work")
    work.mkdir(parents=True, exist_ok=True)
    timer, t_start = _Timer(), time.time()
    device = _device(conf.device)
    boxes = _load_boxes(conf.boxes)

    with timer("reader"):
        tree = NuScenesTree(root)
        scenes = list(select_scenes(tree, split=conf.split if conf.scenes is None else None,
                                    scenes=list(conf.scenes) if isinstance(conf.scenes, tuple) else conf.scenes,
                                    good_weather=conf.good_weather))
        if not scenes:
            raise RubikError(f"no scene of {root} matches split={conf.split!r} scenes={conf.scenes!r} "
                             f"(good_weather={conf.good_weather}): check --split/--scenes")
    with timer("lift"):
        lift_stats = lift.main(root, work / "lift", scenes=scenes, conf=conf.lift, workers=conf.workers,
                                progress=progress)
    kept = [s for s in scenes if lift_stats.get(s, {}).get("status") == "ok"]
    if not kept:
        raise RubikError(f"every scene was rejected by the lift stage ({', '.join(scenes[:5])}…): "
                         f"see {work / 'lift'}/<scene>/stats.json for the reasons")
    with timer("depth"):
        depth_cache = Path(depth_stage.main(root, work / "lift", work / "depth", provider=conf.depth,
                                            provider_conf=conf.provider_conf, resolution=conf.resolution,
                                            scenes=kept, progress=progress))
    lift_keys = {s: lift_stats[s].get("config_key") for s in kept}
    pairs_key = stage_key({"format": PAIRS_FORMAT, "depth": depth_cache.name, "prune": conf.prune, "lift": lift_keys})
    pairs_dir = work / "pairs" / pairs_key
    with timer("pairs"):
        pair_stats = pairs.main(work / "lift", depth_cache, pairs_dir, kept, prune=conf.prune, progress=progress)
    dense_key = stage_key({"format": DENSE_FORMAT, "pairs": pairs_key, "tau": conf.tau, "eps_deg": conf.eps_deg,
                           "chunk_pairs": conf.chunk_pairs})
    dense_dir = work / "dense" / dense_key
    with timer("dense"):
        dense.main(pairs_dir, depth_cache, dense_dir, kept, chunk_pairs=conf.chunk_pairs,
                   batch_size=conf.batch_size, tau=conf.tau, eps_deg=conf.eps_deg, device=device, progress=progress)

    with timer("sample"):
        sampler = sample.BoxSampler(boxes, conf.pairs_per_box, conf.seed)
        scene_images = {}
        for s in kept:
            if not pairs.scene_done(pairs_dir / s):
                continue
            scene_images[s] = pairs.read_scene_images(pairs_dir / s / pairs.IMAGES_FILE)
            for t in dense.iter_results(dense_dir / s):
                sampler.add(s, t.column("i").to_numpy(), t.column("j").to_numpy(), scene_images[s].filenames,
                            t.column("overlap_pct").to_numpy(zero_copy_only=False),
                            t.column("scale_ratio").to_numpy(zero_copy_only=False),
                            t.column("viewpoint_deg").to_numpy(zero_copy_only=False))
        picked = sampler.result()
    if len(picked["pair_id"]) == 0:
        raise RubikError(f"no candidate pair of {len(kept)} scene(s) falls in any box: the scenes are too small "
                         "or the depth is invalid (check the depth cache); nothing to release")

    with timer("release"):
        split = release_split(conf)
        rows = release.label_sampled(picked, scene_images, depth_cache, conf.tau, conf.eps_deg,
                                     batch_size=conf.batch_size, device=device, progress=progress)
        n_rebinned = release.rebin(rows, boxes)
        order = np.lexsort((rows["pair_id"].astype(str), rows["box"]))
        rows = {k: v[order] for k, v in rows.items()}
        stage = release.prepare_out(out)
        per_scene_split = {s: (split if conf.scenes is None else (scene_split(s) or "custom")) for s in kept}
        counts = release.write_data(stage, rows, scene_images, split, depth_cache, depth_cache.name,
                                    scene_split=per_scene_split)
        box_counts = sampler.counts_json()
        in_release = {int(b): int(n) for b, n in zip(*np.unique(rows["box"], return_counts=True))}
        for c in box_counts:
            c["in_release"] = in_release.get(c["box"], 0)
        from ..boxes import boxes_to_json

        release.write_json(stage / schema.BOXES_FILE, {"boxes": boxes_to_json(boxes), "counts": box_counts,
                                                       "pairs_per_box": conf.pairs_per_box, "seed": conf.seed})
        totals = {
            "n_pairs_total": sum(v.get("n_pairs", 0) for v in pair_stats.values()),
            "n_candidates": sum(v.get("n_candidates", 0) for v in pair_stats.values()),
            "n_eligible": sum(c["available"] for c in box_counts),
            "n_binned": sampler.n_binned,
        }
        (stage / schema.CARD_FILE).write_text(card.render_card(
            split=split, counts=counts, version=conf.version, boxes=boxes, box_counts=box_counts,
            scenes=kept, config=conf.to_json(), stats=totals))
        files = release.file_checksums(stage)
        manifest = {
            "name": "RUBIK",
            "release_version": conf.version,
            "format_version": schema.RELEASE_FORMAT_VERSION,
            "builder_version": __version__,
            "source": {"dataset": "nuScenes", "root": str(root.resolve()), "version": getattr(tree, "version", None)},
            "split": split,
            "scenes": kept,
            "scenes_rejected": [s for s in scenes if s not in kept],
            "scene_splits": per_scene_split,
            "config": conf.to_json(),
            "stages": {"lift": lift_keys, "depth": depth_cache.name, "pairs": pairs_key, "dense": dense_key},
            "counts": {**counts, **totals, "rebinned_on_release": n_rebinned},
            "boxes": box_counts,
            "build": {"created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t_start)),
                      "device": device, "python": sys.version.split()[0],
                      "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)},
            "files": files,
        }
        release.write_json(stage / schema.MANIFEST_FILE, manifest)
        out = release.finalize(stage, out)
    manifest["build"]["stage_seconds"] = timer.times
    release.write_json(out / schema.MANIFEST_FILE, manifest)  # the manifest is not in its own checksums
    if progress:
        print(f"rubik build: {counts['pairs']} pairs in {len(box_counts)} boxes "
              f"({totals['n_candidates']} candidates of {totals['n_pairs_total']} pairs) -> {out}", file=sys.stderr)
    return out


# --------------------------------------------------------------------------- CLI
def _resolution(text: str):
    if text.lower() in ("native", "full"):
        return None
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--resolution: expected WxH (e.g. 400x225) or 'native', got {text!r}")
    return (w, h)


def configure_cli(parser: argparse.ArgumentParser) -> None:
    d = BuildConfig()
    parser.epilog = ("examples:\n"
                     "  rubik build --root /data/nuscenes --out releases/rubik-test --split test\n"
                     "  rubik build --root /data/nuscenes --out releases/rubik-train --split train --pairs-per-box 5000\n"
                     "  rubik build --root data/world --out releases/synth --scenes all --depth truth --resolution 200x113\n"
                     "Stage caches live in --work (default: <out>.work); rerun the same command to resume.")
    parser.add_argument("--root", required=True, type=Path, help="nuScenes root (or an embedded world from `rubik synth`)")
    parser.add_argument("--out", required=True, type=Path, help="release directory to write")
    g = parser.add_mutually_exclusive_group()
    g.add_argument("--split", default=None, help=f"nuScenes split: test, train or val (default: {d.split})")
    g.add_argument("--scenes", nargs="+", default=None, help="explicit scene names, or 'all' for every scene of the tree")
    parser.add_argument("--all-weather", action="store_true", help="keep rain and night scenes (the paper drops them)")
    parser.add_argument("--pairs-per-box", type=int, default=d.pairs_per_box, help="pairs sampled per box (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=d.seed, help="sampling seed (default: %(default)s)")
    parser.add_argument("--depth", default=d.depth, help="depth provider or preset: truth, paper, unidepth, "
                        "depth-anything-v2, composite (default: %(default)s)")
    parser.add_argument("--depth-conf", default=None, help="provider configuration as JSON")
    parser.add_argument("--resolution", type=_resolution, default=d.resolution,
                        help="working resolution WxH of depth and labels, or 'native' (default: 400x225)")
    parser.add_argument("--version", default=d.version, help="release version X.Y.Z (default: %(default)s)")
    parser.add_argument("--work", type=Path, default=None, help="stage cache directory (default: <out>.work)")
    parser.add_argument("--boxes", default=d.boxes, help="'paper' (33 boxes) or a boxes.json (default: %(default)s)")
    parser.add_argument("--no-prune", action="store_true", help="skip the conservative frustum pruning")
    parser.add_argument("--chunk-pairs", type=int, default=d.chunk_pairs, help="pairs per dense chunk file (default: %(default)s)")
    parser.add_argument("--batch-size", type=int, default=d.batch_size, help="pairs per batched call (default: %(default)s)")
    parser.add_argument("--device", default=d.device, help="cpu, cuda or auto (default: %(default)s)")
    parser.add_argument("--workers", type=int, default=d.workers, help="parallel lift workers (default: %(default)s)")


def run_cli(args: argparse.Namespace) -> int:
    scenes = None
    if args.scenes:
        scenes = "all" if args.scenes == ["all"] else tuple(args.scenes)
    try:
        provider_conf = json.loads(args.depth_conf) if args.depth_conf else None
    except json.JSONDecodeError as e:
        raise RubikError(f"--depth-conf is not valid JSON ({e}): pass e.g. '{{\"device\": \"cuda\"}}'") from None
    conf = BuildConfig(split=None if scenes else (args.split or "test"), scenes=scenes,
                       good_weather=not args.all_weather, pairs_per_box=args.pairs_per_box, seed=args.seed,
                       depth=args.depth, provider_conf=provider_conf, resolution=args.resolution,
                       version=args.version, prune=not args.no_prune, boxes=args.boxes,
                       chunk_pairs=args.chunk_pairs, batch_size=args.batch_size, device=args.device,
                       workers=args.workers)
    out = main(args.root, args.out, conf, work_dir=args.work)
    print(out)
    return 0


if __name__ == "__main__":
    from rubik_dataset.cli import run_module

    run_module(__name__)
