"""`RubikPairs`: a torch Dataset over a release's pairs, images decoded lazily.

    from torch.utils.data import DataLoader
    from rubik_dataset import RubikPairs
    ds = RubikPairs("releases/rubik-synth", "data/world", boxes=[1, 2, 3], resize=640)
    for batch in DataLoader(ds, batch_size=8, num_workers=4):
        batch["image1"], batch["K1"], batch["cam2_from_cam1"], batch["covis1"]

Memory layout (why it opens a 10 M-pair release in seconds and is safe with `num_workers > 0`):
the release's pairs config is read from its memory-mapped Arrow cache
(`Release.arrow_path`, written once per release), and the dataset itself holds only the
row numbers of its selection (one int64 array). A batch's fields are taken from the map
in one go; every worker (forked or spawned) maps the same file and reads the same page
cache, and pickling the dataset carries only the path and the rows. Images and PNGs are
decoded in the worker.

Each item is a dict:
    image1, image2      float32 [3, H, W] RGB in [0, 1] (resized if `resize`; `image_dtype`)
    K1, K2              float64 [3, 3], adjusted to the returned image size (SPEC §1)
    cam2_from_cam1      float64 [4, 4], x2 = R x1 + t in metres
    covis1, covis2      uint8 [H, W] label maps (SPEC §2), nearest-resampled to the image size
                        (`with_masks`; native label resolution with `maps_at_image_size=False`)
    depth1, depth2      float32 [H, W] metres, NaN unknown (`with_depth`; same resampling rule)
    overlap_pct, scale_ratio, viewpoint_deg   float64 scalars (NaN when not computed)
    overlap_bin, scale_bin, angle_bin, box    int64 scalars (-1 when null)
    size1, size2        int64 [2] = (W, H) of the returned images
    scale1, scale2      float64 [2] = (sx, sy) resize factors from the original image
    pair_id, scene, name1, name2   str (name = image path relative to `image_root`)
    index               int, the row in this dataset
With `maps_at_image_size=False` the maps keep their stored resolution and the item
also carries K1_maps/K2_maps (intrinsics at the label resolution) and, with depth,
K1_depth/K2_depth.

Batches. `DataLoader` fetches a batch through `__getitems__`, which assembles it at once:
each image is decoded and converted straight into its slot of one [B, 3, H, W] tensor
(no per-item tensor, no second copy by stacking), maps likewise, and the small fields are
gathered with one NumPy take per batch. What it returns, a `PairBatch`, reads as the list
of the batch's items, so the default `collate_fn` (or yours) gives the same batch as
per-item `__getitem__`; `collate_fn=RubikPairs.collate` (what `ds.loader(...)` passes)
returns the assembled batch as is and skips the re-stacking (~25 % more pairs/s for
float32 images at 400×225):

    for batch in ds.loader(batch_size=8, num_workers=4, shuffle=True): ...
"""
from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Callable

import numpy as np
import pyarrow as pa
import torch
from torch.utils.data import DataLoader, default_collate

from rubik_dataset.errors import ConfigError, InputDataError, ReleaseError
from rubik_dataset.geometry import resize_intrinsics
from rubik_dataset.images import read_bgr, read_rgb
from rubik_dataset.release_io import box_ids, open_release
from rubik_dataset.schema import PAIRS_CONFIG, decode_depth, decode_labels_png, matrices_from_arrow

_LIGHT = ["pair_id", "scene", "image1", "image2", "width1", "height1", "width2", "height2", "K1", "K2",
          "cam2_from_cam1", "overlap_pct", "scale_ratio", "viewpoint_deg", "overlap_bin", "scale_bin", "angle_bin",
          "box", "label_width", "label_height"]
_FLOATS = ("overlap_pct", "scale_ratio", "viewpoint_deg")
_INTS = ("overlap_bin", "scale_bin", "angle_bin", "box")


def _np_str(col) -> np.ndarray:
    """Arrow strings -> fixed-width NumPy unicode (one buffer, no per-row objects)."""
    return np.asarray(col.to_pylist(), dtype=str)


def _np_float(col) -> np.ndarray:
    return col.to_numpy(zero_copy_only=False).astype(np.float64)  # null -> NaN


