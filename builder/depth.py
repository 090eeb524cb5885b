"""Stage: metric depth + normal maps for every inlier image of the lifted scenes (paper §3.2).

    rubik depth --root data/world --lifted work/lift --provider truth --out work/depth

writes one cache folder per provider configuration, `out/<provider key>/`:

    config.json          provider, its output-defining configuration, resolution, format
    maps/<filename>.npz  per image: depth (float16 H×W, metres, NaN = unknown),
                         normals (float16 H×W×3), K (float64 3×3 at the working resolution)
    index.parquet        filename, scene, channel, working size, K, map path, normals_source
                         (written at the end)

Storage: float16 keeps 11 significant bits, i.e. a worst relative error of
2⁻¹¹ ≈ 0.049 % on depth (100× below the 5 % co-visibility tolerance) and
< 0.06° on normals (renormalised on load). Depths beyond float16's range
(65 504 m) are stored as unknown. Files are written atomically (temporary file +
rename), so an interrupted run resumes where it stopped: maps already on disk are
not recomputed.
"""
from __future__ import annotations

import argparse
import io
import json
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rubik_dataset.caching import write_bytes_atomic, write_parquet_atomic
from rubik_dataset.errors import InputDataError, RubikError

from .depth_providers import (PRESETS, DepthPrediction, ImageRequest, make_provider, provider_key,
                              provider_names)

FORMAT_VERSION = "1"
DEFAULT_RESOLUTION = (400, 225)
CONFIG_FILE = "config.json"
INDEX_FILE = "index.parquet"
MAPS_DIR = "maps"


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


def save_record(path: Path, depth: np.ndarray, normals: np.ndarray, K: np.ndarray, normals_source: str = "") -> None:
    """Atomic write of one map file (a crash never leaves a truncated file behind)."""
    depth = np.asarray(depth, dtype=np.float32)
    with np.errstate(over="ignore"):
        d16 = depth.astype(np.float16)
    d16[~np.isfinite(d16) | ~(d16 > 0)] = np.nan
    buf = io.BytesIO()
    np.savez_compressed(buf, depth=d16, normals=np.asarray(normals, dtype=np.float16),
                        K=np.asarray(K, dtype=np.float64), normals_source=np.str_(normals_source))
    path.parent.mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(path, buf.getvalue())


def load_depth(cache_dir: str | Path, filename: str) -> DepthRecord:
    """The cached depth, normals and working-resolution K of image `filename`."""
    path = map_path(cache_dir, filename)
    if not path.exists():
        raise RubikError(f"no depth map for image {filename} in {cache_dir}: run `rubik depth` for this provider "
                         "(only inlier images of non-rejected lifted scenes have maps)")
    try:
        with np.load(path) as z:
            depth = z["depth"].astype(np.float32)
            normals = z["normals"].astype(np.float32)
            K = z["K"].astype(np.float64)
            source = str(z["normals_source"]) if "normals_source" in z.files else ""
    except (OSError, ValueError, KeyError) as e:
        raise InputDataError(f"depth map {path} of image {filename} is unreadable ({e}): delete it and rerun "
                             "`rubik depth` to recompute it") from e
    normals /= np.maximum(np.linalg.norm(normals, axis=-1, keepdims=True), 1e-12)
    return DepthRecord(filename, depth, normals, K, source)


def read_config(cache_dir: str | Path) -> dict:
    path = Path(cache_dir) / CONFIG_FILE
    if not path.exists():
        raise RubikError(f"{path} not found: {cache_dir} is not a depth cache written by `rubik depth`")
    return json.loads(path.read_text())


# --------------------------------------------------------------------------- inputs
@dataclass(frozen=True)
class _Item:
    scene: str
    channel: str
    request: ImageRequest


def lifted_images(root: str | Path, lifted_dir: str | Path, scenes=None) -> list[_Item]:
    """Inlier images of the non-rejected lifted scenes (all scenes with a stats.json by default)."""
    from .lift import load_lifted

    lifted_dir = Path(lifted_dir)
    available = sorted(p.parent.name for p in lifted_dir.glob("*/stats.json"))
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
            if not im.inlier:
                continue
            req = ImageRequest(filename=im.filename, root=Path(root), size=(int(im.width), int(im.height)),
                               K=np.asarray(im.K, dtype=np.float64))
            items.append(_Item(scene, getattr(im, "channel", ""), req))
    return items


def _batches(items: list[_Item], batch_size: int):
    """Same-size images together (a network batch needs one size), in input order."""
    by_size: dict[tuple[int, int], list[_Item]] = defaultdict(list)
    for it in items:
        by_size[tuple(it.request.size)].append(it)
    for group in by_size.values():
        for i in range(0, len(group), max(1, batch_size)):
            yield group[i:i + batch_size]


def parse_resolution(text) -> tuple[int, int] | None:
    """'400x225' -> (400, 225); 'native' / None -> None (each image's own size)."""
    if text is None or (isinstance(text, str) and text.lower() == "native"):
        return None
    if isinstance(text, str):
        try:
            w, h = (int(v) for v in text.lower().split("x"))
        except ValueError:
            raise ValueError(f"--resolution must look like 400x225 (W x H) or 'native', got {text!r}") from None
    else:
        w, h = (int(v) for v in text)
    if w <= 0 or h <= 0:
        raise ValueError(f"resolution must be positive, got {w}x{h}")
    return w, h


