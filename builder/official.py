"""The authors' benchmark file (`rubik.json`, https://github.com/thibautloiseau/RUBIK): its format
only, parsed and written here; `import_official.py` (a release from it) and
`loaders/export_official.py` (it from a release) are the drivers.

    {box: {scene: {"('img1.jpg', 'img2.jpg')": {"K1": 3×3, "K2": 3×3, "rel_pose": 4×4 or 3×4}}}}

Keys of the third level are the Python repr of a tuple of two image file names; images
live under `sweeps/<CHANNEL>/<name>` of the nuScenes root, the channel being the second
`__`-separated field of the name (the third is the timestamp in µs). `rel_pose` is
`cam2_from_cam1` (x2 = R x1 + t, metres, SPEC §1); the authors' code reads only its
`[:3, :3]` and `[:3, 3]`, so 3×4 matrices are accepted too.

Box keys: the authors' code never parses them, so their form cannot be assumed.
`box_keys` reads every form we know of and says which one it used (`BoxKeys.form`):
box ids (1-based = the paper's level numbers, or 0-based; a prefix such as `box_` is
allowed), (overlap_bin, scale_bin, angle_bin) triples with the overlap bins numbered in
either direction, or names made of the three bin ranges (`"60-80_1.0-1.5_0-30"`); any
other numbering goes through an explicit map (`read_box_map`, `--box-map FILE`).

Parsing is vectorised: the matrices of all pairs are checked in a few NumPy calls (16.5 k
pairs parse in about a second, `benchmarks/bench_official.py`); per-pair work is only
needed to name the pair that fails a check.
"""
from __future__ import annotations

import ast
import json
import re
from dataclasses import dataclass, field
from itertools import chain
from pathlib import Path

import numpy as np

from rubik_dataset.boxes import BIN_EDGES, CRITERIA, n_bins
from rubik_dataset.errors import InputDataError

SOURCE_DIRS = ("sweeps", "samples")  # the authors' images are sweeps; keyframes live in samples/
ROTATION_TOL = 1e-3   # max |RᵀR − I| of a rel_pose rotation (values printed with 4+ decimals pass)


# --------------------------------------------------------------------------- the parsed file
@dataclass
class OfficialPairs:
    """The pairs of a file, in file order, as columns (N pairs)."""

    box_key: list[str]
    scene: list[str]
    key: list[str]
    name1: list[str]
    name2: list[str]
    K1: np.ndarray         # (N, 3, 3) float64
    K2: np.ndarray         # (N, 3, 3)
    rel_pose: np.ndarray   # (N, 4, 4) float64 (3×4 inputs completed with [0, 0, 0, 1])
    n_3x4: int = 0         # how many rel_pose were given as 3×4
    source: str = "rubik.json"

    def __len__(self) -> int:
        return len(self.key)

    def where(self, i: int) -> str:
        return f"{self.source}: box {self.box_key[i]!r} / scene {self.scene[i]!r} / pair {self.key[i]!r}"


# --------------------------------------------------------------------------- reading
def _no_duplicates(pairs):
    out = dict(pairs)
    if len(out) != len(pairs):
        seen, dup = set(), []
        for k, _ in pairs:
            if k in seen:
                dup.append(k)
            seen.add(k)
        raise InputDataError(f"duplicate key(s) {sorted(set(dup))[:3]} in one JSON object: the file is ambiguous")
    return out


def _n_keys(data) -> int:
    """Keys of the parsed file's objects: boxes, scenes, pairs and the entries' fields."""
    n = len(data) if isinstance(data, dict) else 0
    for scenes in (data.values() if isinstance(data, dict) else ()):
        if isinstance(scenes, dict):
            n += len(scenes)
            for pairs in scenes.values():
                if isinstance(pairs, dict):
                    n += len(pairs) + sum(len(e) for e in pairs.values() if isinstance(e, dict))
    return n


def read_official(json_path) -> dict:
    """The file as nested dicts. A key repeated inside one object (JSON lets it through, Python
    keeps the last) is an error: the `":` of the text (one per key in this format) are counted
    against the parsed keys, and a file where they differ is parsed again key by key to name
    the duplicates (a key containing `":` takes that slower path too)."""
    path = Path(json_path)
    try:
        text = path.read_text()
        data = json.loads(text)
        if text.count('":') != _n_keys(data):
            json.loads(text, object_pairs_hook=_no_duplicates)
        return data
    except FileNotFoundError:
        raise InputDataError(f"{path} not found: pass the authors' rubik.json") from None
    except json.JSONDecodeError as e:
        raise InputDataError(f"{path}: not valid JSON ({e})") from None
    except InputDataError as e:
        raise InputDataError(f"{path}: {e}") from None


