"""Where an actor's wall-clock time goes, in a few named buckets.

The buckets the actor fills (``actor.py``): ``env`` (steps and resets), ``policy`` (choosing the
action), ``record`` (writing the row into the batch), ``bus`` (encoding and putting batches and
episode summaries, polling job events, taking and decoding new weights, the pool's liveliness
queries) and ``wait`` (idle at an on-policy quota until the learner's next version comes, which
is the learner's pace, not bus I/O). ``bench/netns_bus.py`` reports them across hosts.

Only the job's step loop is measured: joining (waiting for the first weights and a learner),
the first reset, and the last batch shipped when the job ends fall outside every bucket.
"""

from __future__ import annotations

from dataclasses import dataclass, field

BUCKETS = ("env", "policy", "record", "bus", "wait")


@dataclass
class TimeShares:
    seconds: dict[str, float] = field(default_factory=lambda: dict.fromkeys(BUCKETS, 0.0))

    def add(self, bucket: str, seconds: float) -> None:
        self.seconds[bucket] += seconds

    def total(self) -> float:
        return sum(self.seconds.values())

    def shares(self) -> dict[str, float]:
        """Each bucket's fraction of the measured time (all zero before any is measured)."""
        total = self.total()
        return {name: (value / total if total > 0 else 0.0) for name, value in self.seconds.items()}

    def since(self, earlier: TimeShares) -> TimeShares:
        return TimeShares({k: v - earlier.seconds[k] for k, v in self.seconds.items()})

    def copy(self) -> TimeShares:
        return TimeShares(dict(self.seconds))

    def summary(self) -> str:
        return ", ".join(f"{name} {100 * share:.0f}%" for name, share in self.shares().items())
