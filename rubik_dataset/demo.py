"""`rubik demo` (what `make demo` runs): the whole pipeline on a small embedded world.

synth -> build (lift with pycolmap, depth, co-visibility, criteria, boxes, release)
-> eval (sift, oracle) -> report -> show. Every stage is the real one; each is
cached on disk, so a second run only redoes what changed. Prints the time of each
stage and where everything is.
"""
from __future__ import annotations

import argparse
import json
import time
from contextlib import contextmanager
from pathlib import Path

from rubik_dataset.builder import build
from rubik_dataset.evaluation import report, run
from rubik_dataset.loaders import show
from rubik_dataset.release_io import read_pairs
from rubik_dataset.world import synth

DEMO_METHODS = ("sift", "oracle")
# Small enough for ~10 minutes on 2 cores: 2 scenes × 3 s × 12 Hz × 6 cameras = 432 images.
DEMO_WORLD = dict(width=400, height=225, duration=3.0, workers=2)
# The demo's build: exact depth, maps at 200×113, 20 pairs per box. The two scenes are lifted
# side by side with one COLMAP thread each: the incremental mapper is mostly serial, so two
# one-thread lifts use both cores where one two-thread lift leaves one idle (the thread count
# is not part of the lift's key: the cache is the default lift's).
DEMO_CONFIG = dict(split=None, scenes="all", depth="truth", resolution=(200, 113), pairs_per_box=20,
                   version="0.0.0-demo", workers=2, lift={"num_threads": 1})


@contextmanager
def _stage(name: str, timings: dict):
    print(f"\n=== {name} ===", flush=True)
    t0 = time.perf_counter()
    yield
    timings[name] = time.perf_counter() - t0
    print(f"--- {name}: {timings[name]:.1f} s", flush=True)


def _illustrative_pair(release: Path) -> str:
    """A pair whose overlay shows all three labels well: overlap closest to 50 %."""
    t = read_pairs(release, columns=["pair_id", "overlap_pct"]).to_pydict()
    best = min(range(len(t["pair_id"])), key=lambda i: abs((t["overlap_pct"][i] or 0.0) - 50.0))
    return t["pair_id"][best]


def main(out: Path, scenes: int = 2, seed: int = 0, width: int | None = None, height: int | None = None,
         methods=DEMO_METHODS, pairs_per_box: int | None = None) -> dict:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    world_kw = {**DEMO_WORLD, **{k: v for k, v in dict(width=width, height=height).items() if v is not None}}

    with _stage("synth: embedded world in nuScenes layout", timings):
        world = synth.main(out / "world", scenes=scenes, seed=seed, **world_kw)
    with _stage("build: lift -> depth -> pairs -> co-visibility -> boxes -> release", timings):
        conf = build.BuildConfig(
            **{**DEMO_CONFIG, **({} if pairs_per_box is None else {"pairs_per_box": pairs_per_box})}
        )
        # the demo owns its folder: a second `make demo` replaces its release
        release = build.main(world, out / "release", conf=conf, work_dir=out / "work", overwrite=True)
    results = []
    for method in methods:
        with _stage(f"eval: {method}", timings):
            results.append(run.main(release, world, method, out / "results" / f"{method}.parquet"))
    with _stage("report: tables and figures", timings):
        report_dir = report.main(results, out / "report")
    with _stage("show: a pair with its co-visibility overlay", timings):
        pair_png = out / "figures" / "pair.png"
        pair_png.parent.mkdir(parents=True, exist_ok=True)
        fig = show.render_pair(release, world, pair_id=_illustrative_pair(release))
        fig.savefig(pair_png, dpi=110)

    total = sum(timings.values())
    print("\n=== RUBIK demo finished ===")
    for name, s in timings.items():
        print(f"  {s:7.1f} s  {name}")
    print(f"  {total:7.1f} s  total")
    where = {
        "world (nuScenes layout)": world,
        "release (open with datasets.load_dataset)": release,
        "per-pair results": out / "results",
        "report (tables, figures)": report_dir,
        "pair figure": pair_png,
        "stage caches": out / "work",
    }
    for what, path in where.items():
        print(f"  {what:45s} {path}")
    summary = {"timings_s": timings, "total_s": total, "paths": {k: str(v) for k, v in where.items()}}
    (out / "demo_summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def configure_cli(p: argparse.ArgumentParser) -> None:
    p.description = (__doc__ or "").split("\n\n")[0]
    p.epilog = (
        "example:\n  rubik demo --out demo            # what `make demo` runs\n  rubik demo --out /tmp/d --scenes 1"
    )
    p.add_argument("--out", type=Path, default=Path("demo"), help="output folder (default: demo/)")
    p.add_argument("--scenes", type=int, default=2, help="number of embedded-world scenes (default: 2)")
    p.add_argument("--seed", type=int, default=0, help="world seed (default: 0)")
    p.add_argument("--width", type=int, default=None, help=f"image width (default: {DEMO_WORLD['width']})")
    p.add_argument("--height", type=int, default=None, help=f"image height (default: {DEMO_WORLD['height']})")
    p.add_argument("--pairs-per-box", type=int, default=None, help="pairs sampled per box (default: the demo config's)")
    p.add_argument(
        "--methods", nargs="+", default=list(DEMO_METHODS), help="matchers to evaluate (default: sift oracle)"
    )


def run_cli(args: argparse.Namespace) -> int:
    main(
        args.out,
        scenes=args.scenes,
        seed=args.seed,
        width=args.width,
        height=args.height,
        methods=tuple(args.methods),
        pairs_per_box=args.pairs_per_box,
    )
    return 0


if __name__ == "__main__":
    from rubik_dataset.cli import run_module

    run_module(__name__)
