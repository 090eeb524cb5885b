"""`rubik eval`: a matcher (or pose predictions) on a release -> per-pair results (SPEC §6).

    from rubik_dataset.evaluation import run
    run.main("releases/rubik-synth", "data/world", "sift", "results/sift.parquet")

Per pair: load both images, match (timed: `match_ms`), estimate the pose and its
metric scale (timed: `pose_ms`), compare with the ground truth. `time_ms` is the
matching time, as in the paper's Table 1 (the authors time the matcher only).

The metric scale comes from the release's `eval_depth` config (native-resolution maps, the
authors' protocol) when it has one, else from `depth` (`depth_config` chooses). A pair
without depth (a release imported without it, or an image missing from the config) is
still scored for rotation and translation direction; its metric translation error and
success are null and `unscored_reason` says why: a run never stops for missing depth.
Rows go through `results.run_rows` (a journal, so an interrupted run resumes where it
stopped; the results file records the release's identity and the full configuration, and
a rerun with anything different is refused). A pair whose matcher raises becomes a failure
row carrying the message.
"""
from __future__ import annotations

import argparse
import math
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from rubik_dataset.boxes import parse_box_ids
from rubik_dataset.config import arg_float, arg_int, parse_options
from rubik_dataset.errors import ConfigError, InputDataError
from rubik_dataset.evaluation import predictions
from rubik_dataset.evaluation.inputs import PairRecord, load_image, read_records
from rubik_dataset.evaluation.matchers import PairContext, as_matches, get_matcher
from rubik_dataset.evaluation.pose import POSE_MODES, estimate_relative_pose
from rubik_dataset.evaluation.results import make_header, row, run_rows, score_pose
from rubik_dataset.evaluation.scale import SCALE_METHODS, keypoints_to_depth, recover_metric_scale
from rubik_dataset.release_io import DepthStore, Release, open_release
from rubik_dataset.schema import DEPTH_CONFIG, DEPTH_CONFIGS, EVAL_DEPTH_CONFIG

DEPTH_CHOICES = ("auto",) + DEPTH_CONFIGS


def depth_config_of(release: Release, choice: str = "auto") -> str | None:
    """The depth config the metric scale uses: 'eval_depth' (native maps) when the release has it,
    else 'depth'; None when it has neither. An explicit choice the release lacks is an error."""
    if choice not in DEPTH_CHOICES:
        raise ConfigError(f"depth_config: expected one of {DEPTH_CHOICES}, got {choice!r}")
    if choice != "auto":
        if not release.has(choice):
            raise ConfigError(f"--depth-config {choice}: {release.dir} has no {choice} config")
        return choice
    return next((c for c in (EVAL_DEPTH_CONFIG, DEPTH_CONFIG) if release.has(c)), None)


def _depth_of(depth: DepthStore | None, image: str):
    """(DepthMap, "") or (None, why there is none)."""
    if depth is None:
        return None, "no depth: the release has no depth config (imported without --depth), so no metric scale"
    if image not in depth:
        return None, f"no depth map for image {image} in {depth.where}, so no metric scale"
    return depth.get(image), ""


@dataclass
class Matched:
    """A pair after matching, before scoring (what the scoring step needs)."""

    rec: PairRecord
    kpts1: np.ndarray
    kpts2: np.ndarray
    d1: object
    d2: object
    unscored: str
    match_ms: float


def match_pair(matcher, rec: PairRecord, images_root, depth: DepthStore | None, method: str, base: dict):
    """Images and depth loaded, the matcher run (timed): a `Matched`, or the failure row of a matcher
    that raised."""
    im1 = load_image(images_root, rec.image1, expected=rec.size1)
    im2 = load_image(images_root, rec.image2, expected=rec.size2)
    (d1, why1), (d2, why2) = _depth_of(depth, rec.image1), _depth_of(depth, rec.image2)
    t0 = time.perf_counter()
    try:
        if getattr(matcher, "needs_pair", False):
            out = matcher.match(im1, im2, pair=PairContext(rec, d1, d2))
        else:
            out = matcher.match(im1, im2)
        m = as_matches(out, f"matcher {method!r}")
    except Exception as e:  # a matcher bug or crash is a failure of that method on that pair
        ms = 1e3 * (time.perf_counter() - t0)
        return row(method, rec, time_ms=ms, match_ms=ms, error=f"match: {type(e).__name__}: {e}", **base)
    return Matched(rec, m.kpts1, m.kpts2, d1, d2, why1 or why2, 1e3 * (time.perf_counter() - t0))


