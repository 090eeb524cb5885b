"""Write a release directory: Parquet data files, boxes.json, manifest.json.

Layout (columns: rubik_dataset/schema.py):

    <release>/README.md                       dataset card (card.py)
    <release>/data/pairs/<split>-NNNNN-of-NNNNN.parquet
    <release>/data/images/<split>-NNNNN-of-NNNNN.parquet
    <release>/data/depth/<split>-NNNNN-of-NNNNN.parquet
    <release>/boxes.json                      boxes used, requested/available/sampled per box
    <release>/manifest.json                   versions, config, split, scenes, sha256 of every file

Determinism: the data files depend only on their rows. Rows have a fixed order
(pairs by (box, pair_id), images and depth by path), shards and row groups have
fixed sizes, compression is fixed, and nothing time- or host-dependent is written
into them (the build time lives in manifest.json only). Same pyarrow version,
same inputs and config -> byte-identical files.
"""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .. import schema
from ..errors import RubikError
from ..geometry import relative_pose
from ..schema import sha256_file

PAIRS_PER_SHARD = 5000
IMAGES_PER_SHARD = 50000
DEPTH_PER_SHARD = 500
ROW_GROUP_ROWS = 256
COMPRESSION = "zstd"
COMPRESSION_LEVEL = 6


# --------------------------------------------------------------------------- deterministic Parquet
def write_parquet(table: pa.Table, path: Path, row_group_rows: int = ROW_GROUP_ROWS) -> None:
    """Parquet with fixed row groups and compression, no user metadata beyond the schema."""
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table.replace_schema_metadata(None), path, row_group_size=row_group_rows,
                   compression=COMPRESSION, compression_level=COMPRESSION_LEVEL, write_statistics=True,
                   use_dictionary=True)


