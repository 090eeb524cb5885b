"""`rubik show` / render_pair: the pair figure with its co-visibility overlay."""
from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq
import pytest

from rubik_dataset.cli import main as cli_main
from rubik_dataset.errors import RubikError
from rubik_dataset.loaders.show import LABEL_COLORS, overlay, render_pair


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("RUBIK_CACHE_DIR", str(tmp_path / "cache"))


def test_overlay_blends_the_label_colours():
    img = np.full((4, 6, 3), 200, np.uint8)
    labels = np.array([[0, 1, 2], [3, 2, 2]], np.uint8)  # half resolution: each label covers 2×2 pixels
    out = overlay(img, labels, alpha=0.5)
    for (r, c), lab in np.ndenumerate(labels):
        want = np.floor(0.5 * 200 + 0.5 * 255 * np.asarray(LABEL_COLORS[lab], np.float32) + 0.5)
        assert np.array_equal(out[2 * r:2 * r + 2, 2 * c:2 * c + 2].reshape(-1, 3), np.tile(want, (4, 1)))


def test_render_pair_title_legend_and_panels(release_dir, world_root):
    t = pq.read_table(release_dir / "data" / "pairs", columns=["pair_id", "box", "width1", "height1"])
    fig = render_pair(release_dir, world_root, index=1)
    title = fig.get_suptitle()
    assert t.column("pair_id")[1].as_py() in title and f"box {t.column('box')[1].as_py()}:" in title
    assert "overlap ω =" in title and "scale ratio δ =" in title and "viewpoint angle θ =" in title
    legend = [x.get_text() for x in fig.legends[0].get_texts()]
    assert [s.split(" (")[0] for s in legend] == ["outside FoV", "occluded", "co-visible", "no valid depth"]
    # the shares of each image add up to 100 %
    shares = np.array([[float(p.split()[0]) for p in s.split("(")[1].rstrip(")").split(" / ")] for s in legend])
    assert np.all(np.abs(shares.sum(0) - 100) <= 2)
    img = fig.axes[0].images[0].get_array()
    assert img.shape == (t.column("height1")[1].as_py(), t.column("width1")[1].as_py(), 3)
    pid = t.column("pair_id")[2].as_py()
    assert pid in render_pair(release_dir, world_root, pair_id=pid).get_suptitle()


def test_show_cli_writes_a_png(release_dir, world_root, tmp_path):
    from PIL import Image

    out = tmp_path / "pair.png"
    assert cli_main(["show", str(release_dir), "--images", str(world_root), "--index", "0", "--out", str(out)]) == 0
    with Image.open(out) as im:
        assert im.format == "PNG" and im.size[0] > 600
    with pytest.raises(RubikError, match="--index 100000"):
        render_pair(release_dir, world_root, index=100000)
    with pytest.raises(RubikError, match="is not in"):
        render_pair(release_dir, world_root, pair_id="0000000000000000")
    assert cli_main(["show", str(release_dir), "--images", str(world_root), "--index", "100000",
                     "--out", str(out)]) == 1
