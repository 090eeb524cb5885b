"""Can matchers see the embedded world? SIFT on a benchmark world, against the paper and a baseline world.

    python benchmarks/bench_realism.py                                # 2 scenes × 10 s at 800×450, 2 Hz, vs cf80ab4
    python benchmarks/bench_realism.py --baseline-rev none --scenes 1 # the current world only
    python benchmarks/bench_realism.py --out /tmp/realism --workers 2 --pairs-per-box 20

For each world (the current code, and the world package `rubik_dataset/world/` as
committed at `--baseline-rev`, run from a throw-away copy): synth -> `rubik build
--depth truth` (the demo's config, label maps at a quarter of the image size) ->
`rubik eval --method sift`, then prints side by side the numbers below. By default the
world has its keyframes only (`--fps 2`, nuScenes' 2 Hz samples): the paper's 4.2 M
candidate pairs over 85 scenes are ~49 k per scene, i.e. ~300 images, the keyframes of a
20 s scene, not the ~1400 images of its 12 Hz sweeps; it also keeps the benchmark at
~250 images per world on a 2-core machine. Each scene's 10 s window holds its stop.

  * SIFT keypoints per image (OpenCV defaults, as the `sift` matcher; on a fixed sample
    of images);
  * the median number of ratio-test matches per pair, per overlap bin (target: >= 200 at
    60-80 %), and the pairs with fewer than 5 matches;
  * SIFT success per criterion bin, and its Spearman correlation with the paper's
    SIFT+LightGlue row over the 13 bins (target >= 0.9) and with the paper's per-level
    mean success over the boxes (target >= 0.8);
  * whether the 80-100 % overlap dip is there (success at 80-100 below 60-80), with the
    success of the near-zero-baseline pairs (< 0.1 m) of that bin;
  * the lift (inlier ratio, reprojection error) and the time of each stage;
  * the rendering cost per image (CPU ms, one torch thread) at each of `--sizes`, the two
    worlds' renderers interleaved on the same cameras.

Everything lands under `--out` (kept: a second run reuses the stage caches; pass
`--fresh` to start over) with a `bench_realism.json` summary.
"""
from __future__ import annotations

import argparse
import json
import math
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from rubik_dataset.demo import DEMO_CONFIG
from rubik_dataset.resources import paper_tables

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_render import reference_world  # noqa: E402  (a sibling script)

PAPER_METHOD = "SIFT+LightGlue"
BINS = ["overlap 80-100", "overlap 60-80", "overlap 40-60", "overlap 20-40", "overlap 5-20", "scale 1.0-1.5",
        "scale 1.5-2.5", "scale 2.5-4.0", "scale 4.0-6.0", "angle 0-30", "angle 30-60", "angle 60-120",
        "angle 120-180"]


def _synth(world_pkg: str, pkg_path: Path | None, out: Path, args) -> float:
    """Render a world with the `synth` of `world_pkg` in a fresh process; returns wall seconds."""
    kw = dict(scenes=args.scenes, seed=args.seed, width=args.width, height=args.height, duration=args.duration,
              fps=args.fps, keyframe_hz=2.0, workers=args.workers, progress=False)
    code = "import sys\n"
    if pkg_path is not None:
        code += f"sys.path.insert(0, {str(pkg_path)!r})\n"
    code += f"from {world_pkg} import synth\nsynth.main({str(out)!r}, **{kw!r})\n"
    t = time.perf_counter()
    subprocess.run([sys.executable, "-c", code], check=True)
    return time.perf_counter() - t


def _keypoints(world: Path, n: int = 48) -> list[int]:
    import cv2

    rows = json.loads(next(world.glob("v1.0-*/sample_data.json")).read_text())
    files = sorted(r["filename"] for r in rows if "/CAM_" in r["filename"])
    pick = [files[int(i)] for i in np.linspace(0, len(files) - 1, min(n, len(files)))]
    sift = cv2.SIFT_create()
    return [len(sift.detect(cv2.imread(str(world / f), cv2.IMREAD_GRAYSCALE), None)) for f in pick]


def _lift_stats(work: Path, conf) -> dict:
    from rubik_dataset.builder import build, lift

    d = build.lift_folder(work, conf)
    out = {}
    for scene in lift.lifted_scene_names(d):
        stats, _ = lift.load_lifted(d, scene)
        out[scene] = {k: stats.get(k) for k in ("status", "n_images", "n_inliers", "inlier_ratio", "reproj_error_px")}
    return out


def _spearman(a, b) -> float:
    from scipy.stats import spearmanr

    a, b = np.asarray(a, float), np.asarray(b, float)
    ok = np.isfinite(a) & np.isfinite(b)
    return float(spearmanr(a[ok], b[ok]).statistic) if ok.sum() >= 3 else math.nan


