"""Verify a release: format version, sha256 checksums, schema, pair counts per box.

    rubik verify releases/rubik-synth            # everything, exit 1 on a failure
    rubik verify releases/rubik-synth --quick    # no checksums (version, files, schema, counts)

The loaders (`load_rubik`, `RubikPairs`) call `ensure_release` first and refuse a
release whose format version they do not support or whose files fail verification.
Hashing a large release takes a while, so a successful full verification is cached:
the cache stores the size and mtime of every file and the list of every data file on
disk; while those are unchanged a re-load only stats the files (a data file added after
the verification, e.g. a stray shard copied into data/pairs/, fails the gate). Choose the
level with `verify=` ("full", "quick",
"off") or the `RUBIK_VERIFY` environment variable; the cache lives in
`$RUBIK_CACHE_DIR` (default `~/.cache/rubik_dataset`).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from rubik_dataset.caching import write_text_atomic
from rubik_dataset.errors import ConfigError, ReleaseError
from rubik_dataset.schema import (
    BOXES_FILE,
    CONFIG_COLUMNS,
    MANIFEST_FILE,
    PAIRS_CONFIG,
    SUPPORTED_FORMAT_VERSIONS,
    added_after,
    arrow_schema,
    make_pair_id,
    sha256_file,
)

VERIFY_LEVELS = ("full", "quick", "off")
COUNT_KEYS = ("in_release", "sampled", "n_pairs", "count")  # the pair count of a boxes.json entry


def _listed_sha(entry) -> str:
    """A manifest `files` value: "<sha256>" or {"sha256": ..., "bytes": ...}."""
    return str(entry.get("sha256") if isinstance(entry, dict) else entry).lower()


def _listed_size(entry) -> int | None:
    return int(entry["bytes"]) if isinstance(entry, dict) and entry.get("bytes") is not None else None


def cache_dir() -> Path:
    return Path(
        os.environ.get("RUBIK_CACHE_DIR")
        or Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "rubik_dataset"
    )


# --------------------------------------------------------------------------- report
@dataclass
class VerifyReport:
    """What `verify_release` found. `ok` is True when no error was found."""

    release_dir: Path
    format_version: str | None = None
    release_version: str | None = None
    checksums_checked: bool = False
    n_files: int = 0
    n_pairs: int = 0
    missing: list[str] = field(default_factory=list)  # listed in the manifest, not on disk
    corrupted: list[str] = field(default_factory=list)  # sha256 differs from the manifest
    unlisted: list[str] = field(default_factory=list)  # on disk, not in the manifest (warning only)
    schema_errors: list[str] = field(default_factory=list)
    count_errors: list[str] = field(default_factory=list)
    consistency_errors: list[str] = field(default_factory=list)
    box_counts: dict[int, tuple[int | None, int]] = field(default_factory=dict)  # box -> (boxes.json, rows)

    @property
    def errors(self) -> list[str]:
        out = [f"missing file: {p}" for p in self.missing]
        out += [f"checksum mismatch: {p}" for p in self.corrupted]
        # a data file outside the manifest would be loaded unverified
        out += [f"file not in the manifest: {p}" for p in self.unlisted if p.startswith("data/")]
        return out + self.schema_errors + self.count_errors + self.consistency_errors

    @property
    def ok(self) -> bool:
        return not self.errors

    def summary(self) -> str:
        n_boxes = sum(1 for _, n in self.box_counts.values() if n)
        head = (
            f"{self.release_dir}: release {self.release_version or '?'}, format {self.format_version or '?'}, "
            f"{self.n_files} files, {self.n_pairs} pairs in {n_boxes} boxes, checksums "
            f"{'verified' if self.checksums_checked else 'not checked'}"
        )
        lines = [head]
        lines += [f"  ERROR {e}" for e in self.errors]
        lines += [f"  warning: file not in the manifest: {p}" for p in self.unlisted if not p.startswith("data/")]
        lines.append("  OK" if self.ok else f"  FAILED ({len(self.errors)} error(s))")
        return "\n".join(lines)

    def raise_for_errors(self) -> None:
        if self.ok:
            return
        shown = "; ".join(self.errors[:5]) + (f"; ... ({len(self.errors) - 5} more)" if len(self.errors) > 5 else "")
        hint = (
            "re-download or rebuild the release (`rubik build` is cached and resumable), then check it with "
            f"`rubik verify {self.release_dir}`"
        )
        raise ReleaseError(f"{self.release_dir} failed verification: {shown}. Fix: {hint}")


# --------------------------------------------------------------------------- pieces
def read_manifest(release_dir) -> dict:
    path = Path(release_dir) / MANIFEST_FILE
    if not path.is_file():
        raise ReleaseError(
            f"{release_dir} is not a RUBIK release: {path} is missing. Point at the folder that "
            "holds manifest.json, boxes.json and data/ (built by `rubik build` or `rubik import-official`)"
        )
    try:
        manifest = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ReleaseError(f"{path}: unreadable manifest ({e}); re-download or rebuild the release") from None
    if not isinstance(manifest, dict) or not isinstance(manifest.get("files"), dict):
        raise ReleaseError(
            f"{path}: expected a JSON object with a 'files' mapping {{path: sha256}}; "
            "re-download or rebuild the release"
        )
    return manifest


def check_format_version(manifest: dict, release_dir) -> str:
    version = str(manifest.get("format_version"))
    if version not in SUPPORTED_FORMAT_VERSIONS:
        raise ReleaseError(
            f"{release_dir}: release format version {version!r} is not supported by this "
            f"rubik-dataset (supports {', '.join(SUPPORTED_FORMAT_VERSIONS)}). Upgrade the package "
            "(`pip install -U rubik-dataset`) or rebuild the release with this version"
        )
    return version


def read_boxes_json(release_dir) -> list[dict]:
    """boxes.json as one dict per box: the box (`boxes_to_json` fields) merged with its
    counts (`{"boxes": [...], "counts": [...]}` as the builder writes it; a plain list of
    boxes is accepted too)."""
    path = Path(release_dir) / BOXES_FILE
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise ReleaseError(f"{path} is missing; re-download or rebuild the release") from None
    except (OSError, json.JSONDecodeError) as e:
        raise ReleaseError(f"{path}: unreadable ({e}); re-download or rebuild the release") from None
    counts = []
    if isinstance(data, dict):
        counts = data.get("counts") or []
        data = data.get("boxes")
    if not isinstance(data, list) or not all(isinstance(e, dict) for e in data + list(counts)):
        raise ReleaseError(
            f"{path}: expected {{'boxes': [...], 'counts': [...]}} or a list of boxes "
            "(rubik_dataset.boxes.boxes_to_json)"
        )
    by_box = {e.get("box"): e for e in counts}
    merged = [{**e, **by_box.get(e.get("box"), {})} for e in data]
    known = {e.get("box") for e in data}
    return merged + [dict(e, _undeclared=True) for e in counts if e.get("box") not in known]


def _release_files(release_dir: Path) -> list[str]:
    skip = {MANIFEST_FILE}
    out = []
    for p in release_dir.rglob("*"):
        rel = p.relative_to(release_dir).as_posix()
        # hidden files/folders (.cache of huggingface_hub, .git, .DS_Store) are not release content
        if p.is_file() and rel not in skip and not any(part.startswith(".") for part in Path(rel).parts):
            out.append(rel)
    return sorted(out)


def _type_str(t: pa.DataType) -> str:
    """Arrow type as text, ignoring list child names (`item` vs `element` differ between writers)."""
    if pa.types.is_list(t) or pa.types.is_large_list(t):
        return f"list<{_type_str(t.value_type)}>"
    if pa.types.is_struct(t):
        return (
            "struct<" + ", ".join(f"{t.field(i).name}: {_type_str(t.field(i).type)}" for i in range(t.num_fields)) + ">"
        )
    return str(t)


def schema_errors(path: Path, config: str, rel: str, format_version: str | None = None) -> list[str]:
    try:
        got = pq.read_schema(path)
    except Exception as e:  # noqa: BLE001 - any pyarrow failure means an unreadable file
        return [f"{rel}: not a readable Parquet file ({e})"]
    want = arrow_schema(config)
    newer = added_after(format_version, config) if format_version else set()
    errs = []
    for f in want:
        if f.name in newer and f.name not in got.names:
            continue  # a column of a later format: an older release has none
        if f.name not in got.names:
            errs.append(f"{rel}: missing column {f.name!r} ({_type_str(f.type)})")
        elif _type_str(got.field(f.name).type) != _type_str(f.type):
            errs.append(
                f"{rel}: column {f.name!r} has type {_type_str(got.field(f.name).type)}, expected {_type_str(f.type)}"
            )
    return errs


# --------------------------------------------------------------------------- verify
def verify_release(release_dir, checksums: bool = True, progress: bool = False) -> VerifyReport:
    """Check a release; never raises for a bad release (see `VerifyReport.raise_for_errors`),
    except when it is no release at all (no readable manifest.json)."""
    release_dir = Path(release_dir)
    manifest = read_manifest(release_dir)
    rep = VerifyReport(
        release_dir,
        format_version=str(manifest.get("format_version")),
        release_version=manifest.get("release_version", manifest.get("version")),
    )
    if rep.format_version not in SUPPORTED_FORMAT_VERSIONS:
        rep.schema_errors.append(
            f"format version {rep.format_version!r} not supported "
            f"(supported: {', '.join(SUPPORTED_FORMAT_VERSIONS)}); upgrade rubik-dataset"
        )
        return rep

    listed: dict = manifest["files"]
    rep.n_files = len(listed)
    on_disk = set(_release_files(release_dir))
    rep.missing = sorted(p for p in listed if p not in on_disk)
    rep.unlisted = sorted(on_disk - set(listed))
    if checksums:
        todo = [p for p in sorted(listed) if p in on_disk]
        for rel in tqdm(todo, desc="sha256", unit="file", disable=not progress):
            if sha256_file(release_dir / rel) != _listed_sha(listed[rel]):
                rep.corrupted.append(rel)
        rep.checksums_checked = True
    else:  # sizes are free to check when the manifest records them
        rep.corrupted = [
            p
            for p in sorted(listed)
            if p in on_disk
            and _listed_size(listed[p]) is not None
            and (release_dir / p).stat().st_size != _listed_size(listed[p])
        ]

    # schema of every Parquet file of the three configs
    bad = set(rep.missing) | set(rep.corrupted)  # already reported; their schema is meaningless
    for config in CONFIG_COLUMNS:
        for path in sorted((release_dir / "data" / config).glob("*.parquet")):
            rel = path.relative_to(release_dir).as_posix()
            if rel not in bad:
                rep.schema_errors += schema_errors(path, config, rel, rep.format_version)
    pair_files = sorted((release_dir / "data" / PAIRS_CONFIG).glob("*.parquet"))
    if not pair_files:
        rep.schema_errors.append("no pairs: data/pairs/*.parquet missing")
    if rep.schema_errors or any(p.relative_to(release_dir).as_posix() in bad for p in pair_files):
        return rep  # the content checks below need readable pair files

    _check_content(release_dir, pair_files, rep)
    _check_manifest(release_dir, manifest, rep)
    return rep


def _config_rows(release_dir: Path, config: str) -> int:
    return sum(pq.ParquetFile(p).metadata.num_rows for p in sorted((release_dir / "data" / config).glob("*.parquet")))


def _check_manifest(release_dir: Path, manifest: dict, rep: VerifyReport) -> None:
    """What the manifest claims (counts, split, scenes) against what the data files hold."""
    counts = manifest.get("counts") or {}
    for config in CONFIG_COLUMNS:
        want = counts.get(config)
        if want is None:
            continue
        files = sorted((release_dir / "data" / config).glob("*.parquet"))
        if not files and int(want) > 0:
            rep.consistency_errors.append(f"manifest says {want} {config} rows but data/{config}/ has no files")
            continue
        have = _config_rows(release_dir, config)
        if have != int(want):
            rep.consistency_errors.append(f"manifest says {want} {config} rows, data/{config}/ holds {have}")
    split = manifest.get("split")
    if split:
        names = sorted(p.name for p in (release_dir / "data" / PAIRS_CONFIG).glob("*.parquet"))
        other = [n for n in names if not n.startswith(f"{split}-")]
        if other:
            rep.consistency_errors.append(
                f"manifest split {split!r} but pair file(s) {other[:3]} belong to another split"
            )
    scenes = manifest.get("scenes")
    if scenes:
        have = set()
        for p in sorted((release_dir / "data" / PAIRS_CONFIG).glob("*.parquet")):
            have |= set(pq.read_table(p, columns=["scene"]).column("scene").unique().to_pylist())
        extra = sorted(have - set(scenes))
        if extra:
            rep.consistency_errors.append(f"pairs of scene(s) {extra[:3]} that the manifest does not list")


def _check_content(release_dir: Path, pair_files: list[Path], rep: VerifyReport) -> None:
    """Counts per box, bins against their box, unique pair ids derived from the image paths; one
    file at a time, so a release of any size is checked in bounded memory."""
    try:
        items = read_boxes_json(release_dir)
    except ReleaseError as e:
        rep.count_errors.append(str(e))
        return
    declared: dict[int, dict] = {}
    for i, e in enumerate(items):
        try:
            declared[int(e["box"])] = e
        except (KeyError, TypeError, ValueError):
            rep.count_errors.append(f"{BOXES_FILE}[{i}]: entry without an integer 'box' id")
    # expected bins of each declared box (-1 where boxes.json records none)
    bins = {name: {b: int(e[name]) for b, e in declared.items() if e.get(name) is not None}
            for name in ("overlap_bin", "scale_bin", "angle_bin")}
    actual: dict[int, int] = {}
    wrong_bins = {name: [0, None] for name in bins}
    ids, wrong_id = [], [0, None]
    cols = ["pair_id", "image1", "image2", "box", "overlap_bin", "scale_bin", "angle_bin"]
    for path in pair_files:
        t = pq.read_table(path, columns=cols)
        rep.n_pairs += t.num_rows
        box = t.column("box").fill_null(-1).to_numpy(zero_copy_only=False).astype(np.int64)
        for b, n in zip(*np.unique(box, return_counts=True)):
            actual[int(b)] = actual.get(int(b), 0) + int(n)
        pid = t.column("pair_id").to_pylist()
        for name, want in bins.items():
            have = t.column(name)
            valid = have.is_valid().to_numpy(zero_copy_only=False)
            got = np.where(valid, have.fill_null(-1).to_numpy(zero_copy_only=False), -1)
            exp = np.array([want.get(int(b), -1) for b in box], np.int64) if len(box) else np.zeros(0, np.int64)
            bad = np.flatnonzero(valid & (exp >= 0) & (got != exp))
            if bad.size:
                wrong_bins[name][0] += int(bad.size)
                wrong_bins[name][1] = wrong_bins[name][1] or pid[int(bad[0])]
        for p, a, b in zip(pid, t.column("image1").to_pylist(), t.column("image2").to_pylist()):
            if p != make_pair_id(a, b):
                wrong_id[0] += 1
                wrong_id[1] = wrong_id[1] or p
        ids.append(np.asarray(pid, dtype="S16"))  # 16 bytes per id: 160 MB for 10 M pairs
    for b in sorted(set(declared) | set(actual)):
        e = declared.get(b)
        n = actual.get(b, 0)
        want = None if e is None else next((int(e[k]) for k in COUNT_KEYS if e.get(k) is not None), None)
        rep.box_counts[b] = (want, n)
        if e is None or e.get("_undeclared"):
            rep.count_errors.append(f"box {b}: {n} pairs in data/pairs but the box is not in {BOXES_FILE}")
        elif want is not None and want != n:
            rep.count_errors.append(f"box {b}: {BOXES_FILE} says {want} pairs, data/pairs holds {n}")
    for name, (n, first) in wrong_bins.items():
        if n:
            rep.consistency_errors.append(f"{n} pair(s) have a {name} that differs from their box's "
                                          f"(first: pair {first})")
    all_ids = np.concatenate(ids) if ids else np.zeros(0, "S16")
    n_dup = len(all_ids) - len(np.unique(all_ids))
    if n_dup:
        rep.consistency_errors.append(f"{n_dup} duplicate pair_id(s)")
    if wrong_id[0]:
        rep.consistency_errors.append(f"{wrong_id[0]} pair_id(s) differ from make_pair_id(image1, image2) "
                                      f"(first: {wrong_id[1]})")


# --------------------------------------------------------------------------- loaders' gate
def _stamp_path(release_dir: Path) -> Path:
    key = hashlib.sha256(str(release_dir.resolve()).encode()).hexdigest()[:24]
    return cache_dir() / "verified" / f"{key}.json"


def _data_listing(release_dir: Path) -> list[str]:
    """Every data file on disk: what the gate loads, listed in the manifest or not."""
    return sorted(p.relative_to(release_dir).as_posix() for p in (release_dir / "data").rglob("*") if p.is_file())


def _file_stats(release_dir: Path, files) -> dict[str, list[int]]:
    out = {}
    for rel in files:
        try:
            st = (release_dir / rel).stat()
        except OSError:
            return {}
        out[rel] = [st.st_size, st.st_mtime_ns]
    return out


def ensure_release(release_dir, verify: str | bool | None = None) -> dict:
    """Gate used by every loader: returns the manifest or raises ReleaseError.

    verify: "full" (checksums, cached by file size+mtime), "quick" (no checksums),
    "off" (format version only); True/False mean "full"/"off"; None reads
    `$RUBIK_VERIFY` (default "full")."""
    release_dir = Path(release_dir)
    if verify is None:
        verify = os.environ.get("RUBIK_VERIFY", "full")
    verify = {True: "full", False: "off"}.get(verify, verify)
    if verify not in VERIFY_LEVELS:
        raise ConfigError(f"verify: expected one of {VERIFY_LEVELS} (or $RUBIK_VERIFY), got {verify!r}")
    manifest = read_manifest(release_dir)
    check_format_version(manifest, release_dir)
    if verify == "off":
        return manifest
    manifest_sha = sha256_file(release_dir / MANIFEST_FILE)
    stamp = _stamp_path(release_dir)
    if verify == "full":
        try:
            cached = json.loads(stamp.read_text())
            if (
                cached.get("manifest") == manifest_sha
                and cached.get("listing") == _data_listing(release_dir)
                and cached.get("files") == _file_stats(release_dir, manifest["files"])
            ):
                return manifest
        except (OSError, json.JSONDecodeError, AttributeError):
            pass
    rep = verify_release(release_dir, checksums=verify == "full", progress=verify == "full")
    rep.raise_for_errors()
    if verify == "full":
        try:
            stamp.parent.mkdir(parents=True, exist_ok=True)
            write_text_atomic(
                stamp,
                json.dumps(
                    {
                        "release": str(release_dir.resolve()),
                        "manifest": manifest_sha,
                        "listing": _data_listing(release_dir),
                        "files": _file_stats(release_dir, manifest["files"]),
                    }
                ),
            )
        except OSError:
            pass  # an unwritable cache only costs a re-hash next time
    return manifest


# --------------------------------------------------------------------------- CLI
def configure_cli(parser: argparse.ArgumentParser) -> None:
    parser.description = (parser.description or "") + (
        "\n\nChecks the format version, the sha256 of every file listed in manifest.json, the columns\n"
        "and types of every Parquet file (rubik_dataset/schema.py), the pair counts per box against\n"
        "boxes.json, and per-row consistency (pair ids, bins vs box). Exit code 1 on any error.\n"
        "\nexample:\n  rubik verify releases/rubik-synth"
    )
    parser.add_argument("release", type=Path, help="release folder (holds manifest.json)")
    parser.add_argument("--quick", action="store_true", help="skip the sha256 checksums")
    parser.add_argument("--json", type=Path, default=None, help="also write the report as JSON to this file")


def run_cli(args: argparse.Namespace) -> int:
    rep = verify_release(args.release, checksums=not args.quick, progress=True)
    print(rep.summary())
    if args.json is not None:
        d = {k: (str(v) if isinstance(v, Path) else v) for k, v in rep.__dict__.items()}
        d["box_counts"] = {str(k): list(v) for k, v in rep.box_counts.items()}
        d["ok"], d["errors"] = rep.ok, rep.errors
        args.json.write_text(json.dumps(d, indent=2))
    if not rep.ok:
        rep.raise_for_errors()
    return 0


if __name__ == "__main__":
    from rubik_dataset.cli import run_module

    run_module(__name__)
