"""The label step: co-visibility maps and difficulty criteria of image pairs, for the build
(every candidate pair, chunked and resumable) and for the released pairs (with their label
maps), one code path for `rubik build` and `rubik import-official`.

Dense stage (`main`): for each scene, the candidate pairs (`pairs.py`) are read in chunks of
`chunk_pairs`; each chunk goes through the core's batched `pair_criteria` in batches of
`batch_size` pairs (CPU or CUDA) and its criteria are written to
`dense/<key>/<scene>/chunk-NNNNNN.parquet` (atomic), so a chunk file is complete or absent.
A rerun skips the chunks that exist: the work lost to a kill is at most one chunk. Units
are (scene, chunk) pairs, so an executor can spread one scene over many workers. Label
maps are not kept here (4 M pairs × 2 maps would not fit anywhere); `label_pairs`
recomputes them for the released pairs only, with the same code.

Chunk columns: `i`, `j` (int32, pair indices into the scene's images.parquet),
`overlap_pct`, `scale_ratio`, `viewpoint_deg` (float64; NaN when not co-visible).
"""
from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch
from tqdm import tqdm

from rubik_dataset import schema
from rubik_dataset.builder import pairs as pairs_stage
from rubik_dataset.builder.depth.stage import load_depth
from rubik_dataset.builder.executors import LocalExecutor
from rubik_dataset.builder.sample import box_criteria
from rubik_dataset.caching import write_parquet_atomic
from rubik_dataset.covisibility import LabelOptions, pair_criteria
from rubik_dataset.errors import ConfigError, RubikError
from rubik_dataset.geometry import relative_pose
from rubik_dataset.stage import StageDir

DENSE_FORMAT = 1   # bump when the chunk files change meaning
CHUNK_SCHEMA = pa.schema([("i", pa.int32()), ("j", pa.int32()), ("overlap_pct", pa.float64()),
                          ("scale_ratio", pa.float64()), ("viewpoint_deg", pa.float64())])
CRITERIA = ("overlap_pct", "scale_ratio", "viewpoint_deg")


# Label presets (`rubik build --labels`): "paper" is SPEC §2 bit for bit; "robust" is the
# combination measured closest to exact visibility (docs/core.md, "Label options"): the normal
# test against the line of sight, each bilinear tap tested on its own (no blending across depth
# edges), and a depth tolerance for a lift's centimetre pose errors.
LABEL_PRESETS = {
    "paper": {},
    "robust": {"normal_test": "ray", "depth_sampling": "taps", "abs_tol_m": 0.05, "rot_tol_deg": 0.1},
}


@dataclass(frozen=True)
class LabelParams:
    """What defines a label map besides the inputs (SPEC §2, and the options beyond it)."""

    tau: float = 0.05
    eps_deg: float = 5.0
    normal_test: str = "optical_axis"
    depth_sampling: str = "bilinear"
    abs_tol_m: float = 0.0
    rot_tol_deg: float = 0.0

    @classmethod
    def preset(cls, name: str, tau: float = 0.05, eps_deg: float = 5.0) -> LabelParams:
        if name not in LABEL_PRESETS:
            raise ConfigError(f"labels must be one of {sorted(LABEL_PRESETS)}, got {name!r}")
        return cls(tau=tau, eps_deg=eps_deg, **LABEL_PRESETS[name])

    def options(self) -> LabelOptions:
        return LabelOptions(tau=self.tau, eps_deg=self.eps_deg, normal_test=self.normal_test,
                            depth_sampling=self.depth_sampling, abs_tol_m=self.abs_tol_m, rot_tol_deg=self.rot_tol_deg)

    def kwargs(self) -> dict:
        return {"options": self.options()}

    def key(self) -> dict:
        # the paper's key is what it was before the options existed: its caches stay valid
        if self.options().is_paper:
            return {"tau": self.tau, "eps_deg": self.eps_deg}
        return self.options().to_dict()


