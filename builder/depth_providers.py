"""Depth providers: metric z-depth per image at a working resolution (paper §3.2).

A provider turns a batch of images (path + intrinsics) into metric depth maps
(metres along the optical axis, NaN = unknown) at the working resolution. Normals
are never predicted: they come from the sharpest available depth through
`rubik_dataset.geometry.normals_from_depth`, so every provider obeys SPEC §2.

Providers (`make_provider(name, conf, root)`):

- ``truth``: the embedded world's exact depth (`truth/cameras.parquet`),
  optionally degraded by a seeded noise model that mimics monocular errors
  (see `TruthProvider`). The only code of the builder that reads `truth/`.
- ``depth-anything-v2``: a `transformers` Depth Anything (V2) checkpoint, model
  id or local folder. Relative checkpoints predict affine-invariant disparity;
  it is aligned per image to a metric reference (another provider, or the
  depth handed in by ``composite``) with a robust scale/shift fit in disparity
  space (`robust_affine_fit`).
- ``unidepth``: UniDepth (V1/V2) through the `unidepth` package, with weights on
  disk; a clear error says how to install it otherwise.
- ``composite``: depth from one provider, normals from another aligned to it.
  The paper's recipe is pure configuration of it: ``PRESETS["paper"]``.
"""
from __future__ import annotations

import abc
import copy
import hashlib
import json
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np
import torch
import torch.nn.functional as F

from rubik_dataset.errors import InputDataError, RubikError
from rubik_dataset.geometry import backproject, normals_from_depth, resize_intrinsics

# Relative depth jump beyond which two neighbouring pixels belong to different
# surfaces: the co-visibility depth tolerance (SPEC §2, tau) and normals_from_depth's default.
EDGE_REL_JUMP = 0.05

# The paper's recipe (§3.2): UniDepth metric depth, normals from Depth Anything V2
# aligned to that depth. Configuration only: `composite` knows nothing of either model.
PRESETS: dict[str, tuple[str, dict]] = {
    "paper": ("composite", {
        "depth": {"provider": "unidepth"},
        "normals": {"provider": "depth-anything-v2"},
    }),
}


# --------------------------------------------------------------------------- inputs / outputs
@dataclass(frozen=True)
class ImageRequest:
    """One image to process: `filename` relative to `root`, original size and intrinsics."""

    filename: str
    root: Path
    size: tuple[int, int]  # (W, H) of the original image
    K: np.ndarray  # 3×3 at the original resolution

    @property
    def path(self) -> Path:
        return Path(self.root) / self.filename

    def load_rgb(self) -> np.ndarray:
        """H×W×3 uint8; raises InputDataError (naming the image) if unreadable or of the wrong size."""
        from PIL import Image, UnidentifiedImageError

        try:
            with Image.open(self.path) as im:
                rgb = np.asarray(im.convert("RGB"))
        except (OSError, UnidentifiedImageError) as e:
            raise InputDataError(f"cannot read image {self.path}: {e}; check that the nuScenes tree "
                                 "(--root) is complete and the file is a valid image") from e
        if (rgb.shape[1], rgb.shape[0]) != tuple(self.size):
            raise InputDataError(f"image {self.path} is {rgb.shape[1]}×{rgb.shape[0]} but the lifted poses "
                                 f"table says {self.size[0]}×{self.size[1]}: rerun `rubik lift` on this tree")
        return rgb


@dataclass
class DepthPrediction:
    """A provider's output for one image at the working resolution."""

    filename: str
    depth: torch.Tensor  # (h, w) float32 metres, NaN = unknown
    normals: torch.Tensor  # (h, w, 3) float32 unit, camera frame, facing the camera
    K: np.ndarray  # 3×3 at the working resolution (SPEC §1)
    normals_source: str = ""  # provider whose depth gave the normals (composite: B, or A as fallback)


# --------------------------------------------------------------------------- pure math
def working_intrinsics(K, size: tuple[int, int], resolution: tuple[int, int] | None) -> np.ndarray:
    """K rescaled from the original `size` (W, H) to `resolution` (SPEC §1)."""
    K = np.asarray(K, dtype=np.float64)
    return K.copy() if resolution is None or tuple(resolution) == tuple(size) else \
        resize_intrinsics(K, tuple(size), tuple(resolution))


