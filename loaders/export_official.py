"""`rubik export-official`: a release's pairs as the authors' `rubik.json` (`builder/official.py`),
laid out so that their `eval.py` and `scripts/extract_depths.py` run on it unchanged.

    rubik export-official releases/rubik-synth rubik.json
    rubik export-official releases/rubik-synth rubik.json --images NUSCENES_ROOT --images-out authors/nuscenes \\
        --depth-out authors/unidepths

Box keys: the original keys for a release made by `import-official`, else the box id.
Image keys are file names, as theirs. Their code opens `<nuscenes>/sweeps/<CHANNEL>/<name>`,
but a release may also use keyframes, which nuScenes keeps under `samples/`; `--images-out`
writes a tree where every image of the file is at `sweeps/<CHANNEL>/<name>` (symbolic links
to the images under `--images`, or copies with `--copy`), to pass as their nuScenes folder.
(Without it, the one-line remap in their loader is: try `samples/` where `sweeps/` has no file.)
`--depth-out` writes one `<name>.npy` per image in their `unidepths/` layout: float32 metric
depth at the image's size (the release's `eval_depth` maps, or its `depth` maps resampled to
the image size, nearest pixel, when it has no native maps), 0 where the depth is unknown.
"""
from __future__ import annotations

import argparse
import io
import os
import shutil
from pathlib import Path

import numpy as np
import torch

from rubik_dataset.builder import official
from rubik_dataset.builder.depth.maps import resize_depth
from rubik_dataset.caching import write_bytes_atomic, write_text_atomic
from rubik_dataset.errors import InputDataError
from rubik_dataset.release_io import open_release
from rubik_dataset.schema import DEPTH_CONFIG, EVAL_DEPTH_CONFIG, matrices_from_arrow


def authors_path(name: str) -> str:
    """Where the authors' eval.py opens an image of the file: sweeps/<CHANNEL>/<name>."""
    return f"sweeps/{name.split('__')[1].split('__')[0]}/{name}"


def _place(src: Path, dst: Path, copy: bool) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    if dst.is_symlink() or dst.exists():
        if dst.resolve() == src.resolve():
            return
        dst.unlink()
    if copy:
        shutil.copyfile(src, dst)
    else:
        os.symlink(src.resolve(), dst)


def export_official(release_dir, out_json, split: str | None = None, indent: int | None = None, verify=None, *,
                    images_root=None, images_out=None, copy: bool = False, depth_out=None) -> Path:
    """Write the pairs of a release as the authors' rubik.json (`{box: {scene: {pair: ...}}}`);
    optionally a `sweeps/<CHANNEL>/<name>` image tree (`images_out`, from `images_root`) and
    their `unidepths/<name>.npy` depth files (`depth_out`)."""
    rel = open_release(release_dir, verify)
    keys = (rel.manifest.get("source") or {}).get("box_keys") or {}
    t = rel.read_pairs(split, columns=["box", "scene", "image1", "image2", "K1", "K2", "cam2_from_cam1", "width1",
                                       "height1", "width2", "height2"])
    K1 = matrices_from_arrow(t.column("K1")).reshape(-1, 3, 3)
    K2 = matrices_from_arrow(t.column("K2")).reshape(-1, 3, 3)
    T = matrices_from_arrow(t.column("cam2_from_cam1")).reshape(-1, 4, 4)
    image1, image2 = t.column("image1").to_pylist(), t.column("image2").to_pylist()
    rows = ((keys.get(str(box), str(box)), scene, Path(a).name, Path(b).name, K1[k], K2[k], T[k])
            for k, (box, scene, a, b) in enumerate(zip(t.column("box").to_pylist(), t.column("scene").to_pylist(),
                                                      image1, image2)))
    sizes = {}
    for side in ("1", "2"):
        for img, w, h in zip(t.column(f"image{side}").to_pylist(), t.column(f"width{side}").to_pylist(),
                             t.column(f"height{side}").to_pylist()):
            sizes[img] = (int(w), int(h))
    names = {}
    for img in sizes:
        name = Path(img).name
        if names.setdefault(name, img) != img:
            raise InputDataError(f"images {names[name]} and {img} have the same file name: the authors' layout "
                                 "(one folder per channel, file names as keys) cannot hold both")
        official.channel_of(name, f"image {img}")
    if images_out is not None:
        if images_root is None:
            raise InputDataError("--images-out needs --images, the root the release's image paths are relative to")
        missing = [img for img in sizes if not (Path(images_root) / img).is_file()]
        if missing:
            raise InputDataError(f"{len(missing)} image(s) of the release are not under {images_root}, e.g. "
                                 f"{missing[0]}: is --images the nuScenes root the release was made from?")
        for img in sorted(sizes):
            _place(Path(images_root) / img, Path(images_out) / authors_path(Path(img).name), copy)
    if depth_out is not None:
        _export_depth(rel, sizes, Path(depth_out))
    out_json = Path(out_json)
    out_json.parent.mkdir(parents=True, exist_ok=True)
    return write_text_atomic(out_json, official.dumps(official.to_official(rows), indent=indent))


