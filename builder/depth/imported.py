"""Depth for pairs that were not built here (`rubik import-official`): the authors' per-image
`<name>.npy` maps (what their `scripts/extract_depths.py` writes to `unidepths/`), a
`rubik depth` cache, or a provider run on the file's images.

    dep = prepare_depth("unidepths/", root, images, work_dir, resolution=(400, 225), executor=ex)
    load_depth(dep.cache, rel)     # working-resolution depth, normals, K: what the label step uses
    dep.eval_bytes(rel)            # the evaluator's native-resolution map, the release's encoding

Two products per image, both cached in one stage folder (`StageDir`) under the work folder:

- `maps/<image>.npz`: depth, normals and K at the working resolution, in the depth stage's
  format (`stage.save_record`), so the label step and the release read them like a build's;
- `eval/<image>.npy`: the map at its native resolution (the authors' maps are 1600×900,
  which their `eval.py` samples at the matches' nearest pixel), float16 or float32 with 0 =
  unknown: the release's `eval_depth` config, copied byte for byte.

Every referenced input is checked before any work (the missing ones are listed in one
error); the work is one unit per batch of images on the executor (`LocalExecutor` workers,
or Ray), each map written atomically and keyed by the size and mtime of its source file, so
an interrupted import resumes where it stopped and a changed source is recomputed.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from rubik_dataset import schema
from rubik_dataset.builder.depth.base import ImageRequest
from rubik_dataset.builder.depth.maps import complete_normals, resize_depth, working_intrinsics
from rubik_dataset.builder.depth.registry import make_provider, provider_key, provider_names
from rubik_dataset.builder.depth.stage import (
    FORMAT_VERSION,
    MAPS_DIR,
    DepthIndex,
    DepthItem,
    DepthWorker,
    batches,
    depth_npy_bytes,
    gpu_preference,
    map_path,
    map_source,
    npy_header,
    record_meta,
    save_record,
    stage_config,
)
from rubik_dataset.builder.executors import LocalExecutor
from rubik_dataset.caching import config_key, file_identity, write_bytes_atomic
from rubik_dataset.config import format_resolution, parse_resolution
from rubik_dataset.errors import ConfigError, InputDataError
from rubik_dataset.geometry import normals_from_depth
from rubik_dataset.stage import CONFIG_FILE as STAGE_CONFIG_FILE
from rubik_dataset.stage import StageDir

EVAL_DIR = "eval"
IMPORT_FORMAT = "1"   # bump when the files of an import cache change meaning
UNIT_IMAGES = 8       # images per work unit


@dataclass(frozen=True)
class ImageInfo:
    """An image a pair uses: its path relative to the root, size (W, H) and K at that size."""

    filename: str
    size: tuple[int, int]
    K: np.ndarray


@dataclass
class ImportedDepth:
    """The depth of an import: a working-resolution cache and, optionally, native eval maps."""

    label: str                 # the release's `provider` column
    cache: Path                # the depth stage's format (load_depth, depth_npy_bytes, record_meta)
    eval_kind: str | None      # 'npy' (eval/<image>.npy), 'cache' (native maps of a cache), None
    eval_root: Path | None
    eval_dtype: str
    note: str = ""             # why there is no eval depth, when there is none

    def eval_bytes(self, filename: str) -> bytes:
        if self.eval_kind == "npy":
            return (self.eval_root / EVAL_DIR / filename).with_suffix(".npy").read_bytes()
        return depth_npy_bytes(self.eval_root, filename)

    def eval_size(self, filename: str) -> tuple[int, int]:
        """(w, h) of an eval map from its header (the map is not read)."""
        if self.eval_kind == "npy":
            with open((self.eval_root / EVAL_DIR / filename).with_suffix(".npy"), "rb") as f:
                shape, _ = npy_header(f)
            return int(shape[1]), int(shape[0])
        return record_meta(self.eval_root, filename)[0]


def eval_meta(blob: bytes, info: ImageInfo) -> tuple[tuple[int, int], np.ndarray]:
    """((w, h), K) of a native eval map: its shape from the .npy header, K rescaled to it."""
    shape, _ = npy_header(blob)
    size = (int(shape[1]), int(shape[0]))
    return size, working_intrinsics(info.K, info.size, size)


def _missing_error(what: str, missing: list[str], n: int, hint: str) -> InputDataError:
    shown = "\n  ".join(missing[:20])
    more = f"\n  … and {len(missing) - 20} more" if len(missing) > 20 else ""
    return InputDataError(f"{len(missing)} of {n} {what} are missing (nothing was computed):\n  {shown}{more}\n{hint}")


# --------------------------------------------------------------------------- the authors' .npy maps
def npy_path(folder: Path, filename: str) -> Path:
    """Where the authors' scripts/extract_depths.py puts the map of an image: unidepths/<name>.npy."""
    return Path(folder) / (Path(filename).stem + ".npy")


