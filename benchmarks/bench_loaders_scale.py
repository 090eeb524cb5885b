"""Loaders at curriculum size: a release of 10 M pairs, written with the real writer
(`release_io.write_release`, streamed shard by shard) from replicated rows of a built release,
then opened the ways a training job opens it. Targets: `load_rubik` by boxes and by criterion
ranges within 2 s and under 1 GB resident memory, `RubikPairs` constructed in under 5 s,
`CurriculumSampler` over it in under 2 s, `datasets.load_dataset(release, streaming=True)`
iterates.

    python benchmarks/bench_loaders_scale.py --base demo/release --rows 10000000
    python benchmarks/bench_loaders_scale.py --rows 1000000 --out /tmp/r1m     # smaller, keep it
    python benchmarks/bench_loaders_scale.py --out /tmp/r10m --write-only      # write now (~45 min) ...
    python benchmarks/bench_loaders_scale.py --out /tmp/r10m --reuse           # ... measure when idle

Rows: every row of the base release is copied with new image names (a `-rNNNNNNN` suffix,
so pair ids stay `make_pair_id(image1, image2)` and unique) and its label maps, criteria,
bins and box unchanged; rows are grouped by box as the builder writes them. Each measured
operation runs in a fresh process (its peak RSS is that process's `ru_maxrss`, the Python
interpreter and imports included) after one untimed warm-up run that fills the caches a
user's first call fills (verification stamp, memory-mapped Arrow cache).
"""
from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow as pa

from rubik_dataset import schema
from rubik_dataset.release_io import open_release, output_lock, write_release

CHUNK = 50_000


