"""`rubik eval`: a matcher (or pose predictions) on a release -> per-pair results (SPEC §6).

    from rubik_dataset.evaluation import run
    run.main("releases/rubik-synth", "data/world", "sift", "results/sift.parquet")

Per pair: load both images, match (timed: `match_ms`), estimate the pose and its
metric scale (timed: `pose_ms`), compare with the ground truth. `time_ms` is the
matching time, as in the paper's Table 1 (the authors time the matcher only).
Rows are appended to `<out>.partial.jsonl` as they are computed, so an
interrupted run resumes where it stopped; the Parquet file is written at the
end. A pair whose matcher raises becomes a failure row carrying the message.
"""
from __future__ import annotations

import argparse
import json
import math
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ..caching import write_parquet_atomic
from ..errors import InputDataError, RubikError
from .data import DepthStore, PairRecord, load_image, read_pairs
from .matchers import PairContext, as_matches, get_matcher
from .metrics import is_success, pose_errors
from .pose import POSE_MODES, estimate_relative_pose
from .scale import SCALE_METHODS, keypoints_to_depth, recover_metric_scale

RESULT_SCHEMA = pa.schema([
    ("method", pa.string()), ("pair_id", pa.string()), ("box", pa.int32()),
    ("overlap_bin", pa.int32()), ("scale_bin", pa.int32()), ("angle_bin", pa.int32()),
    ("rot_err_deg", pa.float64()), ("trans_err_m", pa.float64()), ("trans_err_deg", pa.float64()),
    ("success", pa.bool_()), ("time_ms", pa.float64()), ("n_matches", pa.int64()), ("n_inliers", pa.int64()),
    # extras
    ("match_ms", pa.float64()), ("pose_ms", pa.float64()), ("scale", pa.float64()),
    ("R_est", pa.list_(pa.float64())), ("t_est", pa.list_(pa.float64())),
    ("pose_mode", pa.string()), ("scale_method", pa.string()), ("error", pa.string()),
])
SPEC_COLUMNS = [f.name for f in RESULT_SCHEMA][:13]


def _row(method: str, rec: PairRecord, **kw) -> dict:
    row = {"method": method, "pair_id": rec.pair_id, "box": rec.box, "overlap_bin": rec.overlap_bin,
           "scale_bin": rec.scale_bin, "angle_bin": rec.angle_bin, "rot_err_deg": math.inf, "trans_err_m": math.inf,
           "trans_err_deg": math.inf, "success": False, "time_ms": math.nan, "n_matches": 0, "n_inliers": 0,
           "match_ms": math.nan, "pose_ms": math.nan, "scale": math.nan, "R_est": None, "t_est": None,
           "pose_mode": None, "scale_method": None, "error": ""}
    row.update(kw)
    return row


def score_pose(rec: PairRecord, R, t) -> dict:
    """Errors and success of a metric pose estimate against the record's ground truth."""
    rot, tm, tdeg = pose_errors(R, t, rec.cam2_from_cam1)
    rot, tm, tdeg = float(rot), float(tm), float(tdeg)
    return {"rot_err_deg": rot, "trans_err_m": tm, "trans_err_deg": tdeg, "success": bool(is_success(rot, tm)),
            "R_est": np.asarray(R, dtype=np.float64).ravel().tolist(), "t_est": np.asarray(t, dtype=np.float64).tolist()}


