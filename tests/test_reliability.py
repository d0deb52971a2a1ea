"""Faults and hostile input, one process (in-memory bus): each test is a failure that once
stalled or emptied a job (issue 23), and shows it contained, counted and recovered."""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from typing import Any

import numpy as np
import pytest

from services.api.bridge import Bridge, Deadlines
from services.api.store import Store
from services.common.jobs import DropCounter, JobEvents, fetch_active_jobs
from services.common.weights import WeightsFollower
from services.evaluator.service import EvaluatorOptions, JobEvaluator
from services.learner.service import LearnerOptions, LearnerService
from shared.algorithms.registry import build_algorithm
from shared.bus import keys, qos
from shared.bus.inbox import SequenceTracker
from shared.bus.memory import InMemoryBus
from shared.bus.messages import (
    Control,
    JobSpec,
    LearnerStatus,
    ServiceStats,
    Weights,
    decode_message,
    encode_message,
    spec_problem,
)
from shared.experiment import parse_experiment
from shared.policies.loading import acting_policy
from shared.tasks import get_task
from tests.fakes import FakeJobSource, tiny_cartpole_experiment
from tests.test_api import AUTH, Api, experiment, status
from tests.test_api import api as api  # noqa: F401 - the fixture, used by name

# -- validation at the edge ---------------------------------------------------------------------


def _nested(depth: int) -> dict[str, Any]:
    value: dict[str, Any] = {"leaf": 1}
    for _ in range(depth - 1):
        value = {"x": value}
    return value


@pytest.mark.parametrize(
    ("change", "expected"),
    [
        ({"seed": 2**64}, "seed: "),
        ({"experiment.seed": 2**63}, "outside int64"),
        ({"experiment.algorithm.config.learning_rate": math.inf}, "learning_rate: inf is not"),
        ({"experiment.stop": {"eval_mean_return": math.nan}}, "eval_mean_return: nan is not"),
        ({"experiment.stop": {"eval_mean_return": -math.inf}}, "eval_mean_return: -inf is not"),
        ({"experiment.budget.wall_seconds": math.inf}, "wall_seconds: inf is not"),
        ({"experiment.task_args": _nested(8)}, "nested deeper than 8"),
        ({"experiment.task_args": _nested(300)}, "nested deeper than 8"),
        ({"experiment.task_args": {"s": "x" * 5000}}, "over 4096"),
    ],
)
def test_a_spec_the_bus_cannot_carry_is_refused_with_422(
    api: Api, change: dict[str, Any], expected: str
) -> None:
    body: dict[str, Any] = {"experiment": experiment()}
    for path, value in change.items():
        *parents, leaf = path.split(".")
        table = body
        for name in parents:
            table = table[name]
        table[leaf] = value
    # JSON has no inf or NaN; Python's json writes them as Infinity/NaN, which FastAPI reads.
    response = api.client.post(
        "/jobs", content=json.dumps(body), headers={**AUTH, "content-type": "application/json"}
    )
    assert response.status_code == 422, response.text
    detail = response.json()["detail"]
    # 300 levels deep is refused already by the JSON parser, with its own words.
    assert expected in detail or "recursion limit exceeded" in detail, detail
    assert api.client.get("/jobs").json() == []


def test_spec_problem_allows_every_shipped_experiment() -> None:
    import glob
    import tomllib

    checked = 0
    for path in glob.glob("experiments/**/*.toml", recursive=True):
        with open(path, "rb") as handle:
            data = tomllib.load(handle)
        if "task" not in data:
            continue  # a sweep file, not an experiment
        assert spec_problem(parse_experiment(data).model_dump(mode="json")) is None, path
        checked += 1
    assert checked > 20


