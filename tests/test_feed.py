"""How batches reach a learner (issue 24): the one batch check bound to the job's spaces
(:class:`BatchCheck`), the one episode assembler (:class:`EpisodeAssembler`), the feed that
strings them together (:class:`LearnerFeed`), the :class:`LearnerSpec` each learner declares,
and every registered algorithm, built on its experiments' task, being a :class:`Learner`."""

from __future__ import annotations

import dataclasses
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from shared.algorithms.base import PACING_META, Learner, LearnerSpec, Params, published_meta
from shared.algorithms.feed import (
    MAX_PARTIAL_EPISODES,
    BatchCheck,
    EpisodeAssembler,
    LearnerFeed,
)
from shared.algorithms.registry import ALGORITHMS, build_algorithm
from shared.bus.codec import DecodeError
from shared.bus.messages import TransitionBatch
from shared.experiment import Experiment, load_experiment
from shared.tasks import get_task
from tests.fakes import Fed, TransitionRows

ROOT = Path(__file__).resolve().parents[1]
OBS = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
DISCRETE = gym.spaces.Discrete(4)
BOX = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)


def rows(
    n: int = 4,
    *,
    episode: int | np.ndarray = 0,
    steps: np.ndarray | None = None,
    end: np.ndarray | None = None,
    action: np.ndarray | None = None,
    obs_shape: tuple[int, ...] = (3,),
    run_id: str = "run",
    extras: dict[str, np.ndarray] | None = None,
) -> TransitionRows:
    """``n`` rows of one episode (or of ``episode`` per row); obs[i, 0] is the step index, so
    the order of the rows shows; ``end``: the rows that end their episode (terminated)."""
    steps = np.arange(n, dtype=np.int64) if steps is None else np.asarray(steps, np.int64)
    obs = np.zeros((n, *obs_shape), np.float32)
    if n:
        obs.reshape(n, -1)[:, 0] = steps
    return TransitionRows(
        obs=obs,
        action=np.zeros(n, np.int64) if action is None else action,
        reward=steps.astype(np.float32),
        next_obs=obs + 1,
        terminated=np.zeros(n, bool) if end is None else np.asarray(end, bool),
        truncated=np.zeros(n, bool),
        episode_id=np.broadcast_to(np.asarray(episode, np.int64), (n,)).copy(),
        step_index=steps,
        run_id=run_id,
        extras={} if extras is None else extras,
    )


def ending(n: int, **kwargs: Any) -> TransitionRows:
    """``n`` rows of one episode, the last one ending it."""
    return rows(n, end=np.arange(n) == n - 1, **kwargs)


def piece(whole: TransitionRows, part: slice) -> TransitionRows:
    """Rows ``part`` of ``whole`` (extras too)."""
    arrays = {
        f.name: getattr(whole, f.name)[part]
        for f in dataclasses.fields(whole)
        if isinstance(getattr(whole, f.name), np.ndarray)
    }
    extras = {k: v[part] for k, v in whole.extras.items()}
    return dataclasses.replace(whole, **arrays, extras=extras)


# -- BatchCheck --------------------------------------------------------------------------------


def test_a_good_batch_passes_unchanged_discrete_and_box() -> None:
    batch = rows(5, action=np.array([0, 1, 2, 3, 0])).as_batch()
    assert BatchCheck(OBS, DISCRETE)(batch) is batch
    box_batch = rows(5, action=np.zeros((5, 2), np.float32)).as_batch()
    assert BatchCheck(OBS, BOX)(box_batch) is box_batch
    float64_actions = rows(2, action=np.zeros((2, 2), np.float64)).as_batch()
    assert BatchCheck(OBS, BOX)(float64_actions) is float64_actions  # any float kind
    empty = rows(0).as_batch()
    assert BatchCheck(OBS, DISCRETE)(empty) is empty  # no rows: no range to check


