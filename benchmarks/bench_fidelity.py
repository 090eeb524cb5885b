"""Release-level fidelity: the co-visible masks and boxes of built releases against exact visibility.

    python benchmarks/bench_fidelity.py                                  # CI world, 200×113, paper + robust
    python benchmarks/bench_fidelity.py --resolution 80x45 --labels robust --max-pairs 40
    python benchmarks/bench_fidelity.py --world data/world --work /tmp/fid --scenes 2 --duration 6 \\
        --synth-size 400x225                                              # reuse a world synthesised like that

Steps:
1. the embedded world (`rubik synth`, default the CI preset `TEST_PRESET`) is written to
   `<work>/world` unless `--world` names one (then `--scenes/--seed/--synth-size/--duration`
   must be the ones it was made with: its geometry is rebuilt from them with
   `plan_scene`, and checked against its truth depth);
2. one release per label preset (`--labels`) is built from it with exact (`truth`) depth at
   `--resolution` (`TEST_CONFIG` otherwise), work caches shared in `<work>/build.work`;
3. exact visibility of every released pair at the working resolution: the ray through each
   pixel centre of image 1 (true pose, K rescaled per SPEC §1) is cast into the world; its
   first hit X is co-visible iff it projects into image 2 (true pose) and the ray from camera
   2's centre towards X first hits the world within `--tol-abs` / `--tol-rel` of X; same for
   image 2. Exact criteria (SPEC §3) from those masks and the exact points; exact box;
4. the released masks and boxes are compared with the exact ones (IoU of the co-visible
   pixels of both images together; share of pairs whose released box is the exact box),
   and the labels are recomputed with `pair_criteria` under controlled inputs to split the
   error by cause:
   - exact depth (ray-cast z at the working pixel centres, exact normals) + true poses, for
     each label option alone and for the presets: the label rule (normal test, depth
     sampling) alone;
   - the release's depth maps (truth resized to the working resolution by the builder,
     float16 cache) + true poses: adds the resizing;
   - + lifted poses: the release's own inputs (should reproduce the release: a check);
   - release depth with noise (`--noise`: a global scale error exp(σ z), one draw per image,
     and a smooth multiplicative field exp(σ f) with the `truth` provider's model, 4 cells
     across) + true poses: what depth noise does (normals left exact).

Exact visibility has no normal test: a surface facing away from camera 2 is hidden by the
object it belongs to. Each image is cast in the world as it is at its timestamp (the moving
traffic placed by `traffic.world_at`, as the renderer places it): a point of image 1 on a
car that has moved by the time of image 2 is not co-visible, since camera 2 then finds no
surface within the tolerance of it. Results: a table per preset, `--json` (default
benchmarks/results/fidelity.json).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import platform
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import torch

from rubik_dataset import schema
from rubik_dataset.boxes import paper_boxes
from rubik_dataset.builder import build
from rubik_dataset.builder.criteria import LabelParams
from rubik_dataset.builder.depth.maps import working_intrinsics
from rubik_dataset.builder.depth.noise import seed_for, smooth_field
from rubik_dataset.builder.depth.stage import load_depth
from rubik_dataset.builder.sample import box_criteria
from rubik_dataset.covisibility import COVISIBLE, LabelOptions, pair_criteria
from rubik_dataset.geometry import relative_pose, rotation_error_deg
from rubik_dataset.testing import TEST_CONFIG, TEST_PRESET
from rubik_dataset.world import raycast as RC
from rubik_dataset.world import synth
from rubik_dataset.world import traffic as TR
from rubik_dataset.world.plan import TERRAIN_AMPLITUDE_M, plan_scene
from rubik_dataset.world.render import camera_rays

OUTSIDE, OCCLUDED, NO_DEPTH = 0, 1, 3


# --------------------------------------------------------------------------- exact visibility
def cast(world, origin: np.ndarray, dirs: torch.Tensor, K: np.ndarray, cam_from_world: np.ndarray,
         uv: np.ndarray, tile: int = 64) -> RC.Hit:
    """First hits of unit rays (R, 3) from one camera centre, `uv` (R, 2) their pixel positions
    in that camera: the objects are culled per `tile`×`tile` pixel tile to the tile's pyramid
    (`cull_frustum`, exact, as the renderer does), then the terrain is cast for all rays."""
    if len(dirs) == 0:  # the fields' shapes and dtypes, from one ray
        one = cast(world, origin, torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64), K, cam_from_world,
                   np.zeros((1, 2)), tile)
        return RC.Hit(**{f.name: getattr(one, f.name)[:0] for f in dataclasses.fields(RC.Hit)})
    o = torch.as_tensor(origin, dtype=torch.float64).expand_as(dirs).contiguous()
    Kinv = np.linalg.inv(np.asarray(K, np.float64))
    Rt = np.asarray(cam_from_world, np.float64)[:3, :3].T
    tid = np.floor((uv + 0.5) / tile).astype(np.int64)
    key = tid[:, 1] * 100003 + tid[:, 0]
    order = np.argsort(key, kind="stable")
    keys, starts = np.unique(key[order], return_index=True)
    ends = np.append(starts[1:], len(order))
    fields = [f.name for f in dataclasses.fields(RC.Hit)]
    best = None  # every ray is in exactly one tile, so every row is written
    for k, a, b in zip(keys, starts, ends):
        tx, ty = k % 100003, k // 100003
        u0, u1 = tx * tile - 0.5, (tx + 1) * tile - 0.5   # the tile's pixel rectangle (continuous)
        v0, v1 = ty * tile - 0.5, (ty + 1) * tile - 0.5
        corners = np.array([[u0, v0, 1], [u1, v0, 1], [u1, v1, 1], [u0, v1, 1]], np.float64) @ Kinv.T @ Rt.T
        vis = RC.cull_frustum(world, np.asarray(origin, np.float64), corners)
        rows = torch.as_tensor(order[a:b])
        h = RC.intersect(world, o[rows], dirs[rows], vis, terrain=False)
        if best is None:
            best = RC.Hit(**{f: getattr(h, f).new_empty((len(dirs),) + getattr(h, f).shape[1:]) for f in fields})
        for f in fields:
            getattr(best, f)[rows] = getattr(h, f)
    return RC.intersect_terrain(world, o, dirs, best)


def surface(world, K: np.ndarray, cam_from_world: np.ndarray, W: int, H: int):
    """Exact first hits of the pixel-centre rays of a camera: world points (H·W, 3) (NaN = sky),
    z-depth (H, W) (inf = sky) and camera-frame unit normals facing the camera (H, W, 3)."""
    o, d, dc = camera_rays(K, cam_from_world, H, W)
    v, u = np.mgrid[0:H, 0:W]
    hit = cast(world, o[0].numpy(), d, K, cam_from_world, np.stack([u.ravel(), v.ravel()], 1).astype(np.float64))
    t = hit.t
    X = o + t[:, None] * d
    X[~torch.isfinite(t)] = math.nan
    R = torch.as_tensor(np.asarray(cam_from_world)[:3, :3], dtype=torch.float64)
    n = hit.normal @ R.T
    n = torch.where(((n * dc).sum(-1) > 0)[:, None], -n, n)
    depth = (t * dc[:, 2]).reshape(H, W)
    return X.numpy(), depth.numpy(), n.reshape(H, W, 3).numpy()


def visible_from(world, X: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray, W: int, H: int,
                 tol_abs: float = 0.01, tol_rel: float = 0.005, hit_fn=None) -> np.ndarray:
    """Labels (SPEC §2 values) of world points X (N, 3) (NaN = no point) seen from a camera:
    3 no point, 0 outside its image (pixel centres span [0, W-1] × [0, H-1]), 1 hidden, 2 the
    ray from the camera centre towards X first hits the world within max(tol_abs, tol_rel·|X-c|)
    of X. `hit_fn(origin, dirs) -> t` replaces the world's ray cast (tests)."""
    T = np.asarray(cam_from_world, np.float64)
    lab = np.full(len(X), NO_DEPTH, np.uint8)
    ok = np.isfinite(X).all(1)
    Xc = X[ok] @ T[:3, :3].T + T[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * Xc[:, 0] / Xc[:, 2] + K[0, 1] * Xc[:, 1] / Xc[:, 2] + K[0, 2]
        v = K[1, 1] * Xc[:, 1] / Xc[:, 2] + K[1, 2]
    inside = (Xc[:, 2] > 0) & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    sub = np.full(int(ok.sum()), OUTSIDE, np.uint8)
    if inside.any():
        c = -T[:3, :3].T @ T[:3, 3]
        ray = X[ok][inside] - c
        dist = np.linalg.norm(ray, axis=1)
        dirs = ray / dist[:, None]
        if hit_fn is None:
            uv = np.stack([u[inside], v[inside]], 1)
            t = cast(world, c, torch.from_numpy(dirs), K, T, uv).t.numpy()
        else:
            t = np.asarray(hit_fn(c, dirs))
        # the first hit is X itself (within the tolerance): not before it (hidden), not beyond it
        # (nothing there at this camera's time: an object that has moved)
        seen = np.abs(t - dist) <= np.maximum(tol_abs, tol_rel * dist)
        sub[inside] = np.where(seen, COVISIBLE, OCCLUDED)
    lab[ok] = sub
    return lab


def exact_criteria(X1: np.ndarray, X2: np.ndarray, lab1: np.ndarray, lab2: np.ndarray, T1: np.ndarray,
                   T2: np.ndarray) -> tuple[float, float, float]:
    """SPEC §3 criteria from exact masks and exact world points (both images)."""
    c1 = -T1[:3, :3].T @ T1[:3, 3]
    c2 = -T2[:3, :3].T @ T2[:3, 3]
    n = lab1.size + lab2.size
    P1, P2 = X1[lab1.reshape(-1) == COVISIBLE], X2[lab2.reshape(-1) == COVISIBLE]
    overlap = 100.0 * (len(P1) + len(P2)) / n
    if len(P1) + len(P2) == 0:
        return 0.0, math.nan, math.nan
    a = np.concatenate([P1 - c1, P2 - c2])       # from its own camera
    b = np.concatenate([P1 - c2, P2 - c1])       # from the other camera
    da, db = np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1)
    ratio = np.maximum(da / db, db / da)
    cosang = np.clip((a * b).sum(1) / (da * db), -1, 1)
    return overlap, float(np.median(ratio)), float(np.degrees(np.median(np.arccos(cosang))))


