"""Chaos scenarios against a real embedded stack (router, API, learner, evaluator, actors as
processes over zenoh, as ``zenrl up`` starts them). Each scenario runs CartPole PPO jobs while it
breaks something, then checks what issue 23 asks of every fault:

- the job ends ``done`` with a final table (or ``failed``/``stopped`` with a reason where the
  input or the user asked for it), within a bound: no job stalls;
- its curve holds every episode its actors say they sent;
- every malformed message sent is in the job's drop counters, once.

``tests/chaos/test_chaos.py`` runs each once (``make test``); ``tests/chaos/run.py`` runs them
``--rounds`` times and writes ``docs/reliability.md`` (``make chaos``). Every scenario returns
its figures as a dict; every load loop here is bounded.
"""

from __future__ import annotations

import collections
import json
import math
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import httpx
import numpy as np

from services.common.settings import Settings
from services.launcher import Stack
from shared.bus import keys, qos
from shared.bus.codec import pack
from shared.bus.messages import (
    Control,
    EpisodeSummary,
    LearnerStatus,
    TransitionBatch,
    Weights,
    decode_message,
    encode_message,
)

JOB_TIMEOUT_S = 240.0  # a tiny CartPole job takes 20-60 s on 2 busy cores


def chaos_experiment(env_steps: int = 10_000, name: str = "chaos") -> dict[str, Any]:
    return {
        "name": name,
        "task": "cartpole",
        "seed": 1,
        "algorithm": {"name": "ppo", "config": {"n_steps": 512, "batch_size": 128, "n_epochs": 2}},
        "budget": {"env_steps": env_steps, "wall_seconds": 600.0},
        "actors": {"count": 2, "batch_size": 128},
        "evaluation": {
            "every_updates": 4,
            "episodes": 2,
            "final_episodes": 3,
            "baselines": ["random"],
        },
    }


@dataclass
class Client:
    """A thin HTTP client that rides over API restarts (connection errors are retried)."""

    stack: Stack
    http: httpx.Client = field(init=False)

    def __post_init__(self) -> None:
        auth = {"Authorization": f"Bearer {self.stack.token}"}
        self.http = httpx.Client(base_url=self.stack.api_url, headers=auth, timeout=10.0)

    def request(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        deadline = time.monotonic() + 30.0
        while True:
            try:
                return self.http.request(method, path, **kwargs)
            except httpx.HTTPError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.3)

    def submit(self, experiment: dict[str, Any]) -> str:
        response = self.request("POST", "/jobs", json={"experiment": experiment})
        assert response.status_code == 201, response.text
        return str(response.json()["id"])

    def job(self, job_id: str) -> dict[str, Any]:
        response = self.request("GET", f"/jobs/{job_id}")
        assert response.status_code == 200, response.text
        return dict(response.json())

    def wait(
        self, job_id: str, until: Callable[[dict[str, Any]], bool], timeout: float, what: str
    ) -> dict[str, Any]:
        deadline = time.monotonic() + timeout
        while True:
            job = self.job(job_id)
            if until(job):
                return job
            if time.monotonic() > deadline:
                raise AssertionError(
                    f"job {job_id}: not {what} within {timeout:.0f} s: {json.dumps(job)[:2000]}"
                )
            time.sleep(0.25)

    def finished(self, job_id: str, timeout: float = JOB_TIMEOUT_S) -> dict[str, Any]:
        return self.wait(
            job_id, lambda j: j["state"] in ("done", "failed", "stopped"), timeout, "finished"
        )

    def close(self) -> None:
        self.http.close()


def check_done(job: dict[str, Any]) -> None:
    assert job["state"] == "done", job["message"]
    final = job["final_evaluation"]
    assert final is not None, job["message"]
    assert [row["policy"] for row in final["rows"]] == ["learned", "random"]
    assert all(math.isfinite(row["mean_return"]) for row in final["rows"])


