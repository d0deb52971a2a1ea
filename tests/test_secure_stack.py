"""A whole training job on the locked-down bus: ``zenrl up --secure`` as processes.

The router carries deploy/zenoh/router-acl.json5 (deny by default); the API, learner, evaluator
and two actors each sign in with their own role's password and certificate over mutual TLS. The
rule-by-rule refusals are in tests/test_bus_security.py; this checks that the rules let a real
job through every path it uses: job specs, transitions, weights (pushed and queried), status,
evaluations, episode summaries, and the liveliness watches behind the API's member lists.
"""

from __future__ import annotations

import dataclasses
import shutil
import time

import httpx
import pytest

from services.common.api_client import ApiClient
from services.common.settings import load_settings
from services.common.zenoh_bus import open_bus
from services.launcher import BusSecurity, Stack
from shared.bus import keys, qos
from shared.bus.interface import BusTimeout
from shared.bus.messages import Control, Weights, decode_message, encode_message
from tests.fakes import tiny_cartpole_experiment
from tests.test_e2e import wait_for

pytestmark = pytest.mark.e2e


@pytest.fixture(scope="module")
def secure_stack(tmp_path_factory):
    if shutil.which("openssl") is None:
        pytest.skip("openssl makes the test certificates")
    var_dir = tmp_path_factory.mktemp("secure-var")
    security = BusSecurity.generate(var_dir / "bus-secrets", tls=True)
    with Stack(var_dir=var_dir, actors=2, security=security) as running:
        yield running


def test_the_stack_signs_every_service_in_as_its_role(secure_stack):
    assert secure_stack.router_endpoint.startswith("tls/")
    for service, user in (("api", "api"), ("learner", "learner"), ("sim_actor", "actor")):
        env = secure_stack.environment(service)
        assert env["ZENRL_USER"] == user and env["ZENRL_PASSWORD"]
        assert env["ZENRL_TLS_CERT"].endswith(f"{user}.pem")
    router = secure_stack.environment("router")
    assert router["ZENRL_ZENOH_CONFIG"].endswith("router-acl.json5")
    assert "ZENRL_USER" not in router


def test_a_job_runs_to_its_final_match_on_the_locked_down_bus(secure_stack):
    experiment = tiny_cartpole_experiment(name="secure")
    experiment["algorithm"]["config"] = {"n_steps": 512, "batch_size": 128, "n_epochs": 2}
    experiment["budget"] = {"env_steps": 6_000}
    client = ApiClient(secure_stack.api_url, secure_stack.token)
    try:
        job = client.submit(experiment)
        running = wait_for(
            lambda: (
                (j := client.job(job["id"]))
                and (len(j["actors_alive"]) == 2 or j["state"] in ("done", "failed", "stopped"))
                and j
            ),
            120,
            "two actors on the job",
        )
        assert running["state"] == "running", running  # the forgeries below land mid-job
        assert running["learners_alive"], running  # the API's liveliness watch sees the learner
        _forge_as_an_actor(secure_stack, job["id"])
        done = client.wait(job["id"], timeout=300)
    finally:
        client.close()
    assert done["state"] == "done", done
    assert done["env_steps"] >= 6_000 and done["weights_version"] >= 2
    curve = httpx.get(f"{secure_stack.api_url}/jobs/{job['id']}/curve").json()
    phases = {e["phase"] for e in curve["evaluations"]}
    assert phases == {"periodic", "final"}, curve["evaluations"]
    final = {e["policy"] for e in curve["evaluations"] if e["phase"] == "final"}
    assert final == {"learned", "pole_angle", "random"}
    assert curve["episodes"], "the actors' episode summaries reach the API"
    # The forged weights never reached an actor: every episode was played by a learner version.
    assert max(e["policy_version"] for e in curve["episodes"]) <= done["weights_version"]


def _forge_as_an_actor(stack: Stack, job_id: str) -> None:
    """What a stolen actor credential could try mid-job: push weights of its own (the learner's
    latest, renumbered far ahead, which every actor would take) and stop the job. The router
    drops both puts, so no episode is played with a version the learner never made and the job
    ends ``done``, not ``stopped``. And without credentials there is no session at all."""
    actor = load_settings(stack.environment("sim_actor"))
    with pytest.raises(BusTimeout):
        open_bus(actor.with_overrides(user="", password=""), wait_s=0.0).close()
    bus = open_bus(actor, wait_s=5.0)
    try:
        [(_, latest)] = bus.query(keys.weights_latest(job_id), 5.0)  # actors may ask for it
        real = decode_message(latest, expected=Weights)
        forged = dataclasses.replace(real, learner_id="forger", version=10**6, sha256="")
        for key, payload, quality in (
            (keys.weights(job_id), encode_message(forged), qos.WEIGHTS),
            (keys.control(job_id), encode_message(Control(job_id, "stop", "forged")), qos.CONTROL),
        ):
            publisher = bus.publisher(key, quality)
            publisher.wait_for_subscribers(1.0)  # a denied publisher never sees one; it sends
            publisher.put(payload)
            time.sleep(0.2)
            publisher.close()
    finally:
        bus.close()
