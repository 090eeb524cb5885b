"""Reading what the evaluator needs from a release (format: rubik_dataset/schema.py).

Plain pyarrow, so matrices stay float64 and no builder or `datasets` import is needed.
Depth maps are fetched per image through an index of (file, row group, row), so a
full-size release is never loaded at once.
"""
from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from ..errors import ReleaseError
from ..schema import BOXES_FILE, decode_depth, decode_labels_png, matrix

PAIR_FIELDS = ("pair_id", "image1", "image2", "K1", "K2", "cam2_from_cam1", "box", "overlap_bin", "scale_bin",
               "angle_bin", "width1", "height1", "width2", "height2")


@dataclass
class PairRecord:
    """One release pair with everything the evaluator may need (labels decoded lazily)."""

    pair_id: str
    image1: str
    image2: str
    K1: np.ndarray
    K2: np.ndarray
    cam2_from_cam1: np.ndarray
    box: int
    overlap_bin: int
    scale_bin: int
    angle_bin: int
    size1: tuple[int, int]  # (W, H) at original resolution
    size2: tuple[int, int]
    covis1: object = None   # PNG struct/bytes; `labels(1)` decodes
    covis2: object = None

    def labels(self, which: int) -> np.ndarray:
        value = self.covis1 if which == 1 else self.covis2
        if value is None:
            raise ReleaseError(f"pair {self.pair_id}: the release has no covis{which} column")
        return decode_labels_png(value)


def pair_files(release: Path, split: str | None = None) -> list[Path]:
    d = Path(release) / "data" / "pairs"
    files = sorted(d.glob(f"{split}-*.parquet" if split else "*.parquet"))
    if not files:
        raise ReleaseError(f"{d}: no pair files{' for split ' + split if split else ''} "
                           "(expected data/pairs/<split>-*.parquet; is this a RUBIK release folder?)")
    return files


def read_pairs(release, boxes=None, split: str | None = None, with_labels: bool = False) -> list[PairRecord]:
    """The release's pairs, optionally restricted to some boxes, in release order."""
    cols = list(PAIR_FIELDS) + (["covis1", "covis2"] if with_labels else [])
    records: list[PairRecord] = []
    want = None if boxes is None else {int(b) for b in boxes}
    for f in pair_files(Path(release), split):
        schema_names = set(pq.read_schema(f).names)
        missing = [c for c in cols if c not in schema_names]
        if missing:
            raise ReleaseError(f"{f}: missing columns {missing} (release format: rubik_dataset/schema.py)")
        for row in pq.read_table(f, columns=cols).to_pylist():
            if want is not None and int(row["box"]) not in want:
                continue
            records.append(PairRecord(
                pair_id=row["pair_id"], image1=row["image1"], image2=row["image2"],
                K1=matrix(row["K1"], 3), K2=matrix(row["K2"], 3), cam2_from_cam1=matrix(row["cam2_from_cam1"], 4),
                box=int(row["box"]), overlap_bin=int(row["overlap_bin"]), scale_bin=int(row["scale_bin"]),
                angle_bin=int(row["angle_bin"]), size1=(int(row["width1"]), int(row["height1"])),
                size2=(int(row["width2"]), int(row["height2"])),
                covis1=row.get("covis1"), covis2=row.get("covis2")))
    if want is not None:
        have = {r.box for r in records}
        absent = sorted(want - have)
        if absent:
            raise ReleaseError(f"{release}: boxes {absent} have no pairs in this release (boxes present: {sorted(have) or 'none'})")
    return records


def release_boxes(release) -> list[dict]:
    import json

    p = Path(release) / BOXES_FILE
    if not p.exists():
        raise ReleaseError(f"{p}: missing (every release records its boxes)")
    return json.loads(p.read_text())


@dataclass
class DepthMap:
    depth: np.ndarray  # float32 H×W, NaN unknown
    K: np.ndarray      # 3×3 intrinsics of the depth map


class DepthStore:
    """Depth maps of a release by image path, with a small LRU cache of row groups."""

    def __init__(self, release, cache_row_groups: int = 8):
        self.dir = Path(release) / "data" / "depth"
        files = sorted(self.dir.glob("*.parquet"))
        if not files:
            raise ReleaseError(f"{self.dir}: no depth files (expected data/depth/*.parquet)")
        self._files = [pq.ParquetFile(f) for f in files]
        self._index: dict[str, tuple[int, int, int]] = {}
        for fi, pf in enumerate(self._files):
            for rg in range(pf.num_row_groups):
                names = pf.read_row_group(rg, columns=["image"]).column("image").to_pylist()
                for ri, name in enumerate(names):
                    self._index[name] = (fi, rg, ri)
        self._cache: OrderedDict = OrderedDict()
        self._cache_size = cache_row_groups
        self._lock = threading.Lock()  # `rubik eval --workers` shares one store between threads

    def __contains__(self, image: str) -> bool:
        return image in self._index

    def get(self, image: str) -> DepthMap:
        try:
            fi, rg, ri = self._index[image]
        except KeyError:
            raise ReleaseError(f"{self.dir}: no depth map for image {image!r}") from None
        key = (fi, rg)
        with self._lock:
            if key not in self._cache:
                tab = self._files[fi].read_row_group(rg, columns=["depth", "K_depth"])
                self._cache[key] = (tab.column("depth").to_pylist(), tab.column("K_depth").to_pylist())
                if len(self._cache) > self._cache_size:
                    self._cache.popitem(last=False)
            self._cache.move_to_end(key)
            blobs, Ks = self._cache[key]
        return DepthMap(decode_depth(blobs[ri]), matrix(Ks[ri], 3))


def load_image(root, relpath: str) -> np.ndarray:
    """RGB uint8 H×W×3 at the original resolution."""
    from PIL import Image

    p = Path(root) / relpath
    if not p.exists():
        raise ReleaseError(f"image {p} not found: --images must be the nuScenes root the release was built from")
    with Image.open(p) as im:
        return np.asarray(im.convert("RGB"))
