"""`rubik show`: one pair side by side with its co-visibility overlay (the paper's Fig. 2).

    rubik show releases/rubik-synth --images data/world --index 0 --out pair.png
    rubik show releases/rubik-synth --images data/world --pair-id 3f2a9c0d1e4b5a67 --out pair.png

    from rubik_dataset.loaders.show import render_pair
    fig = render_pair("releases/rubik-synth", "data/world", index=0)
    fig.savefig("pair.png")

Each image is overlaid with its label map (SPEC §2): co-visible green, occluded
orange, outside the other camera's field of view grey, no valid depth blue. The
legend gives the share of each label per image; the title the pair, its box and
bins, and its criteria (overlap ω, scale ratio δ, viewpoint angle θ).
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from rubik_dataset.boxes import bin_label
from rubik_dataset.config import arg_float, arg_int
from rubik_dataset.conventions import LABEL_COVISIBLE, LABEL_NAMES, LABEL_NO_DEPTH, LABEL_OCCLUDED, LABEL_OUTSIDE
from rubik_dataset.errors import RubikError
from rubik_dataset.loaders.torch_dataset import read_image, resample_map
from rubik_dataset.release_io import Release, open_release
from rubik_dataset.schema import decode_labels_png

# The paper's palette: green co-visible, orange occluded, grey outside; blue for no depth (sky).
LABEL_COLORS = {
    LABEL_OUTSIDE: (0.55, 0.55, 0.55),
    LABEL_OCCLUDED: (1.00, 0.55, 0.05),
    LABEL_COVISIBLE: (0.10, 0.75, 0.25),
    LABEL_NO_DEPTH: (0.20, 0.45, 1.00),
}
_COLUMNS = ["pair_id", "scene", "image1", "image2", "channel1", "channel2", "width1", "height1", "width2",
            "height2", "overlap_pct", "scale_ratio", "viewpoint_deg", "overlap_bin", "scale_bin", "angle_bin",
            "box", "covis1", "covis2", "box_stability", "overlap_pct_std", "scale_ratio_std", "viewpoint_deg_std"]


def overlay(image: np.ndarray, labels: np.ndarray, alpha: float = 0.45) -> np.ndarray:
    """RGB uint8 H×W×3 blended with the label colours (labels resampled to the image size)."""
    lab = resample_map(np.asarray(labels, np.uint8), (image.shape[1], image.shape[0]))
    lut = np.zeros((256, 3), np.float32)
    for k, c in LABEL_COLORS.items():
        lut[k] = c
    color = lut[lab] * 255.0
    out = (1.0 - alpha) * image.astype(np.float32) + alpha * color
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def _fmt(x, spec: str, unit: str = "") -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:{spec}}{unit}"


def find_pair(release: Release | str | Path, pair_id: str | None = None, index: int | None = None,
              split: str | None = None) -> dict:
    """One pair row (as a dict) by pair id or by its index in release order."""
    rel = release if isinstance(release, Release) else open_release(release)
    if (pair_id is None) == (index is None):
        raise ValueError("give exactly one of pair_id and index")
    if index is not None:
        ids = rel.read_pairs(split, columns=["pair_id"]).column("pair_id").to_pylist()
        if not -len(ids) <= index < len(ids):
            raise RubikError(f"--index {index}: the release's {split or 'all'} split has {len(ids)} pairs "
                             f"(0..{len(ids) - 1})")
        pair_id = ids[index]
    t = rel.read_pairs(split, pair_ids=[pair_id], columns=_COLUMNS)
    if t.num_rows == 0:
        raise RubikError(f"pair {pair_id!r} is not in {rel.dir} (split {split}); list ids with "
                         "`load_rubik(release, columns=['pair_id'])`")
    return t.slice(0, 1).to_pylist()[0]


def _title(row: dict, boxes: dict[int, dict]) -> str:
    b = boxes.get(row["box"], {})
    bins = [(crit, b.get(f) if b.get(f) is not None else row[f]) for crit, f in
            (("overlap_pct", "overlap_bin"), ("scale_ratio", "scale_bin"), ("viewpoint_deg", "angle_bin"))]
    labels = ", ".join(bin_label(c, i) for c, i in bins if i is not None) or "bins n/a"
    stab = row.get("box_stability")
    sure = "" if stab is None else (
        f" · box stability {100 * stab:.0f} % (±{_fmt(row.get('overlap_pct_std'), '.1f', ' %')}, "
        f"±{_fmt(row.get('scale_ratio_std'), '.2f')}, ±{_fmt(row.get('viewpoint_deg_std'), '.1f', '°')})")
    return (f"pair {row['pair_id']} ({row['scene']}) · box {row['box']}: {labels}{sure}\n"
            f"overlap ω = {_fmt(row['overlap_pct'], '.1f', ' %')}   scale ratio δ = {_fmt(row['scale_ratio'], '.2f')}"
            f"   viewpoint angle θ = {_fmt(row['viewpoint_deg'], '.1f', '°')}")


def render_pair(release_dir, image_root, pair_id: str | None = None, index: int | None = None,
                split: str | None = None, alpha: float = 0.45, width_in: float = 12.0, verify=None):
    """The pair's figure (a `matplotlib.figure.Figure`, no pyplot state): both images with
    their co-visibility overlays, a legend and the box/bins/criteria in the title."""
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    image_root = Path(image_root)
    rel = open_release(release_dir, verify=verify)
    row = find_pair(rel, pair_id, index, split)
    boxes = {int(e["box"]): e for e in rel.box_counts() if "box" in e}
    panels, shares = [], []
    for s in ("1", "2"):
        img = read_image(image_root, row[f"image{s}"], expected=(row[f"width{s}"], row[f"height{s}"]))
        if row[f"covis{s}"] is None:
            panels.append(img)
            shares.append(None)
            continue
        lab = decode_labels_png(row[f"covis{s}"])
        panels.append(overlay(img, lab, alpha))
        shares.append({k: float((lab == k).mean()) * 100 for k in LABEL_COLORS})
    aspect = max(p.shape[0] / p.shape[1] for p in panels)
    fig = Figure(figsize=(width_in, width_in / 2 * aspect + 1.6), layout="constrained")
    axes = fig.subplots(1, 2)
    for ax, p, s in zip(axes, panels, ("1", "2")):
        ax.imshow(p)
        ax.set_title(f"image {s}: {Path(row[f'image{s}']).name}\n{row[f'channel{s}']}", fontsize=8)
        ax.set_axis_off()
    handles = []
    for k, c in LABEL_COLORS.items():
        share = " / ".join("n/a" if sh is None else f"{sh[k]:.0f} %" for sh in shares)
        handles.append(Patch(facecolor=c, edgecolor="none", label=f"{LABEL_NAMES[k]} ({share})"))
    fig.legend(handles=handles, loc="outside lower center", ncols=4, fontsize=9, frameon=False,
               title="labels (share of image 1 / image 2)", title_fontsize=9)
    fig.suptitle(_title(row, boxes), fontsize=10)
    return fig


# --------------------------------------------------------------------------- CLI
def configure_cli(parser: argparse.ArgumentParser) -> None:
    parser.description = (parser.description or "") + (
        "\n\nOverlay colours: green co-visible, orange occluded, grey outside the other view, blue no depth."
        "\n\nexamples:\n  rubik show releases/rubik-synth --images data/world --index 0 --out pair.png"
        "\n  rubik show releases/rubik-synth --images data/world --pair-id 3f2a9c0d1e4b5a67 --out pair.png")
    parser.add_argument("release", type=Path, help="release folder")
    parser.add_argument("--images", type=Path, required=True,
                        help="nuScenes root the release's image paths are relative to")
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument("--pair-id", help="the pair's id (pair_id column)")
    which.add_argument("--index", type=int, help="row number in the split, release order (0 = first)")
    parser.add_argument("--split", default=None, help="split to read (default: every split of the release)")
    parser.add_argument("--out", type=Path, default=Path("pair.png"), help="output image (PNG/PDF/SVG by suffix)")
    parser.add_argument(
        "--alpha", type=arg_float(0.0, 1.0), default=0.45, help="overlay opacity in [0, 1] (default 0.45)"
    )
    parser.add_argument("--dpi", type=arg_int(10, 2400), default=120, help="figure resolution (default 120)")


def run_cli(args: argparse.Namespace) -> int:
    fig = render_pair(
        args.release, args.images, pair_id=args.pair_id, index=args.index, split=args.split, alpha=args.alpha
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=args.dpi)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    from rubik_dataset.cli import run_module

    run_module(__name__)