def score_pair(mp: Matched, method: str, pose_mode: str, scale_method: str, threshold_px: float,
               base: dict) -> dict:
    """Pose, metric scale (timed together: `pose_ms`) and errors of a matched pair."""
    rec = mp.rec
    t0 = time.perf_counter()
    pose = estimate_relative_pose(mp.kpts1, mp.kpts2, rec.K1, rec.K2, mode=pose_mode, threshold_px=threshold_px)
    scale, err = math.nan, ""
    if pose and mp.unscored:
        pass  # a direction only: scored below without metric scale
    elif pose:
        k1 = keypoints_to_depth(mp.kpts1, rec.size1, mp.d1.depth.shape)
        k2 = keypoints_to_depth(mp.kpts2, rec.size2, mp.d2.depth.shape)
        scale = recover_metric_scale(k1, k2, mp.d1.depth, mp.d2.depth, mp.d1.K, mp.d2.K, pose.R, pose.t,
                                     method=scale_method, inliers=pose.inliers)
        if not math.isfinite(scale):
            err = "scale: no match with valid depth in both images"
    else:
        err = f"pose: {pose.reason}"
    pose_ms = 1e3 * (time.perf_counter() - t0)
    out = row(method, rec, time_ms=mp.match_ms, match_ms=mp.match_ms, pose_ms=pose_ms, n_matches=len(mp.kpts1),
              n_inliers=int(pose.n_inliers), scale=scale, error=err, **base)
    if pose and mp.unscored:
        out.update(score_pose(rec, pose.R, pose.t, unscored=mp.unscored))
    elif pose and math.isfinite(scale):
        out.update(score_pose(rec, pose.R, scale * pose.t))
    return out


def evaluate_pair(matcher, rec: PairRecord, images_root, depth: DepthStore | None, method: str, pose_mode: str,
                  scale_method: str, threshold_px: float) -> dict:
    """One pair end to end; never raises for a failing matcher (the row carries the error) nor
    for missing depth (the row is scored without metric scale)."""
    base = {"pose_mode": pose_mode, "scale_method": scale_method}
    mp = match_pair(matcher, rec, images_root, depth, method, base)
    return mp if isinstance(mp, dict) else score_pair(mp, method, pose_mode, scale_method, threshold_px, base)


