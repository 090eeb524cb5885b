"""Aggregation and report on hand-made results with known answers (ties, a missing box, a failed method)."""
import json

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from rubik_dataset.errors import InputDataError
from rubik_dataset.evaluation import aggregate as agg
from rubik_dataset.evaluation import report
from rubik_dataset.evaluation.results import RESULT_SCHEMA, SPEC_COLUMNS

BOXES = {1: (3, 0, 0), 2: (2, 0, 1), 3: (0, 3, 2)}
# successes out of 4 pairs per box; None = the method has no result for that box
WINS = {"A": {1: 4, 2: 2, 3: 0}, "RoMa": {1: 4, 2: 1, 3: 1}, "C": {1: 2, 2: None, 3: 1}, "D": {1: 0, 2: 0, 3: 0}}


def _rows(method):
    rows = []
    for box, wins in WINS[method].items():
        if wins is None:
            continue
        for i in range(4):
            ok = i < wins
            fail = method == "D"
            err = np.inf if fail else (1.0 if ok else 10.0)
            rows.append({"method": method, "pair_id": f"p{box}{i}", "box": box, "overlap_bin": BOXES[box][0],
                         "scale_bin": BOXES[box][1], "angle_bin": BOXES[box][2], "rot_err_deg": err,
                         "trans_err_m": err if fail else (1.0 if ok else 5.0), "trans_err_deg": err,
                         "success": ok and not fail, "time_ms": 10.0 * (i + 1), "n_matches": 100, "n_inliers": 50,
                         "pose_mode": "paper", "scale_method": "paper", "error": ""})
    return rows


@pytest.fixture()
def results(tmp_path):
    paths = []
    for m in WINS:
        p = tmp_path / f"{m}.parquet"
        pq.write_table(
            pa.Table.from_pylist(_rows(m), schema=pa.schema([f for f in RESULT_SCHEMA if f.name in _rows(m)[0]])), p
        )
        paths.append(p)
    return paths


def test_aggregation_known_answers(results):
    df = agg.load_results(results)
    main = agg.main_table(df).set_index("method")
    assert main.success_pct.to_dict() == pytest.approx({"A": 50.0, "RoMa": 50.0, "C": 37.5, "D": 0.0})
    # box 1: A, RoMa tie at 100 -> 1.5 each; box 3: RoMa, C tie at 25 -> 1.5, A, D tie at 0 -> 3.5
    assert main.avg_rank.to_dict() == pytest.approx({"A": 2.0, "RoMa": 5 / 3, "C": 2.25, "D": 3.5})
    assert main.median_time_ms.to_dict() == pytest.approx({"A": 25.0, "RoMa": 25.0, "C": 25.0, "D": 25.0})
    assert main.n_boxes.to_dict() == {"A": 3, "RoMa": 3, "C": 2, "D": 3}
    assert main.n_failed["D"] == 12 and main.n_failed["A"] == 0
    assert list(main.index) == ["RoMa", "A", "C", "D"]  # sorted by rank

    crit = agg.by_criterion(agg.per_box(df), agg.box_table(df))
    assert crit.loc["A", "scale 1.0-1.5"] == pytest.approx(75.0)  # mean of boxes 1 and 2
    assert crit.loc["C", "scale 1.0-1.5"] == pytest.approx(50.0)  # only box 1
    assert crit.loc["RoMa", "angle 60-120"] == pytest.approx(25.0)
    assert crit.loc["A", "whole"] == pytest.approx(50.0)
    paper_keys = list(
        json.load(open(report.__file__.replace("evaluation/report.py", "data/paper_tables.json")))["methods"][0][
            "success_by_bin_pct"
        ]
    )
    assert all(c in paper_keys for c in crit.columns)
    assert [c for c in paper_keys if c in crit.columns] == list(crit.columns)  # the paper's column order

    levels = agg.difficulty_levels(df)
    assert list(levels.box) == [1, 2, 3]
    assert levels.mean_success_pct.tolist() == pytest.approx([62.5, 25.0, 12.5])
    assert levels.overlap_pct.tolist() == ["60-80", "40-60", "5-20"] and levels.scale_ratio[2] == "4.0-6.0"