def test_a_learner_checks_its_schema_once_per_frame_layout(tmp_path: Path) -> None:
    """The job's batch check on frames (CartPole PPO's: obs (4,), Discrete(2), extras logp):
    the columns half once per layout that passes, again each time for one that does not; the
    data half on every batch; the reasons as for the map form, after the identity checks; a
    refused batch spends none of the budget and uses up its sequence number."""
    from bench.ingest_job import JOB_ID, encoded_batch, make_batch_arrays, make_job_learner
    from shared.bus import keys

    learner = make_job_learner(None, tmp_path)
    checked: list[int] = []
    check_columns = learner.feed.check.check_columns

    def counted(columns: Any) -> None:
        checked.append(1)
        check_columns(columns)

    learner.feed.check.check_columns = counted  # type: ignore[method-assign]
    good = make_batch_arrays(8, seed=0)
    seq = iter(range(100))

    def send(actor: str = "actor-0", **changes: Any) -> None:
        number = next(seq) if actor == "actor-0" else 0  # another sender numbers its own
        payload = encoded_batch(actor, "run0", number, {**good, **changes})
        learner.ingest(keys.transitions(JOB_ID, "actor-0"), payload)

    for _ in range(3):
        send()
    assert (learner.env_steps, len(checked)) == (24, 1)  # the good layout: checked once
    wide = np.zeros((8, 5), np.float32)
    send(obs=wide, next_obs=wide)
    send(obs=wide, next_obs=wide)
    send(extras={})
    send(actor="actor-1", obs=wide, next_obs=wide)  # another sender first: `sender`
    send(action=np.full(8, 2, np.int64))  # the good layout, data out of range
    send()
    assert learner.drops.as_dict() == {"shape": 3, "schema": 1, "sender": 1}
    assert len(checked) == 4  # the bad layouts each time they came, the good one once
    assert learner.env_steps == 32 and learner.algorithm.batches == 4
    assert learner.sequences.gaps == 0


@pytest.mark.parametrize("name", ["obs", "next_obs"])
def test_observations_of_another_shape_are_refused(name: str) -> None:
    good = rows(3)
    bad = dataclasses.replace(good, **{name: np.zeros((3, 4), np.float32)})
    with pytest.raises(ValueError, match=rf"batch {name} has shape \(3, 4\), expected \(3, 3\)"):
        BatchCheck(OBS, DISCRETE)(bad.as_batch())
    flat = dataclasses.replace(good, **{name: np.zeros(9, np.float32)})  # the right size, flat
    with pytest.raises(ValueError, match=name):
        BatchCheck(OBS, DISCRETE)(flat.as_batch())


def test_an_image_observation_space_is_checked_in_full() -> None:
    space = gym.spaces.Box(0.0, 1.0, (2, 3), np.float32)
    assert BatchCheck(space, DISCRETE)(rows(2, obs_shape=(2, 3)).as_batch())
    with pytest.raises(ValueError, match="obs"):
        BatchCheck(space, DISCRETE)(rows(2, obs_shape=(3, 2)).as_batch())