def _export_depth(rel, sizes: dict[str, tuple[int, int]], out: Path) -> None:
    config = EVAL_DEPTH_CONFIG if rel.has(EVAL_DEPTH_CONFIG) else DEPTH_CONFIG
    if not rel.has(config):
        raise InputDataError(f"--depth-out: {rel.dir} has no depth (imported without --depth)")
    store = rel.depth(config)
    missing = [img for img in sizes if img not in store]
    if missing:
        raise InputDataError(f"--depth-out: {len(missing)} image(s) have no map in {store.where}, e.g. {missing[0]}")
    out.mkdir(parents=True, exist_ok=True)
    for img in sorted(sizes):
        d = store.get(img).depth
        w, h = sizes[img]
        if d.shape != (h, w):  # their eval.py indexes the map with pixels of the 1600×900 image
            d = resize_depth(torch.from_numpy(d), (w, h), max_rel_jump=0.0).numpy()
        d = np.where(np.isfinite(d), d, 0.0).astype(np.float32)
        buf = io.BytesIO()
        np.save(buf, d, allow_pickle=False)
        write_bytes_atomic(out / (Path(img).stem + ".npy"), buf.getvalue())


def configure_cli(parser: argparse.ArgumentParser) -> None:
    parser.description = (parser.description or "") + (
        "\n\nWrites {box: {scene: {\"('img1.jpg', 'img2.jpg')\": {K1, K2, rel_pose}}}}, the format of the "
        "authors' eval.py;\noptionally the image tree and unidepths/ folder their code reads."
        "\n\nexamples:\n  rubik export-official releases/rubik-synth rubik.json"
        "\n  rubik export-official R rubik.json --images NUSCENES --images-out authors/nuscenes --depth-out "
        "authors/unidepths")
    parser.add_argument("release", type=Path, help="release folder")
    parser.add_argument("out", type=Path, help="JSON file to write")
    parser.add_argument("--split", default=None, help="only this split (default: all)")
    parser.add_argument("--indent", type=int, default=None, help="pretty-print with this indent")
    parser.add_argument("--images", type=Path, default=None, help="root of the release's images (with --images-out)")
    parser.add_argument("--images-out", type=Path, default=None,
                        help="write a tree with every image at sweeps/<CHANNEL>/<name>, as the authors' eval.py opens "
                             "them (symbolic links, or copies with --copy)")
    parser.add_argument("--copy", action="store_true", help="copy the images instead of linking them")
    parser.add_argument("--depth-out", type=Path, default=None,
                        help="write <name>.npy float32 depth maps at image size (the authors' unidepths/ layout)")


def run_cli(args: argparse.Namespace) -> int:
    p = export_official(args.release, args.out, split=args.split, indent=args.indent, images_root=args.images,
                        images_out=args.images_out, copy=args.copy, depth_out=args.depth_out)
    print(f"wrote {p}" + (f", images under {args.images_out}/sweeps/" if args.images_out else "")
          + (f", depth under {args.depth_out}/" if args.depth_out else ""))
    return 0


if __name__ == "__main__":
    from rubik_dataset.cli import run_module

    run_module(__name__)
