"""`rubik eval` on a hand-made release (exact street scene) and on the builder's release."""
import json
import math

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from PIL import Image

from rubik_dataset.builder.depth.maps import resize_depth, working_intrinsics
from rubik_dataset.errors import ConfigError, RubikError
from rubik_dataset.evaluation import predictions, results, run
from rubik_dataset.schema import encode_depth, encode_labels_png, make_pair_id
from rubik_dataset.testing import covisible_labels, relative_motion, street_problem, write_test_release

SIZE, DSIZE = (320, 180), (160, 90)
MOTIONS = [(5, (0.5, 0.0, 3.0)), (-8, (-0.6, 0.05, 4.0)), (12, (1.0, 0.0, 2.5)), (3, (0.2, 0.0, 6.0))]


@pytest.fixture(scope="module")
def mini_release(tmp_path_factory):
    """4 pairs of a street scene (2 boxes), exact depth and labels, in the release format."""
    root = tmp_path_factory.mktemp("mini")
    images, release = root / "images", root / "release"
    images.mkdir()
    rng = np.random.default_rng(0)
    pairs, depth = [], []
    for i, (yaw, t) in enumerate(MOTIONS):
        T = relative_motion(yaw, t)
        p = street_problem(5, T=T, size=SIZE, depth_size=DSIZE)
        l1, l2 = covisible_labels(p.K_depth1, T, DSIZE)
        names = [f"samples/CAM_FRONT/p{i}_a.png", f"samples/CAM_FRONT/p{i}_b.png"]
        for n, d in zip(names, (p.depth1, p.depth2)):
            (images / n).parent.mkdir(parents=True, exist_ok=True)
            Image.fromarray(rng.integers(0, 255, (SIZE[1], SIZE[0], 3), dtype=np.uint8)).save(images / n)
            depth.append({"image": n, "depth": encode_depth(d), "depth_width": DSIZE[0], "depth_height": DSIZE[1],
                          "K_depth": p.K_depth1.tolist(), "provider": "exact"})
        box = 1 + i // 2
        pairs.append({
            "pair_id": make_pair_id(*names), "split": "test", "scene": "s0", "image1": names[0], "image2": names[1],
            "channel1": "CAM_FRONT", "channel2": "CAM_FRONT", "timestamp1": i, "timestamp2": i + 1,
            "width1": SIZE[0], "height1": SIZE[1], "width2": SIZE[0], "height2": SIZE[1],
            "K1": p.K1.tolist(), "K2": p.K2.tolist(), "cam1_from_world": np.eye(4).tolist(),
            "cam2_from_world": T.tolist(), "cam2_from_cam1": T.tolist(), "overlap_pct": 70.0, "scale_ratio": 1.2,
            "viewpoint_deg": 10.0, "overlap_bin": 3 if box == 1 else 2, "scale_bin": 0, "angle_bin": 0, "box": box,
            "covis1": encode_labels_png(l1), "covis2": encode_labels_png(l2),
            "label_width": DSIZE[0], "label_height": DSIZE[1]})
    write_test_release(release, pairs, depth)
    return release, images, pairs


def test_oracle_succeeds_everywhere(mini_release, tmp_path):
    release, images, pairs = mini_release
    out = run.main(release, images, "oracle", tmp_path / "oracle.parquet", pose_mode="pixel", scale_method="ransac")
    df = pq.read_table(out).to_pandas()
    assert list(df.columns[:13]) == results.SPEC_COLUMNS
    assert len(df) == 4 and df.success.all() and (df.error == "").all()
    assert (df.rot_err_deg < 0.1).all() and (df.trans_err_m < 0.1).all()
    assert (df.match_ms >= 0).all() and (df.pose_ms > 0).all() and (df.time_ms == df.match_ms).all()
    assert sorted(df.box.unique()) == [1, 2] and (df.n_inliers > 100).all()
    assert not results.journal_path(out).exists()


