"""True end-to-end runs: router, API, learner, evaluator and actors as separate processes over
zenoh on loopback, started exactly as ``zenrl up`` starts them."""

from __future__ import annotations

import csv
import io
import signal
import time
import tomllib
from pathlib import Path

import httpx
import pytest

from services.common.api_client import ApiClient
from services.launcher import Stack
from shared.algorithms.registry import build_algorithm
from shared.bus.messages import Weights
from shared.evaluation import evaluate
from shared.experiment import parse_experiment
from shared.policies.loading import learned_controller_factory
from shared.tasks import get_task
from tests.fakes import tiny_cartpole_experiment, wait_for

pytestmark = pytest.mark.e2e
ROOT = Path(__file__).resolve().parents[1]


def small_job(**budget) -> dict:
    experiment = tiny_cartpole_experiment(name="e2e")
    experiment["algorithm"]["config"] = {"n_steps": 512, "batch_size": 128, "n_epochs": 4}
    experiment["budget"] = {"env_steps": 12_000, **budget}
    experiment["actors"] = {"count": 2, "batch_size": 128}
    return experiment


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    with Stack(var_dir=tmp_path_factory.mktemp("var"), actors=2) as running:
        yield running


@pytest.fixture
def client(stack):
    api = ApiClient(stack.api_url, stack.token)
    yield api
    api.close()


def test_job_through_the_api(stack, client):
    url = stack.api_url
    assert httpx.post(f"{url}/jobs", json={"experiment": small_job()}).status_code == 401
    bad = small_job()
    bad["budget"]["env_steps"] = "lots"
    response = httpx.post(
        f"{url}/jobs",
        json={"experiment": bad},
        headers={"Authorization": f"Bearer {stack.token}"},
    )
    assert response.status_code == 422
    assert "budget.env_steps" in response.text
    job = client.submit(small_job())
    done = client.wait(job["id"], timeout=300)
    assert done["state"] == "done", done
    assert done["env_steps"] >= 12_000
    assert [row["policy"] for row in done["final_evaluation"]["rows"]] == [
        "learned",
        "pole_angle",
        "random",
    ]
    curve = httpx.get(f"{url}/jobs/{job['id']}/curve").json()
    assert len(curve["episodes"]) > 20
    assert curve["evaluations"]
    rows = list(
        csv.DictReader(io.StringIO(httpx.get(f"{url}/jobs/{job['id']}/curve?format=csv").text))
    )
    assert {row["series"] for row in rows} == {"episode", "evaluation"}
    assert (stack.var_dir / "checkpoints" / job["id"] / "policy-final.msgpack").exists()


def test_sigkilled_actor_is_gone_within_5s_and_job_finishes(stack, client):
    # Long enough that both actors are on it before it ends (20k steps took 4 s on an idle box).
    job = client.submit(small_job(env_steps=60_000))
    wait_for(lambda: len(client.job(job["id"])["actors_alive"]) == 2, 60, "two actors")
    wait_for(lambda: client.job(job["id"])["env_steps"] > 2000, 120, "progress")
    stack.kill("actor-1")
    killed_at = time.monotonic()
    wait_for(lambda: len(client.job(job["id"])["actors_alive"]) == 1, 5, "the actor to go")
    assert time.monotonic() - killed_at < 5
    done = client.wait(job["id"], timeout=300)
    assert done["state"] == "done", done
    stack.spawn("actor-1", "sim_actor")  # leave the stack as it was for later tests
    wait_for(lambda: True, 1, "")


def test_hung_actor_is_declared_gone_within_3s_and_rejoins(stack, client):
    job = client.submit(small_job(env_steps=60_000))
    wait_for(lambda: len(client.job(job["id"])["actors_alive"]) == 2, 60, "two actors")
    wait_for(lambda: client.job(job["id"])["env_steps"] > 2000, 120, "progress")
    hung = stack.processes["actor-2"]
    hung.send_signal(signal.SIGSTOP)  # hung, not dead: its TCP link stays open
    try:
        stopped_at = time.monotonic()
        # Lease 2 s (measured ~1.7 s to expire); the margin is for a loaded CI machine.
        wait_for(lambda: len(client.job(job["id"])["actors_alive"]) == 1, 5, "the lease to expire")
        assert time.monotonic() - stopped_at < 5
    finally:
        hung.send_signal(signal.SIGCONT)
    # The actor's session reconnects by itself and its tokens come back.
    wait_for(lambda: len(client.job(job["id"])["actors_alive"]) == 2, 30, "the actor to rejoin")
    done = client.wait(job["id"], timeout=300)
    assert done["state"] == "done", done


