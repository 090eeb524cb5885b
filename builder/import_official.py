"""`rubik import-official`: a release from the authors' `rubik.json` and a nuScenes tree.

    rubik import-official rubik.json --root /data/nuscenes --out releases/rubik-official
    rubik import-official rubik.json --root /data/nuscenes --out releases/rubik-official --depth unidepths/

Parse (`official.py`: format, box keys) -> images resolved under the root -> depth
(`depth/imported.py`: the authors' `<name>.npy` maps, a `rubik depth` cache or a provider;
checked up front, cached per image, resumable, on the executor) -> the shared label step
(`criteria.label_pairs`) -> the box keys checked against the computed criteria ->
`release_io.write_release`.

Without depth the criteria and label maps are null and `rubik eval` reports rotation and
translation-direction errors only (no metric scale, so no success). With depth, the release
also holds `eval_depth`: the maps at their native resolution (float16 unless
`depth_dtype="float32"`), which `rubik eval` samples for the metric scale exactly as the
authors' `eval.py` does. The box of a pair is the one its key names (the benchmark is the
file); the computed criteria check that reading: a table of key -> computed box is printed,
and the import stops with it when they disagree for more than `max_box_disagreement` of the
pairs (a key numbering we misread). Absolute poses are not part of the file and stay null.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow as pa

from rubik_dataset import schema
from rubik_dataset.boxes import assign_bins, assign_box, load_box_set
from rubik_dataset.builder import criteria, official
from rubik_dataset.builder.depth.imported import ImageInfo, eval_meta, prepare_depth
from rubik_dataset.builder.depth.stage import depth_npy_bytes, load_depth, record_meta
from rubik_dataset.builder.executors import add_executor_arguments, executor_from_args
from rubik_dataset.caching import write_text_atomic
from rubik_dataset.config import arg_float, arg_int, arg_resolution, format_resolution
from rubik_dataset.conventions import DEFAULT_RESOLUTION
from rubik_dataset.errors import InputDataError
from rubik_dataset.images import image_size
from rubik_dataset.release_io import LazyTable, output_lock, write_release

MAX_BOX_DISAGREEMENT = 0.2  # share of pairs whose computed box differs from their key's before the import stops


def resolve_image(root: Path, name: str, channel: str, where: str) -> str:
    for d in official.SOURCE_DIRS:
        rel = f"{d}/{channel}/{name}"
        if (root / rel).is_file():
            return rel
    raise InputDataError(f"{where}: image {name} not found under {root}/sweeps/{channel}/ (nor samples/): "
                         "is --root the nuScenes root holding the images?")


def _images(root: Path, pairs: official.OfficialPairs):
    """Every image of the file resolved under the root, once: (rel1, rel2, {rel: info dict})."""
    images: dict[str, dict] = {}
    by_name: dict[str, str] = {}
    rels = ([], [])
    for side, (names, Ks) in enumerate(((pairs.name1, pairs.K1), (pairs.name2, pairs.K2))):
        for i, name in enumerate(names):
            rel = by_name.get(name)
            if rel is None:
                channel = official.channel_of(name, pairs.where(i))
                rel = resolve_image(root, name, channel, pairs.where(i))
                by_name[name] = rel
                images[rel] = {"K": Ks[i], "size": image_size(root / rel), "scene": pairs.scene[i],
                               "channel": channel, "timestamp": official.timestamp_of(name), "first": (side, i)}
            elif not np.allclose(images[rel]["K"], Ks[i], rtol=1e-9, atol=1e-9):
                raise InputDataError(f"{pairs.where(i)}: image {name} has intrinsics that differ from another "
                                     "pair's for the same image")
            rels[side].append(rel)
    return rels[0], rels[1], images


# --------------------------------------------------------------------------- box keys vs criteria
def box_agreement(keys: list[str], assigned: np.ndarray, crit: dict, boxes) -> dict:
    """The file's boxes against the boxes of the computed criteria: per key, how many pairs the
    criteria put in the key's box, and where the others fall."""
    got = assign_box(assign_bins(crit["overlap_pct"], crit["scale_ratio"], crit["viewpoint_deg"]), boxes)
    computed = np.where(np.ma.getmaskarray(got), -1, np.ma.getdata(got))
    rows = {}
    for key in dict.fromkeys(keys):
        sel = np.asarray([k == key for k in keys])
        box = int(assigned[sel][0])
        c = Counter(int(x) for x in computed[sel])
        rows[key] = {"box": box, "pairs": int(sel.sum()), "agree": int(c.get(box, 0)),
                     "computed": {("none" if b < 0 else str(b)): n for b, n in c.most_common()}}
    n = len(keys)
    agree = int((computed == assigned).sum())
    return {"pairs": n, "agree": agree, "disagree_fraction": 1 - agree / max(n, 1), "keys": rows}


