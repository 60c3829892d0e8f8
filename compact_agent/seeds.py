"""The named episode-seed ranges: which seeds train, which select, which tune and which report.

Every episode of a recipe is seeded inside the range of its purpose, and the ranges are disjoint, so a
published figure (the `report` range) was never looked at by a choice: data and DAgger seeds train, the
`validation` range selects checkpoints inside a run, the `test` range is where settings were tuned, and
`ppo` seeds PPO's own training episodes. docs/contracts.md lists the same table (a test checks it).
"""

from __future__ import annotations

SEED_RANGES: dict[str, range] = {
    "data": range(0, 50_000),  # expert datasets (dataset.seed)
    "dagger": range(50_000, 100_000),  # DAgger rounds' episodes (dagger.seed)
    "test": range(100_000, 200_000),  # tuning: every setting chosen so far was chosen here
    "validation": range(200_000, 300_000),  # model selection inside a run (ppo.val_seed)
    "report": range(300_000, 400_000),  # published figures only; never used for a choice
    "ppo": range(1_000_000, 2_000_000),  # PPO's training episodes
}


def _check_disjoint(ranges: dict[str, range]) -> None:
    items = sorted(ranges.items(), key=lambda kv: kv[1].start)
    for (a, ra), (b, rb) in zip(items, items[1:], strict=False):
        if ra.stop > rb.start:
            raise ValueError(f"seed ranges {a!r} {ra.start}..{ra.stop - 1} and {b!r} {rb.start}..{rb.stop - 1} "
                             "overlap; expected disjoint ranges")


_check_disjoint(SEED_RANGES)


def range_of(seed: int) -> str | None:
    """The name of the range that holds `seed`, or None."""
    return next((name for name, r in SEED_RANGES.items() if seed in r), None)


def check_seeds(key: str, start: int, count: int, allowed: tuple[str, ...]) -> None:
    """Refuse `count` seeds from `start` unless they all lie in one of the `allowed` ranges (ValueError naming `key`)."""
    if count <= 0:
        return
    stop = start + count
    for name in allowed:
        r = SEED_RANGES[name]
        if r.start <= start and stop <= r.stop:
            return
    where = range_of(start)
    spans = " or ".join(f"{n} {SEED_RANGES[n].start}..{SEED_RANGES[n].stop - 1}" for n in allowed)
    found = f"start in the {where!r} range" if where else "start outside every named range"
    raise ValueError(f"{key}: seeds {start}..{stop - 1} ({count} episodes) {found}; expected all of them inside "
                     f"{spans} (docs/contracts.md, 'Seed ranges')")


def ppo_seed(recipe_seed: int, iteration: int) -> int:
    """The seed of PPO's training envs when collection (re)starts at `iteration`: inside the ppo range.

    Env copies add their index to it (torchrl's `set_seed`) and Ray collectors 1,000 each; the top 100,000
    seeds of the range are left for those offsets."""
    r = SEED_RANGES["ppo"]
    return r.start + (10_000 * recipe_seed + 100 * iteration) % (len(r) - 100_000)
