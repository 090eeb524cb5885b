"""The authors' released pair list (`rubik.json`): import it as a release, export a release to it.

    rubik import-official rubik.json --root /data/nuscenes --out releases/rubik-official
    rubik import-official rubik.json --root /data/nuscenes --out releases/rubik-official --depth unidepths/
    rubik export-official releases/rubik-synth rubik.json

The authors' format (https://github.com/thibautloiseau/RUBIK):

    {box: {scene: {"('img1.jpg', 'img2.jpg')": {"K1": 3×3, "K2": 3×3, "rel_pose": 4×4}}}}

Keys of the third level are the Python repr of a tuple of two image file names;
images live under `sweeps/<CHANNEL>/<name>` of the nuScenes root, the channel being
the second `__`-separated field of the name (the third is the timestamp in µs).
`rel_pose` is `cam2_from_cam1` (x2 = R x1 + t, metres, SPEC §1).

Import needs the images (for their size), K and rel_pose. Criteria, bins and
co-visibility maps need depth: pass `depth=` a `rubik depth` cache folder, a folder
of per-image `<name>.npy` metric depth maps (the authors' `unidepths/`), or a depth
provider name (computed and cached in `work_dir`). Without depth they are null. The
box key of the file is kept: integer keys are box ids (the paper's level numbers),
keys holding three integers are (overlap_bin, scale_bin, angle_bin) triples; the
original key strings are recorded in the manifest so that export writes them back.
Absolute poses are not part of the file and stay null.
"""
from __future__ import annotations

import argparse
import ast
import hashlib
import json
import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from .. import __version__, schema
from ..caching import write_text_atomic
from ..errors import InputDataError

DEFAULT_RESOLUTION = (400, 225)  # the builder's default working resolution (builder/depth.py)
SOURCE_DIRS = ("sweeps", "samples")  # the authors' images are sweeps; keyframes live in samples/


@dataclass(frozen=True)
class OfficialPair:
    box_key: str
    scene: str
    key: str
    name1: str
    name2: str
    K1: np.ndarray
    K2: np.ndarray
    rel_pose: np.ndarray

    @property
    def where(self) -> str:
        return f"box {self.box_key!r} / scene {self.scene!r} / pair {self.key!r}"


# --------------------------------------------------------------------------- parsing
def _no_duplicates(pairs):
    keys = [k for k, _ in pairs]
    dup = sorted({k for k in keys if keys.count(k) > 1})
    if dup:
        raise InputDataError(f"duplicate key(s) {dup[:3]} in one JSON object: the file is ambiguous")
    return dict(pairs)


def read_official(json_path) -> dict:
    path = Path(json_path)
    try:
        return json.loads(path.read_text(), object_pairs_hook=_no_duplicates)
    except FileNotFoundError:
        raise InputDataError(f"{path} not found: pass the authors' rubik.json") from None
    except json.JSONDecodeError as e:
        raise InputDataError(f"{path}: not valid JSON ({e})") from None
    except InputDataError as e:
        raise InputDataError(f"{path}: {e}") from None


def parse_pair_key(key: str, where: str) -> tuple[str, str]:
    """"('a.jpg', 'b.jpg')" -> ("a.jpg", "b.jpg"). Literal parsing only (never eval)."""
    try:
        value = ast.literal_eval(key)
    except (ValueError, SyntaxError):
        value = None
    if not (isinstance(value, tuple) and len(value) == 2 and all(isinstance(v, str) and v for v in value)):
        raise InputDataError(f"{where}: key {key!r} is not a pair of image names; expected the repr of a "
                             "2-tuple like \"('n008-...__CAM_FRONT__1533151603512404.jpg', '...jpg')\"")
    return value


def channel_of(name: str, where: str) -> str:
    parts = Path(name).name.split("__")
    if len(parts) < 3 or not parts[1]:
        raise InputDataError(f"{where}: image name {name!r} does not follow nuScenes' <log>__<CHANNEL>__<timestamp>.jpg")
    return parts[1]


def timestamp_of(name: str) -> int | None:
    stem = Path(name).stem.split("__")
    return int(stem[2]) if len(stem) >= 3 and stem[2].isdigit() else None


