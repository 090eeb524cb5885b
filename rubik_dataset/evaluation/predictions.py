"""`rubik eval --predictions`: score poses from methods that regress them directly (DUSt3R/MASt3R style).

The predictions file (Parquet) has one row per pair:

- `pair_id` (str), the release's id;
- the rotation, as `R` (3×3 nested list or 9 values, row-major) or `q` (w, x, y, z);
- the metric translation `t` (3 values, metres), cam2_from_cam1 (SPEC §1: x2 = R x1 + t);
  or instead of both, `cam2_from_cam1` (4×4);
- optional `time_ms` (float) and `method` (str, used as the name when --name is not given).

A pair missing from the file, or a row with non-finite values, is a failure (errors `inf`).
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from ..errors import InputDataError
from ..geometry import quaternion_to_matrix
from .data import read_pairs
from .run import _row, _run_rows, parse_boxes, score_pose


def _pose_from_row(row: dict, where: str):
    if row.get("cam2_from_cam1") is not None:
        T = np.asarray(row["cam2_from_cam1"], dtype=np.float64)
        if T.shape != (4, 4):
            raise InputDataError(f"{where}: cam2_from_cam1 must be 4×4, got shape {T.shape}")
        return T[:3, :3], T[:3, 3]
    if row.get("R") is not None:
        R = np.asarray(row["R"], dtype=np.float64)
        if R.size != 9:
            raise InputDataError(f"{where}: R must have 9 values (3×3), got shape {R.shape}")
        R = R.reshape(3, 3)
    elif row.get("q") is not None:
        q = np.asarray(row["q"], dtype=np.float64)
        if q.shape != (4,):
            raise InputDataError(f"{where}: q must be (w, x, y, z), got shape {q.shape}")
        R = np.asarray(quaternion_to_matrix(q))
    else:
        raise InputDataError(f"{where}: needs a rotation column R (3×3) or q (w, x, y, z), or cam2_from_cam1 (4×4)")
    if row.get("t") is None:
        raise InputDataError(f"{where}: needs the metric translation column t (3 values, metres)")
    t = np.asarray(row["t"], dtype=np.float64)
    if t.size != 3:
        raise InputDataError(f"{where}: t must have 3 values, got shape {t.shape}")
    return R, t.reshape(3)


def read_predictions(path) -> dict[str, dict]:
    path = Path(path)
    if not path.exists():
        raise InputDataError(f"{path}: predictions file not found")
    rows = pq.read_table(path).to_pylist()
    if rows and "pair_id" not in rows[0]:
        raise InputDataError(f"{path}: needs a pair_id column (the release's pair ids)")
    out = {}
    for i, row in enumerate(rows):
        if row["pair_id"] in out:
            raise InputDataError(f"{path}: pair_id {row['pair_id']} appears twice (rows {list(out).index(row['pair_id'])} and {i})")
        out[row["pair_id"]] = row
    return out


def main(release, predictions, out, name: str | None = None, boxes=None, split: str | None = None,
         overwrite: bool = False) -> Path:
    """Score a predictions file against a release; writes SPEC §6 rows to `out`."""
    preds = read_predictions(predictions)
    records = read_pairs(release, boxes=parse_boxes(boxes), split=split)
    known = {r.pair_id for r in records}
    if preds and not known & set(preds):
        raise InputDataError(f"{predictions}: none of its pair_ids is in {release} (wrong release or wrong id column?)")
    if name is None:
        first = next(iter(preds.values()), {})
        name = first.get("method") or Path(predictions).stem

    def compute(rec):
        row = preds.get(rec.pair_id)
        if row is None:
            return _row(name, rec, error="no prediction for this pair", pose_mode="predictions", scale_method="predictions")
        R, t = _pose_from_row(row, f"{predictions} pair {rec.pair_id}")
        time_ms = float(row["time_ms"]) if row.get("time_ms") is not None else math.nan
        base = dict(time_ms=time_ms, pose_mode="predictions", scale_method="predictions")
        if not (np.isfinite(R).all() and np.isfinite(t).all()):
            return _row(name, rec, error="non-finite prediction", **base)
        # project onto SO(3): regressed rotations are often slightly non-orthonormal
        U, _, Vt = np.linalg.svd(R)
        R = U @ np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))]) @ Vt
        return _row(name, rec, **base, **score_pose(rec, R, t))

    header = {"method": name, "pose_mode": "predictions", "scale_method": "predictions",
              "predictions": str(Path(predictions).resolve())}
    return _run_rows(records, compute, Path(out), header, workers=1, overwrite=overwrite, desc=f"score {name}")
