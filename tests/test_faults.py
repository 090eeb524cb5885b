"""Fault injection: one test per way a hostile (or unlucky) user can break things, each asserting
the exact outcome — an error that names the file / pair / option, or the right result. The
page behind it: docs/failure.md."""
from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

import rubik_dataset as rb
from rubik_dataset import caching, release_io, stage
from rubik_dataset.builder import build
from rubik_dataset.builder.depth import stage as depth_stage
from rubik_dataset.cli import main as cli
from rubik_dataset.errors import ConfigError, InputDataError, LockError, ReleaseError, RubikError, StaleStageError
from rubik_dataset.evaluation import predictions, results, run
from rubik_dataset.testing import TEST_CONFIG, TEST_PRESET
from rubik_dataset.world import synth

K = np.array([[100.0, 0, 49.5], [0, 100.0, 29.5], [0, 0, 1]])


# --------------------------------------------------------------------------- helpers
@pytest.fixture
def rel_copy(release_dir, tmp_path):
    return Path(shutil.copytree(release_dir, tmp_path / "release"))


def _flip_byte(path: Path, offset_frac: float = 0.5) -> None:
    data = bytearray(path.read_bytes())
    data[int(len(data) * offset_frac)] ^= 0x10
    path.write_bytes(bytes(data))


def _pairs_file(release: Path) -> Path:
    return next((release / "data" / "pairs").glob("*.parquet"))


def _truncate(path: Path, keep: float = 0.29) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


def _world_copy(world_root: Path, dst: Path, *private: str) -> Path:
    """A copy of the world made of symlinks to the session's files (cheap), with real copies of
    the files in `private` (the ones a test damages: damaging a link would damage the original)."""
    shutil.copytree(world_root, dst, copy_function=os.symlink)
    for rel in private:
        (dst / rel).unlink()
        shutil.copy2(world_root / rel, dst / rel)
    return dst


def _first_image(release: Path) -> str:
    return pq.read_table(_pairs_file(release), columns=["image1"]).column("image1")[0].as_py()


# --------------------------------------------------------------------------- the release gate
def test_flipped_byte_in_pairs_is_refused_by_load_rubik(rel_copy):
    _flip_byte(_pairs_file(rel_copy))
    with pytest.raises(ReleaseError, match=r"checksum mismatch: data/pairs/"):
        rb.load_rubik(rel_copy)


def test_flipped_byte_in_pairs_is_refused_by_eval(rel_copy, world_root, tmp_path, capsys):
    _flip_byte(_pairs_file(rel_copy))
    rc = cli(["eval", "--release", str(rel_copy), "--images", str(world_root), "--method", "oracle",
              "--out", str(tmp_path / "o.parquet")])
    assert rc == 1 and "failed verification: checksum mismatch: data/pairs/" in capsys.readouterr().err
    assert not (tmp_path / "o.parquet").exists()


def test_unsupported_format_version_is_refused_by_eval(rel_copy, world_root, tmp_path, capsys):
    m = json.loads((rel_copy / "manifest.json").read_text())
    m["format_version"] = "2.0"
    (rel_copy / "manifest.json").write_text(json.dumps(m))
    rc = cli(["eval", "--release", str(rel_copy), "--images", str(world_root), "--method", "oracle",
              "--out", str(tmp_path / "o.parquet")])
    assert rc == 1 and "format version '2.0' is not supported" in capsys.readouterr().err


def test_unlisted_shard_after_a_verified_load_fails_the_gate(rel_copy):
    n = len(rb.load_rubik(rel_copy, columns=["pair_id"]))  # verified, stamp cached
    src = _pairs_file(rel_copy)
    shutil.copy(src, src.with_name("custom-00001-of-00001.parquet"))
    with pytest.raises(ReleaseError, match=r"file not in the manifest: data/pairs/custom-00001-of-00001.parquet"):
        rb.load_rubik(rel_copy, columns=["pair_id"])
    with pytest.raises(ReleaseError, match="file not in the manifest"):
        rb.RubikPairs(rel_copy, "/")
    assert n > 0