def resize_depth(depth: torch.Tensor, size: tuple[int, int], max_rel_jump: float = EDGE_REL_JUMP) -> torch.Tensor:
    """Resize depth maps (…, H, W) to `size` = (w, h) without mixing surfaces.

    Each output pixel samples the source at its own centre (SPEC §1 mapping
    u_src = (u + 0.5) W/w - 0.5). Where the four bilinear taps are valid and
    within `max_rel_jump` of each other (one surface) the sample is bilinear;
    otherwise (a depth edge, sky, unknown) it is the nearest tap. A foreground
    depth is therefore never averaged with the background behind it, and
    invalid pixels (non-finite or <= 0) stay NaN instead of bleeding.
    """
    w, h = int(size[0]), int(size[1])
    d = depth.float()
    H, W = d.shape[-2:]
    d = torch.where(torch.isfinite(d) & (d > 0), d, torch.full_like(d, float("nan")))
    if (w, h) == (W, H):
        return d
    dev = d.device
    us = ((torch.arange(w, device=dev, dtype=torch.float64) + 0.5) * (W / w) - 0.5).clamp(0, W - 1)
    vs = ((torch.arange(h, device=dev, dtype=torch.float64) + 0.5) * (H / h) - 0.5).clamp(0, H - 1)
    u0, v0 = us.floor().long(), vs.floor().long()
    u1, v1 = (u0 + 1).clamp(max=W - 1), (v0 + 1).clamp(max=H - 1)
    a = (us - u0).to(d.dtype)  # (w,)
    b = (vs - v0).to(d.dtype)[:, None]  # (h, 1)

    def tap(vi, ui):  # separable grid: two index_selects (advanced indexing is ~1000x slower here)
        return d.index_select(-2, vi).index_select(-1, ui)

    d00, d01, d10, d11 = tap(v0, u0), tap(v0, u1), tap(v1, u0), tap(v1, u1)
    taps = torch.stack([d00, d01, d10, d11], 0)
    hi, lo = taps.amax(0), taps.amin(0)
    smooth = torch.isfinite(taps).all(0) & (hi <= lo * (1 + max_rel_jump))
    bil = (d00 * (1 - a) + d01 * a) * (1 - b) + (d10 * (1 - a) + d11 * a) * b
    nearest = tap(vs.round().long(), us.round().long())
    return torch.where(smooth, bil, nearest)


def complete_normals(normals: torch.Tensor, K) -> torch.Tensor:
    """Fill pixels without a normal (zero vectors: unknown depth) with the reversed viewing ray.

    Keeps the stored normals unit everywhere; such pixels have no depth, so the
    value is never used by the co-visibility test (label 3)."""
    ray = backproject(torch.ones(normals.shape[:-1], dtype=normals.dtype, device=normals.device), K)
    ray = -ray / ray.norm(dim=-1, keepdim=True)
    missing = normals.norm(dim=-1, keepdim=True) < 0.5
    return torch.where(missing, ray.expand_as(normals), normals)


