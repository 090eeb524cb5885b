"""Dense stage: co-visibility and criteria of every candidate pair, chunked and resumable.

For each scene, the candidate pairs (`pairs.py`) are read in chunks of
`chunk_pairs`; each chunk goes through the core's batched `pair_criteria` in
batches of `batch_size` pairs (CPU or CUDA) and its criteria are written to
`dense/<key>/<scene>/chunk-NNNNNN.parquet` (tmp file + rename, so a chunk file
is either complete or absent). After a kill, a rerun skips the chunks that exist:
the work lost is at most one chunk. Label maps are not kept here (4 M pairs ×
2 maps would not fit anywhere); the release stage recomputes them for the
sampled pairs only, with the same code.

Chunk columns: `i`, `j` (int32, pair indices into the scene's images.parquet),
`overlap_pct`, `scale_ratio`, `viewpoint_deg` (float64; NaN when not co-visible).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from ..caching import write_parquet_atomic
from ..geometry import relative_pose
from . import pairs as pairs_mod

CHUNK_SCHEMA = pa.schema([("i", pa.int32()), ("j", pa.int32()), ("overlap_pct", pa.float64()),
                          ("scale_ratio", pa.float64()), ("viewpoint_deg", pa.float64())])
DONE_FILE = "done.json"


class SceneMaps:
    """Depth, normals and intrinsics of one scene's images at the working resolution, on a device."""

    def __init__(self, images: pairs_mod.SceneImages, depth_cache: Path, device: str = "cpu", subset=None):
        """`subset`: indices of the images to load (default: all); pairs must stay within it."""
        from .depth import load_depth

        self.images = images
        subset = np.arange(len(images)) if subset is None else np.unique(np.asarray(subset, np.int64))
        self.local = np.full(len(images), -1, np.int64)
        self.local[subset] = np.arange(len(subset))
        depth, normals = [], []
        for k in subset:
            rec = load_depth(depth_cache, images.filenames[k])
            depth.append(np.asarray(rec.depth, np.float32))
            normals.append(np.asarray(rec.normals, np.float32))
        self.device = torch.device(device)
        self.depth = torch.from_numpy(np.stack(depth)).to(self.device)
        self.normals = torch.from_numpy(np.stack(normals)).to(self.device)
        self.K = torch.from_numpy(np.asarray(images.K_work, np.float64)[subset]).to(self.device)
        self.T = torch.from_numpy(np.asarray(images.cam_from_world, np.float64)[subset]).to(self.device)

    def criteria(self, i: np.ndarray, j: np.ndarray, tau: float, eps_deg: float, labels: bool = False):
        """pair_criteria for pairs (i[k], j[k]); returns numpy criteria (and label maps)."""
        from ..covisibility import pair_criteria

        li, lj = self.local[np.asarray(i, np.int64)], self.local[np.asarray(j, np.int64)]
        if (li < 0).any() or (lj < 0).any():
            raise ValueError("SceneMaps.criteria: a pair uses an image outside the loaded subset")
        ti = torch.as_tensor(li, device=self.device)
        tj = torch.as_tensor(lj, device=self.device)
        rel = relative_pose(self.T[ti], self.T[tj])
        c = pair_criteria(self.depth[ti], self.depth[tj], self.K[ti], self.K[tj], rel,
                          normals1=self.normals[ti], normals2=self.normals[tj], tau=tau, eps_deg=eps_deg)
        out = {k: _np64(getattr(c, k)) for k in ("overlap_pct", "scale_ratio", "viewpoint_deg")}
        if labels:
            out["labels1"] = _np_u8(c.labels1)
            out["labels2"] = _np_u8(c.labels2)
        return out


def _np64(x) -> np.ndarray:
    return (x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)).astype(np.float64)


def _np_u8(x) -> np.ndarray:
    return (x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)).astype(np.uint8)


def chunk_path(scene_dir: Path, k: int) -> Path:
    return scene_dir / f"chunk-{k:06d}.parquet"


def run_scene(pairs_scene_dir: Path, depth_cache: Path, out_scene_dir: Path, chunk_pairs: int, batch_size: int,
              tau: float, eps_deg: float, device: str = "cpu", pbar=None) -> dict:
    """Dense criteria of one scene's candidates; skips chunks already on disk."""
    out_scene_dir.mkdir(parents=True, exist_ok=True)
    done = out_scene_dir / DONE_FILE
    if done.exists():
        info = json.loads(done.read_text())
        if pbar is not None:
            pbar.update(info["n_pairs"])
        return info
    images = pairs_mod.read_scene_images(pairs_scene_dir / pairs_mod.IMAGES_FILE)
    maps = None  # loaded lazily: a fully resumed scene never reads its depth maps
    n_pairs = n_chunks = 0
    for k, (i, j) in enumerate(pairs_mod.iter_candidates(pairs_scene_dir, chunk_pairs)):
        n_chunks, n_pairs = k + 1, n_pairs + len(i)
        path = chunk_path(out_scene_dir, k)
        if path.exists():
            if pbar is not None:
                pbar.update(len(i))
            continue
        if maps is None:
            maps = SceneMaps(images, depth_cache, device)
        cols = {"overlap_pct": [], "scale_ratio": [], "viewpoint_deg": []}
        for a in range(0, len(i), batch_size):
            c = maps.criteria(i[a:a + batch_size], j[a:a + batch_size], tau, eps_deg)
            for key in cols:
                cols[key].append(c[key])
            if pbar is not None:
                pbar.update(len(i[a:a + batch_size]))
        table = pa.table({"i": i, "j": j, **{key: np.concatenate(v) for key, v in cols.items()}},
                         schema=CHUNK_SCHEMA)
        write_parquet_atomic(table, path, compression="zstd")
    info = {"scene": images.scene, "n_pairs": n_pairs, "n_chunks": n_chunks}
    done.write_text(json.dumps(info))
    return info


def iter_results(dense_scene_dir: Path):
    """Yield the scene's criteria chunks (pyarrow Tables) in chunk order."""
    info = json.loads((dense_scene_dir / DONE_FILE).read_text())
    for k in range(info["n_chunks"]):
        yield pq.read_table(chunk_path(dense_scene_dir, k))


def main(pairs_dir: Path, depth_cache: Path, out_dir: Path, scenes: list[str], chunk_pairs: int = 4096,
         batch_size: int = 16, tau: float = 0.05, eps_deg: float = 5.0, device: str = "cpu",
         progress: bool = True) -> dict[str, dict]:
    """Dense criteria for every candidate pair of `scenes` (those with candidates)."""
    from tqdm import tqdm

    pairs_dir, out_dir = Path(pairs_dir), Path(out_dir)
    todo = [s for s in scenes if pairs_mod.scene_done(pairs_dir / s)]
    total = sum(pairs_mod.scene_done(pairs_dir / s)["n_candidates"] for s in todo)
    results = {}
    with tqdm(total=total, desc="co-visibility", unit="pair", unit_scale=True, smoothing=0.05,
              disable=not progress) as pbar:
        for s in todo:
            results[s] = run_scene(pairs_dir / s, depth_cache, out_dir / s, chunk_pairs, batch_size,
                                   tau, eps_deg, device, pbar)
    return results