def _plan(t: pa.Table, rows: int) -> tuple[np.ndarray, np.ndarray]:
    """(source row, copy number) of each of `rows` rows: copies of the base rows, grouped by box."""
    n = t.num_rows
    copies = -(-rows // n)
    src = np.tile(np.arange(n), copies)[:rows]
    copy = np.repeat(np.arange(copies), n)[:rows]
    order = np.lexsort((copy, src, t.column("box").to_numpy()[src]))
    return src[order], copy[order]


def replicated_rows(t: pa.Table, src: np.ndarray, copy: np.ndarray, blob_bytes: int = 0):
    """Yield pair tables (release schema) of the planned rows, CHUNK rows at a time. With
    `blob_bytes`, every label-map PNG gets that many random bytes after its IEND chunk (decoders
    ignore them): copies no longer compress into one another, as distinct maps would not."""
    im1, im2 = t.column("image1").to_pylist(), t.column("image2").to_pylist()
    rng = np.random.default_rng(0)
    for a in range(0, len(src), CHUNK):
        s, c = src[a:a + CHUNK], copy[a:a + CHUNK]
        part = t.take(pa.array(s))
        n1 = [f"{im1[i][:-4]}-r{k:07d}{im1[i][-4:]}" for i, k in zip(s, c)]
        n2 = [f"{im2[i][:-4]}-r{k:07d}{im2[i][-4:]}" for i, k in zip(s, c)]
        for name, values in (("image1", n1), ("image2", n2),
                             ("pair_id", [schema.make_pair_id(x, y) for x, y in zip(n1, n2)])):
            part = part.set_column(part.schema.get_field_index(name), name, pa.array(values, pa.string()))
        if blob_bytes:
            for name in ("covis1", "covis2"):
                cells = part.column(name).to_pylist()
                noise = rng.bytes(blob_bytes * len(cells))
                cells = [{"bytes": c["bytes"] + noise[k * blob_bytes:(k + 1) * blob_bytes], "path": None}
                         for k, c in enumerate(cells)]
                part = part.set_column(part.schema.get_field_index(name), name, pa.array(cells, schema.IMAGE_STRUCT))
        yield part.cast(schema.arrow_schema(schema.PAIRS_CONFIG))


def write_big_release(base: Path, out: Path, rows: int, blob_bytes: int = 0) -> float:
    rel = open_release(base)
    t = rel.read_pairs()
    src, copy = _plan(t, rows)
    ids, cnt = np.unique(t.column("box").to_numpy()[src], return_counts=True)
    counts = [{"box": int(b), "requested": int(c), "available": int(c), "sampled": int(c), "shortfall": 0,
               "in_release": int(c)} for b, c in zip(ids, cnt)]
    scenes = sorted(set(t.column("scene").to_pylist()))
    t0 = time.perf_counter()
    with output_lock(out, overwrite=True):
        tables = {schema.PAIRS_CONFIG: replicated_rows(t, src, copy, blob_bytes),
                  schema.IMAGES_CONFIG: rel.read_images()}
        write_release(out, tables,
                      split="train", boxes=[b for b in rel.boxes() if b.id in set(ids.tolist())], box_counts=counts,
                      version="0.0.0-scale", card_config={"pairs_per_box": None, "seed": None}, card_stats={},
                      scenes=scenes, manifest_extra={"split": "train", "scenes": scenes,
                                                     "source": {"dataset": f"replicated from {base}"}})
    return time.perf_counter() - t0


PROBES = {
    "verify (first, full checksums)": "rb.verify_release(REL)",
    "load_rubik(boxes=[1, 2, 3])": "ds = rb.load_rubik(REL, boxes=[1, 2, 3]); n = len(ds)",
    "load_rubik(overlap=(40, 60), angle=(0, 30))": ("ds = rb.load_rubik(REL, overlap=(40, 60), angle=(0, 30)); "
                                                    "n = len(ds)"),
    "load_rubik(boxes=[1, 2, 3]) + ds[0]": "ds = rb.load_rubik(REL, boxes=[1, 2, 3]); row = ds[0]; n = len(ds)",
    "RubikPairs(all pairs)": "ds = rb.RubikPairs(REL, '/'); n = len(ds)",
    "RubikPairs(all) + CurriculumSampler": ("ds = rb.RubikPairs(REL, '/')\nt1 = time.perf_counter(); "
                                            "s = rb.CurriculumSampler(ds, start=3, add=3, every=1); s.set_epoch(5); "
                                            "it = iter(s); first = next(it); n = len(s); "
                                            "extra = {'sampler_s': time.perf_counter() - t1}"),
    "load_dataset(streaming=True): 1,000 rows": ("import datasets, itertools; "
                                                  "it = datasets.load_dataset(str(REL), split='train', "
                                                  "streaming=True); "
                                                  "n = sum(1 for _ in itertools.islice(it, 1000))"),
}


def probe(release: Path, name: str, code: str) -> dict:
    # libraries are imported before the clock starts (their import time is reported apart); the
    # peak RSS is the kernel's high-water mark of this process (VmHWM; ru_maxrss would inherit
    # the parent's across fork + exec)
    prog = ("import json, time, sys\nt_imp = time.perf_counter()\nfrom pathlib import Path\n"
            "import datasets, torch\nimport rubik_dataset as rb\nfrom rubik_dataset.loaders import hf, torch_dataset\n"
            "t_imp = time.perf_counter() - t_imp\n"
            f"REL = Path({str(release)!r})\nextra = {{}}\nt0 = time.perf_counter()\n{code}\n"
            "dt = time.perf_counter() - t0\n"
            "hwm = next(int(l.split()[1]) for l in open('/proc/self/status') if l.startswith('VmHWM'))\n"
            "print(json.dumps({'s': dt, 'rss_mb': hwm / 1024, 'import_s': t_imp, "
            "'n': n if 'n' in dir() else None, **extra}))\n")
    r = subprocess.run([sys.executable, "-c", prog], capture_output=True, text=True)
    if r.returncode:
        return {"error": r.stderr.strip().splitlines()[-1] if r.stderr.strip() else f"exit {r.returncode}"}
    return json.loads(r.stdout.strip().splitlines()[-1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--base", type=Path, default=Path("demo/release"), help="a built release to replicate")
    ap.add_argument("--rows", type=int, default=10_000_000)
    ap.add_argument("--out", type=Path, default=None, help="where to write it (default: a temp folder, removed)")
    ap.add_argument("--reuse", action="store_true", help="measure an existing --out without rewriting it")
    ap.add_argument("--write-only", action="store_true",
                    help="write --out and stop (measure it later with --reuse, on an idle machine)")
    ap.add_argument("--blob-bytes", type=int, default=1000,
                    help="random bytes appended to each label-map PNG so copies stay distinct (default 1000: "
                         "about the size of a 400×225 label PNG)")
    args = ap.parse_args()
    if (args.write_only or args.reuse) and args.out is None:
        ap.error("--write-only and --reuse need --out")
    out = args.out or Path(tempfile.mkdtemp(prefix="rubik_scale_")) / "release"
    if not args.reuse:
        wall = write_big_release(args.base, out, args.rows, args.blob_bytes)
        size = sum(p.stat().st_size for p in out.rglob("*.parquet"))
        print(f"[write] {args.rows:,} pairs from {args.base}: {wall:.0f} s ({args.rows / wall:,.0f} pairs/s), "
              f"{size / 1e9:.2f} GB of Parquet ({size / args.rows:.0f} B/pair)", flush=True)
    if args.write_only:
        return 0
    targets = {"load_rubik": 2.0, "RubikPairs": 5.0}
    for name, code in PROBES.items():
        if name.startswith("verify"):
            res = probe(out, name, code)
        else:
            probe(out, name, code)  # warm-up: the verification stamp and caches a first call fills
            res = probe(out, name, code)
        ok = ""
        for k, lim in targets.items():
            if name.startswith(k) and "s" in res:
                met = res["s"] < lim and res["rss_mb"] < 1024
                ok = f"  target < {lim:g} s, < 1 GB: {'met' if met else 'NOT met'}"
        if "sampler_s" in res:
            ok += f"  sampler {res['sampler_s']:.2f} s (target < 2 s: {'met' if res['sampler_s'] < 2 else 'NOT met'})"
        print(f"[{name}] " + (f"{res['s']:.2f} s (imports before: {res['import_s']:.1f} s), peak RSS "
                              f"{res['rss_mb']:.0f} MB, n = {res.get('n')}{ok}"
                              if "s" in res else f"error: {res['error']}"), flush=True)
    if args.out is None:
        shutil.rmtree(out.parent, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