def _np_int(col) -> np.ndarray:
    return np.asarray(col.fill_null(-1).to_numpy(zero_copy_only=False), dtype=np.int64)


def _selection_key(boxes, overlap, scale, angle) -> dict:
    rng = lambda r: None if r is None else [None if v is None else float(v) for v in r]  # noqa: E731
    return {"boxes": None if boxes is None else sorted(box_ids(boxes)), "overlap": rng(overlap),
            "scale": rng(scale), "angle": rng(angle)}


def output_size(width: int, height: int, resize) -> tuple[int, int]:
    """(W, H) after `resize`: None (unchanged), an int (the longer side, aspect kept) or (W, H)."""
    if resize is None:
        return int(width), int(height)
    if isinstance(resize, (int, np.integer)) and not isinstance(resize, bool):
        if int(resize) < 2:
            raise ConfigError(f"resize: the longer side must be at least 2 pixels, got {resize}")
        s = int(resize) / max(width, height)
        return max(1, int(round(width * s))), max(1, int(round(height * s)))
    if (isinstance(resize, (tuple, list)) and len(resize) == 2
            and all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) and int(v) >= 2 for v in resize)):
        return int(resize[0]), int(resize[1])
    raise ConfigError(f"resize: expected None, an int (longer side, >= 2) or a (width, height) pair of ints >= 2, "
                      f"got {resize!r}")


def read_image(root: str | os.PathLike, name: str, size: tuple[int, int] | None = None,
               expected: tuple[int, int] | None = None) -> np.ndarray:
    """Decode `root/name` as RGB uint8 H×W×3 (the package's one decoder, `rubik_dataset.images`)."""
    return read_rgb(os.path.join(root, name), size, expected)