# "('a.jpg', 'b.jpg')" with plain names: the repr Python writes for a tuple of two str
_KEY = re.compile(r"""\(\s*(['"])([^'"\\]+)\1\s*,\s*(['"])([^'"\\]+)\3\s*,?\s*\)""")


def parse_pair_key(key: str, where: str) -> tuple[str, str]:
    """"('a.jpg', 'b.jpg')" -> ("a.jpg", "b.jpg"). Literal parsing only (never eval)."""
    m = _KEY.fullmatch(key)
    if m is not None:
        return m.group(2), m.group(4)
    try:
        value = ast.literal_eval(key)
    except (ValueError, SyntaxError, TypeError, MemoryError, RecursionError):
        value = None
    if not (isinstance(value, tuple) and len(value) == 2 and all(isinstance(v, str) and v for v in value)):
        raise InputDataError(f"{where}: key {key!r} is not a pair of image names; expected the repr of a "
                             "2-tuple like \"('n008-...__CAM_FRONT__1533151603512404.jpg', '...jpg')\"")
    return value


def channel_of(name: str, where: str) -> str:
    parts = Path(name).name.split("__")
    if len(parts) < 3 or not parts[1]:
        raise InputDataError(
            f"{where}: image name {name!r} does not follow nuScenes' <log>__<CHANNEL>__<timestamp>.jpg"
        )
    return parts[1]


def timestamp_of(name: str) -> int | None:
    stem = Path(name).stem.split("__")
    return int(stem[2]) if len(stem) >= 3 and stem[2].isdigit() else None


def _matrix(value, shapes: tuple[tuple[int, int], ...], what: str, where: str) -> np.ndarray:
    try:
        m = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        m = None
    if m is None or m.shape not in shapes:
        want = " or ".join(f"{a}×{b}" for a, b in shapes)
        got = "non-numeric or ragged data" if m is None else f"shape {'×'.join(map(str, m.shape)) or 'scalar'}"
        raise InputDataError(f"{where}: {what} must be a {want} matrix (nested lists), got {got}")
    return m


def _stack(values: list, shapes, what: str, where) -> np.ndarray:
    """All matrices of one field as one (N, r, c) array (rel_pose: 3×4 rows completed later); a
    ragged or malformed one is found and named."""
    rows = {len(m) if isinstance(m, list) else -1 for m in values}
    for r, c in shapes:
        if rows == {r} and all(isinstance(row, list) and len(row) == c for m in values for row in m):
            try:  # ~2× faster than np.asarray on nested lists
                flat = chain.from_iterable(chain.from_iterable(values))
                return np.fromiter(flat, np.float64, count=len(values) * r * c).reshape(len(values), r, c)
            except (TypeError, ValueError):
                break
    for i, v in enumerate(values):  # slow path: name the culprit, or mixed valid shapes (3×4 and 4×4)
        _matrix(v, shapes, what, where(i))
    return [np.asarray(v, dtype=np.float64) for v in values]


def _first_bad(mask: np.ndarray) -> int | None:
    idx = np.flatnonzero(mask)
    return int(idx[0]) if idx.size else None


def _check_intrinsics(K: np.ndarray, what: str, where) -> None:
    bad = ~np.isfinite(K).all((1, 2))
    if (i := _first_bad(bad)) is not None:
        raise InputDataError(f"{where(i)}: {what}: intrinsics contain non-finite values")
    bad = (K[:, 0, 0] <= 0) | (K[:, 1, 1] <= 0)
    if (i := _first_bad(bad)) is not None:
        raise InputDataError(f"{where(i)}: {what}: focal lengths must be positive, got fx={K[i, 0, 0]:g}, "
                             f"fy={K[i, 1, 1]:g}")
    bad = np.abs(K[:, 2] - [0.0, 0.0, 1.0]).max(1) > 1e-9
    if (i := _first_bad(bad)) is not None:
        raise InputDataError(f"{where(i)}: {what}: last row must be [0, 0, 1], got {K[i, 2].tolist()}")


