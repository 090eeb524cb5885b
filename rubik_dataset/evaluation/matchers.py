"""Matchers: one protocol, a registry by name, and `module:callable` for user code.

A matcher maps two RGB uint8 images (H×W×3, original resolution) to matched
keypoints in *original-image* pixel coordinates (SPEC §1: centre of the top-left
pixel at (0, 0)):

    class MyMatcher:
        name = "mine"
        def match(self, image1, image2):
            return kpts1, kpts2            # N×2 float arrays, or Matches(kpts1, kpts2, scores)

    rubik eval ... --method mypkg.matching:MyMatcher      # a class / factory / plain function

A matcher that sets `needs_pair = True` also receives `pair=` (a `PairContext`:
the release record, its depth maps and ground truth); only the `oracle` uses it.

Built in (no weights): `sift`, `orb`, `oracle`. Adapters that need a package
and/or pretrained weights: `disk+lightglue`, `disk` (mutual NN), `loftr`
(kornia) and `vismatch:<model>` (the vismatch package). Each fails with a
RubikError naming the missing piece and how to get it.
"""
from __future__ import annotations

import importlib
import inspect
from dataclasses import dataclass
from typing import Callable, Protocol, runtime_checkable

import numpy as np

from rubik_dataset.errors import RubikError
from rubik_dataset.geometry import backproject, invert_pose, project, scale_pixels, transform_points


@dataclass
class Matches:
    kpts1: np.ndarray           # (N, 2) float64, original-image pixels of image 1
    kpts2: np.ndarray           # (N, 2) float64, image 2
    scores: np.ndarray | None = None


@runtime_checkable
class Matcher(Protocol):
    name: str

    def match(self, image1: np.ndarray, image2: np.ndarray): ...


def as_matches(out, where: str = "matcher") -> Matches:
    """Normalise what a matcher returned (tuple / dict / Matches) and check shapes."""
    if isinstance(out, Matches):
        m = out
    elif isinstance(out, dict):
        k1 = out.get("kpts1", out.get("keypoints0", out.get("mkpts0")))
        k2 = out.get("kpts2", out.get("keypoints1", out.get("mkpts1")))
        if k1 is None or k2 is None:
            raise ValueError(f"{where}: returned a dict without kpts1/kpts2 (got keys {sorted(out)})")
        m = Matches(k1, k2, out.get("scores"))
    elif isinstance(out, (tuple, list)) and len(out) in (2, 3):
        m = Matches(out[0], out[1], out[2] if len(out) == 3 else None)
    else:
        raise ValueError(f"{where}: expected (kpts1, kpts2[, scores]) or Matches, got {type(out).__name__}")

    def arr(x, name):
        if hasattr(x, "detach"):
            x = x.detach().cpu().numpy()
        a = np.asarray(x, dtype=np.float64)
        if a.size == 0:
            return a.reshape(0, 2)
        if a.ndim != 2 or a.shape[1] != 2:
            raise ValueError(f"{where}: {name} must be N×2 (u, v) pixel coordinates, got shape {a.shape}")
        return a

    k1, k2 = arr(m.kpts1, "kpts1"), arr(m.kpts2, "kpts2")
    if len(k1) != len(k2):
        raise ValueError(f"{where}: kpts1 has {len(k1)} rows but kpts2 has {len(k2)}")
    return Matches(k1, k2, None if m.scores is None else np.asarray(m.scores, dtype=np.float64).reshape(-1))


def to_gray(image: np.ndarray) -> np.ndarray:
    import cv2

    return image if image.ndim == 2 else cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)


# --------------------------------------------------------------------------- classical
class SIFTMatcher:
    """OpenCV SIFT + brute-force L2 kNN with Lowe's ratio test (the authors' `rootsift` baseline)."""

    name = "sift"

    def __init__(self, max_keypoints: int = 0, ratio: float = 0.75, mutual: bool = False):
        import cv2

        self.sift = cv2.SIFT_create(nfeatures=int(max_keypoints))
        self.bf = cv2.BFMatcher(cv2.NORM_L2, crossCheck=False)
        self.ratio, self.mutual = float(ratio), bool(mutual)

    def match(self, image1, image2) -> Matches:
        kp1, d1 = self.sift.detectAndCompute(to_gray(image1), None)
        kp2, d2 = self.sift.detectAndCompute(to_gray(image2), None)
        if d1 is None or d2 is None or len(kp1) < 2 or len(kp2) < 2:
            return Matches(np.zeros((0, 2)), np.zeros((0, 2)))
        good = [m for m, n in (p for p in self.bf.knnMatch(d1, d2, k=2) if len(p) == 2)
                if m.distance < self.ratio * n.distance]
        if self.mutual and good:
            back = {m.queryIdx: m.trainIdx for m in self.bf.match(d2, d1)}
            good = [m for m in good if back.get(m.trainIdx) == m.queryIdx]
        k1 = np.array([kp1[m.queryIdx].pt for m in good], dtype=np.float64).reshape(-1, 2)
        k2 = np.array([kp2[m.trainIdx].pt for m in good], dtype=np.float64).reshape(-1, 2)
        return Matches(k1, k2, np.array([m.distance for m in good], dtype=np.float64))