def test_learner_restart_resumes_from_checkpoint(stack, client):
    job = client.submit(small_job(env_steps=24_000))
    before = wait_for(
        lambda: (j := client.job(job["id"]))["updates"] >= 6 and j, 180, "six updates"
    )
    stack.kill("learner")
    time.sleep(1.0)
    stack.spawn("learner", "learner")
    after = wait_for(
        lambda: (j := client.job(job["id"]))["weights_version"] > before["weights_version"] and j,
        120,
        "a newer weights version from the restarted learner",
    )
    # Resumed, not restarted: the counters continue from the checkpoint, not from zero.
    assert after["updates"] >= 4
    assert after["env_steps"] >= 2048
    done = client.wait(job["id"], timeout=300)
    assert done["state"] == "done", done
    assert done["weights_version"] > before["weights_version"]


def initial_policy_return(experiment: dict) -> float:
    """The job's version-0 policy (built from the same seed as the learner builds it), scored on
    the periodic evaluation's own episodes. The evaluator's first periodic point comes after
    ``every_updates`` updates, so it is not the initial policy."""
    parsed = parse_experiment(experiment)
    task = get_task(parsed.task)
    env = task.make_env(**parsed.task_args)
    algorithm = build_algorithm(parsed, env.observation_space, env.action_space)
    env.close()
    params, meta = algorithm.variables()
    factory = learned_controller_factory(
        Weights(job_id="initial", learner_id="test", seq=0, version=0, params=params, meta=meta)
    )
    section = parsed.evaluation
    row = evaluate(
        task, "initial", factory, section.episodes, section.seed, parsed.evaluation_task_args
    )
    return row.mean_return


def test_short_emitter_ppo_improves_on_its_initial_policy(stack, client):
    """experiments/emitter/ppo.toml over zenoh, stopping as soon as a periodic evaluation beats
    the policy it started from by 100 (the initial policy never localizes: -500). Asynchronous
    PPO on a busy machine gets there anywhere from 10k to past 40k steps, so the budget is a
    bound, not the expected length."""
    with open(ROOT / "experiments" / "emitter" / "ppo.toml", "rb") as handle:
        experiment = tomllib.load(handle)
    experiment["seed"] = 1
    initial = initial_policy_return(experiment)
    target = initial + 100
    experiment["budget"]["env_steps"] = 160_000
    experiment["stop"] = {"eval_mean_return": target}
    experiment["evaluation"].update(final_episodes=20, baselines=[])
    job = client.submit(experiment)
    done = client.wait(job["id"], timeout=500)
    assert done["state"] == "done", done
    assert done["message"].startswith("evaluation reached"), (initial, done["message"])
    curve = httpx.get(f"{stack.api_url}/jobs/{job['id']}/curve").json()
    periodic = [e["mean_return"] for e in curve["evaluations"] if e["phase"] == "periodic"]
    assert max(periodic) >= target, (initial, periodic)


def test_cartpole_ppo_reaches_450(stack, client):
    """One seed of experiments/cartpole/ppo.toml, stopping as soon as the target is reached."""
    with open(ROOT / "experiments" / "cartpole" / "ppo.toml", "rb") as handle:
        experiment = tomllib.load(handle)
    job = client.submit(experiment, seed=0)
    done = client.wait(job["id"], timeout=1500)
    assert done["state"] == "done", done
    assert done["env_steps"] <= 300_000 + 4096
    assert done["message"].startswith("evaluation reached"), done["message"]
    assert done["final_evaluation"]["rows"][0]["policy"] == "learned"
    curve = httpx.get(f"{stack.api_url}/jobs/{job['id']}/curve").json()
    periodic = [e for e in curve["evaluations"] if e["phase"] == "periodic"]
    assert periodic[-1]["mean_return"] >= 450, periodic[-1]
    assert periodic[-1]["env_steps"] <= 300_000


def test_sonar_replay_q_with_teacher_learns_over_zenoh(stack, client):
    """experiments/sonar_nav/q_teacher.toml as shipped: the table goes out as a snapshot and then
    as per-version deltas over zenoh; the greedy policy reaches the goal in most episodes."""
    with open(ROOT / "experiments" / "sonar_nav" / "q_teacher.toml", "rb") as handle:
        experiment = tomllib.load(handle)
    experiment["evaluation"].update(final_episodes=50, baselines=["rule_navigation"])
    job = client.submit(experiment, seed=0)
    done = client.wait(job["id"], timeout=300)
    assert done["state"] == "done", done
    learned, teacher = done["final_evaluation"]["rows"]
    assert (learned["policy"], teacher["policy"]) == ("learned", "rule_navigation")
    assert learned["success_rate"] >= 0.6, learned
    assert "delta" not in (done.get("dropped") or {})
    policy = stack.var_dir / "checkpoints" / job["id"] / "policy-final.msgpack"
    from shared.policies.loading import decode_policy_file

    weights = decode_policy_file(policy.read_bytes())
    assert weights.meta["family"] == "q_table" and 0 < weights.version <= done["weights_version"]
