"""`rubik report`: the paper's tables and figures (and more) from per-pair results files.

    rubik report results/*.parquet --out report

Writes to the output folder:
- `table_main.{csv,md,tex}`: method, avg_rank, success_pct, median_time_ms (paper Table 1), plus coverage;
- `table_by_criterion.{csv,md,tex}`: success per criterion bin, columns named like the paper's
  `success_by_bin_pct` keys ('overlap 80-100', ..., 'whole');
- `difficulty_levels.{csv,md,tex}`: boxes sorted by mean success over methods;
- `table_auc.{csv,md,tex}`: AUC@5/10/20° of max(R, t-angle), metric-translation AUC@0.5/1/2 m and
  rotation-only AUC@5/10/20°, each the mean over boxes;
- `table_pooled.{csv,md,tex}`: success and the same AUCs pooled over all pairs (every pair weighs the same);
- `table_ci.csv`, `table_by_box.csv`: bootstrap 95 % CIs overall and per box;
- `paper_comparison.csv`: ours next to the paper's numbers for methods whose names match;
- `fig_cumulative.png`, `fig_triangles_<method>.png`, `fig_box_heatmap.png`;
- `report.md`: everything above in one page.
"""
from __future__ import annotations

import argparse
import re
from pathlib import Path

import numpy as np
import pandas as pd

from rubik_dataset.boxes import bin_label, n_bins
from rubik_dataset.errors import InputDataError
from rubik_dataset.evaluation import aggregate as agg
from rubik_dataset.resources import paper_tables as load_paper

FAMILY_STYLE = {"detector-free": "-", "detector-based": "--"}


# --------------------------------------------------------------------------- table writers
def _fmt(x, digits=1):
    if isinstance(x, (float, np.floating)):
        return "–" if not np.isfinite(x) else f"{x:.{digits}f}"
    return str(x)