def test_paper_protocol_and_boxes_filter(mini_release, tmp_path):
    release, images, _ = mini_release
    out = run.main(release, images, "oracle", tmp_path / "o.parquet", boxes="2")
    df = pq.read_table(out).to_pandas()
    assert len(df) == 2 and (df.box == 2).all() and (df.pose_mode == "paper").all()
    # a later run on other boxes adds to the file instead of dropping the earlier rows
    df = pq.read_table(run.main(release, images, "oracle", tmp_path / "o.parquet", boxes="1")).to_pandas()
    assert sorted(df.box) == [1, 1, 2, 2]
    with pytest.raises(RubikError, match="boxes \\[7\\]"):
        run.main(release, images, "oracle", tmp_path / "x.parquet", boxes=[7])


class Flaky:
    """Raises on one pair; counts calls (to check that resumed runs skip finished pairs)."""

    name = "flaky"

    def __init__(self, bad_width=None):
        self.calls = 0

    def match(self, image1, image2):
        self.calls += 1
        if self.calls == 2:
            raise RuntimeError("CUDA out of memory (simulated)")
        return np.zeros((3, 2)), np.zeros((3, 2))


def test_matcher_errors_become_failure_rows_and_runs_resume(mini_release, tmp_path):
    release, images, pairs = mini_release
    out = tmp_path / "flaky.parquet"
    m = Flaky()
    run.main(release, images, m, out, limit=2)
    df = pq.read_table(out).to_pandas()
    assert len(df) == 2 and m.calls == 2
    assert df.error.iloc[1] == "match: RuntimeError: CUDA out of memory (simulated)"
    assert math.isinf(df.rot_err_deg.iloc[1]) and not df.success.any()
    assert df.error.iloc[0].startswith("pose:") and df.n_matches.iloc[0] == 3
    # rerun on all pairs: the two finished ones are not recomputed
    run.main(release, images, m, out)
    assert m.calls == 4 and len(pq.read_table(out)) == 4
    # an interrupted run leaves a journal that the next run continues
    out2 = tmp_path / "j.parquet"
    header = results.read_header(out)  # the same release and settings
    assert header["config"]["method"] == "flaky" and header["config"]["pose_mode"] == "paper"
    done = pq.read_table(out).to_pylist()[:3]
    results.journal_path(out2).write_text("\n".join([json.dumps({"header": header})] + [json.dumps(r) for r in done])
                                      + "\n{\"pair_id\": \"cut")
    m2 = Flaky()
    run.main(release, images, m2, out2)
    assert m2.calls == 1 and len(pq.read_table(out2)) == 4
    # other settings on an unfinished journal: refuse rather than mix
    other = {**header, "config": {**header["config"], "pose_mode": "pixel"}}
    results.journal_path(out2).write_text(json.dumps({"header": other}) + "\n")
    with pytest.raises(RubikError, match="other settings"):
        run.main(release, images, Flaky(), out2)
    run.main(release, images, Flaky(), out2, overwrite=True)


def test_workers_give_the_same_rows(mini_release, tmp_path):
    release, images, _ = mini_release
    a = pq.read_table(run.main(release, images, "oracle", tmp_path / "a.parquet", workers=1)).to_pandas()
    b = pq.read_table(run.main(release, images, "oracle", tmp_path / "b.parquet", workers=2)).to_pandas()
    assert list(a.pair_id) == list(b.pair_id)
    np.testing.assert_allclose(a.rot_err_deg, b.rot_err_deg)
    # scoring in background threads while the next pairs are matched: the same rows, in the same order
    c = pq.read_table(run.main(release, images, "oracle", tmp_path / "c.parquet", scoring_threads=2)).to_pandas()
    assert list(a.pair_id) == list(c.pair_id)
    for col in ("rot_err_deg", "trans_err_m", "scale", "n_inliers"):
        np.testing.assert_array_equal(a[col], c[col])


