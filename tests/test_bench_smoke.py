"""Tiny-budget runs of the bus benchmarks' core functions: they work, count and report; no timing
assertions (``python -m bench.run`` is where the figures come from)."""

from __future__ import annotations

import os

import pytest

from bench import fifo_stall, ingest, ingest_paths, netns_bus, weights_broadcast
from bench._common import Placement, core_split

pytestmark = pytest.mark.timeout(120)


@pytest.mark.parametrize("mode", ["learner", "raw"])
def test_ingest_counts_what_the_publishers_send(mode):
    result = ingest.run_once(mode, rows=100, warmup_s=0.0, window_s=10.0, max_messages=150)
    assert result["mode"] == mode
    assert result["published_messages"] == 300
    assert result["messages"] > 0 and result["rows"] == result["messages"] * 100
    assert result["rows_per_s"] > 0
    assert result["payload_bytes"] > 100 * 8 * 4
    if mode == "learner":
        # Everything sent is accounted for: accepted or counted as an inbox overflow.
        assert result["messages"] + result["inbox_overflow"] == 300
        assert result["drops"] == {}
        assert result["env_steps"] == result["rows_total"]


def test_ingest_with_the_receiver_on_its_own_core():
    split = core_split()
    if split is None:
        pytest.skip("one core: no layout to test")
    receiver, others = split
    assert len(receiver) == 1 and others and not receiver & others
    assert receiver | others == os.sched_getaffinity(0)
    result = ingest.run_once(
        "learner", rows=100, warmup_s=0.0, window_s=10.0, max_messages=150, own_core=True
    )
    assert result["messages"] + result["inbox_overflow"] == 300


@pytest.mark.parametrize("path", ingest_paths.PATHS)
def test_each_diagnosed_ingest_path_counts_what_the_publishers_send(path):
    result = ingest.run_once(
        path, rows=100, warmup_s=0.0, window_s=10.0, max_messages=150,
        receiver_target=ingest_paths.paths_receiver,
    )  # fmt: skip
    assert result["mode"] == path and result["published_messages"] == 300
    assert result["rows"] == result["messages"] * 100 and result["drops"] == {}
    assert result["messages"] + result["overflow"] == 300


def test_the_fifo_stall_diagnosis_runs_and_reports_each_second(capsys):
    assert fifo_stall.main(["--seconds", "2"]) == 0
    out = capsys.readouterr().out
    assert out.count("arrived: control at the receiver") == 2
    assert "a bulk sample sent afterwards arrives" in out


def test_ingest_cpu_cost_runs_the_learner_path():
    cost = ingest.ingest_cpu_cost(rows=100, messages=50)
    assert set(cost) == {"ingest_us_per_batch", "ingest_rows_per_s_ceiling", "encode_us_per_batch"}
    assert cost["ingest_us_per_batch"] > 0


@pytest.mark.parametrize("raw", [False, True], ids=["follower", "raw zenoh"])
def test_weights_broadcast_reaches_every_actor(raw):
    result = weights_broadcast.run(actors=2, publishes=5, warmup=1, gap_s=0.0, raw=raw)
    assert result["complete_publishes"] == 5
    assert set(result["per_actor_p50_ms"]) == {"actor-0", "actor-1"}
    for key in ("all_actors_ms", "round_trip_ms"):
        assert set(result[key]) == {"p50", "p95", "p99", "max"}
        assert result[key]["p50"] > 0
    assert result["payload_bytes"] > 1024 * 1024
    assert all(report["drops"] == {} for report in result["actor_reports"])
    assert all(report["received"] >= 6 for report in result["actor_reports"])


def test_tetherball_sim_reports_its_real_time_factors_and_turns():
    from bench import tetherball_sim

    result = tetherball_sim.run(seconds=0.6)
    for key in ("physics_rtf", "court_rtf", "analytical_turns_rtf"):
        assert result[key] > 0
    assert result["turns"] == sum(result["outcomes"].values()) >= 1
    assert set(result["outcomes"]) <= {"hit", "wrong_direction", "miss"}
    assert 0.0 <= result["analytical_hit_rate"] <= 1.0


@pytest.mark.parametrize("algorithm", ["ppo", "appo"])
def test_a_bench_job_reports_its_actors_time_on_loopback(algorithm):
    """bench.netns_bus's real job (learner service and sim actors as processes), on loopback:
    the namespace lab needs root, the job and its accounting do not."""
    placement = Placement("127.0.0.1", None, (None, None))
    job = netns_bus.actor_time(
        "cartpole", placement, env_steps=2048, timeout_s=100.0, algorithm=algorithm
    )
    assert job["actors"] == 2 and job["env_steps"] >= 2048
    assert abs(sum(job["shares"].values()) - 1.0) < 1e-9
    assert all(job["actor_seconds"][b] > 0 for b in ("env", "policy", "record", "bus"))
    assert 0 < job["bus_share_of_working_time"] < 1 and job["steps_per_s"] > 0
    # The actors' time in the job leaves out the processes' start: a higher rate.
    assert job["steps_per_s_in_job"] > job["steps_per_s"]


