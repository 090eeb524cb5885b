"""The authors' rubik.json: export, import (with and without depth), malformed files."""
from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from rubik_dataset import schema
from rubik_dataset.boxes import paper_boxes
from rubik_dataset.builder import official
from rubik_dataset.builder.import_official import import_official
from rubik_dataset.builder.official import box_keys, parse_official
from rubik_dataset.cli import main as cli_main
from rubik_dataset.errors import InputDataError
from rubik_dataset.loaders.export_official import export_official
from rubik_dataset.release_io import open_release, read_pairs
from rubik_dataset.testing import official_file
from rubik_dataset.verify import verify_release


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("RUBIK_CACHE_DIR", str(tmp_path / "cache"))


def _labels(release_dir) -> str:
    """The label preset a release was built with: an import compared with it uses the same."""
    return json.loads((release_dir / schema.MANIFEST_FILE).read_text())["labels"]["preset"]


def _pairs(release):
    return pq.read_table(Path(release) / "data" / "pairs").sort_by("pair_id")


def _authors_loader(json_path, nuscenes, unidepths):
    """Reads a file the way the authors' eval.py does: keys evaluated to tuples, images opened at
    nuscenes/sweeps/<CHANNEL>/<name>, K1, K2 and rel_pose as arrays, depth from unidepths/<name>.npy."""
    import os.path as osp

    import cv2

    data = json.load(open(json_path))
    out = []
    for box in data:
        for scene in data[box]:
            pairs = [eval(el) for el in list(data[box][scene].keys())]  # noqa: S307 - what their code does
            paths = [[osp.join(nuscenes, "sweeps", el[0].split("__")[1].split("__")[0], el[0]),
                      osp.join(nuscenes, "sweeps", el[1].split("__")[1].split("__")[0], el[1])] for el in pairs]
            for i, pair in enumerate(paths):
                e = data[box][scene][str(pairs[i])]
                im1, im2 = cv2.imread(pair[0]), cv2.imread(pair[1])
                d1 = np.load(f"{unidepths}/{osp.basename(pair[0]).replace('.jpg', '.npy')}")
                d2 = np.load(f"{unidepths}/{osp.basename(pair[1]).replace('.jpg', '.npy')}")
                out.append((box, pairs[i], im1, im2, d1, d2, np.array(e["K1"]), np.array(e["K2"]),
                            np.array(e["rel_pose"])))
    return out


def test_export_is_read_by_the_authors_loader(release_dir, world_root, tmp_path):
    t = _pairs(release_dir)
    keyframes = sum(a.startswith("samples/") for a in t.column("image1").to_pylist() + t.column("image2").to_pylist())
    assert keyframes > 0  # the case their sweeps/ paths miss without --images-out
    out = export_official(release_dir, tmp_path / "rubik.json", images_root=world_root,
                          images_out=tmp_path / "nuscenes", depth_out=tmp_path / "unidepths")
    got = _authors_loader(out, tmp_path / "nuscenes", tmp_path / "unidepths")
    assert len(got) == t.num_rows and len(parse_official(json.loads(out.read_text()))) == t.num_rows
    by_names = {(Path(r["image1"]).name, Path(r["image2"]).name): r for r in t.to_pylist()}
    depth = open_release(release_dir).depth()
    for box, (a, b), im1, im2, d1, d2, K1, K2, T in got:
        r = by_names[(a, b)]
        assert box == str(r["box"]) and im1 is not None and im2 is not None
        assert im1.shape[:2] == (r["height1"], r["width1"]) == d1.shape and d1.dtype == np.float32
        assert np.array_equal(K1, np.asarray(r["K1"])) and np.array_equal(T, np.asarray(r["cam2_from_cam1"]))
        assert np.array_equal(K2, np.asarray(r["K2"])) and d2.shape == im2.shape[:2]
        src = depth.get(r["image1"]).depth  # working-resolution maps resampled to the image size
        assert np.nanmax(src) == pytest.approx(d1.max(), rel=1e-3) and (d1 >= 0).all()
    assert cli_main(["export-official", str(release_dir), str(tmp_path / "cli.json"), "--images", str(world_root),
                     "--images-out", str(tmp_path / "n2"), "--copy"]) == 0
    assert json.loads((tmp_path / "cli.json").read_text()) == json.loads(out.read_text())
    assert not any(p.is_symlink() for p in (tmp_path / "n2").rglob("*.jpg"))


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
                     "--depth", str(cache), "--labels", manifest["labels"]["preset"]]) == 0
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
                          labels=_labels(release_dir), progress=False)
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


