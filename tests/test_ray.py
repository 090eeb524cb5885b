"""The Ray executor on a local Ray instance (`ray.init(num_cpus=2)`): the same release as the local
executor, a worker killed with SIGKILL mid-stage is retried, a killed driver resumes on rerun, and
a rejected scene is recorded without stopping the others."""
from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

ray = pytest.importorskip("ray")  # an optional extra; `make install` installs it

from rubik_dataset.builder import build, lift  # noqa: E402
from rubik_dataset.builder.ray_executor import RayExecutor  # noqa: E402
from rubik_dataset.testing import TEST_CONFIG  # noqa: E402

pytestmark = pytest.mark.slow


def _data_files(release_dir: Path) -> dict[str, bytes]:
    """Every file the manifest checksums (data, boxes.json, the card)."""
    return {p.relative_to(release_dir).as_posix(): p.read_bytes() for p in sorted(release_dir.rglob("*"))
            if p.is_file() and p.name != "manifest.json"}


@pytest.fixture(scope="module")
def ray_executor():
    ex = RayExecutor(num_cpus=2, object_store_memory=200 * 1024 * 1024)
    yield ex
    ray.shutdown()


@pytest.fixture
def lift_only_work(release_dir, lifted_dir, work_dir, tmp_path):
    """A work folder holding the session's lift only: every later stage runs again."""
    work = tmp_path / "work"
    dst = build.lift_folder(work, TEST_CONFIG)
    shutil.copytree(lifted_dir, dst)
    return work


def test_ray_build_is_byte_identical_to_the_local_one(release_dir, world_root, lift_only_work, tmp_path,
                                                      ray_executor):
    out = build.main(world_root, tmp_path / "release-ray", conf=TEST_CONFIG, work_dir=lift_only_work,
                     progress=False, executor=ray_executor)
    assert _data_files(out) == _data_files(release_dir)
    stages = json.loads((out / "manifest.json").read_text())["build"]["executor_stages"]
    assert stages["dense"]["units"] >= 2 and stages["depth"]["units"] >= 1 and stages["pairs"]["units"] == 1


def test_a_killed_worker_is_retried_and_the_release_is_identical(release_dir, world_root, lift_only_work, tmp_path,
                                                                 ray_executor):
    conf = dataclasses.replace(TEST_CONFIG, chunk_pairs=256)  # ~25 units: one is running when we look
    killed, errors = [], []

    def killer():  # kill a worker that has been in a dense unit for a while: mid-computation
        deadline, seen = time.time() + 240, set()
        while time.time() < deadline and not killed:
            running = set(ray_executor.running_unit_pids("dense"))
            for pid in running & seen:
                try:
                    os.kill(pid, signal.SIGKILL)
                    killed.append(pid)
                    break
                except ProcessLookupError:
                    pass
            seen = running
            time.sleep(0.1)

    t = threading.Thread(target=killer, daemon=True)
    t.start()
    try:
        out = build.main(world_root, tmp_path / "release-kill", conf=conf, work_dir=lift_only_work, progress=False,
                         executor=ray_executor)
    except Exception as e:  # noqa: BLE001 - reported below with the kill state
        errors.append(e)
    t.join(timeout=5)
    assert killed, "no dense unit was seen running"
    assert not errors, errors
    assert _data_files(out) == _data_files(release_dir)
    stages = json.loads((out / "manifest.json").read_text())["build"]["executor_stages"]
    assert stages["dense"]["retries"] >= 1


def test_a_killed_driver_resumes_on_rerun(release_dir, world_root, lift_only_work, tmp_path, ray_executor):
    out = tmp_path / "release-driver"
    cmd = [sys.executable, "-m", "rubik_dataset.builder.build", "--root", str(world_root), "--out", str(out),
           "--scenes", "all", "--depth", "truth", "--resolution", "80x45", "--pairs-per-box", "8",
           "--chunk-pairs", "64", "--batch-size", str(TEST_CONFIG.batch_size), "--device", "cpu",
           "--version", TEST_CONFIG.version, "--work", str(lift_only_work), "--executor", "ray"]
    env = {**os.environ, "RAY_ADDRESS": ""}  # its own local instance, not the test's
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
                            env=env)
    try:
        deadline = time.time() + 300
        while time.time() < deadline and proc.poll() is None:
            if len(list((lift_only_work / "dense").rglob("chunk-*.parquet"))) >= 3:
                break
            time.sleep(0.05)
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)  # the driver only: its units die with its Ray instance
        proc.wait()
        time.sleep(1)
        try:
            os.killpg(proc.pid, signal.SIGKILL)  # Ray's helper processes left behind by the dead driver
        except ProcessLookupError:
            pass
    assert proc.returncode == -signal.SIGKILL, "the build finished before it could be killed"
    done = list((lift_only_work / "dense").rglob("chunk-*.parquet"))
    assert done and not out.exists()
    mtimes = {p: p.stat().st_mtime_ns for p in done}
    conf = dataclasses.replace(TEST_CONFIG, chunk_pairs=64)
    resumed = build.main(world_root, out, conf=conf, work_dir=lift_only_work, progress=False, executor=ray_executor)
    assert all(p.stat().st_mtime_ns == m for p, m in mtimes.items())  # finished chunks were not recomputed
    assert _data_files(resumed) == _data_files(release_dir)


def test_a_rejected_scene_is_recorded_on_ray(world_root, tmp_path, ray_executor):
    conf = lift.LiftConfig.from_dict({"min_inliers": 100_000})  # rejected before its SfM: cheap
    out = lift.main(world_root, tmp_path / "lift", conf=conf, progress=False, executor=ray_executor)
    assert out and all(st["status"] == "rejected" and "fewer than 100000" in st["reason"] for st in out.values())
    for scene in out:
        saved, _ = lift.load_lifted(tmp_path / "lift", scene)
        assert saved["reason"] == out[scene]["reason"]