def _measure(world: Path, release: Path, results: Path, work: Path, conf) -> dict:
    from rubik_dataset.evaluation import aggregate as A
    from rubik_dataset.release_io import read_pairs

    df = A.load_results([results])
    pairs = read_pairs(release, columns=["pair_id", "cam2_from_cam1"]).to_pandas()
    base = {p: float(np.linalg.norm(np.stack([np.asarray(r, float) for r in T])[:3, 3]))
            for p, T in zip(pairs.pair_id, pairs.cam2_from_cam1)}
    df["baseline_m"] = df.pair_id.map(base)
    boxes = A.per_box(df)
    crit = A.by_criterion(boxes, A.box_table(df)).iloc[0]
    paper = paper_tables()
    ref = next(m for m in paper["methods"] if m["name"] == PAPER_METHOD)["success_by_bin_pct"]
    level = {lv["level"]: lv["mean_success_pct"] for lv in paper["levels"]}
    ours_bins = [float(crit.get(b, math.nan)) for b in BINS]
    box_ids = [int(b) for b in boxes.columns]
    top = df[df.overlap_bin == 4]
    near = top[top.baseline_m < 0.1]
    kps = _keypoints(world)
    return {
        "keypoints_per_image": {"median": float(np.median(kps)), "p10": float(np.percentile(kps, 10)),
                                "p90": float(np.percentile(kps, 90))},
        "median_matches_by_overlap_bin": {str(int(b)): float(g.n_matches.median())
                                          for b, g in df.groupby("overlap_bin")},
        "pairs": int(len(df)), "pairs_under_5_matches": int((df.n_matches < 5).sum()),
        "success_by_bin": dict(zip(BINS, ours_bins)), "success_whole": float(crit["whole"]),
        "spearman_bins": _spearman(ours_bins, [ref[b] for b in BINS]),
        "spearman_boxes": _spearman(boxes.iloc[0].to_numpy(), [level[b] for b in box_ids]),
        "n_boxes": len(box_ids),
        "dip_80_100": bool(crit.get("overlap 80-100", math.nan) < crit.get("overlap 60-80", math.nan)),
        "top_bin_near_zero_baseline": {"pairs": int(len(near)), "success_pct": float(100 * near.success.mean())
                                       if len(near) else math.nan,
                                       "others_success_pct": float(100 * top[top.baseline_m >= 0.1].success.mean())
                                       if (top.baseline_m >= 0.1).any() else math.nan},
        "lift": _lift_stats(work, conf),
    }


def _pipeline(name: str, world_pkg: str, pkg_path: Path | None, args) -> dict:
    from rubik_dataset.builder import build
    from rubik_dataset.evaluation import run

    out = args.out / name
    world, work = out / "world", out / "work"
    times = {}
    if not (world / "truth" / "cameras.parquet").is_file():
        times["synth_s"] = _synth(world_pkg, pkg_path, world, args)
    res = (math.ceil(args.width / 4), math.ceil(args.height / 4))
    conf = build.BuildConfig(**{**DEMO_CONFIG, "resolution": res, "pairs_per_box": args.pairs_per_box})
    t = time.perf_counter()
    release = build.main(world, out / "release", conf=conf, work_dir=work, overwrite=True, progress=False)
    times["build_s"] = time.perf_counter() - t
    results = out / "results" / "sift.parquet"
    if not results.is_file():  # like the world: kept in --out, redone after --fresh
        t = time.perf_counter()
        results = run.main(release, world, "sift", results, workers=args.workers, overwrite=True)
        times["eval_s"] = time.perf_counter() - t
    m = _measure(world, release, results, work, conf)
    m["times"] = times
    return m


def _render_costs(ref_path: Path | None, args) -> dict:
    """CPU ms per image of both renderers, interleaved, in a fresh process (one torch thread)."""
    cmd = [sys.executable, str(Path(__file__).with_name("bench_render.py")), "--sizes", args.sizes,
           "--images", str(args.render_images), "--json"]
    cmd += ["--reference-rev", args.baseline_rev] if ref_path is not None else ["--no-baseline"]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def _fmt(v, nd=1):
    if isinstance(v, float):
        return "n/a" if not math.isfinite(v) else f"{v:.{nd}f}"
    return str(v)


