"""Release I/O: the one reader and the one writer of the release format (`schema.py`).

Every producer (the builder, `import-official`) writes through `write_release`; every
consumer (the loaders, `rubik show`, `rubik eval`, export) reads through `open_release`,
which first passes the release through the verification gate (`verify.ensure_release`:
format version, checksums cached by file stats, no unlisted data file). Model: HF
datasets' single arrow_reader / arrow_writer behind every builder.

    rel = open_release("releases/rubik-synth")                  # verified (cached), or ReleaseError
    t = rel.read_pairs(boxes=[1, 2], columns=["pair_id", "K1"])  # pyarrow.Table, filters pushed down
    K1 = matrices_from_arrow(t.column("K1"))                     # (N, 3, 3) float64
    d = rel.depth().get("samples/CAM_FRONT/x.jpg")               # DepthMap(depth NaN-unknown, K)

Reading is vectorised and reads as little as possible: the filter columns (`box`,
criteria, `pair_id`) of each Parquet file are read first, row groups whose min/max
statistics exclude every match are skipped, and only the row groups holding selected
rows are read in full (label-map PNGs are the bulk of a release).

Writing is deterministic: rows in a fixed order, fixed shard and row-group sizes and
compression, nothing time- or host-dependent inside data files (build time lives in
manifest.json only), so the same rows give byte-identical files. A release is written
into a private staging folder and moved in place at the end; the caller holds
`output_lock(out)` for the whole run (two runs on one output never interleave).
"""
from __future__ import annotations

import json
import math
import os
import shutil
import sys
import threading
import time
from collections import OrderedDict
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from rubik_dataset import __version__, schema
from rubik_dataset.boxes import BIN_EDGES, Box, boxes_from_json, boxes_to_json
from rubik_dataset.caching import atomic_output, write_text_atomic
from rubik_dataset.card import render_card
from rubik_dataset.errors import ConfigError, ReleaseError, RubikError
from rubik_dataset.schema import (
    BOXES_FILE,
    CARD_FILE,
    DEPTH_CONFIG,
    EVAL_DEPTH_CONFIG,
    IMAGES_CONFIG,
    MANIFEST_FILE,
    PAIRS_CONFIG,
    arrow_schema,
    conform,
)
from rubik_dataset.stage import check_writable, lock
from rubik_dataset.verify import cache_dir, ensure_release, read_boxes_json

# the keyword of load_rubik / read_pairs -> the criterion column it filters
CRITERION_ARGS = {"overlap": "overlap_pct", "scale": "scale_ratio", "angle": "viewpoint_deg"}

PAIRS_PER_SHARD = 5000
IMAGES_PER_SHARD = 50000
DEPTH_PER_SHARD = 500
EVAL_DEPTH_PER_SHARD = 64   # native-resolution maps: 1600×900 float16 is 2.9 MB a row
SHARD_ROWS = {PAIRS_CONFIG: PAIRS_PER_SHARD, IMAGES_CONFIG: IMAGES_PER_SHARD, DEPTH_CONFIG: DEPTH_PER_SHARD,
              EVAL_DEPTH_CONFIG: EVAL_DEPTH_PER_SHARD}
ROW_GROUP_ROWS = 256
CACHE_BATCH_ROWS = 65536  # rows per record batch of the memory-mapped cache
# one native map per row group: the evaluator reads one image at a time, and a row group is
# the unit Parquet decompresses
CONFIG_ROW_GROUP_ROWS = {EVAL_DEPTH_CONFIG: 1}
COMPRESSION = "zstd"
COMPRESSION_LEVEL = 6


# =========================================================================== reading
def config_files(release_dir, config: str, split: str | None = None) -> list[Path]:
    """Parquet files of one config (`pairs`, `images`, `depth`), sorted; `split` selects
    `data/<config>/<split>-*.parquet` (None: every split)."""
    release_dir = Path(release_dir)
    files = sorted((release_dir / "data" / config).glob("*.parquet"))
    if split is not None:
        chosen = [f for f in files if f.name.startswith(f"{split}-")]
        if not chosen and config == PAIRS_CONFIG:
            available = sorted({f.name.split("-")[0] for f in files})
            raise ReleaseError(f"{release_dir}: no pairs for split {split!r} (files data/pairs/{split}-*.parquet); "
                               f"this release has split(s) {available or 'none'}: pass split=... accordingly "
                               "(split=None reads every split)")
        files = chosen
    if not files and config == PAIRS_CONFIG:
        raise ReleaseError(f"{release_dir}: no Parquet files under data/{config}/; is this a RUBIK release "
                           "(see `rubik verify`)?")
    return files