class ORBMatcher:
    """OpenCV ORB + Hamming brute force with cross-check (the authors' `orb` baseline)."""

    name = "orb"

    def __init__(self, max_keypoints: int = 5000):
        import cv2

        self.orb = cv2.ORB_create(nfeatures=int(max_keypoints))
        self.bf = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)

    def match(self, image1, image2) -> Matches:
        kp1, d1 = self.orb.detectAndCompute(to_gray(image1), None)
        kp2, d2 = self.orb.detectAndCompute(to_gray(image2), None)
        if d1 is None or d2 is None:
            return Matches(np.zeros((0, 2)), np.zeros((0, 2)))
        ms = self.bf.match(d1, d2)
        k1 = np.array([kp1[m.queryIdx].pt for m in ms], dtype=np.float64).reshape(-1, 2)
        k2 = np.array([kp2[m.trainIdx].pt for m in ms], dtype=np.float64).reshape(-1, 2)
        return Matches(k1, k2, np.array([m.distance for m in ms], dtype=np.float64))


# --------------------------------------------------------------------------- oracle
@dataclass
class PairContext:
    """What a `needs_pair` matcher receives: the release record and its depth maps (None when the
    release has no depth for the image)."""

    record: object        # evaluation.data.PairRecord
    depth1: object        # evaluation.data.DepthMap
    depth2: object


def _oracle_side(labels, dmap, K_src, size_src, T, K_dst, size_dst, n, rng):
    """Exact correspondences from co-visible pixels of one image to the other."""
    depth = dmap.depth
    hd, wd = depth.shape
    hl, wl = labels.shape
    # co-visible label pixels -> nearest depth pixel (label and depth maps may differ in size)
    vl, ul = np.nonzero(labels == 2)
    if len(ul) == 0 or n <= 0:
        return np.zeros((0, 2)), np.zeros((0, 2))
    uv_d = np.round(np.asarray(scale_pixels(np.stack([ul, vl], 1).astype(np.float64), wd / wl, hd / hl)))
    uv_d[:, 0] = np.clip(uv_d[:, 0], 0, wd - 1)
    uv_d[:, 1] = np.clip(uv_d[:, 1], 0, hd - 1)
    uv_d = np.unique(uv_d, axis=0)
    d = depth[uv_d[:, 1].astype(int), uv_d[:, 0].astype(int)].astype(np.float64)
    uv_d, d = uv_d[np.isfinite(d) & (d > 0)], d[np.isfinite(d) & (d > 0)]
    if len(d) == 0:
        return np.zeros((0, 2)), np.zeros((0, 2))
    pick = rng.choice(len(d), size=min(n, len(d)), replace=False)
    uv_d, d = uv_d[pick], d[pick]
    X = np.asarray(backproject(d, dmap.K, uv=uv_d))          # depth-pixel centres: exact 3-D points
    # projecting with the original K (rather than rescaling uv_d) keeps the matches exact for K1/K2,
    # which is what the pose solver is given
    k_src = np.asarray(project(X, K_src)[0])
    k_dst, z = project(np.asarray(transform_points(T, X)), K_dst)
    k_dst = np.asarray(k_dst)
    ok = (np.asarray(z) > 0) & (k_dst[:, 0] >= 0) & (k_dst[:, 0] <= size_dst[0] - 1) \
        & (k_dst[:, 1] >= 0) & (k_dst[:, 1] <= size_dst[1] - 1)
    return k_src[ok], k_dst[ok]