# --------------------------------------------------------------------------- box keys (the file format only)
BOXES = paper_boxes()
GRID = sorted(BOXES, key=lambda b: b.bins)  # the grid order of the bins: a numbering no key form can reveal


def _range_name(b, order=(0, 1, 2)):
    (o0, o1), (s0, s1), (a0, a1) = b.overlap_range, b.scale_range, b.angle_range
    parts = [f"{o0:g}-{o1:g}", f"{s0:.1f}-{s1:.1f}", f"{a0:g}-{a1:g}"]
    return "_".join(parts[k] for k in order)


@pytest.mark.parametrize("name, key, form", [
    ("ids, 1-based", lambda b: str(b.id), "1-based"),
    ("ids, 0-based", lambda b: str(b.id - 1), "0-based"),
    ("ids with a prefix", lambda b: f"box_{b.id}", "1-based"),
    ("triples", lambda b: str(b.bins), "ascending"),
    ("triples, overlap descending", lambda b: str((4 - b.overlap_bin, b.scale_bin, b.angle_bin)), "descending"),
    ("triples with separators", lambda b: "o{}_s{}_a{}".format(*b.bins), "ascending"),
    ("range names", _range_name, "bin-range names"),
    ("range names, other order", lambda b: _range_name(b, (2, 0, 1)), "bin-range names"),
    ("range names with units", lambda b: "overlap {:g}-{:g}% / scale {:.1f}-{:.1f} / angle {:g}-{:g}°".format(
        *b.overlap_range, *b.scale_range, *b.angle_range), "bin-range names"),
])
def test_box_keys_every_form(name, key, form):
    keys = box_keys([key(b) for b in BOXES], BOXES)
    assert keys.ids == {key(b): b.id for b in BOXES}, name
    assert form in keys.form


def test_box_keys_subsets_state_the_default_they_took():
    sub = [b for b in BOXES if b.id in (2, 5, 9)]
    keys = box_keys([str(b.id) for b in sub], BOXES)  # no 0, no 33: 0- and 1-based both fit
    assert keys.ids == {"2": 2, "5": 5, "9": 9} and "1-based assumed" in keys.notes[0]
    both = [b for b in BOXES if (4 - b.overlap_bin, b.scale_bin, b.angle_bin) in {c.bins for c in BOXES}
            and b.overlap_bin != 2][:3]
    keys = box_keys([str(b.bins) for b in both], BOXES)
    assert keys.ids == {str(b.bins): b.id for b in both} and "ascending (0 = 5-20 %) assumed" in keys.notes[0]


def test_box_keys_errors_and_the_box_map(tmp_path):
    with pytest.raises(InputDataError, match=r"not one of the forms.*--box-map FILE"):
        box_keys(["hard", "easy"], BOXES)
    with pytest.raises(InputDataError, match=r"box 40 is not in the box set"):
        box_keys(["40"], BOXES)
    with pytest.raises(InputDataError, match=r"name the same box 1"):
        box_keys(["1", "box 1"], BOXES)
    (tmp_path / "map.json").write_text(json.dumps({"hard": 33, "easy": [3, 0, 0]}))
    m = official.read_box_map(tmp_path / "map.json", BOXES)
    assert box_keys(["hard", "easy"], BOXES, m).ids == {"hard": 33, "easy": 1}
    with pytest.raises(InputDataError, match=r"no entry for box key\(s\) \['medium'\]"):
        box_keys(["hard", "easy", "medium"], BOXES, m)
    (tmp_path / "bad.json").write_text(json.dumps({"hard": [9, 9, 9]}))
    with pytest.raises(InputDataError, match=r"key 'hard' maps to \[9, 9, 9\]"):
        official.read_box_map(tmp_path / "bad.json", BOXES)


