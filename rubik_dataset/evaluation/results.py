"""Per-pair results: the schema (SPEC §6), one row per (method, pair), the scorer, and the
resumable journal that both producers (`run.py`: matcher -> pose; `predictions.py`: file ->
pose) write through (glue-factory's split of predictions from metrics).

A results file knows what it scores: its Parquet metadata holds the evaluation header, the
release's identity (the sha256 of its manifest, i.e. of every file's checksum) and the full
evaluation configuration. Rerunning into the same `--out` resumes only when the header is
identical; anything else is refused (or restarted with `overwrite`), so rows of two
releases or two settings are never mixed.

Journal: rows are appended to `<out>.partial.jsonl` as they are computed (line 1: the
header). A line torn by a crash is the last line; it is dropped and its pair recomputed. A
damaged line anywhere else is an error naming it.
"""
from __future__ import annotations

import json
import math
import os
import threading
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm.auto import tqdm

from rubik_dataset.caching import canonical_json, write_parquet_atomic
from rubik_dataset.errors import RubikError
from rubik_dataset.evaluation.inputs import PairRecord
from rubik_dataset.evaluation.metrics import is_success, pose_errors

RESULTS_FORMAT = 1
PENDING_ROWS = 4  # rows scored in the background that may wait before the producer blocks
HEADER_KEY = b"rubik_eval"
RESULT_SCHEMA = pa.schema([
    ("method", pa.string()), ("pair_id", pa.string()), ("box", pa.int32()),
    ("overlap_bin", pa.int32()), ("scale_bin", pa.int32()), ("angle_bin", pa.int32()),
    ("rot_err_deg", pa.float64()), ("trans_err_m", pa.float64()), ("trans_err_deg", pa.float64()),
    ("success", pa.bool_()), ("time_ms", pa.float64()), ("n_matches", pa.int64()), ("n_inliers", pa.int64()),
    # extras
    ("match_ms", pa.float64()), ("pose_ms", pa.float64()), ("scale", pa.float64()),
    ("R_est", pa.list_(pa.float64())), ("t_est", pa.list_(pa.float64())),
    ("pose_mode", pa.string()), ("scale_method", pa.string()), ("error", pa.string()),
    ("unscored_reason", pa.string()),
])
SPEC_COLUMNS = [f.name for f in RESULT_SCHEMA][:13]


def make_header(release, config: dict) -> dict:
    """What a results file is a function of: the release's identity and the evaluation config."""
    return json.loads(canonical_json({"format": RESULTS_FORMAT, "release": release.identity,
                                      "release_dir": str(Path(release.dir).resolve()), "config": config}))


def row(method: str, rec: PairRecord, **kw) -> dict:
    """A failure row of `method` on `rec` (errors inf), updated with `kw`."""
    out = {"method": method, "pair_id": rec.pair_id, "box": rec.box, "overlap_bin": rec.overlap_bin,
           "scale_bin": rec.scale_bin, "angle_bin": rec.angle_bin, "rot_err_deg": math.inf, "trans_err_m": math.inf,
           "trans_err_deg": math.inf, "success": False, "time_ms": math.nan, "n_matches": 0, "n_inliers": 0,
           "match_ms": math.nan, "pose_ms": math.nan, "scale": math.nan, "R_est": None, "t_est": None,
           "pose_mode": None, "scale_method": None, "error": "", "unscored_reason": ""}
    out.update(kw)
    return out


def score_pose(rec: PairRecord, R, t, unscored: str = "") -> dict:
    """Errors and success of a metric pose estimate against the record's ground truth.

    With `unscored` (why the translation has no metric scale, e.g. no depth), `t` is a
    direction only: the rotation and translation-angle errors are scored, the metric
    translation error and the success are null and the row carries the reason."""
    rot, tm, tdeg = pose_errors(R, t, rec.cam2_from_cam1)
    rot, tm, tdeg = float(rot), float(tm), float(tdeg)
    out = {
        "rot_err_deg": rot,
        "trans_err_m": tm,
        "trans_err_deg": tdeg,
        "success": bool(is_success(rot, tm)),
        "R_est": np.asarray(R, dtype=np.float64).ravel().tolist(),
        "t_est": np.asarray(t, dtype=np.float64).tolist(),
        "unscored_reason": "",
    }
    if unscored:
        out.update(trans_err_m=None, success=None, unscored_reason=unscored)
    return out


# --------------------------------------------------------------------------- files
def journal_path(out: Path) -> Path:
    return out.with_name(out.name + ".partial.jsonl")


def read_header(path: Path) -> dict | None:
    """The evaluation header stored in a results file (None for files written without one)."""
    meta = pq.read_schema(path).metadata or {}
    return json.loads(meta[HEADER_KEY]) if HEADER_KEY in meta else None


def write_results(rows: list[dict], out: Path, header: dict | None = None) -> Path:
    schema = RESULT_SCHEMA if header is None else RESULT_SCHEMA.with_metadata({HEADER_KEY: canonical_json(header)})
    return write_parquet_atomic(pa.Table.from_pylist(rows, schema=schema), out)