class OracleMatcher:
    """Ground-truth correspondences: co-visible pixels (label 2) lifted with the release's
    depth and moved with the ground-truth pose, at original resolution.

    `noise_px` adds Gaussian pixel noise to both images' keypoints, `outliers` replaces
    that fraction of matches by uniformly random points in image 2. Seeded per pair
    (`seed`, pair_id), so reruns and resumed runs draw the same matches. An upper
    bound for any matcher and a check of the whole pipeline."""

    name = "oracle"
    needs_pair = True
    needs_depth = True  # `rubik eval` refuses to run it on a release without depth

    def __init__(self, n_matches: int = 1000, noise_px: float = 0.0, outliers: float = 0.0, seed: int = 0):
        if not 0 <= outliers < 1:
            raise ValueError(f"outliers: expected a fraction in [0, 1), got {outliers}")
        self.n, self.noise, self.outliers, self.seed = int(n_matches), float(noise_px), float(outliers), int(seed)

    def match(self, image1, image2, pair: PairContext | None = None) -> Matches:
        if pair is None:
            raise RubikError("the oracle matcher needs the release pair (depth and ground truth); run it through "
                             "`rubik eval`, which passes pair=PairContext(...)")
        rec = pair.record
        rng = np.random.default_rng([self.seed, int(rec.pair_id, 16) % (2 ** 63)])
        T = rec.cam2_from_cam1
        half = self.n // 2
        a1, a2 = _oracle_side(rec.labels(1), pair.depth1, rec.K1, rec.size1, T, rec.K2, rec.size2, self.n - half, rng)
        b2, b1 = _oracle_side(rec.labels(2), pair.depth2, rec.K2, rec.size2, invert_pose(T), rec.K1, rec.size1, half,
                              rng)
        k1, k2 = np.concatenate([a1, b1]), np.concatenate([a2, b2])
        if self.noise > 0:
            k1 = k1 + rng.normal(0, self.noise, k1.shape)
            k2 = k2 + rng.normal(0, self.noise, k2.shape)
        if self.outliers > 0 and len(k1):
            bad = rng.random(len(k1)) < self.outliers
            w2, h2 = rec.size2
            k2[bad] = rng.uniform([0, 0], [w2 - 1, h2 - 1], (int(bad.sum()), 2))
        return Matches(k1, k2)


# --------------------------------------------------------------------------- learned (kornia, vismatch)
def _require(module: str, pip_name: str, what: str):
    try:
        return importlib.import_module(module)
    except ImportError:
        raise RubikError(f"the {what} matcher needs the `{pip_name}` package: pip install {pip_name}") from None


def _load_weights(model, weights, what: str, hint: str):
    import torch

    try:
        state = torch.load(weights, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise RubikError(f"{what}: weights file {weights} not found ({hint})") from None
    state = state.get("state_dict", state) if isinstance(state, dict) else state
    model.load_state_dict(state)
    return model


def _pretrained(build: Callable, what: str, hint: str):
    """Build a kornia model whose pretrained weights kornia downloads (or finds in the torch hub cache)."""
    try:
        return build()
    except RubikError:
        raise
    except Exception as e:  # no network / no cached checkpoint / corrupted download
        raise RubikError(f"{what}: could not load the pretrained weights ({type(e).__name__}: {e}). {hint}") from None


def _device(device):
    import torch

    return torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))


def _resize_for(image: np.ndarray, max_size: int | None, multiple: int):
    """Resize so the long side is <= max_size and both sides are multiples of `multiple`."""
    import cv2

    h, w = image.shape[:2]
    s = 1.0 if not max_size else min(1.0, max_size / max(h, w))
    nw, nh = max(multiple, int(w * s) // multiple * multiple), max(multiple, int(h * s) // multiple * multiple)
    out = image if (nw, nh) == (w, h) else cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA)
    return out, (w / nw, h / nh)


