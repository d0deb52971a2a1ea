"""A Q-table too large to ship whole, and the policy that acts from it.

The sonar navigation table has 4^7 * 9^2 states * 3 actions (about 4 M values, 16 MB as
float32), and the paper starts it *uniformly random* in [-1, 1]. Almost all rows are never
visited, so a row that was never written is not stored: its value is a pure function of
``(init_seed, row)`` (:func:`initial_q`, a counter-based hash), and the table is exactly
``initial values`` + ``the rows written so far``. That makes three wire forms:

- the *snapshot*: every written row (``params = {"rows": int64[n], "values": float32[n, A]}``),
  which with ``meta["init_seed"]`` is the whole table, bit for bit;
- the *delta*: the rows written since the last version, in a
  :class:`shared.bus.messages.WeightsDelta` (:func:`apply_delta` merges it into a snapshot);
- the dense table, never sent; ``make bench`` reports its size next to the other two.

``meta`` holds ``{"family": "q_table", "task": <task name>, "n_states", "n_actions",
"init_seed", "init_low", "init_high", "epsilon", "temperature"}``. :class:`QTablePolicy` acts
from the task's discrete state (``TaskSpec.discrete_state``) of each observation.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from typing import Any

import numpy as np

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)


def _splitmix64(x: np.ndarray) -> np.ndarray:
    """SplitMix64's finaliser over a uint64 array (wrapping arithmetic, as in the reference)."""
    with np.errstate(over="ignore"):
        x = x + _GOLDEN
        x = (x ^ (x >> np.uint64(30))) * _MIX1
        x = (x ^ (x >> np.uint64(27))) * _MIX2
        return x ^ (x >> np.uint64(31))


def initial_q(
    init_seed: int, rows: np.ndarray, n_actions: int, low: float = -1.0, high: float = 1.0
) -> np.ndarray:
    """The never-written values of ``rows``: uniform in [low, high), fixed by ``init_seed``."""
    rows = np.asarray(rows, dtype=np.uint64).reshape(-1, 1)
    cells = rows * np.uint64(n_actions) + np.arange(n_actions, dtype=np.uint64)
    seed_mix = _splitmix64(np.asarray([init_seed & 0xFFFFFFFFFFFFFFFF], dtype=np.uint64))
    bits = _splitmix64(cells ^ seed_mix)
    unit = (bits >> np.uint64(11)).astype(np.float64) * (1.0 / (1 << 53))  # [0, 1), 53 bits
    return (low + (high - low) * unit).astype(np.float32)


class SparseQTable:
    """Q(s, a) for ``n_states`` states: written rows in a dict, the rest from :func:`initial_q`."""

    def __init__(
        self,
        n_states: int,
        n_actions: int,
        init_seed: int,
        init_low: float = -1.0,
        init_high: float = 1.0,
    ) -> None:
        if n_states <= 0 or n_actions <= 0:
            raise ValueError("a Q-table needs at least one state and one action")
        self.n_states, self.n_actions = int(n_states), int(n_actions)
        self.init_seed, self.init_low, self.init_high = int(init_seed), init_low, init_high
        self.written: dict[int, np.ndarray] = {}  # row -> float64 [n_actions]
        self.changed: set[int] = set()  # rows written since mark_published()

    def row(self, state: int) -> np.ndarray:
        """Q(state, .) as a read-only view (a float64 copy of the initial values if unwritten)."""
        stored = self.written.get(state)
        if stored is not None:
            return stored
        self._check(state)
        return initial_q(
            self.init_seed, np.array([state]), self.n_actions, self.init_low, self.init_high
        )[0].astype(np.float64)

    def set(self, state: int, action: int, value: float) -> None:
        row = self.written.get(state)
        if row is None:
            row = self.row(state).copy()
            self.written[state] = row
        row[action] = value
        self.changed.add(state)

    def max_value(self, state: int) -> float:
        return float(np.max(self.row(state)))

    def _check(self, state: int) -> None:
        if not 0 <= state < self.n_states:
            raise ValueError(f"state {state} outside [0, {self.n_states})")

    # -- wire forms ---------------------------------------------------------------------------
    def _pack(self, rows: Iterable[int]) -> dict[str, np.ndarray]:
        order = np.array(sorted(rows), dtype=np.int64)
        values = np.zeros((len(order), self.n_actions), dtype=np.float32)
        for i, state in enumerate(order):
            values[i] = self.written[int(state)]
        return {"rows": order, "values": values}

    def snapshot(self) -> dict[str, np.ndarray]:
        """Every written row: with the init seed, the whole table."""
        return self._pack(self.written)

    def delta(self) -> dict[str, np.ndarray]:
        """The rows written since the last :meth:`mark_published`."""
        return self._pack(self.changed)

    def mark_published(self) -> None:
        self.changed.clear()

    def load(self, params: Mapping[str, np.ndarray]) -> None:
        """Replace the written rows with a snapshot's (a delta's rows are merged instead)."""
        self.written.clear()
        self.merge(params)
        self.changed.clear()

    def merge(self, params: Mapping[str, np.ndarray]) -> None:
        rows, values = check_rows(params, self.n_states, self.n_actions)
        for state, value in zip(rows.tolist(), values, strict=True):
            self.written[state] = value.astype(np.float64)
            self.changed.add(state)

    def dense_nbytes(self) -> int:
        """Size of the table as one float32 array: what a naive learner would publish."""
        return self.n_states * self.n_actions * 4