def test_a_stored_job_that_cannot_travel_is_failed_and_hides_no_other(tmp_path) -> None:
    bus = InMemoryBus()
    store = Store(tmp_path / "db")
    bad = tiny_cartpole_experiment(name="bad", seed=2**64)
    store.create_job("bad-1", "bad", bad)  # as an API before the spec check stored it
    store.create_job("good-1", "good", tiny_cartpole_experiment(name="good"))
    bridge = Bridge(bus, store)
    bridge.start()
    try:
        assert [spec.job_id for spec in fetch_active_jobs(bus)] == ["good-1"]
        failed = store.get_job("bad-1")
        assert failed.state == "failed" and "cannot travel" in failed.message
        assert bridge.dropped("bad-1") == {"schema": 1}
        assert [spec.job_id for spec in fetch_active_jobs(bus)] == ["good-1"]  # once only
    finally:
        bridge.stop()
        store.close()


def test_a_job_message_with_an_unsafe_spec_is_dropped_as_schema() -> None:
    payload = encode_message(JobSpec("j", {"seed": 2**63}))
    with pytest.raises(Exception, match="schema: experiment.seed"):
        decode_message(payload, expected=JobSpec)


def test_a_job_no_learner_can_start_fails_with_the_reason() -> None:
    bus = InMemoryBus()
    jobs = FakeJobSource(bus)
    statuses: list[LearnerStatus] = []
    bus.subscribe(keys.status("*"), lambda key, data: statuses.append(decode_message(data)))
    # Valid for the API (task args are the task's business), refused by the env itself.
    jobs.add("broken-1", tiny_cartpole_experiment(name="broken", task_args={"no_such_arg": 1}))
    learner = LearnerService(bus, LearnerOptions("learner-1", checkpoint_root=_tmp()))
    learner.run(threading.Event(), max_jobs=1)
    assert [(s.job_id, s.state) for s in statuses] == [("broken-1", "failed")]
    assert "could not start the job" in statuses[0].message
    assert "no_such_arg" in statuses[0].message


def _tmp():
    import tempfile
    from pathlib import Path

    return Path(tempfile.mkdtemp())


# -- receivers keep working on decodable but unusable messages ----------------------------------


def _cartpole_weights(job_id: str, version: int, **meta_changes: Any) -> Weights:
    spec = parse_experiment(tiny_cartpole_experiment())
    env = get_task("cartpole").make_env()
    algorithm = build_algorithm(spec, env.observation_space, env.action_space)
    params, meta = algorithm.variables()
    return Weights(job_id, "learner-1", version, version, params, {**meta, **meta_changes})


def test_unusable_weights_are_dropped_and_the_version_held_stays() -> None:
    bus = InMemoryBus()
    drops = DropCounter()
    space = get_task("cartpole").make_env().observation_space
    follower = WeightsFollower(bus, "j", drops, check=lambda w: acting_policy(w, space))
    bus.declare_alive(keys.job_member("j", "learner", "learner-1"))
    publisher = bus.publisher(keys.weights("j"), qos.WEIGHTS)
    publisher.put(encode_message(_cartpole_weights("j", 1)))
    assert follower.poll() and follower.current.version == 1
    good_policy = follower.built
    # Well formed, a valid sha256, and useless: no family anyone can build, or arrays that do
    # not fit the env's observations.
    publisher.put(encode_message(_cartpole_weights("j", 2, family="no-such-family")))
    wrong = _cartpole_weights("j", 3)
    params = dict(wrong.params)
    params["pi/w0"] = np.zeros((7, params["pi/w0"].shape[1]), np.float32)
    publisher.put(encode_message(Weights("j", "learner-1", 3, 3, params, wrong.meta)))
    assert not follower.poll()
    assert (follower.current.version, follower.built) == (1, good_policy)
    assert drops.by_channel() == {"weights": {"unusable": 2}}
    publisher.put(encode_message(_cartpole_weights("j", 4)))
    assert follower.poll() and follower.current.version == 4


def test_drop_logs_are_one_line_per_reason_per_interval(caplog) -> None:
    now = [0.0]
    drops = DropCounter(log_every_s=10.0, clock=lambda: now[0])
    with caplog.at_level(logging.WARNING, logger="services.common.jobs"):
        for _ in range(5000):
            drops.add("garbage", channel="weights", detail="not msgpack")
        drops.add("schema", channel="weights")
        now[0] = 11.0
        drops.add("garbage", channel="weights")
    lines = [r.getMessage() for r in caplog.records]
    assert lines == [
        "dropped 1 message(s) on weights as garbage, latest: not msgpack",
        "dropped 1 message(s) on weights as schema",
        "dropped 5000 message(s) on weights as garbage",
    ]
    assert drops.as_dict() == {"garbage": 5001, "schema": 1}