class KorniaLoFTR:
    """kornia LoFTR (detector-free). `model` may be any kornia.feature.LoFTR (e.g. randomly initialised)."""

    name = "loftr"
    HINT = (
        "Download on a connected machine (kornia caches it under ~/.cache/torch/hub/checkpoints) or pass "
        "--matcher-conf weights=/path/to/loftr_outdoor.ckpt"
    )

    def __init__(
        self,
        model=None,
        pretrained: str = "outdoor",
        weights: str | None = None,
        max_size: int | None = 1024,
        device: str | None = None,
    ):
        import torch

        KF = _require("kornia.feature", "kornia", "loftr")
        if model is None:
            if weights:
                model = _load_weights(KF.LoFTR(pretrained=None), weights, "loftr", self.HINT)
            else:
                model = _pretrained(lambda: KF.LoFTR(pretrained=pretrained), "loftr", self.HINT)
        self.device = _device(device)
        self.model = model.eval().to(self.device)
        self.max_size = max_size
        self._torch = torch

    def match(self, image1, image2) -> Matches:
        torch = self._torch
        ims, scales = [], []
        for im in (image1, image2):
            g, s = _resize_for(to_gray(im), self.max_size, 8)
            ims.append(torch.from_numpy(g).float()[None, None].to(self.device) / 255.0)
            scales.append(s)
        with torch.inference_mode():
            out = self.model({"image0": ims[0], "image1": ims[1]})
        k1 = scale_pixels(out["keypoints0"].double().cpu().numpy(), *scales[0])
        k2 = scale_pixels(out["keypoints1"].double().cpu().numpy(), *scales[1])
        return Matches(np.asarray(k1), np.asarray(k2), out["confidence"].double().cpu().numpy())


class KorniaDISK:
    """kornia DISK features, matched with LightGlue (`lightglue=True`, the paper's DISK+LightGlue)
    or with mutual nearest neighbours. Pass `disk=` / `lightglue=` modules to use custom
    (or randomly initialised) networks."""

    HINT = (
        "Download on a connected machine (kornia caches it under ~/.cache/torch/hub/checkpoints) or pass "
        "--matcher-conf disk_weights=PATH lightglue_weights=PATH"
    )

    def __init__(
        self,
        disk=None,
        lightglue=None,
        use_lightglue: bool = True,
        max_keypoints: int = 2048,
        disk_weights: str | None = None,
        lightglue_weights: str | None = None,
        max_size: int | None = 1024,
        device: str | None = None,
    ):
        import torch

        KF = _require("kornia.feature", "kornia", "disk")
        if disk is None:
            disk = (
                _load_weights(KF.DISK(), disk_weights, "disk", self.HINT)
                if disk_weights
                else _pretrained(lambda: KF.DISK.from_pretrained("depth"), "disk", self.HINT)
            )
        if use_lightglue and lightglue is None:
            lightglue = (
                _load_weights(KF.LightGlue(features=None, input_dim=128), lightglue_weights, "lightglue", self.HINT)
                if lightglue_weights
                else _pretrained(lambda: KF.LightGlue(features="disk"), "disk+lightglue", self.HINT)
            )
        self.name = "disk+lightglue" if use_lightglue else "disk"
        self.device = _device(device)
        self.disk = disk.eval().to(self.device)
        self.lightglue = None if not use_lightglue else lightglue.eval().to(self.device)
        self.n, self.max_size, self._torch, self._KF = int(max_keypoints), max_size, torch, KF

    def match(self, image1, image2) -> Matches:
        torch = self._torch
        feats, scales, sizes = [], [], []
        for im in (image1, image2):
            rgb, s = _resize_for(np.ascontiguousarray(im), self.max_size, 16)
            x = torch.from_numpy(rgb).float().permute(2, 0, 1)[None].to(self.device) / 255.0
            with torch.inference_mode():
                f = self.disk(x, n=self.n, pad_if_not_divisible=True)[0]
            feats.append(f)
            scales.append(s)
            sizes.append(rgb.shape[:2])
        f1, f2 = feats
        if len(f1.keypoints) == 0 or len(f2.keypoints) == 0:
            return Matches(np.zeros((0, 2)), np.zeros((0, 2)))
        with torch.inference_mode():
            if self.lightglue is not None:
                out = self.lightglue(
                    {
                        "image0": {
                            "keypoints": f1.keypoints[None],
                            "descriptors": f1.descriptors[None],
                            "image_size": torch.tensor([[sizes[0][1], sizes[0][0]]], device=self.device),
                        },
                        "image1": {
                            "keypoints": f2.keypoints[None],
                            "descriptors": f2.descriptors[None],
                            "image_size": torch.tensor([[sizes[1][1], sizes[1][0]]], device=self.device),
                        },
                    }
                )
                idx, scores = out["matches"][0], out["scores"][0]
            else:
                scores, idx = self._KF.match_mnn(f1.descriptors, f2.descriptors)
                scores = scores[:, 0]
        k1 = f1.keypoints[idx[:, 0]].double().cpu().numpy()
        k2 = f2.keypoints[idx[:, 1]].double().cpu().numpy()
        return Matches(
            np.asarray(scale_pixels(k1, *scales[0])),
            np.asarray(scale_pixels(k2, *scales[1])),
            scores.double().cpu().numpy(),
        )