def _masked_median(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    return torch.where(mask, x, torch.full_like(x, float("nan"))).nanmedian(dim=-1).values


def robust_affine_fit(x: torch.Tensor, y: torch.Tensor, mask: torch.Tensor, iters: int = 20,
                      loss: str = "tukey") -> tuple[torch.Tensor, torch.Tensor]:
    """Per-row robust fit of y ≈ s x + b. x, y, mask: (B, N). Returns (s, b), each (B,).

    Initialised by matching medians and mean absolute deviations (MiDaS-style,
    insensitive to outliers), then refined by iteratively reweighted least
    squares with Tukey (default) or Huber weights; the residual scale is the
    MAD of the current residuals. Rows without >= 2 valid samples give NaN.
    """
    if loss not in ("tukey", "huber", "l2"):
        raise ValueError(f"alignment loss must be 'tukey', 'huber' or 'l2', got {loss!r}")
    x, y = x.double(), y.double()
    m = mask & torch.isfinite(x) & torch.isfinite(y)
    mf = m.double()
    tx, ty = _masked_median(x, m), _masked_median(y, m)
    n = mf.sum(-1).clamp_min(1)
    sx = ((x - tx[:, None]).abs() * mf).sum(-1) / n
    sy = ((y - ty[:, None]).abs() * mf).sum(-1) / n
    s = sy / sx.clamp_min(1e-300)
    b = ty - s * tx
    xs, ys = torch.where(m, x, 0.0), torch.where(m, y, 0.0)
    w = mf
    for _ in range(iters if loss != "l2" else 1):
        if loss != "l2":
            r = ys - (s[:, None] * xs + b[:, None])
            sigma = 1.4826 * _masked_median(r.abs(), m)
            sigma = torch.maximum(sigma, 1e-9 * ty.abs().clamp_min(1e-12))[:, None]
            if loss == "tukey":
                c = 4.685 * sigma
                w = ((1 - (r / c) ** 2).clamp_min(0) ** 2) * mf
            else:
                c = 1.345 * sigma
                w = (c / r.abs().clamp_min(1e-300)).clamp(max=1.0) * mf
        sw = w.sum(-1)
        mx, my = (w * xs).sum(-1) / sw, (w * ys).sum(-1) / sw
        vxx = (w * (xs - mx[:, None]) ** 2).sum(-1)
        vxy = (w * (xs - mx[:, None]) * (ys - my[:, None])).sum(-1)
        s_new = vxy / vxx
        ok = (sw > 0) & (vxx > 0)
        s = torch.where(ok, s_new, s)
        b = torch.where(ok, my - s * mx, b)
    bad = m.sum(-1) < 2
    nan = torch.full_like(s, float("nan"))
    return torch.where(bad, nan, s), torch.where(bad, nan, b)


def align_to_reference(raw: torch.Tensor, reference: torch.Tensor, space: str = "disparity", loss: str = "tukey",
                       iters: int = 20, fit_max_depth: float = 80.0, max_depth: float = 1000.0):
    """Align raw predictions (B, h, w) to a metric reference depth (B, h, w), per image.

    space="disparity": raw ≈ affine disparity, fit s·raw + b ≈ 1/reference, depth = 1/(s·raw + b)
    (unknown where the aligned disparity <= 1/max_depth: sky). space="depth": fit s·raw + b ≈
    reference, depth = s·raw + b (unknown outside (0, max_depth]). Only reference pixels that are
    valid and nearer than `fit_max_depth` enter the fit. Returns (depth, s, b, n_fit)."""
    if space not in ("disparity", "depth"):
        raise ValueError(f"alignment space must be 'disparity' or 'depth', got {space!r}")
    B = raw.shape[0]
    ref = reference.float()
    ok = torch.isfinite(ref) & (ref > 0) & (ref < fit_max_depth)
    y = 1.0 / ref if space == "disparity" else ref
    s, b = robust_affine_fit(raw.reshape(B, -1), torch.where(ok, y, 0.0).reshape(B, -1), ok.reshape(B, -1),
                             iters=iters, loss=loss)
    fit = (s[:, None, None] * raw.double() + b[:, None, None]).float()
    nan = torch.full_like(fit, float("nan"))
    if space == "disparity":
        depth = torch.where(fit > 1.0 / max_depth, 1.0 / fit, nan)
    else:
        depth = torch.where((fit > 0) & (fit <= max_depth), fit, nan)
    return depth, s, b, ok.reshape(B, -1).sum(-1)


# --------------------------------------------------------------------------- noise model (truth)
def _seed_for(seed: int, filename: str) -> int:
    return int.from_bytes(hashlib.sha1(f"{seed}|{filename}".encode()).digest()[:8], "little")


def smooth_field(shape: tuple[int, int], cells: float, valid: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """A smooth random field (h, w) with zero mean and unit std over `valid` pixels.

    White Gaussian noise on a coarse grid of `cells` cells across the width
    (square cells), bicubically upsampled: the correlation length is about one
    cell (w / cells pixels)."""
    h, w = shape
    gw = max(2, int(round(cells)) + 1)
    gh = max(2, int(round(cells * h / w)) + 1)
    g = torch.randn(1, 1, gh, gw, generator=generator, dtype=torch.float64)
    f = F.interpolate(g, size=(h, w), mode="bicubic", align_corners=True)[0, 0]
    f = f.to(valid.device)
    v = f[valid]
    if v.numel() < 2 or float(v.std()) == 0:
        return torch.zeros_like(f)
    return (f - v.mean()) / v.std(unbiased=False)


def edge_band(depth: torch.Tensor, radius: int, max_rel_jump: float = EDGE_REL_JUMP) -> torch.Tensor:
    """Pixels within `radius` px (Chebyshev) of a depth edge between two valid pixels."""
    valid = torch.isfinite(depth) & (depth > 0)
    d = torch.where(valid, depth, torch.zeros_like(depth))
    jump = torch.zeros(depth.shape, dtype=torch.float32, device=depth.device)
    for dim, pads in ((-1, ([0, 1], [1, 0])), (-2, ([0, 0, 0, 1], [0, 0, 1, 0]))):
        n = d.shape[dim]
        a, b = d.narrow(dim, 0, n - 1), d.narrow(dim, 1, n - 1)
        va, vb = valid.narrow(dim, 0, n - 1), valid.narrow(dim, 1, n - 1)
        e = (va & vb & ((a - b).abs() > max_rel_jump * torch.minimum(a, b))).float()
        jump = jump + F.pad(e, pads[0]) + F.pad(e, pads[1])  # mark both pixels of the edge
    jump = jump > 0
    if radius <= 0:
        return jump & valid
    k = 2 * radius + 1
    band = F.max_pool2d(jump[None, None].float(), k, stride=1, padding=radius)[0, 0] > 0
    return band & valid


def blur_depth_edges(depth: torch.Tensor, radius: int) -> torch.Tensor:
    """Monocular-style edge blur: inside the edge band, depth becomes the inverse of the
    Gaussian-weighted mean disparity (σ = radius / 2) of the valid pixels around it,
    creating the 'flying pixels' between foreground and background that networks produce.
    Pixels outside the band are unchanged."""
    if radius <= 0:
        return depth.clone()
    valid = torch.isfinite(depth) & (depth > 0)
    disp = torch.where(valid, 1.0 / depth.double(), torch.zeros_like(depth, dtype=torch.float64))
    sigma = max(radius / 2.0, 0.5)
    t = torch.arange(-radius, radius + 1, dtype=torch.float64, device=depth.device)
    g = torch.exp(-0.5 * (t / sigma) ** 2)
    g = g / g.sum()

    def conv(x):
        x = x[None, None]
        x = F.conv2d(F.pad(x, [radius, radius, 0, 0], mode="replicate"), g.view(1, 1, 1, -1))
        x = F.conv2d(F.pad(x, [0, 0, radius, radius], mode="replicate"), g.view(1, 1, -1, 1))
        return x[0, 0]

    num, den = conv(disp), conv(valid.double())
    blurred = (1.0 / (num / den.clamp_min(1e-12))).to(depth.dtype)
    band = edge_band(depth, radius)
    return torch.where(band, blurred, depth)


# --------------------------------------------------------------------------- provider interface
def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def _canonical(obj) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


class DepthProvider(abc.ABC):
    """Base class. Subclasses set `name`, `default_conf` and implement `predict_depth`.

    `conf` is merged over `default_conf` (unknown keys are an error: a typo must
    not silently produce a different cache). Keys in `runtime_keys` (device,
    batch size) do not change the output and are left out of `key_conf()`.
    """

    name: ClassVar[str] = ""
    default_conf: ClassVar[dict] = {}
    runtime_keys: ClassVar[tuple[str, ...]] = ("device", "batch_size")
    accepts_reference: ClassVar[bool] = False

    def __init__(self, conf: dict | None = None, root: str | Path | None = None):
        conf = dict(conf or {})
        unknown = sorted(set(conf) - set(self.default_conf))
        if unknown:
            raise ValueError(f"provider {self.name!r}: unknown option(s) {unknown}; "
                             f"valid options: {sorted(self.default_conf)}")
        self.conf = {**copy.deepcopy(self.default_conf), **conf}
        self.root = None if root is None else Path(root)

    @property
    def batch_size(self) -> int:
        return int(self.conf.get("batch_size", 1))

    def key_conf(self) -> dict:
        """The configuration that determines the output (what the cache key hashes)."""
        return {k: v for k, v in self.conf.items() if k not in self.runtime_keys}

    @abc.abstractmethod
    def predict_depth(self, requests: list[ImageRequest], resolution, reference: torch.Tensor | None = None
                      ) -> torch.Tensor:
        """(B, h, w) float32 metric depth at the working resolution, NaN = unknown."""

    def predict_depth_partial(self, requests: list[ImageRequest], resolution, reference: torch.Tensor | None = None
                              ) -> tuple[torch.Tensor, list[str | None]]:
        """Like `predict_depth`, but an image the provider cannot handle (a failed
        alignment) gets an all-NaN map and a reason instead of stopping the batch."""
        return self.predict_depth(requests, resolution, reference), [None] * len(requests)

    def predict(self, requests: list[ImageRequest], resolution) -> list[DepthPrediction]:
        depth = self.predict_depth(requests, resolution)
        return finish_predictions(requests, depth, depth, resolution, [self.name] * len(requests))


def finish_predictions(requests, depth: torch.Tensor, normal_depth: torch.Tensor, resolution, sources: list[str],
                       fallback: torch.Tensor | None = None) -> list[DepthPrediction]:
    """Check the metric depth (B, h, w) and compute unit normals from `normal_depth`
    (batched `normals_from_depth`); pixels it leaves without a normal take the normal
    of `fallback` (the metric depth) when given, then the reversed viewing ray."""
    for r, d in zip(requests, depth):
        check_depth(d, r.filename)
    K = torch.from_numpy(np.stack([working_intrinsics(r.K, r.size, resolution) for r in requests]))
    N = normals_from_depth(normal_depth, K)
    if fallback is not None:
        hole = (N.norm(dim=-1) < 0.5) & torch.isfinite(depth)
        if bool(hole.any()):
            N = torch.where(hole[..., None], normals_from_depth(fallback, K), N)
    N = complete_normals(N, K).float()
    return [DepthPrediction(r.filename, depth[i].float().cpu(), N[i].cpu(), K[i].numpy(), sources[i])
            for i, r in enumerate(requests)]


def check_depth(depth: torch.Tensor, filename: str) -> None:
    """A usable map has at least one valid pixel and no -inf/negatives pretending to be depth."""
    valid = torch.isfinite(depth) & (depth > 0)
    if not bool(valid.any()):
        raise InputDataError(f"depth for image {filename} has no valid pixel (all NaN/inf/<=0): "
                             "the provider failed on it; inspect the image or try another provider")


def _resolution_of(req: ImageRequest, resolution) -> tuple[int, int]:
    return tuple(req.size) if resolution is None else (int(resolution[0]), int(resolution[1]))


# --------------------------------------------------------------------------- truth
class TruthProvider(DepthProvider):
    """Exact depth of the embedded world, optionally degraded (all noise off by default).

    Noise model, applied per image in this order, seeded by (`seed`, filename) so
    every image gets its own reproducible draw:
      1. edge blur (`edge_blur_px` = r): pixels within r px of a depth edge
         (relative jump > 5 %) take the inverse of the Gaussian-weighted
         (σ = r/2) mean disparity of their valid neighbours: flying pixels.
      2. multiplicative error exp(`scale_std`·z + `smooth_std`·f(p)):
         z ~ N(0, 1) one draw per image (global scale error), f a smooth field
         with zero mean and unit std over the image's valid pixels and a
         correlation length of w / `smooth_cells` px (low-frequency error).
    Hence, with no edge blur, log(D_noisy / D) over an image's valid pixels has
    mean `scale_std`·z and standard deviation exactly `smooth_std`; pixels
    farther than r from an edge are untouched by step 1. Sky (inf) stays unknown.
    Noise is applied at the original resolution, then maps are resized with
    `resize_depth`.
    """

    name = "truth"
    default_conf = {"scale_std": 0.0, "smooth_std": 0.0, "smooth_cells": 4.0, "edge_blur_px": 0, "seed": 0,
                    "batch_size": 8}

    def __init__(self, conf=None, root=None):
        super().__init__(conf, root)
        if self.root is None:
            raise ValueError("the truth provider needs the world's root (the folder holding truth/)")
        for k in ("scale_std", "smooth_std", "smooth_cells", "edge_blur_px"):
            if float(self.conf[k]) < 0:
                raise ValueError(f"truth provider: {k} must be >= 0, got {self.conf[k]}")
        self._table: dict[str, dict] | None = None

    @property
    def noisy(self) -> bool:
        c = self.conf
        return bool(c["scale_std"] or c["smooth_std"] or c["edge_blur_px"])

    def table(self) -> dict[str, dict]:
        if self._table is None:
            import pyarrow.parquet as pq

            path = self.root / "truth" / "cameras.parquet"
            if not path.exists():
                raise InputDataError(f"{path} not found: the truth provider only works on the embedded world "
                                     "(`rubik synth`); use --provider depth-anything-v2/unidepth on real nuScenes")
            rows = pq.read_table(path, columns=["filename", "K", "depth"]).to_pylist()
            self._table = {r["filename"]: r for r in rows}
        return self._table

    def exact_depth(self, req: ImageRequest) -> torch.Tensor:
        """The world's depth at the original resolution, float32 with NaN for sky."""
        row = self.table().get(req.filename)
        if row is None:
            raise InputDataError(f"image {req.filename} has no row in {self.root / 'truth' / 'cameras.parquet'}: "
                                 "the truth provider needs the tree it was generated with (rerun `rubik synth`)")
        path = self.root / "truth" / row["depth"]
        try:
            d = np.load(path)
        except (OSError, ValueError) as e:
            raise InputDataError(f"cannot read truth depth {path} of image {req.filename}: {e}") from e
        W, H = req.size
        if d.shape != (H, W):
            raise InputDataError(f"truth depth {path} of image {req.filename} is {d.shape[1]}×{d.shape[0]}, "
                                 f"the image is {W}×{H}: the world is inconsistent, regenerate it")
        K_truth = np.asarray(row["K"], dtype=np.float64)
        if not np.allclose(K_truth, req.K, rtol=1e-6, atol=1e-6):
            raise InputDataError(f"image {req.filename}: intrinsics of the lifted table differ from truth/: "
                                 "lift and depth must run on the same tree")
        d = torch.from_numpy(np.asarray(d, dtype=np.float32))
        return torch.where(torch.isfinite(d) & (d > 0), d, torch.full_like(d, float("nan")))

    def degrade(self, depth: torch.Tensor, filename: str) -> torch.Tensor:
        """Apply the noise model (see the class docstring) to one exact depth map."""
        c = self.conf
        if not self.noisy:
            return depth
        gen = torch.Generator().manual_seed(_seed_for(int(c["seed"]), filename) % (2 ** 63))
        z = torch.randn((), generator=gen, dtype=torch.float64)
        d = blur_depth_edges(depth, int(c["edge_blur_px"]))
        valid = torch.isfinite(d) & (d > 0)
        f = smooth_field(tuple(d.shape), float(c["smooth_cells"]), valid, gen) if c["smooth_std"] else 0.0
        log_err = float(c["scale_std"]) * z + float(c["smooth_std"]) * f
        return (d.double() * torch.exp(torch.as_tensor(log_err, dtype=torch.float64))).float()

    def predict_depth(self, requests, resolution, reference=None):
        out = []
        for r in requests:
            d = self.degrade(self.exact_depth(r), r.filename)
            out.append(resize_depth(d, _resolution_of(r, resolution)))
        return torch.stack(out)


def truth_noise_conf(level: float, seed: int = 0) -> dict:
    """One-knob noise for studies: `level` = global scale std = smooth error std
    (relative), edge blur radius = round(40·level) px (level 0.05 -> 2 px)."""
    return {"scale_std": float(level), "smooth_std": float(level), "edge_blur_px": int(round(40 * level)),
            "seed": int(seed)}


# --------------------------------------------------------------------------- Depth Anything V2
def _provider_spec(spec) -> tuple[str, dict]:
    """"name" | {"provider": name, "conf": {...}} -> (name, conf)."""
    if isinstance(spec, str):
        return spec, {}
    if isinstance(spec, dict) and "provider" in spec and set(spec) <= {"provider", "conf"}:
        return spec["provider"], dict(spec.get("conf") or {})
    raise ValueError(f"a provider spec is a name or {{'provider': NAME, 'conf': {{...}}}}, got {spec!r}")


class DepthAnythingProvider(DepthProvider):
    """Depth Anything (V2) through `transformers` (`AutoImageProcessor` + `AutoModelForDepthEstimation`).

    `model`: hub id or local folder (the same `from_pretrained` code loads both).
    Relative checkpoints output affine-invariant disparity, so each map is
    aligned to a metric reference depth before use (the paper aligns DAv2 to
    UniDepth). The fit is done in *disparity* space: that is the space in
    which the network's output is affine, so a scale+shift model is exact
    there, whereas in depth space the relation is 1/(s x + b) and a linear fit
    is biased; it also down-weights far pixels, whose metric reference is least
    reliable. Aligned disparity <= 1 / `max_depth` is unknown (sky).
    Metric checkpoints (`depth_estimation_type="metric"`) are used as is, or
    fitted in depth space when a reference is given.
    The reference comes from `composite` or from `reference` (a provider spec).
    """

    name = "depth-anything-v2"
    accepts_reference = True
    default_conf = {
        "model": "depth-anything/Depth-Anything-V2-Large-hf",
        "reference": None,  # provider spec for the metric reference, e.g. {"provider": "unidepth"}
        "align_space": "auto",  # auto | disparity | depth | none
        "align_loss": "tukey",
        "align_iters": 20,
        "align_max_depth": 80.0,  # reference pixels farther than this are left out of the fit
        "align_min_pixels": 100,
        "max_depth": 1000.0,
        "dtype": "float32",
        "local_files_only": False,
        "device": "auto",
        "batch_size": 4,
    }

    def __init__(self, conf=None, root=None):
        super().__init__(conf, root)
        if self.conf["align_space"] not in ("auto", "disparity", "depth", "none"):
            raise ValueError(f"depth-anything-v2: align_space must be auto|disparity|depth|none, "
                             f"got {self.conf['align_space']!r}")
        self._model = None
        self._processor = None
        self._reference = None
        if self.conf["reference"] is not None:
            name, rconf = _provider_spec(self.conf["reference"])
            self._reference = make_provider(name, rconf, root)

    def key_conf(self):
        kc = super().key_conf()
        kc.pop("local_files_only")
        if self._reference is not None:
            kc["reference"] = {"provider": self._reference.name, "conf": self._reference.key_conf()}
        return kc

    def load(self):
        if self._model is None:
            from transformers import AutoImageProcessor, AutoModelForDepthEstimation

            src, lfo = self.conf["model"], bool(self.conf["local_files_only"])
            try:
                self._processor = AutoImageProcessor.from_pretrained(src, local_files_only=lfo)
                model = AutoModelForDepthEstimation.from_pretrained(src, local_files_only=lfo)
            except (OSError, ValueError) as e:
                raise RubikError(
                    f"cannot load the Depth Anything model {src!r}: {e}\nGive a local checkpoint folder with "
                    f"--provider-conf '{{\"model\": \"/path/to/Depth-Anything-V2-Large-hf\"}}' or download it first "
                    f"(`huggingface-cli download {src}`).") from e
            dtype = getattr(torch, self.conf["dtype"])
            self._model = model.to(device=_device(self.conf["device"]), dtype=dtype).eval()
        return self._model, self._processor

    @property
    def metric_model(self) -> bool:
        model, _ = self.load()
        return getattr(model.config, "depth_estimation_type", "relative") == "metric"

    @torch.no_grad()
    def raw(self, requests: list[ImageRequest], resolution) -> torch.Tensor:
        """The network output (B, h, w) at the working resolution: disparity (relative
        checkpoints) or depth (metric ones). Batched on the model's device."""
        model, processor = self.load()
        images = [r.load_rgb() for r in requests]
        sizes = {tuple(r.size) for r in requests}
        if len(sizes) != 1:
            raise ValueError(f"a batch must hold images of one size, got {sorted(sizes)}")
        w, h = _resolution_of(requests[0], resolution)
        dev = next(model.parameters()).device
        inputs = processor(images=images, return_tensors="pt")
        pix = inputs["pixel_values"].to(device=dev, dtype=next(model.parameters()).dtype)
        pred = model(pixel_values=pix).predicted_depth  # (B, h', w') over the whole (uncropped) image
        # bilinear with align_corners=False is the SPEC §1 pixel-centre mapping of a plain resize
        out = F.interpolate(pred.float()[:, None], size=(h, w), mode="bilinear", align_corners=False)[:, 0]
        for i, r in enumerate(requests):
            if not bool(torch.isfinite(out[i]).all()):
                raise InputDataError(f"Depth Anything returned non-finite values for image {r.filename}; "
                                     "check the checkpoint (dtype float16 can overflow: use float32)")
        return out

    def _space(self) -> str:
        s = self.conf["align_space"]
        if s == "auto":
            return "depth" if self.metric_model else "disparity"
        return s

    def align(self, raw: torch.Tensor, reference: torch.Tensor | None, requests
              ) -> tuple[torch.Tensor, list[str | None]]:
        """Metric depth (B, h, w) from the raw output and a metric reference (B, h, w), and
        per image None or the reason its alignment failed (its map is then all NaN)."""
        space = self._space()
        if reference is None or space == "none":
            if not self.metric_model:
                raise RubikError(
                    f"{self.conf['model']!r} predicts relative depth: give a metric reference, e.g. "
                    "--provider-conf '{\"reference\": {\"provider\": \"unidepth\"}}', or use it as the normals "
                    "provider of `composite` (--provider paper)")
            if space == "disparity":
                raise ValueError("align_space='disparity' needs a reference depth")
            return torch.where(raw > 0, raw, torch.full_like(raw, float("nan"))), [None] * len(requests)
        c = self.conf
        depth, s, _, n_fit = align_to_reference(raw, reference.to(raw.device), space, loss=c["align_loss"],
                                                iters=int(c["align_iters"]), fit_max_depth=float(c["align_max_depth"]),
                                                max_depth=float(c["max_depth"]))
        failures: list[str | None] = []
        for i, r in enumerate(requests):
            ok = int(n_fit[i]) >= int(c["align_min_pixels"]) and bool(torch.isfinite(s[i]) & (s[i] > 0))
            failures.append(None if ok else
                            f"aligning Depth Anything to the reference failed for image {r.filename}: "
                            f"{int(n_fit[i])} reference pixels (< {c['align_max_depth']} m), scale {float(s[i]):.3g} "
                            "(must be > 0); the reference depth is missing or the prediction is degenerate")
            if not ok:
                depth[i] = float("nan")
        return depth, failures

    def predict_depth_partial(self, requests, resolution, reference=None):
        if reference is None and self._reference is not None:
            reference = self._reference.predict_depth(requests, resolution)
        depth, failures = self.align(self.raw(requests, resolution), reference, requests)
        return depth.cpu(), failures

    def predict_depth(self, requests, resolution, reference=None):
        depth, failures = self.predict_depth_partial(requests, resolution, reference)
        for f in failures:
            if f is not None:
                raise InputDataError(f)
        return depth


def build_tiny_depth_anything(out_dir: str | Path, seed: int = 0, image_size: int = 70, metric: bool = False,
                              max_depth: int = 80) -> Path:
    """Save a randomly initialised Depth Anything (~140 k parameters, 0.6 MB) + its image processor,
    laid out exactly like a hub checkpoint. Offline smoke tests load it through the
    same `from_pretrained` path as the real model id. Weights are drawn wider than
    the default init and the head's last layer is shifted so that the random
    network outputs positive disparity that varies with the image (the default
    init outputs ~1e-8, mostly clipped to 0 by the final ReLU). `metric=True` gives the
    metric head (sigmoid · `max_depth` metres) with the same weights for the same seed."""
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config, DPTImageProcessor

    torch.manual_seed(seed)
    backbone = Dinov2Config(hidden_size=32, num_hidden_layers=4, num_attention_heads=2, intermediate_size=64,
                            patch_size=14, image_size=image_size, initializer_range=0.2,
                            out_features=["stage1", "stage2", "stage3", "stage4"], reshape_hidden_states=False)
    config = DepthAnythingConfig(backbone_config=backbone, reassemble_hidden_size=32, neck_hidden_sizes=[8, 16, 32, 32],
                                 fusion_hidden_size=16, head_hidden_size=8, patch_size=14,
                                 depth_estimation_type="metric" if metric else "relative",
                                 max_depth=int(max_depth) if metric else 1, initializer_range=0.2)
    model = DepthAnythingForDepthEstimation(config)
    with torch.no_grad():
        model.head.conv3.weight.mul_(0.01)
        model.head.conv3.bias.fill_(1.0)
    # the real DAv2 processor: keep aspect ratio, sides multiple of 14, bicubic, ImageNet normalisation
    processor = DPTImageProcessor(size={"height": image_size, "width": image_size}, keep_aspect_ratio=True,
                                  ensure_multiple_of=14, resample=3, do_pad=False,
                                  image_mean=[0.485, 0.456, 0.406], image_std=[0.229, 0.224, 0.225])
    out_dir = Path(out_dir)
    model.save_pretrained(out_dir)
    processor.save_pretrained(out_dir)
    return out_dir


# --------------------------------------------------------------------------- UniDepth
class UniDepthProvider(DepthProvider):
    """UniDepth (V1 or V2) metric depth through the `unidepth` package, weights on disk.

    The image goes in at its original resolution with its known intrinsics
    (UniDepth resizes internally); the output is resized with `resize_depth`."""

    name = "unidepth"
    default_conf = {"model": "lpiccinelli/unidepth-v2-vitl14", "version": "v2", "use_intrinsics": True,
                    "device": "auto", "batch_size": 4}

    def __init__(self, conf=None, root=None):
        super().__init__(conf, root)
        if self.conf["version"] not in ("v1", "v2"):
            raise ValueError(f"unidepth: version must be 'v1' or 'v2', got {self.conf['version']!r}")
        self._model = None

    def load(self):
        if self._model is None:
            try:
                from unidepth import models as unidepth_models
            except ImportError as e:
                raise RubikError(
                    "the unidepth provider needs the `unidepth` package, which is not installed: "
                    "`pip install git+https://github.com/lpiccinelli-eth/UniDepth` (see its README for the "
                    "CUDA extras), then make the weights available locally (a folder given as "
                    "--provider-conf '{\"model\": \"/path/to/unidepth-v2-vitl14\"}' or the Hugging Face cache). "
                    "Without UniDepth, use --provider depth-anything-v2 with a metric checkpoint, or truth on "
                    f"the embedded world. ({e})") from e
            cls = unidepth_models.UniDepthV2 if self.conf["version"] == "v2" else unidepth_models.UniDepthV1
            src = self.conf["model"]
            try:
                # weights must be local: no silent download in the middle of a build
                model = cls.from_pretrained(src, local_files_only=not Path(src).is_dir())
            except (OSError, ValueError) as e:
                raise RubikError(f"UniDepth weights {src!r} are not available locally ({e}): download them "
                                 f"(`huggingface-cli download {src}`) or set \"model\" to a local folder") from e
            self._model = model.to(_device(self.conf["device"])).eval()
        return self._model

    @torch.no_grad()
    def predict_depth(self, requests, resolution, reference=None):
        model = self.load()
        dev = next(model.parameters()).device
        rgb = torch.stack([torch.from_numpy(r.load_rgb()).permute(2, 0, 1) for r in requests]).to(dev)
        args = ()
        if self.conf["use_intrinsics"]:
            K = torch.stack([torch.as_tensor(np.asarray(r.K), dtype=torch.float32) for r in requests]).to(dev)
            args = (K,)
            if self.conf["version"] == "v2":
                try:
                    from unidepth.utils.camera import Pinhole

                    args = (Pinhole(K=K),)
                except ImportError:
                    pass  # older V2 releases take the K tensor directly
        pred = model.infer(rgb, *args)["depth"]  # (B, 1, H, W) metres
        out = []
        for i, r in enumerate(requests):
            d = pred[i, 0].float()
            if not bool(torch.isfinite(d).all()):
                raise InputDataError(f"UniDepth returned non-finite depth for image {r.filename}")
            out.append(resize_depth(d, _resolution_of(r, resolution)))
        return torch.stack(out).cpu()


# --------------------------------------------------------------------------- composite
class CompositeProvider(DepthProvider):
    """Depth from provider A (`depth`), normals from provider B (`normals`) aligned to A.

    B receives A's metric depth as its alignment reference when it accepts one
    (Depth Anything does); the stored depth is A's. Where B has no depth but
    A has, the normal falls back to A's. An image on which B cannot be aligned
    (degenerate fit) takes all its normals from A, with a warning and
    `normals_source` = A in the cache index (`on_normals_failure`: "depth");
    "error" stops instead."""

    name = "composite"
    default_conf = {"depth": "truth", "normals": None, "on_normals_failure": "depth"}
    runtime_keys = ()

    def __init__(self, conf=None, root=None):
        super().__init__(conf, root)
        if self.conf["on_normals_failure"] not in ("depth", "error"):
            raise ValueError(f"composite: on_normals_failure must be 'depth' or 'error', "
                             f"got {self.conf['on_normals_failure']!r}")
        name, c = _provider_spec(self.conf["depth"])
        self.depth_provider = make_provider(name, c, root)
        self.normals_provider = None
        if self.conf["normals"] is not None:
            name, c = _provider_spec(self.conf["normals"])
            self.normals_provider = make_provider(name, c, root)

    @property
    def batch_size(self) -> int:
        sizes = [self.depth_provider.batch_size] + ([self.normals_provider.batch_size] if self.normals_provider else [])
        return min(sizes)

    def key_conf(self):
        def spec(p):
            return None if p is None else {"provider": p.name, "conf": p.key_conf()}
        return {"depth": spec(self.depth_provider), "normals": spec(self.normals_provider),
                "on_normals_failure": self.conf["on_normals_failure"]}

    def predict_depth(self, requests, resolution, reference=None):
        return self.depth_provider.predict_depth(requests, resolution)

    def predict(self, requests, resolution):
        A, B = self.depth_provider, self.normals_provider
        depth = A.predict_depth(requests, resolution)
        if B is None:
            return finish_predictions(requests, depth, depth, resolution, [A.name] * len(requests))
        nd, failures = B.predict_depth_partial(requests, resolution, reference=depth if B.accepts_reference else None)
        if any(failures) and self.conf["on_normals_failure"] == "error":
            raise InputDataError(next(f for f in failures if f) + " (composite: set \"on_normals_failure\": "
                                 "\"depth\" to use the depth provider's normals for such images)")
        sources = []
        for i, f in enumerate(failures):
            if f is None:
                sources.append(B.name)
            else:  # B cannot be aligned on this image: normals from A's depth, recorded in the cache index
                warnings.warn(f"{f}; using {A.name} normals for it", stacklevel=2)
                nd[i] = depth[i]
                sources.append(A.name)
        return finish_predictions(requests, depth, nd, resolution, sources, fallback=depth)


# --------------------------------------------------------------------------- registry
PROVIDERS: dict[str, type[DepthProvider]] = {
    p.name: p for p in (TruthProvider, DepthAnythingProvider, UniDepthProvider, CompositeProvider)
}


def provider_names() -> list[str]:
    return sorted(PROVIDERS) + sorted(PRESETS)


def make_provider(name: str, conf: dict | None = None, root: str | Path | None = None) -> DepthProvider:
    """Instantiate a provider by name (or preset, whose conf `conf` updates key by key)."""
    if name in PRESETS:
        base, pconf = PRESETS[name]
        return make_provider(base, {**copy.deepcopy(pconf), **(conf or {})}, root)
    if name not in PROVIDERS:
        raise ValueError(f"unknown depth provider {name!r}; choose one of {provider_names()}")
    return PROVIDERS[name](conf, root)


def provider_key(provider: DepthProvider, resolution, format_version: str) -> str:
    """Cache folder name: `<name>-<W>x<H>-<8 hex of the output-defining configuration>`."""
    res = "native" if resolution is None else f"{int(resolution[0])}x{int(resolution[1])}"
    blob = _canonical({"provider": provider.name, "conf": provider.key_conf(), "resolution": res,
                       "format": format_version})
    return f"{provider.name}-{res}-{hashlib.sha1(blob.encode()).hexdigest()[:8]}"


__all__ = [
    "EDGE_REL_JUMP", "PRESETS", "PROVIDERS", "ImageRequest", "DepthPrediction", "DepthProvider", "TruthProvider",
    "DepthAnythingProvider", "UniDepthProvider", "CompositeProvider", "make_provider", "provider_key",
    "provider_names", "resize_depth", "robust_affine_fit", "align_to_reference", "smooth_field", "edge_band",
    "blur_depth_edges", "complete_normals", "finish_predictions", "working_intrinsics", "truth_noise_conf",
    "build_tiny_depth_anything", "check_depth",
]