def agreement_table(agreement: dict) -> list[str]:
    lines = [f"  {'key':>24}  box  pairs  same box by criteria   computed boxes (most common first)"]
    for key, r in agreement["keys"].items():
        top = ", ".join(f"{b}: {n}" for b, n in list(r["computed"].items())[:4])
        lines.append(f"  {key!r:>24}  {r['box']:>3}  {r['pairs']:>5}  {r['agree']:>6} "
                     f"({100 * r['agree'] / max(r['pairs'], 1):5.1f} %)       {top}")
    return lines


def suggested_map(agreement: dict) -> dict[str, int] | None:
    """key -> the box most of its pairs fall in by their criteria, when that is one-to-one."""
    out = {}
    for key, r in agreement["keys"].items():
        best = next((b for b in r["computed"] if b != "none"), None)
        if best is None:
            return None
        out[key] = int(best)
    return out if len(set(out.values())) == len(out) else None


# --------------------------------------------------------------------------- tables
def _pairs_table(order, pairs, rel1, rel2, pair_ids, images, box_of_key, by_id, crit, split) -> pa.Table:
    n = len(order)
    cols = {c.name: [None] * n for c in schema.PAIR_COLUMNS}
    for j, i in enumerate(order):
        b = by_id[box_of_key[pairs.box_key[i]]]
        for s, rel, K in (("1", rel1[i], pairs.K1[i]), ("2", rel2[i], pairs.K2[i])):
            im = images[rel]
            cols[f"image{s}"][j] = rel
            cols[f"channel{s}"][j] = im["channel"]
            cols[f"timestamp{s}"][j] = im["timestamp"]
            cols[f"width{s}"][j] = int(im["size"][0])
            cols[f"height{s}"][j] = int(im["size"][1])
            cols[f"K{s}"][j] = K.tolist()
        cols["pair_id"][j] = pair_ids[i]
        cols["split"][j] = split
        cols["scene"][j] = pairs.scene[i]
        cols["cam2_from_cam1"][j] = pairs.rel_pose[i].tolist()
        cols["box"][j] = b.id
        cols["overlap_bin"][j], cols["scale_bin"][j], cols["angle_bin"][j] = b.bins
        if crit is not None:
            for name in criteria.CRITERIA:
                v = crit[name][i]
                cols[name][j] = float(v) if np.isfinite(v) else None
            cols["covis1"][j], cols["covis2"][j] = crit["labels1"][i], crit["labels2"][i]
            cols["label_width"][j], cols["label_height"][j] = (int(x) for x in crit["label_size"][i])
    return pa.table(cols, schema=schema.arrow_schema(schema.PAIRS_CONFIG))


def _depth_rows(used, dep, label):
    def make(start, stop):
        cols = {c.name: [] for c in schema.DEPTH_COLUMNS}
        for rel in used[start:stop]:
            (w, h), K = record_meta(dep.cache, rel)
            for name, v in (("image", rel), ("depth", depth_npy_bytes(dep.cache, rel)), ("depth_width", w),
                            ("depth_height", h), ("K_depth", K.tolist()), ("provider", label)):
                cols[name].append(v)
        return pa.table(cols, schema=schema.arrow_schema(schema.DEPTH_CONFIG))

    return LazyTable(schema.arrow_schema(schema.DEPTH_CONFIG), len(used), make)


