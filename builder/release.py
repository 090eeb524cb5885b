"""The build's release tables: the sampled pairs of a build, their images and depth, in the
release format (`rubik_dataset/schema.py`), ready for `release_io.write_release`.

Determinism: tables depend only on their rows. Rows have a fixed order (pairs by
(box, pair_id), images and depth by path); the writer fixes shards, row groups and
compression, so the same inputs and config give byte-identical files.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa

from rubik_dataset import schema
from rubik_dataset.builder.depth.stage import depth_npy_bytes
from rubik_dataset.geometry import relative_pose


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
    for name in ("box_stability", "overlap_pct_std", "scale_ratio_std", "viewpoint_deg_std"):
        col[name] = _null_nan(rows[name]) if name in rows else [None] * n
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
    """The depth config: each map's cached bytes copied as they are (the cache stores the
    release's encoding), K and size from the scene tables (the depth index)."""
    rows = {c.name: [] for c in schema.DEPTH_COLUMNS}
    for scene, a in used:
        im = scenes[scene]
        w, h = im.work_size
        rows["image"].append(im.filenames[a])
        rows["depth"].append(depth_npy_bytes(depth_cache, im.filenames[a]))
        rows["depth_width"].append(int(w))
        rows["depth_height"].append(int(h))
        rows["K_depth"].append(_mats(im.K_work[a]))
        rows["provider"].append(provider)
    return pa.table(rows, schema=schema.arrow_schema(schema.DEPTH_CONFIG))


def release_tables(rows: dict, scenes: dict, depth_cache: Path, provider: str,
                   scene_split: dict[str, str]) -> dict[str, pa.Table]:
    """The three configs of a build's release: pairs, the images they use, their depth."""
    used = sorted({(str(s), int(x)) for s, a, b in zip(rows["scene"], rows["i"], rows["j"]) for x in (a, b)},
                  key=lambda u: scenes[u[0]].filenames[u[1]])
    return {schema.PAIRS_CONFIG: pairs_table(rows, scenes, scene_split),
            schema.IMAGES_CONFIG: images_table(used, scenes),
            schema.DEPTH_CONFIG: depth_table(used, scenes, depth_cache, provider)}
