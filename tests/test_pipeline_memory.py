"""Learner, evaluator and two actors on one in-memory bus: a whole job in one process."""

from __future__ import annotations

import threading
import time

import msgpack
import numpy as np

from services.evaluator.service import EvaluatorOptions, EvaluatorService
from services.learner.service import LearnerOptions, LearnerService
from services.sim_actor.actor import ActorOptions, SimActor
from services.sim_actor.timing import TimeShares
from shared.bus import keys
from shared.bus.memory import InMemoryBus
from shared.bus.messages import Evaluation, LearnerStatus, decode_message, encode_message
from shared.bus.qos import EXPERIENCE
from shared.policies.loading import TASK_ARGS_META, decode_policy_file
from tests.fakes import FakeJobSource, tiny_cartpole_experiment
from tests.test_messages import transition_batch


def run_job(
    tmp_path,
    experiment,
    job_id="job-1",
    inject=None,
    sync_wait_s=0.5,
    services_out=None,
    learner_timeout_s=120.0,
):
    """Run one job on an in-memory bus to its end; ``learner_timeout_s`` bounds the learner's
    run (heavy envs on a loaded 2-core machine need more than the default)."""
    bus = InMemoryBus()
    source = FakeJobSource(bus)
    statuses: list[LearnerStatus] = []
    evaluations: list[Evaluation] = []
    bus.subscribe(keys.status(job_id), lambda k, p: statuses.append(decode_message(p)))
    bus.subscribe(keys.evaluations(job_id), lambda k, p: evaluations.append(decode_message(p)))
    source.add(job_id, experiment)
    stop = threading.Event()
    learner = LearnerService(
        bus, LearnerOptions(learner_id="learner-t", checkpoint_root=tmp_path, linger_s=30)
    )
    services = [
        learner,
        EvaluatorService(bus, EvaluatorOptions(evaluator_id="evaluator-t")),
        SimActor(bus, ActorOptions(actor_id="actor-a", sync_wait_s=sync_wait_s)),
        SimActor(bus, ActorOptions(actor_id="actor-b", sync_wait_s=sync_wait_s)),
    ]
    if services_out is not None:
        services_out.extend(services)
    threads = [
        threading.Thread(target=s.run, args=(stop,), kwargs={"max_jobs": 1}, daemon=True)
        for s in services
    ]
    for thread in threads:
        thread.start()
    if inject is not None:
        inject(bus, statuses)
    threads[0].join(timeout=learner_timeout_s)
    threads[1].join(timeout=60)
    stop.set()
    for thread in threads:
        thread.join(timeout=30)
    assert not any(t.is_alive() for t in threads), "a service did not finish"
    return statuses, evaluations


def test_job_runs_to_final_match(tmp_path):
    experiment = tiny_cartpole_experiment(budget={"env_steps": 2500})
    experiment["evaluation"]["task_args"] = {"max_episode_steps": 200}
    statuses, evaluations = run_job(tmp_path, experiment)
    assert statuses[-1].state == "done"
    assert statuses[-1].env_steps >= 2500
    versions = [s.weights_version for s in statuses]
    assert versions == sorted(versions) and versions[-1] >= 3
    periodic = [e for e in evaluations if e.phase == "periodic"]
    final = [e for e in evaluations if e.phase == "final"]
    assert periodic, "no periodic evaluation"
    assert len(final) == 1
    assert [row.policy for row in final[0].rows] == ["learned", "pole_angle", "random"]
    assert all(np.isfinite(row.mean_return) for row in final[0].rows)
    final_policy = decode_policy_file((tmp_path / "job-1" / "policy-final.msgpack").read_bytes())
    # the job's evaluation task args travel with its policy files, for `zenrl eval` to play on
    assert final_policy.meta[TASK_ARGS_META] == {"max_episode_steps": 200}


def test_bad_messages_are_counted_and_the_job_goes_on(tmp_path):
    def inject(bus, statuses):
        deadline = time.monotonic() + 30
        while not statuses and time.monotonic() < deadline:
            time.sleep(0.01)
        pub = bus.publisher(keys.transitions("job-1", "intruder"), EXPERIENCE)
        pub.put(b"\x00garbage")
        pub.put(encode_message(transition_batch(reward=np.array([0, 1, np.nan, 0, 0], np.float32))))
        pub.put(encode_message(transition_batch(job_id="other-job")))
        pub.put(encode_message(transition_batch()))  # names actor-1 on the intruder's key
        bad_version = msgpack.packb({"v": 2, "kind": "transitions"})
        pub.put(bad_version)

    statuses, evaluations = run_job(tmp_path, tiny_cartpole_experiment(), inject=inject)
    assert statuses[-1].state == "done"
    dropped = statuses[-1].dropped
    assert dropped["garbage"] == 1
    assert dropped["nonfinite"] == 1
    assert dropped["foreign"] == 1
    assert dropped["sender"] == 1
    assert dropped["version"] == 1
    assert any(e.phase == "final" for e in evaluations)