def check_range(name: str, rng) -> tuple[float, float]:
    if rng is None:
        return -math.inf, math.inf
    if isinstance(rng, (str, bytes)) or not isinstance(rng, Sequence) or len(rng) != 2:
        raise ConfigError(f"{name}: expected a (lo, hi) pair (None for an open end), got {rng!r}")
    lo = -math.inf if rng[0] is None else float(rng[0])
    hi = math.inf if rng[1] is None else float(rng[1])
    if not lo <= hi:
        raise ConfigError(f"{name}: lower bound {lo} is above upper bound {hi}")
    return lo, hi


def box_ids(boxes) -> list[int]:
    """Box ids from ints, Box objects or a mix; a single id is allowed."""
    if isinstance(boxes, (int, np.integer, Box)):
        boxes = [boxes]
    out = []
    for b in boxes:
        b = getattr(b, "id", b)
        if isinstance(b, bool) or not isinstance(b, (int, np.integer)):
            raise ConfigError(f"boxes: expected box ids (ints, e.g. boxes=[1, 2, 3]) or Box objects, got {b!r}")
        out.append(int(b))
    return out


@dataclass(frozen=True)
class Selection:
    """A conjunction of row conditions: box ids, criterion ranges, pair ids (None: none)."""

    boxes: tuple | None = None
    overlap: tuple | None = None
    scale: tuple | None = None
    angle: tuple | None = None
    pair_ids: tuple | None = None
    min_box_stability: float | None = None

    @classmethod
    def of(cls, boxes=None, overlap=None, scale=None, angle=None, pair_ids=None, min_box_stability=None):
        ids = None if pair_ids is None else tuple([pair_ids] if isinstance(pair_ids, str) else map(str, pair_ids))
        for arg, rng in (("overlap", overlap), ("scale", scale), ("angle", angle)):
            check_range(arg, rng)
        if min_box_stability is not None and not 0 <= float(min_box_stability) <= 1:
            raise ConfigError(f"min_box_stability: expected a fraction in [0, 1], got {min_box_stability!r}")
        return cls(None if boxes is None else tuple(box_ids(boxes)),
                   None if overlap is None else tuple(overlap), None if scale is None else tuple(scale),
                   None if angle is None else tuple(angle), ids,
                   None if min_box_stability is None else float(min_box_stability))

    @property
    def empty(self) -> bool:
        return all(v is None for v in (self.boxes, self.overlap, self.scale, self.angle, self.pair_ids,
                                       self.min_box_stability))

    def columns(self) -> list[str]:
        cols = ["box"] if self.boxes is not None else []
        cols += ["pair_id"] if self.pair_ids is not None else []
        cols += [CRITERION_ARGS[k] for k in CRITERION_ARGS if getattr(self, k) is not None]
        cols += ["box_stability"] if self.min_box_stability is not None else []
        return cols

    def mask(self, table: pa.Table) -> np.ndarray | None:
        """Boolean mask of the rows of `table` matching every condition (None: no condition)."""
        conds = []
        if self.pair_ids is not None:
            conds.append(pc.is_in(table.column("pair_id"), value_set=pa.array(list(self.pair_ids), pa.string())))
        if self.boxes is not None:
            conds.append(pc.is_in(table.column("box"), value_set=pa.array(list(self.boxes), pa.int32())))
        for arg, crit in CRITERION_ARGS.items():
            rng = getattr(self, arg)
            if rng is not None:
                lo, hi = check_range(arg, rng)
                conds.append(_range_mask(table.column(crit), crit, lo, hi))
        if self.min_box_stability is not None:
            conds.append(pc.greater_equal(table.column("box_stability"), self.min_box_stability))
        if not conds:
            return None
        m = conds[0]
        for c in conds[1:]:
            m = pc.and_(m, c)
        return pc.fill_null(m, False).to_numpy(zero_copy_only=False).astype(bool)

    def may_match(self, rg, file_schema: pa.Schema) -> bool:
        """False only when a row group's statistics prove that no row matches."""
        def minmax(col):
            if col not in file_schema.names:
                return None
            st = rg.column(file_schema.get_field_index(col)).statistics
            return (st.min, st.max) if st is not None and st.has_min_max else None

        if self.boxes is not None:
            r = minmax("box")
            if r is not None and not any(r[0] <= b <= r[1] for b in self.boxes):
                return False
        for arg, crit in CRITERION_ARGS.items():
            rng = getattr(self, arg)
            if rng is None:
                continue
            lo, hi = check_range(arg, rng)
            r = minmax(crit)
            if r is not None and (r[1] < lo or r[0] > hi):  # NaN statistics compare False: kept
                return False
        if self.min_box_stability is not None:
            r = minmax("box_stability")
            if r is not None and r[1] < self.min_box_stability:
                return False
        return True