# --------------------------------------------------------------------------- stage
def main(root, lifted_dir, out_dir, provider: str = "truth", provider_conf: dict | None = None,
         resolution=DEFAULT_RESOLUTION, scenes=None, overwrite: bool = False, progress: bool = True,
         images: list[str] | None = None) -> Path:
    """Compute (or complete) the depth cache of `provider` and return its folder `out_dir/<provider key>/`.

    `resolution` = (W, H) of the maps (None: each image's own size); K is
    rescaled per SPEC §1. Images: inlier images of non-rejected lifted scenes.
    Maps already present are kept (resume) unless `overwrite`. `images` restricts
    the run to those filenames (debugging, partial rebuilds).
    """
    from tqdm.auto import tqdm

    resolution = parse_resolution(resolution)
    prov = make_provider(provider, provider_conf, root)
    key = provider_key(prov, resolution, FORMAT_VERSION)
    cache = Path(out_dir) / key
    cache.mkdir(parents=True, exist_ok=True)
    config = {"provider": prov.name, "requested": provider, "conf": prov.key_conf(),
              "resolution": None if resolution is None else list(resolution), "format": FORMAT_VERSION,
              "key": key, "storage": "npz: depth float16 (NaN unknown), normals float16, K float64"}
    (cache / CONFIG_FILE).write_text(json.dumps(config, indent=2, sort_keys=True, default=str))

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
    todo = [it for it in items if overwrite or not map_path(cache, it.request.filename).exists()]
    with tqdm(total=len(items), initial=len(items) - len(todo), desc=f"depth {key}", unit="img",
              disable=not progress) as bar:
        for batch in _batches(todo, prov.batch_size):
            preds: list[DepthPrediction] = prov.predict([it.request for it in batch], resolution)
            for it, p in zip(batch, preds):
                save_record(map_path(cache, it.request.filename), p.depth.numpy(), p.normals.numpy(), p.K,
                            p.normals_source)
            bar.update(len(batch))
    _write_index(cache, items, resolution)
    return cache


def _write_index(cache: Path, items: list[_Item], resolution) -> None:
    import pyarrow as pa

    from .depth_providers import working_intrinsics

    rows = defaultdict(list)
    for it in items:
        r = it.request
        w, h = r.size if resolution is None else resolution
        rows["filename"].append(r.filename)
        rows["scene"].append(it.scene)
        rows["channel"].append(it.channel)
        rows["width"].append(int(w))
        rows["height"].append(int(h))
        rows["K"].append(working_intrinsics(r.K, r.size, resolution).tolist())
        path = map_path(cache, r.filename)
        rows["path"].append(str(path.relative_to(cache)))
        with np.load(path) as z:  # lazy: reads only this small member
            rows["normals_source"].append(str(z["normals_source"]) if "normals_source" in z.files else "")
    write_parquet_atomic(pa.table(dict(rows)), cache / INDEX_FILE)


# --------------------------------------------------------------------------- CLI
def _parse_conf(text: str | None) -> dict | None:
    if not text:
        return None
    src = Path(text[1:]).read_text() if text.startswith("@") else text
    try:
        conf = json.loads(src)
    except json.JSONDecodeError as e:
        raise ValueError(f"--provider-conf is not valid JSON ({e}): {text!r}") from None
    if not isinstance(conf, dict):
        raise ValueError(f"--provider-conf must be a JSON object, got {text!r}")
    return conf


def configure_cli(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Compute metric depth and normal maps for every inlier image of the lifted scenes, cached per "
        "provider configuration in OUT/<provider key>/ (resumable).")
    parser.epilog = (
        "examples:\n"
        "  rubik depth --root data/world --lifted work/lift --provider truth --out work/depth\n"
        "  rubik depth --root data/world --lifted work/lift --provider truth --out work/depth \\\n"
        "      --provider-conf '{\"scale_std\": 0.05, \"smooth_std\": 0.05, \"edge_blur_px\": 2}'\n"
        "  rubik depth --root /data/nuscenes --lifted work/lift --provider paper --out work/depth \\\n"
        "      --resolution 400x225\n"
        "  rubik depth ... --provider depth-anything-v2 \\\n"
        "      --provider-conf '{\"model\": \"/models/dav2-metric-outdoor\"}'\n\n"
        f"providers: {', '.join(provider_names())} ('paper' = composite of UniDepth depth and Depth "
        "Anything V2 normals aligned to it: " + json.dumps(PRESETS["paper"][1]) + ")")
    parser.add_argument("--root", required=True, type=Path, help="nuScenes tree (or embedded world) root")
    parser.add_argument("--lifted", required=True, type=Path, help="output folder of `rubik lift`")
    parser.add_argument("--out", required=True, type=Path, help="depth cache root; maps go to OUT/<provider key>/")
    parser.add_argument("--provider", default="truth", choices=provider_names(), help="depth provider (default: truth)")
    parser.add_argument("--provider-conf", default=None, metavar="JSON",
                        help="provider options as a JSON object, or @file.json")
    parser.add_argument("--resolution", default="x".join(map(str, DEFAULT_RESOLUTION)), metavar="WxH",
                        help="working resolution of the maps, or 'native' (default: %(default)s)")
    parser.add_argument("--scenes", default=None, help="comma-separated scene names (default: every lifted scene)")
    parser.add_argument("--overwrite", action="store_true", help="recompute maps already in the cache")


def run_cli(args: argparse.Namespace) -> int:
    try:
        conf = _parse_conf(args.provider_conf)
        res = parse_resolution(args.resolution)
    except (ValueError, OSError) as e:
        raise RubikError(str(e)) from e
    scenes = None if not args.scenes else [s for s in args.scenes.split(",") if s]
    try:
        cache = main(args.root, args.lifted, args.out, provider=args.provider, provider_conf=conf, resolution=res,
                     scenes=scenes, overwrite=args.overwrite)
    except ValueError as e:  # configuration errors (unknown option, bad value) -> one-line message
        if isinstance(e, RubikError):
            raise
        raise RubikError(str(e)) from e
    print(cache)
    return 0


if __name__ == "__main__":
    from rubik_dataset.cli import run_module

    run_module(__name__)