def _eval_rows(used, infos, dep, label):
    def make(start, stop):
        cols = {c.name: [] for c in schema.EVAL_DEPTH_COLUMNS}
        for rel in used[start:stop]:
            blob = dep.eval_bytes(rel)
            (w, h), K = eval_meta(blob, infos[rel])
            for name, v in (("image", rel), ("depth", blob), ("depth_width", w), ("depth_height", h),
                            ("K_depth", K.tolist()), ("provider", label)):
                cols[name].append(v)
        return pa.table(cols, schema=schema.arrow_schema(schema.EVAL_DEPTH_CONFIG))

    return LazyTable(schema.arrow_schema(schema.EVAL_DEPTH_CONFIG), len(used), make)


def _eval_stats(used, dep) -> dict:
    """Size, dtype and uncompressed bytes of the eval maps, from their headers (for the card)."""
    sizes, raw = Counter(), 0
    for rel in used:
        w, h = dep.eval_size(rel)
        sizes[(w, h)] += 1
        raw += w * h * (2 if dep.eval_dtype == "float16" else 4)
    common = list(sizes.most_common(1)[0][0]) if len(sizes) == 1 else "mixed"
    return {"size": common if common != "mixed" else ["mixed", ""], "dtype": dep.eval_dtype, "source": dep.label,
            "raw_bytes": raw}


