"""Aggregation of per-pair results exactly as SPEC §5, plus AUCs and bootstrap CIs.

- success per box = mean of `success` over the box's pairs;
- whole-benchmark success = mean over boxes (every box weighs the same);
- a criterion bin's success = mean over the boxes in that bin;
- average rank = mean over boxes of the method's rank by success within the box,
  ties sharing the average rank (scipy `rankdata(method="average")`); a box is
  ranked among the methods that have results for it;
- time = median `time_ms` per pair.

Pairs scored without a metric scale (no depth: `success` and `trans_err_m` null) count in
the rotation and direction metrics and are left out of success and metric-translation
metrics (a method whose every pair is unscored has no success rate, not 0 %).

Next to these means over boxes (the paper's), `pooled_table` gives the numbers other
ports of the benchmark report: success and AUCs over all pairs at once (LoMa style).

Everything here is a pure function of a pandas DataFrame of SPEC §6 rows.
"""
from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pandas as pd

from rubik_dataset.boxes import bin_label, bin_range, n_bins
from rubik_dataset.errors import InputDataError
from rubik_dataset.evaluation.metrics import (
    AUC_THRESHOLDS_DEG,
    AUC_THRESHOLDS_M,
    ROT_THRESHOLD_DEG,
    TRANS_THRESHOLD_M,
    error_auc_batch,
    pose_auc,
    rotation_auc,
    translation_auc,
)
from rubik_dataset.evaluation.results import read_header

SPEC_COLUMNS = ("method", "pair_id", "box", "overlap_bin", "scale_bin", "angle_bin", "rot_err_deg", "trans_err_m",
                "trans_err_deg", "success", "time_ms", "n_matches", "n_inliers")
CRITERIA = (("overlap_bin", "overlap_pct"), ("scale_bin", "scale_ratio"), ("angle_bin", "viewpoint_deg"))


def load_results(paths) -> pd.DataFrame:
    """Concatenate results files, checking the SPEC §6 columns and (method, pair_id) uniqueness."""
    import pyarrow.parquet as pq

    frames, releases = [], {}
    for p in paths:
        p = Path(p)
        if not p.exists():
            raise InputDataError(f"{p}: results file not found")
        try:
            df = pq.read_table(p).to_pandas()
        except Exception as e:
            raise InputDataError(f"{p}: not a readable Parquet results file ({e})") from None
        missing = [c for c in SPEC_COLUMNS if c not in df.columns]
        if missing:
            raise InputDataError(f"{p}: missing columns {missing} (per-pair results format: SPEC §6)")
        df["source"] = str(p)
        frames.append(df)
        header = read_header(p)
        if header is not None:
            releases.setdefault(header.get("release"), []).append(
                f"{p} (release {header.get('release_dir')}, manifest {str(header.get('release'))[:12]}…)")
    if not frames:
        raise InputDataError("no results files given")
    if len(releases) > 1:  # success rates over different pair sets (or labels) are not comparable
        raise InputDataError("these results score different releases and cannot share one report:\n  " +
                             "\n  ".join(x for files in releases.values() for x in files) +
                             "\nre-run `rubik eval` on one release for every method")
    df = pd.concat(frames, ignore_index=True)
    dup = df.duplicated(["method", "pair_id"], keep=False)
    if dup.any():
        first = df[dup].iloc[0]
        files = sorted(df[dup & (df.pair_id == first.pair_id) & (df.method == first.method)].source.unique())
        raise InputDataError(f"method {first.method!r} pair {first.pair_id} appears more than once (in {files}); "
                             "give each method one results file, or rename with `rubik eval --name`")
    return check_results(df)


def check_results(df: pd.DataFrame) -> pd.DataFrame:
    df = df.copy()
    for c in ("box", "overlap_bin", "scale_bin", "angle_bin"):
        df[c] = df[c].astype(np.int64)
    for c in ("rot_err_deg", "trans_err_m", "trans_err_deg", "time_ms"):
        df[c] = df[c].astype(np.float64)
    df["success"] = df["success"].astype(np.float64)  # 1, 0, NaN = not scored (no metric scale)
    if "unscored_reason" not in df:
        df["unscored_reason"] = ""
    df["unscored_reason"] = df["unscored_reason"].fillna("")
    bins = df.groupby("box")[["overlap_bin", "scale_bin", "angle_bin"]].nunique()
    bad = bins[(bins > 1).any(axis=1)]
    if len(bad):
        raise InputDataError(f"boxes {bad.index.tolist()} have rows with different bins: results from different "
                             "releases / box sets are mixed")
    return df