# --------------------------------------------------------------------------- world and releases
def _size(text: str) -> tuple[int, int]:
    w, h = text.lower().split("x")
    return int(w), int(h)


def make_world(args, work: Path) -> tuple[Path, dict]:
    root = Path(args.world) if args.world else work / "world"
    w, h = args.synth_size
    if not args.world or not (root / "truth" / "cameras.parquet").exists():
        t0 = time.perf_counter()
        synth.main(root, scenes=args.scenes, seed=args.seed, width=w, height=h, duration=args.duration,
                   workers=args.workers, progress=False, terrain_amplitude=args.terrain_amplitude)
        print(f"world: {root} ({time.perf_counter() - t0:.0f} s)")
    worlds = {}
    for i in range(args.scenes):
        plan = plan_scene(i, args.seed, args.duration, 12, 2.0, terrain_amplitude=args.terrain_amplitude)
        worlds[plan.name] = plan.world
    return root, worlds


def moving_vehicles(worlds: dict) -> int:
    """Moving vehicles of the rebuilt scenes (placed per image by `at`)."""
    return sum(len(getattr(w.traffic, "movers", ()) or ()) for w in worlds.values())


def at(worlds: dict, truth_row: dict):
    """The world of an image as its camera saw it: static geometry plus the traffic at its timestamp."""
    return TR.world_at(worlds[truth_row["scene"]], int(truth_row["timestamp"]))