# --------------------------------------------------------------------------- import
def import_official(json_path, root, out, depth=None, *, split: str = "test", version: str = "1.0.0-official",
                    boxes: str = "paper", box_map=None, resolution=DEFAULT_RESOLUTION, eval_depth: bool = True,
                    depth_dtype: str = "float16", provider_conf: dict | None = None, tau: float = 0.05,
                    eps_deg: float = 5.0, labels: str = "paper", batch_size: int = 8, work_dir=None, executor=None,
                    max_box_disagreement: float = MAX_BOX_DISAGREEMENT, refresh: bool = False,
                    progress: bool = True, overwrite: bool = False) -> Path:
    """Build a release at `out` from the authors' `json_path` and the nuScenes images under `root`.

    depth: None (criteria and label maps null), a folder of `<image name>.npy` metric depth
    maps, a `rubik depth` cache folder, or a depth provider name (cached in `work_dir`).
    `box_map`: a JSON file {file key: box id or [o, s, a]} for box keys in a numbering not
    read automatically. `eval_depth`: also store the native-resolution maps for the
    evaluator (`depth_dtype`). `labels`: the label preset of the criteria and maps, "paper" by
    default (the authors' file was made with the paper's test). Returns `out`."""
    json_path, root, out = Path(json_path), Path(root), Path(out)
    label_params = criteria.LabelParams.preset(labels, tau=tau, eps_deg=eps_deg)  # ConfigError if unknown
    if not root.is_dir():
        raise InputDataError(f"--root {root} is not a folder: pass the nuScenes root")
    raw = json_path.read_bytes() if json_path.is_file() else None
    pairs = official.parse_official(official.read_official(json_path), json_path.name)
    box_set = load_box_set(boxes)
    by_id = {b.id: b for b in box_set}
    keys = official.box_keys(pairs.box_key, box_set,
                             official.read_box_map(box_map, box_set) if box_map is not None else None)
    work = Path(work_dir) if work_dir is not None else out.with_name(out.name + ".work")
    log = (lambda *a: print(*a, file=sys.stderr)) if progress else (lambda *a: None)

    with output_lock(out, overwrite):
        rel1, rel2, images = _images(root, pairs)
        pair_ids, seen = [], {}
        for i, (a, b) in enumerate(zip(rel1, rel2)):
            pid = schema.make_pair_id(a, b)
            if pid in seen:
                raise InputDataError(f"{pairs.where(i)}: pair ({pairs.name1[i]}, {pairs.name2[i]}) occurs twice "
                                     f"(also {pairs.where(seen[pid])})")
            seen[pid] = i
            pair_ids.append(pid)
        assigned = np.asarray([keys.ids[k] for k in pairs.box_key], np.int64)
        infos = {rel: ImageInfo(rel, tuple(int(x) for x in im["size"]), np.asarray(im["K"])) for rel, im in
                 images.items()}
        used = sorted(images)
        log(f"rubik import-official: {len(pairs)} pairs, {len(images)} images, {len(set(pairs.scene))} scenes; "
            f"box keys read as {keys.form}:")
        counts = Counter(pairs.box_key)
        for line in keys.describe(box_set, counts):
            log(line)
        for note in keys.notes:
            log(f"  note: {note}")
        if pairs.n_3x4:
            log(f"  {pairs.n_3x4} rel_pose given as 3×4 [R | t] (completed with the row [0, 0, 0, 1])")

        crit, dep, agreement = None, None, None
        if depth is not None:
            dep = prepare_depth(depth, root, [infos[r] for r in used], work, resolution, eval_depth=eval_depth,
                                eval_dtype=depth_dtype, provider_conf=provider_conf, executor=executor,
                                refresh=refresh, progress=progress)
            if dep.note:
                log(f"  note: {dep.note}")
            maps = criteria.ImageMaps(lambda rel: _record(dep.cache, rel))
            by_scene = sorted(range(len(pairs)), key=lambda i: (pairs.scene[i], rel1[i]))  # map reuse
            got = criteria.label_pairs(maps, [rel1[i] for i in by_scene], [rel2[i] for i in by_scene],
                                       pairs.rel_pose[by_scene], label_params, max(1, batch_size), progress=progress)
            crit = {k: np.empty_like(v) for k, v in got.items()}
            for k, v in got.items():
                crit[k][by_scene] = v
            agreement = box_agreement(pairs.box_key, assigned, crit, box_set)
            log(f"  the computed criteria put {agreement['agree']} of {agreement['pairs']} pairs "
                f"({100 * (1 - agreement['disagree_fraction']):.1f} %) in the box of their key:")
            for line in agreement_table(agreement):
                log(line)
            if agreement["disagree_fraction"] > max_box_disagreement:
                raise _disagreement_error(agreement, keys, max_box_disagreement, work)
        elif keys.form.startswith("box ids"):
            log("  note: without --depth the box ids cannot be checked; a file numbering its boxes otherwise "
                "(e.g. in the grid order of the bins) would be misread: pass --depth, or --box-map")

        order = sorted(range(len(pairs)), key=lambda i: (assigned[i], pair_ids[i]))
        tables = {schema.PAIRS_CONFIG: _pairs_table(order, pairs, rel1, rel2, pair_ids, images, keys.ids, by_id,
                                                    crit, split),
                  schema.IMAGES_CONFIG: _images_table(used, images)}
        eval_info = None
        if dep is not None:
            tables[schema.DEPTH_CONFIG] = _depth_rows(used, dep, dep.label)
            if dep.eval_kind is not None:
                tables[schema.EVAL_DEPTH_CONFIG] = _eval_rows(used, infos, dep, f"{dep.label}:{dep.eval_dtype}")
                eval_info = _eval_stats(used, dep)
        n_per_box = Counter(int(b) for b in assigned)
        used_boxes = [by_id[bid] for bid in sorted(n_per_box)]
        box_counts = [{"box": bid, "requested": n, "available": n, "sampled": n, "shortfall": 0, "in_release": n}
                      for bid, n in sorted(n_per_box.items())]
        scenes = list(dict.fromkeys(pairs.scene))
        work_res = None
        if dep is not None:
            work_res = list(record_meta(dep.cache, used[0])[0])
        config = {"importer": "official", "json": json_path.name, "depth": None if dep is None else dep.label,
                  "resolution": work_res, "eval_depth": None if eval_info is None else eval_info["dtype"],
                  "boxes": boxes, "tau": tau, "eps_deg": eps_deg, "labels": labels, "pairs_per_box": None,
                  "seed": None}
        stats = {"n_pairs_total": len(pairs), "n_candidates": len(pairs), "n_eligible": len(pairs),
                 "eval_depth": eval_info}
        manifest = {
            "source": {"dataset": "nuScenes", "root": str(root.resolve()), "official_json": str(json_path.resolve()),
                       "official_sha256": hashlib.sha256(raw).hexdigest() if raw is not None else None,
                       "box_keys": {str(bid): key for key, bid in keys.ids.items()}, "box_key_form": keys.form,
                       "box_key_notes": list(keys.notes), "rel_pose_3x4": pairs.n_3x4},
            "split": split,
            "scenes": scenes,
            "config": config,
            "counts": {"criteria_outside_their_box": None if agreement is None else
                       agreement["pairs"] - agreement["agree"]},
            "box_agreement": agreement,
            "eval_depth": eval_info,
            "boxes": box_counts,
        }
        out = write_release(out, tables, split=split, boxes=used_boxes, box_counts=box_counts, version=version,
                            card_config=config, card_stats=stats, scenes=scenes, manifest_extra=manifest,
                            progress=progress)
    extra = "" if dep is None else f"; depth {dep.label}" + (
        f", eval_depth {eval_info['size'][0]}×{eval_info['size'][1]} {eval_info['dtype']}" if eval_info else "")
    log(f"rubik import-official: {len(pairs)} pairs in {len(used_boxes)} boxes, {len(scenes)} scenes{extra} -> {out}")
    return out