# --------------------------------------------------------------------------- maps on a device
class SceneMaps:
    """Depth, normals, intrinsics and poses of (a subset of) one scene's images at the working
    resolution, stacked on a device, indexed by the scene's image index."""

    def __init__(self, images: pairs_stage.SceneImages, depth_cache: Path, device: str = "cpu", subset=None):
        self.images = images
        subset = np.arange(len(images)) if subset is None else np.unique(np.asarray(subset, np.int64))
        self.subset = subset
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

    def covers(self, idx) -> bool:
        return bool((self.local[np.asarray(idx, np.int64)] >= 0).all())

    def criteria(self, i: np.ndarray, j: np.ndarray, params: LabelParams, labels: bool = False) -> dict:
        """pair_criteria for pairs (i[k], j[k]); returns numpy criteria (and uint8 label maps)."""
        li, lj = self.local[np.asarray(i, np.int64)], self.local[np.asarray(j, np.int64)]
        if (li < 0).any() or (lj < 0).any():
            raise ValueError("SceneMaps.criteria: a pair uses an image outside the loaded subset")
        ti = torch.as_tensor(li, device=self.device)
        tj = torch.as_tensor(lj, device=self.device)
        rel = relative_pose(self.T[ti], self.T[tj])
        c = pair_criteria(self.depth[ti], self.depth[tj], self.K[ti], self.K[tj], rel,
                          normals1=self.normals[ti], normals2=self.normals[tj], **params.kwargs())
        return _outputs(c, labels)


def _np(x, dtype) -> np.ndarray:
    return (x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)).astype(dtype)


def _outputs(c, labels: bool) -> dict:
    out = {k: _np(getattr(c, k), np.float64) for k in CRITERIA}
    if labels:
        out["labels1"], out["labels2"] = _np(c.labels1, np.uint8), _np(c.labels2, np.uint8)
    return out


# --------------------------------------------------------------------------- the dense stage
def chunk_path(scene_dir: Path, k: int) -> Path:
    return scene_dir / f"chunk-{k:06d}.parquet"


_maps_cache = threading.local()  # per worker thread/process: the last scene's maps (chunks of a scene share them)


def _scene_maps(pairs_scene_dir: Path, depth_cache: Path, device: str, need) -> SceneMaps:
    key = (str(pairs_scene_dir), str(depth_cache), device)
    held = getattr(_maps_cache, "maps", None)
    if held is not None and held[0] == key and held[1].covers(need):
        return held[1]
    images = pairs_stage.read_scene_images(pairs_scene_dir / pairs_stage.IMAGES_FILE)
    maps = SceneMaps(images, depth_cache, device)  # the whole scene: its other chunks reuse it
    _maps_cache.maps = (key, maps)
    return maps


def dense_chunk(job) -> tuple[str, int, int]:
    """One unit of the dense stage (any worker): the criteria of chunk k of a scene, written to
    its chunk file. Returns (scene, k, number of pairs)."""
    pairs_scene_dir, depth_cache, out_scene_dir, k, chunk_pairs, batch_size, params, device = job
    pairs_scene_dir, out_scene_dir = Path(pairs_scene_dir), Path(out_scene_dir)
    i, j = pairs_stage.read_candidate_chunk(pairs_scene_dir, chunk_pairs, k)
    path = chunk_path(out_scene_dir, k)
    if not path.exists():
        maps = _scene_maps(pairs_scene_dir, Path(depth_cache), device, np.concatenate([i, j]))
        cols = {key: [] for key in CRITERIA}
        for a in range(0, len(i), batch_size):
            c = maps.criteria(i[a:a + batch_size], j[a:a + batch_size], params)
            for key in cols:
                cols[key].append(c[key])
        table = pa.table({"i": i, "j": j, **{key: np.concatenate(v) if v else np.zeros(0) for key, v in cols.items()}},
                         schema=CHUNK_SCHEMA)
        write_parquet_atomic(table, path, compression="zstd")
    return out_scene_dir.name, k, len(i)


