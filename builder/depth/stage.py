"""Stage: metric depth + normal maps for every inlier image of the lifted scenes (paper §3.2).

    rubik depth --root data/world --lifted work/lift --depth truth --out work/depth

writes one cache folder per provider configuration, `out/<provider key>/` (a `StageDir`):

    config.json          provider, its output-defining configuration, resolution, storage format
    maps/<filename>.npz  per image: depth (float16 H×W metres, 0 = unknown, the release's
                         encoding), normals (float16 H×W×3), K (float64 3×3 at the working
                         resolution), the provider whose depth gave the normals, and the
                         identity (size, mtime) of the image it was computed from
    index.parquet        one row per image: scene, channel, working size, K, depth range,
                         normals source, image identity; later stages read it instead of
                         decoding maps (written when every map exists)
    done.json            written last: the cache is complete

Storage: float16 keeps 11 significant bits, i.e. a worst relative error of 2⁻¹¹ ≈ 0.049 %
on depth (100× below the 5 % co-visibility tolerance) and < 0.06° on normals
(renormalised on load); depths beyond float16's range (65 504 m) are unknown. In memory
(`DepthRecord`) unknown depth is NaN; on disk it is 0, in the cache as in the release, so
the release copies the cached bytes. Maps are written atomically, so an interrupted run
resumes: maps already on disk are kept unless the image they came from changed.
"""
from __future__ import annotations

import argparse
import io
import zipfile
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm.auto import tqdm

from rubik_dataset import schema
from rubik_dataset.builder.depth.base import DepthPrediction, ImageRequest
from rubik_dataset.builder.depth.maps import working_intrinsics
from rubik_dataset.builder.depth.registry import PRESETS, make_provider, provider_key, provider_names
from rubik_dataset.builder.executors import LocalExecutor, add_executor_arguments, executor_from_args
from rubik_dataset.builder.lift import lifted_scene_names, load_lifted
from rubik_dataset.caching import file_identity, write_bytes_atomic, write_parquet_atomic
from rubik_dataset.config import format_resolution, parse_options, parse_resolution
from rubik_dataset.conventions import DEFAULT_RESOLUTION
from rubik_dataset.errors import InputDataError, RubikError, StaleStageError
from rubik_dataset.stage import StageDir

FORMAT_VERSION = "1"   # part of the provider key: the maps' meaning (not their container)
STORAGE = "npz: depth float16 .npy (0 = unknown), normals float16, K float64, normals_source, source"
INDEX_FILE = "index.parquet"
MAPS_DIR = "maps"

INDEX_SCHEMA = pa.schema([
    ("filename", pa.string()), ("scene", pa.string()), ("channel", pa.string()),
    ("width", pa.int32()), ("height", pa.int32()), ("K", pa.list_(pa.float64(), 9)),
    ("depth_min", pa.float64()), ("depth_max", pa.float64()), ("normals_source", pa.string()),
    ("source_bytes", pa.int64()), ("source_mtime_ns", pa.int64()),
])


@dataclass(frozen=True)
class DepthRecord:
    """One image's cached maps at the working resolution."""

    filename: str
    depth: np.ndarray  # float32 H×W metres (z), NaN = unknown
    normals: np.ndarray  # float32 H×W×3 unit, camera frame, facing the camera
    K: np.ndarray  # float64 3×3 at the working resolution (SPEC §1)
    normals_source: str = ""  # provider whose depth gave the normals

    @property
    def size(self) -> tuple[int, int]:
        return self.depth.shape[1], self.depth.shape[0]


# --------------------------------------------------------------------------- storage
def map_path(cache_dir: str | Path, filename: str) -> Path:
    rel = Path(filename)
    if rel.is_absolute() or ".." in rel.parts:
        raise InputDataError(f"image filename {filename!r} must be relative to the nuScenes root")
    return Path(cache_dir) / MAPS_DIR / rel.with_suffix(".npz")