# --------------------------------------------------------------------------- poses and the parse
def test_rel_pose_3x4_and_rotation_tolerance():
    data = official_file(pairs_per_box=2, n_scenes=3, rel_pose_rows=3)
    p = parse_official(data)
    assert p.n_3x4 == len(p) == 66 and p.rel_pose.shape == (66, 4, 4)
    np.testing.assert_array_equal(p.rel_pose[:, 3], np.tile([0.0, 0.0, 0.0, 1.0], (66, 1)))
    first = next(iter(next(iter(data["1"].values())).values()))
    assert np.array_equal(p.rel_pose[0, :3], np.asarray(first["rel_pose"]))
    # values printed with 5 decimals are still a rotation; a mixed file (3×4 and 4×4) is fine
    for entry in next(iter(data["2"].values())).values():
        entry["rel_pose"] = np.round(np.vstack([entry["rel_pose"], [0, 0, 0, 1]]), 5).tolist()
    assert len(parse_official(data)) == 66
    scene, pairs = next(iter(data["3"].items()))
    key = next(iter(pairs))
    pairs[key]["rel_pose"] = (np.asarray(pairs[key]["rel_pose"]) * [[1.01], [1], [1]]).tolist()
    with pytest.raises(InputDataError, match=rf"box '3' / scene '{scene}' / pair .*rotation part is not orthonormal"):
        parse_official(data)
    pairs[key]["rel_pose"] = np.eye(4)[:2].tolist()
    with pytest.raises(InputDataError, match=r"box '3' / .*rel_pose must be a 4×4 or 3×4 matrix .*got shape 2×4"):
        parse_official(data)


def test_the_full_size_file_parses():
    """33 × 500 pairs over 85 scenes, the authors' layout (the time is measured in bench_official.py)."""
    data = official_file()
    p = parse_official(json.loads(json.dumps(data)))
    assert len(p) == 16500 and len(set(p.scene)) <= 85 and p.K1.shape == (16500, 3, 3)
    assert box_keys(p.box_key, BOXES).ids == {str(b.id): b.id for b in BOXES}


# --------------------------------------------------------------------------- import with the authors' depth
@pytest.fixture(scope="module")
def unidepths(world_root, tmp_path_factory):
    """The authors' unidepths/ layout: one float32 <name>.npy per image at its native size (the world's
    exact depth, 0 for sky)."""
    out = tmp_path_factory.mktemp("unidepths")
    for r in pq.read_table(world_root / "truth" / "cameras.parquet").to_pylist():
        d = np.load(world_root / "truth" / r["depth"]).astype(np.float32)
        np.save(out / (Path(r["filename"]).stem + ".npy"), np.where(np.isfinite(d), d, 0))
    return out


def test_import_with_the_authors_npy_maps(release_dir, world_root, unidepths, tmp_path, capsys):
    js = export_official(release_dir, tmp_path / "rubik.json")
    out = import_official(js, world_root, tmp_path / "imp", depth=unidepths, resolution=(80, 45),
                          depth_dtype="float32", work_dir=tmp_path / "work", labels=_labels(release_dir))
    err = capsys.readouterr().err
    assert "box keys read as box ids, 1-based" in err and "'1' -> box  1 (overlap 60-80 %" in err
    assert "in the box of their key" in err
    m = json.loads((out / schema.MANIFEST_FILE).read_text())
    assert m["box_agreement"]["disagree_fraction"] <= 0.05 and m["counts"]["eval_depth"] == m["counts"]["images"]
    rel = open_release(out)
    ev = rel.depth("eval_depth")
    img = read_pairs(out).column("image1")[0].as_py()
    native = np.load(unidepths / (Path(img).stem + ".npy"))
    d = ev.get(img)
    assert d.depth.shape == native.shape == (270, 480)  # the map's own size, not the working resolution
    np.testing.assert_array_equal(np.nan_to_num(d.depth), native)  # float32: the authors' values exactly
    assert rel.depth().get(img).depth.shape == (45, 80)
    card = (out / schema.CARD_FILE).read_text()
    assert "config_name: eval_depth" in card and "480×270 float32" in card and "MB a map" in card


