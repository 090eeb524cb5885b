"""Loader benchmarks: RubikPairs + DataLoader throughput vs a plain decode loop, and filter latency.

    python benchmarks/bench_loaders.py                                  # builds a small embedded world
    python benchmarks/bench_loaders.py --release R --images ROOT        # an existing release
    python benchmarks/bench_loaders.py --rows 100000 --skip-loader      # filter latency only

1. Throughput. Baseline A: for the same pairs, decode both JPEGs with OpenCV and turn
   them into the same [3, H, W] tensors in a plain loop. Baseline B: A plus stacking
   them into batches (what any batched pipeline pays). Measured: the same images
   through `RubikPairs` (+ intrinsics, pose, criteria, optionally the label maps) and
   `DataLoader(batch_size=8)`. Overhead = 1 - loader/baseline pairs/s in one process
   (num_workers=0); target < 10 %. float32 and uint8 images; worker runs show scaling.
2. Filter latency on a synthetic release of `--rows` pairs in the release layout
   (shards of 5000 rows, row groups of 256, zstd, pairs sorted by box as the builder
   writes them; the label-map PNG columns are random bytes of `--blob-bytes`, which is
   what compressed PNG data looks like to Parquet). `load_rubik` (two-pass: filter
   columns, then only the row groups holding hits) vs `pyarrow.dataset` with a pushed
   down filter and vs `datasets.load_dataset("parquet") + .filter`.
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _timeit(fn, repeat: int = 3) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


# --------------------------------------------------------------------------- 1. throughput
def _world_release(tmp: Path) -> tuple[Path, Path]:
    from rubik_dataset.builder import build, synth

    root = synth.main(tmp / "world", **synth.TEST_PRESET)
    rel = build.main(root, tmp / "release", conf=build.TEST_CONFIG, work_dir=tmp / "work", progress=False)
    return rel, root


def bench_throughput(release: Path, images: Path, n_pairs: int, workers: list[int], batch_size: int = 8) -> None:
    import cv2
    import torch

    from rubik_dataset.loaders.torch_dataset import RubikPairs, to_tensor

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    ds_plain = RubikPairs(release, images, with_masks=False)
    n = min(n_pairs, len(ds_plain))
    idx = [i % len(ds_plain) for i in range(n)]
    names = [(str(ds_plain.names1[i]), str(ds_plain.names2[i])) for i in idx]
    w, h = (int(v) for v in ds_plain.sizes1[0])

    def direct(dtype, stack: bool):
        batch = []
        for a, b in names:
            batch.append([to_tensor(cv2.cvtColor(cv2.imread(str(images / nm), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB),
                                    dtype) for nm in (a, b)])
            if stack and len(batch) == batch_size:
                torch.stack([x[0] for x in batch]), torch.stack([x[1] for x in batch])
                batch = []

    def through(ds, nw):
        sub = torch.utils.data.Subset(ds, idx)
        for _ in torch.utils.data.DataLoader(sub, batch_size=batch_size, num_workers=nw):
            pass

    direct(torch.float32, False)  # warm the page cache
    print(f"[throughput] {n} pairs of {w}×{h} JPEGs ({len(ds_plain)} pairs in the release), batch {batch_size}, "
          "1 thread")
    for dtype in (torch.float32, torch.uint8):
        t_a = _timeit(lambda: direct(dtype, False))
        t_b = _timeit(lambda: direct(dtype, True))
        tag = str(dtype).replace("torch.", "")
        print(f"  {tag}: baseline A, decode + tensor loop             {n / t_a:7.1f} pairs/s")
        print(f"  {tag}: baseline B, A + stacking into batches        {n / t_b:7.1f} pairs/s")
        for label, masks in (("RubikPairs+DataLoader, no masks", False), ("RubikPairs+DataLoader, masks", True)):
            ds = RubikPairs(release, images, with_masks=masks, image_dtype=dtype)
            t = _timeit(lambda: through(ds, 0))
            print(f"  {tag}: {label:<32} w=0 {n / t:7.1f} pairs/s   vs A: overhead {100 * (1 - t_a / t):5.1f} %   "
                  f"vs B: overhead {100 * (1 - t_b / t):5.1f} %  (target < 10 %)")
        for nw in workers:
            ds = RubikPairs(release, images, with_masks=True, image_dtype=dtype)
            t = _timeit(lambda: through(ds, nw), repeat=2)  # includes worker start-up
            print(f"  {tag}: RubikPairs+DataLoader, masks    w={nw} {n / t:7.1f} pairs/s   ({t_b / t:4.2f}× baseline B)")


# --------------------------------------------------------------------------- 2. filter latency
def synthetic_release(out: Path, rows: int, blob_bytes: int, seed: int = 0) -> Path:
    """A release folder with `rows` pairs in the exact schema (see the module docstring)."""
    import pyarrow as pa

    from rubik_dataset import schema
    from rubik_dataset.boxes import assign_bins, assign_box, boxes_to_json, paper_boxes
    from rubik_dataset.builder.release import PAIRS_PER_SHARD, file_checksums, write_json, write_sharded

    rng = np.random.default_rng(seed)
    n = rows
    boxes = paper_boxes()
    # criteria drawn inside a random paper box, so bins and box agree
    pick = rng.integers(0, len(boxes), n)
    def draw(crit, bins):
        from rubik_dataset.boxes import BIN_EDGES
        e = np.asarray(BIN_EDGES[crit])
        return e[bins] + rng.random(n) * (e[bins + 1] - e[bins]) * 0.999
    ob = np.array([b.overlap_bin for b in boxes])[pick]
    sb = np.array([b.scale_bin for b in boxes])[pick]
    ab = np.array([b.angle_bin for b in boxes])[pick]
    ov, sc, an = draw("overlap_pct", ob), draw("scale_ratio", sb), draw("viewpoint_deg", ab)
    box = np.asarray(assign_box(assign_bins(ov, sc, an)))
    order = np.lexsort((np.arange(n), box))
    K = np.array([[1266.4, 0, 816.3], [0, 1266.4, 491.5], [0, 0, 1]])
    mats3 = pa.array([K.tolist()] * n, schema.MAT3)
    eye4 = pa.array([np.eye(4).tolist()] * n, schema.MAT4)
    img1 = [f"sweeps/CAM_FRONT/n000__CAM_FRONT__{1_000_000 + i}.jpg" for i in range(n)]
    img2 = [f"sweeps/CAM_FRONT/n000__CAM_FRONT__{2_000_000 + i}.jpg" for i in range(n)]
    blobs = lambda: pa.array([{"bytes": rng.bytes(blob_bytes), "path": None} for _ in range(n)],  # noqa: E731
                             schema.IMAGE_STRUCT)
    cols = {
        "pair_id": pa.array([schema.make_pair_id(a, b) for a, b in zip(img1, img2)]), "split": pa.array(["test"] * n),
        "scene": pa.array([f"scene-{i % 85:04d}" for i in range(n)]), "image1": pa.array(img1), "image2": pa.array(img2),
        "channel1": pa.array(["CAM_FRONT"] * n), "channel2": pa.array(["CAM_FRONT"] * n),
        "timestamp1": pa.array(np.arange(n, dtype=np.int64)), "timestamp2": pa.array(np.arange(n, dtype=np.int64)),
        "width1": pa.array(np.full(n, 1600, np.int32)), "height1": pa.array(np.full(n, 900, np.int32)),
        "width2": pa.array(np.full(n, 1600, np.int32)), "height2": pa.array(np.full(n, 900, np.int32)),
        "K1": mats3, "K2": mats3, "cam1_from_world": eye4, "cam2_from_world": eye4, "cam2_from_cam1": eye4,
        "overlap_pct": pa.array(ov), "scale_ratio": pa.array(sc), "viewpoint_deg": pa.array(an),
        "overlap_bin": pa.array(ob.astype(np.int32)), "scale_bin": pa.array(sb.astype(np.int32)),
        "angle_bin": pa.array(ab.astype(np.int32)), "box": pa.array(box.astype(np.int32)),
        "covis1": blobs(), "covis2": blobs(),
        "label_width": pa.array(np.full(n, 400, np.int32)), "label_height": pa.array(np.full(n, 225, np.int32)),
    }
    t = pa.table(cols, schema=schema.arrow_schema(schema.PAIRS_CONFIG)).take(pa.array(order))
    if out.exists():
        shutil.rmtree(out)
    write_sharded(t, out / "data" / "pairs", "test", PAIRS_PER_SHARD)
    ids, cnt = np.unique(box, return_counts=True)
    counts = [{"box": int(b), "requested": int(c), "available": int(c), "sampled": int(c), "shortfall": 0,
               "in_release": int(c)} for b, c in zip(ids, cnt)]
    write_json(out / schema.BOXES_FILE, {"boxes": boxes_to_json(boxes), "counts": counts})
    write_json(out / schema.MANIFEST_FILE, {"release_version": "0.0.0-bench", "format_version": schema.RELEASE_FORMAT_VERSION,
                                            "split": "test", "files": file_checksums(out)})
    return out


def bench_filters(tmp: Path, rows: int, blob_bytes: int, with_hf: bool) -> None:
    import pyarrow.dataset as pds

    from rubik_dataset.loaders.hf import load_rubik

    t0 = time.perf_counter()
    rel = synthetic_release(tmp / "synthetic", rows, blob_bytes)
    size = sum(p.stat().st_size for p in (rel / "data" / "pairs").glob("*.parquet"))
    print(f"\n[filters] synthetic release: {rows} pairs, {size / 1e6:.0f} MB of Parquet "
          f"(written in {time.perf_counter() - t0:.1f} s)")
    files = [str(p) for p in sorted((rel / "data" / "pairs").glob("*.parquet"))]
    cases = {
        "boxes=[1, 2, 3]": (dict(boxes=[1, 2, 3]), pds.field("box").isin([1, 2, 3])),
        "overlap=(40, 60)": (dict(overlap=(40, 60)),
                             (pds.field("overlap_pct") >= 40) & (pds.field("overlap_pct") < 60)),
        "scale=(2.5,None) & angle=(60,None)": (dict(scale=(2.5, None), angle=(60, None)),
                                               (pds.field("scale_ratio") >= 2.5) & (pds.field("viewpoint_deg") >= 60)),
    }
    dataset = pds.dataset(files, format="parquet")
    for name, (kw, expr) in cases.items():
        n_hit = load_rubik(rel, verify="off", **kw).num_rows
        t_ours = _timeit(lambda: load_rubik(rel, verify="off", **kw))
        t_pa = _timeit(lambda: dataset.to_table(filter=expr))
        t_light = _timeit(lambda: load_rubik(rel, verify="off", columns=["pair_id", "box"], **kw))
        print(f"  {name:<36} {n_hit:6d} rows   load_rubik {1e3 * t_ours:7.1f} ms   "
              f"(ids+box only {1e3 * t_light:6.1f} ms)   pyarrow.dataset filter {1e3 * t_pa:7.1f} ms   "
              f"ratio {t_pa / t_ours:5.2f}×")
    if with_hf:
        import datasets

        cache = tmp / "hf-cache"
        t0 = time.perf_counter()
        ds = datasets.load_dataset("parquet", data_files=files, split="train", cache_dir=str(cache))
        t_load = time.perf_counter() - t0
        import pyarrow as pa
        import pyarrow.compute as pc

        keep = pa.array([1, 2, 3], pa.int32())
        # HF's fastest route: Arrow batches, a vectorised predicate, an in-memory index mapping
        t_f = _timeit(lambda: ds.with_format("arrow").filter(lambda box: pc.is_in(box, value_set=keep), batched=True,
                                                             batch_size=10_000, input_columns=["box"],
                                                             load_from_cache_file=False, keep_in_memory=True),
                      repeat=1)
        t_ours = _timeit(lambda: load_rubik(rel, verify="off", boxes=[1, 2, 3]))
        print(f"  HF load_dataset('parquet') first load {t_load:6.1f} s (Arrow cache), then .filter(box in 1..3, "
              f"arrow batches) {1e3 * t_f:7.1f} ms   vs load_rubik {1e3 * t_ours:6.1f} ms (ratio {t_f / t_ours:5.2f}×)")
    t_full = _timeit(lambda: load_rubik(rel, verify="full"), repeat=1)
    t_cached = _timeit(lambda: load_rubik(rel, verify="full", columns=["pair_id"]), repeat=3)
    print(f"  verification: first full (sha256 of {size / 1e6:.0f} MB) + load {t_full:6.2f} s; "
          f"cached re-verification + ids-only load {1e3 * t_cached:6.1f} ms")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--release", type=Path, help="an existing release (default: build the embedded test world)")
    p.add_argument("--images", type=Path, help="its image root")
    p.add_argument("--pairs", type=int, default=96, help="pairs per throughput run")
    p.add_argument("--workers", type=int, nargs="*", default=[2])
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--rows", type=int, default=100_000, help="rows of the synthetic filter benchmark")
    p.add_argument("--blob-bytes", type=int, default=1500, help="bytes per label-map cell in the synthetic table")
    p.add_argument("--no-hf", action="store_true", help="skip the datasets.load_dataset baseline")
    p.add_argument("--skip-loader", action="store_true")
    p.add_argument("--skip-filters", action="store_true")
    args = p.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="rubik-bench-loaders-"))
    os.environ.setdefault("RUBIK_CACHE_DIR", str(tmp / "cache"))
    try:
        if not args.skip_loader:
            if args.release is None:
                release, images = _world_release(tmp)
            else:
                release, images = args.release, args.images
                if images is None:
                    p.error("--images is required with --release")
            bench_throughput(release, images, args.pairs, args.workers, args.batch_size)
        if not args.skip_filters:
            bench_filters(tmp, args.rows, args.blob_bytes, not args.no_hf)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