def test_missing_file_is_refused(rel_copy):
    next((rel_copy / "data" / "images").glob("*.parquet")).unlink()
    with pytest.raises(ReleaseError, match=r"missing file: data/images/"):
        rb.load_rubik(rel_copy)


def test_manifest_counts_are_cross_checked(rel_copy):
    m = json.loads((rel_copy / "manifest.json").read_text())
    m["counts"]["pairs"] += 5
    (rel_copy / "manifest.json").write_text(json.dumps(m))
    rep = rb.verify_release(rel_copy)
    assert any(e.startswith("manifest says") and "pairs rows" in e for e in rep.errors), rep.errors


def test_boxes_json_counts_are_cross_checked(rel_copy):
    bj = json.loads((rel_copy / "boxes.json").read_text())
    bj["counts"][0]["in_release"] += 1
    (rel_copy / "boxes.json").write_text(json.dumps(bj))
    rep = rb.verify_release(rel_copy, checksums=False)
    assert any("boxes.json says" in e for e in rep.errors), rep.errors


def test_a_full_disk_for_the_arrow_cache_is_a_clear_error(rel_copy, tmp_path, monkeypatch):
    """The memory-mapped cache is about the release's size: a disk that fills up while it is
    written gives an error naming the release, the folder and RUBIK_CACHE_DIR, and leaves no
    partial file behind (the next call writes it from the start)."""
    import errno

    real = pa.ipc.new_file

    def full_disk(sink, schema):
        writer = real(sink, schema)

        class Full:
            def __enter__(self):
                return self

            def __exit__(self, *exc):
                writer.close()

            def write_table(self, t):
                raise OSError(errno.ENOSPC, "No space left on device")
        return Full()

    cache = tmp_path / "cache"
    monkeypatch.setattr(pa.ipc, "new_file", full_disk)
    with pytest.raises(ReleaseError, match=r"cannot write the memory-mapped cache.*RUBIK_CACHE_DIR") as e:
        release_io.open_release(rel_copy).arrow_path(cache=cache)
    assert str(rel_copy) in str(e.value) and str(cache) in str(e.value)
    assert list(cache.iterdir()) == []
    monkeypatch.setattr(pa.ipc, "new_file", real)
    path = release_io.open_release(rel_copy).arrow_path(cache=cache)
    assert pa.ipc.open_file(pa.memory_map(str(path))).read_all().num_rows == len(release_io.read_pairs(rel_copy))


def test_unknown_box_ids_are_an_error_not_an_empty_dataset(release_dir):
    with pytest.raises(ReleaseError, match=r"boxes \[77\] are not in this release's box set"):
        rb.load_rubik(release_dir, boxes=[1, 77])
    with pytest.raises(ReleaseError, match=r"boxes \[77\]"):
        rb.RubikPairs(release_dir, "/", boxes=[77])


# --------------------------------------------------------------------------- environment and flags
@pytest.mark.parametrize("var,value", [("RUBIK_VERIFY", "sometimes"), ("RUBIK_COVIS_BACKEND", "fast"),
                                       ("RUBIK_NATIVE_KERNEL", "sse9")])
def test_bad_environment_values_stop_before_any_stage(var, value, monkeypatch, tmp_path, capsys):
    monkeypatch.setenv(var, value)
    rc = cli(["synth", "--out", str(tmp_path / "w"), "--scenes", "1"])
    err = capsys.readouterr().err
    assert rc == 1 and f"environment variable {var}='{value}'" in err and not (tmp_path / "w").exists()


@pytest.mark.parametrize("argv,phrase", [
    (["build", "--root", "R", "--out", "O", "--batch-size", "0"], "expected an integer >= 1, got 0"),
    (["build", "--root", "R", "--out", "O", "--pairs-per-box", "-3"], "expected an integer >= 1, got -3"),
    (["build", "--root", "R", "--out", "O", "--resolution", "400by225"], "expected WxH"),
    (["eval", "--release", "R", "--images", "I", "--method", "sift", "--out", "o", "--limit", "0"],
     "expected an integer >= 1, got 0"),
    (["eval", "--release", "R", "--images", "I", "--method", "sift", "--out", "o", "--threshold-px", "-1"],
     "expected a finite number > 0.0"),
    (["show", "R", "--images", "I", "--index", "0", "--alpha", "3"], "expected a finite number >= 0.0 and <= 1.0"),
])
def test_bad_flag_values_are_one_line_usage_errors(argv, phrase, capsys):
    with pytest.raises(SystemExit) as e:
        cli(argv)
    err = capsys.readouterr().err
    assert e.value.code == 2 and phrase in err and "Traceback" not in err


