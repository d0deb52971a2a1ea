"""What docs/protocol.md promises an outside client, checked from the page's own words.

Each test is written from the doc's text (its recipes and rules), not from the reference code,
and then compared with the reference implementation: the `jobs/active` query over real zenoh,
the weights `sha256` recipe, acting with the `mlp` family, stale on-policy rows, a PPO batch
without `logp`, and the actor pool's use of token instance ids. The message list is checked the
other way round: every kind and field the code declares is named on the page.
"""

from __future__ import annotations

import hashlib
import math
import re
import socket
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, get_args, get_type_hints

import gymnasium
import msgpack
import numpy as np
import pytest
import zenoh

from services.common.settings import Settings
from services.common.zenoh_bus import ZenohBus
from services.learner.service import LearnerOptions, LearnerService
from services.sim_actor.pool import (
    actor_members,
    should_leave_for_cap,
    should_make_room,
    spare_actors,
)
from shared.algorithms.registry import build_algorithm
from shared.bus import keys
from shared.bus.codec import arrays_digest
from shared.bus.memory import InMemoryBus
from shared.bus.messages import (
    MESSAGE_TYPES,
    JobSpec,
    LearnerStatus,
    Weights,
    decode_message,
    encode_message,
)
from shared.bus.qos import EXPERIENCE
from shared.bus.schema import Record, wire_fields
from shared.experiment import ActorsSection, parse_experiment
from shared.policies.loading import LearnedController, policy_from_weights
from shared.tasks import get_task
from tests.fakes import FakeJobSource, tiny_cartpole_experiment
from tests.test_messages import transition_batch

PROTOCOL_DOC = Path(__file__).resolve().parents[1] / "docs" / "protocol.md"

# -- the message list: every kind and field the code declares --------------------------------


def _sections(text: str) -> dict[str, str]:
    """Each message's section of the page (from its ``### `kind` ...`` heading), by kind."""
    sections = {}
    for part in re.split(r"^### ", text, flags=re.MULTILINE)[1:]:
        heading = re.match(r"`(\w+)`", part)
        if heading:
            sections[heading.group(1)] = part.split("\n## ")[0]
    return sections


def _nested_records(cls: type) -> list[type]:
    """The records a message carries inside it that have no section of their own (rows)."""
    found = []
    for annotation in get_type_hints(cls).values():
        for arg in (annotation, *get_args(annotation)):
            if isinstance(arg, type) and issubclass(arg, Record) and not hasattr(arg, "kind"):
                found.append(arg)
    return found


def test_the_page_names_every_kind_the_code_declares():
    text = PROTOCOL_DOC.read_text()
    listed = re.search(r"^\| `kind` \| str \| one of (.*) \|$", text, re.MULTILINE)
    assert listed, "the `kind` row of the Encoding table"
    assert sorted(re.findall(r"`(\w+)`", listed.group(1))) == sorted(MESSAGE_TYPES)
    assert sorted(_sections(text)) == sorted(MESSAGE_TYPES)


@pytest.mark.parametrize("kind", sorted(MESSAGE_TYPES))
def test_the_page_names_every_field_of_each_kind(kind: str):
    sections = _sections(PROTOCOL_DOC.read_text())
    text = sections[kind]
    same_as = re.search(r"Same fields as `(\w+)`", text)  # weights_delta: weights' and its own
    if same_as:
        text += sections[same_as.group(1)]
    named = set(re.findall(r"`(\w+)`", text))
    cls: Any = MESSAGE_TYPES[kind]
    for record in [cls, *_nested_records(cls)]:
        missing = [name for name in wire_fields(record) if name not in named]
        assert not missing, f"{record.__name__}: {missing} not in the `{kind}` section"


# -- jobs/active: every reply has the same key -----------------------------------------------


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@contextmanager
def _two_peers() -> Iterator[tuple[ZenohBus, ZenohBus]]:
    """Two zenoh sessions in peer mode on a free loopback port: one listens, one connects."""
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    server = ZenohBus(Settings(listen=(endpoint,), shm=False))
    try:
        client = ZenohBus(Settings(connect=(endpoint,), shm=False))
        try:
            yield server, client
        finally:
            client.close()
    finally:
        server.close()


