"""Open a release's pairs as a Hugging Face `datasets.Dataset`, filtered by difficulty.

    from rubik_dataset import load_rubik
    ds = load_rubik("releases/rubik-synth", boxes=[1, 2, 3])            # the 3 easiest boxes
    ds = load_rubik("releases/rubik-synth", overlap=(20, 60), angle=(60, None))

Filtering is vectorised and reads as little as possible: the filter columns
(`box`, criteria) of every Parquet file are read first, the mask is computed with
`pyarrow.compute`, and only the row groups holding selected rows are then read in
full (label-map PNGs are the bulk of a release). No per-row Python anywhere.

Poses and intrinsics are float64 in the release. `ds.with_format("numpy")` hands
HF `Array2D` float64 columns back as float32 (a `datasets` behaviour), so read
matrices with `pair_matrices(ds)` (float64, straight from the Arrow table) or use
`RubikPairs`, which keeps them float64.
"""
from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from ..boxes import BIN_EDGES
from ..errors import ReleaseError
from ..schema import MANIFEST_FILE, PAIRS_CONFIG, arrow_schema, hf_features
from .verify import ensure_release


# the keyword of load_rubik -> the criterion column it filters
CRITERION_ARGS = {"overlap": "overlap_pct", "scale": "scale_ratio", "angle": "viewpoint_deg"}


# --------------------------------------------------------------------------- files
def config_files(release_dir, config: str, split: str | None = None) -> list[Path]:
    """Parquet files of one config (`pairs`, `images`, `depth`), sorted; `split` selects
    `data/pairs/<split>-*.parquet` (None: every split)."""
    release_dir = Path(release_dir)
    folder = release_dir / "data" / config
    files = sorted(folder.glob("*.parquet"))
    if split is not None and config == PAIRS_CONFIG:
        chosen = [f for f in files if f.name.startswith(f"{split}-")]
        if not chosen:
            available = sorted({f.name.split("-")[0] for f in files})
            raise ReleaseError(f"{release_dir}: no pairs for split {split!r} (files data/pairs/{split}-*.parquet); "
                               f"this release has split(s) {available or 'none'}: pass split=... accordingly "
                               "(split=None reads every split)")
        files = chosen
    if not files and config == PAIRS_CONFIG:
        raise ReleaseError(f"{release_dir}: no Parquet files under data/{config}/; is this a RUBIK release "
                           "(see `rubik verify`)?")
    return files


# --------------------------------------------------------------------------- filters
def _check_range(name: str, rng) -> tuple[float, float]:
    if rng is None:
        return -math.inf, math.inf
    if isinstance(rng, (str, bytes)) or not isinstance(rng, Sequence) or len(rng) != 2:
        raise ValueError(f"{name}: expected a (lo, hi) pair (None for an open end), got {rng!r}")
    lo = -math.inf if rng[0] is None else float(rng[0])
    hi = math.inf if rng[1] is None else float(rng[1])
    if not lo <= hi:
        raise ValueError(f"{name}: lower bound {lo} is above upper bound {hi}")
    return lo, hi


def _range_mask(values: pa.ChunkedArray, criterion: str, lo: float, hi: float) -> pa.ChunkedArray:
    """lo <= x < hi, closed at the top when hi is the end of the criterion's bins (SPEC §4:
    [80, 100] is a bin). Null/NaN criteria are never selected."""
    top = BIN_EDGES[criterion][-1]
    upper = pc.less_equal(values, hi) if (hi >= top or math.isinf(hi)) else pc.less(values, hi)
    m = pc.and_(pc.greater_equal(values, lo), upper)
    return pc.and_(m, pc.invert(pc.is_nan(values)))


def filter_columns(boxes=None, overlap=None, scale=None, angle=None, pair_ids=None) -> list[str]:
    cols = ["box"] if boxes is not None else []
    cols += ["pair_id"] if pair_ids is not None else []
    cols += [CRITERION_ARGS[k] for k, v in (("overlap", overlap), ("scale", scale), ("angle", angle)) if v is not None]
    return cols