def save_record(path: Path, depth: np.ndarray, normals: np.ndarray, K: np.ndarray, normals_source: str = "",
                source: tuple[int, int] | None = None) -> None:
    """Atomic write of one map file (a crash never leaves a truncated file behind).
    `source`: (size, mtime_ns) of the image the maps were computed from."""
    buf = io.BytesIO()
    np.savez_compressed(buf, depth=schema.depth_to_float16(depth), normals=np.asarray(normals, dtype=np.float16),
                        K=np.asarray(K, dtype=np.float64), normals_source=np.str_(normals_source),
                        source=np.asarray(source if source is not None else (-1, -1), dtype=np.int64))
    path.parent.mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(path, buf.getvalue())


def _unreadable(path: Path, filename: str, e: Exception) -> InputDataError:
    return InputDataError(f"depth map {path} of image {filename} is unreadable ({e}): delete it and rerun "
                          "`rubik depth` (or the build) to recompute it")


def load_depth(cache_dir: str | Path, filename: str) -> DepthRecord:
    """The cached depth, normals and working-resolution K of image `filename`."""
    path = map_path(cache_dir, filename)
    if not path.exists():
        raise RubikError(f"no depth map for image {filename} in {cache_dir}: run `rubik depth` for this provider "
                         "(only inlier images of non-rejected lifted scenes have maps)")
    try:
        with np.load(path) as z:
            depth = schema.depth_from_float16(z["depth"])
            normals = z["normals"].astype(np.float32)
            K = z["K"].astype(np.float64)
            source = str(z["normals_source"]) if "normals_source" in z.files else ""
    except (OSError, ValueError, KeyError, zipfile.BadZipFile) as e:
        raise _unreadable(path, filename, e) from e
    normals /= np.maximum(np.linalg.norm(normals, axis=-1, keepdims=True), 1e-12)
    return DepthRecord(filename, depth, normals, K, source)


def depth_npy_bytes(cache_dir: str | Path, filename: str) -> bytes:
    """The stored depth map of `filename` as `.npy` bytes (float16, 0 = unknown): exactly the
    release's depth cell, copied without decoding."""
    path = map_path(cache_dir, filename)
    try:
        with zipfile.ZipFile(path) as z:
            return z.read("depth.npy")
    except (OSError, KeyError, zipfile.BadZipFile) as e:
        raise _unreadable(path, filename, e) from e


def npy_header(blob_or_file) -> tuple[tuple[int, ...], np.dtype]:
    """(shape, dtype) of `.npy` bytes or an open file, read from the header only."""
    f = io.BytesIO(blob_or_file) if isinstance(blob_or_file, (bytes, bytearray, memoryview)) else blob_or_file
    major, _ = np.lib.format.read_magic(f)
    read = np.lib.format.read_array_header_1_0 if major == 1 else np.lib.format.read_array_header_2_0
    shape, _, dtype = read(f)
    return shape, dtype


def record_meta(cache_dir: str | Path, filename: str) -> tuple[tuple[int, int], np.ndarray]:
    """((w, h), K) of a cached map without decoding the maps."""
    path = map_path(cache_dir, filename)
    try:
        with zipfile.ZipFile(path) as z:
            with z.open("depth.npy") as f:
                shape, _ = npy_header(f)
            with z.open("K.npy") as f:
                K = np.load(io.BytesIO(f.read()), allow_pickle=False)
    except (OSError, KeyError, ValueError, zipfile.BadZipFile) as e:
        raise _unreadable(path, filename, e) from e
    return (int(shape[1]), int(shape[0])), np.asarray(K, np.float64).reshape(3, 3)


def map_source(path: Path) -> tuple[int, int] | None:
    """(size, mtime_ns) recorded in a map file, None when unreadable (then it is recomputed)."""
    try:
        with np.load(path) as z:
            s = z["source"] if "source" in z.files else None
            return None if s is None else (int(s[0]), int(s[1]))
    except (OSError, ValueError, KeyError, zipfile.BadZipFile):
        return None


