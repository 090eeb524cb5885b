"""Everything that exists for tests and benchmarks, in one place.

- `TEST_PRESET` (the CI world: one scene of 480×270 images, 2 s at 12 Hz around a turn)
  and `TEST_CONFIG` (the build of it: exact depth, maps at 1/4, few pairs per box);
- `build_tiny_depth_anything`: a randomly initialised Depth Anything checkpoint, laid out
  like a hub one, so the real `from_pretrained` loading code runs offline;
- synthetic two-view problems with known answers: `random_problem` gives matches of
  random 3-D points seen by two cameras with different intrinsics; `street_problem`
  ray-casts a street-like scene (ground, façades, a far wall) into exact depth maps at a
  lower working resolution, as in a release, and draws matches from image-1 pixels that
  camera 2 sees.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import torch

from rubik_dataset import schema
from rubik_dataset.boxes import paper_boxes
from rubik_dataset.builder.build import BuildConfig
from rubik_dataset.conventions import CAMERA_CHANNELS
from rubik_dataset.geometry import (
    invert_pose,
    make_pose,
    project,
    quaternion_to_matrix,
    rescale_intrinsics,
    yaw_rotation,
)
from rubik_dataset.release_io import output_lock, write_release

# A tiny CI world: one scene, 480×270, about 2 s at 12 Hz around the first turn.
TEST_PRESET = {"scenes": 1, "seed": 0, "width": 480, "height": 270, "duration": 2.0, "workers": 2}
# The conftest build of it: exact depth, maps at 1/4 (like 400×225 for nuScenes' 1600×900), few pairs.
TEST_CONFIG = BuildConfig(split=None, scenes="all", depth="truth", resolution=(80, 45), pairs_per_box=8,
                          chunk_pairs=512, batch_size=32, device="cpu", version="0.0.0-test")

NUSC_K = np.array([[1266.4, 0.0, 816.3], [0.0, 1266.4, 491.5], [0.0, 0.0, 1.0]])


@dataclass
class Problem:
    kpts1: np.ndarray
    kpts2: np.ndarray
    K1: np.ndarray
    K2: np.ndarray
    T: np.ndarray              # cam2_from_cam1 (4×4, metres)
    size: tuple[int, int]      # (W, H) of both images
    depth1: np.ndarray | None = None   # exact z-depth at the working resolution
    depth2: np.ndarray | None = None
    K_depth1: np.ndarray | None = None
    K_depth2: np.ndarray | None = None
    is_outlier: np.ndarray | None = None


def relative_motion(yaw_deg: float = 8.0, t=(0.8, 0.05, 4.0)) -> np.ndarray:
    """cam2_from_cam1 for a camera that turns by `yaw_deg` about its y axis and moves by t (camera-1 frame)."""
    # yaw_rotation turns about z; conjugate to the camera's vertical (y) axis
    P = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])
    R12 = P.T @ np.asarray(yaw_rotation(np.deg2rad(yaw_deg))) @ P   # camera 2 orientation in camera-1 frame
    c2 = np.asarray(t, dtype=np.float64)                            # camera 2 centre in camera-1 frame
    R = R12.T
    return np.asarray(make_pose(R, -R @ c2))


def _add_noise(rng, k1, k2, size, noise_px, outliers):
    k1 = k1 + rng.normal(0, noise_px, k1.shape) if noise_px else k1.copy()
    k2 = k2 + rng.normal(0, noise_px, k2.shape) if noise_px else k2.copy()
    bad = rng.random(len(k1)) < outliers
    k2[bad] = rng.uniform([0, 0], [size[0] - 1, size[1] - 1], (int(bad.sum()), 2))
    return k1, k2, bad


def random_problem(n: int = 400, noise_px: float = 0.0, outliers: float = 0.0, seed: int = 0,
                   T: np.ndarray | None = None, K2_scale: float = 0.8, size=(1600, 900)) -> Problem:
    """Random points 4-40 m in front of camera 1 that project into both images."""
    rng = np.random.default_rng(seed)
    T = relative_motion() if T is None else np.asarray(T, dtype=np.float64)
    K1 = NUSC_K.copy()
    K2 = NUSC_K.copy()
    K2[0, 0] *= K2_scale
    K2[1, 1] *= K2_scale * 1.01
    K2[0, 2] += 12.0
    k1s, k2s = [], []
    while sum(len(k) for k in k1s) < n:
        u = rng.uniform(0, size[0] - 1, 4 * n)
        v = rng.uniform(0, size[1] - 1, 4 * n)
        z = rng.uniform(4, 40, 4 * n)
        X1 = np.stack([(u - K1[0, 2]) / K1[0, 0] * z, (v - K1[1, 2]) / K1[1, 1] * z, z], 1)
        X2 = X1 @ T[:3, :3].T + T[:3, 3]
        uv2, z2 = (np.asarray(a) for a in project(X2, K2))
        ok = (z2 > 0.5) & (uv2[:, 0] >= 0) & (uv2[:, 0] <= size[0] - 1) & (uv2[:, 1] >= 0) & (uv2[:, 1] <= size[1] - 1)
        k1s.append(np.stack([u, v], 1)[ok])
        k2s.append(uv2[ok])
    k1, k2 = np.concatenate(k1s)[:n], np.concatenate(k2s)[:n]
    k1, k2, bad = _add_noise(rng, k1, k2, size, noise_px, outliers)
    return Problem(k1, k2, K1, K2, T, tuple(size), is_outlier=bad)


# street scene: planes n·X = d in camera-1 coordinates (OpenCV: y down)
STREET_PLANES = (
    (np.array([0.0, 1.0, 0.0]), 1.6),     # ground, 1.6 m below the camera
    (np.array([1.0, 0.0, 0.0]), 7.0),     # right façade
    (np.array([-1.0, 0.0, 0.0]), 6.0),    # left façade
    (np.array([0.0, 0.0, 1.0]), 45.0),    # far wall
)


def raycast_depth(K: np.ndarray, cam_from_cam1: np.ndarray, size: tuple[int, int], planes=STREET_PLANES) -> np.ndarray:
    """Exact z-depth of the first plane hit by each pixel's ray (NaN where none)."""
    w, h = size
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    best = raycast_depth_points(K, cam_from_cam1, np.stack([u.ravel(), v.ravel()], 1), planes).reshape(h, w)
    return np.where(np.isfinite(best), best, np.nan)