def selection_mask(table: pa.Table, boxes=None, overlap=None, scale=None, angle=None,
                   pair_ids=None) -> np.ndarray | None:
    """Boolean mask of the rows of `table` matching every given condition (None: no condition)."""
    conds = []
    if pair_ids is not None:
        ids = [pair_ids] if isinstance(pair_ids, str) else [str(p) for p in pair_ids]
        conds.append(pc.is_in(table.column("pair_id"), value_set=pa.array(ids, pa.string())))
    if boxes is not None:
        ids = _box_ids(boxes)
        conds.append(pc.is_in(table.column("box"), value_set=pa.array(ids, pa.int32())))
    for arg, rng in (("overlap", overlap), ("scale", scale), ("angle", angle)):
        if rng is not None:
            crit = CRITERION_ARGS[arg]
            lo, hi = _check_range(arg, rng)
            conds.append(_range_mask(table.column(crit), crit, lo, hi))
    if not conds:
        return None
    m = conds[0]
    for c in conds[1:]:
        m = pc.and_(m, c)
    return pc.fill_null(m, False).to_numpy(zero_copy_only=False).astype(bool)


def _may_match(rg, file_schema: pa.Schema, sel: dict) -> bool:
    """False only when the row group's statistics prove that no row matches."""
    def minmax(col):
        st = rg.column(file_schema.get_field_index(col)).statistics
        return (st.min, st.max) if st is not None and st.has_min_max else None

    if sel["boxes"] is not None:
        r = minmax("box")
        if r is not None and not any(r[0] <= b <= r[1] for b in _box_ids(sel["boxes"])):
            return False
    for arg, crit in CRITERION_ARGS.items():
        if sel[arg] is None:
            continue
        lo, hi = _check_range(arg, sel[arg])
        r = minmax(crit)
        if r is not None and (r[1] < lo or r[0] > hi):  # NaN statistics compare False: kept
            return False
    return True


def _box_ids(boxes) -> list[int]:
    if isinstance(boxes, (int, np.integer)):
        boxes = [boxes]
    out = []
    for b in boxes:
        b = getattr(b, "id", b)  # accept Box objects
        if isinstance(b, bool) or not isinstance(b, (int, np.integer)):
            raise ValueError(f"boxes: expected box ids (ints, e.g. boxes=[1, 2, 3]) or Box objects, got {b!r}")
        out.append(int(b))
    return out


# --------------------------------------------------------------------------- reading
def read_pairs(release_dir, split: str | None = None, boxes=None, overlap=None, scale=None, angle=None,
               columns: Iterable[str] | None = None, verify=None, pair_ids=None) -> pa.Table:
    """The selected rows of the pairs config as a `pyarrow.Table` (release order).

    Two passes per file: the filter columns only, then the row groups that hold
    selected rows, restricted to `columns`."""
    release_dir = Path(release_dir)
    ensure_release(release_dir, verify=verify)
    schema = arrow_schema(PAIRS_CONFIG)
    columns = list(schema.names if columns is None else columns)
    unknown = [c for c in columns if c not in schema.names]
    if unknown:
        raise ValueError(f"columns: unknown pair column(s) {unknown}; available: {schema.names}")
    sel = dict(boxes=boxes, overlap=overlap, scale=scale, angle=angle, pair_ids=pair_ids)
    fcols = filter_columns(**sel)
    parts = []
    for path in config_files(release_dir, PAIRS_CONFIG, split):
        pf = pq.ParquetFile(path)
        if not fcols:
            parts.append(pf.read(columns=columns))
            continue
        # row groups whose min/max statistics exclude every match are never read
        groups = [g for g in range(pf.num_row_groups) if _may_match(pf.metadata.row_group(g), pf.schema_arrow, sel)]
        if not groups:
            continue
        hit = np.flatnonzero(selection_mask(pf.read_row_groups(groups, columns=fcols), **sel))
        if hit.size == 0:
            continue
        sizes = np.array([pf.metadata.row_group(g).num_rows for g in groups])
        start = np.concatenate([[0], np.cumsum(sizes)])
        gi = np.searchsorted(start, hit, side="right") - 1  # index into `groups` of each hit
        used = np.unique(gi)
        t = pf.read_row_groups([groups[k] for k in used], columns=columns)
        used_start = np.concatenate([[0], np.cumsum(sizes[used])])[:-1]
        parts.append(t.take(pa.array(hit - start[gi] + used_start[np.searchsorted(used, gi)])))
    target = pa.schema([schema.field(c) for c in columns])
    if not parts:
        return target.empty_table()
    return pa.concat_tables([p.cast(target) for p in parts])


