"""Easy-to-hard curriculum over RUBIK boxes, as a torch `Sampler`.

    ds = RubikPairs(release, images, split="train")
    sampler = CurriculumSampler(ds, start=3, add=2, every=5, seed=0)   # paper order: box 1 = easiest
    loader = DataLoader(ds, batch_size=16, sampler=sampler, num_workers=4)
    for epoch in range(epochs):
        sampler.set_epoch(epoch)       # boxes 1-3 for epochs 0-4, 1-5 for 5-9, ...
        for batch in loader: ...

Boxes are ordered easy to hard, by the paper's level order (the box id is the
paper's level number, 1 = highest mean success) or by a user-given list of box
ids. At epoch `e` the first `n_active(e)` boxes of that order are active, with
`n_active(e) = min(n_boxes, start + add * (e // every))`, or any function of the
epoch passed as `schedule`. An epoch visits every pair of the active boxes once in
a random order (or `samples_per_epoch` draws, optionally balanced over boxes).

Determinism and distribution follow `torch.utils.data.DistributedSampler`: the
permutation depends only on (seed, epoch), every rank computes the same one and
takes `indices[rank::world_size]` after padding the list to a multiple of
`world_size` (or dropping the tail with `drop_last`).
"""
from __future__ import annotations

import math
from typing import Callable, Iterator, Sequence

import numpy as np
import torch
from torch.utils.data import Sampler


def item_boxes(data) -> np.ndarray:
    """Box id of every item of a `RubikPairs`, a `load_rubik` dataset, a pyarrow Table or a sequence."""
    if hasattr(data, "boxes") and isinstance(getattr(data, "boxes"), np.ndarray):
        return np.asarray(data.boxes, dtype=np.int64)
    if hasattr(data, "with_format") and hasattr(data, "column_names"):  # datasets.Dataset
        return np.asarray(data.with_format("arrow")[:].column("box").to_numpy(zero_copy_only=False), dtype=np.int64)
    if hasattr(data, "column") and hasattr(data, "num_rows"):  # pyarrow.Table
        return np.asarray(data.column("box").to_numpy(zero_copy_only=False), dtype=np.int64)
    arr = np.asarray(data)
    if arr.ndim != 1 or not np.issubdtype(arr.dtype, np.integer):
        raise ValueError("CurriculumSampler: expected a RubikPairs / datasets.Dataset with a 'box' column, "
                         f"or a 1-D sequence of integer box ids; got {type(data).__name__}")
    return arr.astype(np.int64)


def box_members(item_box: np.ndarray) -> dict[int, np.ndarray]:
    """{box id: indices of its items, ascending}. Box ids span a small range, so the stable
    sort runs on uint16 offsets (NumPy's radix sort) and the groups come from counts, not
    from np.unique's second sort: ~0.1 s for 10 M items instead of ~1.4 s."""
    if item_box.size == 0:
        return {}
    lo, hi = int(item_box.min()), int(item_box.max())
    if hi - lo >= 2**16:  # not box ids of a release; the general path
        sort = np.argsort(item_box, kind="stable")
        ids, starts = np.unique(item_box[sort], return_index=True)
        return dict(zip(ids.tolist(), np.split(sort, starts[1:])))
    offset = (item_box - lo).astype(np.uint16)
    sort = np.argsort(offset, kind="stable")
    counts = np.bincount(offset)
    ids = np.nonzero(counts)[0]
    return dict(zip((ids + lo).tolist(), np.split(sort, np.cumsum(counts[ids])[:-1])))