def test_predictions(mini_release, tmp_path):
    release, _, pairs = mini_release
    T0, T1 = (np.asarray(p["cam2_from_cam1"]) for p in pairs[:2])
    bad = T1.copy()
    bad[:3, 3] += [3.0, 0, 0]  # 3 m off
    rows = [
        {"pair_id": pairs[0]["pair_id"], "R": T0[:3, :3].ravel().tolist(), "t": T0[:3, 3].tolist(), "time_ms": 12.0},
        {"pair_id": pairs[1]["pair_id"], "R": bad[:3, :3].ravel().tolist(), "t": bad[:3, 3].tolist(), "time_ms": 14.0},
        {"pair_id": pairs[2]["pair_id"], "R": [float("nan")] * 9, "t": [0.0, 0.0, 1.0], "time_ms": 1.0},
    ]
    pq.write_table(pa.Table.from_pylist(rows), tmp_path / "preds.parquet")
    out = predictions.main(release, tmp_path / "preds.parquet", tmp_path / "p.parquet", name="DUSt3R")
    df = pq.read_table(out).to_pandas().set_index("pair_id")
    assert df.loc[pairs[0]["pair_id"], "success"] and df.loc[pairs[0]["pair_id"], "rot_err_deg"] < 1e-6
    assert df.loc[pairs[1]["pair_id"], "trans_err_m"] == pytest.approx(3.0)
    assert df.loc[pairs[2]["pair_id"], "error"] == "non-finite prediction"
    assert df.loc[pairs[3]["pair_id"], "error"] == "no prediction for this pair"
    assert (df.method == "DUSt3R").all() and df.success.sum() == 1


def test_cli_eval(mini_release, tmp_path, capsys):
    from rubik_dataset.cli import main

    release, images, _ = mini_release
    rc = main(
        [
            "eval",
            "--release",
            str(release),
            "--images",
            str(images),
            "--method",
            "oracle",
            "--matcher-conf",
            "n_matches=300",
            "noise_px=0.5",
            "--out",
            str(tmp_path / "c.parquet"),
            "--pose-mode",
            "pixel",
            "--scale-method",
            "ransac",
        ]
    )
    assert rc == 0 and "success 100.0 %" in capsys.readouterr().out
    assert main(["eval", "--release", str(release), "--out", str(tmp_path / "d.parquet")]) == 1


# --------------------------------------------------------------------------- on the builder's release
@pytest.mark.slow
def test_oracle_on_the_embedded_world_release(release_dir, world_root, tmp_path):
    out = run.main(release_dir, world_root, "oracle", tmp_path / "oracle.parquet")
    df = pq.read_table(out).to_pandas()
    high = df[df.overlap_bin >= 3]  # overlap 60-100 %
    assert len(high) > 0, "the test release has no high-overlap pair"
    assert high.success.mean() >= 0.95, high[["pair_id", "rot_err_deg", "trans_err_m", "error"]]


@pytest.mark.slow
def test_sift_end_to_end_on_the_embedded_world_release(release_dir, world_root, tmp_path):
    from rubik_dataset.evaluation import report

    out = run.main(release_dir, world_root, "sift", tmp_path / "sift.parquet", limit=20)
    df = pq.read_table(out).to_pandas()
    assert len(df) == min(20, len(df)) and (df.n_matches >= 0).all()
    assert not df.error.str.startswith("match:").any()
    rep = report.main([out], tmp_path / "report", n_boot=50)
    assert (rep / "table_main.csv").exists()


# --------------------------------------------------------------------------- the authors' protocol, end to end
def _authors_pose_and_scale(kpts1, kpts2, K1, K2, depth1, depth2):
    """The authors' eval.py steps in float64, written from their code independently of ours:
    estimate_pose_essential (LoFTR's normalisation, MAGSAC++), backproject_to_3D at the rounded
    pixel of the 1600×900 map, least_squares on the Huber values from scale 1."""
    import cv2
    from scipy.optimize import least_squares

    k1 = (kpts1 - K1[[0, 1], [2, 2]][None]) / K1[[0, 1], [0, 1]][None]
    k2 = (kpts2 - K2[[0, 1], [2, 2]][None]) / K2[[0, 1], [0, 1]][None]
    thr = 0.5 / np.mean([K1[0, 0], K2[1, 1], K1[0, 0], K2[1, 1]])
    E, mask = cv2.findEssentialMat(k1, k2, np.eye(3), threshold=thr, prob=0.99999, method=cv2.USAC_MAGSAC)
    best, ret = 0, None
    for _E in np.split(E, len(E) / 3):
        n, R, t, _ = cv2.recoverPose(_E, k1, k2, np.eye(3), 1e9, mask=mask)
        if n > best:
            ret, best = (R, t[:, 0]), n
    R, t = ret
    t = t / np.linalg.norm(t)

    def backproject(uv, depth, K):
        h = np.hstack((uv, np.ones((len(uv), 1)))).round().astype(int)
        h = np.clip(h, a_min=(0, 0, 1), a_max=(1599, 899, 1))
        return depth[h[:, 1], h[:, 0]][:, None] * (np.linalg.inv(K) @ h.T).T

    X1, X2 = backproject(kpts1, depth1, K1), backproject(kpts2, depth2, K2)

    def cost(s):
        r = np.linalg.norm((R @ X1.T).T + s * t - X2, axis=1)
        return np.where(r <= 1.0, 0.5 * r ** 2, 1.0 * (r - 0.5))

    return R, least_squares(cost, 1, bounds=(0, np.inf)).x[0] * t