def check_rows(
    params: Mapping[str, np.ndarray], n_states: int, n_actions: int
) -> tuple[np.ndarray, np.ndarray]:
    """``(rows, values)`` of a snapshot or delta; ``ValueError`` if they do not fit the table."""
    try:
        rows, values = np.asarray(params["rows"]), np.asarray(params["values"])
    except KeyError as exc:
        raise ValueError(f"q_table params need {exc.args[0]!r}") from None
    if rows.ndim != 1 or rows.dtype.kind not in "iu":
        raise ValueError(f"q_table rows must be a 1-D integer array, got {rows.dtype}{rows.shape}")
    if values.shape != (len(rows), n_actions):
        raise ValueError(
            f"q_table values have shape {values.shape}, expected ({len(rows)}, {n_actions})"
        )
    if len(rows) and (rows.min() < 0 or rows.max() >= n_states):
        raise ValueError(f"q_table rows outside [0, {n_states})")
    if not np.all(np.isfinite(values)):
        raise ValueError("q_table values hold NaN or inf")
    return rows.astype(np.int64), values


def apply_delta(
    params: Mapping[str, np.ndarray], delta: Mapping[str, np.ndarray], meta: Mapping[str, Any]
) -> dict[str, np.ndarray]:
    """The snapshot of the next version: ``params`` (a snapshot) with ``delta``'s rows merged."""
    n_states, n_actions = int(meta["n_states"]), int(meta["n_actions"])
    old_rows, old_values = check_rows(params, n_states, n_actions)
    new_rows, new_values = check_rows(delta, n_states, n_actions)
    keep = ~np.isin(old_rows, new_rows)
    rows = np.concatenate([old_rows[keep], new_rows])
    values = np.concatenate([old_values[keep], new_values.astype(np.float32)])
    order = np.argsort(rows, kind="stable")
    return {"rows": rows[order], "values": values[order]}


def sigmoid_action_probs(q_row: np.ndarray, temperature: float) -> np.ndarray:
    """The paper's rule (Table 2): P(a) proportional to 1 / (1 + exp(-Q(s, a))).

    Taken literally it is blind to scale: once every Q exceeds about +5, all actions get
    P ~ 1/3 however different they are. So Q is shifted by the row's maximum and divided by
    ``temperature`` first: the best action keeps sigmoid(0) = 1/2 and an action ``temperature``
    worse gets sigmoid(-1) ~ 0.27 of it.
    """
    z = (np.asarray(q_row, np.float64) - np.max(q_row)) / temperature
    weights = 1.0 / (1.0 + np.exp(-z))
    return weights / weights.sum()


def boltzmann_action_probs(utility: np.ndarray, temperature: float) -> np.ndarray:
    """P(a) proportional to exp(utility(a) / temperature), shifted by the max so it never
    overflows; a temperature of 0 (or below 1e-9) is greedy, ties shared evenly."""
    utility = np.asarray(utility, np.float64)
    if temperature <= 1e-9:
        weights = (utility == utility.max()).astype(np.float64)
    else:
        weights = np.exp((utility - utility.max()) / temperature)
    return weights / weights.sum()


