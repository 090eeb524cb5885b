"""Render a release's README.md (the HF dataset card) from the dataset_card.md template.

The template (top-level `dataset_card.md`, shipped as package data) is Markdown
with `{{ name }}` placeholders. The YAML front matter is generated here: the
`configs:` (pairs, images, depth; one split named after the release's split) and
`dataset_info.features` from `rubik_dataset.schema.hf_features_yaml`, so that
`datasets.load_dataset(release_dir)` opens the Parquet files with the declared
features (Array2D matrices, Image label maps).
"""
from __future__ import annotations

import re

import yaml

from rubik_dataset import schema
from rubik_dataset.resources import dataset_card_template, label_fidelity

PLACEHOLDER = re.compile(r"\{\{\s*([a-z_]+)\s*\}\}")
CONFIGS = (schema.PAIRS_CONFIG, schema.IMAGES_CONFIG, schema.DEPTH_CONFIG)
OPTIONAL_CONFIGS = (schema.EVAL_DEPTH_CONFIG,)  # listed only when the release has them


def configs_of(counts: dict[str, int]) -> list[str]:
    return list(CONFIGS) + [c for c in OPTIONAL_CONFIGS if counts.get(c)]


def front_matter(split: str, counts: dict[str, int], version: str) -> str:
    meta = {
        "pretty_name": f"RUBIK {version}",
        "license": "other",
        "license_name": "nuscenes-terms-of-use",
        "license_link": "https://www.nuscenes.org/terms-of-use",
        "language": ["en"],
        "tags": ["relative-pose-estimation", "image-matching", "co-visibility", "nuscenes", "benchmark", "3d"],
        "size_categories": [_size_category(counts.get(schema.PAIRS_CONFIG, 0))],
        "configs": [
            {"config_name": c, "data_files": [{"split": split, "path": f"data/{c}/{split}-*.parquet"}],
             **({"default": True} if c == schema.PAIRS_CONFIG else {})}
            for c in configs_of(counts)
        ],
        "dataset_info": [
            {"config_name": c, "features": schema.hf_features_yaml(c)}
            for c in configs_of(counts)
        ],
    }
    return "---\n" + yaml.safe_dump(meta, sort_keys=False, allow_unicode=True, width=100) + "---\n"


def _size_category(n: int) -> str:
    for hi, name in ((1_000, "n<1K"), (10_000, "1K<n<10K"), (100_000, "10K<n<100K"), (1_000_000, "100K<n<1M")):
        if n < hi:
            return name
    return "1M<n<10M"


def box_table(boxes, counts: list[dict]) -> str:
    """Markdown table: one row per box with its ranges and requested/available/sampled counts."""
    by_id = {c["box"]: c for c in counts}
    stab = any(c.get("median_box_stability") is not None for c in counts)
    lines = ["| box | overlap % | scale ratio | viewpoint ° | requested | available | sampled | shortfall |"
             + (" median box stability |" if stab else ""),
             "|---:|:---:|:---:|:---:|---:|---:|---:|---:|" + ("---:|" if stab else "")]
    for b in sorted(boxes, key=lambda b: b.id):
        c = by_id.get(b.id, {"requested": 0, "available": 0, "sampled": 0, "shortfall": 0})
        (o0, o1), (s0, s1), (a0, a1) = b.overlap_range, b.scale_range, b.angle_range
        m = c.get("median_box_stability")
        lines.append(f"| {b.id} | {o0:g}–{o1:g} | {s0:.1f}–{s1:.1f} | {a0:g}–{a1:g} | {c['requested']} | "
                     f"{c['available']} | {c['sampled']} | {c['shortfall']} |"
                     + ((" – |" if m is None else f" {100 * m:.0f} % |") if stab else ""))
    return "\n".join(lines)


def stability_text(conf: dict | None, minimum: float, counts: list[dict]) -> str:
    """What the box stability column of the card's box table means, for this release."""
    if not conf or not conf.get("draws"):
        return ""
    text = (f"\n`median box stability`: the median over the box's pairs of `box_stability`, the fraction of "
            f"{conf['draws']} perturbed draws (pose error σ {conf['rot_sigma_deg']}° and {conf['trans_sigma_m']} m "
            f"per axis, depth scale σ {100 * conf['depth_scale_sigma']:g} % per image) whose criteria keep the pair "
            "in its box. A low value marks a box whose pairs sit near a bin edge or whose labels depend on "
            "centimetres of pose: filter with `load_rubik(..., min_box_stability=0.8)`.")
    if minimum:
        text += (f" This release keeps only pairs with `box_stability >= {minimum:g}`: a box's `sampled` counts "
                 "the stable pairs among the candidates evaluated (see manifest.json → boxes).")
    return text


def column_table(config: str) -> str:
    lines = ["| column | type | meaning |", "|---|---|---|"]
    for c in schema.CONFIG_COLUMNS[config]:
        t = (
            "image (PNG)"
            if c.hf == "image"
            else (
                f"float64 {c.hf['array2_d']['shape'][0]}×{c.hf['array2_d']['shape'][1]}"
                if isinstance(c.hf, dict)
                else c.hf
            )
        )
        lines.append(f"| `{c.name}` | {t} | {c.doc} |")
    return "\n".join(lines)


def render(context: dict, template: str | None = None) -> str:
    """Template text with every `{{ name }}` replaced; an unknown name is an error."""
    text = dataset_card_template().read_text() if template is None else template
    missing = sorted({m.group(1) for m in PLACEHOLDER.finditer(text)} - set(context))
    if missing:
        raise ValueError(f"dataset card template: no value for placeholder(s) {missing}")
    return PLACEHOLDER.sub(lambda m: str(context[m.group(1)]), text)