def write_sharded(table: pa.Table, folder: Path, split: str, rows_per_shard: int) -> list[Path]:
    n_shards = max(1, -(-table.num_rows // rows_per_shard))
    paths = []
    for k in range(n_shards):
        p = folder / f"{split}-{k:05d}-of-{n_shards:05d}.parquet"
        write_parquet(table.slice(k * rows_per_shard, rows_per_shard), p)
        paths.append(p)
    return paths


# --------------------------------------------------------------------------- tables
def _mats(a: np.ndarray) -> list:
    return np.asarray(a, np.float64).tolist()


def _null_nan(x: np.ndarray) -> list:
    return [None if not np.isfinite(v) else float(v) for v in np.asarray(x, np.float64)]


def pairs_table(rows: dict, scenes: dict, scene_split: dict[str, str]) -> pa.Table:
    """Release rows for the sampled pairs.

    `rows`: column arrays with scene, i, j, pair_id, the criteria, bins, box and
    `labels1`/`labels2` (PNG structs); `scenes`: scene -> pairs.SceneImages;
    `scene_split`: scene -> the value of the `split` column."""
    n = len(rows["pair_id"])
    col = {c.name: [] for c in schema.PAIR_COLUMNS}
    T1, T2 = [], []
    for k in range(n):
        im = scenes[rows["scene"][k]]
        a, b = int(rows["i"][k]), int(rows["j"][k])
        col["image1"].append(im.filenames[a])
        col["image2"].append(im.filenames[b])
        col["channel1"].append(im.channels[a])
        col["channel2"].append(im.channels[b])
        col["timestamp1"].append(int(im.timestamps[a]))
        col["timestamp2"].append(int(im.timestamps[b]))
        col["width1"].append(int(im.widths[a]))
        col["height1"].append(int(im.heights[a]))
        col["width2"].append(int(im.widths[b]))
        col["height2"].append(int(im.heights[b]))
        col["K1"].append(_mats(im.K[a]))
        col["K2"].append(_mats(im.K[b]))
        T1.append(im.cam_from_world[a])
        T2.append(im.cam_from_world[b])
        col["label_width"].append(int(im.work_size[0]))
        col["label_height"].append(int(im.work_size[1]))
    rel = relative_pose(np.asarray(T1).reshape(-1, 4, 4), np.asarray(T2).reshape(-1, 4, 4))
    col["cam1_from_world"] = [_mats(t) for t in T1]
    col["cam2_from_world"] = [_mats(t) for t in T2]
    col["cam2_from_cam1"] = [_mats(t) for t in rel]
    for name in ("pair_id", "scene"):
        col[name] = [str(x) for x in rows[name]]
    col["split"] = [scene_split[s] for s in col["scene"]]
    for name in ("overlap_pct", "scale_ratio", "viewpoint_deg"):
        col[name] = _null_nan(rows[name])
    for name in ("overlap_bin", "scale_bin", "angle_bin", "box"):
        col[name] = [int(x) for x in rows[name]]
    col["covis1"] = list(rows["labels1"])
    col["covis2"] = list(rows["labels2"])
    return pa.table({c: col[c] for c in col}, schema=schema.arrow_schema(schema.PAIRS_CONFIG))


def images_table(used: list[tuple[str, int]], scenes: dict) -> pa.Table:
    """One row per image used by a pair; `used` = sorted (scene, index) list."""
    rows = {c.name: [] for c in schema.IMAGE_COLUMNS}
    for scene, a in used:
        im = scenes[scene]
        rows["image"].append(im.filenames[a])
        rows["scene"].append(scene)
        rows["channel"].append(im.channels[a])
        rows["timestamp"].append(int(im.timestamps[a]))
        rows["width"].append(int(im.widths[a]))
        rows["height"].append(int(im.heights[a]))
        rows["K"].append(_mats(im.K[a]))
        rows["cam_from_world"].append(_mats(im.cam_from_world[a]))
        r = float(im.residual_m[a])
        rows["lift_residual_m"].append(r if np.isfinite(r) else None)
    return pa.table(rows, schema=schema.arrow_schema(schema.IMAGES_CONFIG))


def depth_table(used: list[tuple[str, int]], scenes: dict, depth_cache: Path, provider: str) -> pa.Table:
    from .depth import load_depth

    rows = {c.name: [] for c in schema.DEPTH_COLUMNS}
    for scene, a in used:
        im = scenes[scene]
        rec = load_depth(depth_cache, im.filenames[a])
        h, w = rec.depth.shape
        rows["image"].append(im.filenames[a])
        rows["depth"].append(schema.encode_depth(rec.depth))
        rows["depth_width"].append(int(w))
        rows["depth_height"].append(int(h))
        rows["K_depth"].append(_mats(rec.K))
        rows["provider"].append(provider)
    return pa.table(rows, schema=schema.arrow_schema(schema.DEPTH_CONFIG))


# --------------------------------------------------------------------------- labels of the sampled pairs
def label_sampled(samples: dict, scenes: dict, depth_cache: Path, tau: float, eps_deg: float,
                  batch_size: int = 16, device: str = "cpu", progress: bool = True) -> dict:
    """Recompute co-visibility maps (and criteria) of the sampled pairs with the core.

    The criteria stored in the release are the ones computed here, next to the
    stored maps, so that every row is self-consistent. Returns `samples` with
    `labels1`/`labels2` (PNG structs) and the criteria columns replaced, plus
    the number of pairs whose recomputed box differs from the sampled one."""
    from tqdm import tqdm

    from .dense import SceneMaps

    n = len(samples["pair_id"])
    out = {k: np.array(v, copy=True) for k, v in samples.items()}
    out["labels1"] = np.empty(n, dtype=object)
    out["labels2"] = np.empty(n, dtype=object)
    with tqdm(total=n, desc="labels", unit="pair", disable=not progress) as pbar:
        for scene in sorted(set(samples["scene"].tolist())):
            idx = np.nonzero(samples["scene"] == scene)[0]
            maps = SceneMaps(scenes[scene], depth_cache, device,
                             subset=np.concatenate([samples["i"][idx], samples["j"][idx]]))
            for a in range(0, len(idx), batch_size):
                sel = idx[a:a + batch_size]
                c = maps.criteria(samples["i"][sel], samples["j"][sel], tau, eps_deg, labels=True)
                for key in ("overlap_pct", "scale_ratio", "viewpoint_deg"):
                    out[key][sel] = c[key]
                for k, s in enumerate(sel):
                    out["labels1"][s] = schema.encode_labels_png(c["labels1"][k])
                    out["labels2"][s] = schema.encode_labels_png(c["labels2"][k])
                pbar.update(len(sel))
    return out


def rebin(rows: dict, boxes) -> int:
    """Recompute bins/box from the (recomputed) criteria in place; returns how many boxes changed."""
    from .sample import box_criteria

    crit = box_criteria(rows["overlap_pct"], rows["scale_ratio"], rows["viewpoint_deg"], boxes)
    changed = int((crit["box"] != rows["box"]).sum())
    if not crit["eligible"].all():
        bad = [str(p) for p in np.asarray(rows["pair_id"])[~crit["eligible"]][:5]]
        raise RubikError(f"pairs {bad} left every box when their co-visibility was recomputed for the release; "
                         "the dense stage and the release disagree (a changed depth cache?): delete the work "
                         "directory's dense/ folder and rebuild")
    for k in ("overlap_bin", "scale_bin", "angle_bin", "box"):
        rows[k] = crit[k]
    return changed


# --------------------------------------------------------------------------- the release directory
def prepare_out(out: Path) -> Path:
    """A fresh staging folder next to `out` (the release is moved in place at the end)."""
    out = Path(out)
    if out.exists() and any(out.iterdir()) and not (out / schema.MANIFEST_FILE).exists():
        raise RubikError(f"{out} exists, is not empty and is not a RUBIK release (no {schema.MANIFEST_FILE}): "
                         "choose another --out or empty it")
    stage = out.with_name(out.name + ".partial")
    if stage.exists():
        shutil.rmtree(stage)
    stage.mkdir(parents=True)
    return stage


def finalize(stage: Path, out: Path) -> Path:
    out = Path(out)
    if out.exists():
        shutil.rmtree(out)
    os.replace(stage, out)
    return out


def write_data(stage: Path, rows: dict, scenes: dict, split: str, depth_cache: Path, provider: str,
               scene_split: dict[str, str] | None = None) -> dict:
    """Write the three configs (files named after the release `split`); returns their row counts."""
    pairs = pairs_table(rows, scenes, scene_split or {s: split for s in scenes})
    write_sharded(pairs, stage / "data" / "pairs", split, PAIRS_PER_SHARD)
    used = sorted({(str(s), int(x)) for s, a, b in zip(rows["scene"], rows["i"], rows["j"]) for x in (a, b)},
                  key=lambda u: scenes[u[0]].filenames[u[1]])
    write_sharded(images_table(used, scenes), stage / "data" / "images", split, IMAGES_PER_SHARD)
    write_sharded(depth_table(used, scenes, depth_cache, provider), stage / "data" / "depth", split, DEPTH_PER_SHARD)
    return {"pairs": pairs.num_rows, "images": len(used), "depth": len(used)}


def write_json(path: Path, obj) -> None:
    path.write_text(json.dumps(obj, indent=2, sort_keys=False, allow_nan=False) + "\n")


def file_checksums(root: Path, exclude=(schema.MANIFEST_FILE,)) -> dict[str, dict]:
    files = {}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        if p.is_file() and rel not in exclude:
            files[rel] = {"sha256": sha256_file(p), "bytes": p.stat().st_size}
    return files