def scene_stage(out_dir: Path, scene: str, pairs_key: str, params: LabelParams, chunk_pairs: int,
                refresh: bool = False) -> StageDir:
    return StageDir(Path(out_dir) / scene, "dense", {"stage": "dense", "format": DENSE_FORMAT, "pairs": pairs_key,
                                                      "labels": params.key(), "chunk_pairs": chunk_pairs},
                    refresh=refresh)


def main(pairs_dir: Path, depth_cache: Path, out_dir: Path, scenes: list[str], chunk_pairs: int = 4096,
         batch_size: int = 16, params: LabelParams | None = None, device: str = "cpu", progress: bool = True,
         executor=None, refresh: bool = False) -> dict[str, dict]:
    """Dense criteria for every candidate pair of `scenes` (those with candidates)."""
    params = params or LabelParams()
    pairs_dir, out_dir = Path(pairs_dir), Path(out_dir)
    executor = executor or LocalExecutor()
    results, jobs, n_total, n_done = {}, [], 0, 0
    for s in scenes:
        info = pairs_stage.scene_done(pairs_dir / s)
        if info is None or info.get("rejected"):
            continue
        sd = scene_stage(out_dir, s, pairs_dir.name, params, chunk_pairs, refresh).open()
        n = int(info["n_candidates"])
        n_chunks = -(-n // chunk_pairs)
        n_total += n
        done = sd.done()
        if done is not None:
            results[s] = done
            n_done += n
            continue
        for k in range(n_chunks):
            if chunk_path(sd.path, k).exists():
                n_done += min(chunk_pairs, n - k * chunk_pairs)
            else:
                jobs.append((str(pairs_dir / s), str(depth_cache), str(sd.path), k, chunk_pairs, batch_size, params,
                             device))
        results[s] = {"scene": s, "n_pairs": n, "n_chunks": n_chunks}
    with tqdm(total=n_total, initial=n_done, desc="co-visibility", unit="pair", unit_scale=True, smoothing=0.05,
              disable=not progress) as bar:
        for _, _, n in executor.map(dense_chunk, jobs, stage="dense"):
            bar.update(n)
    for s, info in results.items():
        sd = scene_stage(out_dir, s, pairs_dir.name, params, chunk_pairs, refresh)
        if sd.done() is None:
            missing = [k for k in range(info["n_chunks"]) if not chunk_path(sd.path, k).exists()]
            if missing:
                raise RubikError(f"dense stage: scene {s} has {len(missing)} chunk(s) missing after the run "
                                 f"(e.g. {chunk_path(sd.path, missing[0])}): rerun the build")
            results[s] = sd.finish(info)
    return results


def iter_results(dense_scene_dir: Path):
    """Yield the scene's criteria chunks (pyarrow Tables) in chunk order."""
    info = StageDir(dense_scene_dir, "dense", {}).done()
    if info is None:
        raise RubikError(f"{dense_scene_dir}: the dense stage did not finish this scene; rerun the build")
    for k in range(info["n_chunks"]):
        yield pq.read_table(chunk_path(dense_scene_dir, k))


# --------------------------------------------------------------------------- labels of released pairs
class ImageMaps:
    """Maps of arbitrary images (not a scene's index): `get(name) -> (depth, normals, K)` at the
    working resolution, loaded on first use by `load(name)`; the last `keep` images stay in
    memory (an import's 30 k images would not fit: 1.4 MB each at 400×225)."""

    def __init__(self, load, keep: int = 512):
        self._load, self._maps, self._keep = load, OrderedDict(), int(keep)

    def get(self, name: str):
        if name in self._maps:
            self._maps.move_to_end(name)
        else:
            self._maps[name] = self._load(name)
            if len(self._maps) > self._keep:
                self._maps.popitem(last=False)
        return self._maps[name]


def label_pairs(maps: ImageMaps, names1, names2, cam2_from_cam1: np.ndarray, params: LabelParams,
                batch_size: int = 16, device: str = "cpu", progress: bool = True) -> dict:
    """Criteria and PNG label maps of arbitrary pairs (image names + relative poses), batched
    through the core in groups of equal map sizes. Returns {criterion: (N,) float64,
    'labels1'/'labels2': (N,) PNG structs, 'label_size': (N, 2) (W, H) of the label maps}."""
    n = len(names1)
    out = {k: np.full(n, np.nan) for k in CRITERIA}
    out["labels1"], out["labels2"] = np.empty(n, dtype=object), np.empty(n, dtype=object)
    out["label_size"] = np.zeros((n, 2), np.int64)
    dev = torch.device(device)
    with tqdm(total=n, desc="labels", unit="pair", disable=not progress) as bar:
        for a in range(0, n, batch_size):
            groups: dict[tuple, list[int]] = {}
            for k in range(a, min(n, a + batch_size)):
                groups.setdefault((maps.get(names1[k])[0].shape, maps.get(names2[k])[0].shape), []).append(k)
            for ks in groups.values():
                st = lambda names, j: torch.from_numpy(np.stack([maps.get(names[k])[j] for k in ks])).to(dev)  # noqa: E731
                c = pair_criteria(st(names1, 0), st(names2, 0), st(names1, 2), st(names2, 2),
                                  torch.from_numpy(np.asarray(cam2_from_cam1[ks], np.float64)).to(dev),
                                  normals1=st(names1, 1), normals2=st(names2, 1), **params.kwargs())
                res = _outputs(c, labels=True)
                for j, k in enumerate(ks):
                    for key in CRITERIA:
                        out[key][k] = res[key][j]
                    out["labels1"][k] = schema.encode_labels_png(res["labels1"][j])
                    out["labels2"][k] = schema.encode_labels_png(res["labels2"][j])
                    out["label_size"][k] = (res["labels1"][j].shape[1], res["labels1"][j].shape[0])
            bar.update(min(n, a + batch_size) - a)
    return out


def label_sampled(samples: dict, scenes: dict, depth_cache: Path, params: LabelParams, batch_size: int = 16,
                  device: str = "cpu", progress: bool = True) -> dict:
    """Co-visibility maps (and criteria) of the sampled pairs of a build, recomputed with the core.

    The criteria stored in the release are the ones computed here, next to the stored
    maps, so every row is self-consistent. Returns `samples` with `labels1`/`labels2` (PNG
    structs) and the criteria columns replaced."""
    n = len(samples["pair_id"])
    out = {k: np.array(v, copy=True) for k, v in samples.items()}
    out["labels1"] = np.empty(n, dtype=object)
    out["labels2"] = np.empty(n, dtype=object)
    with tqdm(total=n, desc="labels", unit="pair", disable=not progress) as bar:
        for scene in sorted(set(samples["scene"].tolist())):
            idx = np.nonzero(samples["scene"] == scene)[0]
            maps = SceneMaps(scenes[scene], depth_cache, device,
                             subset=np.concatenate([samples["i"][idx], samples["j"][idx]]))
            for a in range(0, len(idx), batch_size):
                sel = idx[a:a + batch_size]
                c = maps.criteria(samples["i"][sel], samples["j"][sel], params, labels=True)
                for key in CRITERIA:
                    out[key][sel] = c[key]
                for k, s in enumerate(sel):
                    out["labels1"][s] = schema.encode_labels_png(c["labels1"][k])
                    out["labels2"][s] = schema.encode_labels_png(c["labels2"][k])
                bar.update(len(sel))
    return out


def rebin(rows: dict, boxes) -> int:
    """Recompute bins/box from the (recomputed) criteria in place; returns how many boxes changed."""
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