THREE_JOBS = [JobSpec(job_id=f"job-{i}", experiment={"name": f"e{i}"}) for i in (1, 2, 3)]


def _serve_three_jobs(server: ZenohBus):
    """A `jobs/active` queryable as the doc describes it: one reply per job, all on one key."""
    return server.serve(
        keys.jobs_active(),
        lambda selector: [(keys.jobs_active(), encode_message(spec)) for spec in THREE_JOBS],
    )


def _until_answered(get: Callable[[], list[bytes]], timeout: float = 5.0) -> list[bytes]:
    """Query until the queryable's declaration has reached the other session."""
    deadline = time.monotonic() + timeout
    while True:
        replies = get()
        if replies or time.monotonic() >= deadline:
            return replies
        time.sleep(0.05)


def _job_ids(payloads: list[bytes]) -> list[str]:
    return [decode_message(p, expected=JobSpec).job_id for p in payloads]


@pytest.mark.e2e
def test_a_query_without_consolidation_gets_every_job():
    with _two_peers() as (server, client):
        handle = _serve_three_jobs(server)
        try:
            replies = _until_answered(
                lambda: [payload for _, payload in client.query(keys.jobs_active(), 1.0)]
            )
        finally:
            handle.close()
    assert _job_ids(replies) == ["job-1", "job-2", "job-3"]  # every job, oldest first


@pytest.mark.e2e
def test_the_documented_zenoh_get_gets_every_job_and_the_default_only_one():
    """The doc's zenoh-python call, verbatim, against zenoh's default consolidation."""
    with _two_peers() as (server, client):
        handle = _serve_three_jobs(server)
        try:

            def documented() -> list[bytes]:
                return [
                    reply.ok.payload.to_bytes()
                    for reply in client.session.get(
                        "zenrl/v1/jobs/active",
                        consolidation=zenoh.ConsolidationMode.NONE,
                        timeout=1.0,
                    )
                    if reply.ok is not None
                ]

            every = _until_answered(documented)
            default = [
                reply.ok.payload.to_bytes()
                for reply in client.session.get("zenrl/v1/jobs/active", timeout=1.0)
                if reply.ok is not None
            ]
        finally:
            handle.close()
    assert _job_ids(every) == ["job-1", "job-2", "job-3"]
    assert len(default) == 1  # why the doc insists: the default keeps one reply per key


# -- the weights sha256 recipe ---------------------------------------------------------------


def _doc_digest(wire_params: dict[str, dict]) -> str:
    """The doc's recipe over the wire's array maps: names sorted by code point; for each, the
    UTF-8 name, the dtype string, repr(tuple(shape)) and the data bytes, with no separators."""
    pieces = b""
    for name in sorted(wire_params):
        array = wire_params[name]
        pieces += name.encode("utf-8")
        pieces += array["dtype"].encode("ascii")
        pieces += repr(tuple(array["shape"])).encode("ascii")
        pieces += array["data"]
    return hashlib.sha256(pieces).hexdigest()


def _odd_params() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(5)
    return {
        "pi/w10": rng.normal(size=(2, 3)).astype(np.float32),
        "pi/w2": np.arange(4, dtype=np.int64),
        "pi/b0": np.array(1.5),  # 0-d: shape ()
        "Z": np.array([True]),  # one element: shape (1,)
        "a": np.asfortranarray(np.arange(6, dtype=np.uint8).reshape(2, 3)),  # C-order bytes
        "é": np.array([[-3]], dtype=np.int16),
        "\ufb01": np.zeros(0, np.float64),  # U+FB01 and U+1F600 sort the other way in UTF-16
        "\U0001f600": np.full((1, 2, 1), 7, np.uint32),
    }


