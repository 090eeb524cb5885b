"""Bins, boxes and per-box uniform sampling (paper §3.5, SPEC §4).

Sampling is *bottom-k by a seeded hash*: every eligible pair gets the priority
blake2b(seed, pair_id) and each box keeps its `pairs_per_box` pairs of lowest
priority. That is a uniform random sample without replacement (the priorities
are i.i.d. uniform for distinct pair ids), it streams over any number of chunks
with memory O(boxes × pairs_per_box), and it does not depend on the order in
which scenes or chunks arrive, so rebuilding with more scenes or another chunk
size picks the same pairs wherever it can. A box with fewer eligible pairs than
asked keeps all of them; the shortfall is recorded (`BoxCounts`).
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import numpy as np

from rubik_dataset.boxes import assign_bins, assign_box
from rubik_dataset.schema import make_pair_id

# Columns of a criteria chunk (what the dense stage writes, plus scene/pair ids).
SAMPLE_FIELDS = ("scene", "i", "j", "pair_id", "priority", "overlap_pct", "scale_ratio", "viewpoint_deg",
                 "overlap_bin", "scale_bin", "angle_bin", "box")


def pair_priority(seed: int, pair_ids) -> np.ndarray:
    """uint64 priorities, uniform and independent across distinct pair ids for a seed."""
    prefix = f"rubik-sample:{int(seed)}:".encode()
    return np.fromiter((int.from_bytes(hashlib.blake2b(prefix + p.encode(), digest_size=8).digest(), "little")
                        for p in pair_ids), dtype=np.uint64, count=len(pair_ids))


def box_criteria(overlap_pct, scale_ratio, viewpoint_deg, boxes) -> dict[str, np.ndarray]:
    """Bins and box of each pair as plain arrays (-1 where masked) plus an `eligible` mask."""
    bins = assign_bins(overlap_pct, scale_ratio, viewpoint_deg)
    box = assign_box(bins, boxes)
    out = {name: np.ma.filled(b, -1).astype(np.int32) for name, b in
           zip(("overlap_bin", "scale_bin", "angle_bin"), bins)}
    out["box"] = np.ma.filled(box, -1).astype(np.int32)
    out["eligible"] = ~np.ma.getmaskarray(box)
    return out


@dataclass
class BoxCounts:
    box: int
    requested: int
    available: int = 0

    @property
    def sampled(self) -> int:
        return min(self.requested, self.available)

    @property
    def shortfall(self) -> int:
        return self.requested - self.sampled

    def to_json(self) -> dict:
        return {"box": self.box, "requested": self.requested, "available": self.available,
                "sampled": self.sampled, "shortfall": self.shortfall}


@dataclass
class BoxSampler:
    """Streaming per-box bottom-k sampler. Feed criteria chunks with `add`, then `result`."""

    boxes: tuple
    pairs_per_box: int
    seed: int = 0
    reserve: int = 1  # keep reserve × pairs_per_box per box (candidates for a stability minimum)
    counts: dict[int, BoxCounts] = field(init=False)
    n_seen: int = field(init=False, default=0)
    n_binned: int = field(init=False, default=0)  # pairs inside a bin of every criterion
    _keep: dict[int, dict[str, np.ndarray]] = field(init=False, default_factory=dict)

    def __post_init__(self):
        if self.pairs_per_box < 1:
            raise ValueError(f"pairs_per_box must be >= 1, got {self.pairs_per_box}")
        if self.reserve < 1:
            raise ValueError(f"reserve must be >= 1, got {self.reserve}")
        self.boxes = tuple(self.boxes)
        self.counts = {b.id: BoxCounts(b.id, self.pairs_per_box) for b in self.boxes}

    def add(self, scene: str, i, j, filenames: list[str], overlap_pct, scale_ratio, viewpoint_deg) -> None:
        """One chunk of dense results of `scene` (pair indices into `filenames`)."""
        i, j = np.asarray(i), np.asarray(j)
        n = len(i)
        self.n_seen += n
        if n == 0:
            return
        crit = box_criteria(overlap_pct, scale_ratio, viewpoint_deg, self.boxes)
        self.n_binned += int(((crit["overlap_bin"] >= 0) & (crit["scale_bin"] >= 0) & (crit["angle_bin"] >= 0)).sum())
        sel = np.nonzero(crit["eligible"])[0]
        if len(sel) == 0:
            return
        pid = [make_pair_id(filenames[a], filenames[b]) for a, b in zip(i[sel], j[sel])]
        rows = {
            "scene": np.array([scene] * len(sel), dtype=object), "i": i[sel].astype(np.int32),
            "j": j[sel].astype(np.int32), "pair_id": np.array(pid, dtype=object),
            "priority": pair_priority(self.seed, pid),
            "overlap_pct": np.asarray(overlap_pct, np.float64)[sel],
            "scale_ratio": np.asarray(scale_ratio, np.float64)[sel],
            "viewpoint_deg": np.asarray(viewpoint_deg, np.float64)[sel],
            **{k: crit[k][sel] for k in ("overlap_bin", "scale_bin", "angle_bin", "box")},
        }
        for box_id in np.unique(rows["box"]):
            m = rows["box"] == box_id
            self.counts[int(box_id)].available += int(m.sum())
            part = {k: v[m] for k, v in rows.items()}
            old = self._keep.get(int(box_id))
            if old is not None:
                part = {k: np.concatenate([old[k], part[k]]) for k in part}
            self._keep[int(box_id)] = _bottom_k(part, self.pairs_per_box * self.reserve)

    def result(self) -> dict[str, np.ndarray]:
        """The sampled pairs of every box, sorted by (box, pair_id): a dict of column arrays."""
        parts = [self._keep[b.id] for b in sorted(self.boxes, key=lambda b: b.id) if b.id in self._keep]
        if not parts:
            return {k: np.array([], dtype=object if k in ("scene", "pair_id") else np.float64) for k in SAMPLE_FIELDS}
        out = {k: np.concatenate([p[k] for p in parts]) for k in SAMPLE_FIELDS}
        order = np.lexsort((out["pair_id"].astype(str), out["box"]))
        return {k: v[order] for k, v in out.items()}

    def counts_json(self) -> list[dict]:
        return [self.counts[b.id].to_json() for b in sorted(self.boxes, key=lambda b: b.id)]


def _bottom_k(rows: dict[str, np.ndarray], k: int) -> dict[str, np.ndarray]:
    """Keep the k rows of lowest priority (ties, which need a hash collision, by pair id)."""
    if len(rows["priority"]) <= k:
        return rows
    order = np.lexsort((rows["pair_id"].astype(str), rows["priority"]))[:k]
    return {key: v[order] for key, v in rows.items()}
