"""The stability step: how sure each released pair is of its difficulty box (issue 18).

A pair's box comes from criteria computed with lifted poses and estimated depth, both a
little wrong. `box_stability` (covisibility/stability.py) re-runs the criteria under
`draws` perturbations drawn from an error model (pose: rotation σ per axis and translation σ,
from the lift's measured accuracy; depth: a global scale σ per image, from the provider's)
and returns the fraction of draws that keep the box, and each criterion's spread. The
release stores them per pair (`box_stability`, `overlap_pct_std`, `scale_ratio_std`,
`viewpoint_deg_std`).

With `min_box_stability > 0` the sampler keeps `reserve` × pairs_per_box candidates per box
(bottom-k by the same seeded priority) and this step walks each box's candidates in priority
order, evaluating them in rounds, until the box has its pairs with stability >= the
threshold: the result is the uniform sample of the stable pairs (as long as the reserve
lasts; a box whose reserve runs out keeps what it found, and the shortfall is recorded).

Each pair's draws are seeded by its pair id, so a pair's stability depends on the pair and
the error model alone, not on which other pairs a build contains.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from rubik_dataset.builder.criteria import LabelParams, SceneMaps
from rubik_dataset.covisibility import box_stability
from rubik_dataset.errors import ConfigError
from rubik_dataset.geometry import relative_pose

STABILITY_COLUMNS = ("box_stability", "overlap_pct_std", "scale_ratio_std", "viewpoint_deg_std")


@dataclass(frozen=True)
class StabilityConf:
    """The error model and the number of draws (`rubik build --stability key=value ...`).

    Defaults: the lift's relative-pose error measured on the embedded world's released pairs
    (median 0.14° / 3.1 cm, docs/lift.md; σ per axis 0.1° and 5 cm cover it), and a 2 % depth
    scale error per image (the depth-noise study, docs/core.md)."""

    draws: int = 16                 # perturbations per pair; 0 = no stability columns (null)
    rot_sigma_deg: float = 0.1      # σ of the rotation error per axis
    trans_sigma_m: float = 0.05     # σ of the translation error per axis, metres
    depth_scale_sigma: float = 0.02  # σ of log depth scale per image
    reserve: int = 4                # candidates kept per requested pair when a minimum is asked

    def __post_init__(self):
        for name in ("draws", "reserve"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < (0 if name == "draws" else 1):
                raise ConfigError(f"stability: {name} must be an int >= {0 if name == 'draws' else 1}, got {v!r}")
        for name in ("rot_sigma_deg", "trans_sigma_m", "depth_scale_sigma"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (0 <= v < 1e3):
                raise ConfigError(f"stability: {name} must be a number >= 0, got {v!r}")

    @classmethod
    def from_dict(cls, d: dict | None) -> StabilityConf:
        d = dict(d or {})
        unknown = sorted(set(d) - set(cls.__dataclass_fields__))
        if unknown:
            raise ConfigError(f"stability: unknown option(s) {unknown}; known: {sorted(cls.__dataclass_fields__)}")
        return cls(**d)

    def to_json(self) -> dict:
        return asdict(self)


# pairs per box_stability call (its kernel calls batch their draws further)
PAIRS_PER_CALL = 64


def pair_seed(pair_id: str) -> int:
    return int(str(pair_id)[:16], 16)


def stability_of(rows: dict, scenes: dict, depth_cache: Path, params: LabelParams, conf: StabilityConf, boxes,
                 device: str = "cpu", progress: bool = True, desc: str = "stability") -> dict[str, np.ndarray]:
    """The STABILITY_COLUMNS of each row of `rows` (scene, i, j, pair_id arrays)."""
    n = len(rows["pair_id"])
    out = {k: np.full(n, np.nan) for k in STABILITY_COLUMNS}
    if conf.draws == 0 or n == 0:
        return out
    opts = params.options()
    with tqdm(total=n, desc=desc, unit="pair", disable=not progress) as bar:
        for scene in sorted(set(np.asarray(rows["scene"]).tolist())):
            idx = np.nonzero(np.asarray(rows["scene"]) == scene)[0]
            maps = SceneMaps(scenes[scene], depth_cache, device,
                             subset=np.concatenate([rows["i"][idx], rows["j"][idx]]))
            for c in range(0, len(idx), PAIRS_PER_CALL):
                s = idx[c:c + PAIRS_PER_CALL]
                a = torch.as_tensor(maps.local[np.asarray(rows["i"])[s]], device=maps.device)
                b = torch.as_tensor(maps.local[np.asarray(rows["j"])[s]], device=maps.device)
                # per-pair seeds: each pair's draws are those of a call on it alone
                st = box_stability(maps.depth[a], maps.depth[b], maps.K[a], maps.K[b],
                                   relative_pose(maps.T[a], maps.T[b]), maps.normals[a], maps.normals[b],
                                   rot_sigma_deg=conf.rot_sigma_deg, trans_sigma_m=conf.trans_sigma_m,
                                   depth_scale_sigma=conf.depth_scale_sigma, n_draws=conf.draws,
                                   seed=[pair_seed(p) for p in np.asarray(rows["pair_id"])[s]], boxes=boxes,
                                   options=opts)
                out["box_stability"][s] = st.box_stability
                out["overlap_pct_std"][s] = st.std["overlap_pct"]
                out["scale_ratio_std"][s] = st.std["scale_ratio"]
                out["viewpoint_deg_std"][s] = st.std["viewpoint_deg"]
                bar.update(len(s))
    return out


def select_stable(picked: dict, pairs_per_box: int, min_stability: float, evaluate) -> tuple[dict, dict]:
    """Each box's first `pairs_per_box` rows (in priority order) whose stability is >=
    `min_stability`, evaluating candidates lazily: `evaluate(rows) -> STABILITY_COLUMNS` is
    called on rounds of not yet evaluated rows. Returns (the kept rows with their stability
    columns, {box: {"evaluated": n, "unstable": n}})."""
    n = len(picked["pair_id"])
    stab = {k: np.full(n, np.nan) for k in STABILITY_COLUMNS}
    done = np.zeros(n, bool)
    order = np.lexsort((np.asarray(picked["pair_id"]).astype(str), picked["priority"], picked["box"]))
    by_box = {int(b): order[picked["box"][order] == b] for b in np.unique(picked["box"])}
    while True:
        todo = []
        for rows_b in by_box.values():
            evaluated = int(done[rows_b].sum())
            stable = int((stab["box_stability"][rows_b] >= min_stability).sum())
            if stable >= pairs_per_box:
                continue
            missing = pairs_per_box - stable
            # enough for the missing pairs at the acceptance rate seen so far (all at first)
            n_next = missing if evaluated == 0 else max(8, int(np.ceil(missing * evaluated / max(stable, 1))))
            todo.append(rows_b[~done[rows_b]][:n_next])
        todo = np.concatenate(todo) if todo else np.array([], np.int64)
        if len(todo) == 0:
            break
        sub = {k: np.asarray(v)[todo] for k, v in picked.items()}
        for k, v in evaluate(sub).items():
            stab[k][todo] = v
        done[todo] = True
    keep, report = [], {}
    for b, rows_b in by_box.items():
        ok = rows_b[done[rows_b] & (stab["box_stability"][rows_b] >= min_stability)][:pairs_per_box]
        keep.append(ok)
        report[b] = {"evaluated": int(done[rows_b].sum()),
                     "unstable": int((done[rows_b] & ~(stab["box_stability"][rows_b] >= min_stability)).sum())}
    keep = np.sort(np.concatenate(keep)) if keep else np.array([], np.int64)
    rows = {k: np.asarray(v)[keep] for k, v in picked.items()}
    rows.update({k: v[keep] for k, v in stab.items()})
    return rows, report