def curve_gap(client: Client, job_id: str, timeout: float = 15.0) -> int:
    """Episodes the job's actors say they sent that are not on its curve (0 when complete),
    actor by actor. Waits for the actors' last stats (sent as they leave) to come; a killed
    actor's last stats may lag its last episodes, which then count as on the curve."""
    deadline = time.monotonic() + timeout
    while True:
        sent = {
            s["instance_id"]: s["episodes_sent"]
            for s in client.job(job_id)["services"]
            if s["role"] == "actor"
        }
        curve = client.request("GET", f"/jobs/{job_id}/curve").json()["episodes"]
        on_curve = collections.Counter(point["actor_id"] for point in curve)
        missing = sum(max(0, n - on_curve[actor]) for actor, n in sent.items())
        if (missing == 0 and sent) or time.monotonic() > deadline:
            return missing
        time.sleep(0.5)


def running_with_everyone(client: Client, job_id: str) -> dict[str, Any]:
    """Wait until the job trains with its learner, evaluator and both actors on it."""
    return client.wait(
        job_id,
        lambda j: (
            j["state"] == "running"
            and j["env_steps"] > 0
            and len(j["actors_alive"]) == 2
            and j["learners_alive"]
            and j["evaluators_alive"]
        ),
        90.0,
        "running with every service",
    )


def bus_client(stack: Stack) -> Any:
    from services.common.zenoh_bus import open_bus

    settings = Settings(mode="client", connect=(stack.router_endpoint,))
    return open_bus(settings, wait_s=30.0)


# -- scenarios --------------------------------------------------------------------------------


def malformed_payloads(job_id: str, key: str, count: int) -> list[bytes]:
    """``count`` payloads that every receiver must drop, cycling through the ways to be bad."""
    kind = {
        "transitions": "transitions",
        "episodes": "episode",
        "weights": "weights",
        "status": "status",
        "evaluations": "evaluation",
        "control": "control",
        "stats": "stats",
    }[_channel(key)]
    payloads: list[bytes] = []
    for i in range(count):
        way = i % 6
        if way == 0:
            payloads.append(b"\xc1 not msgpack " + bytes([i % 256]))
        elif way == 1:
            payloads.append(pack({"v": 2, "kind": kind, "job_id": job_id}))
        elif way == 2:
            payloads.append(pack({"v": 1, "kind": "no_such_kind", "job_id": job_id}))
        elif way == 3:
            payloads.append(pack({"v": 1, "kind": kind, "job_id": job_id, "seq": i}))
        elif way == 4:
            payloads.append(pack([1, 2, 3]))  # not a map at the top
        else:
            payloads.append(_nan_or_foreign(job_id, key, kind, i))
    return payloads


def _channel(key: str) -> str:
    if key.startswith(keys.control("x")[:-1]):
        return "control"
    return key.split("/")[4]