def check_poses(T: np.ndarray, where, tol: float = ROTATION_TOL) -> None:
    """(N, 4, 4) relative poses: finite, a rotation (orthonormal within `tol`, det +1), last row [0, 0, 0, 1]."""
    bad = ~np.isfinite(T).all((1, 2))
    if (i := _first_bad(bad)) is not None:
        raise InputDataError(f"{where(i)}: rel_pose contains non-finite values")
    R = T[:, :3, :3]
    err = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max((1, 2))
    det = np.linalg.det(R)
    bad = (err > tol) | (det <= 0)
    if (i := _first_bad(bad)) is not None:
        raise InputDataError(f"{where(i)}: rel_pose: rotation part is not orthonormal with det +1 (max |RᵀR−I| = "
                             f"{err[i]:.2e}, det = {det[i]:.3g}; tolerance {tol:g}): expected cam2_from_cam1 = "
                             "[R | t] with a rotation R")
    bad = np.abs(T[:, 3] - [0.0, 0.0, 0.0, 1.0]).max(1) > tol
    if (i := _first_bad(bad)) is not None:
        raise InputDataError(f"{where(i)}: rel_pose: last row must be [0, 0, 0, 1], got {T[i, 3].tolist()}")


def parse_official(data, source: str = "rubik.json", rotation_tol: float = ROTATION_TOL) -> OfficialPairs:
    """Validate the nesting and every entry; returns the pairs in file order."""
    if not isinstance(data, dict) or not data:
        raise InputDataError(
            f"{source}: expected a non-empty JSON object {{box: {{scene: {{pair: entry}}}}}}, got {type(data).__name__}"
        )
    box_key, scene_l, key_l, n1, n2, k1, k2, rp = [], [], [], [], [], [], [], []
    for bkey, scenes in data.items():
        if not isinstance(scenes, dict):
            raise InputDataError(
                f"{source}: box {bkey!r} must map scene names to pairs (wrong nesting: "
                f"got a {type(scenes).__name__}); expected {{box: {{scene: {{pair: entry}}}}}}"
            )
        for scene, pairs in scenes.items():
            if not isinstance(pairs, dict):
                raise InputDataError(
                    f"{source}: box {bkey!r} / scene {scene!r} must map pair keys to entries "
                    f"(wrong nesting: got a {type(pairs).__name__})"
                )
            for key, entry in pairs.items():
                if not isinstance(entry, dict) or "K1" not in entry or "K2" not in entry or "rel_pose" not in entry:
                    got = sorted(entry) if isinstance(entry, dict) else type(entry).__name__
                    raise InputDataError(f"{source}: box {bkey!r} / scene {scene!r} / pair {key!r}: expected an "
                                         f"object with K1, K2, rel_pose (wrong nesting?), got {got}")
                box_key.append(str(bkey))
                scene_l.append(str(scene))
                key_l.append(key)
                k1.append(entry["K1"])
                k2.append(entry["K2"])
                rp.append(entry["rel_pose"])
    out = OfficialPairs(box_key, scene_l, key_l, [], [], np.zeros((0, 3, 3)), np.zeros((0, 3, 3)),
                        np.zeros((0, 4, 4)), source=source)
    match = _KEY.fullmatch
    for i, key in enumerate(key_l):
        m = match(key)
        a, b = (m.group(2), m.group(4)) if m is not None else parse_pair_key(key, out.where(i))
        n1.append(a)
        n2.append(b)
    out.name1, out.name2 = n1, n2
    for names in (n1, n2):
        for i, n in enumerate(names):
            parts = n.rsplit("/", 1)[-1].split("__")
            if len(parts) < 3 or not parts[1]:
                channel_of(n, out.where(i))
    out.K1 = _stack(k1, ((3, 3),), "K1", out.where)
    out.K2 = _stack(k2, ((3, 3),), "K2", out.where)
    T = _stack(rp, ((4, 4), (3, 4)), "rel_pose", out.where)
    if isinstance(T, list):  # mixed 3×4 / 4×4
        T4 = np.tile(np.eye(4), (len(T), 1, 1))
        for i, m in enumerate(T):
            T4[i, : m.shape[0]] = m
        out.n_3x4 = sum(m.shape[0] == 3 for m in T)
        T = T4
    elif T.shape[1] == 3:
        T = np.concatenate([T, np.broadcast_to([[[0.0, 0.0, 0.0, 1.0]]], (len(T), 1, 4))], 1)
        out.n_3x4 = len(T)
    out.rel_pose = T if len(T) else np.zeros((0, 4, 4))
    for K, what in ((out.K1, "K1"), (out.K2, "K2")):
        _check_intrinsics(K, what, out.where)
    check_poses(out.rel_pose, out.where, rotation_tol)
    return out