def test_the_sha256_recipe_sorts_names_by_code_point():
    assert sorted(_odd_params()) == [
        "Z",
        "a",
        "pi/b0",
        "pi/w10",
        "pi/w2",
        "é",
        "\ufb01",
        "\U0001f600",
    ]
    assert [repr(tuple(np.zeros(s).shape)) for s in [(), (1,), (4, 2)]] == ["()", "(1,)", "(4, 2)"]


def test_the_sha256_recipe_from_the_doc_matches_the_wire_and_the_reference():
    params = _odd_params()
    payload = encode_message(
        Weights(job_id="job-1", learner_id="learner-1", seq=0, version=1, params=params, meta={})
    )
    wire = msgpack.unpackb(payload, raw=False)
    digest = _doc_digest(wire["params"])
    assert len(digest) == 64 and digest == digest.lower()
    assert wire["sha256"] == digest
    assert arrays_digest(params) == digest
    assert decode_message(payload, expected=Weights).sha256 == digest


def test_empty_params_digest_the_empty_string():
    assert arrays_digest({}) == hashlib.sha256(b"").hexdigest()


def test_a_digest_in_uppercase_hex_is_a_checksum_mismatch():
    payload = encode_message(
        Weights(job_id="j", learner_id="l", seq=0, version=1, params=_odd_params(), meta={})
    )
    wire = msgpack.unpackb(payload, raw=False)
    wire["sha256"] = wire["sha256"].upper()
    with pytest.raises(ValueError) as caught:
        decode_message(msgpack.packb(wire, use_bin_type=True), expected=Weights)
    assert caught.value.reason == "checksum"


# -- acting with the mlp family --------------------------------------------------------------


class DocMlp:
    """The `mlp` family exactly as docs/protocol.md words it, in numpy."""

    def __init__(self, params: dict[str, np.ndarray], meta: dict) -> None:
        self.params, self.meta = params, meta
        self.layers = len(meta["hidden_sizes"]) + 1

    def output(self, obs: np.ndarray) -> np.ndarray:
        """Logits (discrete) or the Gaussian mean (box) for one observation."""
        p, meta = self.params, self.meta
        x = np.asarray(obs, np.float64).reshape(meta["obs_dim"])
        if meta["obs_norm"]:
            eps = meta.get("obs_norm_eps", 1e-8)
            x = (x - p["obs_norm/mean"]) / np.sqrt(p["obs_norm/var"].astype(np.float64) + eps)
            x = np.clip(x, -meta["obs_clip"], meta["obs_clip"])
        for i in range(self.layers):
            x = x @ p[f"pi/w{i}"].astype(np.float64) + p[f"pi/b{i}"]
            if i < self.layers - 1:
                x = np.tanh(x) if meta["activation"] == "tanh" else np.maximum(x, 0.0)
        return x

    def log_softmax(self, obs: np.ndarray) -> np.ndarray:
        logits = self.output(obs)
        shifted = logits - logits.max()
        return shifted - math.log(np.exp(shifted).sum())

    def gaussian_logp(self, obs: np.ndarray, action: np.ndarray) -> float:
        mean = self.output(obs)
        log_std = self.params["pi/log_std"].astype(np.float64)
        a = np.asarray(action, np.float64)
        z = (a - mean) / np.exp(log_std)
        return float(np.sum(-(z**2) / 2 - log_std - math.log(2 * math.pi) / 2))

    def greedy(self, obs: np.ndarray):
        out = self.output(obs)
        if self.meta["action"]["kind"] == "discrete":
            return int(np.argmax(out))
        action = self.meta["action"]
        return np.clip(out, action["low"], action["high"])