def street_problem(n: int = 500, noise_px: float = 0.0, outliers: float = 0.0, seed: int = 0,
                   T: np.ndarray | None = None, size=(1600, 900), depth_size=(400, 225),
                   max_range: float = 60.0) -> Problem:
    """Matches with exact depth maps at `depth_size` (like a release's working resolution)."""
    rng = np.random.default_rng(seed)
    T = relative_motion() if T is None else np.asarray(T, dtype=np.float64)
    K = np.asarray(rescale_intrinsics(NUSC_K, size[0] / 1600, size[1] / 900))
    s = depth_size[0] / size[0], depth_size[1] / size[1]
    Kd = np.asarray(rescale_intrinsics(K, *s))
    D1 = raycast_depth(Kd, np.eye(4), depth_size)
    D2 = raycast_depth(Kd, T, depth_size)
    # sample image-1 points at full resolution with depth from the same scene (exact)
    u = rng.uniform(0, size[0] - 1, 8 * n)
    v = rng.uniform(0, size[1] - 1, 8 * n)
    full1 = raycast_depth_points(K, np.eye(4), np.stack([u, v], 1))
    X1 = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], 1) * full1[:, None]
    X2 = X1 @ T[:3, :3].T + T[:3, 3]
    uv2, z2 = (np.asarray(a) for a in project(X2, K))
    inside = (z2 > 0.5) & (uv2[:, 0] >= 0) & (uv2[:, 0] <= size[0] - 1) & (uv2[:, 1] >= 0) & (uv2[:, 1] <= size[1] - 1)
    vis = np.zeros_like(inside)
    vis[inside] = np.abs(raycast_depth_points(K, T, uv2[inside]) - z2[inside]) < 1e-6 * z2[inside] + 1e-6
    ok = vis & (full1 < max_range)
    k1, k2 = np.stack([u, v], 1)[ok][:n], uv2[ok][:n]
    k1, k2, bad = _add_noise(rng, k1, k2, size, noise_px, outliers)
    return Problem(k1, k2, K, K.copy(), T, tuple(size), D1, D2, Kd, Kd.copy(), bad)


def raycast_depth_points(K, cam_from_cam1, uv, planes=STREET_PLANES) -> np.ndarray:
    """z-depth of the first plane hit by the rays of pixels uv (N,2); inf where none."""
    rays = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(uv))], 1)
    R, t = cam_from_cam1[:3, :3], cam_from_cam1[:3, 3]
    best = np.full(len(uv), np.inf)
    for n1, d1 in planes:
        # plane in this camera: n = R n1, n·X = d1 + n·t
        nn = R @ n1
        d = d1 + nn @ t
        denom = rays @ nn
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = d / denom
        best = np.minimum(best, np.where((denom != 0) & (lam > 0), lam, np.inf))
    return best


