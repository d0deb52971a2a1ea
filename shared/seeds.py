"""Seed roles: which episodes a number may be used for (issue 27, "never choose on the episodes
you report").

Every seeded evaluation plays episodes ``seed, seed + 1, ..., seed + n - 1`` (shared/evaluation).
Each role owns one disjoint range of those numbers:

- ``train``, 0 to 999,999: anything that shapes a policy, or is shown only as a training figure;
- ``select``, 1,000,000 to 1,999,999: every choice (``zenrl tune``, choosing among runs or
  variants);
- ``report``, 2,000,000 to 2,999,999: the figures a result table reports (``zenrl eval`` and
  ``zenrl match`` play them by default).

A choice refuses ``report`` seeds; a report says which role its seeds had. A job's actors seed
their first training episode with a 32-bit draw (:func:`training_env_seed`) that skips the
``select`` and ``report`` ranges, so no training episode starts as a chosen or reported one; the
studies' online trials and training phases draw theirs the same way (:func:`training_seeds`).
"""

from __future__ import annotations

from enum import StrEnum

import numpy as np


class SeedRole(StrEnum):
    TRAIN = "train"
    SELECT = "select"
    REPORT = "report"


RANGES: dict[SeedRole, range] = {
    SeedRole.TRAIN: range(0, 1_000_000),
    SeedRole.SELECT: range(1_000_000, 2_000_000),
    SeedRole.REPORT: range(2_000_000, 3_000_000),
}


def first_seed(role: SeedRole) -> int:
    """Where a command playing ``role`` seeds starts by default."""
    return RANGES[role].start


def last_seed(seed: int, episodes: int) -> int:
    """The last seed ``episodes`` episodes from ``seed`` play (the first, for none)."""
    return seed + max(episodes, 1) - 1


def role_of(seed: int, episodes: int) -> SeedRole | None:
    """The role whose range holds every seed of ``seed .. seed + episodes - 1``; None where they
    lie outside every range or straddle two."""
    last = last_seed(seed, episodes)
    for role, seeds in RANGES.items():
        if seed in seeds and last in seeds:
            return role
    return None


def _describe(role: SeedRole) -> str:
    seeds = RANGES[role]
    return f"{role.value} seeds are {seeds.start}..{seeds.stop - 1}"


def reaches_report_seeds(seed: int, episodes: int) -> str | None:
    """Why ``episodes`` episodes from ``seed`` may not choose: they include report seeds (the
    reason, naming the ranges); None where they do not."""
    last = last_seed(seed, episodes)
    report = RANGES[SeedRole.REPORT]
    if seed <= report.stop - 1 and last >= report.start:
        return (
            f"chooses, and seeds {seed}..{last} include report seeds "
            f"({_describe(SeedRole.REPORT)}): choose on select seeds, e.g. --seed "
            f"{first_seed(SeedRole.SELECT)}"
        )
    return None


def check_choice_seeds(seed: int, episodes: int, what: str) -> SeedRole:
    """The role of the seeds a choice (``what``) plays; ``ValueError`` naming the ranges where
    any of them is a ``report`` seed, or they lie in no single role's range."""
    role = role_of(seed, episodes)
    last = last_seed(seed, episodes)
    problem = reaches_report_seeds(seed, episodes)
    if problem:
        raise ValueError(f"{what} {problem}")
    if role is None:
        raise ValueError(
            f"{what}: seeds {seed}..{last} lie in no one role's range "
            f"({'; '.join(_describe(r) for r in SeedRole)})"
        )
    return role


def training_seeds(seed_seq: np.random.SeedSequence, n: int) -> list[int]:
    """``n`` 32-bit seeds for training episodes, drawn from ``seed_seq``: its first ``n`` draws,
    each one that lies in the select or report range replaced by the next later draw that does
    not. So a draw outside them keeps its place (the same seeds as a plain ``generate_state(n)``
    wherever no draw was held out), and a rerun draws the same seeds."""
    held_out = range(RANGES[SeedRole.SELECT].start, RANGES[SeedRole.REPORT].stop)
    # Each draw lands in the held-out 2M of 2**32 with p < 0.0005: a few spares cover n draws.
    spares = 8 + n // 256
    while True:
        draws = [int(d) for d in seed_seq.generate_state(n + spares)]
        replacements = iter(d for d in draws[n:] if d not in held_out)
        try:
            return [d if d not in held_out else next(replacements) for d in draws[:n]]
        except StopIteration:  # more held-out draws than spares (never seen): draw more
            spares *= 2


def training_env_seed(seed_seq: np.random.SeedSequence) -> int:
    """A 32-bit env seed for an actor's training episodes, drawn from ``seed_seq``: its first
    draw that lies in neither the select nor the report range (the draws are the same on a
    rerun, so a job stays reproducible)."""
    return training_seeds(seed_seq, 1)[0]