class _Fixed:
    """A matcher returning given matches per pair (the same matches for our evaluator and the transcription)."""

    name = "fixed"
    needs_pair = True

    def __init__(self, matches):
        self.matches = matches

    def match(self, image1, image2, pair=None):
        return self.matches[pair.record.pair_id]


@pytest.fixture(scope="module")
def native_pairs(tmp_path_factory):
    """3 pairs of 1600×900 images over a ray-cast street, exact float64 depth at 1600×900 (the authors'
    UniDepth maps' size), noisy matches with outliers."""
    import cv2

    root = tmp_path_factory.mktemp("native")
    rng = np.random.default_rng(1)
    out = []
    for i, (yaw, t) in enumerate([(4, (0.4, 0.0, 2.0)), (-9, (-1.2, 0.05, 5.0)), (14, (0.8, 0.0, 1.2))]):
        T = relative_motion(yaw, t)
        p = street_problem(1500, noise_px=0.7, outliers=0.25, seed=10 + i, T=T, size=(1600, 900),
                           depth_size=(1600, 900))
        names = [f"sweeps/CAM_FRONT/n0__CAM_FRONT__{100 * i + k}.jpg" for k in (1, 2)]
        for n in names:
            (root / n).parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(root / n), rng.integers(0, 255, (900, 1600, 3), dtype=np.uint8))
        out.append((names, p))
    return root, out


def _native_release(path, native_pairs, dtype):
    root, items = native_pairs
    pairs, depth, evald = [], [], []
    for i, (names, p) in enumerate(items):
        for n, d in zip(names, (p.depth1, p.depth2)):
            evald.append({"image": n, "depth": encode_depth(d, dtype), "depth_width": 1600, "depth_height": 900,
                          "K_depth": p.K1.tolist(), "provider": f"exact:{dtype}"})
            small = resize_depth(torch.from_numpy(d.astype(np.float32)), (400, 225)).numpy()  # as a build
            depth.append({"image": n, "depth": encode_depth(small), "depth_width": 400, "depth_height": 225,
                          "K_depth": working_intrinsics(p.K1, (1600, 900), (400, 225)).tolist(),
                          "provider": "exact-400x225"})
        pairs.append({
            "pair_id": make_pair_id(*names), "split": "test", "scene": "s0", "image1": names[0], "image2": names[1],
            "channel1": "CAM_FRONT", "channel2": "CAM_FRONT", "timestamp1": i, "timestamp2": i + 1,
            "width1": 1600, "height1": 900, "width2": 1600, "height2": 900, "K1": p.K1.tolist(), "K2": p.K2.tolist(),
            "cam1_from_world": None, "cam2_from_world": None, "cam2_from_cam1": p.T.tolist(), "overlap_pct": None,
            "scale_ratio": None, "viewpoint_deg": None, "overlap_bin": 3, "scale_bin": 0, "angle_bin": 0, "box": 1,
            "covis1": None, "covis2": None, "label_width": None, "label_height": None})
    return write_test_release(path, pairs, depth, eval_depth=evald)