def to_markdown(df: pd.DataFrame, digits=1) -> str:
    cols = list(df.columns)
    lines = ["| " + " | ".join(map(str, cols)) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    for _, r in df.iterrows():
        lines.append("| " + " | ".join(_fmt(r[c], digits) for c in cols) + " |")
    return "\n".join(lines) + "\n"


def _tex_escape(s: str) -> str:
    return re.sub(r"([%&#_$])", r"\\\1", str(s)).replace("°", r"$^\circ$")


def to_latex(df: pd.DataFrame, digits=1, best: dict[str, str] | None = None) -> str:
    """booktabs table; `best` maps column -> 'max'/'min' to bold the best and underline the second best."""
    best = best or {}
    cols = list(df.columns)
    marks = {}
    for c, how in best.items():
        v = df[c].to_numpy(dtype=float)
        order = [i for i in (np.argsort(-v) if how == "max" else np.argsort(v)) if np.isfinite(v[i])]
        if order:
            marks[(order[0], c)] = r"\textbf{%s}"
        if len(order) > 1:
            marks[(order[1], c)] = r"\underline{%s}"
    lines = [r"\begin{tabular}{l" + "c" * (len(cols) - 1) + "}", r"\toprule",
             " & ".join(_tex_escape(c) for c in cols) + r" \\", r"\midrule"]
    for i, (_, r) in enumerate(df.iterrows()):
        cells = []
        for c in cols:
            s = _tex_escape(_fmt(r[c], digits))
            cells.append(marks[(i, c)] % s if (i, c) in marks else s)
        lines.append(" & ".join(cells) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}"]
    return "\n".join(lines) + "\n"


def write_table(df: pd.DataFrame, out_dir: Path, stem: str, digits=1, best=None, tex=True) -> Path:
    df.to_csv(out_dir / f"{stem}.csv", index=False)
    (out_dir / f"{stem}.md").write_text(to_markdown(df, digits))
    if tex:
        (out_dir / f"{stem}.tex").write_text(to_latex(df, digits, best))
    return out_dir / f"{stem}.csv"


# --------------------------------------------------------------------------- paper comparison
def _norm_name(s: str) -> str:
    return re.sub(r"[^a-z0-9*]", "", s.lower())


def paper_comparison(main: pd.DataFrame, crit: pd.DataFrame, paper: dict) -> pd.DataFrame:
    """Long table (method, metric, ours, paper, diff) for methods whose names match the paper's."""
    by_name = {_norm_name(m["name"]): m for m in paper["methods"]}
    rows = []
    for _, r in main.iterrows():
        pm = by_name.get(_norm_name(r["method"]))
        if pm is None:
            continue
        pairs = [("avg_rank", r["avg_rank"], pm["avg_rank"]), ("success_pct", r["success_pct"], pm["success_pct"]),
                 ("median_time_ms", r["median_time_ms"], pm["median_time_ms"])]
        c = crit.loc[r["method"]]
        pairs += [(k, c.get(k, np.nan), v) for k, v in pm["success_by_bin_pct"].items()]
        for k, ours, theirs in pairs:
            rows.append({"method": r["method"], "paper_method": pm["name"], "metric": k, "ours": float(ours),
                         "paper": float(theirs), "diff": float(ours) - float(theirs)})
    return pd.DataFrame(rows, columns=["method", "paper_method", "metric", "ours", "paper", "diff"])


# --------------------------------------------------------------------------- figures
def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def fig_cumulative(box_scores: pd.DataFrame, levels: pd.DataFrame, path: Path, families: dict[str, str]) -> Path:
    """Cumulative success over boxes added from easiest to hardest (paper Fig. 'Cumulative success')."""
    plt = _plt()
    order = [b for b in levels.box if b in box_scores.columns]
    fig, ax = plt.subplots(figsize=(7, 4.2))
    x = np.arange(1, len(order) + 1)
    for m in box_scores.index:
        v = box_scores.loc[m, order].to_numpy(dtype=float)
        cum = np.cumsum(np.nan_to_num(v)) / np.maximum(np.cumsum(np.isfinite(v)), 1)
        ax.plot(x, cum, FAMILY_STYLE.get(families.get(m, ""), "-"), marker=".", label=m)
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("boxes included (easiest first)")
    ax.set_ylabel("cumulative success rate (%)")
    ax.set_xlim(1, max(len(order), 2))
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    plt.close(fig)
    return path


def fig_triangles(rot: pd.Series, trans: pd.Series, boxes: pd.DataFrame, method: str, path: Path) -> Path:
    """Per criterion, one strip of cells (one per bin); each cell split along its diagonal:
    lower-left triangle = R@5° success, upper-right = t@2m success (mean over the bin's boxes)."""
    plt = _plt()
    from matplotlib.patches import Polygon

    cmap = plt.get_cmap("RdYlGn")
    fig, axes = plt.subplots(3, 1, figsize=(5.5, 5.2))
    for ax, (field, crit) in zip(axes, agg.CRITERIA):
        nb = n_bins(crit)
        order = list(reversed(range(nb))) if field == "overlap_bin" else list(range(nb))
        for j, i in enumerate(order):
            ids = [b for b in boxes.index[boxes[field] == i] if b in rot.index]
            r = rot[ids].mean() if ids else np.nan
            t = trans[ids].mean() if ids else np.nan
            for tri, v, xy in (("R", r, [(j, 0), (j + 1, 0), (j, 1)]), ("t", t, [(j + 1, 0), (j + 1, 1), (j, 1)])):
                color = cmap(v / 100) if np.isfinite(v) else (0.85, 0.85, 0.85, 1)
                ax.add_patch(Polygon(xy, closed=True, facecolor=color, edgecolor="white", lw=1.5))
                cx, cy = (j + 0.28, 0.3) if tri == "R" else (j + 0.72, 0.72)
                ax.text(cx, cy, "–" if not np.isfinite(v) else f"{v:.0f}", ha="center", va="center", fontsize=8)
        ax.set_xlim(0, nb)
        ax.set_ylim(0, 1)
        ax.set_xticks(np.arange(nb) + 0.5)
        ax.set_xticklabels([bin_label(crit, i).split(" ", 1)[1] for i in order], fontsize=8)
        ax.set_yticks([])
        ax.set_title({"overlap_bin": "overlap (%)", "scale_bin": "scale ratio",
                      "angle_bin": "viewpoint angle (°)"}[field], fontsize=9)
        ax.set_aspect("equal")
    fig.suptitle(f"{method}: R@5° (lower left) / t@2m (upper right), %", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    plt.close(fig)
    return path


def fig_heatmap(box_scores: pd.DataFrame, levels: pd.DataFrame, path: Path) -> Path:
    """methods × boxes grid of success (boxes in difficulty order)."""
    plt = _plt()
    order = [b for b in levels.box if b in box_scores.columns]
    v = box_scores[order].to_numpy(dtype=float)
    fig, ax = plt.subplots(figsize=(max(6, 0.35 * len(order) + 2), 0.45 * len(box_scores) + 1.5))
    im = ax.imshow(np.ma.masked_invalid(v), cmap="RdYlGn", vmin=0, vmax=100, aspect="auto")
    ax.set_xticks(range(len(order)))
    ax.set_xticklabels([str(b) for b in order], fontsize=7)
    ax.set_yticks(range(len(box_scores)))
    ax.set_yticklabels(box_scores.index, fontsize=8)
    ax.set_xlabel("box (easiest left)")
    for i in range(v.shape[0]):
        for j in range(v.shape[1]):
            if np.isfinite(v[i, j]):
                ax.text(j, i, f"{v[i, j]:.0f}", ha="center", va="center", fontsize=6)
    fig.colorbar(im, ax=ax, label="success (%)")
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    plt.close(fig)
    return path


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._+-]", "_", name)


# --------------------------------------------------------------------------- main
def main(results, out_dir, n_boot: int = 1000, seed: int = 0, paper_tables: dict | None = None,
         figures: bool = True) -> Path:
    """Tables, figures and report.md for the given results files; returns `out_dir`."""
    paths = [Path(p) for p in ([results] if isinstance(results, (str, Path)) else results)]
    df = agg.load_results(paths)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paper = paper_tables if paper_tables is not None else load_paper()
    paper_family = {_norm_name(m["name"]): m.get("family", "") for m in paper.get("methods", [])}
    families = {m: paper_family.get(_norm_name(m), "") for m in df.method.unique()}

    rates = agg.per_box_rates(df)
    s = rates["success"]
    boxes = agg.box_table(df)
    main_t = agg.main_table(df)
    crit = agg.by_criterion(s, boxes)
    levels = agg.difficulty_levels(df)
    auc, auc_box = agg.auc_table(df)
    pooled = agg.pooled_table(df)
    ci, ci_box = agg.bootstrap(df, n_boot=n_boot, seed=seed)
    comp = paper_comparison(main_t, crit, paper)

    write_table(main_t, out_dir, "table_main", best={"avg_rank": "min", "success_pct": "max", "median_time_ms": "min"})
    crit_t = crit.reset_index().rename(columns={"index": "method"})
    write_table(crit_t, out_dir, "table_by_criterion", best={c: "max" for c in crit.columns})
    write_table(levels, out_dir, "difficulty_levels")
    write_table(auc, out_dir, "table_auc", best={c: "max" for c in auc.columns if c != "method"})
    write_table(pooled, out_dir, "table_pooled",
                best={c: "max" for c in pooled.columns if c not in ("method", "n_pairs", "n_scored")})
    write_table(ci, out_dir, "table_ci", tex=False)
    by_box = (ci_box.merge(auc_box, on=["method", "box"])
              .merge(rates["rot"].stack().rename("rot5_pct").reset_index(), on=["method", "box"])
              .merge(rates["trans"].stack().rename("trans2m_pct").reset_index(), on=["method", "box"]))
    by_box.to_csv(out_dir / "table_by_box.csv", index=False)
    comp.to_csv(out_dir / "paper_comparison.csv", index=False)

    figs = []
    if figures:
        figs.append(fig_cumulative(s, levels, out_dir / "fig_cumulative.png", families))
        figs.append(fig_heatmap(s, levels, out_dir / "fig_box_heatmap.png"))
        for m in s.index:
            figs.append(fig_triangles(rates["rot"].loc[m], rates["trans"].loc[m], boxes, m,
                                      out_dir / f"fig_triangles_{_safe(m)}.png"))

    notes = []
    cover = main_t.set_index("method").n_boxes
    if cover.nunique() > 1:
        notes.append("Methods cover different box sets (see n_boxes): their success rates average different boxes.")
    protocols = df.groupby("method")[["pose_mode", "scale_method"]].first() if "pose_mode" in df else None
    if protocols is not None and len(protocols.drop_duplicates()) > 1:
        notes.append("Methods were evaluated with different pose/scale protocols: "
                     + ", ".join(f"{m} ({r.pose_mode}/{r.scale_method})" for m, r in protocols.iterrows()))
    notes += unscored_notes(df)
    md = ["# RUBIK report", "", f"Results: {', '.join(str(p) for p in paths)}", ""]
    md += [f"> {n}" for n in notes] + ([""] if notes else [])
    md += ["## Benchmark results (success = R < 5° and t < 2 m; mean over boxes)", "", to_markdown(main_t)]
    md += ["## Success by criterion bin (%)", "", to_markdown(crit_t)]
    md += ["## AUC (%, mean over boxes)", "", "`auc@…deg`: max(rotation, translation angle); `auc@…m`: metric "
           "translation; `rot_auc@…deg`: rotation alone.", "", to_markdown(auc)]
    md += ["## Pooled over all pairs (%)", "", "Success and AUCs over all pairs at once (a pair weighs the same "
           "whatever its box), as other ports of the benchmark report them.", "", to_markdown(pooled)]
    md += ["## Bootstrap 95 % confidence intervals (pairs resampled within boxes)", "", to_markdown(ci)]
    md += ["## Difficulty levels", "", to_markdown(levels)]
    if len(comp):
        md += ["## Comparison with the paper", "", to_markdown(comp)]
    md += ["## Figures", ""] + [f"![{f.stem}]({f.name})" for f in figs]
    (out_dir / "report.md").write_text("\n".join(md) + "\n")
    return out_dir


def unscored_notes(df: pd.DataFrame) -> list[str]:
    """Why a method has no (or a partial) success rate: its pairs scored without a metric scale."""
    notes = []
    for m, g in df.groupby("method", sort=True):
        n = int(g.success.isna().sum())
        if not n:
            continue
        reasons = sorted(set(g.unscored_reason[g.success.isna()]) - {""}) or ["no metric scale"]
        why = reasons[0] + (f"; {len(reasons) - 1} other reason(s)" if len(reasons) > 1 else "")
        if n == len(g):
            notes.append(f"{m}: no success rate and no metric-translation metrics: none of its {n} pairs has a "
                         f"metric scale ({why}). Its rotation and translation-direction metrics are scored: see "
                         "`rot_auc@…` and `auc@…deg` in the AUC tables.")
        else:
            notes.append(f"{m}: {n} of {len(g)} pairs have no metric scale ({why}); its success and "
                         "metric-translation metrics use the other pairs.")
    return notes


def configure_cli(parser: argparse.ArgumentParser) -> None:
    parser.description = "Tables (CSV/Markdown/LaTeX) and figures of the paper from per-pair results files."
    parser.epilog = ("example:\n  rubik report results/*.parquet --out report\n"
                     "  -> report/report.md, table_main.csv, table_by_criterion.csv, difficulty_levels.csv, fig_*.png")
    parser.add_argument("results", nargs="+", type=Path, help="per-pair results files written by `rubik eval`")
    parser.add_argument("--out", required=True, type=Path, help="output folder")
    parser.add_argument("--bootstrap", type=int, default=1000, help="bootstrap resamples for the CIs (default 1000)")
    parser.add_argument("--seed", type=int, default=0, help="bootstrap seed (default 0)")
    parser.add_argument("--no-figures", action="store_true", help="tables only")


def run_cli(args: argparse.Namespace) -> int:
    if args.bootstrap < 1:
        raise InputDataError("--bootstrap must be >= 1")
    out = main(args.results, args.out, n_boot=args.bootstrap, seed=args.seed, figures=not args.no_figures)
    print(f"report written to {out}/report.md")
    return 0


if __name__ == "__main__":
    from rubik_dataset.cli import run_module

    run_module(__name__)