def _nan_or_foreign(job_id: str, key: str, kind: str, i: int) -> bytes:
    if kind == "transitions":
        n = 4
        batch = TransitionBatch(
            job_id,
            "fuzzer",
            "fuzz-run",
            i,
            np.zeros((n, 4), np.float32),
            np.zeros(n, np.int64),
            np.full(n, np.nan, np.float32),
            np.zeros((n, 4), np.float32),
            np.zeros(n, bool),
            np.zeros(n, bool),
            np.zeros(n, np.int64),
            np.arange(n),
            np.zeros(n, np.int64),
        )
        frame = encode_message(batch)  # NaN rewards: nonfinite; every other time cut short too
        return frame if (i // 6) % 2 == 0 else frame[:-8]
    if kind == "episode":
        return encode_message(
            EpisodeSummary(job_id, "fuzzer", "fuzz-run", i, i, math.nan, 5, "x", False, True, 0, 5)
        )
    # A well-formed message for another job on this job's key: "foreign".
    return encode_message(Control(job_id="another-job", command="stop", reason="fuzz"))


def bus_fuzz(stack: Stack, client: Client, per_key: int = 60) -> dict[str, Any]:
    """Malformed payloads on every key of a training job; the job finishes, and its drop
    counters hold exactly the number sent (each once, by its counting receiver)."""
    # Long enough that every receiver is still on the job when the last key is fuzzed.
    job_id = client.submit(chaos_experiment(400_000, "chaos_fuzz"))
    running_with_everyone(client, job_id)
    before = client.job(job_id)["dropped"]
    fuzz_keys = [
        keys.transitions(job_id, "fuzzer"),
        keys.episodes(job_id, "fuzzer"),
        keys.weights(job_id),
        keys.status(job_id),
        keys.evaluations(job_id),
        keys.control(job_id),
        keys.stats(job_id, "actor", "fuzzer"),
    ]
    bus = bus_client(stack)
    sent = 0
    started = time.monotonic()
    try:
        for key in fuzz_keys:
            publisher = bus.publisher(key, qos.REPORTS)
            publisher.wait_for_subscribers(5.0)
            for payload in malformed_payloads(job_id, key, per_key):
                publisher.put(payload)
                sent += 1
                time.sleep(0.002)  # bounded and gentle: no receiver queue should overflow
            publisher.close()
        fuzz_s = time.monotonic() - started
        during = client.job(job_id)
    finally:
        bus.close()
    assert during["phase"] == "training", "the job ended before the fuzz did"
    job = client.finished(job_id)
    check_done(job)

    def counted() -> int:
        dropped = client.job(job_id)["dropped"]
        natural = {"stale"}  # PPO's rows of an older version: normal, not malformed
        return sum(n for r, n in dropped.items() if r not in natural) - sum(
            n for r, n in before.items() if r not in natural
        )

    deadline = time.monotonic() + 15.0
    while counted() != sent and time.monotonic() < deadline:
        time.sleep(0.5)  # the evaluator's last stats come when it leaves
    assert counted() == sent, (sent, client.job(job_id)["dropped"], before)
    gap = curve_gap(client, job_id)
    assert gap == 0
    return {
        "job": job_id,
        "sent": sent,
        "counted": counted(),
        "fuzz_s": round(fuzz_s, 1),
        "curve_missing": gap,
        "dropped": client.job(job_id)["dropped"],
    }


def hostile_messages(stack: Stack, client: Client) -> dict[str, Any]:
    """Well-formed but hostile: weights no actor can build (a valid sha256, the job's real
    learner id), weights with a huge version from a forger, a forged ``failed`` status, a
    stop for another job. The job keeps its actors and finishes done."""
    job_id = client.submit(chaos_experiment(150_000, "chaos_hostile"))
    job = running_with_everyone(client, job_id)
    learner_id = job["learners_alive"][0]
    bus = bus_client(stack)
    try:
        latest = bus.query(keys.weights_latest(job_id), 2.0)
        real = decode_message(latest[0][1], expected=Weights)
        weights_pub = bus.publisher(keys.weights(job_id), qos.WEIGHTS)
        weights_pub.wait_for_subscribers(5.0)
        unbuildable = Weights(
            job_id,
            learner_id,
            10**6,
            real.version + 1000,
            real.params,
            {**real.meta, "family": "no-such-family"},
        )
        weights_pub.put(encode_message(unbuildable))
        huge = Weights(job_id, "forger", 10**6 + 1, 2**62, real.params, real.meta)
        weights_pub.put(encode_message(huge))
        status_pub = bus.publisher(keys.status(job_id), qos.REPORTS)
        status_pub.wait_for_subscribers(5.0)
        forged = LearnerStatus(job_id, "forger", 0, "failed", 0, 0, 0, 0, {}, {}, "forged")
        status_pub.put(encode_message(forged))
        control_pub = bus.publisher(keys.control(job_id), qos.CONTROL)
        control_pub.wait_for_subscribers(5.0)
        control_pub.put(encode_message(Control("another-job", "stop", "not yours")))
        time.sleep(3.0)  # both actors left within 3 s, before the fix
        after = client.job(job_id)
        assert after["phase"] == "training", (after["state"], after["message"])
        actors_after = after["actors_alive"]
        for handle in (weights_pub, status_pub, control_pub):
            handle.close()
    finally:
        bus.close()
    assert len(actors_after) == 2, actors_after
    job = client.finished(job_id)
    check_done(job)
    assert job["weights_version"] < 2**62
    gap = curve_gap(client, job_id)
    assert gap == 0
    dropped = job["dropped"]
    # The unbuildable and the forged weights (evaluator), the forged status (API), the other
    # job's stop (learner): each counted once.
    assert dropped.get("unusable") == 1 and dropped.get("sender") == 2, dropped
    assert dropped.get("foreign") == 1, dropped
    return {
        "job": job_id,
        "actors_after": len(actors_after),
        "dropped": dropped,
        "curve_missing": gap,
    }


def kill_role(stack: Stack, client: Client, name: str) -> dict[str, Any]:
    """SIGKILL ``name`` (router, api, learner, evaluator, actor-1) a quarter of the way through
    a job; the supervisor restarts it and the job still finishes done, its curve complete."""
    job_id = client.submit(chaos_experiment(120_000, f"chaos_kill_{name.replace('-', '_')}"))
    running_with_everyone(client, job_id)
    client.wait(job_id, lambda j: j["env_steps"] >= 30_000, 120.0, "a quarter through")
    restarts = stack.restarts.get(name, 0)
    killed_at = time.monotonic()
    stack.kill(name)
    back = _wait(lambda: stack.restarts.get(name, 0) > restarts, 60.0, f"{name} restarted")
    figures: dict[str, Any] = {
        "job": job_id,
        "role": name,
        "restarted_s": round(back - killed_at, 1),
    }
    if name == "evaluator":
        job = client.wait(
            job_id,
            lambda j: bool(j["evaluators_alive"]) or j["state"] == "done",
            30.0,
            "taken over by an evaluator",
        )
        figures["taken_over_s"] = round(time.monotonic() - killed_at, 1)
    job = client.finished(job_id)
    check_done(job)
    figures["curve_missing"] = curve_gap(client, job_id)
    assert figures["curve_missing"] == 0
    figures["total_s"] = round(time.monotonic() - killed_at, 1)
    return figures


def stop_a_hung_job(stack: Stack, client: Client) -> dict[str, Any]:
    """POST /stop while the learner is frozen (SIGSTOP): the API ends the job within 10 s."""
    job_id = client.submit(chaos_experiment(5_000_000, "chaos_stop"))
    running_with_everyone(client, job_id)
    learner = stack.processes["learner"]
    learner.send_signal(signal.SIGSTOP)
    try:
        asked = time.monotonic()
        response = client.request("POST", f"/jobs/{job_id}/stop")
        assert response.status_code == 200, response.text
        job = client.wait(job_id, lambda j: j["state"] == "stopped", 10.0, "stopped")
        honoured_s = time.monotonic() - asked
    finally:
        learner.send_signal(signal.SIGCONT)
    assert "stopped" in job["message"]
    return {"job": job_id, "honoured_s": round(honoured_s, 1), "message": job["message"]}


def poisoned_requests(stack: Stack, client: Client) -> dict[str, Any]:
    """Requests that once hid every job or left one queued for ever get 4xx, and a normal job
    submitted after them runs to done."""
    base = chaos_experiment(6_000, "chaos_poison")
    deep: dict[str, Any] = {"leaf": 1}
    for _ in range(300):
        deep = {"x": deep}
    bodies = {
        "seed 2**64": {"experiment": base, "seed": 2**64},
        "inf learning rate": {
            "experiment": _with(base, "algorithm.config.learning_rate", math.inf)
        },
        "NaN stop target": {"experiment": _with(base, "stop", {"eval_mean_return": math.nan})},
        "inf wall_seconds": {"experiment": _with(base, "budget.wall_seconds", math.inf)},
        "task_args 300 deep": {"experiment": _with(base, "task_args", deep)},
    }
    statuses = {}
    for what, body in bodies.items():
        response = client.request(
            "POST", "/jobs", content=json.dumps(body), headers={"content-type": "application/json"}
        )
        statuses[what] = response.status_code
    big = b'{"experiment": {"name": "' + b"x" * (2 * 1024 * 1024) + b'"}}'
    statuses["2 MiB body"] = client.request(
        "POST", "/jobs", content=big, headers={"content-type": "application/json"}
    ).status_code
    assert all(400 <= code < 500 and code != 404 for code in statuses.values()), statuses
    assert statuses["2 MiB body"] == 413
    job = client.finished(client.submit(base))
    check_done(job)
    return {"statuses": statuses, "job_after": job["state"]}


def _with(experiment: dict[str, Any], path: str, value: Any) -> dict[str, Any]:
    data = json.loads(json.dumps(experiment))
    *parents, leaf = path.split(".")
    table = data
    for name in parents:
        table = table[name]
    table[leaf] = value
    return data


def _wait(predicate: Callable[[], bool], timeout: float, what: str) -> float:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"not {what} within {timeout:.0f} s")
        time.sleep(0.1)
    return time.monotonic()