def _range_mask(values: pa.ChunkedArray, criterion: str, lo: float, hi: float) -> pa.ChunkedArray:
    """lo <= x < hi, closed at the top when hi is the end of the criterion's bins (SPEC §4:
    [80, 100] is a bin). Null/NaN criteria are never selected."""
    top = BIN_EDGES[criterion][-1]
    upper = pc.less_equal(values, hi) if (hi >= top or math.isinf(hi)) else pc.less(values, hi)
    m = pc.and_(pc.greater_equal(values, lo), upper)
    return pc.and_(m, pc.invert(pc.is_nan(values)))


def read_table(files: list[Path], config: str, sel: Selection | None = None,
               columns: Iterable[str] | None = None) -> pa.Table:
    """The rows of `files` (one config) that match `sel`, restricted to `columns`, in file order.

    Two passes per file: the filter columns only, then the row groups that hold selected rows."""
    schema = arrow_schema(config)
    columns = list(schema.names if columns is None else columns)
    unknown = [c for c in columns if c not in schema.names]
    if unknown:
        noun = {PAIRS_CONFIG: "pair", IMAGES_CONFIG: "image"}.get(config, config)
        raise ConfigError(f"columns: unknown {noun} column(s) {unknown}; available: {schema.names}")
    sel = sel or Selection()
    fcols = sel.columns()
    parts = []
    for path in files:
        pf = pq.ParquetFile(path)
        have = set(pf.schema_arrow.names)  # an older release lacks the later columns (Column.since)

        def read(groups, cols):
            t = pf.read_row_groups(groups, columns=[c for c in cols if c in have])
            return conform(t, config, cols)

        if not fcols:
            parts.append(read(range(pf.num_row_groups), columns))
            continue
        groups = [g for g in range(pf.num_row_groups) if sel.may_match(pf.metadata.row_group(g), pf.schema_arrow)]
        if not groups:
            continue
        hit = np.flatnonzero(sel.mask(read(groups, fcols)))
        if hit.size == 0:
            continue
        sizes = np.array([pf.metadata.row_group(g).num_rows for g in groups])
        start = np.concatenate([[0], np.cumsum(sizes)])
        gi = np.searchsorted(start, hit, side="right") - 1  # index into `groups` of each hit
        used = np.unique(gi)
        t = read([groups[k] for k in used], columns)
        used_start = np.concatenate([[0], np.cumsum(sizes[used])])[:-1]
        parts.append(t.take(pa.array(hit - start[gi] + used_start[np.searchsorted(used, gi)])))
    target = pa.schema([schema.field(c) for c in columns])
    if not parts:
        return target.empty_table()
    return pa.concat_tables([p.cast(target) for p in parts])


@dataclass
class DepthMap:
    depth: np.ndarray  # float32 H×W metres, NaN unknown
    K: np.ndarray      # 3×3 intrinsics of the depth map