def test_a_status_from_no_learner_of_the_job_is_dropped() -> None:
    bus = InMemoryBus()
    drops = DropCounter()
    events = JobEvents(bus, "j", drops)
    publisher = bus.publisher(keys.status("j"), qos.REPORTS)
    publisher.put(encode_message(status("j", "failed", 0, learner_id="forger")))
    events.poll()
    assert not events.finished and drops.as_dict() == {"sender": 1}
    bus.declare_alive(keys.job_member("j", "learner", "learner-1"))
    publisher.put(encode_message(status("j", "running", 0)))
    events.poll()
    assert events.learner_state == "running"


def test_a_forged_status_does_not_end_the_job_at_the_api(api: Api) -> None:
    job_id = api.submit()["id"]
    api.publish(keys.status(job_id), status(job_id, "running", 0))
    forged = encode_message(status(job_id, "failed", 0, learner_id="forger", message="haha"))
    api.publish(keys.status(job_id), forged)
    job = api.job(job_id)
    assert (job["state"], job["dropped"]) == ("running", {"sender": 1})


def test_a_dropped_batch_uses_up_its_sequence_number() -> None:
    tracker = SequenceTracker()
    tracker.observe("a/r", 0)
    tracker.skip("a/r", 1)  # seq 1 came, and was invalid
    tracker.skip("a/r", 50)  # a hostile number is not taken
    assert tracker.observe("a/r", 2)
    assert (tracker.gaps, tracker.duplicates) == (0, 0)


def test_each_bad_message_is_counted_once_in_the_job(api: Api) -> None:
    job_id = api.submit()["id"]
    api.publish(keys.status(job_id), status(job_id, "running", 0, dropped={"garbage": 2}))
    # Three receivers of one bad weights message: the evaluator's count is the job's.
    for role, instance in (("evaluator", "e1"), ("actor", "a1"), ("actor", "a2")):
        stats = ServiceStats(job_id, role, instance, 0, {"weights": {"unusable": 1}}, 4)
        api.publish(keys.stats(job_id, role, instance), stats)
    # A bad evaluation reaches the learner and the API: only the API's count is taken.
    api.publish(keys.evaluations(job_id), b"\x00garbage")
    job = api.job(job_id)
    assert job["dropped"] == {"garbage": 3, "unusable": 1}


def test_the_apis_drop_counts_survive_its_restart(tmp_path) -> None:
    bus = InMemoryBus()
    store = Store(tmp_path / "db")
    store.create_job("j-1", "j", tiny_cartpole_experiment())
    bridge = Bridge(bus, store)
    bridge.start()
    bus.publisher(keys.episodes("j-1", "a1"), qos.REPORTS).put(b"garbage")
    assert bridge.flush()
    bridge.stop()
    store.close()
    store = Store(tmp_path / "db")
    assert store.dropped_total("j-1") == {"garbage": 1}
    store.close()


# -- every wait has a bound and an owner --------------------------------------------------------


def test_a_stop_is_honoured_when_no_learner_confirms(api: Api) -> None:
    job_id = api.submit()["id"]
    api.publish(keys.status(job_id), status(job_id, "running", 0))
    assert api.client.post(f"/jobs/{job_id}/stop", headers=AUTH).json()["state"] == "running"
    deadlines = api.bridge.deadlines
    asked = time.time()  # one clock for every `now` below: watch takes it as both of its clocks
    api.bridge.watch(now=asked + 1.0)
    assert api.job(job_id)["state"] == "running"  # the learner still has time to confirm
    closed = asked + deadlines.stop_grace_s + 0.1
    api.bridge.watch(now=closed)
    job = api.job(job_id)
    assert job["state"] == "stopped" and "did not confirm" in job["message"]
    assert (api.controls[-1].command, api.controls[-1].job_id) == ("stop", job_id)
    # Said again for a while, for a learner that was cut off when it went out, then no more.
    sent = len(api.controls)
    api.bridge.watch(now=closed + deadlines.repeat_stop_every_s + 0.1)
    assert len(api.controls) == sent + 1 and api.controls[-1].job_id == job_id
    api.bridge.watch(now=closed + deadlines.repeat_stop_for_s + 1)
    api.bridge.watch(now=closed + deadlines.repeat_stop_for_s + 10)
    assert len(api.controls) == sent + 1