def _ppo_weights(action_space: gymnasium.Space | None = None) -> tuple[dict, dict]:
    """A real PPO learner's published (params, meta), its arrays moved off their near-uniform
    initialisation so that the actions differ, with observation statistics."""
    experiment = parse_experiment(
        tiny_cartpole_experiment(
            algorithm={
                "name": "ppo",
                "config": {
                    "n_steps": 64,
                    "batch_size": 32,
                    "n_epochs": 1,
                    "hidden_sizes": [8, 6],
                    "normalize_obs": True,
                },
            }
        )
    )
    env = get_task(experiment.task).make_env(**experiment.task_args)
    space = env.action_space if action_space is None else action_space
    learner = build_algorithm(experiment, env.observation_space, space)
    env.close()
    params, meta = learner.variables()
    rng = np.random.default_rng(11)
    moved = {
        k: (v + rng.normal(scale=0.7, size=v.shape)).astype(np.float32) for k, v in params.items()
    }
    moved["obs_norm/mean"] = rng.normal(size=meta["obs_dim"]).astype(np.float32)
    moved["obs_norm/var"] = rng.uniform(0.05, 3.0, size=meta["obs_dim"]).astype(np.float32)
    if "pi/log_std" in moved:
        moved["pi/log_std"] = np.full(space.shape, 0.3, np.float32)  # wide: draws leave [low, high]
    return moved, meta


def _observations(n: int = 40) -> np.ndarray:
    return np.random.default_rng(2).normal(scale=2.0, size=(n, 4)).astype(np.float32)


def test_the_documented_mlp_forward_pass_and_greedy_action_match_a_ppo_policy():
    params, meta = _ppo_weights()
    assert meta["obs_norm"] is True and meta["action"] == {"kind": "discrete", "n": 2}
    assert {"obs_norm/mean", "obs_norm/var"} <= set(params)  # the statistics live in params
    doc, policy = DocMlp(params, meta), policy_from_weights(params, meta)
    rng = np.random.default_rng(0)
    obs = _observations()
    greedy = [policy.select_action(o, rng, deterministic=True)[0] for o in obs]
    assert greedy == [doc.greedy(o) for o in obs]
    assert len(set(greedy)) == 2, "the moved weights should pick both actions"
    for action in (0, 1):
        np.testing.assert_allclose(
            policy.log_prob(obs, np.full(len(obs), action)),
            [doc.log_softmax(o)[action] for o in obs],
            rtol=1e-6,
            atol=1e-6,
        )


def test_a_discrete_mlp_actor_samples_from_the_softmax_and_sends_its_logp():
    params, meta = _ppo_weights()
    doc, policy = DocMlp(params, meta), policy_from_weights(params, meta)
    obs = _observations(1)[0]
    rng = np.random.default_rng(4)
    draws = [policy.select_action(obs, rng) for _ in range(4000)]
    probabilities = np.exp(doc.log_softmax(obs))
    frequency = np.mean([a for a, _ in draws])
    assert abs(frequency - probabilities[1]) < 0.03
    for action, logp in draws[:50]:
        assert logp == pytest.approx(doc.log_softmax(obs)[action], abs=1e-6)


def test_a_tie_of_logits_is_broken_to_the_lowest_action():
    params, meta = _ppo_weights()
    last = len(meta["hidden_sizes"])
    params[f"pi/w{last}"] = np.zeros_like(params[f"pi/w{last}"])
    params[f"pi/b{last}"] = np.zeros_like(params[f"pi/b{last}"])
    policy = policy_from_weights(params, meta)
    for obs in _observations(5):
        assert policy.select_action(obs, np.random.default_rng(0), deterministic=True)[0] == 0