def test_auc_and_bootstrap(results):
    df = agg.load_results(results)
    auc, per = agg.auc_table(df)
    auc = auc.set_index("method")
    assert auc.loc["D"].max() == 0.0
    # A, errors max(R, t-angle), 4 pairs a box. Box 1, all 1°: the curve (0,0)-(1,1/4)-(1,1)-(5,1) (tied errors
    # step up at 1°, glue-factory style) -> (0.125 + 4) / 5 = 0.825; box 2, two at 1° and two at 10°:
    # (0.125 + 0.5·4) / 5 = 0.425; box 3, all 10°: 0. Mean over boxes: 0.41667.
    assert auc.loc["A", "auc@5deg"] == pytest.approx(125 / 3)
    assert per[(per.method == "A") & (per.box == 1)]["auc@5deg"].item() == pytest.approx(82.5)
    ci, ci_box = agg.bootstrap(df, n_boot=300, seed=0)
    ci = ci.set_index("method")
    assert (ci.success_lo <= ci.success_pct).all() and (ci.success_pct <= ci.success_hi).all()
    assert ci.loc["D", "success_lo"] == ci.loc["D", "success_hi"] == 0.0
    assert ci.loc["A", "success_hi"] - ci.loc["A", "success_lo"] > 5  # 4 pairs per box: wide
    again, _ = agg.bootstrap(df, n_boot=300, seed=0)
    np.testing.assert_allclose(again.set_index("method").success_lo, ci.success_lo)  # seeded


def test_report_files(results, tmp_path):
    out = report.main(results, tmp_path / "rep", n_boot=100)
    for name in ("table_main", "table_by_criterion", "difficulty_levels", "table_auc"):
        for ext in ("csv", "md", "tex"):
            assert (out / f"{name}.{ext}").exists(), f"{name}.{ext}"
    for name in (
        "fig_cumulative.png",
        "fig_box_heatmap.png",
        "fig_triangles_A.png",
        "fig_triangles_RoMa.png",
        "table_ci.csv",
        "table_by_box.csv",
        "paper_comparison.csv",
        "report.md",
    ):
        assert (out / name).exists(), name
    main = pd.read_csv(out / "table_main.csv")
    assert list(main.columns[:4]) == ["method", "avg_rank", "success_pct", "median_time_ms"]
    crit = pd.read_csv(out / "table_by_criterion.csv")
    assert crit.columns[0] == "method" and crit.columns[-1] == "whole"
    comp = pd.read_csv(out / "paper_comparison.csv")
    assert set(comp.method) == {"RoMa"}
    row = comp[comp.metric == "success_pct"].iloc[0]
    assert row.paper == 47.3 and row.ours == 50.0 and row["diff"] == pytest.approx(2.7)
    md = (out / "report.md").read_text()
    assert "different box sets" in md
    tex = (out / "table_main.tex").read_text()
    assert r"\textbf{50.0}" in tex and r"\toprule" in tex


def test_bad_inputs(results, tmp_path):
    with pytest.raises(InputDataError, match="not found"):
        agg.load_results([tmp_path / "nope.parquet"])
    pq.write_table(pa.table({"method": ["x"]}), tmp_path / "bad.parquet")
    with pytest.raises(InputDataError, match="missing columns"):
        agg.load_results([tmp_path / "bad.parquet"])
    with pytest.raises(InputDataError, match="more than once"):
        agg.load_results([results[0], results[0]])
    rows = _rows("A")
    rows[0]["overlap_bin"] = 0
    pq.write_table(pa.Table.from_pylist(rows), tmp_path / "mixed.parquet")
    with pytest.raises(InputDataError, match="different bins"):
        agg.load_results([tmp_path / "mixed.parquet"])
    assert SPEC_COLUMNS == list(agg.SPEC_COLUMNS)