def _working_maps(d: np.ndarray, info: ImageInfo, resolution):
    """Native map -> (depth, normals, K) at the working resolution; the map may differ from the image size."""
    size_d = (d.shape[1], d.shape[0])
    Kd = working_intrinsics(info.K, info.size, size_d)
    res = resolution or size_d
    D = resize_depth(torch.from_numpy(d), res)
    Kw = working_intrinsics(Kd, size_d, res)
    N = complete_normals(normals_from_depth(D, Kw), Kw)
    return D.numpy(), N.numpy(), Kw


def _cached(folder: Path, cache: Path, info: ImageInfo, eval_dtype) -> tuple[bool, tuple[int, int]]:
    """Whether the image's maps are in the cache, computed from its .npy as it is now."""
    ident = tuple(int(x) for x in file_identity(npy_path(folder, info.filename)))
    out = map_path(cache, info.filename)
    ev = (cache / EVAL_DIR / info.filename).with_suffix(".npy")
    return out.exists() and map_source(out) == ident and (eval_dtype is None or ev.exists()), ident


def npy_unit(job) -> tuple[int, int]:
    """One unit (any worker): the maps of a batch of images from their .npy files; returns (images,
    how many were computed): cached ones whose source is unchanged are skipped."""
    folder, cache, resolution, eval_dtype, infos = job
    folder, cache = Path(folder), Path(cache)
    done = 0
    with torch.inference_mode():
        for info in infos:
            src = npy_path(folder, info.filename)
            cached, ident = _cached(folder, cache, info, eval_dtype)
            if cached:
                continue
            out = map_path(cache, info.filename)
            ev = (cache / EVAL_DIR / info.filename).with_suffix(".npy")
            try:
                d = np.load(src, allow_pickle=False)
            except (OSError, ValueError) as e:
                why = "not a .npy array" if "pickled" in str(e) else str(e)
                raise InputDataError(f"{src} (depth of image {info.filename}) is unreadable ({why}): replace it "
                                     "and rerun; the maps already converted are kept") from None
            d = np.squeeze(d)
            if d.ndim != 2 or not np.issubdtype(d.dtype, np.number):
                raise InputDataError(f"{src} (depth of image {info.filename}): expected an H×W metric depth map, "
                                     f"got shape {d.shape} {d.dtype}")
            d = d.astype(np.float32)
            if eval_dtype is not None:  # first: a map file (with the source's identity) implies its eval file
                ev.parent.mkdir(parents=True, exist_ok=True)
                write_bytes_atomic(ev, schema.encode_depth(d, eval_dtype))
            D, N, Kw = _working_maps(d, info, resolution)
            save_record(out, D, N, Kw, "npy", ident)
            done += 1
    return len(infos), done


def _npy_depth(folder: Path, images: list[ImageInfo], work_dir: Path, resolution, eval_depth: bool,
               eval_dtype: str, executor, refresh: bool, progress: bool) -> ImportedDepth:
    missing = [str(npy_path(folder, i.filename)) for i in images if not npy_path(folder, i.filename).is_file()]
    if missing:
        raise _missing_error("depth maps", missing, len(images),
                             "expected one <image name>.npy per image (as the authors' scripts/extract_depths.py "
                             "writes to unidepths/); compute the missing ones, or drop their pairs from the file")
    conf = {"stage": "depth-import", "source": "npy", "folder": str(folder.resolve()),
            "resolution": None if resolution is None else list(resolution),
            "eval": eval_dtype if eval_depth else None, "format": IMPORT_FORMAT, "maps": FORMAT_VERSION}
    key = f"npy-{format_resolution(resolution)}-{config_key(conf, length=8)}"
    sd = StageDir(work_dir / "depth" / key, "depth-import", conf, refresh=refresh).open()
    ev = eval_dtype if eval_depth else None
    todo = [i for i in images if not _cached(folder, sd.path, i, ev)[0]]  # a rerun dispatches only what is left
    jobs = [(str(folder), str(sd.path), resolution, ev, todo[a:a + UNIT_IMAGES])
            for a in range(0, len(todo), UNIT_IMAGES)]
    n_new = 0
    with tqdm(total=len(images), initial=len(images) - len(todo), desc=f"depth {folder.name}", unit="img",
              disable=not progress) as bar:
        for n, computed in executor.map(npy_unit, jobs, stage="depth-import"):
            n_new += computed
            bar.update(n)
    sd.finish({"n_images": len(images), "computed": n_new})
    return ImportedDepth(f"npy:{folder.name}", sd.path, "npy" if eval_depth else None, sd.path, eval_dtype)