def covisible_labels(K_depth: np.ndarray, T: np.ndarray, depth_size,
                     planes=STREET_PLANES) -> tuple[np.ndarray, np.ndarray]:
    """Exact SPEC §2 labels of the street scene at the depth resolution (2 co-visible, 0 outside, 1 occluded)."""
    out = []
    for src, dst in ((np.eye(4), T), (T, np.eye(4))):
        w, h = depth_size
        D = raycast_depth(K_depth, src, depth_size, planes)
        v, u = np.mgrid[0:h, 0:w].astype(np.float64)
        X = (
            np.stack([(u - K_depth[0, 2]) / K_depth[0, 0], (v - K_depth[1, 2]) / K_depth[1, 1], np.ones_like(u)], -1)
            * D[..., None]
        )
        rel = dst @ invert_pose(src)
        Y = X.reshape(-1, 3) @ rel[:3, :3].T + rel[:3, 3]
        uv, z = (np.asarray(a) for a in project(Y, K_depth))
        inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)
        lab = np.zeros(len(Y), dtype=np.uint8)
        zz = np.full(len(Y), np.nan)
        zz[inside] = raycast_depth_points(K_depth, dst, uv[inside], planes)
        lab[inside] = 1
        lab[inside & (np.abs(zz - z) < 1e-6 * np.abs(z) + 1e-6)] = 2
        lab[~np.isfinite(D.reshape(-1))] = 3
        out.append(lab.reshape(h, w))
    return out[0], out[1]


# --------------------------------------------------------------------------- a tiny Depth Anything
def build_tiny_depth_anything(
    out_dir: str | Path, seed: int = 0, image_size: int = 70, metric: bool = False, max_depth: int = 80
) -> Path:
    """Save a randomly initialised Depth Anything (~140 k parameters, 0.6 MB) + its image processor,
    laid out exactly like a hub checkpoint. Offline smoke tests load it through the
    same `from_pretrained` path as the real model id. Weights are drawn wider than
    the default init and the head's last layer is shifted so that the random
    network outputs positive disparity that varies with the image (the default
    init outputs ~1e-8, mostly clipped to 0 by the final ReLU). `metric=True` gives the
    metric head (sigmoid · `max_depth` metres) with the same weights for the same seed."""
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config, DPTImageProcessor

    torch.manual_seed(seed)
    backbone = Dinov2Config(
        hidden_size=32,
        num_hidden_layers=4,
        num_attention_heads=2,
        intermediate_size=64,
        patch_size=14,
        image_size=image_size,
        initializer_range=0.2,
        out_features=["stage1", "stage2", "stage3", "stage4"],
        reshape_hidden_states=False,
    )
    config = DepthAnythingConfig(
        backbone_config=backbone,
        reassemble_hidden_size=32,
        neck_hidden_sizes=[8, 16, 32, 32],
        fusion_hidden_size=16,
        head_hidden_size=8,
        patch_size=14,
        depth_estimation_type="metric" if metric else "relative",
        max_depth=int(max_depth) if metric else 1,
        initializer_range=0.2,
    )
    model = DepthAnythingForDepthEstimation(config)
    with torch.no_grad():
        model.head.conv3.weight.mul_(0.01)
        model.head.conv3.bias.fill_(1.0)
    # the real DAv2 processor: keep aspect ratio, sides multiple of 14, bicubic, ImageNet normalisation
    processor = DPTImageProcessor(
        size={"height": image_size, "width": image_size},
        keep_aspect_ratio=True,
        ensure_multiple_of=14,
        resample=3,
        do_pad=False,
        image_mean=[0.485, 0.456, 0.406],
        image_std=[0.229, 0.224, 0.225],
    )
    out_dir = Path(out_dir)
    model.save_pretrained(out_dir)
    processor.save_pretrained(out_dir)
    return out_dir