def _matrix(value, n: int, what: str, where: str) -> np.ndarray:
    try:
        m = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        m = None
    if m is None or m.shape != (n, n):
        shape = None if m is None else m.shape
        raise InputDataError(f"{where}: {what} must be a {n}×{n} matrix (nested lists), got "
                             f"{'non-numeric data' if m is None else f'shape {shape}'}")
    return m


def parse_official(data, source: str = "rubik.json") -> list[OfficialPair]:
    """Validate the nesting and every entry; returns the pairs in file order."""
    from ..geometry import check_intrinsics, check_rigid

    if not isinstance(data, dict) or not data:
        raise InputDataError(f"{source}: expected a non-empty JSON object {{box: {{scene: {{pair: entry}}}}}}, "
                             f"got {type(data).__name__}")
    out = []
    for box_key, scenes in data.items():
        if not isinstance(scenes, dict):
            raise InputDataError(f"{source}: box {box_key!r} must map scene names to pairs (wrong nesting: "
                                 f"got a {type(scenes).__name__}); expected {{box: {{scene: {{pair: entry}}}}}}")
        for scene, pairs in scenes.items():
            if not isinstance(pairs, dict):
                raise InputDataError(f"{source}: box {box_key!r} / scene {scene!r} must map pair keys to entries "
                                     f"(wrong nesting: got a {type(pairs).__name__})")
            for key, entry in pairs.items():
                where = f"{source}: box {box_key!r} / scene {scene!r} / pair {key!r}"
                name1, name2 = parse_pair_key(key, where)
                if not isinstance(entry, dict) or not {"K1", "K2", "rel_pose"} <= set(entry):
                    got = sorted(entry) if isinstance(entry, dict) else type(entry).__name__
                    raise InputDataError(f"{where}: expected an object with K1, K2, rel_pose (wrong nesting?), got {got}")
                K1 = _matrix(entry["K1"], 3, "K1", where)
                K2 = _matrix(entry["K2"], 3, "K2", where)
                T = _matrix(entry["rel_pose"], 4, "rel_pose", where)
                for name, m, check in (("K1", K1, check_intrinsics), ("K2", K2, check_intrinsics),
                                       ("rel_pose", T, check_rigid)):
                    try:
                        check(m, name)
                    except ValueError as e:
                        raise InputDataError(f"{where}: {e}") from None
                for n in (name1, name2):
                    channel_of(n, where)
                out.append(OfficialPair(str(box_key), str(scene), key, name1, name2, K1, K2, T))
    return out


def box_ids(box_keys, boxes) -> dict[str, int]:
    """Box key of the file -> box id of `boxes`: an integer key is the id itself; a key with
    three integers is an (overlap_bin, scale_bin, angle_bin) triple."""
    by_id = {b.id: b for b in boxes}
    by_bins = {b.bins: b.id for b in boxes}
    out = {}
    for key in box_keys:
        k = str(key).strip()
        nums = [int(x) for x in re.findall(r"-?\d+", k)]
        if re.fullmatch(r"[+-]?\d+", k):
            bid = int(k)
            if bid not in by_id:
                raise InputDataError(f"box key {key!r}: box {bid} is not in the box set (ids {sorted(by_id)}); "
                                     "pass --boxes with a boxes.json that defines it")
        elif len(nums) == 3 and tuple(nums) in by_bins:
            bid = by_bins[tuple(nums)]
        else:
            raise InputDataError(f"box key {key!r}: expected a box id (e.g. '7') or an (overlap_bin, scale_bin, "
                                 "angle_bin) triple of the box set (e.g. '(3, 0, 0)')")
        if bid in out.values():
            raise InputDataError(f"box keys {[k2 for k2, v in out.items() if v == bid] + [key]} name the same box {bid}")
        out[key] = bid
    return out


def resolve_image(root: Path, name: str, channel: str, where: str) -> str:
    for d in SOURCE_DIRS:
        rel = f"{d}/{channel}/{name}"
        if (root / rel).is_file():
            return rel
    raise InputDataError(f"{where}: image {name} not found under {root}/sweeps/{channel}/ (nor samples/): "
                         "is --root the nuScenes root holding the images?")


