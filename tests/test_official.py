"""The authors' rubik.json: export, import (with and without depth), malformed files."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from rubik_dataset import schema
from rubik_dataset.builder.import_official import import_official
from rubik_dataset.builder.official import parse_official
from rubik_dataset.cli import main as cli_main
from rubik_dataset.errors import InputDataError
from rubik_dataset.loaders.export_official import export_official
from rubik_dataset.release_io import read_pairs
from rubik_dataset.verify import verify_release


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("RUBIK_CACHE_DIR", str(tmp_path / "cache"))


def _pairs(release):
    return pq.read_table(Path(release) / "data" / "pairs").sort_by("pair_id")


def test_export_writes_the_authors_format(release_dir, tmp_path):
    out = export_official(release_dir, tmp_path / "rubik.json")
    data = json.loads(out.read_text())
    t = _pairs(release_dir)
    assert sorted(data) == sorted({str(b) for b in t.column("box").to_pylist()})
    n = 0
    for box, scenes in data.items():
        for scene, pairs in scenes.items():
            for key, entry in pairs.items():
                a, b = eval(key)  # how the authors' eval.py reads the keys
                assert Path(a).name == a and a.split("__")[1].startswith("CAM_")
                assert np.asarray(entry["K1"]).shape == (3, 3) and np.asarray(entry["rel_pose"]).shape == (4, 4)
                n += 1
    assert n == t.num_rows and len(parse_official(data)) == n


def test_round_trip_without_depth(release_dir, world_root, tmp_path):
    js = export_official(release_dir, tmp_path / "rubik.json")
    out = import_official(js, world_root, tmp_path / "imported", progress=False)
    assert verify_release(out).ok
    a, b = _pairs(release_dir), _pairs(out)
    for col in ("pair_id", "scene", "image1", "image2", "box", "overlap_bin", "scale_bin", "angle_bin",
                "width1", "height2", "channel1", "timestamp2"):
        assert a.column(col).to_pylist() == b.column(col).to_pylist(), col
    for col in ("K1", "K2", "cam2_from_cam1"):
        assert np.array_equal(np.asarray(a.column(col).to_pylist()), np.asarray(b.column(col).to_pylist())), col
    assert b.column("overlap_pct").null_count == b.num_rows and b.column("covis1").null_count == b.num_rows
    assert b.column("cam1_from_world").null_count == b.num_rows  # not part of the authors' file
    # exporting the import gives the same file content
    again = export_official(out, tmp_path / "again.json")
    assert json.loads(again.read_text()) == json.loads(js.read_text())
    assert cli_main(["export-official", str(out), str(tmp_path / "cli.json")]) == 0
    assert json.loads((tmp_path / "cli.json").read_text()) == json.loads(js.read_text())


def test_import_with_the_builders_depth_reproduces_criteria_and_maps(release_dir, world_root, work_dir, tmp_path):
    manifest = json.loads((release_dir / schema.MANIFEST_FILE).read_text())
    cache = work_dir / "depth" / manifest["stages"]["depth"]["key"]
    js = export_official(release_dir, tmp_path / "rubik.json")
    assert cli_main(["import-official", str(js), "--root", str(world_root), "--out", str(tmp_path / "imp"),
                     "--depth", str(cache)]) == 0
    a, b = _pairs(release_dir), _pairs(tmp_path / "imp")
    # same depth, normals and core; batches differ from the builder's, and the core may take its
    # compiled or eager path by batch size, so allow a few threshold pixels to flip
    np.testing.assert_allclose(b.column("overlap_pct").to_numpy(), a.column("overlap_pct").to_numpy(), atol=0.2)
    for col in ("scale_ratio", "viewpoint_deg"):
        np.testing.assert_allclose(b.column(col).to_numpy(), a.column(col).to_numpy(), rtol=1e-2, atol=0.05,
                                   err_msg=col)
    for k in range(0, a.num_rows, max(1, a.num_rows // 7)):
        la = schema.decode_labels_png(a.column("covis1")[k].as_py())
        lb = schema.decode_labels_png(b.column("covis1")[k].as_py())
        assert la.shape == lb.shape and (la == lb).mean() > 0.995
    manifest = json.loads((tmp_path / "imp" / schema.MANIFEST_FILE).read_text())
    assert manifest["counts"]["criteria_outside_their_box"] <= 0.02 * a.num_rows  # pairs on a bin edge may flip
    assert manifest["counts"]["depth"] == manifest["counts"]["images"]


def test_hand_written_file_with_npy_depth(release_dir, world_root, tmp_path):
    """A file written by hand in the authors' layout, bin-triple box keys, and depth given as the
    authors' per-image .npy maps (here: the release's own depth maps)."""
    t = _pairs(release_dir)
    boxes = json.loads((release_dir / schema.BOXES_FILE).read_text())["boxes"]
    bins = {e["box"]: (e["overlap_bin"], e["scale_bin"], e["angle_bin"]) for e in boxes}
    rows = t.slice(0, 3).to_pylist()
    data: dict = {}
    for r in rows:
        key = f"('{Path(r['image1']).name}', '{Path(r['image2']).name}')"
        data.setdefault(str(bins[r["box"]]), {}).setdefault(r["scene"], {})[key] = {
            "K1": r["K1"], "K2": r["K2"], "rel_pose": r["cam2_from_cam1"]}
    (tmp_path / "rubik.json").write_text(json.dumps(data, indent=1))
    npy = tmp_path / "unidepths"
    npy.mkdir()
    depth = pq.read_table(release_dir / "data" / "depth")
    res = (depth.column("depth_width")[0].as_py(), depth.column("depth_height")[0].as_py())
    for name, blob in zip(depth.column("image").to_pylist(), depth.column("depth").to_pylist()):
        np.save(npy / (Path(name).stem + ".npy"), schema.decode_depth(blob))
    out = import_official(tmp_path / "rubik.json", world_root, tmp_path / "imp", depth=npy, resolution=res,
                          progress=False)
    b = read_pairs(out).sort_by("pair_id")
    ref = t.filter(np.isin(t.column("pair_id").to_numpy(zero_copy_only=False), b.column("pair_id").to_pylist()))
    assert b.column("box").to_pylist() == ref.column("box").to_pylist()
    # same depth; normals recomputed from it instead of the builder's, so close, not identical
    np.testing.assert_allclose(b.column("overlap_pct").to_numpy(), ref.column("overlap_pct").to_numpy(), atol=3.0)
    l_a = schema.decode_labels_png(ref.column("covis1")[0].as_py())
    l_b = schema.decode_labels_png(b.column("covis1")[0].as_py())
    assert l_a.shape == l_b.shape and (l_a == l_b).mean() > 0.9
    assert json.loads(export_official(out, tmp_path / "back.json").read_text()) == data  # keys preserved


def _write(tmp_path, data) -> Path:
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(data) if not isinstance(data, str) else data)
    return p


GOOD = {"K1": np.diag([100.0, 100.0, 1.0]).tolist(), "K2": np.diag([100.0, 100.0, 1.0]).tolist(),
        "rel_pose": np.eye(4).tolist()}
KEY = "('n0__CAM_FRONT__1.jpg', 'n0__CAM_BACK__2.jpg')"


@pytest.mark.parametrize("data, message", [
    ({"1": [KEY]}, r"box '1' must map scene names to pairs \(wrong nesting"),
    ({"1": {"scene-0001": [GOOD]}}, r"box '1' / scene 'scene-0001' must map pair keys"),
    ({"1": {"scene-0001": {KEY: [1, 2]}}}, r"scene 'scene-0001' / pair .*expected an object with K1, K2, rel_pose"),
    ({"1": {"scene-0001": {"img1.jpg": GOOD}}}, r"pair 'img1.jpg'.*not a pair of image names"),
    ({"1": {"scene-0001": {"('a.jpg', 'b.jpg', 'c.jpg')": GOOD}}}, "not a pair of image names"),
    ({"1": {"scene-0001": {"__import__('os')": GOOD}}}, "not a pair of image names"),
    ({"1": {"scene-0001": {KEY: {**GOOD, "rel_pose": (2 * np.eye(4)).tolist()}}}},
     r"box '1' / scene 'scene-0001' / pair .*rel_pose: rotation part is not orthonormal"),
    ({"1": {"scene-0001": {KEY: {**GOOD, "K2": [[1, 0], [0, 1]]}}}}, r"K2 must be a 3×3 matrix"),
    ({"1": {"s": {"('a.jpg', 'b.jpg')": GOOD}}}, r"image name 'a.jpg' does not follow nuScenes"),
    ([1, 2], "expected a non-empty JSON object"),
    ('{"1": {"s": {}}, "1": {}}', "duplicate key"),
])
def test_malformed_files_name_the_box_scene_and_key(tmp_path, world_root, data, message):
    with pytest.raises(InputDataError, match=message):
        import_official(_write(tmp_path, data), world_root, tmp_path / "out", progress=False)


def test_import_errors_for_unknown_boxes_and_missing_images(tmp_path, world_root):
    with pytest.raises(InputDataError, match=r"box keys \['hard'\]: not one of the forms.*--box-map"):
        import_official(_write(tmp_path, {"hard": {"s": {KEY: GOOD}}}), world_root, tmp_path / "o", progress=False)
    with pytest.raises(InputDataError, match=r"box 99 is not in the box set"):
        import_official(_write(tmp_path, {"99": {"s": {KEY: GOOD}}}), world_root, tmp_path / "o", progress=False)
    with pytest.raises(InputDataError, match=r"n0__CAM_FRONT__1.jpg not found under .*sweeps/CAM_FRONT"):
        import_official(_write(tmp_path, {"1": {"s": {KEY: GOOD}}}), world_root, tmp_path / "o", progress=False)