class DepthStore:
    """Depth maps of one depth config by image path, with a small LRU of row groups
    (a full-size release is never loaded at once). Thread-safe (`rubik eval --workers`)."""

    def __init__(self, files: list[Path], where: str, cache_row_groups: int = 8):
        self.where = where
        self._files = [pq.ParquetFile(f) for f in files]
        self._index: dict[str, tuple[int, int, int]] = {}
        for fi, pf in enumerate(self._files):  # one read of the image column per file
            names = pf.read(columns=["image"]).column("image").to_pylist()
            sizes = [pf.metadata.row_group(g).num_rows for g in range(pf.num_row_groups)]
            rg = np.repeat(np.arange(len(sizes)), sizes)
            first = np.concatenate([[0], np.cumsum(sizes)])[rg]
            for k, name in enumerate(names):
                self._index[name] = (fi, int(rg[k]), k - int(first[k]))
        self._cache: OrderedDict = OrderedDict()
        self._cache_size = cache_row_groups
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._index)

    def __contains__(self, image: str) -> bool:
        return image in self._index

    def _row(self, image: str):
        try:
            fi, rg, ri = self._index[image]
        except KeyError:
            raise ReleaseError(f"{self.where}: no depth map for image {image!r}") from None
        key = (fi, rg)
        with self._lock:
            if key not in self._cache:
                tab = self._files[fi].read_row_group(rg, columns=["depth", "K_depth"])
                self._cache[key] = (tab.column("depth").to_pylist(), tab.column("K_depth").to_pylist())
                if len(self._cache) > self._cache_size:
                    self._cache.popitem(last=False)
            self._cache.move_to_end(key)
            blobs, Ks = self._cache[key]
        return blobs[ri], Ks[ri]

    def get(self, image: str) -> DepthMap:
        blob, K = self._row(image)
        return DepthMap(schema.decode_depth(blob), np.asarray(K, np.float64).reshape(3, 3))

    def columns_for(self, images: Sequence[str]) -> tuple[pa.ChunkedArray, np.ndarray]:
        """The depth cells (binary) and K (N, 3, 3) of `images` in that order, for bulk readers."""
        blobs, Ks = [], []
        for name in images:
            b, K = self._row(name)
            blobs.append(b)
            Ks.append(K)
        return pa.chunked_array([pa.array(blobs, pa.binary())]), np.asarray(Ks, np.float64).reshape(-1, 3, 3)