def evaluate_pair(matcher, rec: PairRecord, images_root, depth: DepthStore, method: str, pose_mode: str,
                  scale_method: str, threshold_px: float) -> dict:
    """One pair end to end; never raises for a failing matcher (the row carries the error)."""
    base = {"pose_mode": pose_mode, "scale_method": scale_method}
    im1, im2 = load_image(images_root, rec.image1), load_image(images_root, rec.image2)
    d1, d2 = depth.get(rec.image1), depth.get(rec.image2)
    t0 = time.perf_counter()
    try:
        if getattr(matcher, "needs_pair", False):
            out = matcher.match(im1, im2, pair=PairContext(rec, d1, d2))
        else:
            out = matcher.match(im1, im2)
        m = as_matches(out, f"matcher {method!r}")
    except Exception as e:  # a matcher bug or crash is a failure of that method on that pair
        ms = 1e3 * (time.perf_counter() - t0)
        return _row(method, rec, time_ms=ms, match_ms=ms, error=f"match: {type(e).__name__}: {e}", **base)
    match_ms = 1e3 * (time.perf_counter() - t0)

    t0 = time.perf_counter()
    pose = estimate_relative_pose(m.kpts1, m.kpts2, rec.K1, rec.K2, mode=pose_mode, threshold_px=threshold_px)
    scale, err = math.nan, ""
    if pose:
        k1 = keypoints_to_depth(m.kpts1, rec.size1, d1.depth.shape)
        k2 = keypoints_to_depth(m.kpts2, rec.size2, d2.depth.shape)
        scale = recover_metric_scale(k1, k2, d1.depth, d2.depth, d1.K, d2.K, pose.R, pose.t,
                                     method=scale_method, inliers=pose.inliers)
        if not math.isfinite(scale):
            err = "scale: no match with valid depth in both images"
    else:
        err = f"pose: {pose.reason}"
    pose_ms = 1e3 * (time.perf_counter() - t0)
    row = _row(method, rec, time_ms=match_ms, match_ms=match_ms, pose_ms=pose_ms, n_matches=len(m.kpts1),
               n_inliers=int(pose.n_inliers), scale=scale, error=err, **base)
    if pose and math.isfinite(scale):
        row.update(score_pose(rec, pose.R, scale * pose.t))
    return row


# --------------------------------------------------------------------------- journal (resume)
def journal_path(out: Path) -> Path:
    return out.with_name(out.name + ".partial.jsonl")


def _read_journal(path: Path, header: dict) -> list[dict]:
    rows = []
    with open(path) as f:
        first = f.readline()
        try:
            stored = json.loads(first).get("header")
        except json.JSONDecodeError:
            stored = None
        if stored != header:
            raise RubikError(f"{path}: an unfinished run with other settings ({stored}) is in the way of {header}; "
                             "pass --overwrite to start over, or rerun with the same settings to resume")
        for line in f:
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:  # a line cut by a crash: recomputed
                break
    return rows


def write_results(rows: list[dict], out: Path) -> Path:
    return write_parquet_atomic(pa.Table.from_pylist(rows, schema=RESULT_SCHEMA), out)


def _progress(total, initial, desc):
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit="pair", dynamic_ncols=True)