# --------------------------------------------------------------------------- box keys
@dataclass(frozen=True)
class BoxKeys:
    """How the file's box keys were read: key -> box id of the box set, and in what form."""

    ids: dict[str, int]
    form: str                       # what the keys were read as, in words (printed by the import)
    notes: tuple[str, ...] = field(default=())  # ambiguities resolved by a default, stated

    def describe(self, boxes, counts: dict[str, int] | None = None) -> list[str]:
        """One line per key: key -> box (its bin ranges) [, n pairs]."""
        by_id = {b.id: b for b in boxes}
        lines = []
        for key, bid in self.ids.items():
            b = by_id[bid]
            (o0, o1), (s0, s1), (a0, a1) = b.overlap_range, b.scale_range, b.angle_range
            n = f": {counts[key]} pairs" if counts is not None else ""
            lines.append(f"  {key!r:>24} -> box {bid:>2} (overlap {o0:g}-{o1:g} %, scale {s0:.1f}-{s1:.1f}, "
                         f"angle {a0:g}-{a1:g}°){n}")
        return lines


_INT = re.compile(r"\d+")
_RANGE = re.compile(r"(\d+(?:\.\d+)?)\s*(?:-|–|to|_to_)\s*(\d+(?:\.\d+)?)")


def _range_bin(lo: float, hi: float):
    """(criterion, bin) whose bin is exactly [lo, hi], or None. The three criteria's bin ranges are
    all distinct (SPEC §4), so a range names its criterion."""
    for crit in CRITERIA:
        e = BIN_EDGES[crit]
        for i in range(len(e) - 1):
            if abs(lo - e[i]) < 1e-9 and abs(hi - e[i + 1]) < 1e-9:
                return crit, i
    return None


def _as_ranges(key: str):
    found = _RANGE.findall(key)
    if len(found) != 3:
        return None
    got = {}
    for lo, hi in found:
        r = _range_bin(float(lo), float(hi))
        if r is None or r[0] in got:
            return None
        got[r[0]] = r[1]
    return tuple(got[c] for c in CRITERIA) if len(got) == 3 else None


def _resolve(keys, lookup) -> dict[str, int] | None:
    """key -> id with `lookup(key)`, or None when it cannot place every key."""
    out = {k: lookup(k) for k in keys}
    return None if any(v is None for v in out.values()) else out