def test_bad_boxes_json_names_the_file(world_root, tmp_path, capsys):
    bad = tmp_path / "boxes.json"
    bad.write_text("{not json")
    rc = cli(["build", "--root", str(world_root), "--out", str(tmp_path / "r"), "--scenes", "all",
              "--depth", "truth", "--boxes", str(bad)])
    assert rc == 1 and f"boxes file {bad} is unreadable" in capsys.readouterr().err
    rc = cli(["build", "--root", str(world_root), "--out", str(tmp_path / "r"), "--scenes", "all",
              "--depth", "truth", "--boxes", str(tmp_path / "nope.json")])
    assert rc == 1 and "nope.json not found" in capsys.readouterr().err


@pytest.mark.parametrize("conf,phrase", [("{bad json", "not valid JSON"), ("scale=1", "unknown option(s) ['scale']")])
def test_bad_depth_options_are_one_line_errors(world_root, lifted_dir, tmp_path, conf, phrase, capsys):
    rc = cli(["depth", "--root", str(world_root), "--lifted", str(lifted_dir), "--out", str(tmp_path / "d"),
              "--depth", "truth", "--depth-conf", conf])
    err = capsys.readouterr().err
    assert rc == 1 and phrase in err and "Traceback" not in err


def test_an_unwritable_output_is_one_line_before_any_compute(world_root, tmp_path, capsys):
    rc = cli(["build", "--root", str(world_root), "--out", "/proc/rubik-no/release", "--scenes", "all",
              "--depth", "truth", "--work", str(tmp_path / "w")])
    err = capsys.readouterr().err
    assert rc == 1 and "/proc/rubik-no" in err and "Traceback" not in err
    assert not (tmp_path / "w").exists() or not any((tmp_path / "w").rglob("poses.parquet"))


def test_an_internal_error_is_one_line_with_the_debug_hint(monkeypatch, capsys):
    from rubik_dataset import cli as cli_mod

    def boom():
        raise ValueError("an unexpected shape")

    assert cli_mod._run(boom, "rubik test") == 1
    err = capsys.readouterr().err
    assert "internal error: ValueError: an unexpected shape" in err and "RUBIK_DEBUG=1" in err


# --------------------------------------------------------------------------- images
def test_truncated_jpeg_is_an_error_in_the_loaders(release_dir, world_root, tmp_path):
    name = _first_image(release_dir)
    world = _world_copy(world_root, tmp_path / "world", name)
    _truncate(world / name)
    ds = rb.RubikPairs(release_dir, world, with_masks=False)
    with pytest.raises(InputDataError, match=re.escape(f"{world / name} is a truncated JPEG")):
        ds[0]


def test_truncated_jpeg_is_an_error_in_eval(release_dir, world_root, tmp_path, capsys):
    name = _first_image(release_dir)
    world = _world_copy(world_root, tmp_path / "world", name)
    _truncate(world / name)
    rc = cli(["eval", "--release", str(release_dir), "--images", str(world), "--method", "sift", "--limit", "1",
              "--out", str(tmp_path / "s.parquet")])
    assert rc == 1 and f"{world / name} is a truncated JPEG" in capsys.readouterr().err


def test_truncated_jpeg_is_refused_by_the_lift(world_root, tmp_path):
    from rubik_dataset.builder import lift

    rel = sorted(p.relative_to(world_root).as_posix() for p in (world_root / "samples").rglob("*.jpg"))[3]
    world = _world_copy(world_root, tmp_path / "world", rel)
    victim = world / rel
    _truncate(victim)
    with pytest.raises(InputDataError, match=re.escape(f"{victim} is a truncated JPEG")):
        lift.main(world, tmp_path / "lift", progress=False)