def _run_rows(records, compute, out: Path, header: dict, workers: int, overwrite: bool, desc: str) -> Path:
    """Shared driver: resume from the journal/results, compute missing rows, write Parquet."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    jpath = journal_path(out)
    done: dict[str, dict] = {}
    if overwrite:
        jpath.unlink(missing_ok=True)
    elif out.exists() and not jpath.exists():
        prev = pq.read_table(out).to_pylist()
        if prev and (prev[0].get("method"), prev[0].get("pose_mode"), prev[0].get("scale_method")) != \
                (header["method"], header["pose_mode"], header["scale_method"]):
            raise RubikError(f"{out}: holds results of {prev[0].get('method')!r} "
                             f"({prev[0].get('pose_mode')}/{prev[0].get('scale_method')}); pass --overwrite or "
                             "another --out")
        done = {r["pair_id"]: r for r in prev}
    if jpath.exists():
        done.update({r["pair_id"]: r for r in _read_journal(jpath, header)})
    todo = [r for r in records if r.pair_id not in done]
    if not todo and out.exists() and not jpath.exists():
        return out
    mode = "a" if jpath.exists() else "w"
    n_ok = sum(1 for r in records if done.get(r.pair_id, {}).get("success"))
    n_done = sum(1 for r in records if r.pair_id in done)
    with open(jpath, mode) as journal, _progress(len(records), n_done, desc) as bar:
        if mode == "w":
            journal.write(json.dumps({"header": header}) + "\n")
        lock = threading.Lock()

        def record(row):
            nonlocal n_ok, n_done
            with lock:
                journal.write(json.dumps(row) + "\n")
                journal.flush()
                done[row["pair_id"]] = row
                n_done += 1
                n_ok += bool(row["success"])
                bar.update(1)
                bar.set_postfix(success=f"{100 * n_ok / max(n_done, 1):.1f}%")

        if workers <= 1:
            for rec in todo:
                record(compute(rec))
        else:
            with ThreadPoolExecutor(max_workers=workers) as pool:  # OpenCV / torch release the GIL
                for row in pool.map(compute, todo):
                    record(row)
    ids = {r.pair_id for r in records}
    # rows of an earlier run on other pairs (e.g. other --boxes) are kept, after this run's pairs
    rows = [done[r.pair_id] for r in records] + [row for pid, row in done.items() if pid not in ids]
    write_results(rows, out)
    jpath.unlink(missing_ok=True)
    return out


def parse_boxes(text) -> list[int] | None:
    """'1-5,9' -> [1, 2, 3, 4, 5, 9]; None / '' -> None (all boxes)."""
    if text is None or text == "" or isinstance(text, (list, tuple)):
        return None if not text else [int(b) for b in text]
    out = []
    for part in str(text).split(","):
        part = part.strip()
        try:
            if "-" in part:
                lo, hi = part.split("-")
                out.extend(range(int(lo), int(hi) + 1))
            elif part:
                out.append(int(part))
        except ValueError:
            raise ValueError(f"--boxes: expected box ids like '1-5,9', got {text!r}") from None
    return out


def main(release, images_root, method, out, boxes=None, workers: int = 1, *, matcher_conf: dict | None = None,
         pose_mode: str = "paper", scale_method: str = "paper", threshold_px: float = 0.5, name: str | None = None,
         split: str | None = None, limit: int | None = None, overwrite: bool = False) -> Path:
    """Evaluate `method` (a registered name, `module:callable` or a matcher object) on a release.

    Writes the SPEC §6 rows (plus `match_ms`, `pose_ms`, `scale`, `R_est`, `t_est`,
    `pose_mode`, `scale_method`, `error`) to `out` and returns its path."""
    if pose_mode not in POSE_MODES:
        raise ValueError(f"pose_mode: expected one of {POSE_MODES}, got {pose_mode!r}")
    if scale_method not in SCALE_METHODS:
        raise ValueError(f"scale_method: expected one of {SCALE_METHODS}, got {scale_method!r}")
    boxes = parse_boxes(boxes)
    conf = dict(matcher_conf or {})
    first = get_matcher(method, **conf)  # fails fast on a bad --method / missing weights
    label = name or (method if isinstance(method, str) else getattr(method, "name", type(method).__name__))
    # label maps are only read for matchers that use the pair (the oracle): they are the bulk of a pairs file
    records = read_pairs(release, boxes=boxes, split=split, with_labels=bool(getattr(first, "needs_pair", False)))
    if limit:
        records = records[:int(limit)]
    depth = DepthStore(release)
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

    def compute(rec):
        return evaluate_pair(matcher(), rec, images_root, depth, label, pose_mode, scale_method, threshold_px)

    header = {"method": label, "pose_mode": pose_mode, "scale_method": scale_method, "threshold_px": threshold_px,
              "matcher_conf": {k: str(v) for k, v in sorted(conf.items())}}
    return _run_rows(records, compute, Path(out), header, workers, overwrite, desc=f"eval {label}")


# --------------------------------------------------------------------------- CLI
def _parse_conf(items) -> dict:
    conf = {}
    for item in items or []:
        if "=" not in item:
            raise ValueError(f"--matcher-conf: expected key=value, got {item!r}")
        k, v = item.split("=", 1)
        try:
            conf[k] = json.loads(v)
        except json.JSONDecodeError:
            conf[k] = v
    return conf


def configure_cli(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Evaluate a matcher on a RUBIK release: matches -> MAGSAC++ essential matrix -> metric scale from the "
        "release's depth -> per-pair errors (SPEC §5-6). Resumable: rerun the same command after an interruption.")
    parser.epilog = (
        "examples:\n"
        "  rubik eval --release releases/rubik-synth --images data/world --method sift --out results/sift.parquet\n"
        "  rubik eval --release R --images ROOT --method oracle --matcher-conf noise_px=1 --boxes 1-6 --out results/oracle.parquet\n"
        "  rubik eval --release R --images ROOT --method mypkg.match:MyMatcher --workers 2 --out results/mine.parquet\n"
        "  rubik eval --release R --predictions dust3r_poses.parquet --name DUSt3R --out results/dust3r.parquet\n"
        "  rubik eval ... --pose-mode pixel --scale-method ransac   # better-founded than the paper's protocol")
    parser.add_argument("--release", required=True, type=Path, help="release folder (has data/pairs, data/depth)")
    parser.add_argument("--images", type=Path, help="nuScenes root the release was built from (image paths are relative to it)")
    parser.add_argument("--method", help="matcher: sift, orb, oracle, loftr, disk, disk+lightglue, vismatch:<model>, or module:callable")
    parser.add_argument("--predictions", type=Path, help="Parquet of poses from a pose-regressing method (pair_id, R, t); replaces --method")
    parser.add_argument("--out", required=True, type=Path, help="per-pair results Parquet to write")
    parser.add_argument("--name", help="method name in the results (default: --method, or the predictions file stem)")
    parser.add_argument("--boxes", help="only these boxes, e.g. '1-5,9' (default: all)")
    parser.add_argument("--split", help="only pairs of this split (data/pairs/<split>-*.parquet)")
    parser.add_argument("--workers", type=int, default=1, help="pairs evaluated in parallel threads (default 1)")
    parser.add_argument("--matcher-conf", nargs="*", metavar="KEY=VALUE", help="options of the matcher, e.g. max_keypoints=4096 device=cuda")
    parser.add_argument("--pose-mode", choices=POSE_MODES, default="paper", help="essential-matrix protocol (default: paper)")
    parser.add_argument("--scale-method", choices=SCALE_METHODS, default="paper", help="metric scale estimator (default: paper)")
    parser.add_argument("--threshold-px", type=float, default=0.5, help="MAGSAC++ threshold in pixels (default 0.5)")
    parser.add_argument("--limit", type=int, help="only the first N pairs (smoke tests)")
    parser.add_argument("--overwrite", action="store_true", help="discard previous results / an unfinished run at --out")


def run_cli(args: argparse.Namespace) -> int:
    try:
        if args.predictions is not None:
            from . import predictions

            if args.method:
                raise ValueError("--predictions and --method are exclusive")
            path = predictions.main(args.release, args.predictions, args.out, name=args.name, boxes=args.boxes,
                                    split=args.split, overwrite=args.overwrite)
        else:
            if not args.method or args.images is None:
                raise ValueError("--method and --images are required (or --predictions)")
            path = main(args.release, args.images, args.method, args.out, boxes=args.boxes, workers=args.workers,
                        matcher_conf=_parse_conf(args.matcher_conf), pose_mode=args.pose_mode,
                        scale_method=args.scale_method, threshold_px=args.threshold_px, name=args.name,
                        split=args.split, limit=args.limit, overwrite=args.overwrite)
    except ValueError as e:
        raise InputDataError(str(e)) from None
    tab = pq.read_table(path, columns=["success", "box"]).to_pandas()
    rate = 100 * tab.groupby("box")["success"].mean().mean() if len(tab) else float("nan")
    print(f"{path}: {len(tab)} pairs, success {rate:.1f} % (mean over {tab['box'].nunique()} boxes)")
    return 0


if __name__ == "__main__":
    from rubik_dataset.cli import run_module

    run_module(__name__)