def box_keys(keys, boxes, box_map: dict | None = None) -> BoxKeys:
    """Read the file's box keys as boxes of `boxes` (see the module docstring for the forms).

    Tried in this order, the first form that reads *every* key wins: an explicit `box_map`;
    bin-range names; bin triples (overlap bins ascending, SPEC §4, or descending, the paper's
    table order: the order under which every key is a box of the set; ascending when both
    are); box ids (one integer per key: 0-based when a key is 0, else 1-based). A key no
    form reads, or two keys naming one box, is an error that says how to write a map."""
    keys = list(dict.fromkeys(str(k) for k in keys))
    boxes = tuple(boxes)
    by_id = {b.id: b for b in boxes}
    by_bins = {b.bins: b.id for b in boxes}
    n_over = n_bins("overlap_pct")
    notes: list[str] = []
    result = None
    if box_map is not None:
        missing = [k for k in keys if k not in box_map]
        if missing:
            raise InputDataError(f"--box-map: no entry for box key(s) {missing[:5]} of the file "
                                 f"({len(missing)} missing); the map must name every key")
        result = ({k: box_map[k] for k in keys}, "an explicit map (--box-map)")
    if result is None:
        got = _resolve(keys, lambda k: by_bins.get(_as_ranges(k)))
        if got is not None:
            result = (got, "bin-range names (overlap %, scale ratio, angle °; any order)")
    if result is None:
        def triple(k, flip):
            nums = [int(x) for x in _INT.findall(k)]
            if len(nums) != 3:
                return None
            o, s, a = nums
            return by_bins.get((n_over - 1 - o if flip else o, s, a))

        asc = _resolve(keys, lambda k: triple(k, False))
        desc = _resolve(keys, lambda k: triple(k, True))
        if asc is not None:
            result = (asc, "(overlap_bin, scale_bin, angle_bin) triples, overlap bins ascending (0 = 5-20 %, SPEC §4)")
            if desc is not None and desc != asc:
                notes.append("the keys are valid boxes with the overlap bins numbered either way: ascending "
                             "(0 = 5-20 %) assumed; pass --box-map (or --depth, which checks it) if the file "
                             "numbers them from 80-100 %")
        elif desc is not None:
            result = (desc, "(overlap_bin, scale_bin, angle_bin) triples, overlap bins descending "
                            "(0 = 80-100 %, the paper's table order)")
    if result is None:
        nums = {k: [int(x) for x in _INT.findall(k)] for k in keys}
        if all(len(v) == 1 for v in nums.values()):
            zero = min(v[0] for v in nums.values()) == 0
            ids = {k: v[0] + 1 if zero else v[0] for k, v in nums.items()}
            if all(i in by_id for i in ids.values()):
                result = (ids, "box ids, " + ("0-based (key 0 = box 1, the easiest level)" if zero else
                                              "1-based (the paper's level numbers, 1 = easiest)"))
                if not zero and all(i + 1 in by_id for i in ids.values()):
                    notes.append("no key is 0 and none is the last id, so 1-based and 0-based ids both fit: "
                                 "1-based assumed")
            else:
                bad = sorted(k for k, i in ids.items() if i not in by_id)
                raise InputDataError(f"box key(s) {bad[:5]}: read as {'0' if zero else '1'}-based box ids, box "
                                     f"{ids[bad[0]]} is not in the box set (ids {min(by_id)}..{max(by_id)}); pass "
                                     "--boxes with a boxes.json that defines it, or --box-map")
    if result is None:
        raise InputDataError(
            f"box keys {keys[:6]}{' …' if len(keys) > 6 else ''}: not one of the forms read here (box ids such as "
            "'7' or 'box_7', bin triples such as '(3, 0, 0)', bin-range names such as '60-80_1.0-1.5_0-30') for "
            f"the box set (ids {min(by_id)}..{max(by_id)}). Pass --box-map FILE, a JSON object mapping every key "
            "of the file to a box id or an [overlap_bin, scale_bin, angle_bin] triple, e.g. "
            '{"hard": 33, "easy": [3, 0, 0]}')
    ids, form = result
    inverse: dict[int, list[str]] = {}
    for k, bid in ids.items():
        if bid not in by_id:
            raise InputDataError(f"box key {k!r}: box {bid} is not in the box set (ids {sorted(by_id)}); "
                                 "pass --boxes with a boxes.json that defines it")
        inverse.setdefault(bid, []).append(k)
    dup = {bid: ks for bid, ks in inverse.items() if len(ks) > 1}
    if dup:
        bid, ks = next(iter(dup.items()))
        raise InputDataError(f"box keys {ks} name the same box {bid} (read as {form}); pass --box-map to say "
                             "which box each key is")
    return BoxKeys(ids, form, tuple(notes))


def read_box_map(path, boxes) -> dict[str, int]:
    """`--box-map FILE`: a JSON object {file key: box id | [overlap_bin, scale_bin, angle_bin]}."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputDataError(f"--box-map {path} not found") from None
    except (OSError, json.JSONDecodeError) as e:
        raise InputDataError(f"--box-map {path}: not a readable JSON object ({e})") from None
    if not isinstance(data, dict):
        raise InputDataError(f"--box-map {path}: expected a JSON object {{file key: box id or [o, s, a]}}")
    by_bins = {b.bins: b.id for b in boxes}
    out = {}
    for k, v in data.items():
        if isinstance(v, bool):
            v = None
        if isinstance(v, int):
            out[str(k)] = v
        elif isinstance(v, list) and len(v) == 3 and all(isinstance(x, int) for x in v) and tuple(v) in by_bins:
            out[str(k)] = by_bins[tuple(v)]
        else:
            raise InputDataError(f"--box-map {path}: key {k!r} maps to {v!r}; expected a box id or the "
                                 "[overlap_bin, scale_bin, angle_bin] triple of a box of the box set")
    return out


# --------------------------------------------------------------------------- writing
def to_official(rows) -> dict:
    """Rows (box key, scene, name1, name2, K1, K2, rel_pose) -> the authors' nested dict."""
    out: dict = {}
    for box_key, scene, name1, name2, K1, K2, T in rows:
        entry = {"K1": np.asarray(K1).tolist(), "K2": np.asarray(K2).tolist(), "rel_pose": np.asarray(T).tolist()}
        out.setdefault(str(box_key), {}).setdefault(scene, {})[str((name1, name2))] = entry
    return out


def dumps(data: dict, indent: int | None = None) -> str:
    return json.dumps(data, indent=indent)