def _record(cache, rel):
    r = load_depth(cache, rel)
    return r.depth, r.normals, r.K


def _images_table(used, images) -> pa.Table:
    cols = {c.name: [] for c in schema.IMAGE_COLUMNS}
    for rel in used:
        im = images[rel]
        for name, v in (("image", rel), ("scene", im["scene"]), ("channel", im["channel"]),
                        ("timestamp", im["timestamp"]), ("width", int(im["size"][0])), ("height", int(im["size"][1])),
                        ("K", np.asarray(im["K"]).tolist()), ("cam_from_world", None), ("lift_residual_m", None)):
            cols[name].append(v)
    return pa.table(cols, schema=schema.arrow_schema(schema.IMAGES_CONFIG))


def _disagreement_error(agreement, keys, limit, work: Path) -> InputDataError:
    msg = [f"the box keys, read as {keys.form}, disagree with the pairs' computed criteria for "
           f"{100 * agreement['disagree_fraction']:.1f} % of the pairs (more than {100 * limit:g} %): the keys are "
           "probably numbered otherwise. Key -> box as read, and the boxes the criteria give:"]
    msg += agreement_table(agreement)
    guess = suggested_map(agreement)
    if guess is not None:
        work.mkdir(parents=True, exist_ok=True)
        path = work / "box-map.suggested.json"
        write_text_atomic(path, json.dumps(guess, indent=1) + "\n")
        msg.append(f"A map following the criteria (each key -> the box most of its pairs fall in) is in {path}: "
                   "check it and pass --box-map with it.")
    msg.append("If the keys are right and the depth disagrees with the authors' (e.g. other depth maps), pass "
               "--max-box-disagreement 1 to keep the keys' boxes.")
    return InputDataError("\n".join(msg))