def explore(q_row: np.ndarray, epsilon: float, temperature: float, rng: np.random.Generator) -> int:
    """A random move with probability ``epsilon``, otherwise the sigmoid rule."""
    n = len(q_row)
    if rng.random() < epsilon:
        return int(rng.integers(n))
    return int(rng.choice(n, p=sigmoid_action_probs(q_row, temperature)))


StateIndex = Callable[[np.ndarray], np.ndarray]


ActionMask = Callable[[np.ndarray], np.ndarray]
RULES = ("sigmoid", "boltzmann")


class QTablePolicy:
    """Acts from a published Q-table snapshot: greedy, or exploring.

    ``meta["objective"]`` is ``"reward"`` (the default: Q are returns, higher is better) or
    ``"cost"`` (Q are costs-to-go, lower is better). ``meta["rule"]`` picks the exploration:
    ``"sigmoid"`` (:func:`explore`, the sonar thesis's) or ``"boltzmann"``
    (:func:`boltzmann_action_probs` at ``meta["temperature"]``). Where the task has an
    ``action_mask``, only the actions it admits are ever chosen.
    """

    def __init__(
        self,
        table: SparseQTable,
        state_index: StateIndex,
        epsilon: float,
        temperature: float,
        minimize: bool = False,
        rule: str = "sigmoid",
        action_mask: ActionMask | None = None,
    ) -> None:
        if rule not in RULES:
            raise ValueError(f"unknown exploration rule {rule!r}; known: {RULES}")
        self.table, self.state_index = table, state_index
        self.epsilon, self.temperature = epsilon, temperature
        self.minimize, self.rule, self.action_mask = minimize, rule, action_mask

    @classmethod
    def from_weights(
        cls, params: Mapping[str, np.ndarray], meta: Mapping[str, Any]
    ) -> QTablePolicy:
        from shared.tasks import get_task  # the task says how an observation becomes a state

        task = get_task(str(meta.get("task")))
        if task.discrete_state is None:
            raise ValueError(f"task {task.name!r} has no discrete state for a Q-table")
        n_states, n_actions = int(meta["n_states"]), int(meta["n_actions"])
        if n_states != task.discrete_state.n_states:
            raise ValueError(
                f"table has {n_states} states, task {task.name!r} {task.discrete_state.n_states}"
            )
        table = SparseQTable(
            n_states,
            n_actions,
            int(meta["init_seed"]),
            float(meta.get("init_low", -1.0)),
            float(meta.get("init_high", 1.0)),
        )
        table.load(params)
        objective = meta.get("objective", "reward")
        if objective not in ("reward", "cost"):
            raise ValueError(f"meta['objective'] must be 'reward' or 'cost', got {objective!r}")
        return cls(
            table,
            task.discrete_state.index,
            float(meta.get("epsilon", 0.0)),
            float(meta.get("temperature", 1.0)),
            minimize=objective == "cost",
            rule=str(meta.get("rule", "sigmoid")),
            action_mask=task.action_mask,
        )

    def q_values(self, obs: np.ndarray) -> np.ndarray:
        state = int(np.asarray(self.state_index(np.asarray(obs)[None]))[0])
        return self.table.row(state)

    def select_action(
        self, obs: np.ndarray, rng: np.random.Generator, deterministic: bool = False
    ) -> tuple[int, float]:
        utility = self.q_values(obs) * (-1.0 if self.minimize else 1.0)
        allowed = np.arange(len(utility))
        if self.action_mask is not None:
            mask = np.asarray(self.action_mask(np.asarray(obs)), bool)
            if mask.any():
                allowed = np.flatnonzero(mask)
        utility = utility[allowed]
        if deterministic:
            return int(allowed[int(np.argmax(utility))]), 0.0
        if self.rule == "boltzmann":
            if rng.random() < self.epsilon:
                return int(rng.choice(allowed)), 0.0
            probs = boltzmann_action_probs(utility, self.temperature)
            return int(allowed[int(rng.choice(len(allowed), p=probs))]), 0.0
        return int(allowed[explore(utility, self.epsilon, self.temperature, rng)]), 0.0