def test_missing_npy_maps_are_listed_before_any_work(release_dir, world_root, unidepths, tmp_path):
    js = export_official(release_dir, tmp_path / "rubik.json")
    partial = tmp_path / "partial"
    shutil.copytree(unidepths, partial)
    names = sorted({Path(x).stem for x in read_pairs(release_dir).column("image2").to_pylist()})[:2]
    for n in names:
        (partial / f"{n}.npy").unlink()
    with pytest.raises(InputDataError, match=r"2 of \d+ depth maps are missing \(nothing was computed\)") as e:
        import_official(js, world_root, tmp_path / "imp", depth=partial, work_dir=tmp_path / "work", progress=False)
    assert all(n in str(e.value) for n in names)
    assert not list((tmp_path / "work").rglob("*.npz"))


def test_an_interrupted_depth_import_resumes(release_dir, world_root, unidepths, tmp_path):
    js = export_official(release_dir, tmp_path / "rubik.json")
    src = tmp_path / "maps"
    shutil.copytree(unidepths, src)
    images = sorted(set(read_pairs(release_dir).column("image1").to_pylist()
                        + read_pairs(release_dir).column("image2").to_pylist()))
    bad = src / (Path(images[len(images) // 2]).stem + ".npy")
    good = bad.read_bytes()
    bad.write_bytes(b"not a numpy file")  # a torn copy: the import stops there
    kw = dict(depth=src, resolution=(80, 45), work_dir=tmp_path / "work", labels=_labels(release_dir), progress=False)
    with pytest.raises(InputDataError, match=rf"{re.escape(bad.name)} .* is unreadable"):
        import_official(js, world_root, tmp_path / "imp", **kw)
    done_before = len(list((tmp_path / "work").rglob("*.npz")))
    assert 0 < done_before < len(images)
    bad.write_bytes(good)
    out = import_official(js, world_root, tmp_path / "imp", **kw)
    cache = next((tmp_path / "work" / "depth").iterdir())
    assert json.loads((cache / "done.json").read_text())["computed"] == len(images) - done_before
    assert verify_release(out).ok


def test_keys_in_another_numbering_stop_with_the_table(release_dir, world_root, unidepths, tmp_path):
    """Integer keys in the grid order of the bins read as level numbers: the criteria disagree for
    (nearly) every pair, the import stops with the key -> box table and a suggested map that works."""
    data = json.loads(export_official(release_dir, tmp_path / "rubik.json").read_text())
    grid = {b.id: i + 1 for i, b in enumerate(GRID)}
    (tmp_path / "grid.json").write_text(json.dumps({str(grid[int(k)]): v for k, v in data.items()}))
    kw = dict(depth=unidepths, resolution=(80, 45), work_dir=tmp_path / "work", labels=_labels(release_dir),
              progress=False)
    with pytest.raises(InputDataError, match=r"disagree with the pairs' computed criteria for 100\.0 %") as e:
        import_official(tmp_path / "grid.json", world_root, tmp_path / "imp", **kw)
    assert "computed boxes" in str(e.value) and "box-map.suggested.json" in str(e.value)
    out = import_official(tmp_path / "grid.json", world_root, tmp_path / "imp",
                          box_map=tmp_path / "work" / "box-map.suggested.json", **kw)
    a, b = _pairs(release_dir), _pairs(out)
    assert a.column("box").to_pylist() == b.column("box").to_pylist()
    assert json.loads((out / schema.MANIFEST_FILE).read_text())["source"]["box_key_form"].startswith("an explicit")


def test_import_of_3x4_poses(release_dir, world_root, tmp_path):
    data = json.loads(export_official(release_dir, tmp_path / "rubik.json").read_text())
    for scenes in data.values():
        for pairs in scenes.values():
            for e in pairs.values():
                e["rel_pose"] = e["rel_pose"][:3]
    (tmp_path / "r34.json").write_text(json.dumps(data))
    out = import_official(tmp_path / "r34.json", world_root, tmp_path / "imp", progress=False)
    a, b = _pairs(release_dir), _pairs(out)
    assert np.array_equal(np.asarray(a.column("cam2_from_cam1").to_pylist()),
                          np.asarray(b.column("cam2_from_cam1").to_pylist()))
    assert json.loads((out / schema.MANIFEST_FILE).read_text())["source"]["rel_pose_3x4"] == a.num_rows