def image_size(path: Path) -> tuple[int, int]:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            return im.size
    except (OSError, UnidentifiedImageError) as e:
        raise InputDataError(f"cannot read image {path}: {e}") from None


# --------------------------------------------------------------------------- depth sources
class DepthSource:
    """Depth + normals + K at the working resolution for an image, from one of:
    a `rubik depth` cache, a folder of `<name>.npy` maps, or a provider (cached)."""

    def __init__(self, spec, root: Path, resolution, work_dir: Path, provider_conf: dict | None = None):
        from . import depth as depth_stage
        from .depth_providers import make_provider, provider_key, provider_names

        self.root, self.resolution = root, depth_stage.parse_resolution(resolution)
        self._prov = None
        path = Path(str(spec))
        if path.is_dir() and (path / depth_stage.CONFIG_FILE).exists():
            self.kind, self.cache, self.label = "cache", path, path.name
        elif path.is_dir():
            self.kind, self.folder, self.label = "npy", path, f"npy:{path.name}"
        elif str(spec) in provider_names():
            self.kind = "provider"
            self._prov = make_provider(str(spec), provider_conf, root)
            key = provider_key(self._prov, self.resolution, depth_stage.FORMAT_VERSION)
            self.cache, self.label = Path(work_dir) / "depth" / key, key
        else:
            raise InputDataError(f"--depth {spec!r}: neither a folder (a `rubik depth` cache or <name>.npy maps) "
                                 f"nor a depth provider ({', '.join(provider_names())})")

    def get(self, filename: str, K: np.ndarray, size: tuple[int, int]):
        """(depth float32 h×w NaN unknown, normals h×w×3, K at that resolution)."""
        from . import depth as depth_stage

        if self.kind == "cache":
            r = depth_stage.load_depth(self.cache, filename)
            return r.depth, r.normals, r.K
        if self.kind == "provider":
            p = depth_stage.map_path(self.cache, filename)
            if not p.exists():
                from .depth_providers import ImageRequest

                pred = self._prov.predict([ImageRequest(filename, self.root, tuple(size), K)], self.resolution)[0]
                depth_stage.save_record(p, pred.depth.numpy(), pred.normals.numpy(), pred.K)
            r = depth_stage.load_depth(self.cache, filename)
            return r.depth, r.normals, r.K
        return self._from_npy(filename, K, size)

    def _from_npy(self, filename: str, K: np.ndarray, size: tuple[int, int]):
        import torch

        from ..geometry import normals_from_depth
        from .depth_providers import complete_normals, resize_depth, working_intrinsics

        p = self.folder / (Path(filename).stem + ".npy")
        if not p.exists():
            raise InputDataError(f"no depth map {p} for image {filename} (expected <name>.npy, as the authors' "
                                 "scripts/extract_depths.py writes)")
        d = np.load(p, allow_pickle=False).astype(np.float32)
        if d.ndim != 2:
            raise InputDataError(f"{p}: expected an H×W depth map, got shape {d.shape}")
        Kd = working_intrinsics(K, size, (d.shape[1], d.shape[0]))  # the map may differ from the image size
        res = self.resolution or (d.shape[1], d.shape[0])
        D = resize_depth(torch.from_numpy(d), res)
        Kw = working_intrinsics(Kd, (d.shape[1], d.shape[0]), res)
        N = complete_normals(normals_from_depth(D, Kw), Kw)
        return D.numpy(), N.numpy(), Kw