# --------------------------------------------------------------------------- hand-made releases
def write_test_release(
    out,
    pairs: list[dict],
    depth: list[dict] | None = None,
    images: list[dict] | None = None,
    split: str = "test",
    version: str = "0.0.0-handmade",
    boxes=None,
    eval_depth: list[dict] | None = None,
) -> Path:
    """A release from hand-made rows (dicts of the release columns) through the real writer, so
    it passes the verification gate like a built one. `images` defaults to one row per image
    of the pairs (K from the pairs, no pose); `boxes` to the paper boxes the rows use;
    `eval_depth` rows (the depth columns) make the optional native-depth config."""
    if images is None:
        seen: dict[str, dict] = {}
        for r in pairs:
            for s in ("1", "2"):
                seen.setdefault(
                    r[f"image{s}"],
                    {
                        "image": r[f"image{s}"],
                        "scene": r["scene"],
                        "channel": r[f"channel{s}"],
                        "timestamp": r[f"timestamp{s}"],
                        "width": r[f"width{s}"],
                        "height": r[f"height{s}"],
                        "K": r[f"K{s}"],
                        "cam_from_world": r.get(f"cam{s}_from_world"),
                        "lift_residual_m": None,
                    },
                )
        images = [seen[k] for k in sorted(seen)]
    used = sorted({int(r["box"]) for r in pairs})
    box_set = [b for b in (boxes or paper_boxes()) if b.id in used]
    counts = [
        {"box": b, "requested": n, "available": n, "sampled": n, "shortfall": 0, "in_release": n}
        for b, n in ((b, sum(int(r["box"]) == b for r in pairs)) for b in used)
    ]
    tables = {
        schema.PAIRS_CONFIG: pa.Table.from_pylist(pairs, schema=schema.arrow_schema("pairs")),
        schema.IMAGES_CONFIG: pa.Table.from_pylist(images, schema=schema.arrow_schema("images")),
    }
    if depth is not None:
        tables[schema.DEPTH_CONFIG] = pa.Table.from_pylist(depth, schema=schema.arrow_schema("depth"))
    if eval_depth is not None:
        tables[schema.EVAL_DEPTH_CONFIG] = pa.Table.from_pylist(
            eval_depth, schema=schema.arrow_schema(schema.EVAL_DEPTH_CONFIG))
    scenes = sorted({r["scene"] for r in pairs})
    with output_lock(out, overwrite=True):
        return write_release(
            out,
            tables,
            split=split,
            boxes=box_set,
            box_counts=counts,
            version=version,
            card_config={"pairs_per_box": None, "seed": None},
            card_stats={},
            scenes=scenes,
            manifest_extra={"split": split, "scenes": scenes, "source": {"dataset": "hand-made"}},
            progress=False,
        )


# --------------------------------------------------------------------------- the authors' file
def official_file(pairs_per_box: int = 500, n_scenes: int = 85, boxes=None, seed: int = 0, key=None,
                  rel_pose_rows: int = 4) -> dict:
    """A file in the authors' rubik.json layout (33 × 500 pairs over 85 scenes by default) with
    nuScenes-like names `<log>__<CHANNEL>__<µs>.jpg`, nuScenes-like intrinsics and random rigid
    poses; `key(box)` writes the box keys (default: the box id). Images do not exist: for
    parsing benchmarks and format tests."""

    rng = np.random.default_rng(seed)
    boxes = paper_boxes() if boxes is None else boxes
    key = key or (lambda b: str(b.id))
    scenes = [f"scene-{k:04d}" for k in range(n_scenes)]
    logs = [f"n015-2018-07-{1 + k % 28:02d}-11-{k % 60:02d}-{k % 60:02d}+0800" for k in range(n_scenes)]
    n = len(boxes) * pairs_per_box
    q = rng.normal(size=(n, 4))
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = np.asarray(quaternion_to_matrix(q / np.linalg.norm(q, axis=1, keepdims=True)))
    T[:, :3, 3] = rng.normal(0, 5, (n, 3))
    K = np.tile(NUSC_K, (n, 1, 1))
    K[:, :2, 2] += rng.normal(0, 5, (n, 2))
    scene = rng.integers(n_scenes, size=n)
    cams = rng.integers(6, size=(n, 2))
    stamps = 1531883530000000 + rng.integers(0, 20_000_000, size=(n, 1)) + rng.integers(0, 3_000_000, size=(n, 2))
    out: dict = {}
    for i in range(n):
        s = int(scene[i])
        names = [f"{logs[s]}__{CAMERA_CHANNELS[int(cams[i, j])]}__{int(stamps[i, j])}.jpg" for j in range(2)]
        entry = {"K1": K[i].tolist(), "K2": K[i].tolist(), "rel_pose": T[i, :rel_pose_rows].tolist()}
        out.setdefault(key(boxes[i // pairs_per_box]), {}).setdefault(scenes[s], {})[str(tuple(names))] = entry
    return out