def render_card(
    *,
    split: str,
    counts: dict[str, int],
    version: str,
    boxes,
    box_counts: list[dict],
    scenes: list[str],
    config: dict,
    stats: dict,
    template: str | None = None,
) -> str:
    """The full README.md of a release: YAML front matter + rendered template."""
    n_pairs = counts.get(schema.PAIRS_CONFIG, 0)
    short = sum(c["shortfall"] for c in box_counts)
    ctx = {
        "version": version,
        "format_version": schema.RELEASE_FORMAT_VERSION,
        "split": split,
        "n_pairs": n_pairs,
        "n_images": counts.get(schema.IMAGES_CONFIG, 0),
        "n_boxes": len(tuple(boxes)),
        "n_scenes": len(scenes),
        "scenes": ", ".join(f"`{s}`" for s in scenes)
        if len(scenes) <= 40
        else ", ".join(f"`{s}`" for s in scenes[:40]) + f", … ({len(scenes)} in total, see manifest.json)",
        "pairs_per_box": config.get("pairs_per_box"),
        "seed": config.get("seed"),
        "shortfall": short,
        "resolution": "×".join(str(x) for x in config.get("resolution") or ()),
        "depth_provider": config.get("depth"),
        "n_candidates": stats.get("n_candidates", 0),
        "n_pairs_total": stats.get("n_pairs_total", 0),
        "n_eligible": stats.get("n_eligible", 0),
        "box_table": box_table(boxes, box_counts),
        "labels": config.get("labels", "paper"),
        "labels_text": " (the paper's, SPEC §2)" if config.get("labels", "paper") == "paper" else
        " (beyond the paper: normal test against the line of sight, each depth tap tested on its own, "
        "a depth tolerance for pose error; `manifest.json` → `labels`)",
        "fidelity_text": fidelity_text(config.get("labels", "paper")),
        "stability_text": stability_text(config.get("stability"), config.get("min_box_stability", 0.0), box_counts),
        "pair_columns": column_table(schema.PAIRS_CONFIG),
        "image_columns": column_table(schema.IMAGES_CONFIG),
        "depth_columns": column_table(schema.DEPTH_CONFIG),
        "eval_depth": eval_depth_text(counts.get(schema.EVAL_DEPTH_CONFIG, 0), stats.get("eval_depth"),
                                      (stats.get("config_bytes") or {}).get(schema.EVAL_DEPTH_CONFIG, 0)),
        "config": "```json\n" + _json(config) + "\n```",
    }
    body = render(ctx, template)
    body = re.sub(r"\A---\n.*?\n---\n", "", body, count=1, flags=re.S)  # the template's own front matter, if any
    return front_matter(split, counts, version) + body


def fidelity_text(labels: str, fidelity: dict | None = None) -> str:
    """The card's paragraph on how often this release's label test puts a pair in the box that
    exact visibility gives: measured where the truth is known (the embedded world), so it
    describes the method, not this release's scenes."""
    fid = fidelity or label_fidelity()
    w, presets = fid["world"], fid["presets"]
    if labels not in presets:
        return f"The `{labels}` label test has no published fidelity measurement."
    this = presets[labels]
    rel = this["as released"]
    others = [f"the `{k}` preset: {v['as released']['box_agreement_pct']:g} %"
              for k, v in presets.items() if k != labels]
    noise = this.get(f"2 % smooth depth noise, {labels} test")
    return (f"How far these labels are from exact visibility, measured by `{fid['source'].split()[0]}` on the "
            f"embedded world where visibility is known exactly (ray cast; {w['scenes']} scene, "
            f"{w['size'][0]}×{w['size'][1]} images, maps at {w['maps'][0]}×{w['maps'][1]}, exact depth"
            + (f", {w['moving_vehicles']} moving vehicles placed at each image's time" if w.get("moving_vehicles")
               else ", a static scene")
            + f"; {this['n_pairs']} released pairs): with the "
            f"`{labels}` test **{rel['box_agreement_pct']:g} %** of released pairs are in the box exact visibility "
            f"gives (median co-visible IoU {rel['median_iou']:g}"
            + "".join(f"; {o}" for o in others)
            + (f"; with 2 % smooth noise on the depth maps: {noise['box_agreement_pct']:g} %" if noise else "")
            + "). A property of the label method, not a measurement of this release: estimated depth and "
            "the errors of real scenes move more pairs across box edges; `box_stability` measures it per pair.")


def eval_depth_text(n_maps: int, info: dict | None, stored_bytes: int = 0) -> str:
    """The card's paragraph on the `eval_depth` config: what it is and what it costs."""
    if not n_maps:
        return ("This release has no `eval_depth` config: `rubik eval` recovers the metric scale from the "
                "`depth` config above.")
    info = info or {}
    size = info.get("size") or ["?", "?"]
    mb = stored_bytes / 1e6
    raw = info.get("raw_bytes", 0) / 1e6
    return (f"`eval_depth` (one row per image; the same columns as `depth`): the evaluator's depth at the maps' "
            f"native resolution, {size[0]}×{size[1]} {info.get('dtype', 'float16')} from `{info.get('source')}`, "
            "which `rubik eval` samples at the nearest pixel for the metric scale (the authors' protocol). "
            f"Storage: {n_maps} maps, {mb:,.1f} MB in the release ({mb / max(n_maps, 1):.2f} MB a map; "
            f"{raw:,.1f} MB uncompressed), against 5.76 MB a map for the authors' float32 `.npy` files at "
            "1600×900.\n\n" + column_table(schema.EVAL_DEPTH_CONFIG))


def _json(obj) -> str:
    import json

    return json.dumps(obj, indent=2)
