"""Atomic writes used by every stage (rubik_dataset.caching)."""
from __future__ import annotations

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from rubik_dataset.caching import atomic_output, write_parquet_atomic, write_text_atomic


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    out = write_text_atomic(tmp_path / "stats.json", "old")
    with pytest.raises(RuntimeError, match="killed"):
        with atomic_output(out) as tmp:
            tmp.write_text("half-writ")
            raise RuntimeError("killed mid-write")
    assert out.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["stats.json"]


def test_parquet_and_text_writes_replace_the_target(tmp_path):
    path = write_parquet_atomic(pa.table({"i": [1, 2, 3]}), tmp_path / "t.parquet", compression="zstd")
    assert pq.read_table(path).column("i").to_pylist() == [1, 2, 3]
    write_parquet_atomic(pa.table({"i": [4]}), path)
    assert pq.read_table(path).column("i").to_pylist() == [4]
    assert write_text_atomic(tmp_path / "a.txt", "x").read_text() == "x"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt", "t.parquet"]