class Release:
    """A verified release folder: manifest, boxes, and readers of its configs."""

    def __init__(self, release_dir, manifest: dict):
        self.dir = Path(release_dir)
        self.manifest = manifest
        self._depth: dict[str, DepthStore] = {}

    def __repr__(self) -> str:
        return f"Release({self.dir}, {self.manifest.get('release_version')})"

    @property
    def identity(self) -> str:
        """sha256 of manifest.json: names the release's exact content (its file checksums)."""
        return schema.sha256_file(self.dir / MANIFEST_FILE)

    def files(self, config: str, split: str | None = None) -> list[Path]:
        return config_files(self.dir, config, split)

    def read_pairs(self, split: str | None = None, boxes=None, overlap=None, scale=None, angle=None,
                   columns: Iterable[str] | None = None, pair_ids=None, min_box_stability=None) -> pa.Table:
        """The selected rows of the pairs config (release order) as a `pyarrow.Table`. Box ids
        that are not in the release's box set are an error (never an empty result)."""
        sel = self._selection(boxes, overlap, scale, angle, pair_ids, min_box_stability)
        return read_table(self.files(PAIRS_CONFIG, split), PAIRS_CONFIG, sel, columns)

    def _selection(self, boxes, overlap, scale, angle, pair_ids, min_box_stability) -> Selection:
        sel = Selection.of(boxes, overlap, scale, angle, pair_ids, min_box_stability)
        if sel.boxes is not None:
            known = {b.id for b in self.boxes()}
            unknown = sorted(set(sel.boxes) - known)
            if unknown:
                raise ReleaseError(f"{self.dir}: boxes {unknown} are not in this release's box set "
                                   f"(boxes.json has {_ranges(sorted(known))})")
        return sel

    # ------------------------------------------------------------ the memory-mapped cache
    def arrow_path(self, config: str = PAIRS_CONFIG, cache: str | os.PathLike | None = None) -> Path:
        """An uncompressed Arrow IPC copy of a config (every file, release order), written once per
        release identity under `$RUBIK_CACHE_DIR/arrow/` and memory-mapped by readers, so that a
        selection costs O(selected rows) and a 10 M-pair release opens in a fraction of a second
        (HF datasets' own cache design). Its schema metadata records each file's row range."""
        folder = Path(cache) if cache is not None else cache_dir() / "arrow"
        path = folder / f"{self.identity[:24]}-{config}.arrow"
        if path.exists():
            return path
        files = self.files(config)
        if not files:
            raise ReleaseError(f"{self.dir}: no {config} config (data/{config}/*.parquet)")
        target = arrow_schema(config)
        ranges, start = [], 0
        for f in files:
            n = pq.ParquetFile(f).metadata.num_rows
            ranges.append([f.name, start, n])
            start += n
        meta = {b"rubik_files": json.dumps(ranges).encode(), b"rubik_release": str(self.dir.resolve()).encode()}
        path.parent.mkdir(parents=True, exist_ok=True)
        try:
            with atomic_output(path) as tmp, pa.OSFile(str(tmp), "wb") as sink, \
                    pa.ipc.new_file(sink, target.with_metadata(meta)) as w:
                buffer, n = [], 0
                for f in files:  # a file at a time, in record batches of ~CACHE_BATCH_ROWS: bounded memory,
                    t = conform(pq.read_table(f), config)  # and few chunks for readers to walk
                    buffer.append(t)
                    n += t.num_rows
                    if n >= CACHE_BATCH_ROWS:
                        w.write_table(pa.concat_tables(buffer).combine_chunks())
                        buffer, n = [], 0
                if buffer:
                    w.write_table(pa.concat_tables(buffer).combine_chunks())
        except OSError as e:  # typically a full disk: the cache is about the size of the Parquet files
            size = sum(f.stat().st_size for f in files)
            free = shutil.disk_usage(path.parent).free
            raise ReleaseError(f"{self.dir}: cannot write the memory-mapped cache of its {config} config to "
                               f"{path.parent} ({e}); it needs at least {size / 1e9:.1f} GB (the size of its "
                               f"Parquet files; the cache is uncompressed), {free / 1e9:.1f} GB are free there: "
                               "free space or point RUBIK_CACHE_DIR at a larger disk") from None
        return path

    def table(self, config: str = PAIRS_CONFIG, cache: str | os.PathLike | None = None) -> pa.Table:
        """The whole config as one memory-mapped Arrow table (zero copy: pages load on access)."""
        return pa.ipc.open_file(pa.memory_map(str(self.arrow_path(config, cache)), "r")).read_all()

    def select(self, table: pa.Table, split: str | None = None, boxes=None, overlap=None, scale=None, angle=None,
               pair_ids=None, min_box_stability=None) -> np.ndarray:
        """Row indices (int64, release order) of `table` (`self.table()`) matching a selection."""
        sel = self._selection(boxes, overlap, scale, angle, pair_ids, min_box_stability)
        n = table.num_rows
        rows = np.arange(n, dtype=np.int64)
        if split is not None:
            chosen = {f.name for f in self.files(PAIRS_CONFIG, split)}
            ranges = json.loads(table.schema.metadata[b"rubik_files"])
            rows = np.concatenate([np.arange(s, s + k, dtype=np.int64) for name, s, k in ranges if name in chosen]
                                  or [np.zeros(0, np.int64)])
        if sel.empty:
            return rows
        cols = table.select(sel.columns())
        if split is not None:
            cols = cols.take(pa.array(rows))
        mask = sel.mask(cols)
        return rows[mask]

    def read_images(self, columns: Iterable[str] | None = None) -> pa.Table:
        return read_table(self.files(IMAGES_CONFIG), IMAGES_CONFIG, None, columns)

    def has(self, config: str) -> bool:
        """Whether the release holds `config` (e.g. 'eval_depth', 'depth')."""
        return bool(config_files(self.dir, config))

    def depth(self, config: str = DEPTH_CONFIG) -> DepthStore:
        """The depth maps of `config` ('depth', the working-resolution maps, or 'eval_depth')."""
        if config not in self._depth:
            files = self.files(config)
            if not files:
                raise ReleaseError(f"{self.dir}: no {config} config (data/{config}/*.parquet): the release was "
                                   "built or imported without depth")
            self._depth[config] = DepthStore(files, f"{self.dir}/data/{config}")
        return self._depth[config]

    def boxes(self) -> tuple[Box, ...]:
        """The box set the release uses (boxes.json)."""
        items = [e for e in read_boxes_json(self.dir) if not e.get("_undeclared")]
        try:
            return boxes_from_json(items)
        except ValueError as e:
            raise ReleaseError(f"{self.dir / BOXES_FILE}: {e}") from None

    def box_counts(self) -> list[dict]:
        return read_boxes_json(self.dir)