# --------------------------------------------------------------------------- the index
@dataclass(frozen=True)
class DepthIndex:
    """What later stages need of every cached map without decoding it."""

    table: pa.Table

    @classmethod
    def read(cls, cache_dir: str | Path) -> "DepthIndex":
        path = Path(cache_dir) / INDEX_FILE
        if not path.exists():
            raise RubikError(f"{cache_dir} has no {INDEX_FILE}: the depth stage did not finish; rerun it")
        try:
            table = pq.read_table(path)
        except Exception as e:  # noqa: BLE001 - any pyarrow failure means a damaged index
            raise RubikError(f"{path} is damaged ({e}): delete it and rerun the depth stage") from None
        missing = set(INDEX_SCHEMA.names) - set(table.column_names)
        if missing:
            raise StaleStageError(f"{path} lacks {sorted(missing)} (an older cache format): rerun the depth stage "
                                  "with --refresh, or use a fresh work folder")
        return cls(table)

    def rows(self, filenames) -> dict:
        """{column: array} for `filenames` in that order (K as (N, 3, 3))."""
        pos = {f: i for i, f in enumerate(self.table.column("filename").to_pylist())}
        missing = [f for f in filenames if f not in pos]
        if missing:
            raise RubikError(f"depth cache has no map for {len(missing)} image(s), e.g. {missing[0]}: rerun the "
                             "depth stage")
        take = pa.array([pos[f] for f in filenames], pa.int64())
        t = self.table.take(take)
        out = {c: t.column(c).to_numpy(zero_copy_only=False) for c in ("width", "height", "depth_min", "depth_max")}
        out["K"] = np.asarray(t.column("K").to_pylist(), np.float64).reshape(-1, 3, 3)
        return out


# --------------------------------------------------------------------------- inputs
@dataclass(frozen=True)
class DepthItem:
    scene: str
    channel: str
    request: ImageRequest


def lifted_images(root: str | Path, lifted_dir: str | Path, scenes=None) -> list[DepthItem]:
    """Inlier images of the non-rejected lifted scenes (every lifted scene by default)."""
    lifted_dir = Path(lifted_dir)
    available = lifted_scene_names(lifted_dir)
    if scenes is None or scenes == "all":
        names = available
    else:
        names = [scenes] if isinstance(scenes, str) else list(scenes)
        missing = [s for s in names if s not in available]
        if missing:
            raise RubikError(f"scene(s) {missing} have no lifting result in {lifted_dir}: run `rubik lift` first "
                             f"(lifted scenes: {available})")
    items = []
    for scene in names:
        stats, images = load_lifted(lifted_dir, scene)
        if stats.get("status") != "ok":
            continue
        for im in images:
            if im.inlier:
                req = ImageRequest(filename=im.filename, root=Path(root), size=(int(im.width), int(im.height)),
                                   K=np.asarray(im.K, dtype=np.float64))
                items.append(DepthItem(scene, im.channel, req))
    return items


def batches(items: list[DepthItem], batch_size: int):
    """Same-size images together (a network batch needs one size), in input order."""
    by_size: dict[tuple[int, int], list[DepthItem]] = defaultdict(list)
    for it in items:
        by_size[tuple(it.request.size)].append(it)
    for group in by_size.values():
        for i in range(0, len(group), max(1, batch_size)):
            yield group[i:i + batch_size]


def _identity(req: ImageRequest) -> tuple[int, int]:
    try:
        size, mtime = file_identity(req.path)
    except FileNotFoundError:
        raise InputDataError(f"image {req.path} not found: is --root the tree the scenes were lifted from?") from None
    return int(size), int(mtime)


# --------------------------------------------------------------------------- one worker (any process)
class DepthWorker:
    """One provider (its model loaded once) that writes the maps of the batches it is given.

    The executor makes one per worker: in process for the local executor, one per Ray
    actor (with a GPU when the provider runs on CUDA) for the Ray executor."""

    def __init__(self, provider: str, conf: dict | None, root, resolution, cache):
        self.provider = make_provider(provider, conf, root)
        self.resolution, self.cache = resolution, Path(cache)

    def __call__(self, requests: list[ImageRequest]) -> int:
        preds: list[DepthPrediction] = self.provider.predict(requests, self.resolution)
        for req, p in zip(requests, preds):
            save_record(map_path(self.cache, req.filename), p.depth.numpy(), p.normals.numpy(), p.K,
                        p.normals_source, _identity(req))
        return len(requests)