def main(release, images_root, method, out, boxes=None, workers: int = 1, *, matcher_conf: dict | None = None,
         pose_mode: str = "paper", scale_method: str = "paper", threshold_px: float = 0.5, name: str | None = None,
         split: str | None = None, limit: int | None = None, overwrite: bool = False,
         depth_config: str = "auto", scoring_threads: int = 0) -> Path:
    """Evaluate `method` (a registered name, `module:callable` or a matcher object) on a release.

    Writes the SPEC §6 rows (plus `match_ms`, `pose_ms`, `scale`, `R_est`, `t_est`,
    `pose_mode`, `scale_method`, `error`, `unscored_reason`) to `out` and returns its path.
    `scoring_threads` (with `workers=1`): pose and scale of a pair run in that many background
    threads while the next pairs are matched, so scoring hides behind a GPU matcher; the rows
    are the same, but on a CPU matcher `time_ms` then includes the contention."""
    if pose_mode not in POSE_MODES:
        raise ConfigError(f"pose_mode: expected one of {POSE_MODES}, got {pose_mode!r}")
    if scale_method not in SCALE_METHODS:
        raise ConfigError(f"scale_method: expected one of {SCALE_METHODS}, got {scale_method!r}")
    if not (isinstance(threshold_px, (int, float)) and math.isfinite(threshold_px) and threshold_px > 0):
        raise ConfigError(f"threshold_px: expected a positive number of pixels, got {threshold_px!r}")
    if limit is not None and int(limit) < 1:
        raise ConfigError(f"limit: expected a positive number of pairs, got {limit}")
    boxes = parse_box_ids(boxes)
    conf = dict(matcher_conf or {})
    rel = open_release(release)  # the same gate as the loaders: verified, or an error
    first = get_matcher(method, **conf)  # fails fast on a bad --method / missing weights
    label = name or (method if isinstance(method, str) else getattr(method, "name", type(method).__name__))
    # label maps are only read for matchers that use the pair (the oracle): they are the bulk of a pairs file
    records = read_records(rel, boxes=boxes, split=split, with_labels=bool(getattr(first, "needs_pair", False)))
    if limit:
        records = records[:int(limit)]
    dconf = depth_config_of(rel, depth_config)
    if dconf is None and getattr(first, "needs_depth", False):
        raise ConfigError(f"matcher {label!r} needs the release's depth and label maps; {rel.dir} has no depth "
                          "(imported without --depth)")
    depth = rel.depth(dconf) if dconf is not None else None
    # one matcher per worker thread (OpenCV / torch objects are not guaranteed thread-safe); the first
    # thread reuses the matcher built above
    local = threading.local()
    spare, spare_lock = [first], threading.Lock()

    def matcher():
        if workers <= 1 or not isinstance(method, str):
            return first
        if not hasattr(local, "m"):
            with spare_lock:
                local.m = spare.pop() if spare else None
            if local.m is None:
                local.m = get_matcher(method, **conf)
        return local.m

    base = {"pose_mode": pose_mode, "scale_method": scale_method}
    scorer = ThreadPoolExecutor(max_workers=scoring_threads) if scoring_threads and workers <= 1 else None

    def compute(rec):
        if scorer is None:
            return evaluate_pair(matcher(), rec, images_root, depth, label, pose_mode, scale_method, threshold_px)
        mp = match_pair(first, rec, images_root, depth, label, base)  # the next pair is matched meanwhile
        return mp if isinstance(mp, dict) else scorer.submit(score_pair, mp, label, pose_mode, scale_method,
                                                             threshold_px, base)

    header = make_header(
        rel,
        {
            "method": label,
            "matcher": method if isinstance(method, str) else type(first).__name__,
            "pose_mode": pose_mode,
            "scale_method": scale_method,
            "threshold_px": float(threshold_px),
            "matcher_conf": {k: str(v) for k, v in sorted(conf.items())},
            "depth_config": dconf,
        },
    )
    try:
        return run_rows(records, compute, Path(out), header, workers, overwrite, desc=f"eval {label}")
    finally:
        if scorer is not None:
            scorer.shutdown(wait=True)