def _mismatch(where: Path, stored, header: dict) -> RubikError:
    if stored is None:
        why = "it records no evaluation settings (written by an older version)"
    elif stored.get("release") != header.get("release"):
        why = f"it scores another release ({stored.get('release_dir')}, manifest {str(stored.get('release'))[:12]}…)"
    else:
        diff = sorted(
            k
            for k in set(stored.get("config", {})) | set(header["config"])
            if stored.get("config", {}).get(k) != header["config"].get(k)
        )
        why = "it was computed with other settings: " + ", ".join(
            f"{k}={stored.get('config', {}).get(k)!r} (now {header['config'].get(k)!r})" for k in diff
        )
    return RubikError(f"{where}: {why}; pass --overwrite to start over, or choose another --out")


def _read_journal(path: Path, header: dict) -> list[dict]:
    rows = []
    with open(path, "rb") as f:
        lines = f.read().split(b"\n")
    try:
        stored = json.loads(lines[0]).get("header")
    except (json.JSONDecodeError, AttributeError, IndexError):
        stored = None
    if stored != header:
        raise _mismatch(path, stored, header)
    ends = lines[-1] == b""  # a complete journal ends with a newline
    body = lines[1:-1] if ends else lines[1:]
    good = 0
    for k, line in enumerate(body):
        try:
            rows.append(json.loads(line))
            good = k + 1
        except json.JSONDecodeError:
            if k == len(body) - 1 and not ends:  # torn by a crash while writing the last row
                break
            raise RubikError(
                f"{path}: line {k + 2} is damaged ({line[:60]!r}…); delete the file (its rows are "
                "recomputed) or pass --overwrite"
            ) from None
    if good < len(body) or not ends:  # drop the torn tail so appends start on a fresh line
        keep = b"\n".join(lines[: good + 1]) + b"\n"
        with open(path, "r+b") as f:
            f.truncate(len(keep))
    return rows


def run_rows(
    records: list[PairRecord],
    compute,
    out: Path,
    header: dict,
    workers: int = 1,
    overwrite: bool = False,
    desc: str = "eval",
) -> Path:
    """The shared driver: resume from the journal / results file, compute missing rows, write Parquet."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not os.access(out.parent, os.W_OK):
        raise RubikError(f"--out {out}: its folder {out.parent} is not writable")
    jpath = journal_path(out)
    done: dict[str, dict] = {}
    if overwrite:
        jpath.unlink(missing_ok=True)
    elif out.exists() and not jpath.exists():
        try:
            stored = read_header(out)
        except Exception as e:  # noqa: BLE001 - a damaged file is refused, not overwritten silently
            raise RubikError(f"{out}: not a readable results file ({e}); pass --overwrite or another --out") from None
        if stored != header:
            raise _mismatch(out, stored, header)
        done = {r["pair_id"]: r for r in pq.read_table(out).to_pylist()}
    if jpath.exists():
        done.update({r["pair_id"]: r for r in _read_journal(jpath, header)})
    todo = [r for r in records if r.pair_id not in done]
    if not todo and out.exists() and not jpath.exists():
        return out
    mode = "a" if jpath.exists() else "w"
    n_ok = sum(1 for r in records if done.get(r.pair_id, {}).get("success"))
    n_scored = sum(1 for r in records if done.get(r.pair_id, {}).get("success") is not None)
    n_done = sum(1 for r in records if r.pair_id in done)
    with (
        open(jpath, mode) as journal,
        tqdm(total=len(records), initial=n_done, desc=desc, unit="pair", dynamic_ncols=True) as bar,
    ):
        if mode == "w":
            journal.write(json.dumps({"header": header}) + "\n")
        lock = threading.Lock()

        def record(r):
            nonlocal n_ok, n_done, n_scored
            with lock:
                journal.write(json.dumps(r) + "\n")
                journal.flush()
                done[r["pair_id"]] = r
                n_done += 1
                n_ok += bool(r["success"])
                n_scored += r["success"] is not None  # None: no metric scale (no depth)
                bar.update(1)
                bar.set_postfix(success=f"{100 * n_ok / n_scored:.1f}%" if n_scored else "n/a (no depth)")

        if workers <= 1:
            pending: deque[Future] = deque()  # `compute` may hand back a Future (scoring in the background)
            for rec in todo:
                r = compute(rec)
                if isinstance(r, Future):
                    pending.append(r)
                    while pending and (pending[0].done() or len(pending) > PENDING_ROWS):
                        record(pending.popleft().result())
                else:
                    record(r)
            while pending:
                record(pending.popleft().result())
        else:
            with ThreadPoolExecutor(max_workers=workers) as pool:  # OpenCV / torch release the GIL
                for r in pool.map(compute, todo):
                    record(r)
    ids = {r.pair_id for r in records}
    # rows of an earlier run on other pairs (e.g. other --boxes) are kept, after this run's pairs
    rows = [done[r.pair_id] for r in records] + [r for pid, r in done.items() if pid not in ids]
    write_results(rows, out, header)
    jpath.unlink(missing_ok=True)
    return out