def _report(new: dict, old: dict | None, render: dict, args) -> None:
    cols = ["current"] + (["baseline " + args.baseline_rev] if old else [])
    rows = [("SIFT keypoints / image (median [p10, p90])",
             [f"{m['keypoints_per_image']['median']:.0f} [{m['keypoints_per_image']['p10']:.0f}, "
              f"{m['keypoints_per_image']['p90']:.0f}]" for m in (new, old) if m])]
    labels = ["5-20", "20-40", "40-60", "60-80", "80-100"]
    for b, lab in enumerate(labels):
        rows.append((f"median ratio-test matches, overlap {lab} %",
                     [_fmt(m["median_matches_by_overlap_bin"].get(str(b), math.nan), 0) for m in (new, old) if m]))
    rows.append(("pairs evaluated / with < 5 matches",
                 [f"{m['pairs']} / {m['pairs_under_5_matches']}" for m in (new, old) if m]))
    for b in BINS:
        rows.append((f"SIFT success % {b} (paper SIFT+LG {_paper_bin(b):.1f})",
                     [_fmt(m["success_by_bin"][b]) for m in (new, old) if m]))
    rows.append(("SIFT success % whole", [_fmt(m["success_whole"]) for m in (new, old) if m]))
    rows.append(("Spearman vs paper, 13 bins (target >= 0.9)", [_fmt(m["spearman_bins"], 3) for m in (new, old) if m]))
    rows.append(("Spearman vs paper levels, boxes (target >= 0.8)",
                 [f"{_fmt(m['spearman_boxes'], 3)} ({m['n_boxes']} boxes)" for m in (new, old) if m]))
    rows.append(("80-100 % dip (below 60-80)", ["yes" if m["dip_80_100"] else "no" for m in (new, old) if m]))
    rows.append(("80-100 %: pairs with baseline < 0.1 m, success % (others)",
                 [f"{m['top_bin_near_zero_baseline']['pairs']}, {_fmt(m['top_bin_near_zero_baseline']['success_pct'])}"
                  f" ({_fmt(m['top_bin_near_zero_baseline']['others_success_pct'])})" for m in (new, old) if m]))
    for m in (new, old):
        if m:
            m["lift_summary"] = "; ".join(f"{s}: {v['status']}, {v['n_inliers']}/{v['n_images']}, "
                                          f"{_fmt(v['reproj_error_px'], 2)} px" for s, v in m["lift"].items())
    rows.append(("lift (inliers/images, reprojection error)", [m["lift_summary"] for m in (new, old) if m]))
    rows.append(("stage times (s)", [", ".join(f"{k[:-2]} {v:.0f}" for k, v in m["times"].items())
                                     for m in (new, old) if m]))
    for size, r in render.items():
        ms = [f"{r['new_ms']:.0f}"] + ([f"{r['ref_ms']:.0f}"] if old else [])
        rows.append((f"render ms CPU / image at {size}", ms))
    w = max(len(r[0]) for r in rows)
    print(f"\nworld: {args.scenes} scene(s) × {args.duration} s at {args.width}×{args.height}, {args.fps} Hz, "
          f"seed {args.seed}; "
          f"build = demo config, maps at 1/4, {args.pairs_per_box} pairs per box; eval = sift")
    print(f"{'':{w}}  " + "  ".join(f"{c:>24}" for c in cols))
    for name, vals in rows:
        print(f"{name:{w}}  " + "  ".join(f"{v:>24}" for v in vals))


def _paper_bin(b: str) -> float:
    return next(m for m in paper_tables()["methods"] if m["name"] == PAPER_METHOD)["success_by_bin_pct"][b]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("bench_realism_out"))
    ap.add_argument("--scenes", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--width", type=int, default=800)
    ap.add_argument("--height", type=int, default=450)
    ap.add_argument("--duration", type=float, default=10.0, help="seconds per scene (default 10: holds the stop)")
    ap.add_argument("--fps", type=int, default=2, help="camera frame rate (default 2: keyframes only; 12: sweeps too)")
    ap.add_argument("--pairs-per-box", type=int, default=20)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--baseline-rev", default="cf80ab4", help="git revision of the baseline world ('none': skip)")
    ap.add_argument("--sizes", default="400x225,480x270,800x450", help="render-cost sizes")
    ap.add_argument("--render-images", type=int, default=6)
    ap.add_argument("--fresh", action="store_true", help="delete --out first")
    ap.add_argument("--only", choices=("current", "baseline"), default=None,
                    help="run one world's pipeline only (the other's results are read from --out if there)")
    args = ap.parse_args()
    if args.fresh and args.out.exists():
        shutil.rmtree(args.out)
    args.out.mkdir(parents=True, exist_ok=True)
    summary = {"config": {k: str(v) for k, v in vars(args).items()}}
    with tempfile.TemporaryDirectory() as tmp:
        ref_path = None
        if args.baseline_rev.lower() != "none":
            ref_path = reference_world(args.baseline_rev, Path(tmp))
        saved = args.out / "bench_realism.json"
        done = json.loads(saved.read_text()) if saved.is_file() else {}
        render = done.get("render_ms") if args.only == "baseline" and done.get("render_ms") else \
            _render_costs(ref_path, args)
        new = done.get("current") if args.only == "baseline" else \
            _pipeline("current", "rubik_dataset.world", None, args)
        old = None
        if ref_path:
            old = done.get("baseline") if args.only == "current" else \
                _pipeline("baseline", "rubik_world_ref", ref_path, args)
    summary.update(current=new, baseline=old, render_ms=render)
    (args.out / "bench_realism.json").write_text(json.dumps(summary, indent=1, default=str))
    if new and old is not False:
        _report(new, old, render, args)
    (args.out / "bench_realism.json").write_text(json.dumps(summary, indent=1, default=str))
    print(f"\nsummary: {args.out / 'bench_realism.json'}")


if __name__ == "__main__":
    main()
