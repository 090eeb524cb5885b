"""Official nuScenes train/val/test scene lists (as in the nuScenes devkit), shipped as data.

`rubik_dataset/data/nuscenes_splits.json` holds the scene names of the devkit's
`nuscenes.utils.splits` (nuscenes-devkit 1.2.0): `train` (700), `val` (150),
`test` (150), `mini_train` (8), `mini_val` (2), `train_detect` (350),
`train_track` (350). It was generated with

    pip install --no-deps nuscenes-devkit pyquaternion
    python -c "from rubik_dataset.builder.splits import export_from_devkit; export_from_devkit()"

so the package never needs the devkit at run time.
"""
from __future__ import annotations

import json
from functools import lru_cache
from importlib import resources
from pathlib import Path

SPLIT_NAMES = ("train", "val", "test", "mini_train", "mini_val", "train_detect", "train_track")
# The three splits of the full dataset; a scene belongs to exactly one of them.
MAIN_SPLITS = ("train", "val", "test")
_DATA_FILE = "nuscenes_splits.json"


@lru_cache(maxsize=1)
def _load() -> dict[str, tuple[str, ...]]:
    text = resources.files("rubik_dataset").joinpath("data", _DATA_FILE).read_text()
    return {k: tuple(v) for k, v in json.loads(text)["splits"].items()}


def split_scenes(split: str) -> list[str]:
    """Scene names of an official split, e.g. `split_scenes("val")[:2] == ['scene-0003', 'scene-0012']`."""
    splits = _load()
    if split not in splits:
        raise ValueError(f"unknown nuScenes split {split!r}; choose one of {', '.join(SPLIT_NAMES)} "
                         "or pass an explicit scene list instead")
    return list(splits[split])


def scene_split(scene_name: str) -> str | None:
    """The main split (train/val/test) that `scene_name` belongs to, or None (e.g. the embedded world)."""
    splits = _load()
    for split in MAIN_SPLITS:
        if scene_name in splits[split]:
            return split
    return None


def export_from_devkit(path: str | Path | None = None) -> Path:
    """Regenerate the data file from an installed nuscenes-devkit (maintainers only)."""
    from importlib.metadata import version

    from nuscenes.utils import splits as devkit_splits

    if path is None:
        path = Path(__file__).resolve().parents[1] / "rubik_dataset" / "data" / _DATA_FILE
    path = Path(path)
    data = {
        "source": f"nuscenes-devkit {version('nuscenes-devkit')}, nuscenes.utils.splits",
        "splits": {name: list(getattr(devkit_splits, name)) for name in SPLIT_NAMES},
    }
    path.write_text(json.dumps(data, indent=1) + "\n")
    return path
