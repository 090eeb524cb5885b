"""The release format: column names, Arrow types and HF `Features`, in one place.

Builder, loaders, evaluator and the dataset card all read this module, so the
format has one definition. Matrices are stored as nested lists (3×3 / 4×4
float64), label maps as lossless PNG (HF `Image`), depth as `.npy` bytes of a
float16 array (lossless at the 0.05 % level, readable with plain NumPy).

Two depth configs may be present: `depth`, the maps at the working resolution that the
labels were computed from, and `eval_depth` (optional), the evaluator's depth at the
maps' native resolution (what the authors' protocol samples for the metric scale),
float16 or float32. Both have the same columns; `rubik eval` prefers `eval_depth`.
"""
from __future__ import annotations

import hashlib
import io
import math
from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

RELEASE_FORMAT_VERSION = "1.1"          # 1.1: per-pair box stability columns (issue 18)
SUPPORTED_FORMAT_VERSIONS = ("1.0", "1.1")

PAIRS_CONFIG = "pairs"
IMAGES_CONFIG = "images"
DEPTH_CONFIG = "depth"
EVAL_DEPTH_CONFIG = "eval_depth"
DEPTH_DTYPES = ("float16", "float32")  # how a depth config may store its maps
MANIFEST_FILE = "manifest.json"
BOXES_FILE = "boxes.json"
CARD_FILE = "README.md"

MAT3 = pa.list_(pa.list_(pa.float64()))
MAT4 = pa.list_(pa.list_(pa.float64()))
IMAGE_STRUCT = pa.struct([("bytes", pa.binary()), ("path", pa.string())])


@dataclass(frozen=True)
class Column:
    name: str
    arrow: pa.DataType
    hf: object  # the `datasets` feature spec as a YAML-able dict/str, see `hf_features`
    doc: str
    since: str = "1.0"  # the release format that added it; readers give older releases nulls


def _m(n):
    return {"array2_d": {"shape": [n, n], "dtype": "float64"}}


PAIR_COLUMNS: tuple[Column, ...] = (
    Column("pair_id", pa.string(), "string", "stable id: first 16 hex of sha1('image1|image2')"),
    Column("split", pa.string(), "string", "nuScenes split the scene belongs to (test/train/val/custom)"),
    Column("scene", pa.string(), "string", "nuScenes scene name"),
    Column("image1", pa.string(), "string", "image 1, path relative to the nuScenes root"),
    Column("image2", pa.string(), "string", "image 2, path relative to the nuScenes root"),
    Column("channel1", pa.string(), "string", "camera channel of image 1 (CAM_FRONT, ...)"),
    Column("channel2", pa.string(), "string", "camera channel of image 2"),
    Column("timestamp1", pa.int64(), "int64", "capture time of image 1, microseconds (nuScenes)"),
    Column("timestamp2", pa.int64(), "int64", "capture time of image 2, microseconds"),
    Column("width1", pa.int32(), "int32", "width of image 1 in pixels (original resolution)"),
    Column("height1", pa.int32(), "int32", "height of image 1 in pixels"),
    Column("width2", pa.int32(), "int32", "width of image 2 in pixels"),
    Column("height2", pa.int32(), "int32", "height of image 2 in pixels"),
    Column("K1", MAT3, _m(3), "3×3 pinhole intrinsics of image 1 at its original resolution, pixel centre (0,0)"),
    Column("K2", MAT3, _m(3), "3×3 pinhole intrinsics of image 2"),
    Column("cam1_from_world", MAT4, _m(4), "4×4 metric pose of camera 1, x_cam = R x_world + t"),
    Column("cam2_from_world", MAT4, _m(4), "4×4 metric pose of camera 2"),
    Column("cam2_from_cam1", MAT4, _m(4), "4×4 relative pose T2·inv(T1): x2 = R x1 + t, metres"),
    Column("overlap_pct", pa.float64(), "float64", "overlap ω in percent (SPEC §3); null if not computed"),
    Column("scale_ratio", pa.float64(), "float64", "scale ratio δ ≥ 1 (median over co-visible pixels)"),
    Column("viewpoint_deg", pa.float64(), "float64", "viewpoint angle θ in degrees (median over co-visible pixels)"),
    Column("overlap_bin", pa.int32(), "int32", "overlap bin 0..4 ([5,20) .. [80,100]); null outside"),
    Column("scale_bin", pa.int32(), "int32", "scale bin 0..3 ([1,1.5) .. [4,6]); null outside"),
    Column("angle_bin", pa.int32(), "int32", "angle bin 0..3 ([0,30) .. [120,180]); null outside"),
    Column("box", pa.int32(), "int32", "difficulty box = the paper's level number 1..33"),
    Column(
        "covis1",
        IMAGE_STRUCT,
        "image",
        "co-visibility labels of image 1 (uint8 PNG: 0 outside, 1 occluded, 2 co-visible, 3 no depth)",
    ),
    Column("covis2", IMAGE_STRUCT, "image", "co-visibility labels of image 2"),
    Column("label_width", pa.int32(), "int32", "width of the label maps (working resolution)"),
    Column("label_height", pa.int32(), "int32", "height of the label maps"),
    Column("box_stability", pa.float64(), "float64", "fraction of perturbed draws (pose and depth error model, "
           "manifest `stability`) that keep the pair in its box; null if not computed", "1.1"),
    Column("overlap_pct_std", pa.float64(), "float64", "standard deviation of overlap_pct over the draws", "1.1"),
    Column("scale_ratio_std", pa.float64(), "float64", "standard deviation of scale_ratio over the draws", "1.1"),
    Column("viewpoint_deg_std", pa.float64(), "float64", "standard deviation of viewpoint_deg over the draws",
           "1.1"),
)