@pytest.mark.parametrize("dtype, tol_m", [("float16", 1e-3), ("float32", 1e-6)])
def test_paper_protocol_reproduces_the_authors_code_at_native_depth(native_pairs, tmp_path, dtype, tol_m):
    root, items = native_pairs
    release = _native_release(tmp_path / "rel", native_pairs, dtype)
    matches = {make_pair_id(*names): (p.kpts1, p.kpts2) for names, p in items}
    df = pq.read_table(run.main(release, root, _Fixed(matches), tmp_path / "r.parquet")).to_pandas()
    assert (df.pose_mode == "paper").all() and (df.scale_method == "paper").all()
    for names, p in items:
        R, t = _authors_pose_and_scale(p.kpts1, p.kpts2, p.K1, p.K2, p.depth1.astype(np.float64),
                                       p.depth2.astype(np.float64))
        r = df.set_index("pair_id").loc[make_pair_id(*names)]
        np.testing.assert_allclose(np.reshape(r.R_est, (3, 3)), R, atol=1e-12)
        assert np.linalg.norm(np.asarray(r.t_est) - t) < tol_m, (dtype, np.asarray(r.t_est) - t)
    # the working-resolution depth alone (what a release without eval_depth has) is further off
    df2 = pq.read_table(run.main(release, root, _Fixed(matches), tmp_path / "d.parquet",
                                 depth_config="depth")).to_pandas()
    assert (df2.scale != df.scale).any()


# --------------------------------------------------------------------------- releases without depth
def _exact_matches(pairs):
    out = {}
    for (yaw, t), r in zip(MOTIONS, pairs):
        p = street_problem(300, noise_px=0.3, T=relative_motion(yaw, t), size=SIZE, depth_size=DSIZE, seed=3)
        out[r["pair_id"]] = (p.kpts1, p.kpts2)
    return out


def test_a_release_without_depth_is_scored_without_metric_scale(mini_release, tmp_path):
    from rubik_dataset.evaluation import report

    release, images, pairs = mini_release
    nod = write_test_release(tmp_path / "nod", pairs)  # no depth config, like an import without --depth
    out = run.main(nod, images, _Fixed(_exact_matches(pairs)), tmp_path / "nod.parquet")
    df = pq.read_table(out).to_pandas()
    assert len(df) == 4 and (df.error == "").all()
    assert (df.rot_err_deg < 0.2).all() and (df.trans_err_deg < 1.0).all()
    assert df.trans_err_m.isna().all() and df.success.isna().all() and df.scale.isna().all()
    assert df.unscored_reason.str.startswith("no depth: the release has no depth config").all()
    assert "no success rate" in run.summary_line(out) and "rotation < 5°: 100.0 %" in run.summary_line(out)
    rep = report.main([out], tmp_path / "rep", n_boot=20, figures=False)
    md = (rep / "report.md").read_text()
    assert "fixed: no success rate and no metric-translation metrics" in md and "no depth" in md
    auc = pd.read_csv(rep / "table_auc.csv").iloc[0]
    assert auc["rot_auc@5deg"] > 95 and auc["auc@20deg"] > 90 and np.isnan(auc["auc@2m"])
    main = pd.read_csv(rep / "table_main.csv").iloc[0]
    assert np.isnan(main.success_pct) and main.n_unscored == 4 and main.n_boxes == 2
    # the oracle needs depth: refused up front instead of failing every pair
    with pytest.raises(ConfigError, match="needs the release's depth"):
        run.main(nod, images, "oracle", tmp_path / "o.parquet")


def test_one_image_without_depth_does_not_stop_the_run(mini_release, tmp_path):
    release, images, pairs = mini_release
    depth = pq.read_table(release / "data" / "depth").to_pylist()
    missing = pairs[1]["image2"]
    part = write_test_release(tmp_path / "part", pairs, [d for d in depth if d["image"] != missing])
    df = pq.read_table(run.main(part, images, _Fixed(_exact_matches(pairs)), tmp_path / "p.parquet")).to_pandas()
    df = df.set_index("pair_id")
    assert len(df) == 4 and df.success.notna().sum() == 3 and df.success.dropna().astype(bool).all()
    row = df.loc[pairs[1]["pair_id"]]
    assert pd.isna(row.success) and np.isfinite(row.rot_err_deg) and missing in row.unscored_reason
