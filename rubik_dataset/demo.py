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

DEMO_METHODS = ("sift", "oracle")


@contextmanager
def _stage(name: str, timings: dict):
    print(f"\n=== {name} ===", flush=True)
    t0 = time.perf_counter()
    yield
    timings[name] = time.perf_counter() - t0
    print(f"--- {name}: {timings[name]:.1f} s", flush=True)


def main(out: Path, scenes: int = 2, seed: int = 0, width: int | None = None, height: int | None = None,
         methods=DEMO_METHODS, pairs_per_box: int | None = None) -> dict:
    from .builder import build, synth
    from .evaluation import report, run
    from .loaders import show

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    world_kw = {k: v for k, v in dict(width=width, height=height).items() if v is not None}

    with _stage("synth: embedded world in nuScenes layout", timings):
        world = synth.main(out / "world", scenes=scenes, seed=seed, **world_kw)
    with _stage("build: lift -> depth -> pairs -> co-visibility -> boxes -> release", timings):
        conf = build.BuildConfig(**build.DEMO_CONFIG)
        if pairs_per_box is not None:
            conf = build.BuildConfig(**{**build.DEMO_CONFIG, "pairs_per_box": pairs_per_box})
        release = build.main(world, out / "release", conf=conf, work_dir=out / "work")
    results = []
    for method in methods:
        with _stage(f"eval: {method}", timings):
            results.append(run.main(release, world, method, out / "results" / f"{method}.parquet"))
    with _stage("report: tables and figures", timings):
        report_dir = report.main(results, out / "report")
    with _stage("show: a pair with its co-visibility overlay", timings):
        pair_png = show.main(release, world, out / "figures" / "pair.png", index=None)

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
    p.epilog = "example:\n  rubik demo --out demo            # what `make demo` runs\n  rubik demo --out /tmp/d --scenes 1"
    p.add_argument("--out", type=Path, default=Path("demo"), help="output folder (default: demo/)")
    p.add_argument("--scenes", type=int, default=2, help="number of embedded-world scenes (default: 2)")
    p.add_argument("--seed", type=int, default=0, help="world seed (default: 0)")
    p.add_argument("--width", type=int, default=None, help="image width (default: the world generator's)")
    p.add_argument("--height", type=int, default=None, help="image height")
    p.add_argument("--pairs-per-box", type=int, default=None, help="pairs sampled per box (default: the demo config's)")
    p.add_argument("--methods", nargs="+", default=list(DEMO_METHODS), help="matchers to evaluate (default: sift oracle)")


def run_cli(args: argparse.Namespace) -> int:
    main(args.out, scenes=args.scenes, seed=args.seed, width=args.width, height=args.height,
         methods=tuple(args.methods), pairs_per_box=args.pairs_per_box)
    return 0


if __name__ == "__main__":
    from rubik_dataset.cli import run_module

    run_module(__name__)