IMAGE_COLUMNS: tuple[Column, ...] = (
    Column("image", pa.string(), "string", "image path relative to the nuScenes root"),
    Column("scene", pa.string(), "string", "scene name"),
    Column("channel", pa.string(), "string", "camera channel"),
    Column("timestamp", pa.int64(), "int64", "capture time, microseconds"),
    Column("width", pa.int32(), "int32", "width in pixels"),
    Column("height", pa.int32(), "int32", "height in pixels"),
    Column("K", MAT3, _m(3), "3×3 intrinsics at the original resolution"),
    Column("cam_from_world", MAT4, _m(4), "4×4 lifted metric 6-DoF pose"),
    Column("lift_residual_m", pa.float64(), "float64", "planar residual of the Sim(3) fit, metres"),
)

DEPTH_COLUMNS: tuple[Column, ...] = (
    Column("image", pa.string(), "string", "image path relative to the nuScenes root"),
    Column("depth", pa.binary(), "binary", ".npy bytes of a float16 H×W z-depth map in metres, 0 = unknown"),
    Column("depth_width", pa.int32(), "int32", "width of the depth map"),
    Column("depth_height", pa.int32(), "int32", "height of the depth map"),
    Column("K_depth", MAT3, _m(3), "intrinsics rescaled to the depth map (SPEC §1)"),
    Column("provider", pa.string(), "string", "depth provider and its configuration key"),
)

EVAL_DEPTH_COLUMNS: tuple[Column, ...] = (
    Column("image", pa.string(), "string", "image path relative to the nuScenes root"),
    Column("depth", pa.binary(), "binary",
           ".npy bytes of a float16 or float32 H×W z-depth map in metres at its native resolution, 0 = unknown"),
    Column("depth_width", pa.int32(), "int32", "width of the depth map"),
    Column("depth_height", pa.int32(), "int32", "height of the depth map"),
    Column("K_depth", MAT3, _m(3), "intrinsics rescaled to the depth map (SPEC §1)"),
    Column("provider", pa.string(), "string", "depth source and its configuration key"),
)

CONFIG_COLUMNS = {PAIRS_CONFIG: PAIR_COLUMNS, IMAGES_CONFIG: IMAGE_COLUMNS, DEPTH_CONFIG: DEPTH_COLUMNS,
                  EVAL_DEPTH_CONFIG: EVAL_DEPTH_COLUMNS}
DEPTH_CONFIGS = (DEPTH_CONFIG, EVAL_DEPTH_CONFIG)


def arrow_schema(config: str = PAIRS_CONFIG) -> pa.Schema:
    return pa.schema([pa.field(c.name, c.arrow) for c in CONFIG_COLUMNS[config]])


def added_after(format_version: str, config: str = PAIRS_CONFIG) -> set[str]:
    """Columns of `config` that a release of `format_version` does not have."""
    v = tuple(int(x) for x in str(format_version).split("."))
    return {c.name for c in CONFIG_COLUMNS[config] if tuple(int(x) for x in c.since.split(".")) > v}


def conform(table: pa.Table, config: str = PAIRS_CONFIG, columns=None) -> pa.Table:
    """`table` with the columns of the current format (or `columns`) in order: a column an
    older release lacks (see `Column.since`) comes back as nulls; the rest are cast."""
    target = arrow_schema(config)
    names = list(target.names if columns is None else columns)
    cols = [table.column(n) if n in table.column_names else pa.nulls(table.num_rows, target.field(n).type)
            for n in names]
    return pa.table(cols, schema=pa.schema([target.field(n) for n in names])) if names else table.select([])


def hf_features_yaml(config: str = PAIRS_CONFIG) -> list[dict]:
    """`dataset_info.features` entries for the card's YAML front matter."""
    return [{"name": c.name, "dtype": c.hf} for c in CONFIG_COLUMNS[config]]


def hf_features(config: str = PAIRS_CONFIG):
    """The same columns as a `datasets.Features` object."""
    import datasets

    return datasets.Features.from_dict(
        {
            c.name: (
                {"_type": "Image"}
                if c.hf == "image"
                else {"_type": "Array2D", "shape": tuple(c.hf["array2_d"]["shape"]), "dtype": "float64"}
                if isinstance(c.hf, dict)
                else {"_type": "Value", "dtype": c.hf}
            )
            for c in CONFIG_COLUMNS[config]
        }
    )


