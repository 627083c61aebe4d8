"""Seed ranges of the simulated domain, in one place.

Every seeded thing the project draws for learning or scoring (randomised scenes, motion
seeds of training renders, the posture prior) takes its seed from one of three disjoint
ranges:

- `TRAIN_SEEDS`: what training tools fit on (ring classifier, glove colour model, prior).
- `VALIDATION_SEEDS`: what a developer tunes thresholds and methods on.
- `TEST_SEEDS`: what evaluations report. Never tune on them.

Evaluation commands default to `TEST_SEEDS`, training tools to `TRAIN_SEEDS`. The default
(non-randomised) scene keeps its historical seeds (evaluation seed 7, prior seed 1000).
"""

from __future__ import annotations

TRAIN_SEEDS = range(1000, 2000)
VALIDATION_SEEDS = range(2000, 3000)
TEST_SEEDS = range(3000, 4000)

SEED_RANGES = {"train": TRAIN_SEEDS, "validation": VALIDATION_SEEDS, "test": TEST_SEEDS}


def seed_split(seed: int) -> str | None:
    """'train', 'validation' or 'test' for a seed in one of the ranges, else None."""
    for name, r in SEED_RANGES.items():
        if int(seed) in r:
            return name
    return None


def require_split(seeds, split: str, what: str) -> None:
    """ValueError unless every seed of `seeds` is in the `split` range (for tools that must
    not mix training and test data)."""
    r = SEED_RANGES[split]
    bad = [int(s) for s in seeds if int(s) not in r]
    if bad:
        raise ValueError(f"{what}: seed(s) {bad[:5]} outside the {split} range "
                         f"{r.start}..{r.stop - 1} (sim/seeds.py)")


__all__ = ["SEED_RANGES", "TEST_SEEDS", "TRAIN_SEEDS", "VALIDATION_SEEDS", "require_split", "seed_split"]