class CurriculumSampler(Sampler[int]):
    """Samples indices of the boxes active at the current epoch (see the module docstring).

    Args:
        data: RubikPairs, a `load_rubik` dataset, or the box id of every item.
        order: "paper" (box ids ascending = the paper's level order) or a list of box
            ids from easiest to hardest; it must cover every box present in `data`
            (boxes of the order that have no pair in `data` are skipped).
        start, add, every: linear schedule: `start` boxes at epoch 0, `add` more every
            `every` epochs.
        schedule: optional `epoch -> number of active boxes`, overriding start/add/every.
        samples_per_epoch: None = every active pair once; an int = that many draws
            (without replacement while possible).
        balance_boxes: with `samples_per_epoch`, draw each sample's box uniformly among
            the active boxes (then a pair within it) instead of uniformly over pairs.
        shuffle: random order within an epoch (False: active pairs in box order, then index).
        seed: base seed; the permutation of an epoch depends on (seed, epoch) only.
        rank, world_size: distributed split (default: torch.distributed if initialised, else 0/1).
        drop_last: drop the tail instead of padding to a multiple of world_size.
    """

    def __init__(self, data, order: str | Sequence[int] = "paper", start: int = 1, add: int = 1, every: int = 1,
                 schedule: Callable[[int], int] | None = None, samples_per_epoch: int | None = None,
                 balance_boxes: bool = False, shuffle: bool = True, seed: int = 0, rank: int | None = None,
                 world_size: int | None = None, drop_last: bool = False):
        self.item_box = item_boxes(data)
        # item indices of every box, in index order (compact int64 arrays)
        self._members = box_members(self.item_box)
        present = np.array(sorted(self._members), np.int64)
        if order == "paper":
            self.order = [int(b) for b in present]
        elif isinstance(order, str):
            raise ValueError(f"order: expected 'paper' or a list of box ids easy to hard, got {order!r}")
        else:
            self.order = [int(b) for b in order]
            if len(set(self.order)) != len(self.order):
                raise ValueError(f"order: box ids must be unique, got {self.order}")
            missing = sorted(set(present.tolist()) - set(self.order))
            if missing:
                raise ValueError(f"order: boxes {missing} occur in the data but not in the order; "
                                 "list every box (easiest first) or filter the data")
            # boxes without pairs in this data would make a schedule step add nothing
            self.order = [b for b in self.order if b in set(present.tolist())]
        if not self.order:
            raise ValueError("CurriculumSampler: the data holds no pairs")
        for name, v, lo in (("start", start, 1), ("add", add, 0), ("every", every, 1)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                raise ValueError(f"{name}: expected an int >= {lo}, got {v!r}")
        if samples_per_epoch is not None and samples_per_epoch < 1:
            raise ValueError(f"samples_per_epoch: expected a positive int or None, got {samples_per_epoch!r}")
        if balance_boxes and samples_per_epoch is None:
            raise ValueError("balance_boxes=True needs samples_per_epoch (an epoch of balanced draws has no "
                             "natural length)")
        self.start, self.add, self.every, self.schedule = int(start), int(add), int(every), schedule
        self.samples_per_epoch, self.balance_boxes = samples_per_epoch, bool(balance_boxes)
        self.shuffle, self.seed, self.drop_last = bool(shuffle), int(seed), bool(drop_last)
        if world_size is None or rank is None:
            dist = torch.distributed.is_available() and torch.distributed.is_initialized()
            world_size = (torch.distributed.get_world_size() if dist else 1) if world_size is None else world_size
            rank = (torch.distributed.get_rank() if dist else 0) if rank is None else rank
        if not 0 <= rank < world_size:
            raise ValueError(f"rank: expected 0 <= rank < world_size ({world_size}), got {rank}")
        self.rank, self.world_size = int(rank), int(world_size)
        self.epoch = 0

    # ----------------------------------------------------------------- schedule
    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def n_active(self, epoch: int | None = None) -> int:
        e = self.epoch if epoch is None else int(epoch)
        n = self.schedule(e) if self.schedule is not None else self.start + self.add * (e // self.every)
        return int(min(max(int(n), 1), len(self.order)))

    def active_boxes(self, epoch: int | None = None) -> list[int]:
        """The boxes sampled at `epoch` (default: the current one), easiest first."""
        return self.order[: self.n_active(epoch)]

    # ----------------------------------------------------------------- indices
    def _epoch_indices(self, epoch: int) -> np.ndarray:
        active = [b for b in self.active_boxes(epoch) if b in self._members]
        members = [self._members[b] for b in active]
        pool = np.concatenate(members) if members else np.zeros(0, np.int64)
        if pool.size == 0:
            return pool
        rng = np.random.Generator(np.random.PCG64([self.seed, epoch]))
        n = self.samples_per_epoch
        if n is None:
            return rng.permutation(pool) if self.shuffle else pool
        if self.balance_boxes:
            which = rng.integers(0, len(members), size=n)
            out = np.empty(n, np.int64)
            for k, m in enumerate(members):
                sel = np.flatnonzero(which == k)
                out[sel] = _draw(rng, m, sel.size)
            return out if self.shuffle else np.sort(out, kind="stable")
        out = _draw(rng, pool, n)
        return out if self.shuffle else np.sort(out, kind="stable")

    def _total(self, n: int) -> int:
        if self.drop_last:
            return (n // self.world_size) * self.world_size
        return math.ceil(n / self.world_size) * self.world_size

    def __iter__(self) -> Iterator[int]:
        idx = self._epoch_indices(self.epoch)
        total = self._total(len(idx))
        if total > len(idx) and len(idx):  # pad by repeating from the start, as DistributedSampler does
            idx = np.concatenate([idx, np.resize(idx, total - len(idx))])
        idx = idx[:total]
        return _as_ints(idx[self.rank::self.world_size])

    def __len__(self) -> int:
        n = self.samples_per_epoch if self.samples_per_epoch is not None else \
            sum(len(self._members[b]) for b in self.active_boxes() if b in self._members)
        return self._total(n) // self.world_size

    def __repr__(self) -> str:
        return (f"CurriculumSampler(epoch {self.epoch}: boxes {self.active_boxes()} of {len(self.order)}, "
                f"{len(self)} indices on rank {self.rank}/{self.world_size})")


def _as_ints(idx: np.ndarray, chunk: int = 1 << 16) -> Iterator[int]:
    """The indices as Python ints, a chunk at a time: an epoch of 10 M indices as one list
    would hold ~350 MB of int objects before the first batch."""
    for k in range(0, len(idx), chunk):
        yield from idx[k:k + chunk].tolist()


def _draw(rng: np.random.Generator, pool: np.ndarray, n: int) -> np.ndarray:
    """n items of `pool`: whole permutations while they fit, then a partial one (no item
    repeats more than once more than another)."""
    reps, rest = divmod(n, len(pool))
    parts = [rng.permutation(pool) for _ in range(reps)] + [rng.permutation(pool)[:rest]]
    return np.concatenate(parts)