def sha256_file(path, chunk: int = 1 << 20) -> str:
    """Checksum of a release file as listed in manifest.json (written by the builder,
    checked by `rubik verify`)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def make_pair_id(image1: str, image2: str) -> str:
    """Stable pair id from the two image paths (order matters)."""
    return hashlib.sha1(f"{image1}|{image2}".encode()).hexdigest()[:16]


def encode_labels_png(labels: np.ndarray) -> dict:
    """uint8 H×W label map -> HF Image struct value (lossless PNG)."""
    from PIL import Image

    labels = np.asarray(labels)
    if labels.dtype != np.uint8 or labels.ndim != 2:
        raise ValueError(f"label map must be a 2-D uint8 array, got {labels.dtype} {labels.shape}")
    buf = io.BytesIO()
    Image.fromarray(labels, mode="L").save(buf, format="PNG", optimize=False, compress_level=6)
    return {"bytes": buf.getvalue(), "path": None}


def decode_labels_png(value) -> np.ndarray:
    """HF Image struct value, PNG bytes or a PIL image -> uint8 H×W array."""
    if isinstance(value, dict):
        value = value["bytes"]
    if isinstance(value, (bytes, bytearray, memoryview)):
        import cv2  # ~10× less per-call overhead than PIL on small label maps (data loaders)

        labels = cv2.imdecode(np.frombuffer(value, np.uint8), cv2.IMREAD_UNCHANGED)
        if labels is None or labels.ndim != 2 or labels.dtype != np.uint8:
            raise ValueError("label map is not a single-channel 8-bit PNG")
        return labels
    return np.asarray(value, dtype=np.uint8)


# Depth on disk (release and builder cache alike): float16 metres, 0 = unknown; in memory:
# float32 with NaN = unknown. These four functions are the only place either is spelled out.
def depth_to_float16(depth: np.ndarray) -> np.ndarray:
    """float H×W metres (invalid: <=0 / nan / inf, or beyond float16's 65 504 m) -> float16, 0 = unknown."""
    d = np.asarray(depth, dtype=np.float32)
    with np.errstate(over="ignore", invalid="ignore"):
        d16 = np.where(np.isfinite(d) & (d > 0), d, 0.0).astype(np.float16)
    d16[~np.isfinite(d16)] = 0
    return d16


def depth_from_float16(d16: np.ndarray) -> np.ndarray:
    """Stored depth (0, negative or non-finite = unknown) -> float32, NaN = unknown."""
    d = np.asarray(d16).astype(np.float32)
    d[~(d > 0) | ~np.isfinite(d)] = np.nan
    return d


def depth_to_stored(depth: np.ndarray, dtype: str = "float16") -> np.ndarray:
    """float H×W metres -> the stored array: float16 (`depth_to_float16`) or float32, 0 = unknown."""
    if dtype == "float16":
        return depth_to_float16(depth)
    if dtype != "float32":
        raise ValueError(f"depth dtype: expected one of {DEPTH_DTYPES}, got {dtype!r}")
    d = np.asarray(depth, dtype=np.float32)
    return np.where(np.isfinite(d) & (d > 0), d, np.float32(0))


def encode_depth(depth: np.ndarray, dtype: str = "float16") -> bytes:
    """float H×W metres -> the release's `.npy` bytes (float16 unless `dtype`), 0 = unknown."""
    buf = io.BytesIO()
    np.save(buf, depth_to_stored(depth, dtype), allow_pickle=False)
    return buf.getvalue()


def decode_depth(blob: bytes) -> np.ndarray:
    """.npy bytes (float16 or float32) -> float32 H×W, NaN where unknown."""
    return depth_from_float16(np.load(io.BytesIO(blob), allow_pickle=False))


def matrices_from_arrow(col) -> np.ndarray:
    """A list<list<float64>> (or fixed-size list) Arrow column of square matrices -> (N, n, n)
    float64, NaN for null rows; vectorised (no per-row Python)."""
    col = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    if isinstance(col.type, pa.ExtensionType):
        col = col.storage
    n_rows = len(col)
    if n_rows == 0:
        return np.zeros((0, 0, 0))
    valid = col.is_valid().to_numpy(zero_copy_only=False)
    if not valid.any():
        return np.full((n_rows, 0, 0), np.nan)
    inner = pc.list_flatten(col)
    if pa.types.is_list(inner.type) or pa.types.is_large_list(inner.type) or pa.types.is_fixed_size_list(inner.type):
        values = pc.list_flatten(inner)
    else:
        values = inner
    values = values.to_numpy(zero_copy_only=False).astype(np.float64)
    n = int(round(math.sqrt(values.size / int(valid.sum()))))
    if n * n * int(valid.sum()) != values.size:
        raise ValueError(
            f"matrix column: expected square matrices in every row, got {values.size} values "
            f"for {int(valid.sum())} rows"
        )
    out = np.full((n_rows, n, n), np.nan)
    out[valid] = values.reshape(-1, n, n)
    return out