class VismatchMatcher:
    """Any of vismatch's models (`vismatch:<model>`, e.g. `vismatch:superpoint-lightglue`).

    Full-resolution images go in; vismatch returns keypoints in the pixels of the
    tensors it was given, i.e. original-image pixels."""

    def __init__(self, model: str, device: str | None = None, **conf):
        vm = _require("vismatch", "vismatch", f"vismatch:{model}")
        import torch

        self._torch = torch
        self.name = f"vismatch:{model}"
        self.device = _device(device)
        try:
            self.matcher = vm.get_matcher(model, device=str(self.device), **conf)
        except Exception as e:
            raise RubikError(
                f"vismatch:{model}: could not build the matcher ({type(e).__name__}: {e}); vismatch "
                "downloads weights on first use: run once on a connected machine"
            ) from None

    def match(self, image1, image2) -> Matches:
        torch = self._torch
        t1, t2 = (
            torch.from_numpy(np.ascontiguousarray(im)).permute(2, 0, 1).float().to(self.device) / 255.0
            for im in (image1, image2)
        )
        out = self.matcher(t1, t2)
        return as_matches({"kpts1": out["matched_kpts0"], "kpts2": out["matched_kpts1"]}, self.name)


# --------------------------------------------------------------------------- registry
MATCHERS: dict[str, Callable[..., object]] = {
    "sift": SIFTMatcher,
    "orb": ORBMatcher,
    "oracle": OracleMatcher,
    "loftr": KorniaLoFTR,
    "disk+lightglue": lambda **c: KorniaDISK(use_lightglue=True, **c),
    "disk": lambda **c: KorniaDISK(use_lightglue=False, **c),
}


def register_matcher(name: str, factory: Callable[..., object] | None = None):
    """Register a matcher factory under `name` (usable as a decorator)."""

    def deco(f):
        MATCHERS[name] = f
        return f

    return deco(factory) if factory is not None else deco


class _FunctionMatcher:
    def __init__(self, fn, name):
        self.fn, self.name = fn, name

    def match(self, image1, image2):
        return self.fn(image1, image2)


def get_matcher(spec, **conf):
    """A matcher from a registered name, `vismatch:<model>`, `module:callable`, or an object.

    `module:callable` may name a class or factory (called with `**conf`, must return
    an object with `match`) or a plain function `(image1, image2) -> (kpts1, kpts2)`."""
    if not isinstance(spec, str):
        if callable(getattr(spec, "match", None)):
            return spec
        if callable(spec):
            return _FunctionMatcher(spec, getattr(spec, "__name__", "custom"))
        raise ValueError(f"method: expected a matcher name or an object with .match(), got {type(spec).__name__}")
    if spec in MATCHERS:
        return MATCHERS[spec](**conf)
    if spec.startswith("vismatch:"):
        return VismatchMatcher(spec.split(":", 1)[1], **conf)
    if ":" in spec:
        mod_name, attr = spec.split(":", 1)
        try:
            obj = getattr(importlib.import_module(mod_name), attr)
        except (ImportError, AttributeError) as e:
            raise RubikError(
                f"--method {spec}: cannot import {attr!r} from {mod_name!r} ({e}); the module must be "
                "importable (installed or on PYTHONPATH)"
            ) from None
        if inspect.isclass(obj) or (callable(obj) and _is_factory(obj)):
            m = obj(**conf)
            if not callable(getattr(m, "match", None)):
                raise RubikError(f"--method {spec}: {attr}(**conf) returned {type(m).__name__}, which has no .match()")
            if not getattr(m, "name", None):
                m.name = attr
            return m
        if conf:
            raise RubikError(f"--method {spec}: is a plain match function; it takes no --matcher-conf")
        return _FunctionMatcher(obj, attr)
    raise RubikError(
        f"--method {spec!r}: unknown matcher; built in: {', '.join(sorted(MATCHERS))}, "
        "vismatch:<model>, or module:callable for your own code"
    )


def _is_factory(fn) -> bool:
    """A callable taking no required positional arguments is a factory; (image1, image2) is a matcher."""
    try:
        params = [
            p
            for p in inspect.signature(fn).parameters.values()
            if p.default is p.empty and p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)
        ]
    except (TypeError, ValueError):
        return False
    return len(params) == 0