def test_lspi_batches_are_played_by_the_policy_they_evaluate(tmp_path):
    """LSPI carries episodes_per_version: each actor plays its share of a batch with one
    version and then waits, so every version is played for about one batch of episodes."""
    batch = 4
    experiment = {
        "name": "tiny-lspi",
        "task": "active_sensing",
        "seed": 1,
        "algorithm": {"name": "lspi", "config": {"batch_episodes": batch}},
        "budget": {"env_steps": 500},
        "actors": {"count": 2, "batch_size": 8},
        "evaluation": {
            "every_updates": 100,
            "episodes": 1,
            "final_episodes": 2,
            "baselines": ["ball"],
        },
        "checkpoint": {"every_updates": 100},
    }
    episodes: list = []

    def watch(bus, statuses):
        bus.subscribe(keys.episodes("job-1"), lambda k, p: episodes.append(decode_message(p)))

    statuses, _ = run_job(tmp_path, experiment, inject=watch, sync_wait_s=5.0)
    assert statuses[-1].state == "done" and statuses[-1].weights_version >= 3
    per_version: dict[int, int] = {}
    for summary in episodes:
        per_version[summary.policy_version] = per_version.get(summary.policy_version, 0) + 1
    played = [per_version[v] for v in sorted(per_version)[:-1]]  # the last may be cut short
    assert played and all(batch <= n <= 2 * batch for n in played), per_version


def test_time_shares_add_up():
    """The arithmetic of the actor's time buckets (env, policy, record, bus, wait)."""
    shares = TimeShares()
    shares.add("env", 3.0)
    shares.add("bus", 1.0)
    assert shares.shares()["env"] == 0.75 and shares.shares()["wait"] == 0.0
    assert shares.since(TimeShares({**shares.seconds, "env": 1.0})).seconds["env"] == 2.0
    assert TimeShares().shares()["bus"] == 0.0  # nothing measured: no division by zero


def test_an_actor_job_fills_its_time_buckets(tmp_path):
    services: list = []
    started = time.perf_counter()
    statuses, _ = run_job(tmp_path, tiny_cartpole_experiment(), services_out=services)
    wall = time.perf_counter() - started
    assert statuses[-1].state == "done"
    actors = [s for s in services if isinstance(s, SimActor)]
    for actor in actors:
        seconds = actor.timing.seconds
        assert all(seconds[b] > 0 for b in ("env", "policy", "record", "bus")), seconds
        assert actor.timing.total() < wall  # only the job loop is measured, never twice
    assert sum(a.env_steps for a in actors) >= 1500


def test_a_vectorised_actor_steps_its_envs_side_by_side(tmp_path):
    """Three envs per actor: one batched policy call per pass; every env's episodes are
    distinct (ids unique per actor), and the learner moves through its versions."""
    experiment = tiny_cartpole_experiment(budget={"env_steps": 3000})
    experiment["actors"]["envs_per_actor"] = 3
    episodes: list = []

    def watch(bus, statuses):
        bus.subscribe(keys.episodes("job-1"), lambda k, p: episodes.append(decode_message(p)))

    services: list = []
    statuses, evaluations = run_job(tmp_path, experiment, inject=watch, services_out=services)
    assert statuses[-1].state == "done" and statuses[-1].env_steps >= 3000
    assert statuses[-1].weights_version >= 5
    for actor in ("actor-a", "actor-b"):
        ids = [e.episode_id for e in episodes if e.actor_id == actor]
        assert ids and len(ids) == len(set(ids)), f"{actor} reused an episode id"
    assert sum(e.length for e in episodes) <= sum(a.env_steps for a in services[2:])
    assert any(e.phase == "final" for e in evaluations)


def test_an_appo_job_learns_without_stale_rows(tmp_path):
    experiment = tiny_cartpole_experiment(budget={"env_steps": 3000})
    experiment["algorithm"] = {
        "name": "appo",
        "config": {"n_steps": 256, "batch_size": 64, "n_epochs": 2, "max_policy_lag": 4},
    }
    statuses, evaluations = run_job(tmp_path, experiment)
    last = statuses[-1]
    assert last.state == "done" and last.env_steps >= 3000 and last.weights_version >= 3
    assert "stale" not in last.dropped  # asynchronous: older rows are corrected, not dropped
    assert 0 <= last.metrics["lag/mean"] <= 4 and "vtrace/mean_ratio" in last.metrics
    assert any(e.phase == "final" for e in evaluations)