def test_pooled_and_rotation_metrics_known_answers(tmp_path):
    """Box 1: 2 pairs, both right; box 2: 6 pairs, all rotations 8° off. Mean over boxes and pooled differ."""
    rows = []
    for i in range(8):
        box = 1 if i < 2 else 2
        ok = box == 1
        rows.append({"method": "M", "pair_id": f"p{i}", "box": box, "overlap_bin": BOXES[box][0],
                     "scale_bin": BOXES[box][1], "angle_bin": BOXES[box][2], "rot_err_deg": 1.0 if ok else 8.0,
                     "trans_err_m": 0.5 if ok else None, "trans_err_deg": 1.0 if ok else 2.0,
                     "success": ok if ok else None, "time_ms": 1.0, "n_matches": 10, "n_inliers": 5,
                     "unscored_reason": "" if ok else "no depth: test"})
    df = agg.check_results(pd.DataFrame(rows))
    pooled = agg.pooled_table(df).set_index("method").loc["M"]
    assert pooled.n_pairs == 8 and pooled.n_scored == 2 and pooled.success_pct == pytest.approx(100.0)
    # rotation errors 1° ×2, 8° ×6, curve (0, 0) (1, 1/8) (1, 2/8) (8, 3/8) … (8, 1): AUC@10° = (1/16 + 7·5/16 + 2) / 10
    assert pooled["rot_auc@10deg"] == pytest.approx(100 * (1 / 16 + 7 * 5 / 16 + 2) / 10)
    assert pooled["rot_auc@5deg"] == pytest.approx(100 * (1 / 16 + 4 * 2 / 8) / 5)
    auc = agg.auc_table(df)[0].set_index("method").loc["M"]
    # mean over boxes: box 1 (1°, 1°) -> (1/4 + 9) / 10; box 2 (8° ×6) -> (8/12 + 2) / 10
    assert auc["rot_auc@10deg"] == pytest.approx(100 * ((0.25 + 9) / 10 + (8 / 12 + 2) / 10) / 2)
    # the metric-translation AUC leaves the unscored pairs out: box 1 only, (0.125 + 0.5) / 1
    assert auc["auc@1m"] == pytest.approx(62.5) and pooled["auc@1m"] == pytest.approx(62.5)
    main = agg.main_table(df).set_index("method").loc["M"]
    assert main.success_pct == pytest.approx(100.0) and main.n_unscored == 6 and main.n_boxes == 2
    notes = report.unscored_notes(df)
    assert notes == ["M: 6 of 8 pairs have no metric scale (no depth: test); its success and metric-translation "
                     "metrics use the other pairs."]


def test_results_of_different_releases_are_not_mixed(tmp_path):
    """Two methods scored on two releases (other pairs or labels) never share one report; the
    same release, or files without a header (hand-made), do."""
    from rubik_dataset.evaluation.results import write_results

    def header(identity):
        return {"format": 1, "release": identity, "release_dir": f"/r/{identity}", "config": {}}

    def full(rows):
        return [{**{f.name: None for f in RESULT_SCHEMA}, **r} for r in rows]

    a = write_results(full(_rows("A")), tmp_path / "A.parquet", header("aaaa"))
    b = write_results(full(_rows("RoMa")), tmp_path / "B.parquet", header("bbbb"))
    c = write_results(full(_rows("C")), tmp_path / "C.parquet", header("aaaa"))
    with pytest.raises(InputDataError, match="score different releases") as e:
        agg.load_results([a, b])
    assert "A.parquet" in str(e.value) and "B.parquet" in str(e.value)
    with pytest.raises(InputDataError, match="score different releases"):
        report.main([a, b], tmp_path / "rep", n_boot=10, figures=False)
    assert set(agg.load_results([a, c]).method) == {"A", "C"}