def test_a_box_mlp_actor_sends_the_unclipped_draw_and_its_logp_and_clips_for_the_env():
    box = gymnasium.spaces.Box(-0.5, 0.5, shape=(2,), dtype=np.float32)
    params, meta = _ppo_weights(box)
    assert meta["action"] == {"kind": "box", "dim": 2, "low": [-0.5, -0.5], "high": [0.5, 0.5]}
    doc, policy = DocMlp(params, meta), policy_from_weights(params, meta)
    rng = np.random.default_rng(6)
    obs = _observations()
    # Evaluation: the mean, clipped.
    greedy = LearnedController(policy)
    for o in obs:
        np.testing.assert_allclose(greedy.act(o, rng), doc.greedy(o), rtol=1e-5, atol=1e-6)
    # Training: a = mean + exp(log_std) * N(0, 1), float32, unclipped; logp of that a.
    outside = 0
    sigma = np.exp(params["pi/log_std"].astype(np.float64))
    z = []
    for o in obs:
        for _ in range(25):
            action, logp = policy.select_action(o, rng)
            assert action.dtype == np.float32
            assert logp == pytest.approx(doc.gaussian_logp(o, action), abs=1e-5)
            z.append((action - doc.output(o)) / sigma)
            outside += bool(np.any(np.abs(action) > 0.5))
            np.testing.assert_array_equal(policy.clip_action(action), np.clip(action, -0.5, 0.5))
    assert outside > 0, "the transitions carry the unclipped draw"
    z = np.asarray(z)
    assert np.all(np.abs(z.mean(axis=0)) < 0.15) and np.all(np.abs(z.std(axis=0) - 1) < 0.15)


def test_mlp_actors_ignore_the_value_head():
    params, meta = _ppo_weights()
    assert any(k.startswith("vf/") for k in params)
    without = {k: v for k, v in params.items() if not k.startswith("vf/")}
    full, bare = policy_from_weights(params, meta), policy_from_weights(without, meta)
    obs = _observations()
    np.testing.assert_array_equal(
        full.log_prob(obs, np.zeros(len(obs))), bare.log_prob(obs, np.zeros(len(obs)))
    )


# -- on-policy data: stale rows and a missing logp --------------------------------------------


class PpoLearnerOnBus:
    """A PPO learner (n_steps 256) serving one job on an in-memory bus, fed by hand as one
    actor would feed it, and its status as the doc describes it."""

    JOB = "job-1"

    def __init__(self, tmp_path, algorithm: dict | None = None) -> None:
        self.bus = InMemoryBus()
        self.source = FakeJobSource(self.bus)
        self.statuses: list[LearnerStatus] = []
        self.bus.subscribe(keys.status(self.JOB), self._on_status)
        changes: dict = {"budget": {"env_steps": 1_000_000}}
        if algorithm is not None:  # another learner of PPO's kind (APPO)
            changes["algorithm"] = algorithm
        self.source.add(self.JOB, tiny_cartpole_experiment(**changes))
        options = LearnerOptions(
            learner_id="learner-t", checkpoint_root=tmp_path, status_period_s=0.05, idle_poll_s=0.1
        )
        self.stop = threading.Event()
        self.thread = threading.Thread(
            target=LearnerService(self.bus, options).run,
            args=(self.stop,),
            kwargs={"max_jobs": 1},
            daemon=True,
        )
        self.thread.start()
        self.pub = self.bus.publisher(keys.transitions(self.JOB, "actor-a"), EXPERIENCE)
        self.seq = 0
        self.wait_for(lambda s: s.state == "running", "the learner to start")

    def _on_status(self, key: str, payload: bytes) -> None:
        self.statuses.append(decode_message(payload, expected=LearnerStatus))

    def send(self, versions: list[int], **changes) -> None:
        """One batch from actor-a whose rows were played with ``versions``."""
        n = len(versions)
        batch = transition_batch(
            n,
            obs_dim=4,
            job_id=self.JOB,
            actor_id="actor-a",
            run_id="run-a",
            seq=self.seq,
            obs=np.zeros((n, 4), np.float32),
            next_obs=np.zeros((n, 4), np.float32),
            policy_version=np.asarray(versions, np.int64),
            **changes,
        )
        self.pub.put(encode_message(batch))
        self.seq += 1

    def wait_for(self, predicate: Callable[[LearnerStatus], bool], what: str) -> LearnerStatus:
        deadline = time.monotonic() + 60
        while True:
            for status in reversed(list(self.statuses)):
                if predicate(status):
                    return status
            assert time.monotonic() < deadline, f"timed out waiting for {what}"
            time.sleep(0.01)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=30)
        assert not self.thread.is_alive()