def gpu_preference(provider) -> bool | str:
    """Whether the provider's workers want a GPU: True (a model on "cuda"), "auto" (a model on
    "auto": a GPU where the cluster has one) or False (no model, or "cpu"). Composite
    providers want what their parts want."""
    parts = [getattr(provider, a, None) for a in ("depth_provider", "normals_provider", "_reference")]
    prefs = [gpu_preference(p) for p in parts if p is not None]
    device = str(provider.conf.get("device", "cpu")) if "device" in provider.default_conf else "cpu"
    prefs.append(True if device.startswith("cuda") else "auto" if device == "auto" else False)
    return True if True in prefs else "auto" if "auto" in prefs else False


# --------------------------------------------------------------------------- stage
def stage_config(provider, resolution, requested: str) -> dict:
    return {"stage": "depth", "provider": provider.name, "requested": requested, "conf": provider.key_conf(),
            "resolution": None if resolution is None else list(resolution), "format": FORMAT_VERSION,
            "storage": STORAGE}


def main(root, lifted_dir, out_dir, provider: str = "truth", provider_conf: dict | None = None,
         resolution=DEFAULT_RESOLUTION, scenes=None, overwrite: bool = False, progress: bool = True,
         images: list[str] | None = None, refresh: bool = False, executor=None) -> Path:
    """Compute (or complete) the depth cache of `provider` and return its folder `out_dir/<provider key>/`.

    `resolution` = (W, H) of the maps (None: each image's own size); K is rescaled per
    SPEC §1. Images: inlier images of non-rejected lifted scenes. Maps already present are
    kept (resume) unless `overwrite`, or unless their image changed since (then they are
    stale: an error, or recomputed with `refresh`). `images` restricts the run to those
    filenames (debugging, partial rebuilds; the cache is then not marked done). `executor`
    (`rubik_dataset.builder.executors`) runs the batches; default: in this process."""
    resolution = parse_resolution(resolution)
    prov = make_provider(provider, provider_conf, root)
    key = provider_key(prov, resolution, FORMAT_VERSION)
    sd = StageDir(Path(out_dir) / key, "depth", stage_config(prov, resolution, provider), refresh=refresh).open()
    cache = sd.path

    items = lifted_images(root, lifted_dir, scenes)
    if images is not None:
        wanted = set(images)
        unknown = wanted - {it.request.filename for it in items}
        if unknown:
            raise RubikError(f"{len(unknown)} requested image(s) are not inlier images of the lifted scenes, e.g. "
                             f"{sorted(unknown)[0]}")
        items = [it for it in items if it.request.filename in wanted]
    if not items:
        raise RubikError(f"no inlier image in the non-rejected scenes of {lifted_dir}: nothing to compute "
                         "(check `rubik lift`'s stats.json files)")
    todo, stale = [], []
    for it in items:
        p = map_path(cache, it.request.filename)
        if overwrite or not p.exists():
            todo.append(it)
        elif map_source(p) != _identity(it.request):
            stale.append(it)
    if stale and not (refresh or overwrite):
        raise StaleStageError(
            f"{cache}: {len(stale)} cached map(s) were computed from other image files (e.g. "
            f"{stale[0].request.filename}: size/mtime differ): the tree changed since. Pass --refresh to recompute "
            "them, or use a fresh work folder")
    todo += stale
    executor = executor or LocalExecutor()
    work = [[it.request for it in b] for b in batches(todo, prov.batch_size)]
    with tqdm(total=len(items), initial=len(items) - len(todo), desc=f"depth {key}", unit="img",
              disable=not progress) as bar:
        for n in executor.map_stateful(DepthWorker, (provider, provider_conf, str(root), resolution, str(cache)),
                                       work, gpu=gpu_preference(prov), stage="depth"):
            bar.update(n)
    _write_index(cache, items, resolution)
    if images is None:
        sd.finish({"n_images": len(items), "key": key})
    return cache


