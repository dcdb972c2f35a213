"""The simulated cell's frozen evaluation protocol: named, disjoint seed sets and the cell version.

- ``demo`` seeds make demonstrations (``generate_sim_demos``), ``dev`` seeds are for tuning and
  in-training rollouts, ``test`` seeds are for reported figures only. Scripts take a set by name
  and refuse a seed outside it, so a demo can never be an evaluation episode and nothing is tuned
  on the figures that get reported.
- ``CELL_VERSION`` is bumped by any change to the cell that can move a success rate (physics,
  geometry, randomization, the judge). It is written into every demo store, checkpoint and results
  file; evaluating a checkpoint trained on another cell version is refused unless asked for.

Usage::

    from diffusion_policy.env.sim_protocol import CELL_VERSION, seed_range, check_seeds
    lo, hi = seed_range("test")              # 1_000_000, 2_000_000
    check_seeds("test", range(lo, lo + 50), "eval_sim --seed")
"""
from __future__ import annotations

from typing import Iterable

# 1: the cell up to the judge refactor (evaluated on seeds 100000+, which it was also tuned on).
# 2: one judge (ScoreConfig), collisions, randomization presets, calibrated grip, seed sets.
# 3: v2's physics, judge and seeds with the fast cell's settings as the defaults (a stiff servo
#    ramped at 250 Hz, plant-air jaws, the timed swing-shaped rehang, the 4x brisk expert; the
#    settings of config/sim_preset/fast.yaml); config/sim_preset/v2.yaml gives v2's settings.
CELL_VERSION = 3

SEED_SETS: dict[str, tuple[int, int]] = {
    "demo": (0, 100_000),  # demonstrations (exemplar e: seed + e * 10_000, attempts continue upwards)
    "dev": (100_000, 1_000_000),  # tuning, in-training rollouts, ablations (the old evaluation seeds)
    "test": (1_000_000, 2_000_000),  # reported figures only
}


def seed_range(name: str) -> tuple[int, int]:
    """``[low, high)`` of a named seed set."""
    if name not in SEED_SETS:
        raise ValueError(f"unknown seed set {name!r}; valid: {', '.join(SEED_SETS)}")
    return SEED_SETS[name]


def first_seed(name: str) -> int:
    return seed_range(name)[0]


def seed_set_of(seed: int) -> str | None:
    """The set a seed belongs to (None: outside all of them)."""
    for name, (lo, hi) in SEED_SETS.items():
        if lo <= int(seed) < hi:
            return name
    return None


def check_seeds(name: str, seeds: Iterable[int], what: str) -> None:
    """Raise one line if any seed lies outside the named set."""
    lo, hi = seed_range(name)
    bad = [int(s) for s in seeds if not lo <= int(s) < hi]
    if bad:
        other = seed_set_of(bad[0])
        raise ValueError(f"{what}: seed {bad[0]} is not in the {name!r} seed set [{lo}, {hi})"
                         + (f" (it belongs to {other!r})" if other else "")
                         + f"; pick a first seed in [{lo}, {hi}) or choose another seed set")


def check_cell_version(found, source: str, allow_mismatch: bool = False, what: str = "checkpoint") -> str | None:
    """Compare a recorded cell version with this one. Returns a warning line when they differ and
    ``allow_mismatch`` is set; raises otherwise. ``found=None`` (recorded before versions were kept)
    counts as version 1."""
    v = 1 if found is None else int(found)
    if v == CELL_VERSION:
        return None
    msg = (f"{source}: {what} was made on simulated cell version {v}, this is version {CELL_VERSION}; "
           f"its figures would not be comparable")
    if allow_mismatch:
        return msg + " (evaluating anyway, as asked)"
    raise ValueError(msg + "; retrain on this cell, or pass --allow-cell-version-mismatch to evaluate anyway")
