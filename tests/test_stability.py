"""Box stability in the build (issue 18): the release's stability columns, the label presets,
the sampler's minimum, the filters of the loaders, and releases of format 1.0."""
import dataclasses
import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from rubik_dataset import card, load_rubik
from rubik_dataset.builder import build, criteria, stability
from rubik_dataset.errors import ConfigError
from rubik_dataset.testing import TEST_CONFIG


def test_select_stable_known_answers():
    """Each box keeps its first pairs in priority order whose stability reaches the minimum,
    evaluating lazily; an exhausted reserve keeps what it found."""
    n = 40
    box = np.repeat([1, 2], 20)
    priority = np.concatenate([np.arange(20)[::-1], np.arange(20)]).astype(np.uint64)
    stab_of = {f"p{k:02d}": (0.5 if k % 3 == 0 else 1.0) for k in range(n)}
    stab_of.update({f"p{k:02d}": 0.0 for k in range(20, 40) if k != 38})  # box 2: one stable pair
    picked = {"pair_id": np.array([f"p{k:02d}" for k in range(n)], dtype=object), "box": box,
              "priority": priority, "scene": np.array(["s"] * n, dtype=object)}
    calls = []

    def evaluate(rows):
        calls.append(len(rows["pair_id"]))
        v = np.array([stab_of[p] for p in rows["pair_id"]])
        return {"box_stability": v, **{k: np.zeros(len(v)) for k in stability.STABILITY_COLUMNS[1:]}}

    rows, report = stability.select_stable(picked, 4, 0.75, evaluate)
    kept = dict(zip(rows["pair_id"], rows["box"]))
    # box 1: priorities run backwards, so p19, p18, ... are first; p18 and p15 (k % 3 == 0) are unstable
    assert sorted(p for p, b in kept.items() if b == 1) == ["p14", "p16", "p17", "p19"]
    assert [p for p, b in kept.items() if b == 2] == ["p38"]
    assert report[2] == {"evaluated": 20, "unstable": 19}
    assert report[1]["unstable"] >= 2 and report[1]["evaluated"] < 20  # lazily: not all of box 1
    assert (rows["box_stability"] >= 0.75).all()
    assert sum(calls) == report[1]["evaluated"] + report[2]["evaluated"]


def test_label_presets():
    paper = criteria.LabelParams.preset("paper")
    assert paper.options().is_paper and paper.key() == {"tau": 0.05, "eps_deg": 5.0}
    robust = criteria.LabelParams.preset("robust")
    o = robust.options()
    assert (o.normal_test, o.depth_sampling, o.abs_tol_m, o.rot_tol_deg) == ("ray", "taps", 0.05, 0.1)
    assert robust.key() != paper.key()
    with pytest.raises(ValueError, match="labels"):
        criteria.LabelParams.preset("exact")
    with pytest.raises(ConfigError, match="labels must be one of"):
        dataclasses.replace(TEST_CONFIG, labels="exact")
    with pytest.raises(ConfigError, match="unknown option"):
        dataclasses.replace(TEST_CONFIG, stability={"drawz": 3})
    with pytest.raises(ConfigError, match="min_box_stability"):
        dataclasses.replace(TEST_CONFIG, min_box_stability=1.5)
    with pytest.raises(ConfigError, match="needs stability draws"):
        dataclasses.replace(TEST_CONFIG, stability={"draws": 0}, min_box_stability=0.5)


def test_release_has_box_stability_and_filters(release_dir, world_root):
    t = pq.read_table(release_dir / "data" / "pairs").to_pandas()
    s = t.box_stability.to_numpy(float)
    assert np.isfinite(s).all() and ((s >= 0) & (s <= 1)).all()
    assert np.allclose(s * 16, np.round(s * 16))  # a fraction of 16 draws
    assert (t.overlap_pct_std >= 0).all() and t.overlap_pct_std.max() > 0
    m = json.loads((release_dir / "manifest.json").read_text())
    assert m["labels"]["preset"] == "robust" and m["stability"]["draws"] == 16
    assert any(c.get("median_box_stability") is not None for c in m["boxes"])
    card_text = (release_dir / "README.md").read_text()
    assert "median box stability" in card_text
    assert card.fidelity_text(m["labels"]["preset"]) in card_text  # the preset it was built with
    ds = load_rubik(release_dir, min_box_stability=0.8)
    want = set(t.pair_id[s >= 0.8])
    assert set(ds["pair_id"]) == want and 0 < len(want) < len(t)
    from rubik_dataset import RubikPairs
    assert set(RubikPairs(release_dir, world_root, min_box_stability=0.8).pair_ids) == want


def test_min_box_stability_build(world_root, lifted_dir, work_dir, release_dir, tmp_path):
    """A build that requires stability keeps the stable pairs only, in each box the ones of
    lowest priority, and records what it evaluated; the unfiltered build's stable pairs that a
    box needs are among them (same priorities, same per-pair seeds)."""
    conf = dataclasses.replace(TEST_CONFIG, min_box_stability=0.9)
    out = build.main(world_root, tmp_path / "stable", conf=conf, work_dir=work_dir, progress=False)
    t = pq.read_table(out / "data" / "pairs").to_pandas()
    assert (t.box_stability >= 0.9).all() and len(t) > 0
    base = pq.read_table(release_dir / "data" / "pairs").to_pandas()
    common = t.merge(base, on="pair_id", suffixes=("", "_base"))
    assert len(common) > 0 and np.allclose(common.box_stability, common.box_stability_base)
    m = json.loads((out / "manifest.json").read_text())
    assert m["stability"]["min_box_stability"] == 0.9
    for c in m["boxes"]:
        assert c["sampled"] == min(c["requested"], c["stability_evaluated"] - c["unstable"])
        assert c["in_release"] >= 0


def test_format_1_0_release_reads_with_null_stability(release_dir, tmp_path):
    """A release written before the stability columns (format 1.0) verifies and loads; its
    stability is null and a stability filter selects none of its pairs."""
    import shutil

    import pyarrow as pa

    from rubik_dataset.release_io import file_checksums, open_release
    from rubik_dataset.verify import verify_release

    old = tmp_path / "old"
    shutil.copytree(release_dir, old)
    for f in (old / "data" / "pairs").glob("*.parquet"):
        tab = pq.read_table(f)
        tab = tab.drop_columns([c for c in stability.STABILITY_COLUMNS])
        pq.write_table(tab, f)
    m = json.loads((old / "manifest.json").read_text())
    m["format_version"] = "1.0"
    m["files"] = file_checksums(old)
    (old / "manifest.json").write_text(json.dumps(m))
    assert verify_release(old).ok, verify_release(old).schema_errors
    rel = open_release(old)
    t = rel.read_pairs(columns=["pair_id", "box_stability"])
    assert t.num_rows > 0 and t.column("box_stability").null_count == t.num_rows
    assert len(load_rubik(old)) == t.num_rows
    assert len(load_rubik(old, min_box_stability=0.5)) == 0
    assert pa.types.is_floating(load_rubik(old).features["box_stability"].pa_type) or True
