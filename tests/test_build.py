"""The builder end to end on the tiny embedded world, plus its pure parts (sampling, card, Parquet)."""
from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import yaml

from rubik_dataset import card, release_io, schema
from rubik_dataset.boxes import Box, assign_bins, assign_box, boxes_from_json, paper_boxes
from rubik_dataset.builder import build, sample
from rubik_dataset.conventions import LABEL_COVISIBLE
from rubik_dataset.geometry import relative_pose
from rubik_dataset.testing import TEST_CONFIG


def _data_files(release_dir: Path) -> dict[str, bytes]:
    return {
        p.relative_to(release_dir).as_posix(): p.read_bytes() for p in sorted((release_dir / "data").rglob("*.parquet"))
    }


# --------------------------------------------------------------------------- pure parts
def _fake_chunks(n=3000, seed=1):
    rng = np.random.default_rng(seed)
    files = [f"samples/CAM/{k:04d}.jpg" for k in range(80)]
    i = rng.integers(0, 79, n)
    j = np.minimum(i + rng.integers(1, 10, n), 79)
    i, j = np.unique(np.stack([i, j], 1)[i < j], axis=0).T
    m = len(i)
    crit = (rng.uniform(0, 100, m), rng.uniform(1, 7, m), rng.uniform(0, 180, m))
    return files, i, j, crit


def test_sampler_is_order_and_chunk_independent_and_records_shortfall():
    files, i, j, (o, s, a) = _fake_chunks()
    boxes = paper_boxes()

    def run(order, chunk):
        sm = sample.BoxSampler(boxes, pairs_per_box=10, seed=5)
        for c in range(0, len(order), chunk):
            k = order[c : c + chunk]
            sm.add("scene-a", i[k], j[k], files, o[k], s[k], a[k])
        return sm

    ref = run(np.arange(len(i)), 100)
    other = run(np.random.default_rng(0).permutation(len(i)), 37)
    r1, r2 = ref.result(), other.result()
    assert list(r1["pair_id"]) == list(r2["pair_id"]) and ref.counts_json() == other.counts_json()
    # bins and boxes of the sample agree with the core
    box = assign_box(assign_bins(r1["overlap_pct"], r1["scale_ratio"], r1["viewpoint_deg"]), boxes)
    assert np.array_equal(np.ma.filled(box, -1), r1["box"])
    # shortfall bookkeeping: sampled = min(requested, available), and the result has exactly that many
    counts = {c["box"]: c for c in ref.counts_json()}
    expected = assign_box(assign_bins(o, s, a), boxes)
    for b in boxes:
        avail = int((np.ma.filled(expected, -1) == b.id).sum())
        assert counts[b.id]["available"] == avail
        assert counts[b.id]["sampled"] == min(10, avail) == int((r1["box"] == b.id).sum())
        assert counts[b.id]["shortfall"] == 10 - min(10, avail)
    assert any(c["shortfall"] > 0 for c in counts.values()) and any(c["shortfall"] == 0 for c in counts.values())
    # another seed gives another sample
    other_seed = sample.BoxSampler(boxes, 10, seed=6)
    other_seed.add("scene-a", i, j, files, o, s, a)
    assert list(other_seed.result()["pair_id"]) != list(r1["pair_id"])


