"""What every learner declares and offers: the frozen :class:`LearnerSpec` and the
:class:`Learner` Protocol. The learner service and the in-process loop read nothing else.

A learner is pure: it takes checked batches (or whole episodes, see ``data_kind``), says when it
is ready, updates, and hands out its variables as a policy's weights. The rules it relies on -
which rows reach it, how much the actors play per version - are declared in its spec and kept
by its host, not probed with ``getattr``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np

from shared.bus.messages import TransitionBatch

DataKind = Literal["transitions", "episodes"]
Pacing = Literal["rows", "episodes"]
Params = dict[str, np.ndarray]

# The weights meta keys that tell actors their share of a version (docs/protocol.md).
PACING_META = {"rows": "rows_per_version", "episodes": "episodes_per_version"}


@dataclass(frozen=True)
class LearnerSpec:
    """What a learner needs of its host.

    - ``on_policy``: the host passes on only the rows played by the current version and counts
      the rest as ``stale``.
    - ``pacing``/``per_version``: the actors play ``per_version`` rows or episodes per version in
      all, then wait for the next one (an on-policy batch, or LSPI's batch of episodes); None:
      actors play freely.
    - ``data_kind``: ``transitions`` - each checked batch as it comes; ``episodes`` - only whole
      episodes, assembled by the host from the batches that carry them.
    - ``deltas``: :meth:`Learner.delta` gives the rows changed since the last call, which the
      host pushes instead of the whole weights (a large table).
    - ``extras``: the batch extras the learner needs (PPO: the behaviour policy's ``logp``).
    - ``max_policy_lag``: an off-policy learner that corrects for the lag of the versions that
      played its rows (APPO's V-trace): the host drops, and counts as ``lagged``, rows more than
      this many versions behind, and keeps a histogram of every row's lag. None: no lag limit.
    """

    name: str
    on_policy: bool
    data_kind: DataKind = "transitions"
    pacing: Pacing | None = None
    per_version: int | None = None
    deltas: bool = False
    extras: tuple[str, ...] = ()
    max_policy_lag: int | None = None

    def __post_init__(self) -> None:
        if (self.pacing is None) != (self.per_version is None):
            raise ValueError("pacing and per_version go together")
        if self.per_version is not None and self.per_version < 1:
            raise ValueError(f"per_version must be at least 1, got {self.per_version}")
        if self.max_policy_lag is not None and (self.on_policy or self.max_policy_lag < 0):
            raise ValueError("max_policy_lag is for off-policy learners, and at least 0")

    def pacing_meta(self) -> dict[str, int]:
        """The weights meta that paces the actors, if any."""
        if self.pacing is None or self.per_version is None:
            return {}
        return {PACING_META[self.pacing]: int(self.per_version)}


@runtime_checkable
class Learner(Protocol):
    """The interface the learner service hosts (``mypy`` checks each algorithm against it)."""

    @property
    def spec(self) -> LearnerSpec: ...

    def observe(self, batch: TransitionBatch) -> int:
        """Take one checked batch (one whole episode, for ``data_kind = "episodes"``); the rows
        it used. ``ValueError`` if the learner refuses it (nothing kept)."""
        ...

    def ready(self) -> bool: ...

    def update(self) -> dict[str, float]:
        """One update; its metrics."""
        ...

    def variables(self) -> tuple[Params, dict[str, Any]]:
        """The acting policy's weights: params and meta (``family`` names the policy)."""
        ...

    def delta(self) -> Params | None:
        """The params changed since the last call (``spec.deltas``), else None."""
        ...

    def save(self) -> dict[str, Any]: ...

    def restore(self, state: Mapping[str, Any]) -> None: ...


def published_meta(learner: Learner) -> dict[str, Any]:
    """The meta a learner's weights go out with: its own, and the spec's pacing."""
    _, meta = learner.variables()
    return {**meta, **learner.spec.pacing_meta()}