def test_a_stop_during_the_final_evaluation_ends_the_job_at_once(api: Api) -> None:
    job_id = api.submit()["id"]
    api.publish(keys.status(job_id), status(job_id, "done", 0))
    job = api.client.post(f"/jobs/{job_id}/stop", headers=AUTH).json()
    assert (job["state"], job["message"]) == ("stopped", "stopped during the final evaluation")


def test_a_final_evaluation_with_no_evaluator_is_closed_as_missing(api: Api) -> None:
    job_id = api.submit()["id"]
    metrics = {"final/weights_version": 7.0}
    api.publish(keys.status(job_id), status(job_id, "done", 0, weights_version=9, metrics=metrics))
    start = time.monotonic()
    api.bridge.watch(now=start)
    assert api.job(job_id)["phase"] == "final_evaluation"
    token = api.bus.declare_alive(keys.job_member(job_id, "evaluator", "e1"))
    api.bridge.flush()
    api.bridge.watch(now=start + 100)  # an evaluator is on it: no orphan
    assert api.job(job_id)["state"] == "running"
    token.close()
    api.bridge.watch(now=start + 101)
    api.bridge.watch(now=start + 101 + Deadlines().orphan_s)
    job = api.job(job_id)
    assert (job["state"], job["final_evaluation"]) == ("done", None)
    assert job["message"].startswith("final evaluation missing: no evaluator")
    assert "version 7" in job["message"]


def test_an_evaluator_leaves_a_job_whose_learner_is_gone() -> None:
    bus = InMemoryBus()
    spec = JobSpec("j", tiny_cartpole_experiment())
    options = EvaluatorOptions("evaluator-1", learner_silence_s=0.3)
    started = time.monotonic()
    JobEvaluator(bus, options, spec).run(threading.Event())  # no learner ever speaks
    assert time.monotonic() - started < 10


def test_an_api_restarted_backfills_the_episodes_it_missed(tmp_path) -> None:
    from services.sim_actor.actor import ActorOptions, SimActor, _Resume
    from shared.bus.messages import EpisodeSummary

    bus = InMemoryBus()
    store = Store(tmp_path / "db")
    store.create_job("j-1", "j", tiny_cartpole_experiment())
    actor = SimActor(bus, ActorOptions("actor-1"))
    # The log the actor's queryable answers from, as its episodes loop fills it.
    resume = actor._resume.setdefault("j-1", _Resume())
    handle = bus.serve(keys.episode_log("*", "actor-1"), actor._answer_episode_log)
    for seq in range(5):
        summary = EpisodeSummary(
            "j-1", "actor-1", "run-1", seq, seq, 1.0, 10, "x", False, True, 0, 10 * (seq + 1)
        )
        actor.log_episode(resume, encode_message(summary))
        if seq < 2:  # the API was up for the first two
            store.record_episode(summary)
    bridge = Bridge(bus, store)
    assert bridge.backfill() == 0  # a log from no running actor is not taken
    assert bridge.dropped("j-1") == {"sender": 5}
    bus.declare_alive(keys.alive("actor", "actor-1"))
    assert bridge.backfill() == 3
    assert [e["episode_id"] for e in store.episodes("j-1")] == [0, 1, 2, 3, 4]
    assert bridge.backfill() == 0  # repeats are ignored
    handle.close()
    store.close()


def test_weights_with_a_big_endian_array_pass_their_checksum() -> None:
    params = {"w": np.arange(6, dtype=">f4").reshape(2, 3)}
    weights = Weights("j", "l", 0, 1, params, {"family": "mlp"})
    decoded = decode_message(encode_message(weights), expected=Weights)
    assert decoded.params["w"].dtype.str == "<f4"
    assert decoded.params["w"].tolist() == params["w"].tolist()