@pytest.mark.parametrize(
    ("action", "match"),
    [
        (np.array([0, 4, 1]), r"out of range \[0, 4\)"),
        (np.array([0, -1, 1]), r"out of range \[0, 4\)"),
        (np.zeros(3, np.float32), "expected int"),
        (np.zeros(3, bool), "expected int"),
        (np.zeros((3, 1), np.int64), "expected int"),
        (np.zeros(2, np.int64), "expected int"),
    ],
    ids=["above", "below", "float", "bool", "column", "rows"],
)
def test_discrete_actions_must_be_ints_in_the_space(action: np.ndarray, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        BatchCheck(OBS, DISCRETE)(rows(3, action=action).as_batch())


def test_a_discrete_space_that_starts_elsewhere_checks_its_own_range() -> None:
    check = BatchCheck(OBS, gym.spaces.Discrete(3, start=1))
    assert check(rows(3, action=np.array([1, 2, 3])).as_batch())
    for action in ([0, 1, 2], [1, 2, 4]):
        with pytest.raises(ValueError, match=r"out of range \[1, 4\)"):
            check(rows(3, action=np.array(action)).as_batch())


@pytest.mark.parametrize(
    ("action", "match"),
    [
        (np.zeros((3, 2), np.int64), "expected float"),
        (np.zeros((3, 3), np.float32), "expected float"),
        (np.zeros(3, np.float32), "expected float"),
        (np.zeros((3, 2, 1), np.float32), "expected float"),
        (np.array([[0, 0], [np.nan, 0], [0, 0]], np.float32), "non-finite"),
        (np.array([[0, 0], [0, np.inf], [0, 0]], np.float32), "non-finite"),
    ],
    ids=["int", "wide", "flat", "deep", "nan", "inf"],
)
def test_box_actions_must_be_finite_floats_of_the_space_shape(
    action: np.ndarray, match: str
) -> None:
    with pytest.raises(ValueError, match=match):
        BatchCheck(OBS, BOX)(rows(3, action=action).as_batch())


def test_box_actions_outside_the_bounds_pass() -> None:
    """A Gaussian policy's draw may leave the box; the env clips it, the learner learns from
    what it drew (PPO's logp is of the unclipped action)."""
    batch = rows(1, action=np.array([[5.0, -7.0]], np.float32)).as_batch()
    assert BatchCheck(OBS, BOX)(batch) is batch


def test_other_action_spaces_cannot_be_checked() -> None:
    with pytest.raises(ValueError, match="Discrete or Box only"):
        BatchCheck(OBS, gym.spaces.MultiDiscrete([2, 2]))


def test_a_missing_extra_is_a_schema_fault_and_extras_must_be_finite_numbers() -> None:
    check = BatchCheck(OBS, DISCRETE, extras=("logp",))
    with pytest.raises(DecodeError) as refused:
        check(rows(3).as_batch())
    assert refused.value.reason == "schema" and "logp" in str(refused.value)
    good = rows(3, extras={"logp": np.zeros(3, np.float32)}).as_batch()
    assert check(good) is good
    assert check(rows(3, extras={"logp": np.zeros(3, np.int64)}).as_batch())  # numbers
    bad = {
        "column": np.zeros((3, 1), np.float32),
        "rows": np.zeros(2, np.float32),
        "bool": np.zeros(3, bool),
        "text": np.array(["a", "b", "c"]),
    }
    for name, column in bad.items():
        with pytest.raises(ValueError, match=r"extras\['logp'\] is .*expected numbers") as e:
            check(rows(3, extras={"logp": column}).as_batch())
        assert not isinstance(e.value, DecodeError), name  # data refused, not a schema fault
    with pytest.raises(ValueError, match=r"extras\['logp'\] has non-finite"):
        check(rows(3, extras={"logp": np.array([0.0, np.nan, 0.0], np.float32)}).as_batch())
    # An extra that nobody asked for is the actor's business.
    assert BatchCheck(OBS, DISCRETE)(rows(3, extras={"x": np.zeros((3, 5))}).as_batch())


# -- EpisodeAssembler --------------------------------------------------------------------------


def test_pieces_out_of_order_are_joined_in_step_order() -> None:
    whole = ending(7, extras={"logp": np.linspace(-1, 0, 7).astype(np.float32)})
    assembler = EpisodeAssembler()
    for seq, part in enumerate((slice(2, 4), slice(0, 2), slice(4, 6))):
        batch = dataclasses.replace(piece(whole, part).as_batch(), seq=seq)
        assert assembler.add(batch) == []
        assert len(assembler) == 1
    last = dataclasses.replace(piece(whole, slice(6, 7)).as_batch(), seq=9)
    (episode,) = assembler.add(last)
    assert len(assembler) == 0 and assembler.abandoned == 0
    assert isinstance(episode, TransitionBatch) and len(episode) == 7
    assert episode.step_index.tolist() == list(range(7))
    np.testing.assert_array_equal(episode.obs, whole.obs)  # every column in step order
    np.testing.assert_array_equal(episode.next_obs, whole.next_obs)
    np.testing.assert_array_equal(episode.reward, whole.reward)
    np.testing.assert_array_equal(episode.terminated, whole.terminated)
    np.testing.assert_array_equal(episode.extras["logp"], whole.extras["logp"])
    assert (episode.job_id, episode.actor_id, episode.run_id, episode.seq) == (
        "job",
        "actor",
        "run",
        9,
    )
    # It is a batch as a message would decode to: it passes the decoder's checks.
    TransitionBatch.from_map(episode.to_map())


def test_one_batch_may_end_one_episode_carry_another_whole_and_start_a_third() -> None:
    assembler = EpisodeAssembler()
    assert assembler.add(rows(2, episode=0).as_batch()) == []
    batch = rows(
        6,
        episode=np.array([0, 0, 1, 1, 2, 2]),
        steps=np.array([2, 3, 0, 1, 0, 1]),
        end=np.array([False, True, False, True, False, False]),
    ).as_batch()
    first, second = assembler.add(batch)
    assert first.episode_id.tolist() == [0] * 4 and first.step_index.tolist() == [0, 1, 2, 3]
    assert second.episode_id.tolist() == [1, 1] and second.step_index.tolist() == [0, 1]
    assert len(assembler) == 1  # episode 2 is under way
    truncated = dataclasses.replace(rows(1, episode=2, steps=np.array([2])), truncated=[True])
    (third,) = assembler.add(truncated.as_batch())  # a time limit ends an episode too
    assert third.step_index.tolist() == [0, 1, 2] and len(assembler) == 0


def test_episodes_of_two_runs_are_kept_apart() -> None:
    """Two actor runs number their episodes alike: (run, episode id) is the key."""
    a, b = ending(4, run_id="a"), ending(3, run_id="b")
    b.obs[:, 1] = 1.0  # tell b's rows apart
    assembler = EpisodeAssembler()
    assert assembler.add(piece(a, slice(0, 2)).as_batch()) == []
    assert assembler.add(piece(b, slice(0, 2)).as_batch()) == []
    assert len(assembler) == 2
    (from_b,) = assembler.add(piece(b, slice(2, 3)).as_batch())
    assert from_b.run_id == "b" and len(from_b) == 3 and np.all(from_b.obs[:, 1] == 1.0)
    (from_a,) = assembler.add(piece(a, slice(2, 4)).as_batch())
    assert from_a.run_id == "a" and len(from_a) == 4 and np.all(from_a.obs[:, 1] == 0.0)
    assert len(assembler) == 0


def test_past_max_partial_the_oldest_unfinished_episode_is_given_up() -> None:
    assembler = EpisodeAssembler(max_partial=2)
    for episode in range(3):  # three episodes under way, none ending
        assembler.add(rows(2, episode=episode).as_batch())
    assert len(assembler) == 2 and assembler.abandoned == 1
    # Episode 0 was given up: its ending piece comes out alone, without its first two rows.
    (late,) = assembler.add(rows(1, episode=0, steps=np.array([2]), end=[True]).as_batch())
    assert late.step_index.tolist() == [2]
    for episode in (1, 2):  # the others were kept whole
        (whole,) = assembler.add(rows(1, episode=episode, steps=[2], end=[True]).as_batch())
        assert whole.step_index.tolist() == [0, 1, 2]
    assert len(assembler) == 0 and assembler.abandoned == 1
    assert EpisodeAssembler().max_partial == MAX_PARTIAL_EPISODES


def test_an_empty_batch_assembles_nothing() -> None:
    assembler = EpisodeAssembler()
    assert assembler.add(rows(0).as_batch()) == [] and len(assembler) == 0


# -- LearnerFeed -------------------------------------------------------------------------------


class Recorder:
    """A learner that keeps every batch it is given."""

    def __init__(self, spec: LearnerSpec, refuse_obs: float | None = None) -> None:
        self._spec = spec
        self.refuse_obs = refuse_obs
        self.seen: list[TransitionBatch] = []

    @property
    def spec(self) -> LearnerSpec:
        return self._spec

    def observe(self, batch: TransitionBatch) -> int:
        if self.refuse_obs is not None and np.any(batch.obs == self.refuse_obs):
            raise ValueError("recorder refuses it")
        self.seen.append(batch)
        return len(batch)

    def ready(self) -> bool:
        return bool(self.seen)

    def update(self) -> dict[str, float]:
        return {}

    def variables(self) -> tuple[Params, dict[str, Any]]:
        return {}, {"family": "none"}

    def delta(self) -> Params | None:
        return None

    def save(self) -> dict[str, Any]:
        return {}

    def restore(self, state: Mapping[str, Any]) -> None:
        pass


def test_a_transitions_learner_gets_every_checked_batch_as_it_comes() -> None:
    learner = Recorder(LearnerSpec("t", on_policy=False))
    feed = LearnerFeed(learner, OBS, DISCRETE)
    assert feed.episodes is None
    first = rows(3).as_batch()  # no episode ends in it
    assert feed(first) == 3 and learner.seen == [first]
    second = rows(2, episode=1, end=[False, True]).as_batch()
    assert feed(second) == 2 and learner.seen == [first, second]
    with pytest.raises(ValueError, match="out of range"):
        feed(rows(2, action=np.array([0, 9])).as_batch())
    assert len(learner.seen) == 2  # a refused batch never reaches the learner


def test_an_episodes_learner_gets_only_whole_episodes() -> None:
    learner = Recorder(LearnerSpec("e", on_policy=False, data_kind="episodes"))
    feed = Fed(learner, OBS, DISCRETE)
    whole = ending(5)
    assert feed(piece(whole, slice(3, 4))) == 0 and feed(piece(whole, slice(0, 3))) == 0
    assert learner.seen == []  # nothing whole yet
    with pytest.raises(ValueError, match="obs"):  # refused by the check: not held either
        feed(dataclasses.replace(piece(whole, slice(4, 5)), obs=np.zeros((1, 2), np.float32)))
    assert learner.seen == [] and len(feed.feed.episodes) == 1
    assert feed(piece(whole, slice(4, 5))) == 5
    (episode,) = learner.seen
    assert episode.step_index.tolist() == list(range(5))
    np.testing.assert_array_equal(episode.obs, whole.obs)
    assert len(feed.feed.episodes) == 0
    two = rows(4, episode=np.array([1, 1, 2, 2]), steps=np.array([0, 1, 0, 1]), end=[0, 1, 0, 1])
    assert feed(two) == 4 and [len(e) for e in learner.seen[1:]] == [2, 2]


def test_the_feed_checks_the_extras_the_learner_declares() -> None:
    learner = Recorder(LearnerSpec("p", on_policy=True, extras=("logp",)))
    feed = LearnerFeed(learner, OBS, BOX)
    with pytest.raises(DecodeError) as refused:
        feed(rows(2, action=np.zeros((2, 2), np.float32)).as_batch())
    assert refused.value.reason == "schema" and learner.seen == []
    good = rows(2, action=np.zeros((2, 2), np.float32), extras={"logp": np.zeros(2)})
    assert feed(good.as_batch()) == 2


# -- LearnerSpec -------------------------------------------------------------------------------


def test_a_spec_paces_in_rows_or_episodes_or_not_at_all() -> None:
    assert LearnerSpec("x", True, pacing="rows", per_version=8).pacing_meta() == {
        "rows_per_version": 8
    }
    assert LearnerSpec("x", False, pacing="episodes", per_version=3).pacing_meta() == {
        "episodes_per_version": 3
    }
    assert LearnerSpec("x", False).pacing_meta() == {}
    assert set(PACING_META.values()) == {"rows_per_version", "episodes_per_version"}


@pytest.mark.parametrize(
    ("fields", "match"),
    [
        ({"pacing": "rows"}, "go together"),
        ({"pacing": "episodes"}, "go together"),
        ({"per_version": 5}, "go together"),
        ({"pacing": "rows", "per_version": 0}, "at least 1"),
    ],
)
def test_pacing_and_per_version_go_together(fields: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        LearnerSpec("x", True, **fields)


def test_a_spec_is_frozen_and_its_pacing_goes_out_with_the_weights() -> None:
    spec = LearnerSpec("x", True, pacing="rows", per_version=4)
    with pytest.raises(dataclasses.FrozenInstanceError):
        spec.per_version = 5  # type: ignore[misc]
    assert published_meta(Recorder(spec)) == {"family": "none", "rows_per_version": 4}
    assert published_meta(Recorder(LearnerSpec("y", False))) == {"family": "none"}


# -- every algorithm is a Learner ----------------------------------------------------------------


def experiment_files() -> list[Path]:
    """The experiment files under experiments/, at any depth (sweep files are not)."""
    found = []
    for path in sorted((ROOT / "experiments").rglob("*.toml")):
        with open(path, "rb") as handle:
            if "algorithm" in tomllib.load(handle):
                found.append(path)
    return found


# Recorded at build time, and as costly as a few episodes each: fewer build the same way.
FEWER = {"demonstrations": 2, "lessons": 1}


def cheaper(experiment: Experiment) -> Experiment:
    config = dict(experiment.algorithm.config)
    for key, most in FEWER.items():
        if config.get(key, 0) > most:
            config[key] = most
    algorithm = experiment.algorithm.model_copy(update={"config": config})
    return experiment.model_copy(update={"algorithm": algorithm})


def experiment_for(name: str) -> Experiment:
    """The first experiment file that trains ``name``; for an algorithm no file trains, the
    first that trains a sibling built by the same factory (ARTDP, RTQL: ADP's khepera), with
    the algorithm's default config."""
    experiments = [load_experiment(path) for path in experiment_files()]
    for experiment in experiments:
        if experiment.algorithm.name == name:
            return cheaper(experiment)
    build = ALGORITHMS[name]().build
    for experiment in experiments:
        other = experiment.algorithm.name
        if other in ALGORITHMS and ALGORITHMS[other]().build is build:
            algorithm = experiment.algorithm.model_copy(update={"name": name, "config": {}})
            return experiment.model_copy(update={"algorithm": algorithm})
    raise AssertionError(f"no experiment file trains {name!r} or a sibling of it")


def test_the_experiment_files_are_found_in_their_subfolders() -> None:
    files = experiment_files()
    assert len(files) >= 8
    names = {load_experiment(path).algorithm.name for path in files}
    assert names <= set(ALGORITHMS)


@pytest.mark.parametrize("name", sorted(ALGORITHMS))
def test_each_registered_algorithm_built_on_its_task_is_a_learner(name: str) -> None:
    experiment = experiment_for(name)
    env = get_task(experiment.task).make_env(**experiment.task_args)
    try:
        learner = build_algorithm(experiment, env.observation_space, env.action_space)
        assert isinstance(learner, Learner)
        assert isinstance(learner.spec, LearnerSpec) and learner.spec.name == name
        params, meta = learner.variables()
        assert isinstance(meta["family"], str) and params
        for key in PACING_META.values():  # the spec's pacing, not the learner's meta
            assert key not in meta
        assert published_meta(learner) == {**meta, **learner.spec.pacing_meta()}
        LearnerFeed(learner, env.observation_space, env.action_space)  # its spaces check
    finally:
        env.close()


def test_the_protocol_check_can_fail() -> None:
    class NoDelta(Recorder):
        delta = None  # type: ignore[assignment]

    assert isinstance(Recorder(LearnerSpec("x", False)), Learner)
    assert not isinstance(object(), Learner)
    assert not isinstance(NoDelta(LearnerSpec("x", False)), Learner)


# -- faults a review found ---------------------------------------------------------------------


@pytest.mark.parametrize("column", ["obs", "reward"])
def test_a_finite_float64_value_that_overflows_float32_is_nonfinite(column: str) -> None:
    batch = rows(2)
    values = getattr(batch, column).astype(np.float64)
    values.reshape(-1)[0] = 1e39  # finite as float64, inf in the learners' float32
    batch = dataclasses.replace(batch, **{column: values})
    with pytest.raises(DecodeError) as refused:
        BatchCheck(OBS, DISCRETE)(batch.as_batch())
    assert refused.value.reason == "nonfinite"
    BatchCheck(OBS, DISCRETE)(dataclasses.replace(batch, **{column: values / 1e30}).as_batch())


def test_a_piece_with_other_extras_is_refused_and_the_episode_kept() -> None:
    assembler = EpisodeAssembler()
    whole = ending(4, extras={"logp": np.zeros(4, np.float32)})
    assembler.add(piece(whole, slice(0, 2)).as_batch())
    odd = dataclasses.replace(piece(whole, slice(2, 4)), extras={})
    with pytest.raises(ValueError, match="other extras"):
        assembler.add(odd.as_batch())
    assert len(assembler) == 1  # nothing of the refused batch was kept
    (episode,) = assembler.add(piece(whole, slice(2, 4)).as_batch())
    assert len(episode) == 4 and set(episode.extras) == {"logp"}


def test_the_episode_given_up_is_the_one_silent_longest_not_the_one_started_first() -> None:
    assembler = EpisodeAssembler(max_partial=2)
    assembler.add(rows(1, episode=0).as_batch())  # started first, and still going
    assembler.add(rows(1, episode=1).as_batch())
    assembler.add(rows(1, episode=0, steps=[1]).as_batch())
    assembler.add(rows(1, episode=2).as_batch())  # one too many: episode 1 has gone silent
    (kept,) = assembler.add(rows(1, episode=0, steps=[2], end=[True]).as_batch())
    assert kept.step_index.tolist() == [0, 1, 2] and assembler.abandoned == 1


def test_one_refused_episode_of_a_batch_loses_only_itself() -> None:
    learner = Recorder(LearnerSpec("e", on_policy=False, data_kind="episodes"), refuse_obs=-1.0)
    feed = Fed(learner, OBS, DISCRETE)
    three = rows(3, episode=np.array([0, 1, 2]), steps=np.zeros(3), end=[1, 1, 1])
    three.obs[1, 1] = -1.0  # the learner refuses episode 1
    with pytest.raises(ValueError, match="1 episode"):
        feed(three)
    assert [int(e.episode_id[0]) for e in learner.seen] == [0, 2]
    assert len(feed.feed.episodes) == 0