def _write_index(cache: Path, items: list[DepthItem], resolution) -> None:
    rows = defaultdict(list)
    for it in items:
        r = it.request
        path = map_path(cache, r.filename)
        rec = load_depth(cache, r.filename)  # once per image, here only: later stages read the index
        w, h = rec.size
        expect = r.size if resolution is None else tuple(resolution)
        if (w, h) != tuple(expect):
            raise StaleStageError(f"{path} is {w}×{h}, expected {expect[0]}×{expect[1]}: delete it (or pass --refresh)")
        v = rec.depth[np.isfinite(rec.depth)]
        src = map_source(path) or (-1, -1)
        rows["filename"].append(r.filename)
        rows["scene"].append(it.scene)
        rows["channel"].append(it.channel)
        rows["width"].append(int(w))
        rows["height"].append(int(h))
        rows["K"].append(working_intrinsics(r.K, r.size, resolution).reshape(9).tolist())
        rows["depth_min"].append(float(v.min()) if v.size else float("nan"))
        rows["depth_max"].append(float(v.max()) if v.size else float("nan"))
        rows["normals_source"].append(rec.normals_source)
        rows["source_bytes"].append(src[0])
        rows["source_mtime_ns"].append(src[1])
    write_parquet_atomic(pa.table(dict(rows), schema=INDEX_SCHEMA), cache / INDEX_FILE)


# --------------------------------------------------------------------------- CLI
def configure_cli(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Compute metric depth and normal maps for every inlier image of the lifted scenes, cached per "
        "provider configuration in OUT/<provider key>/ (resumable).")
    parser.epilog = (
        "examples:\n"
        "  rubik depth --root data/world --lifted work/lift --depth truth --out work/depth\n"
        "  rubik depth --root data/world --lifted work/lift --depth truth --out work/depth \\\n"
        "      --depth-conf scale_std=0.05 smooth_std=0.05 edge_blur_px=2\n"
        "  rubik depth --root /data/nuscenes --lifted work/lift --depth paper --out work/depth --resolution 400x225\n"
        "  rubik depth ... --depth depth-anything-v2 --depth-conf '{\"model\": \"/models/dav2-metric-outdoor\"}'\n\n"
        f"providers: {', '.join(provider_names())} ('paper' = composite of UniDepth depth and Depth "
        "Anything V2 normals aligned to it: " + str(PRESETS["paper"][1]) + ")")
    parser.add_argument("--root", required=True, type=Path, help="nuScenes tree (or embedded world) root")
    parser.add_argument("--lifted", required=True, type=Path, help="output folder of `rubik lift`")
    parser.add_argument("--out", required=True, type=Path, help="depth cache root; maps go to OUT/<provider key>/")
    parser.add_argument("--depth", "--provider", dest="depth", default="truth", choices=provider_names(),
                        help="depth provider or preset (default: truth)")
    parser.add_argument("--depth-conf", "--provider-conf", dest="depth_conf", default=None, nargs="+",
                        metavar="OPTION", help="provider options: a JSON object, @file.json or key=value pairs")
    parser.add_argument("--resolution", default=format_resolution(DEFAULT_RESOLUTION), metavar="WxH",
                        help="working resolution of the maps, or 'native' (default: %(default)s)")
    parser.add_argument("--scenes", nargs="+", default=None, help="scene names (default: every lifted scene)")
    parser.add_argument("--overwrite", action="store_true", help="recompute maps already in the cache")
    parser.add_argument("--refresh", action="store_true", help="recompute maps whose image changed since")
    add_executor_arguments(parser)


def run_cli(args: argparse.Namespace) -> int:
    conf = parse_options(args.depth_conf, "--depth-conf")
    res = parse_resolution(args.resolution)
    scenes = None if not args.scenes else [s for a in args.scenes for s in a.split(",") if s]
    with executor_from_args(args) as ex:
        cache = main(args.root, args.lifted, args.out, provider=args.depth, provider_conf=conf or None,
                     resolution=res, scenes=scenes, overwrite=args.overwrite, refresh=args.refresh, executor=ex)
    print(cache)
    return 0