def box_table(df: pd.DataFrame) -> pd.DataFrame:
    """One row per box: its bins (from the results)."""
    return df.groupby("box")[["overlap_bin", "scale_bin", "angle_bin"]].first().sort_index()


def per_box(df: pd.DataFrame, column: str = "success") -> pd.DataFrame:
    """method × box table of the mean of `column` (in %). Missing (method, box) = NaN."""
    return 100.0 * df.groupby(["method", "box"])[column].mean().unstack("box").sort_index(axis=1)


def per_box_rates(df: pd.DataFrame) -> dict[str, pd.DataFrame]:
    """Success, R@5° and t@2m per (method, box), in %."""
    trans_ok = np.where(df.trans_err_m.isna(), np.nan, df.trans_err_m < TRANS_THRESHOLD_M)
    d = df.assign(rot_ok=df.rot_err_deg < ROT_THRESHOLD_DEG, trans_ok=trans_ok)
    return {"success": per_box(d, "success"), "rot": per_box(d, "rot_ok"), "trans": per_box(d, "trans_ok")}


def whole(box_scores: pd.DataFrame) -> pd.Series:
    """Mean over the boxes each method has."""
    return box_scores.mean(axis=1, skipna=True)


def by_criterion(box_scores: pd.DataFrame, boxes: pd.DataFrame) -> pd.DataFrame:
    """method × bin label (the paper's `success_by_bin_pct` keys, e.g. 'overlap 80-100', plus 'whole')."""
    cols = {}
    for field, crit in CRITERIA:
        order = reversed(range(n_bins(crit))) if field == "overlap_bin" else range(n_bins(crit))
        for i in order:
            ids = boxes.index[boxes[field] == i]
            ids = [b for b in ids if b in box_scores.columns]
            if ids:
                cols[bin_label(crit, i)] = box_scores[ids].mean(axis=1, skipna=True)
    cols["whole"] = whole(box_scores)
    return pd.DataFrame(cols)


def average_rank(box_scores: pd.DataFrame) -> pd.Series:
    """Mean over boxes of the rank (1 = best) by success within the box, ties averaged."""
    from scipy.stats import rankdata

    ranks = pd.DataFrame(np.nan, index=box_scores.index, columns=box_scores.columns)
    for b in box_scores.columns:
        col = box_scores[b]
        ok = col.notna()
        if ok.any():
            ranks.loc[ok, b] = rankdata(-col[ok].to_numpy(), method="average")
    return ranks.mean(axis=1, skipna=True)


def median_time(df: pd.DataFrame) -> pd.Series:
    return df.groupby("method")["time_ms"].median()


def main_table(df: pd.DataFrame) -> pd.DataFrame:
    """The paper's Table 'Benchmark Results': method, avg_rank, success_pct, median_time_ms (+ coverage)."""
    s = per_box(df)
    out = pd.DataFrame({"avg_rank": average_rank(s), "success_pct": whole(s), "median_time_ms": median_time(df),
                        "n_boxes": df.groupby("method")["box"].nunique(), "n_pairs": df.groupby("method").size(),
                        "n_failed": df.groupby("method")["rot_err_deg"].apply(lambda x: int(np.isinf(x).sum())),
                        "n_unscored": df.groupby("method")["success"].apply(lambda x: int(x.isna().sum()))})
    out.index.name = "method"
    return out.reset_index().sort_values(["avg_rank", "method"]).reset_index(drop=True)


def difficulty_levels(df: pd.DataFrame) -> pd.DataFrame:
    """Boxes sorted by decreasing mean success over methods (the paper's 'Difficulty Level Ordering')."""
    s = per_box(df)
    boxes = box_table(df)
    mean = s.mean(axis=0, skipna=True)
    rows = []
    for b in boxes.index:
        o, sc, a = (bin_range(c, boxes.loc[b, f]) for f, c in CRITERIA)
        rows.append({"box": int(b), "overlap_pct": f"{o[0]:g}-{o[1]:g}", "scale_ratio": f"{sc[0]:.1f}-{sc[1]:.1f}",
                     "viewpoint_deg": f"{a[0]:g}-{a[1]:g}", "mean_success_pct": float(mean.get(b, np.nan)),
                     "n_methods": int(s[b].notna().sum()) if b in s.columns else 0})
    out = pd.DataFrame(rows).sort_values(["mean_success_pct", "box"], ascending=[False, True], kind="stable")
    out.insert(0, "level", np.arange(1, len(out) + 1))
    return out.reset_index(drop=True)