# --------------------------------------------------------------------------- import
def _criteria(pairs: list, images: dict, src: DepthSource, tau: float, eps_deg: float,
              batch_size: int, progress: bool) -> tuple[dict, dict]:
    """Criteria and PNG label maps of every pair (batched through the core), and the
    per-image maps used (for the release's depth config)."""
    import torch
    from tqdm import tqdm

    from ..covisibility import pair_criteria

    n = len(pairs)
    out = {k: np.full(n, np.nan) for k in ("overlap_pct", "scale_ratio", "viewpoint_deg")}
    out["labels1"], out["labels2"] = [None] * n, [None] * n
    out["label_size"] = [None] * n
    maps: dict[str, tuple] = {}

    def get(rel):
        if rel not in maps:
            im = images[rel]
            maps[rel] = src.get(rel, im["K"], im["size"])
        return maps[rel]

    with tqdm(total=n, desc="co-visibility", unit="pair", disable=not progress) as bar:
        for a in range(0, n, batch_size):
            chunk = list(range(a, min(n, a + batch_size)))
            # one pair_criteria call per group of pairs whose map sizes agree
            groups: dict[tuple, list[int]] = {}
            for k in chunk:
                m1, m2 = get(pairs[k].image1), get(pairs[k].image2)
                groups.setdefault((m1[0].shape, m2[0].shape), []).append(k)
            for ks in groups.values():
                m1 = [get(pairs[k].image1) for k in ks]
                m2 = [get(pairs[k].image2) for k in ks]
                st = lambda ms, j: torch.from_numpy(np.stack([m[j] for m in ms]))  # noqa: E731
                c = pair_criteria(st(m1, 0), st(m2, 0), st(m1, 2), st(m2, 2),
                                  torch.from_numpy(np.stack([pairs[k].rel_pose for k in ks])),
                                  normals1=st(m1, 1), normals2=st(m2, 1), tau=tau, eps_deg=eps_deg)
                for j, k in enumerate(ks):
                    for name in ("overlap_pct", "scale_ratio", "viewpoint_deg"):
                        out[name][k] = float(getattr(c, name)[j])
                    l1 = np.asarray(c.labels1[j].cpu().numpy(), np.uint8)
                    l2 = np.asarray(c.labels2[j].cpu().numpy(), np.uint8)
                    out["labels1"][k], out["labels2"][k] = schema.encode_labels_png(l1), schema.encode_labels_png(l2)
                    out["label_size"][k] = (l1.shape[1], l1.shape[0])
            bar.update(len(chunk))
    return out, maps


@dataclass(frozen=True)
class _ResolvedPair:
    p: OfficialPair
    box: int
    image1: str
    image2: str
    pair_id: str

    @property
    def rel_pose(self):
        return self.p.rel_pose