def to_tensor(img: np.ndarray, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """RGB H×W×3 uint8 -> contiguous [3, H, W] (float in [0, 1], or uint8 as is). Contiguous
    CHW matters: collating (stacking) strided channels-last views is ~1.6× slower."""
    t = torch.from_numpy(img).permute(2, 0, 1).contiguous()
    return t if dtype == torch.uint8 else t.to(dtype).div_(255.0)


def image_into(out: torch.Tensor, bgr: np.ndarray, scratch: np.ndarray | None = None) -> torch.Tensor:
    """BGR H×W×3 uint8 -> RGB written into the contiguous [3, H, W] tensor `out`; the same
    values as `to_tensor` of the RGB image in `out`'s dtype (uint8 as is, float / 255).

    `cv2.split` into the reversed planes does the BGR->RGB swap and the channels-first
    layout in one pass, ~10× cheaper than torch's strided permute-copy (which was half of
    the per-image conversion cost). `scratch`: a reusable 3×H×W uint8 buffer for float `out`."""
    import cv2

    if out.dtype == torch.uint8:
        planes = out.numpy()
    else:
        planes = scratch if scratch is not None else np.empty(out.shape, np.uint8)
    bgr_planes = [planes[2], planes[1], planes[0]]
    got = cv2.split(bgr, bgr_planes)
    if got[0] is not bgr_planes[0]:  # OpenCV allocated planes instead of filling ours
        planes[:] = np.stack(got[::-1])
    if out.dtype != torch.uint8:
        out.copy_(torch.from_numpy(planes))
        out.div_(255.0)  # to_tensor's division in the target dtype: bit-identical values
    return out


def _writable(a: np.ndarray) -> np.ndarray:
    """torch.from_numpy needs a writable, contiguous array (PIL-decoded PNGs are read-only)."""
    return a if a.flags.writeable and a.flags.c_contiguous else np.array(a, order="C")


def resample_map(m: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Nearest-neighbour resampling with pixel centres aligned (SPEC §1 convention)."""
    import cv2

    if (m.shape[1], m.shape[0]) == tuple(size):
        return m
    return cv2.resize(m, tuple(size), interpolation=cv2.INTER_NEAREST_EXACT)


def _batch_tensor(shape: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor:
    """An uninitialised batch tensor; inside a DataLoader worker it is allocated in shared
    memory, as `default_collate` does, so handing the batch to the main process copies nothing."""
    if torch.utils.data.get_worker_info() is None:
        return torch.empty(shape, dtype=dtype)
    elem = torch.empty(0, dtype=dtype)
    storage = elem._typed_storage()._new_shared(math.prod(shape), device=elem.device)
    return elem.new(storage).resize_(*shape)


class _Ragged(Exception):
    """The items of a batch differ in size: the batch cannot be assembled in one tensor."""


def _put(slot: torch.Tensor, a: np.ndarray) -> None:
    """Copy a per-item map into its batch slot (a map of another size cannot be stacked)."""
    if tuple(slot.shape) != a.shape:
        raise _Ragged
    np.copyto(slot.numpy(), a)


_TORCH_DTYPES = {np.dtype(np.float64): torch.float64, np.dtype(np.int64): torch.int64}


def _as_tensors(batch: dict) -> dict:
    """The NumPy fields of an assembled batch (K, pose, sizes, criteria, ...) as tensors.

    In the main process: zero-copy `from_numpy` (the cheapest; ~0.1 ms less per batch than
    packing). In a DataLoader worker: views into one shared-memory storage per dtype. A
    worker hands every storage of a batch to the main process separately (a file
    descriptor and a socket round trip each); two storages instead of ~15 cut the main
    process's CPU by a third and the wall time by ~10 % with 2 workers (2-core CI machine)."""
    arrays = {k: v for k, v in batch.items() if isinstance(v, np.ndarray)}
    if torch.utils.data.get_worker_info() is None:
        batch.update((k, torch.from_numpy(v)) for k, v in arrays.items())
        return batch
    for dt in {v.dtype for v in arrays.values()}:
        keys = [k for k, v in arrays.items() if v.dtype == dt]
        sizes = [arrays[k].size for k in keys]
        arena = _batch_tensor((sum(sizes),), _TORCH_DTYPES[dt])
        np.concatenate([arrays[k].ravel() for k in keys], out=arena.numpy())
        batch.update((k, part.view(arrays[k].shape)) for k, part in zip(keys, arena.split(sizes)))
    return batch


class PairBatch(Sequence):
    """A batch assembled by `RubikPairs.__getitems__`.

    `collated` is the dict `default_collate` would make of the items (same keys, order,
    dtypes and values). The object also reads as the sequence of the items themselves
    (dicts of views into `collated`, built on first access), so any `collate_fn` works.
    """

    __slots__ = ("collated", "_n", "_items")

    def __init__(self, collated: dict, n: int):
        self.collated, self._n, self._items = collated, n, [None] * n

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, j):
        if isinstance(j, slice):
            return [self[k] for k in range(*j.indices(self._n))]
        j = range(self._n)[j]  # negative indices, IndexError
        if self._items[j] is None:
            # "index" is a Python int in an item, as in __getitem__
            self._items[j] = {k: int(v[j]) if k == "index" else v[j] for k, v in self.collated.items()}
        return self._items[j]

    def __repr__(self) -> str:
        return f"PairBatch({self._n} pairs: {', '.join(self.collated)})"


class RubikPairs(torch.utils.data.Dataset):
    """Pairs of a RUBIK release as tensors (see the module docstring for the item layout).

    Args:
        release_dir: the release folder.
        image_root: the nuScenes root (or embedded world) the release's image paths are relative to.
        boxes, overlap, scale, angle, split: selection, as in `load_rubik`.
        resize: None, an int (longer side) or (W, H); intrinsics follow (SPEC §1).
        with_masks: return the co-visibility label maps.
        with_depth: return the release's metric depth maps (the `depth` config).
        maps_at_image_size: resample maps (nearest) to the returned image size so that one
            K per image describes every tensor; False keeps their stored resolution.
        image_dtype: torch.float32 (default, values in [0, 1]) or another float dtype, or
            torch.uint8 (values 0..255: 4× less memory to collate and copy to the GPU;
            convert there with `.float() / 255`).
        transform: callable(item dict) -> item dict, applied last (if it changes the image
            size it must update K, e.g. with `rubik_dataset.geometry.resize_intrinsics`).
        verify: release verification level, as in `load_rubik`.
        cache: folder of the release's memory-mapped Arrow cache (default `$RUBIK_CACHE_DIR/arrow`).
        min_box_stability: keep the pairs whose `box_stability` is at least this (a pair without
            the column, in a release of format 1.0, is left out).
    """

    def __init__(self, release_dir, image_root, boxes=None, resize=None, with_masks: bool = True,
                 with_depth: bool = False, transform: Callable[[dict], dict] | None = None, *, overlap=None,
                 scale=None, angle=None, split: str | None = None, maps_at_image_size: bool = True,
                 image_dtype: torch.dtype = torch.float32, verify=None, cache: str | os.PathLike | None = None,
                 min_box_stability: float | None = None):
        self.release_dir = Path(release_dir)
        self.image_root = Path(image_root)
        self._root = str(self.image_root)
        if not self.image_root.is_dir():
            raise InputDataError(f"image_root {self.image_root} is not a folder: pass the nuScenes root "
                                 "(the folder holding samples/ and sweeps/)")
        output_size(1, 1, resize)  # validate early
        self.resize = resize
        self.with_masks, self.with_depth = bool(with_masks), bool(with_depth)
        self.maps_at_image_size = bool(maps_at_image_size)
        self.transform = transform
        if image_dtype not in (torch.float32, torch.float16, torch.bfloat16, torch.float64, torch.uint8):
            raise ValueError(f"image_dtype: expected a float dtype or torch.uint8, got {image_dtype}")
        self.image_dtype = image_dtype
        rel = open_release(self.release_dir, verify=verify)
        self._arrow_path = rel.arrow_path(PAIRS_CONFIG, cache)  # memory-mapped; written once per release
        self._table = None
        # rows of the cache this dataset holds (int64): the only per-pair array kept in memory
        self._rows = rel.select(self._open_table(), split, boxes, overlap, scale, angle,
                                min_box_stability=min_box_stability)
        self._depth_store = None
        if self.with_depth:
            rel.depth()  # fails now (not in a worker) when the release has no depth config
        self._release = rel

    # ----------------------------------------------------------------- data access
    def _open_table(self) -> pa.Table:
        if self._table is None:  # (re)opened in each DataLoader worker: a memory map, no copy
            self._table = pa.ipc.open_file(pa.memory_map(str(self._arrow_path), "r")).read_all()
        return self._table

    def _fields(self, rows: np.ndarray) -> dict:
        """The small per-pair fields of dataset rows `rows`, as NumPy arrays (one take per batch)."""
        t = self._open_table().select(_LIGHT).take(pa.array(self._rows[rows]))

        def sizes(w, h):
            return np.stack([_np_int(t.column(w)), _np_int(t.column(h))], 1) if len(t) else np.zeros((0, 2), np.int64)

        return {"pair_id": _np_str(t.column("pair_id")), "scene": _np_str(t.column("scene")),
                "name1": _np_str(t.column("image1")), "name2": _np_str(t.column("image2")),
                "sizes1": sizes("width1", "height1"), "sizes2": sizes("width2", "height2"),
                "K1": matrices_from_arrow(t.column("K1")).reshape(-1, 3, 3),
                "K2": matrices_from_arrow(t.column("K2")).reshape(-1, 3, 3),
                "cam2_from_cam1": matrices_from_arrow(t.column("cam2_from_cam1")).reshape(-1, 4, 4),
                **{c: _np_float(t.column(c)) for c in _FLOATS}, **{c: _np_int(t.column(c)) for c in _INTS}}

    def _column(self, name: str) -> np.ndarray:
        col = self._open_table().column(name).take(pa.array(self._rows))
        return _np_str(col) if pa.types.is_string(col.type) else _np_int(col)

    @property
    def pair_ids(self) -> np.ndarray:
        return self._column("pair_id")

    @property
    def names1(self) -> np.ndarray:
        return self._column("image1")

    @property
    def names2(self) -> np.ndarray:
        return self._column("image2")

    @property
    def sizes1(self) -> np.ndarray:
        """(N, 2) original (W, H) of every image 1."""
        return np.stack([self._column("width1"), self._column("height1")], 1)

    @property
    def sizes2(self) -> np.ndarray:
        return np.stack([self._column("width2"), self._column("height2")], 1)

    @property
    def boxes(self) -> np.ndarray:
        """Box id per item (int64; what `CurriculumSampler` reads)."""
        return self._column("box")

    def _blobs(self, name: str, rows: np.ndarray) -> list[bytes]:
        """The label-map PNG bytes of column `name` for dataset rows `rows`."""
        col = self._open_table().column(name).take(pa.array(self._rows[rows]))
        return pa.chunked_array([c.field("bytes") for c in col.chunks], type=pa.binary()).to_pylist()

    def _depth(self, names) -> tuple[list[bytes], np.ndarray]:
        if self._depth_store is None:
            self._depth_store = open_release(self.release_dir, verify="off").depth()
        missing = [n for n in names if n not in self._depth_store]
        if missing:
            raise ReleaseError(f"{self.release_dir}: no depth map for image {missing[0]} in data/depth; "
                               "rebuild the release or pass with_depth=False")
        blobs, K = self._depth_store.columns_for(list(names))
        return blobs.to_pylist(), K

    def __getstate__(self):
        state = self.__dict__.copy()
        # open files and memory maps are reopened in the worker; the pickle carries paths and rows
        state["_table"], state["_depth_store"], state["_release"] = None, None, None
        return state


    # ----------------------------------------------------------------- items
    def __len__(self) -> int:
        return len(self._rows)

    def _row(self, i) -> int:
        if not -len(self) <= i < len(self):
            raise IndexError(f"index {i} out of range for {len(self)} pairs")
        return int(i) % len(self)

    def __getitem__(self, i: int) -> dict:
        i = self._row(i)
        f = self._fields(np.asarray([i]))
        item: dict = {
            "index": i,
            "pair_id": str(f["pair_id"][0]),
            "scene": str(f["scene"][0]),
            "name1": str(f["name1"][0]),
            "name2": str(f["name2"][0]),
        }
        for s in ("1", "2"):
            K = f[f"K{s}"][0]
            w0, h0 = (int(v) for v in f[f"sizes{s}"][0])
            size = output_size(w0, h0, self.resize)
            img = read_bgr(os.path.join(self._root, item[f"name{s}"]), size, expected=(w0, h0))
            item[f"image{s}"] = image_into(torch.empty((3, size[1], size[0]), dtype=self.image_dtype), img)
            item[f"K{s}"] = torch.from_numpy(K.copy() if size == (w0, h0) else resize_intrinsics(K, (w0, h0), size))
            item[f"size{s}"] = torch.tensor(size, dtype=torch.int64)
            item[f"scale{s}"] = torch.tensor([size[0] / w0, size[1] / h0], dtype=torch.float64)
            if self.with_masks:
                lab = decode_labels_png(self._blobs(f"covis{s}", np.asarray([i]))[0])
                if self.maps_at_image_size:
                    lab = resample_map(lab, size)
                else:
                    item[f"K{s}_maps"] = torch.from_numpy(resize_intrinsics(K, (w0, h0), (lab.shape[1], lab.shape[0])))
                item[f"covis{s}"] = torch.from_numpy(_writable(lab))
            if self.with_depth:
                blobs, Kd = self._depth([item[f"name{s}"]])
                dep = decode_depth(blobs[0])
                if self.maps_at_image_size:
                    dep = resample_map(dep, size)
                else:
                    item[f"K{s}_depth"] = torch.from_numpy(Kd[0].copy())
                item[f"depth{s}"] = torch.from_numpy(_writable(dep))
        item["cam2_from_cam1"] = torch.from_numpy(f["cam2_from_cam1"][0].copy())
        for c in _FLOATS:
            item[c] = torch.tensor(f[c][0], dtype=torch.float64)
        for c in _INTS:
            item[c] = torch.tensor(f[c][0], dtype=torch.int64)
        if self.transform is not None:
            item = self.transform(item)
        return item

    # ----------------------------------------------------------------- batches
    def __getitems__(self, indices) -> PairBatch | list[dict]:
        """The items at `indices` in one go (DataLoader calls this for each batch).

        Returns a `PairBatch` (see the module docstring), or a plain list of
        `__getitem__` items when the batch cannot be assembled in one piece: with a
        `transform` (it runs per item), or when the items' sizes differ.
        """
        rows = [self._row(i) for i in indices]
        if self.transform is None and rows:
            try:
                return PairBatch(self._assemble(np.asarray(rows, dtype=np.int64)), len(rows))
            except _Ragged:
                pass
        return [self[i] for i in rows]

    @staticmethod
    def collate(batch):
        """`collate_fn` for a DataLoader: a `PairBatch` is already collated and is returned as
        is; anything else (e.g. items of a ConcatDataset) goes through `default_collate`."""
        if isinstance(batch, PairBatch):
            return batch.collated
        return default_collate(batch)

    def loader(self, **kwargs) -> DataLoader:
        """`DataLoader(self, collate_fn=RubikPairs.collate, **kwargs)`."""
        kwargs.setdefault("collate_fn", RubikPairs.collate)
        return DataLoader(self, **kwargs)

    def _assemble(self, rows: np.ndarray) -> dict:
        """The collated batch of `rows`: same keys, order, dtypes and values as
        `default_collate([self[i] for i in rows])`. Raises `_Ragged` when sizes differ.
        Small numeric fields are gathered as NumPy arrays, made tensors by `_as_tensors`."""
        n = len(rows)
        f = self._fields(rows)
        batch: dict = {
            "index": rows,
            "pair_id": f["pair_id"].tolist(),
            "scene": f["scene"].tolist(),
            "name1": f["name1"].tolist(),
            "name2": f["name2"].tolist(),
        }
        for s in ("1", "2"):
            orig = f[f"sizes{s}"]
            if (orig != orig[0]).any():
                raise _Ragged  # mixed source sizes (rare): left to the per-item path
            w0, h0 = (int(v) for v in orig[0])
            size = output_size(w0, h0, self.resize)
            # each image is converted straight into its batch slot: no per-item tensor to stack
            images = _batch_tensor((n, 3, size[1], size[0]), self.image_dtype)
            scratch = np.empty((3, size[1], size[0]), np.uint8)
            for j, name in enumerate(batch[f"name{s}"]):
                image_into(images[j], read_bgr(os.path.join(self._root, name), size, expected=(w0, h0)), scratch)
            batch[f"image{s}"] = images
            Ks = f[f"K{s}"]
            batch[f"K{s}"] = Ks if size == (w0, h0) else resize_intrinsics(Ks, (w0, h0), size)
            batch[f"size{s}"] = np.repeat(np.asarray([size], np.int64), n, axis=0)
            batch[f"scale{s}"] = np.repeat(np.asarray([[size[0] / w0, size[1] / h0]], np.float64), n, axis=0)
            if self.with_masks:
                maps = self._maps(self._blobs(f"covis{s}", rows), decode_labels_png, size, torch.uint8)
                if not self.maps_at_image_size:
                    batch[f"K{s}_maps"] = resize_intrinsics(Ks, (w0, h0), (maps.shape[2], maps.shape[1]))
                batch[f"covis{s}"] = maps
            if self.with_depth:
                blobs, Kd = self._depth(batch[f"name{s}"])
                maps = self._maps(blobs, decode_depth, size, torch.float32)
                if not self.maps_at_image_size:
                    batch[f"K{s}_depth"] = Kd
                batch[f"depth{s}"] = maps
        batch["cam2_from_cam1"] = f["cam2_from_cam1"]
        for c in _FLOATS:
            batch[c] = f[c]
        for c in _INTS:
            batch[c] = f[c]
        return _as_tensors(batch)

    def _maps(self, blobs: list[bytes], decode, size: tuple[int, int], dtype: torch.dtype) -> torch.Tensor:
        """[B, h, w] of the decoded cells (label maps or depth), resampled to `size` unless
        `maps_at_image_size=False`."""
        maps = None
        for j, blob in enumerate(blobs):
            m = decode(blob)
            if self.maps_at_image_size:
                m = resample_map(m, size)
            if maps is None:
                maps = _batch_tensor((len(blobs), *m.shape), dtype)
            _put(maps[j], m)
        return maps

    def __repr__(self) -> str:
        return (
            f"RubikPairs({len(self)} pairs from {self.release_dir}, images {self.image_root}, "
            f"resize={self.resize}, masks={self.with_masks}, depth={self.with_depth})"
        )
