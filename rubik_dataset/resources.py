"""Files shipped with the package (paper tables, split lists, the dataset card template)."""
from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

DATA_DIR = Path(__file__).resolve().parent / "data"
# In a source checkout the card template is the top-level dataset_card.md; a built
# wheel carries a copy in rubik_dataset/data/ (see setup.py).
_CARD_CANDIDATES = (Path(__file__).resolve().parents[1] / "dataset_card.md", DATA_DIR / "dataset_card.md")


def data_path(name: str) -> Path:
    p = DATA_DIR / name
    if not p.exists():
        raise FileNotFoundError(f"package data file {p} is missing: reinstall rubik-dataset")
    return p


@lru_cache(maxsize=None)
def paper_tables() -> dict:
    """The paper's published numbers (Table 1, by-criterion table, 33 levels)."""
    return json.loads(data_path("paper_tables.json").read_text())


@lru_cache(maxsize=None)
def label_fidelity() -> dict:
    """How close each label preset comes to exact visibility, measured by
    benchmarks/bench_fidelity.py on the embedded world (quoted by every release's card)."""
    return json.loads(data_path("label_fidelity.json").read_text())


def dataset_card_template() -> Path:
    for p in _CARD_CANDIDATES:
        if p.exists():
            return p
    raise FileNotFoundError("dataset_card.md template not found: reinstall rubik-dataset")