def _ranges(ids: list[int]) -> str:
    """[1, 2, 3, 7] -> '1-3, 7'."""
    out, start = [], None
    for k, i in enumerate(ids):
        if start is None:
            start = i
        if k + 1 == len(ids) or ids[k + 1] != i + 1:
            out.append(f"{start}-{i}" if i != start else f"{i}")
            start = None
    return ", ".join(out) or "none"


def open_release(release_dir, verify: str | bool | None = None) -> Release:
    """The release at `release_dir` after the verification gate (see `verify.ensure_release`)."""
    return Release(release_dir, ensure_release(release_dir, verify=verify))


def read_pairs(release_dir, split: str | None = None, boxes=None, overlap=None, scale=None, angle=None,
               columns: Iterable[str] | None = None, verify=None, pair_ids=None, min_box_stability=None) -> pa.Table:
    """`open_release(release_dir, verify).read_pairs(...)`."""
    return open_release(release_dir, verify).read_pairs(split, boxes, overlap, scale, angle, columns, pair_ids,
                                                        min_box_stability)


# =========================================================================== writing
class LazyTable:
    """Rows of one config built on demand, shard by shard (`make(start, stop) -> pa.Table`), so a
    config far larger than memory (native-resolution depth maps) is never held at once.
    `write_release` takes one wherever it takes a table."""

    def __init__(self, schema: pa.Schema, num_rows: int, make):
        self.schema, self.num_rows, self._make = schema, int(num_rows), make

    def slice(self, offset: int, length: int) -> pa.Table:
        stop = min(self.num_rows, offset + length)
        return self._make(offset, stop).cast(self.schema)


def write_parquet(table: pa.Table, path: Path, row_group_rows: int = ROW_GROUP_ROWS) -> None:
    """Parquet with fixed row groups and compression, no user metadata beyond the schema."""
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table.replace_schema_metadata(None), path, row_group_size=row_group_rows,
                   compression=COMPRESSION, compression_level=COMPRESSION_LEVEL, write_statistics=True,
                   use_dictionary=True)


def write_sharded(table, folder: Path, split: str, rows_per_shard: int,
                  row_group_rows: int = ROW_GROUP_ROWS) -> int:
    """Write a config's rows as `<split>-NNNNN-of-NNNNN.parquet` shards of `rows_per_shard` rows;
    returns the number of rows. `table`: a Table, a LazyTable (made shard by shard), or an
    iterable of Tables streamed in order (a
    release of any size is written with one shard in memory at a time; the files are the same
    bytes as for the whole table at once, since shards are cut at the same rows)."""
    if isinstance(table, pa.Table):
        chunks, schema = iter([table]), table.schema
    elif isinstance(table, LazyTable):
        chunks = (table.slice(k, rows_per_shard) for k in range(0, table.num_rows, rows_per_shard))
        schema = table.schema
    else:
        chunks, schema = iter(table), None
    written, buffer, n_buffered, n_rows = [], [], 0, 0

    def flush(final: bool):
        nonlocal buffer, n_buffered
        t = pa.concat_tables(buffer) if buffer else schema.empty_table()
        while t.num_rows >= rows_per_shard or (final and (t.num_rows or not written)):
            p = folder / f"{split}-{len(written):05d}.parquet.unnamed"
            write_parquet(t.slice(0, rows_per_shard), p, row_group_rows)
            written.append(p)
            t = t.slice(rows_per_shard)
            if final and t.num_rows == 0:
                break
        buffer, n_buffered = ([t] if t.num_rows else []), t.num_rows

    for t in chunks:
        schema = schema or t.schema
        buffer.append(t)
        n_buffered += t.num_rows
        n_rows += t.num_rows
        if n_buffered >= rows_per_shard:
            flush(False)
    flush(True)
    for k, p in enumerate(written):  # the shard count is known only now
        p.rename(folder / f"{split}-{k:05d}-of-{len(written):05d}.parquet")
    return n_rows


def file_checksums(root: Path, exclude=(MANIFEST_FILE,)) -> dict[str, dict]:
    files = {}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        if p.is_file() and rel not in exclude:
            files[rel] = {"sha256": schema.sha256_file(p), "bytes": p.stat().st_size}
    return files


def write_json(path: Path, obj) -> None:
    write_text_atomic(path, json.dumps(obj, indent=2, sort_keys=False, allow_nan=False) + "\n")