def test_env_speed_measures_a_variant_beside_the_default():
    from bench.env_speed import against_default

    result = against_default(0.2, 0, "zenrl/Emitter-v0", {"reward": "gain"})
    assert result["env_args"] == {"reward": "gain"}
    assert result["reference"]["steps"] > 0 and result["variant"]["steps"] > 0
    ratio = result["variant"]["steps_per_s"] / result["reference"]["steps_per_s"]
    assert result["ratio"] == round(ratio, 3) and result["rounds"] == 4
    # each env gets the seconds asked for, cut into interleaved slices
    assert result["reference"]["seconds"] >= 0.2 and result["variant"]["seconds"] >= 0.2
    with pytest.raises(ValueError, match="rounds"):
        against_default(0.05, 0, "zenrl/Emitter-v0", {"reward": "gain"}, rounds=0)
    with pytest.raises(TypeError, match="bogus"):  # the arguments do reach the env
        against_default(0.05, 0, "zenrl/Emitter-v0", {"bogus": 1})


def test_actor_speed_measures_one_actor_per_k():
    """bench.actor_speed: one SimActor process per K on the APPO job, never waiting."""
    from bench import actor_speed

    result = actor_speed.run(tasks=("cartpole",), ks=(1, 4), warmup_s=0.2, window_s=0.8)
    assert set(result) == {"description", "warmup_s", "window_s", "tasks"}
    cartpole = result["tasks"]["cartpole"]
    assert set(cartpole) == {"experiment", "by_k", "steps_per_s", "ratio_to_k1"}
    assert set(cartpole["by_k"]) == {"1", "4"} and set(cartpole["ratio_to_k1"]) == {"4"}
    for k, row in cartpole["by_k"].items():
        assert row["envs_per_actor"] == int(k)
        assert row["env_steps"] > 0 and row["steps_per_s"] > 0 and row["batches_sent"] > 0
        assert set(row["shares"]) == {"env", "policy", "record", "bus", "wait"}
        assert abs(sum(row["shares"].values()) - 1.0) < 1e-3
        assert row["bucket_seconds"]["wait"] == 0.0  # the rows window is never reached
        assert 0 < row["measured_fraction"] <= 1.01
    assert cartpole["ratio_to_k1"]["4"] > 0


def test_the_product_path_bench_takes_out_the_stop_target_and_reads_the_actor_logs(tmp_path):
    import tomllib

    from bench import product_path
    from shared.experiment import load_experiment

    path = product_path._bench_experiment(
        product_path.ROOT / "experiments/emitter/appo.toml", 1234, tmp_path, "x", quiet=True
    )
    experiment = load_experiment(path)  # still a valid experiment
    assert experiment.budget.env_steps == 1234 and "stop" not in tomllib.loads(path.read_text())
    assert experiment.evaluation.final_episodes == 10 and experiment.task_args == {"reward": "gain"}
    assert experiment.algorithm.config["keep_pace"] is False
    logs = tmp_path / "logs"
    logs.mkdir()
    (logs / "actor-1.log").write_text(
        "x INFO actor a on job j, time spent: env 5%, policy 20%, record 1%, bus 3%, wait 71%\n"
    )
    (logs / "api.log").write_text("time spent: env 99%\n")  # not an actor's
    [shares] = product_path.actor_shares(logs)
    assert shares == {"env": 0.05, "policy": 0.2, "record": 0.01, "bus": 0.03, "wait": 0.71}


def test_learner_costs_split_the_loop_between_actor_and_learner():
    from bench import learner_costs

    result = learner_costs.measure("experiments/cartpole/ppo.toml", seconds=0.5)
    assert result["algorithm"] == "ppo" and result["env_steps"] > 0 and result["updates"] >= 1
    assert 0 < result["learner_share"] < 1
    assert result["actor_s_per_step"] > 0 and result["learner_s_per_row"] > 0
    ratio = result["actor_s_per_step"] / result["learner_s_per_row"]
    assert result["actors_one_learner_feeds"] == pytest.approx(ratio)
    for path, _ in learner_costs.EXPERIMENTS.values():  # every one names a shipped experiment
        assert (learner_costs.ROOT / path).is_file()