def load_rubik(release_dir, boxes=None, overlap=None, scale=None, angle=None, split: str | None = None, *,
               columns: Iterable[str] | None = None, pair_ids=None, verify=None):
    """A release's pairs as a `datasets.Dataset`, optionally filtered.

    Args:
        release_dir: the release folder (with manifest.json, boxes.json, data/).
        boxes: box ids to keep (the paper's level numbers, 1 = easiest), or Box objects.
        overlap, scale, angle: (lo, hi) ranges of overlap %, scale ratio and viewpoint
            angle °; `lo <= x < hi`, closed at the top end of the criterion (100 %, 6, 180°)
            like the bins; None for an open end. Pairs with unknown criteria never match.
        split: which `data/pairs/<split>-*.parquet` to read; None (default) reads every
            split of the release; a release normally holds one (manifest.json `split`:
            test/train/val, or custom for a scene list). A split the release lacks is an error.
        columns: subset of pair columns (e.g. drop `covis1`/`covis2` to save memory).
        pair_ids: keep only these pair ids.
        verify: release verification before loading: "full" (sha256 of every file,
            cached so a re-load of unchanged files is a stat per file), "quick" (format
            version, files present, schema) or "off"; default `$RUBIK_VERIFY` or "full".

    Returns a `datasets.Dataset` with the release's features (label maps as `Image`,
    matrices as `Array2D`). The conditions combine with AND.
    """
    import datasets

    table = read_pairs(release_dir, split, boxes, overlap, scale, angle, columns=columns, verify=verify,
                       pair_ids=pair_ids)
    full = hf_features(PAIRS_CONFIG)
    features = datasets.Features({c: full[c] for c in table.column_names})
    table = table.cast(features.arrow_schema)
    info = datasets.DatasetInfo(features=features, description=f"RUBIK pairs from {Path(release_dir)}")
    # The default fingerprint pickles the whole table (most of the load time); the release
    # content (manifest) plus the selection identifies these rows just as well.
    manifest = (Path(release_dir) / MANIFEST_FILE).read_bytes()
    key = json.dumps([hashlib.sha256(manifest).hexdigest(), split, repr((boxes, overlap, scale, angle, pair_ids)),
                      table.column_names], default=str)
    return datasets.Dataset(table, info=info, split=split if split else None,
                            fingerprint=hashlib.sha256(key.encode()).hexdigest()[:16])


def pair_matrices(ds, column: str = "cam2_from_cam1") -> np.ndarray:
    """(N, n, n) float64 matrices of a `load_rubik` dataset (or a pyarrow Table) column,
    read from Arrow so that float64 stays float64. Null rows come back as NaN."""
    table = ds.with_format("arrow")[:] if hasattr(ds, "with_format") else ds  # honours .select()/.shuffle()
    col = table.column(column)
    if isinstance(col.type, pa.ExtensionType):
        col = pa.chunked_array([c.storage for c in col.chunks], type=col.type.storage_type)
    return matrices_from_arrow(col)


def matrices_from_arrow(col) -> np.ndarray:
    """A list<list<float64>> Arrow column of square matrices -> (N, n, n) float64, NaN for null."""
    col = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    n_rows = len(col)
    if n_rows == 0:
        return np.zeros((0, 0, 0))
    valid = col.is_valid().to_numpy(zero_copy_only=False)
    inner = pc.list_flatten(col)
    n = len(inner) // max(int(valid.sum()), 1)
    values = pc.list_flatten(inner).to_numpy(zero_copy_only=False).astype(np.float64)
    if not valid.any():
        return np.full((n_rows, 0, 0), np.nan)
    if values.size != valid.sum() * n * n:
        raise ReleaseError(f"matrix column: expected {n}×{n} matrices in every row")
    out = np.full((n_rows, n, n), np.nan)
    out[valid] = values.reshape(-1, n, n)
    return out