@pytest.fixture
def ppo_learner(tmp_path) -> Iterator[PpoLearnerOnBus]:
    learner = PpoLearnerOnBus(tmp_path)
    try:
        yield learner
    finally:
        learner.close()


def test_rows_of_a_version_the_learner_has_left_are_stale_and_not_learned_from(ppo_learner):
    learner = ppo_learner
    for _ in range(4):  # version 0's batch: 256 rows
        learner.send([0] * 64)
    learner.wait_for(lambda s: s.weights_version == 1, "version 1")
    # The actor plays on with version 0 after the learner has moved on: 320 rows of it, then a
    # batch that switched halfway.
    for _ in range(5):
        learner.send([0] * 64)
    learner.send([0] * 32 + [1] * 32)
    status = learner.wait_for(lambda s: s.env_steps == 256 + 384, "the late rows")
    assert status.dropped.get("stale") == 320 + 32  # counted per row
    assert status.weights_version == 1  # 352 rows but none of them learned from
    # The 32 current rows of the mixed batch were kept: 224 more make version 1's batch.
    for _ in range(3):
        learner.send([1] * 64)
    status = learner.wait_for(lambda s: s.env_steps == 640 + 192, "192 rows of version 1")
    assert status.weights_version == 1
    learner.send([1] * 32)
    status = learner.wait_for(lambda s: s.weights_version == 2, "version 2")
    assert status.dropped.get("stale") == 352
    assert status.env_steps == 864  # every valid row, stale ones included


def test_a_ppo_batch_without_logp_is_counted_as_schema(ppo_learner):
    learner = ppo_learner
    learner.send([0] * 16, extras={})
    learner.send([0] * 16, action=np.full(16, 5, np.int64))  # data PPO refuses: out of range
    learner.send([0] * 16)
    status = learner.wait_for(lambda s: s.env_steps == 16, "the good batch")
    assert status.dropped.get("schema") == 1
    assert status.dropped.get("shape") == 1
    assert "gap" not in status.dropped  # each refused batch used up its sequence number
    # env_steps reached 16, not 48: a refused batch spends none of the job's budget.


# -- the actor pool counts and picks by token instance ids -----------------------------------


def _members_with_tokens(*instances: str, job_id: str = "job-a") -> dict[str, list[str]]:
    bus = InMemoryBus()
    for instance in instances:
        bus.declare_alive(keys.job_member(job_id, "actor", instance))
    return actor_members(bus)


NEEDY = JobSpec(job_id="job-b", experiment={"actors": {"min": 1, "count": 2}})


def test_the_pool_picks_the_actors_that_leave_by_their_token_instances():
    limits = ActorsSection(min=1, count=3)
    members = _members_with_tokens("actor-1", "actor-2", "actor-3")
    assert spare_actors("job-a", limits, members) == 2
    leaving = [
        a for a in members["job-a"] if should_make_room(a, "job-a", limits, members, [NEEDY])
    ]
    assert leaving == ["actor-3"]  # the last in id order, one as job-b wants


def test_an_actor_whose_token_instance_is_not_its_actor_id_never_leaves_and_no_one_leaves_for_it():
    limits = ActorsSection(min=1, count=3)
    # actor-3 declared its token as "host-x": the pool sees three actors, "host-x" last.
    members = _members_with_tokens("actor-1", "actor-2", "host-x")
    assert members["job-a"] == ["actor-1", "actor-2", "host-x"]
    assert spare_actors("job-a", limits, members) == 2  # its token still counts
    for actor_id in ("actor-1", "actor-2", "actor-3"):
        assert not should_make_room(actor_id, "job-a", limits, members, [NEEDY])
    # Over its maximum of 2, the job should shed "host-x"; the actor behind it is actor-3.
    capped = ActorsSection(min=1, count=2)
    assert [
        a
        for a in ("actor-1", "actor-2", "actor-3")
        if should_leave_for_cap(a, "job-a", capped, members)
    ] == []
    assert should_leave_for_cap("host-x", "job-a", capped, members)