def test_truncated_jpeg_is_an_error_in_show(release_dir, world_root, tmp_path, capsys):
    name = _first_image(release_dir)
    world = _world_copy(world_root, tmp_path / "world", name)
    _truncate(world / name)
    rc = cli(["show", str(release_dir), "--images", str(world), "--index", "0", "--out", str(tmp_path / "p.png")])
    assert rc == 1 and "is a truncated JPEG" in capsys.readouterr().err


def test_resized_images_are_refused_by_eval_and_loaders(release_dir, world_root, tmp_path):
    import cv2

    name = _first_image(release_dir)
    world = _world_copy(world_root, tmp_path / "world", name)
    img = cv2.imread(str(world / name))
    cv2.imwrite(str(world / name), cv2.resize(img, (img.shape[1] // 2, img.shape[0] // 2)))
    with pytest.raises(InputDataError, match="but the release/tables say"):
        rb.RubikPairs(release_dir, world, with_masks=False)[0]
    with pytest.raises(InputDataError, match=re.escape(str(world / name)) + r" is \d+×\d+ but the release"):
        run.main(release_dir, world, "sift", tmp_path / "s.parquet", limit=1)


def test_an_empty_image_file_is_named(tmp_path):
    from rubik_dataset.images import read_rgb

    (tmp_path / "a.jpg").write_bytes(b"")
    with pytest.raises(InputDataError, match=re.escape(f"{tmp_path / 'a.jpg'} is empty")):
        read_rgb(tmp_path / "a.jpg")


# --------------------------------------------------------------------------- stage caches
@pytest.fixture(scope="module")
def other_world(tmp_path_factory) -> Path:
    """Another tiny world under the same scene name (synth-0000): a different seed."""
    return synth.main(tmp_path_factory.mktemp("other") / "world", scenes=1, seed=7, width=160, height=90,
                      duration=0.5, workers=2, progress=False)


def test_another_worlds_work_folder_is_refused_not_reused(other_world, work_dir, tmp_path):
    with pytest.raises(StaleStageError, match=r"stale lift cache: it was computed from other inputs or settings: "
                                              r"inputs\.(images|tables)"):
        build.main(other_world, tmp_path / "release", conf=TEST_CONFIG, work_dir=work_dir, progress=False)
    assert not (tmp_path / "release").exists()


def test_a_changed_image_makes_its_depth_map_stale(world_root, lifted_dir, tmp_path):
    names = [it.request.filename for it in depth_stage.lifted_images(world_root, lifted_dir)[:3]]
    world = _world_copy(world_root, tmp_path / "world", names[1])
    run_ = dict(provider="truth", resolution=(40, 23), progress=False, images=names)
    cache = depth_stage.main(world, lifted_dir, tmp_path / "d", **run_)
    stamps = {n: depth_stage.map_path(cache, n).stat().st_mtime_ns for n in names}
    os.utime(world / names[1], ns=(1, 1))  # a new file under the same name
    with pytest.raises(StaleStageError, match=r"1 cached map\(s\) were computed from other image files \(e.g. "
                                              + re.escape(names[1])):
        depth_stage.main(world, lifted_dir, tmp_path / "d", **run_)
    depth_stage.main(world, lifted_dir, tmp_path / "d", refresh=True, **run_)
    after = {n: depth_stage.map_path(cache, n).stat().st_mtime_ns for n in names}
    assert after[names[1]] != stamps[names[1]] and all(after[n] == stamps[n] for n in (names[0], names[2]))


def test_a_stage_folder_with_other_settings_is_refused_and_refresh_clears_it(tmp_path):
    sd = stage.StageDir(tmp_path / "s", "pairs", {"prune": True}).open()
    (sd.path / "candidates.parquet").write_bytes(b"x")
    sd.finish({"n": 1})
    with pytest.raises(StaleStageError, match=r"stale pairs cache: .*prune"):
        stage.StageDir(tmp_path / "s", "pairs", {"prune": False}).open()
    fresh = stage.StageDir(tmp_path / "s", "pairs", {"prune": False}, refresh=True).open()
    assert fresh.done() is None and not (fresh.path / "candidates.parquet").exists()


def test_a_folder_of_unknown_provenance_is_refused(tmp_path):
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "chunk-000000.parquet").write_bytes(b"x")
    with pytest.raises(StaleStageError, match=r"no config.json saying what they were computed from"):
        stage.StageDir(tmp_path / "s", "dense", {"k": 1}).open()


@pytest.mark.parametrize("name", ["config.json", "done.json"])
def test_a_torn_marker_is_an_error_naming_it(tmp_path, name):
    sd = stage.StageDir(tmp_path / "s", "lift", {"k": 1}).open()
    sd.finish({"status": "ok"})
    (sd.path / name).write_text('{"status": "o')
    with pytest.raises(RubikError, match=re.escape(f"{sd.path / name} is damaged") + ".*delete it and rerun"):
        stage.StageDir(tmp_path / "s", "lift", {"k": 1}).open().done()


def test_leftover_temporaries_are_removed_on_the_next_run(tmp_path):
    sd = stage.StageDir(tmp_path / "s", "dense", {"k": 1}).open()
    (sd.path / "chunk-000003.parquet.tmp12345").write_bytes(b"partial")
    stage.StageDir(tmp_path / "s", "dense", {"k": 1}).open()
    assert not list(sd.path.glob("*.tmp*"))


def test_a_damaged_depth_map_is_named(tmp_path):
    path = depth_stage.map_path(tmp_path, "samples/CAM_FRONT/a.jpg")
    depth_stage.save_record(path, np.ones((4, 5), np.float32), np.zeros((4, 5, 3), np.float32), K)
    _truncate(path, 0.5)
    with pytest.raises(InputDataError, match=re.escape(f"depth map {path} of image samples/CAM_FRONT/a.jpg is "
                                                       "unreadable")):
        depth_stage.load_depth(tmp_path, "samples/CAM_FRONT/a.jpg")


def test_json_read_of_a_torn_file_names_it(tmp_path):
    (tmp_path / "x.json").write_text("[1, 2")
    with pytest.raises(RubikError, match=re.escape(f"index {tmp_path / 'x.json'} is damaged")):
        caching.read_json(tmp_path / "x.json", "index")


# --------------------------------------------------------------------------- outputs and concurrency
def test_a_second_build_on_the_same_output_fails_at_once(world_root, work_dir, tmp_path):
    out = tmp_path / "release"
    with stage.lock(out, "release output"):
        with pytest.raises(LockError, match=re.escape(f"release output {out} is in use by pid {os.getpid()} on ")):
            build.main(world_root, out, conf=TEST_CONFIG, work_dir=work_dir, progress=False)


def test_two_concurrent_builds_one_fails_the_other_is_complete(world_root, lifted_dir, work_dir, release_dir,
                                                               tmp_path):
    work = tmp_path / "work"
    shutil.copytree(work_dir / "lift", work / "lift")
    shutil.copytree(work_dir / "depth", work / "depth")
    out = tmp_path / "release"
    cmd = [sys.executable, "-m", "rubik_dataset.builder.build", "--root", str(world_root), "--out", str(out),
           "--scenes", "all", "--depth", "truth", "--resolution", "80x45", "--pairs-per-box", "8",
           "--chunk-pairs", "512", "--batch-size", "32", "--device", "cpu", "--version", "0.0.0-test",
           "--work", str(work)]
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    outs = [p.communicate(timeout=600) for p in procs]
    codes = sorted(p.returncode for p in procs)
    assert codes == [0, 1], (codes, [o[1][-500:] for o in outs])
    loser = next(o[1] for p, o in zip(procs, outs) if p.returncode == 1)
    assert "is in use by pid" in loser
    assert rb.verify_release(out).ok
    names = {p.name for p in (release_dir / "data" / "pairs").iterdir()}
    assert {p.name for p in (out / "data" / "pairs").iterdir()} == names


def test_an_existing_release_is_replaced_only_with_overwrite(release_dir, world_root, work_dir):
    with pytest.raises(RubikError, match=r"already holds a release \(version 0.0.0-test, \d+ pairs, built .*"
                                         r"pass --overwrite"):
        build.main(world_root, release_dir, conf=TEST_CONFIG, work_dir=work_dir, progress=False)


def test_a_non_release_output_folder_is_refused(world_root, work_dir, tmp_path):
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "notes.txt").write_text("mine")
    with pytest.raises(RubikError, match="is not empty and is not a RUBIK release"):
        build.main(world_root, tmp_path / "out", conf=TEST_CONFIG, work_dir=work_dir, progress=False,
                   overwrite=True)
    assert (tmp_path / "out" / "notes.txt").read_text() == "mine"


def test_staging_leftovers_of_a_killed_run_are_removed(tmp_path):
    out = tmp_path / "release"
    (tmp_path / "release.partial-999").mkdir()
    (tmp_path / "release.partial-999" / "junk").write_text("x")
    with release_io.output_lock(out):
        pass
    assert not (tmp_path / "release.partial-999").exists()


def test_the_build_summary_names_empty_and_short_boxes(tmp_path):
    counts = [{"box": 1, "requested": 8, "available": 8, "sampled": 8, "shortfall": 0, "in_release": 8},
              {"box": 2, "requested": 8, "available": 3, "sampled": 3, "shortfall": 5, "in_release": 3},
              {"box": 3, "requested": 8, "available": 0, "sampled": 0, "shortfall": 8, "in_release": 0}]
    text = build.build_summary(11, counts, {"n_candidates": 40, "n_pairs_total": 90}, {"s-9": "too few"}, tmp_path)
    assert "11 pairs in 2 of 3 boxes" in text and "1 box(es) have no pair: 3" in text
    assert "fell short of 8 pairs: 2 (3)" in text and "s-9: too few" in text


# --------------------------------------------------------------------------- evaluation
@pytest.fixture
def finished_eval(release_dir, world_root, tmp_path):
    out = tmp_path / "o.parquet"
    run.main(release_dir, world_root, "oracle", out, limit=3)
    return out


@pytest.mark.parametrize("change,phrase", [
    (dict(matcher_conf={"noise_px": 30}), "matcher_conf"),
    (dict(threshold_px=50.0), "threshold_px"),
    (dict(pose_mode="pixel"), "pose_mode"),
])
def test_eval_resume_with_other_settings_is_refused(release_dir, world_root, finished_eval, change, phrase):
    with pytest.raises(RubikError, match=rf"computed with other settings: {phrase}=.*pass --overwrite"):
        run.main(release_dir, world_root, "oracle", finished_eval, limit=3, **change)
    run.main(release_dir, world_root, "oracle", finished_eval, limit=3, overwrite=True, **change)


def test_eval_resume_on_another_release_is_refused(release_dir, rel_copy, world_root, finished_eval):
    m = json.loads((rel_copy / "manifest.json").read_text())
    m["release_version"] = "9.9.9"  # another release (its manifest, hence identity, differs)
    (rel_copy / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(RubikError, match="it scores another release"):
        run.main(rel_copy, world_root, "oracle", finished_eval, limit=3)


def test_a_torn_last_journal_line_is_recomputed(release_dir, world_root, finished_eval, tmp_path):
    header = results.read_header(finished_eval)
    rows = pq.read_table(finished_eval).to_pylist()
    out = tmp_path / "j.parquet"
    results.journal_path(out).write_text("\n".join([json.dumps({"header": header})] + [json.dumps(rows[0])])
                                         + "\n" + json.dumps(rows[1])[:25])
    run.main(release_dir, world_root, "oracle", out, limit=3)
    got = pq.read_table(out).to_pylist()
    assert [r["pair_id"] for r in got] == [r["pair_id"] for r in rows] and not results.journal_path(out).exists()


def test_a_damaged_middle_journal_line_is_an_error(release_dir, world_root, finished_eval, tmp_path):
    header = results.read_header(finished_eval)
    rows = pq.read_table(finished_eval).to_pylist()
    out = tmp_path / "j.parquet"
    results.journal_path(out).write_text("\n".join([json.dumps({"header": header}), "{garbage",
                                                    json.dumps(rows[1])]) + "\n")
    with pytest.raises(RubikError, match=r"line 2 is damaged"):
        run.main(release_dir, world_root, "oracle", out, limit=3)


def test_an_empty_predictions_file_is_refused(release_dir, tmp_path):
    p = tmp_path / "empty.parquet"
    pq.write_table(pa.table({"pair_id": pa.array([], pa.string()), "R": pa.array([], pa.list_(pa.float64())),
                             "t": pa.array([], pa.list_(pa.float64()))}), p)
    with pytest.raises(InputDataError, match="has no rows"):
        predictions.main(release_dir, p, tmp_path / "o.parquet")


def test_an_all_zero_rotation_is_a_failure_not_identity(release_dir, tmp_path):
    pid = pq.read_table(_pairs_file(release_dir), columns=["pair_id"]).column("pair_id")[0].as_py()
    p = tmp_path / "zero.parquet"
    pq.write_table(pa.table({"pair_id": [pid], "R": [[0.0] * 9], "t": [[0.0, 0.0, 1.0]]}), p)
    out = predictions.main(release_dir, p, tmp_path / "o.parquet", boxes=None)
    row = next(r for r in pq.read_table(out).to_pylist() if r["pair_id"] == pid)
    assert row["error"].startswith("predicted R is not a rotation") and not row["success"]
    assert np.isinf(row["rot_err_deg"])


# --------------------------------------------------------------------------- API inputs
def test_a_scaled_K_is_refused_by_the_core():
    D = np.full((60, 100), 10.0)
    with pytest.raises(ValueError, match=r"K1: expected a pinhole matrix"):
        rb.pair_criteria(D, D, 2 * K, K, np.eye(4))


def test_a_scaled_rotation_is_refused_by_the_core():
    D = np.full((60, 100), 10.0)
    T = np.eye(4)
    T[:3, :3] *= 0.5
    with pytest.raises(ValueError, match="rotation part is not orthonormal"):
        rb.pair_criteria(D, D, K, K, T)


@pytest.mark.parametrize("resize", [0, 1, (0, 10), (10, -1), 2.5])
def test_rubikpairs_refuses_degenerate_resizes(release_dir, world_root, resize):
    with pytest.raises(ConfigError, match="resize"):
        rb.RubikPairs(release_dir, world_root, resize=resize)


def test_rubikpairs_needs_an_image_folder(release_dir, tmp_path):
    with pytest.raises(InputDataError, match=re.escape(f"image_root {tmp_path / 'none'} is not a folder")):
        rb.RubikPairs(release_dir, tmp_path / "none")


def test_with_depth_on_a_release_without_depth_is_named(release_dir, tmp_path):
    from rubik_dataset.testing import write_test_release

    t = pq.read_table(_pairs_file(release_dir))
    bare = write_test_release(tmp_path / "bare", t.to_pylist()[:2], depth=None, split="custom")
    with pytest.raises(ReleaseError, match="no depth config"):
        rb.RubikPairs(bare, "/", with_depth=True)


def test_the_truth_provider_outside_an_embedded_world_is_named(tmp_path):
    from rubik_dataset.builder.depth.base import ImageRequest
    from rubik_dataset.builder.depth.registry import make_provider

    prov = make_provider("truth", None, tmp_path)
    with pytest.raises(InputDataError, match=r"truth/cameras.parquet not found: the truth provider only works"):
        prov.predict([ImageRequest("a.jpg", tmp_path, (10, 10), K)], None)


def test_torch_threads_are_left_as_they_were_by_the_world(tmp_path):
    before = torch.get_num_threads()
    synth.main(tmp_path / "w", scenes=1, seed=1, width=64, height=36, duration=0.2, progress=False)
    assert torch.get_num_threads() == before


def test_the_test_preset_is_what_the_suite_builds(world_root):
    rows = pq.read_table(world_root / "truth" / "cameras.parquet", columns=["width"]).column("width").to_pylist()
    assert set(rows) == {TEST_PRESET["width"]}