def test_a_learner_counts_a_bad_batch_once_and_no_gap_after_it(tmp_path) -> None:
    from tests.test_protocol_doc import PpoLearnerOnBus

    learner = PpoLearnerOnBus(tmp_path)
    try:
        learner.send([0] * 8)
        learner.send([0] * 8, reward=np.full(8, np.nan, np.float32))  # seq 1: dropped
        learner.send([0] * 8)  # seq 2 follows the dropped one: no gap
        status = learner.wait_for(lambda s: s.env_steps >= 16, "the third batch")
        assert status.dropped == {"nonfinite": 1}
    finally:
        learner.close()


def test_every_control_message_is_counted_even_when_the_queue_overflows(tmp_path) -> None:
    from tests.test_protocol_doc import PpoLearnerOnBus

    learner = PpoLearnerOnBus(tmp_path)
    try:
        publisher = learner.bus.publisher(keys.control(learner.JOB), qos.CONTROL)
        not_ours = encode_message(Control(job_id="another-job", command="stop", reason="x"))
        for _ in range(3000):  # far faster than the learner drains its 256 slots
            publisher.put(not_ours)
        status = learner.wait_for(
            lambda s: sum(s.dropped.values()) >= 3000, "every message counted"
        )
        assert sum(status.dropped.values()) == 3000, status.dropped
        assert set(status.dropped) == {"foreign", "overflow"}, status.dropped
    finally:
        learner.close()


def test_an_api_restarted_takes_a_final_evaluation_it_missed_from_the_evaluator(tmp_path) -> None:
    from services.evaluator.service import EvaluatorService
    from tests.test_api import evaluation

    bus = InMemoryBus()
    store = Store(tmp_path / "db")
    store.create_job("j-1", "j", tiny_cartpole_experiment())
    store.record_status(status("j-1", "done", 0))
    evaluator = EvaluatorService(bus, EvaluatorOptions("eval-1"))
    handle = bus.serve(keys.evaluation_log("*", "eval-1"), evaluator._answer_finals)
    final = evaluation("j-1", "final", 3, env_steps=100)
    evaluator._keep_final("j-1", encode_message(final))  # published while the API was down
    bus.declare_alive(keys.alive("evaluator", "eval-1"))  # EvaluatorService.run holds it
    bridge = Bridge(bus, store)
    bridge.backfill()
    job = store.get_job("j-1")
    assert job.state == "done" and job.final_evaluation["weights_version"] == 7
    assert not bridge.backfill_final("j-1")  # kept once
    assert len(store.evaluations("j-1")) == 1  # once, not twice
    handle.close()
    store.close()


def test_the_pool_ignores_a_status_from_no_learner_of_the_job() -> None:
    from services.sim_actor.pool import JobStates

    bus = InMemoryBus()
    states = JobStates(bus)
    publisher = bus.publisher(keys.status("j"), qos.REPORTS)
    publisher.put(encode_message(status("j", "running", 0, learner_id="forger")))
    assert not states.serving("j")  # no learner of the job said so
    bus.declare_alive(keys.job_member("j", "learner", "learner-1"))
    publisher.put(encode_message(status("j", "running", 0)))
    assert states.serving("j")
    publisher.put(encode_message(status("j", "failed", 1, learner_id="forger")))
    assert states.serving("j")  # a forged end does not keep actors away
    states.close()


def test_a_forged_final_evaluation_does_not_close_the_job(api: Api) -> None:
    from tests.test_api import evaluation

    job_id = api.submit()["id"]
    api.publish(keys.status(job_id), status(job_id, "done", 0))
    forged = evaluation(job_id, "final", 0, env_steps=1)  # from "eval-1", holding no token
    api.publish(keys.evaluations(job_id), encode_message(forged))  # raw: no token declared
    job = api.job(job_id)
    assert (job["state"], job["final_evaluation"], job["dropped"]) == (
        "running",
        None,
        {"sender": 1},
    )