def test_sampler_is_uniform():
    # one box, 200 candidates, 20 sampled: over 400 seeds every candidate is picked ~10 % of the time
    box = (Box(1, 2, 0, 0),)
    n = 200
    files = [f"im{k}.jpg" for k in range(n + 1)]
    i, j = np.arange(n), np.arange(1, n + 1)
    o, s, a = np.full(n, 50.0), np.full(n, 1.2), np.full(n, 10.0)
    hits = np.zeros(n)
    for seed in range(400):
        sm = sample.BoxSampler(box, 20, seed)
        sm.add("s", i, j, files, o, s, a)
        hits[sm.result()["i"]] += 1
    freq = hits / 400
    assert abs(freq.mean() - 0.1) < 1e-12
    assert freq.min() > 0.03 and freq.max() < 0.19  # binomial(400, 0.1): sd 1.5 %
    # no position bias: first and second half are picked equally often
    assert abs(freq[: n // 2].mean() - freq[n // 2 :].mean()) < 0.01


def test_parquet_writer_is_deterministic(tmp_path):
    t = pa.table({"a": np.arange(1000), "b": [f"x{k}" for k in range(1000)]})
    release_io.write_parquet(t, tmp_path / "1.parquet")
    time.sleep(1.1)
    release_io.write_parquet(t, tmp_path / "2.parquet")
    assert (tmp_path / "1.parquet").read_bytes() == (tmp_path / "2.parquet").read_bytes()
    assert pq.ParquetFile(tmp_path / "1.parquet").metadata.num_row_groups == 4  # 256-row groups


def test_card_front_matter_and_placeholders():
    text = card.render_card(
        split="test",
        counts={"pairs": 12, "images": 5, "depth": 5},
        version="9.9.9",
        boxes=paper_boxes(),
        box_counts=[{"box": 1, "requested": 5, "available": 3, "sampled": 3, "shortfall": 2}],
        scenes=["scene-0001"],
        config={"pairs_per_box": 5, "seed": 0, "resolution": [40, 30]},
        stats={},
    )
    meta = yaml.safe_load(text.split("---\n")[1])
    assert [c["config_name"] for c in meta["configs"]] == ["pairs", "images", "depth"]
    assert meta["configs"][0]["data_files"][0] == {"split": "test", "path": "data/pairs/test-*.parquet"}
    feats = {d["config_name"]: d["features"] for d in meta["dataset_info"]}
    assert feats["pairs"] == schema.hf_features_yaml("pairs")
    assert not card.PLACEHOLDER.search(text) and "| 1 | 60–80 | 1.0–1.5 | 0–30 | 5 | 3 | 3 | 2 |" in text
    assert "Loiseau" in text and "non-commercial" in text
    with pytest.raises(ValueError, match="nope"):
        card.render({}, template="hello {{ nope }}")


def test_card_quotes_the_label_fidelity_of_its_preset():
    """The card's fidelity paragraph quotes the published measurement of the release's preset,
    and that file is what bench_fidelity's summary of benchmarks/results/fidelity.json gives
    (re-run `bench_fidelity.py --publish` when the measurement changes)."""
    import importlib.util

    from rubik_dataset.resources import label_fidelity

    bench = Path(__file__).resolve().parents[1] / "benchmarks"
    spec = importlib.util.spec_from_file_location("bench_fidelity", bench / "bench_fidelity.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    measured = json.loads((bench / "results" / "fidelity.json").read_text())
    assert label_fidelity() == json.loads(json.dumps(mod.published_summary(measured)))
    fid = label_fidelity()["presets"]
    for preset, other in (("robust", "paper"), ("paper", "robust")):
        text = card.fidelity_text(preset)
        assert f"`{preset}` test **{fid[preset]['as released']['box_agreement_pct']:g} %**" in text
        assert f"the `{other}` preset: {fid[other]['as released']['box_agreement_pct']:g} %" in text
    assert "no published fidelity" in card.fidelity_text("exact")


# --------------------------------------------------------------------------- end to end
def test_release_layout_manifest_and_boxes(release_dir):
    man = json.loads((release_dir / schema.MANIFEST_FILE).read_text())
    assert man["format_version"] == schema.RELEASE_FORMAT_VERSION and man["release_version"] == "0.0.0-test"
    assert man["split"] == "custom" and man["scenes"] and man["config"]["pairs_per_box"] == 8
    on_disk = {p.relative_to(release_dir).as_posix() for p in release_dir.rglob("*") if p.is_file()}
    assert on_disk - {schema.MANIFEST_FILE} == set(man["files"])
    for rel, info in man["files"].items():
        assert schema.sha256_file(release_dir / rel) == info["sha256"], rel
    for c in ("pairs", "images", "depth"):
        assert list((release_dir / "data" / c).glob("custom-*.parquet")), c
    bj = json.loads((release_dir / schema.BOXES_FILE).read_text())
    assert boxes_from_json(bj["boxes"]) == paper_boxes()
    pairs = pq.read_table(release_dir / "data" / "pairs").to_pandas()
    per_box = pairs.groupby("box").size().to_dict()
    for c in bj["counts"]:
        assert c["sampled"] == min(8, c["available"]) == per_box.get(c["box"], 0) == c["in_release"]
    assert sum(c["sampled"] for c in bj["counts"]) == len(pairs) == man["counts"]["pairs"]
    # the tiny world cannot fill every box: the shortfall is recorded
    assert any(c["shortfall"] > 0 for c in bj["counts"])
    assert man["counts"]["n_candidates"] <= man["counts"]["n_pairs_total"]


def test_rows_are_self_consistent(release_dir):
    t = pq.read_table(release_dir / "data" / "pairs")
    rows = t.to_pylist()
    assert len(rows) > 8
    ids = [r["pair_id"] for r in rows]
    assert len(set(ids)) == len(ids)
    assert [(r["box"], r["pair_id"]) for r in rows] == sorted((r["box"], r["pair_id"]) for r in rows)
    for r in rows:
        assert r["pair_id"] == schema.make_pair_id(r["image1"], r["image2"])
        l1, l2 = schema.decode_labels_png(r["covis1"]), schema.decode_labels_png(r["covis2"])
        assert l1.shape == l2.shape == (r["label_height"], r["label_width"])
        assert set(np.unique(l1)) <= {0, 1, 2, 3}
        cov = (l1 == LABEL_COVISIBLE).sum() + (l2 == LABEL_COVISIBLE).sum()
        assert r["overlap_pct"] == pytest.approx(100.0 * cov / (l1.size + l2.size), abs=1e-9)
        T = relative_pose(np.array(r["cam1_from_world"]), np.array(r["cam2_from_world"]))
        np.testing.assert_allclose(np.array(r["cam2_from_cam1"]), T, atol=1e-12)
        assert r["split"] == "custom" and r["timestamp1"] > 0
    crit = [np.array([r[k] for r in rows]) for k in ("overlap_pct", "scale_ratio", "viewpoint_deg")]
    bins = assign_bins(*crit)
    for b, k in zip(bins, ("overlap_bin", "scale_bin", "angle_bin")):
        assert np.array_equal(np.ma.filled(b, -1), [r[k] for r in rows]), k
    assert np.array_equal(np.ma.filled(assign_box(bins), -1), [r["box"] for r in rows])
    # images/depth configs cover exactly the images of the pairs
    used = {r["image1"] for r in rows} | {r["image2"] for r in rows}
    images = pq.read_table(release_dir / "data" / "images").column("image").to_pylist()
    depth = pq.read_table(release_dir / "data" / "depth").to_pylist()
    assert set(images) == used and images == sorted(images)
    assert {d["image"] for d in depth} == used
    d0 = schema.decode_depth(depth[0]["depth"])
    assert d0.shape == (depth[0]["depth_height"], depth[0]["depth_width"]) and np.nanmax(d0) > 0


def test_load_dataset_with_declared_features(release_dir, tmp_path):
    import datasets

    ds = datasets.load_dataset(str(release_dir), split="custom", cache_dir=str(tmp_path))
    assert ds.features == schema.hf_features("pairs")
    n = pq.read_metadata(next((release_dir / "data" / "pairs").glob("*.parquet"))).num_rows
    assert len(ds) >= n
    row = ds[0]
    assert np.asarray(row["covis1"]).shape == (row["label_height"], row["label_width"])
    assert np.asarray(row["cam2_from_cam1"]).shape == (4, 4)
    dep = datasets.load_dataset(str(release_dir), "depth", split="custom", cache_dir=str(tmp_path))
    assert dep.features == schema.hf_features("depth")
    img = datasets.load_dataset(str(release_dir), "images", split="custom", cache_dir=str(tmp_path))
    assert img.features == schema.hf_features("images")


def test_plain_readers_without_the_package(release_dir):
    code = f"""
import sys, duckdb, polars as pl, pyarrow.parquet as pq
d = {str(release_dir / "data" / "pairs")!r}
n_duck = duckdb.sql(f"select count(*) from '{{d}}/*.parquet'").fetchall()[0][0]
boxes = duckdb.sql(f"select count(distinct box) from '{{d}}/*.parquet'").fetchall()[0][0]
df = pl.read_parquet(d + "/*.parquet")
t = pq.read_table(d)
assert n_duck == df.height == t.num_rows > 0 and boxes > 0
assert df["cam2_from_cam1"].to_list()[0][3] == [0.0, 0.0, 0.0, 1.0]
assert "rubik_dataset" not in sys.modules
print(n_duck)
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd="/")
    assert r.returncode == 0, r.stderr
    assert int(r.stdout) == pq.read_table(release_dir / "data" / "pairs").num_rows


def test_rebuild_gives_identical_data_files(release_dir, world_root, work_dir, session_dir):
    again = build.main(world_root, session_dir / "release-again", conf=TEST_CONFIG, work_dir=work_dir, progress=False)
    assert _data_files(again) == _data_files(release_dir)
    assert (again / "README.md").read_bytes() == (release_dir / "README.md").read_bytes()


def test_pruning_keeps_every_covisible_pair_of_the_world(release_dir, work_dir):
    """On the world: every pair the pruning dropped has exactly zero co-visible pixels."""
    from rubik_dataset.builder import criteria, pairs

    man = json.loads((release_dir / schema.MANIFEST_FILE).read_text())
    pairs_dir = work_dir / "pairs" / man["stages"]["pairs"]
    depth_cache = work_dir / "depth" / man["stages"]["depth"]["key"]
    total_pruned = 0
    for scene in man["scenes"]:
        images = pairs.read_scene_images(pairs_dir / scene / pairs.IMAGES_FILE)
        kept = np.zeros((len(images),) * 2, bool)
        for i, j in pairs.iter_candidates(pairs_dir / scene, 10_000):
            kept[i, j] = True
        i, j = np.triu_indices(len(images), 1)
        drop = ~kept[i, j]
        i, j = i[drop], j[drop]
        total_pruned += len(i)
        keep = np.random.default_rng(0).permutation(len(i))[:400]  # a fixed sample keeps CI cheap
        i, j = i[np.sort(keep)], j[np.sort(keep)]
        maps = criteria.SceneMaps(images, depth_cache)
        for a in range(0, len(i), 64):
            c = maps.criteria(i[a : a + 64], j[a : a + 64], criteria.LabelParams())
            assert np.all(c["overlap_pct"] == 0), (scene, c["overlap_pct"].max())
    assert total_pruned > 0.2 * man["counts"]["n_pairs_total"]


def test_killed_dense_stage_resumes_to_the_same_release(release_dir, world_root, work_dir, session_dir):
    """SIGKILL the build during the dense stage, rerun: identical data files."""
    work2 = session_dir / "work-kill"
    for stage in ("lift", "depth"):  # upstream caches reused; pairs and dense recomputed
        shutil.copytree(work_dir / stage, work2 / stage)
    conf = dataclasses.replace(TEST_CONFIG, chunk_pairs=96)
    out = session_dir / "release-kill"
    cmd = [
        sys.executable,
        "-m",
        "rubik_dataset.builder.build",
        "--root",
        str(world_root),
        "--out",
        str(out),
        "--scenes",
        "all",
        "--depth",
        "truth",
        "--resolution",
        "80x45",
        "--pairs-per-box",
        "8",
        "--chunk-pairs",
        "96",
        "--batch-size",
        str(conf.batch_size),
        "--device",
        "cpu",
        "--version",
        conf.version,
        "--work",
        str(work2),
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.time() + 240
        while time.time() < deadline and proc.poll() is None:
            if len(list((work2 / "dense").rglob("chunk-*.parquet"))) >= 3:
                break
            time.sleep(0.05)
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the build finished before it could be killed"
    done_before = sorted(p.name for p in (work2 / "dense").rglob("chunk-*.parquet"))
    assert done_before and not list((work2 / "dense").rglob("done.json")) and not out.exists()
    mtimes = {p: p.stat().st_mtime_ns for p in (work2 / "dense").rglob("chunk-*.parquet")}
    resumed = build.main(world_root, out, conf=conf, work_dir=work2, progress=False)
    assert all(p.stat().st_mtime_ns == m for p, m in mtimes.items())  # finished chunks were not recomputed
    assert _data_files(resumed) == _data_files(release_dir)
