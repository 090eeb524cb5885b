"""The authors' rubik.json at full size: parse time, and the depth import's throughput.

1. Parse: a file in the authors' layout (33 boxes × 500 pairs over 85 scenes, nuScenes-like
   names, K and rel_pose; `rubik_dataset.testing.official_file`) read and checked by
   `official.read_official` + `parse_official` + `box_keys`, against the previous per-pair
   checks (`ast.literal_eval` of each key, torch `check_intrinsics` / `check_rigid` per
   matrix), timed in turn in the same run. Target: under 5 s.
2. Depth import: the authors' `unidepths/<name>.npy` (float32 1600×900 maps, here ray-cast)
   converted to the release's maps (400×225 depth + normals, native eval_depth), cold with
   1 and 2 worker processes, then warm (every map cached: a rerun).

    python benchmarks/bench_official.py [--images 24] [--repeats 3]
"""
from __future__ import annotations

import argparse
import ast
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from rubik_dataset.boxes import paper_boxes
from rubik_dataset.builder import official
from rubik_dataset.builder.depth.imported import ImageInfo, prepare_depth
from rubik_dataset.builder.executors import LocalExecutor
from rubik_dataset.geometry import check_intrinsics, check_rigid
from rubik_dataset.testing import NUSC_K, official_file, raycast_depth


def per_pair_parse(data) -> int:
    """The previous parse: one literal_eval and three torch-backed checks per pair."""
    n = 0
    for scenes in data.values():
        for pairs in scenes.values():
            for key, e in pairs.items():
                ast.literal_eval(key)
                for name in ("K1", "K2"):
                    check_intrinsics(np.asarray(e[name], dtype=np.float64), name)
                check_rigid(np.asarray(e["rel_pose"], dtype=np.float64), "rel_pose")
                n += 1
    return n


def bench_parse(repeats: int) -> None:
    print("\n## 1. parsing the full-size file (33 × 500 pairs, 85 scenes)")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "rubik.json"
        path.write_text(json.dumps(official_file()))
        print(f"file: {path.stat().st_size / 1e6:.1f} MB")
        new, old = [], []
        for _ in range(repeats):  # interleaved: both see the same machine load
            t0 = time.perf_counter()
            pairs = official.parse_official(official.read_official(path), path.name)
            official.box_keys(pairs.box_key, paper_boxes())
            new.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            per_pair_parse(official.read_official(path))
            old.append(time.perf_counter() - t0)
        print(f"read + vectorised checks + box keys: {min(new):6.2f}-{max(new):.2f} s for {len(pairs)} pairs "
              "(target < 5 s)")
        print(f"read + per-pair checks (previous):   {min(old):6.2f}-{max(old):.2f} s "
              f"({min(o / n for o, n in zip(old, new)):.1f}-{max(o / n for o, n in zip(old, new)):.1f}× slower)")


def bench_depth(n_images: int) -> None:
    print(f"\n## 2. depth import of {n_images} native 1600×900 float32 .npy maps -> 400×225 maps + eval_depth")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        maps = tmp / "unidepths"
        maps.mkdir()
        d = raycast_depth(NUSC_K, np.eye(4), (1600, 900)).astype(np.float32)
        infos = []
        for k in range(n_images):
            name = f"n0__CAM_FRONT__{k}.jpg"
            np.save(maps / f"n0__CAM_FRONT__{k}.npy", d * (1 + 0.01 * k))
            infos.append(ImageInfo(f"sweeps/CAM_FRONT/{name}", (1600, 900), NUSC_K))
        for workers in (1, 2):
            work = tmp / f"work{workers}"
            with LocalExecutor(workers=workers) as ex:
                t0 = time.perf_counter()
                prepare_depth(maps, tmp, infos, work, (400, 225), executor=ex, progress=False)
                cold = time.perf_counter() - t0
                t0 = time.perf_counter()
                prepare_depth(maps, tmp, infos, work, (400, 225), executor=ex, progress=False)
                warm = time.perf_counter() - t0
            print(f"{workers} worker(s): cold {1e3 * cold / n_images:7.1f} ms/image, warm (cached) "
                  f"{1e3 * warm / n_images:6.1f} ms/image")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=3, help="interleaved repeats of the parse")
    ap.add_argument("--images", type=int, default=24, help="depth maps for the import benchmark")
    args = ap.parse_args()
    bench_parse(args.repeats)
    bench_depth(args.images)


if __name__ == "__main__":
    main()