# --------------------------------------------------------------------------- AUCs and bootstrap
def _groups(df: pd.DataFrame):
    for (m, b), g in df.groupby(["method", "box"], sort=True):
        yield m, int(b), g


def _pose_err(g):
    return np.maximum(g.rot_err_deg.to_numpy(), g.trans_err_deg.to_numpy())


def _aucs(g) -> dict:
    """The AUCs (in %) of one group of rows: pose (max(R, t-angle)), rotation only, metric translation."""
    a = pose_auc(g.rot_err_deg.to_numpy(), g.trans_err_deg.to_numpy(), AUC_THRESHOLDS_DEG)
    t = translation_auc(g.trans_err_m.to_numpy(), AUC_THRESHOLDS_M)
    r = rotation_auc(g.rot_err_deg.to_numpy(), AUC_THRESHOLDS_DEG)
    return {**{f"auc@{x:g}deg": 100 * v for x, v in zip(AUC_THRESHOLDS_DEG, a)},
            **{f"auc@{x:g}m": 100 * v for x, v in zip(AUC_THRESHOLDS_M, t)},
            **{f"rot_auc@{x:g}deg": 100 * v for x, v in zip(AUC_THRESHOLDS_DEG, r)}}


def auc_table(df: pd.DataFrame) -> pd.DataFrame:
    """Per method: AUC of max(R, t-angle) at 5/10/20°, of the metric translation at 0.5/1/2 m and
    of the rotation alone at 5/10/20°, each the mean over boxes of the per-box AUC (in %), like
    the success."""
    per = pd.DataFrame([{"method": m, "box": b, **_aucs(g)} for m, b, g in _groups(df)])
    return per.drop(columns="box").groupby("method").mean().reset_index(), per


def pooled_table(df: pd.DataFrame) -> pd.DataFrame:
    """Per method, over all its pairs at once (every pair weighs the same, not every box): success,
    pose AUC, rotation AUC and metric-translation AUC (in %), as other ports of the benchmark
    report them. Unscored pairs (no metric scale) are left out of success and metric AUCs."""
    rows = []
    for m, g in df.groupby("method", sort=True):
        succ = g.success.dropna()
        rows.append({"method": m, "n_pairs": len(g), "n_scored": len(succ),
                     "success_pct": 100 * succ.mean() if len(succ) else np.nan, **_aucs(g)})
    return pd.DataFrame(rows)


def bootstrap(df: pd.DataFrame, n_boot: int = 1000, seed: int = 0,
              level: float = 0.95) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Bootstrap CIs, resampling pairs within each box (stratified, boxes kept fixed).

    Returns (overall, per_box): overall has, per method, the success and AUC@10°
    with their [lo, hi] percentile intervals; per_box the same per (method, box)."""
    rng = np.random.default_rng(seed)
    q = (100 * (1 - level) / 2, 100 * (1 + level) / 2)
    per_rows, overall = [], {}
    for m, b, g in _groups(df):
        n = len(g)
        idx = rng.integers(0, n, size=(n_boot, n))
        with np.errstate(invalid="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # every pair unscored: NaN, not an error
            succ = np.nanmean(g.success.to_numpy()[idx], 1) * 100
        auc = error_auc_batch(_pose_err(g)[idx], [10.0])[:, 0] * 100
        overall.setdefault(m, []).append((succ, auc))
        per_rows.append(
            {
                "method": m,
                "box": b,
                "n": n,
                "success_pct": 100 * g.success.mean(),
                "success_lo": np.percentile(succ, q[0]),
                "success_hi": np.percentile(succ, q[1]),
                "auc10_pct": 100 * error_auc_batch(_pose_err(g)[None], [10.0])[0, 0],
                "auc10_lo": np.percentile(auc, q[0]),
                "auc10_hi": np.percentile(auc, q[1]),
            }
        )
    per = pd.DataFrame(per_rows)
    rows = []
    for m, parts in overall.items():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # boxes (or all) without a success rate
            s = np.nanmean([p[0] for p in parts], axis=0)
        a = np.mean([p[1] for p in parts], axis=0)
        pm = per[per.method == m]
        rows.append(
            {
                "method": m,
                "success_pct": pm.success_pct.mean(),
                "success_lo": np.percentile(s, q[0]),
                "success_hi": np.percentile(s, q[1]),
                "auc10_pct": pm.auc10_pct.mean(),
                "auc10_lo": np.percentile(a, q[0]),
                "auc10_hi": np.percentile(a, q[1]),
            }
        )
    return pd.DataFrame(rows), per