def check_world(root: Path, worlds: dict, truth: dict) -> float:
    """Largest relative difference between the truth depth and a ray cast of the rebuilt
    geometry, on a 32×18 pixel grid of the first image of each scene."""
    worst = 0.0
    for scene in worlds:
        row = next(r for r in truth.values() if r["scene"] == scene)
        world = at(worlds, row)
        D = np.load(root / "truth" / row["depth"])
        H, W = D.shape
        K = np.asarray(row["K"])
        o, d, dc = camera_rays(K, np.asarray(row["cam_from_world"]), H, W)
        idx = (np.arange(18)[:, None] * (H // 18) * W + np.arange(32)[None, :] * (W // 32)).reshape(-1)
        sel = torch.as_tensor(idx)
        uv = np.stack([idx % W, idx // W], 1).astype(np.float64)
        z = (cast(world, o[0].numpy(), d[sel], K, np.asarray(row["cam_from_world"]), uv).t * dc[sel, 2]).numpy()
        ref = D.reshape(-1)[idx].astype(np.float64)
        both = np.isfinite(z) & np.isfinite(ref)
        if (np.isfinite(z) != np.isfinite(ref)).any():
            return math.inf
        worst = max(worst, float(np.max(np.abs(z[both] - ref[both]) / ref[both])) if both.any() else 0.0)
    return worst


def build_release(root: Path, work: Path, labels: str, args) -> Path:
    out = work / f"release-{labels}-{args.resolution[0]}x{args.resolution[1]}"
    if (out / "data" / "pairs").exists() and not args.rebuild:
        return out
    conf = dataclasses.replace(TEST_CONFIG, labels=labels, resolution=tuple(args.resolution),
                               pairs_per_box=args.pairs_per_box)
    t0 = time.perf_counter()
    build.main(root, out, conf=conf, work_dir=work / "build.work", progress=False, overwrite=True)
    print(f"built {out.name} ({time.perf_counter() - t0:.0f} s)")
    return out


def read_pairs(release: Path) -> list[dict]:
    files = sorted((release / "data" / "pairs").glob("*.parquet"))
    cols = ["pair_id", "scene", "image1", "image2", "K1", "K2", "cam1_from_world", "cam2_from_world",
            "overlap_pct", "scale_ratio", "viewpoint_deg", "box", "covis1", "covis2", "width1", "height1",
            "width2", "height2"]
    rows = []
    for f in files:
        rows += pq.read_table(f, columns=cols).to_pylist()
    return rows


def depth_cache(work: Path, resolution) -> Path:
    """The depth cache folder of the build (the one holding maps/ for the truth provider)."""
    W, H = resolution
    cands = sorted(p for p in (work / "build.work" / "depth").glob(f"truth-{W}x{H}-*") if (p / "maps").is_dir())
    if len(cands) != 1:
        raise SystemExit(f"expected one depth cache under {work / 'build.work'}, found {cands}")
    return cands[0]


# --------------------------------------------------------------------------- comparison
def iou(a1, a2, b1, b2) -> float:
    inter = int((a1 & b1).sum() + (a2 & b2).sum())
    union = int((a1 | b1).sum() + (a2 | b2).sum())
    return 1.0 if union == 0 else inter / union


def noisy(depth: np.ndarray, filename: str, kind: str, sigma: float, seed: int = 0) -> np.ndarray:
    """The truth provider's multiplicative model at the working resolution: `scale` = exp(σ z),
    one z ~ N(0, 1) per image; `smooth` = exp(σ f), f a smooth unit-std field (4 cells across)."""
    gen = torch.Generator().manual_seed(seed_for(seed, filename + kind) % (2 ** 63))
    z = float(torch.randn((), generator=gen, dtype=torch.float64))
    d = torch.from_numpy(depth.astype(np.float64))
    if kind == "scale":
        return (d * math.exp(sigma * z)).float().numpy()
    valid = torch.isfinite(d) & (d > 0)
    f = smooth_field(tuple(d.shape), 4.0, valid, gen)
    return (d * torch.exp(sigma * f)).float().numpy()


OPTION_ROWS = {   # (name, options): the label rule alone, with exact depth and true poses
    "paper": LabelOptions(),
    "ray": LabelOptions(normal_test="ray"),
    "taps": LabelOptions(depth_sampling="taps"),
    "nearest": LabelOptions(depth_sampling="nearest"),
    "ray+taps": LabelOptions(normal_test="ray", depth_sampling="taps"),
    "robust": LabelParams.preset("robust").options(),
}


def evaluate(rows: list[dict], worlds: dict, truth: dict, cache: Path, args, exact_memo: dict, surf_memo: dict) -> dict:
    """Per-pair records for one release: IoU and box agreement of every configuration."""
    boxes = paper_boxes()
    W, H = args.resolution
    preset = {"paper": LabelOptions(), "robust": LabelParams.preset("robust").options()}
    recs = []
    t_exact = t_label = 0.0
    for r in rows:
        t0 = time.perf_counter()
        names = (r["image1"], r["image2"])
        world = [at(worlds, truth[n]) for n in names]  # each camera's world at its own timestamp
        Tt = [np.asarray(truth[n]["cam_from_world"], np.float64) for n in names]
        Kw = [working_intrinsics(truth[n]["K"], (r[f"width{s}"], r[f"height{s}"]), (W, H)) for n, s in zip(names, "12")]
        for n, K, T in zip(names, Kw, Tt):
            if n not in surf_memo:
                surf_memo[n] = surface(world[names.index(n)], K, T, W, H)
        (X1, Z1, N1), (X2, Z2, N2) = surf_memo[names[0]], surf_memo[names[1]]
        key = names
        if key not in exact_memo:
            lab1 = visible_from(world[1], X1, Kw[1], Tt[1], W, H, args.tol_abs, args.tol_rel).reshape(H, W)
            lab2 = visible_from(world[0], X2, Kw[0], Tt[0], W, H, args.tol_abs, args.tol_rel).reshape(H, W)
            crit = exact_criteria(X1, X2, lab1, lab2, Tt[0], Tt[1])
            exact_memo[key] = (lab1 == COVISIBLE, lab2 == COVISIBLE, crit,
                               int(box_criteria(*([c] for c in crit), boxes)["box"][0]))
        e1, e2, ecrit, ebox = exact_memo[key]
        t_exact += time.perf_counter() - t0
        t0 = time.perf_counter()
        rec = {"pair_id": r["pair_id"], "released_box": int(r["box"]), "exact_box": ebox,
               "exact_overlap_pct": ecrit[0], "exact_scale_ratio": ecrit[1], "exact_viewpoint_deg": ecrit[2],
               "released_overlap_pct": r["overlap_pct"], "released_scale_ratio": r["scale_ratio"],
               "released_viewpoint_deg": r["viewpoint_deg"], "configs": {}}
        rl1 = schema.decode_labels_png(r["covis1"]) == COVISIBLE
        rl2 = schema.decode_labels_png(r["covis2"]) == COVISIBLE
        rec["configs"]["released"] = {"iou": iou(rl1, rl2, e1, e2), "box": int(r["box"])}
        # controlled inputs
        rec_maps = [load_depth(cache, n) for n in names]
        Drel = [m.depth for m in rec_maps]
        Nrel = [m.normals for m in rec_maps]
        Krel = [m.K for m in rec_maps]
        T_true = np.asarray(relative_pose(Tt[0], Tt[1]))
        T_lift = np.asarray(relative_pose(np.asarray(r["cam1_from_world"]), np.asarray(r["cam2_from_world"])))
        rec["lift_rot_err_deg"] = float(rotation_error_deg(T_lift[:3, :3], T_true[:3, :3]))
        rec["lift_trans_err_m"] = float(np.linalg.norm(T_lift[:3, 3] - T_true[:3, 3]))
        Zx = [np.where(np.isfinite(z), z, np.nan).astype(np.float32) for z in (Z1, Z2)]
        Nx = [N1.astype(np.float32), N2.astype(np.float32)]
        configs = [(f"exact depth, true pose, {k}", Zx, Nx, Kw, T_true, o) for k, o in OPTION_ROWS.items()]
        for p, o in preset.items():
            configs += [(f"release depth, true pose, {p}", Drel, Nrel, Krel, T_true, o),
                        (f"release depth, lifted pose, {p}", Drel, Nrel, Krel, T_lift, o)]
            for kind in ("scale", "smooth"):
                Dn = [noisy(d, n, kind, args.noise) for d, n in zip(Drel, names)]
                configs.append((f"release depth + {kind} noise {args.noise:g}, true pose, {p}", Dn, Nrel, Krel,
                                T_true, o))
        for name, D, N, K, T, o in configs:
            c = pair_criteria(D[0], D[1], K[0], K[1], T, N[0], N[1], options=o)
            box = int(box_criteria([c.overlap_pct], [c.scale_ratio], [c.viewpoint_deg], boxes)["box"][0])
            rec["configs"][name] = {"iou": iou(c.labels1 == COVISIBLE, c.labels2 == COVISIBLE, e1, e2), "box": box}
        t_label += time.perf_counter() - t0
        recs.append(rec)
    return {"pairs": recs, "seconds_exact": t_exact, "seconds_labels": t_label}


def summarise(recs: list[dict]) -> list[dict]:
    names = list(recs[0]["configs"]) if recs else []
    out = []
    for name in names:
        ious = np.array([r["configs"][name]["iou"] for r in recs])
        agree = np.array([r["configs"][name]["box"] == r["exact_box"] for r in recs])
        same_as_release = np.array([r["configs"][name]["box"] == r["released_box"] for r in recs])
        out.append({"config": name, "median_iou": float(np.median(ious)), "p10_iou": float(np.quantile(ious, 0.1)),
                    "min_iou": float(ious.min()), "box_agreement_pct": 100.0 * float(agree.mean()),
                    "same_box_as_release_pct": 100.0 * float(same_as_release.mean()), "n_pairs": len(recs)})
    return out


def compact(res: dict) -> dict:
    """JSON form of one release's results: per-pair columns (rounded), one list per configuration."""
    P = res["pairs"]
    cols = ["pair_id", "released_box", "exact_box", "exact_overlap_pct", "exact_scale_ratio", "exact_viewpoint_deg",
            "released_overlap_pct", "released_scale_ratio", "released_viewpoint_deg", "lift_rot_err_deg",
            "lift_trans_err_m"]
    rnd = lambda x: round(x, 5) if isinstance(x, float) and math.isfinite(x) else x  # noqa: E731
    out = {c: [rnd(p.get(c)) for p in P] for c in cols}
    names = list(P[0]["configs"]) if P else []
    out["configs"] = {n: {"iou": [rnd(p["configs"][n]["iou"]) for p in P], "box": [p["configs"][n]["box"] for p in P]}
                      for n in names}
    return {"pairs": out, "seconds_exact": res["seconds_exact"], "seconds_labels": res["seconds_labels"]}


def print_table(title: str, summary: list[dict]) -> None:
    print(f"\n{title}")
    print(f"  {'configuration':58s} {'median IoU':>10s} {'p10':>6s} {'min':>6s} {'box = exact':>11s} "
          f"{'= release':>9s} {'n':>4s}")
    for s in summary:
        print(f"  {s['config']:58s} {s['median_iou']:10.3f} {s['p10_iou']:6.3f} {s['min_iou']:6.3f} "
              f"{s['box_agreement_pct']:10.1f}% {s['same_box_as_release_pct']:8.1f}% {s['n_pairs']:4d}")


PUBLISHED = Path(__file__).resolve().parents[1] / "rubik_dataset" / "data" / "label_fidelity.json"
# the rows of a release's summary that the dataset card quotes (rubik_dataset/data/label_fidelity.json)
PUBLISHED_ROWS = {"released": "as released",
                  "release depth + smooth noise 0.02, true pose, paper": "2 % smooth depth noise, paper test",
                  "release depth + smooth noise 0.02, true pose, robust": "2 % smooth depth noise, robust test"}


def published_summary(results: dict) -> dict:
    """What every release's card says about its label test (`rubik_dataset.card.fidelity_text`):
    per preset, the released pairs' box agreement and co-visible IoU against exact visibility."""
    presets = {}
    for preset, rel in results["releases"].items():
        rows = {r["config"]: r for r in rel["summary"]}
        presets[preset] = {"n_pairs": rows["released"]["n_pairs"],
                           **{label: {"box_agreement_pct": round(rows[c]["box_agreement_pct"], 1),
                                      "median_iou": round(rows[c]["median_iou"], 3)}
                              for c, label in PUBLISHED_ROWS.items() if c in rows}}
    return {"source": "benchmarks/bench_fidelity.py (benchmarks/results/fidelity.json)",
            "world": {"scenes": results["scenes"], "seed": results["seed"], "size": results["synth_size"],
                      "duration_s": results["duration_s"], "maps": results["resolution"], "depth": "truth",
                      # cast with the traffic at each image's time (0: a static world, as before 2aa8587)
                      "moving_vehicles": results.get("moving_vehicles", 0)},
            "presets": presets}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", default="/tmp/rubik-bench-fidelity", help="folder for the world, builds and caches")
    ap.add_argument("--world", default=None, help="an existing synthesised world (else <work>/world is made)")
    ap.add_argument("--scenes", type=int, default=TEST_PRESET["scenes"])
    ap.add_argument("--seed", type=int, default=TEST_PRESET["seed"])
    ap.add_argument("--synth-size", type=_size, default=(TEST_PRESET["width"], TEST_PRESET["height"]),
                    help="image size of the world (WxH; default the CI preset's 480x270)")
    ap.add_argument("--duration", type=float, default=TEST_PRESET["duration"])
    ap.add_argument("--terrain-amplitude", type=float, default=TERRAIN_AMPLITUDE_M)
    ap.add_argument("--workers", type=int, default=TEST_PRESET["workers"], help="rendering processes")
    ap.add_argument("--resolution", type=_size, default=(200, 113), help="working resolution WxH (default 200x113)")
    ap.add_argument("--labels", default="paper,robust", help="label presets to build and compare")
    ap.add_argument("--pairs-per-box", type=int, default=TEST_CONFIG.pairs_per_box)
    ap.add_argument("--max-pairs", type=int, default=0, help="compare at most this many pairs per release (0: all)")
    ap.add_argument("--noise", type=float, default=0.02, help="depth noise σ (log scale) of the noise rows")
    ap.add_argument("--tol-abs", type=float, default=0.01, help="exact visibility: metres of slack at the hit")
    ap.add_argument("--tol-rel", type=float, default=0.005, help="exact visibility: relative slack at the hit")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rebuild", action="store_true", help="rebuild releases that exist in --work")
    ap.add_argument("--json", default=str(Path(__file__).resolve().parent / "results" / "fidelity.json"),
                    help="write results here ('' = no file; default benchmarks/results/fidelity.json)")
    ap.add_argument("--publish", action="store_true",
                    help=f"also write the summary every release's card quotes ({PUBLISHED})")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    root, worlds = make_world(args, work)
    truth = {r["filename"]: r for r in pq.read_table(root / "truth" / "cameras.parquet").to_pylist()}
    err = check_world(root, worlds, truth)
    print(f"world {root}: {args.scenes} scene(s), {args.synth_size[0]}×{args.synth_size[1]}, {args.duration:g} s; "
          f"rebuilt geometry vs truth depth: max relative difference {err:.1e}")
    if not err < 1e-3:
        raise SystemExit("the rebuilt geometry does not match the world's truth depth: give the --scenes/--seed/"
                         "--synth-size/--duration/--terrain-amplitude the world was made with")
    results = {"machine": f"{platform.machine()}, {torch.get_num_threads()} torch threads", "world": str(root),
               "scenes": args.scenes, "seed": args.seed, "synth_size": list(args.synth_size),
               "duration_s": args.duration, "resolution": list(args.resolution), "noise_sigma": args.noise,
               "tol_abs_m": args.tol_abs, "tol_rel": args.tol_rel, "world_check_rel": err,
               "moving_vehicles": moving_vehicles(worlds), "releases": {}}
    exact_memo: dict = {}   # exact masks of each image pair and surfaces of each image, shared by the releases
    surf_memo: dict = {}
    for labels in [x for x in args.labels.split(",") if x]:
        release = build_release(root, work, labels, args)
        rows = read_pairs(release)
        if args.max_pairs and len(rows) > args.max_pairs:
            rng = np.random.default_rng(0)
            rows = [rows[k] for k in sorted(rng.choice(len(rows), args.max_pairs, replace=False))]
        res = evaluate(rows, worlds, truth, depth_cache(work, args.resolution), args, exact_memo, surf_memo)
        summary = summarise(res["pairs"])
        lr = np.array([p["lift_rot_err_deg"] for p in res["pairs"]])
        lt = np.array([p["lift_trans_err_m"] for p in res["pairs"]])
        if len(lr):
            print(f"lifted relative poses vs true: rotation median {np.median(lr):.3f}° (max {lr.max():.3f}°), "
                  f"translation median {np.median(lt):.3f} m (max {lt.max():.3f} m)")
        print_table(f"release built with --labels {labels} at {args.resolution[0]}×{args.resolution[1]}: "
                    f"{len(rows)} pairs (exact visibility {res['seconds_exact']:.0f} s, labels "
                    f"{res['seconds_labels']:.0f} s)", summary)
        results["releases"][labels] = {"release": str(release), "summary": summary, **compact(res)}
    results["seconds"] = time.perf_counter() - t_start
    print(f"\ntotal {results['seconds']:.0f} s")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(results, default=float) + "\n")
        print(f"wrote {args.json}")
    if args.publish:
        PUBLISHED.write_text(json.dumps(published_summary(results), indent=1) + "\n")
        print(f"wrote {PUBLISHED} (the dataset card's label-fidelity paragraph)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