# --------------------------------------------------------------------------- CLI
def configure_cli(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Evaluate a matcher on a RUBIK release: matches -> MAGSAC++ essential matrix -> metric scale from the "
        "release's depth -> per-pair errors (SPEC §5-6). Resumable: rerun the same command after an interruption."
    )
    parser.epilog = (
        "examples:\n"
        "  rubik eval --release releases/rubik-synth --images data/world --method sift --out results/sift.parquet\n"
        "  rubik eval --release R --images ROOT --method oracle --matcher-conf noise_px=1 --boxes 1-6 \\\n"
        "      --out results/oracle.parquet\n"
        "  rubik eval --release R --images ROOT --method mypkg.match:MyMatcher --workers 2 --out results/mine.parquet\n"
        "  rubik eval --release R --predictions dust3r_poses.parquet --name DUSt3R --out results/dust3r.parquet\n"
        "  rubik eval ... --pose-mode pixel --scale-method ransac   # better-founded than the paper's protocol"
    )
    parser.add_argument("--release", required=True, type=Path, help="release folder (has data/pairs, data/depth)")
    parser.add_argument(
        "--images", type=Path, help="nuScenes root the release was built from (image paths are relative to it)"
    )
    parser.add_argument(
        "--method", help="matcher: sift, orb, oracle, loftr, disk, disk+lightglue, vismatch:<model>, or module:callable"
    )
    parser.add_argument(
        "--predictions",
        type=Path,
        help="Parquet of poses from a pose-regressing method (pair_id, R, t); replaces --method",
    )
    parser.add_argument("--out", required=True, type=Path, help="per-pair results Parquet to write")
    parser.add_argument("--name", help="method name in the results (default: --method, or the predictions file stem)")
    parser.add_argument("--boxes", help="only these boxes, e.g. '1-5,9' (default: all)")
    parser.add_argument("--split", help="only pairs of this split (data/pairs/<split>-*.parquet)")
    parser.add_argument(
        "--workers", type=arg_int(1, 256), default=1, help="pairs evaluated in parallel threads (default 1)"
    )
    parser.add_argument(
        "--matcher-conf",
        nargs="+",
        metavar="OPTION",
        help="options of the matcher: key=value pairs, a JSON object or @file.json, "
        "e.g. max_keypoints=4096 device=cuda",
    )
    parser.add_argument(
        "--pose-mode", choices=POSE_MODES, default="paper", help="essential-matrix protocol (default: paper)"
    )
    parser.add_argument(
        "--scale-method", choices=SCALE_METHODS, default="paper", help="metric scale estimator (default: paper)"
    )
    parser.add_argument(
        "--threshold-px",
        type=arg_float(0.0, lo_open=True),
        default=0.5,
        help="MAGSAC++ threshold in pixels (default 0.5)",
    )
    parser.add_argument(
        "--depth-config",
        choices=DEPTH_CHOICES,
        default="auto",
        help="depth for the metric scale: auto (eval_depth, the native maps, when the release has it, else depth), "
        "eval_depth or depth",
    )
    parser.add_argument(
        "--scoring-threads",
        type=arg_int(0, 64),
        default=0,
        help="score (pose + scale) in this many background threads while the next pairs are matched (with "
        "--workers 1; default 0: inline). Same rows; a CPU matcher's time_ms then includes the contention",
    )
    parser.add_argument("--limit", type=arg_int(1), help="only the first N pairs (smoke tests)")
    parser.add_argument(
        "--overwrite", action="store_true", help="discard previous results / an unfinished run at --out"
    )


def run_cli(args: argparse.Namespace) -> int:
    try:
        if args.predictions is not None:
            if args.method:
                raise ValueError("--predictions and --method are exclusive")
            path = predictions.main(
                args.release,
                args.predictions,
                args.out,
                name=args.name,
                boxes=args.boxes,
                split=args.split,
                overwrite=args.overwrite,
            )
        else:
            if not args.method or args.images is None:
                raise ValueError("--method and --images are required (or --predictions)")
            path = main(
                args.release,
                args.images,
                args.method,
                args.out,
                boxes=args.boxes,
                workers=args.workers,
                matcher_conf=parse_options(args.matcher_conf, "--matcher-conf"),
                pose_mode=args.pose_mode,
                scale_method=args.scale_method,
                threshold_px=args.threshold_px,
                name=args.name,
                split=args.split,
                limit=args.limit,
                overwrite=args.overwrite,
                depth_config=args.depth_config,
                scoring_threads=args.scoring_threads,
            )
    except ValueError as e:
        if isinstance(e, InputDataError):
            raise
        raise InputDataError(str(e)) from None
    print(summary_line(path))
    return 0


def summary_line(path: Path) -> str:
    """One line on a results file: success (mean over boxes), or why there is none."""
    tab = pq.read_table(path).to_pandas()
    scored = tab[tab.success.notna()]
    if len(scored):
        rate = 100 * scored.groupby("box")["success"].apply(lambda s: s.astype(float).mean()).mean()
        return f"{path}: {len(tab)} pairs, success {rate:.1f} % (mean over {scored['box'].nunique()} boxes)"
    r5 = 100 * tab.groupby("box")["rot_err_deg"].apply(lambda r: (r < 5).mean()).mean() if len(tab) else math.nan
    why = tab.unscored_reason[tab.unscored_reason.fillna("") != ""]
    return (f"{path}: {len(tab)} pairs, no success rate ({why.iloc[0] if len(why) else 'no pair scored'}); "
            f"rotation < 5°: {r5:.1f} % (mean over {tab['box'].nunique()} boxes)")


if __name__ == "__main__":
    from rubik_dataset.cli import run_module

    run_module(__name__)
