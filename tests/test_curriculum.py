"""CurriculumSampler: order, schedule, determinism, distributed split."""
from __future__ import annotations

import numpy as np
import pytest

from rubik_dataset.loaders.curriculum import CurriculumSampler

# 4 boxes with 5, 3, 4, 2 items, interleaved as in a release sorted by something else
BOXES = np.array([3, 1, 7, 1, 3, 2, 1, 3, 7, 2, 1, 3, 7, 1, 2, 3, 7, 2])
COUNTS = {b: int((BOXES == b).sum()) for b in np.unique(BOXES)}


def test_paper_order_and_linear_schedule():
    s = CurriculumSampler(BOXES, start=1, add=1, every=2, seed=0)
    assert s.order == [1, 2, 3, 7]  # box id = the paper's level number, 1 easiest
    expected = {0: [1], 1: [1], 2: [1, 2], 3: [1, 2], 4: [1, 2, 3], 6: [1, 2, 3, 7], 50: [1, 2, 3, 7]}
    for epoch, active in expected.items():
        s.set_epoch(epoch)
        assert s.active_boxes() == active
        idx = list(s)
        assert len(idx) == len(s) == sum(COUNTS[b] for b in active)
        assert sorted(idx) == sorted(np.flatnonzero(np.isin(BOXES, active)).tolist())  # each active pair once


def test_user_order_and_callable_schedule():
    s = CurriculumSampler(BOXES, order=[7, 3, 2, 1], schedule=lambda e: 2 ** e, seed=1)
    assert [s.active_boxes(e) for e in range(3)] == [[7], [7, 3], [7, 3, 2, 1]]
    s.set_epoch(1)
    assert set(BOXES[list(s)].tolist()) == {7, 3}
    # boxes of the order that the data lacks are skipped; a box missing from the order is an error
    assert CurriculumSampler(BOXES, order=[5, 7, 3, 2, 1]).order == [7, 3, 2, 1]
    with pytest.raises(ValueError, match=r"boxes \[2\]"):
        CurriculumSampler(BOXES, order=[7, 3, 1])
    with pytest.raises(ValueError, match="every"):
        CurriculumSampler(BOXES, every=0)


def test_deterministic_for_a_seed_and_epoch():
    a = CurriculumSampler(BOXES, start=4, seed=3)
    b = CurriculumSampler(BOXES, start=4, seed=3)
    c = CurriculumSampler(BOXES, start=4, seed=4)
    assert list(a) == list(b)
    assert list(a) != list(c)
    first = list(a)
    a.set_epoch(1)
    assert list(a) != first and sorted(a) == sorted(first)
    a.set_epoch(0)
    assert list(a) == first
    ordered = list(CurriculumSampler(BOXES, start=2, shuffle=False))
    assert (
        ordered
        == np.flatnonzero(np.isin(BOXES, [1, 2]))[np.argsort(BOXES[np.isin(BOXES, [1, 2])], kind="stable")].tolist()
    )


def test_distributed_split_pads_like_distributed_sampler():
    world = 4
    shards = [CurriculumSampler(BOXES, start=4, seed=0, rank=r, world_size=world) for r in range(world)]
    for s in shards:
        s.set_epoch(5)
    parts = [list(s) for s in shards]
    n = len(BOXES)
    per_rank = -(-n // world)
    assert all(len(p) == len(s) == per_rank for p, s in zip(parts, shards))
    flat = sum(parts, [])
    assert set(flat) == set(range(n)) and len(flat) == per_rank * world  # padded with repeats
    full = list(CurriculumSampler(BOXES, start=4, seed=0))  # rank-independent permutation
    full_epoch5 = CurriculumSampler(BOXES, start=4, seed=0)
    full_epoch5.set_epoch(5)
    padded = list(full_epoch5) + list(full_epoch5)[: per_rank * world - n]
    assert parts[1] == padded[1::world]
    assert full != list(full_epoch5)
    dropped = [list(CurriculumSampler(BOXES, start=4, rank=r, world_size=world, drop_last=True)) for r in range(world)]
    assert all(len(p) == n // world for p in dropped) and len(set(sum(dropped, []))) == (n // world) * world
    with pytest.raises(ValueError, match="rank"):
        CurriculumSampler(BOXES, rank=4, world_size=4)


def test_fixed_epoch_size_and_box_balance():
    s = CurriculumSampler(BOXES, start=4, samples_per_epoch=4000, balance_boxes=True, seed=0)
    idx = np.array(list(s))
    assert len(idx) == len(s) == 4000
    per_box = np.array([np.sum(BOXES[idx] == b) for b in s.order])
    assert np.all(np.abs(per_box - 1000) < 100)  # uniform over boxes, not over pairs
    plain = np.array(list(CurriculumSampler(BOXES, start=4, samples_per_epoch=2 * len(BOXES), seed=0)))
    assert np.array_equal(np.bincount(plain, minlength=len(BOXES)), np.full(len(BOXES), 2))  # no item over-drawn
    with pytest.raises(ValueError, match="samples_per_epoch"):
        CurriculumSampler(BOXES, balance_boxes=True)


def test_sampler_reads_boxes_from_release_datasets(release_dir, tmp_path, monkeypatch):
    from rubik_dataset.loaders.hf import load_rubik

    monkeypatch.setenv("RUBIK_CACHE_DIR", str(tmp_path))
    ds = load_rubik(release_dir, columns=["pair_id", "box"])
    boxes = np.asarray(ds["box"])
    s = CurriculumSampler(ds, start=1, seed=0)
    assert s.order == sorted(set(boxes.tolist()))
    assert set(boxes[list(s)].tolist()) == {s.order[0]}


@pytest.mark.parametrize("ids", [np.arange(1, 34), np.array([-3, 0, 7]), np.array([0, 2**20, 5])])
def test_box_members_groups_items_by_box_in_index_order(ids):
    """The radix-sort grouping (and its general fallback for a wide id range) against the
    definition: the indices of each box's items, ascending."""
    from rubik_dataset.loaders.curriculum import box_members

    boxes = np.random.default_rng(3).choice(ids, 5000)
    members = box_members(boxes)
    assert sorted(members) == sorted(set(boxes.tolist()))
    for b, idx in members.items():
        assert np.array_equal(idx, np.nonzero(boxes == b)[0])
    assert box_members(np.zeros(0, np.int64)) == {}
