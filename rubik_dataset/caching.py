"""Cache keys of the pipeline stages (a stage's output folder is named by its
configuration) and the atomic writes that make every stage resumable."""
from __future__ import annotations

import hashlib
import json
import os
from contextlib import contextmanager
from pathlib import Path


def config_key(config, length: int = 12) -> str:
    """First `length` hex digits of sha1 over the canonical JSON of `config` (sorted keys;
    values JSON cannot encode are written with str()). Equal configurations give equal keys."""
    return hashlib.sha1(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()[:length]


# Atomic writes: every stage output is written to a temporary file beside its final path
# and renamed into place, so a file that exists is complete (a killed run leaves at most
# a temporary file) and concurrent writers (DataLoader workers, parallel processes) never
# read a half-written one. The temporary name carries the process id for the latter.
@contextmanager
def atomic_output(path: str | os.PathLike):
    """Yield a temporary path beside `path`; on success it replaces `path`, on error it is removed."""
    path = Path(path)
    tmp = path.with_name(f"{path.name}.tmp{os.getpid()}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> Path:
    with atomic_output(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    with atomic_output(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def write_parquet_atomic(table, path: str | os.PathLike, **kwargs) -> Path:
    """`pyarrow.parquet.write_table(table, path, **kwargs)`, atomically."""
    import pyarrow.parquet as pq

    with atomic_output(path) as tmp:
        pq.write_table(table, tmp, **kwargs)
    return Path(path)