@contextmanager
def output_lock(out, overwrite: bool = False, what: str = "release"):
    """Hold the lock on a release output for a whole run; fail at once (before any compute)
    when another run holds it, the folder is not writable, or it holds a release that
    `overwrite` does not allow replacing."""
    out = Path(out)
    check_writable(out, f"{what} output")
    with lock(out, f"{what} output"):
        if out.exists() and any(out.iterdir()):
            if not (out / MANIFEST_FILE).exists():
                raise RubikError(f"{out} exists, is not empty and is not a RUBIK release (no {MANIFEST_FILE}): "
                                 "choose another --out or empty it")
            if not overwrite:
                raise RubikError(f"{out} already holds a release ({_describe(out)}): pass --overwrite to replace it, "
                                 "or choose another --out")
        for stale in out.parent.glob(f"{out.name}.partial*"):  # a killed run's staging folders
            shutil.rmtree(stale, ignore_errors=True)
        yield out


def _describe(out: Path) -> str:
    try:
        m = json.loads((out / MANIFEST_FILE).read_text())
        return (f"version {m.get('release_version')}, {m.get('counts', {}).get('pairs', '?')} pairs, "
                f"built {m.get('build', {}).get('created_utc', '?')}")
    except (OSError, ValueError):
        return "unreadable manifest"


def write_release(out, tables: dict[str, pa.Table | LazyTable], *, split: str, boxes, box_counts: list[dict],
                  version: str, card_config: dict, card_stats: dict, scenes: list[str], manifest_extra: dict,
                  extra_files: dict[str, bytes] | None = None, progress: bool = True) -> Path:
    """Write a release at `out` and return it: the data configs of `tables` (each a Table or an
    iterable of Tables in row order; sharded, files named after `split`), boxes.json, the
    dataset card, and manifest.json (versions, `manifest_extra`, the sha256 of every file).
    The caller holds `output_lock(out)`."""
    out = Path(out)
    stage = out.with_name(f"{out.name}.partial-{os.getpid()}")
    shutil.rmtree(stage, ignore_errors=True)
    stage.mkdir(parents=True)
    counts = {}
    for config, table in tables.items():
        if table is None:
            continue
        if isinstance(table, pa.Table) and table.schema.names != arrow_schema(config).names:
            raise RubikError(f"write_release: the {config} table's columns differ from the release format")
        counts[config] = write_sharded(table, stage / "data" / config, split, SHARD_ROWS.get(config, DEPTH_PER_SHARD),
                                       CONFIG_ROW_GROUP_ROWS.get(config, ROW_GROUP_ROWS))
    write_json(stage / BOXES_FILE, {"boxes": boxes_to_json(boxes), "counts": box_counts,
                                    "pairs_per_box": card_config.get("pairs_per_box"), "seed": card_config.get("seed")})
    for rel, data in (extra_files or {}).items():
        (stage / rel).parent.mkdir(parents=True, exist_ok=True)
        (stage / rel).write_bytes(data)
    config_bytes = {c: sum(p.stat().st_size for p in (stage / "data" / c).glob("*.parquet")) for c in counts}
    (stage / CARD_FILE).write_text(render_card(split=split, counts=counts, version=version, boxes=boxes,
                                               box_counts=box_counts, scenes=scenes, config=card_config,
                                               stats={**card_stats, "config_bytes": config_bytes}))
    manifest = {"name": "RUBIK", "release_version": version, "format_version": schema.RELEASE_FORMAT_VERSION,
                "builder_version": __version__, **manifest_extra}
    manifest["counts"] = {**counts, **manifest_extra.get("counts", {})}
    manifest.setdefault("build", {}).update(created_utc=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                                            python=sys.version.split()[0])
    manifest["files"] = file_checksums(stage)
    write_json(stage / MANIFEST_FILE, manifest)
    if out.exists():  # replacing a release: the old one moves aside until the new one is in place
        old = out.with_name(f"{out.name}.partial-old-{os.getpid()}")
        os.replace(out, old)
        os.replace(stage, out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(stage, out)
    return out


def update_manifest(out, **fields) -> dict:
    """Add fields to a written release's manifest (it is not in its own checksums)."""
    path = Path(out) / MANIFEST_FILE
    m = json.loads(path.read_text())
    for k, v in fields.items():
        if isinstance(v, dict) and isinstance(m.get(k), dict):
            m[k].update(v)
        else:
            m[k] = v
    write_json(path, m)
    return m