def import_official(json_path, root, out, depth=None, *, split: str = "test", version: str = "1.0.0-official",
                    boxes: str = "paper", resolution=DEFAULT_RESOLUTION, provider_conf: dict | None = None,
                    tau: float = 0.05, eps_deg: float = 5.0, batch_size: int = 8, work_dir=None,
                    progress: bool = True) -> Path:
    """Build a release at `out` from the authors' `json_path` and the nuScenes images under `root`.

    depth: None (criteria and label maps null), a `rubik depth` cache folder, a folder of
    `<image name>.npy` metric depth maps, or a depth provider name (cached in `work_dir`).
    Returns `out`."""
    from ..boxes import boxes_to_json
    from . import card, release
    from .build import _load_boxes

    json_path, root, out = Path(json_path), Path(root), Path(out)
    if not root.is_dir():
        raise InputDataError(f"--root {root} is not a folder: pass the nuScenes root")
    raw = json_path.read_bytes() if json_path.is_file() else None
    pairs = parse_official(read_official(json_path), json_path.name)
    box_set = _load_boxes(boxes)
    by_id = {b.id: b for b in box_set}
    key_to_box = box_ids(list(dict.fromkeys(p.box_key for p in pairs)), box_set)

    # resolve images, check that an image has one K, that a pair occurs once
    images: dict[str, dict] = {}
    resolved, seen = [], {}
    for p in pairs:
        rels = []
        for name, K in ((p.name1, p.K1), (p.name2, p.K2)):
            rel = resolve_image(root, name, channel_of(name, p.where), p.where)
            if rel not in images:
                images[rel] = {"K": K, "size": image_size(root / rel), "scene": p.scene,
                               "channel": channel_of(name, p.where), "timestamp": timestamp_of(name)}
            elif not np.allclose(images[rel]["K"], K, rtol=1e-9, atol=1e-9):
                raise InputDataError(f"{json_path.name}: {p.where}: image {name} has intrinsics that differ from "
                                     "another pair's for the same image")
            rels.append(rel)
        pid = schema.make_pair_id(*rels)
        if pid in seen:
            raise InputDataError(f"{json_path.name}: pair ({p.name1}, {p.name2}) occurs twice: {seen[pid]} and {p.where}")
        seen[pid] = p.where
        resolved.append(_ResolvedPair(p, key_to_box[p.box_key], rels[0], rels[1], pid))

    crit, maps, label = None, {}, None
    if depth is not None:
        work = Path(work_dir) if work_dir is not None else out.with_name(out.name + ".work")
        src = DepthSource(depth, root, resolution, work, provider_conf)
        label = src.label
        crit, maps = _criteria(resolved, images, src, tau, eps_deg, max(1, batch_size), progress)

    # rows, sorted like the builder's: (box, pair_id)
    order = sorted(range(len(resolved)), key=lambda k: (resolved[k].box, resolved[k].pair_id))
    cols = {c.name: [] for c in schema.PAIR_COLUMNS}
    n_outside = 0
    for k in order:
        r = resolved[k]
        b = by_id[r.box]
        i1, i2 = images[r.image1], images[r.image2]
        for s, rel, im, K in (("1", r.image1, i1, r.p.K1), ("2", r.image2, i2, r.p.K2)):
            cols[f"image{s}"].append(rel)
            cols[f"channel{s}"].append(im["channel"])
            cols[f"timestamp{s}"].append(im["timestamp"])
            cols[f"width{s}"].append(int(im["size"][0]))
            cols[f"height{s}"].append(int(im["size"][1]))
            cols[f"K{s}"].append(K.tolist())
            cols[f"cam{s}_from_world"].append(None)
        cols["pair_id"].append(r.pair_id)
        cols["split"].append(split)
        cols["scene"].append(r.p.scene)
        cols["cam2_from_cam1"].append(r.rel_pose.tolist())
        cols["box"].append(r.box)
        cols["overlap_bin"].append(b.overlap_bin)
        cols["scale_bin"].append(b.scale_bin)
        cols["angle_bin"].append(b.angle_bin)
        if crit is None:
            for name in ("overlap_pct", "scale_ratio", "viewpoint_deg", "covis1", "covis2", "label_width",
                         "label_height"):
                cols[name].append(None)
            continue
        for name in ("overlap_pct", "scale_ratio", "viewpoint_deg"):
            v = crit[name][k]
            cols[name].append(float(v) if np.isfinite(v) else None)
        cols["covis1"].append(crit["labels1"][k])
        cols["covis2"].append(crit["labels2"][k])
        cols["label_width"].append(crit["label_size"][k][0])
        cols["label_height"].append(crit["label_size"][k][1])
        n_outside += int(not _in_box(b, crit["overlap_pct"][k], crit["scale_ratio"][k], crit["viewpoint_deg"][k]))
    pairs_t = pa.table(cols, schema=schema.arrow_schema(schema.PAIRS_CONFIG))

    used = sorted(images)
    img_cols = {c.name: [] for c in schema.IMAGE_COLUMNS}
    dep_cols = {c.name: [] for c in schema.DEPTH_COLUMNS}
    for rel in used:
        im = images[rel]
        for name, v in (("image", rel), ("scene", im["scene"]), ("channel", im["channel"]),
                        ("timestamp", im["timestamp"]), ("width", int(im["size"][0])), ("height", int(im["size"][1])),
                        ("K", im["K"].tolist()), ("cam_from_world", None), ("lift_residual_m", None)):
            img_cols[name].append(v)
        if rel in maps:
            d, _, Kw = maps[rel]
            for name, v in (("image", rel), ("depth", schema.encode_depth(d)), ("depth_width", d.shape[1]),
                            ("depth_height", d.shape[0]), ("K_depth", np.asarray(Kw).tolist()), ("provider", label)):
                dep_cols[name].append(v)

    stage = release.prepare_out(out)
    release.write_sharded(pairs_t, stage / "data" / schema.PAIRS_CONFIG, split, release.PAIRS_PER_SHARD)
    release.write_sharded(pa.table(img_cols, schema=schema.arrow_schema(schema.IMAGES_CONFIG)),
                          stage / "data" / schema.IMAGES_CONFIG, split, release.IMAGES_PER_SHARD)
    release.write_sharded(pa.table(dep_cols, schema=schema.arrow_schema(schema.DEPTH_CONFIG)),
                          stage / "data" / schema.DEPTH_CONFIG, split, release.DEPTH_PER_SHARD)
    counts = {schema.PAIRS_CONFIG: pairs_t.num_rows, schema.IMAGES_CONFIG: len(used),
              schema.DEPTH_CONFIG: len(dep_cols["image"])}
    n_per_box = {bid: 0 for bid in key_to_box.values()}
    for r in resolved:
        n_per_box[r.box] += 1
    used_boxes = [by_id[bid] for bid in sorted(n_per_box)]
    box_counts = [{"box": bid, "requested": n, "available": n, "sampled": n, "shortfall": 0, "in_release": n}
                  for bid, n in sorted(n_per_box.items())]
    release.write_json(stage / schema.BOXES_FILE, {"boxes": boxes_to_json(used_boxes), "counts": box_counts,
                                                   "pairs_per_box": None, "seed": None})
    scenes = list(dict.fromkeys(p.scene for p in pairs))
    config = {"importer": "official", "json": json_path.name, "depth": label, "resolution":
              list(maps[next(iter(maps))][0].shape[::-1]) if maps else None, "boxes": boxes, "tau": tau,
              "eps_deg": eps_deg, "pairs_per_box": None, "seed": None}
    stats = {"n_pairs_total": len(pairs), "n_candidates": len(pairs), "n_eligible": len(pairs)}
    (stage / schema.CARD_FILE).write_text(card.render_card(split=split, counts=counts, version=version,
                                                           boxes=used_boxes, box_counts=box_counts, scenes=scenes,
                                                           config=config, stats=stats))
    manifest = {
        "name": "RUBIK",
        "release_version": version,
        "format_version": schema.RELEASE_FORMAT_VERSION,
        "builder_version": __version__,
        "source": {"dataset": "nuScenes", "root": str(root.resolve()), "official_json": str(json_path.resolve()),
                   "official_sha256": hashlib.sha256(raw).hexdigest() if raw is not None else None,
                   "box_keys": {str(bid): key for key, bid in key_to_box.items()}},
        "split": split,
        "scenes": scenes,
        "config": config,
        "counts": {**counts, "criteria_outside_their_box": n_outside if crit is not None else None},
        "boxes": box_counts,
        "build": {"created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "python": sys.version.split()[0]},
        "files": release.file_checksums(stage),
    }
    release.write_json(stage / schema.MANIFEST_FILE, manifest)
    out = release.finalize(stage, out)
    if progress:
        extra = "" if crit is None else f"; {n_outside} pair(s) whose computed criteria fall outside their box"
        print(f"rubik import-official: {len(pairs)} pairs in {len(used_boxes)} boxes, {len(scenes)} scenes"
              f"{extra} -> {out}", file=sys.stderr)
    return out


def _in_box(box, overlap, scale, angle) -> bool:
    from ..boxes import assign_bins

    bins = assign_bins(overlap, scale, angle)
    got = tuple(None if np.ma.getmaskarray(b).item() else int(b) for b in bins)
    return got == box.bins


# --------------------------------------------------------------------------- export
def export_official(release_dir, out_json, split: str | None = None, indent: int | None = None) -> Path:
    """Write the pairs of a release as the authors' rubik.json (`{box: {scene: {pair: ...}}}`).

    Box keys: the original keys for a release made by `import_official`, else the box id."""
    from ..loaders.hf import matrices_from_arrow, read_pairs
    from ..loaders.verify import ensure_release

    release_dir, out_json = Path(release_dir), Path(out_json)
    manifest = ensure_release(release_dir)
    keys = (manifest.get("source") or {}).get("box_keys") or {}
    t = read_pairs(release_dir, split, columns=["box", "scene", "image1", "image2", "K1", "K2", "cam2_from_cam1"],
                   verify="off")
    K1 = matrices_from_arrow(t.column("K1")).reshape(-1, 3, 3)
    K2 = matrices_from_arrow(t.column("K2")).reshape(-1, 3, 3)
    T = matrices_from_arrow(t.column("cam2_from_cam1")).reshape(-1, 4, 4)
    out: dict = {}
    for k, (box, scene, a, b) in enumerate(zip(t.column("box").to_pylist(), t.column("scene").to_pylist(),
                                              t.column("image1").to_pylist(), t.column("image2").to_pylist())):
        key = str((Path(a).name, Path(b).name))
        entry = {"K1": K1[k].tolist(), "K2": K2[k].tolist(), "rel_pose": T[k].tolist()}
        out.setdefault(keys.get(str(box), str(box)), {}).setdefault(scene, {})[key] = entry
    out_json.parent.mkdir(parents=True, exist_ok=True)
    return write_text_atomic(out_json, json.dumps(out, indent=indent))


# --------------------------------------------------------------------------- CLI
def configure_import_cli(parser: argparse.ArgumentParser) -> None:
    parser.description = (parser.description or "") + (
        "\n\nThe file is {box: {scene: {\"('img1.jpg', 'img2.jpg')\": {K1, K2, rel_pose}}}} (the authors'\n"
        "release); images are looked up under ROOT/sweeps/<CHANNEL>/. Without --depth the criteria\n"
        "and co-visibility maps are null."
        "\n\nexamples:\n  rubik import-official rubik.json --root /data/nuscenes --out releases/rubik-official"
        "\n  rubik import-official rubik.json --root /data/nuscenes --out releases/rubik-official --depth unidepths/")
    parser.add_argument("json", type=Path, help="the authors' rubik.json")
    parser.add_argument("--root", type=Path, required=True, help="nuScenes root (holds sweeps/ and samples/)")
    parser.add_argument("--out", type=Path, required=True, help="release folder to write")
    parser.add_argument("--depth", default=None,
                        help="depth for criteria and maps: a `rubik depth` cache, a folder of <name>.npy metric "
                             "depth maps, or a provider name (e.g. paper, truth)")
    parser.add_argument("--resolution", default="400x225", help="working resolution WxH of depth and maps "
                        "(default 400x225; 'native' keeps each map's size)")
    parser.add_argument("--split", default="test", help="split name of the release (default test)")
    parser.add_argument("--version", default="1.0.0-official", help="release version")
    parser.add_argument("--boxes", default="paper", help="box set: 'paper' or a boxes.json (default paper)")
    parser.add_argument("--work-dir", type=Path, default=None, help="cache for provider depth (default OUT.work)")
    parser.add_argument("--batch-size", type=int, default=8, help="pairs per co-visibility call")


def run_import_cli(args: argparse.Namespace) -> int:
    from .depth import parse_resolution

    import_official(args.json, args.root, args.out, depth=args.depth, split=args.split, version=args.version,
                    boxes=args.boxes, resolution=parse_resolution(args.resolution), batch_size=args.batch_size,
                    work_dir=args.work_dir)
    return 0


def configure_export_cli(parser: argparse.ArgumentParser) -> None:
    parser.description = (parser.description or "") + (
        "\n\nWrites {box: {scene: {\"('img1.jpg', 'img2.jpg')\": {K1, K2, rel_pose}}}}, the format of the "
        "authors' eval.py.\n\nexample:\n  rubik export-official releases/rubik-synth rubik.json")
    parser.add_argument("release", type=Path, help="release folder")
    parser.add_argument("out", type=Path, help="JSON file to write")
    parser.add_argument("--split", default=None, help="only this split (default: all)")
    parser.add_argument("--indent", type=int, default=None, help="pretty-print with this indent")


def run_export_cli(args: argparse.Namespace) -> int:
    p = export_official(args.release, args.out, split=args.split, indent=args.indent)
    print(f"wrote {p}")
    return 0


if __name__ == "__main__":
    from rubik_dataset.cli import run_module

    if len(sys.argv) > 1 and sys.argv[1] == "export":
        sys.argv.pop(1)
        run_module(__name__, "configure_export_cli", "run_export_cli")
    else:
        run_module(__name__, "configure_import_cli", "run_import_cli")