# --------------------------------------------------------------------------- a cache, a provider
def _check_cache(cache: Path, images: list[ImageInfo], hint: str) -> None:
    missing = [i.filename for i in images if not map_path(cache, i.filename).exists()]
    if missing:
        raise _missing_error(f"maps in {cache}", missing, len(images), hint)


def _native_cache(cache: Path, images: list[ImageInfo]) -> bool:
    """Whether every map of the cache is at its image's own size (its index says so)."""
    try:
        rows = DepthIndex.read(cache).rows([i.filename for i in images])
    except Exception:  # noqa: BLE001 - no (complete) index: cannot tell without decoding every map
        return False
    sizes = np.stack([rows["width"], rows["height"]], 1)
    return bool((sizes == np.asarray([i.size for i in images])).all())


def _provider_cache(spec: str, conf: dict | None, root: Path, images: list[ImageInfo], work_dir: Path,
                    resolution, executor, refresh: bool, progress: bool) -> Path:
    """The maps of `images` from a provider, in the depth stage's cache for that configuration."""
    prov = make_provider(spec, conf, root)
    key = provider_key(prov, resolution, FORMAT_VERSION)
    sd = StageDir(work_dir / "depth" / key, "depth", stage_config(prov, resolution, spec), refresh=refresh).open()
    items = [DepthItem("", "", ImageRequest(i.filename, root, tuple(i.size), np.asarray(i.K)))
             for i in images if not map_path(sd.path, i.filename).exists()]
    work = [[it.request for it in b] for b in batches(items, prov.batch_size)]
    with tqdm(total=len(images), initial=len(images) - len(items), desc=f"depth {key}", unit="img",
              disable=not progress) as bar:
        for n in executor.map_stateful(DepthWorker, (spec, conf, str(root), resolution, str(sd.path)), work,
                                       gpu=gpu_preference(prov), stage="depth"):
            bar.update(n)
    return sd.path


def is_cache(path: Path) -> bool:
    return path.is_dir() and (path / STAGE_CONFIG_FILE).exists() and (path / MAPS_DIR).is_dir()


def prepare_depth(spec, root, images: list[ImageInfo], work_dir, resolution=None, *, eval_depth: bool = True,
                  eval_dtype: str = "float16", provider_conf: dict | None = None, executor=None,
                  refresh: bool = False, progress: bool = True) -> ImportedDepth:
    """Depth for `images` from `spec`: a folder of <name>.npy maps, a `rubik depth` cache folder, or
    a provider name. `resolution` (W, H) of the working maps (None: each map's own size);
    `eval_depth`: also the native-resolution maps for the evaluator (`eval_dtype`)."""
    if eval_dtype not in schema.DEPTH_DTYPES:
        raise ConfigError(f"--depth-dtype: expected one of {schema.DEPTH_DTYPES}, got {eval_dtype!r}")
    resolution = parse_resolution(resolution)
    root, work_dir = Path(root), Path(work_dir)
    executor = executor or LocalExecutor()
    path = Path(str(spec))
    if is_cache(path):
        _check_cache(path, images, "the cache must hold a map of every image of the file: run `rubik depth` on "
                                   "these images, or pass their .npy maps or a provider name to --depth")
        if not eval_depth:
            return ImportedDepth(path.name, path, None, None, eval_dtype)
        if eval_dtype != "float16":
            raise ConfigError("--depth-dtype float32 needs the .npy maps themselves: a depth cache stores float16")
        if _native_cache(path, images):
            return ImportedDepth(path.name, path, "cache", path, eval_dtype)
        return ImportedDepth(path.name, path, None, None, eval_dtype,
                             note=f"{path} is not at the images' native resolution: no eval_depth config; "
                                  "`rubik eval` scales with the working-resolution depth")
    if path.is_dir():
        return _npy_depth(path, images, work_dir, resolution, eval_depth, eval_dtype, executor, refresh, progress)
    if str(spec) not in provider_names():
        raise InputDataError(f"--depth {spec!r}: neither a folder (a `rubik depth` cache or <name>.npy maps) "
                             f"nor a depth provider ({', '.join(provider_names())})")
    if eval_depth and eval_dtype != "float16":
        raise ConfigError("--depth-dtype float32 needs .npy maps: a provider's maps are cached as float16")
    cache = _provider_cache(str(spec), provider_conf, root, images, work_dir, resolution, executor, refresh,
                            progress)
    label = cache.name
    if not eval_depth:
        return ImportedDepth(label, cache, None, None, eval_dtype)
    native = cache if resolution is None else _provider_cache(str(spec), provider_conf, root, images, work_dir,
                                                              None, executor, refresh, progress)
    return ImportedDepth(label, cache, "cache", native, eval_dtype)