# --------------------------------------------------------------------------- CLI
def configure_cli(parser: argparse.ArgumentParser) -> None:
    parser.description = (parser.description or "") + (
        "\n\nThe file is {box: {scene: {\"('img1.jpg', 'img2.jpg')\": {K1, K2, rel_pose}}}} (the authors'\n"
        "release); images are looked up under ROOT/sweeps/<CHANNEL>/ (then samples/). Without --depth the\n"
        "criteria and co-visibility maps are null and `rubik eval` scores rotation and translation\n"
        "direction only. With --depth the release also holds eval_depth, the maps at native resolution\n"
        "for the metric scale (the authors' protocol)."
        "\n\nexamples:\n  rubik import-official rubik.json --root /data/nuscenes --out releases/rubik-official"
        "\n  rubik import-official rubik.json --root /data/nuscenes --out releases/rubik-official --depth unidepths/"
        "\n  rubik import-official rubik.json ... --box-map my_keys.json --workers 2")
    parser.add_argument("json", type=Path, help="the authors' rubik.json")
    parser.add_argument("--root", type=Path, required=True, help="nuScenes root (holds sweeps/ and samples/)")
    parser.add_argument("--out", type=Path, required=True, help="release folder to write")
    parser.add_argument("--depth", default=None,
                        help="depth for criteria, maps and the metric scale: a folder of <name>.npy metric depth maps "
                             "(the authors' unidepths/), a `rubik depth` cache, or a provider name (e.g. paper, truth)")
    parser.add_argument(
        "--resolution",
        type=arg_resolution,
        default=DEFAULT_RESOLUTION,
        help=f"working resolution WxH of the label maps and the depth config (default "
        f"{format_resolution(DEFAULT_RESOLUTION)}; 'native' keeps each map's size)",
    )
    parser.add_argument("--eval-depth", choices=("native", "none"), default="native",
                        help="store the depth maps at native resolution as the eval_depth config, which `rubik eval` "
                             "samples for the metric scale like the authors' eval.py (default native)")
    parser.add_argument("--depth-dtype", choices=schema.DEPTH_DTYPES, default="float16",
                        help="storage of eval_depth (default float16: 2.9 MB a 1600×900 map; float32: the authors' "
                             "values exactly, twice the size)")
    parser.add_argument("--box-map", type=Path, default=None,
                        help="JSON {file key: box id or [overlap_bin, scale_bin, angle_bin]} for box keys in a form "
                             "or numbering not read automatically")
    parser.add_argument("--max-box-disagreement", type=arg_float(0.0, 1.0), default=MAX_BOX_DISAGREEMENT,
                        help="with --depth: stop when more than this share of pairs fall outside their key's box by "
                             f"their computed criteria (default {MAX_BOX_DISAGREEMENT})")
    parser.add_argument("--split", default="test", help="split name of the release (default test)")
    parser.add_argument("--version", default="1.0.0-official", help="release version")
    parser.add_argument("--boxes", default="paper", help="box set: 'paper' or a boxes.json (default paper)")
    parser.add_argument(
        "--work", "--work-dir", dest="work", type=Path, default=None, help="cache for depth (default OUT.work)"
    )
    parser.add_argument("--labels", default="paper", choices=sorted(criteria.LABEL_PRESETS),
                        help="co-visibility test of the criteria and label maps: 'paper' (the authors' file was made "
                             "with it; default) or 'robust' (rubik build's default, docs/core.md)")
    parser.add_argument("--batch-size", type=arg_int(1), default=8, help="pairs per co-visibility call")
    parser.add_argument("--workers", type=arg_int(1, 256), default=1,
                        help="processes converting .npy depth maps (local executor; default 1)")
    parser.add_argument("--refresh", action="store_true", help="recompute a depth cache made with other settings")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing release at --out")
    add_executor_arguments(parser)


def run_cli(args: argparse.Namespace) -> int:
    with executor_from_args(args, workers=args.workers) as ex:
        import_official(
            args.json,
            args.root,
            args.out,
            depth=args.depth,
            split=args.split,
            version=args.version,
            boxes=args.boxes,
            box_map=args.box_map,
            resolution=args.resolution,
            eval_depth=args.eval_depth == "native",
            depth_dtype=args.depth_dtype,
            labels=args.labels,
            batch_size=args.batch_size,
            work_dir=args.work,
            executor=ex,
            max_box_disagreement=args.max_box_disagreement,
            refresh=args.refresh,
            overwrite=args.overwrite,
        )
    return 0


if __name__ == "__main__":
    from rubik_dataset.cli import run_module

    run_module(__name__)
