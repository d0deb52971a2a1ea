"""Deployment settings from ZENRL_* variables: every field gets its declared type."""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import pytest
import zenoh

from services.cli import main as cli_main
from services.common.acl import per_host_actor_rules
from services.common.jobs import new_instance_id
from services.common.settings import Settings, load_settings
from shared.bus import keys

ACL_CONFIG = Path(__file__).resolve().parents[1] / "deploy" / "zenoh" / "router-acl.json5"


def test_numbers_and_flags_from_the_environment_get_their_types():
    settings = load_settings(
        {
            "ZENRL_TORCH_THREADS": "1",
            "ZENRL_LEASE_MS": "2000",
            "ZENRL_API_PORT": "9000",
            "ZENRL_SHM": "false",
            "ZENRL_CONNECT": "tcp/10.0.0.1:7447,tcp/10.0.0.2:7447",
        }
    )
    assert settings.torch_threads == 1 and settings.lease_ms == 2000 and settings.api_port == 9000
    assert settings.shm is False
    assert list(settings.connect) == ["tcp/10.0.0.1:7447", "tcp/10.0.0.2:7447"]


def test_every_int_field_is_parsed_as_an_int():
    """A new int field must not stay a string (ZENRL_TORCH_THREADS once crashed the learner)."""
    ints = [f.name for f in dataclasses.fields(Settings) if f.type in (int, "int")]
    settings = load_settings({f"ZENRL_{name.upper()}": "3" for name in ints})
    assert ints and all(getattr(settings, name) == 3 for name in ints)


def test_bad_values_are_refused_with_the_variable_named():
    with pytest.raises(ValueError, match="ZENRL_TORCH_THREADS"):
        load_settings({"ZENRL_TORCH_THREADS": "many"})


def test_instance_ids_name_their_machine_and_stay_key_segments():
    labelled = new_instance_id("actor", "gpu 3.lab")
    assert labelled.startswith("actor-gpu-3.lab-") and keys.check_id(labelled)
    assert new_instance_id("actor", "gpu 3.lab") != labelled  # the random suffix
    assert keys.check_id(new_instance_id("evaluator", "h" * 200))  # cut to fit 64 characters
    assert re.fullmatch(r"learner-[0-9a-f]{8}", new_instance_id("learner", "//"))  # no label left
    assert re.fullmatch(r"actor-x-[0-9a-f]{8}", new_instance_id("actor", "x" + "-" * 39 + "y"))
    assert keys.check_id(new_instance_id("actor"))  # this machine's host name, whatever it is
    assert load_settings({"ZENRL_HOST_LABEL": "a1"}).host_label == "a1"


def test_a_per_host_actor_refuses_an_id_its_user_may_not_use(monkeypatch):
    monkeypatch.setenv("ZENRL_USER", "actor-a1")
    monkeypatch.setenv("ZENRL_HOST_LABEL", "a2")
    with pytest.raises(SystemExit, match="ZENRL_HOST_LABEL=a1"):
        cli_main(["actor"])


def test_per_host_rules_confine_each_host_to_its_own_actor_ids():
    acl = json.loads(zenoh.Config.from_file(str(ACL_CONFIG)).get_json("access_control"))
    rewritten = per_host_actor_rules(acl, ["a1", "egress"])
    subjects = {s["id"]: s["usernames"] for s in rewritten["subjects"]}
    assert "actor" not in subjects and subjects["actor-egress"] == ["actor-egress"]
    ids = [rule["id"] for rule in rewritten["rules"]]
    assert len(ids) == len(set(ids))  # a host named like a rule suffix clashes with nothing
    rules = {rule["id"]: rule for rule in rewritten["rules"]}
    assert rules["actor-publish@a1"]["key_exprs"] == [
        "zenrl/v1/jobs/*/transitions/actor-a1-$*",
        "zenrl/v1/jobs/*/episodes/actor-a1-$*",
        "zenrl/v1/jobs/*/stats/actor/actor-a1-$*",
    ]
    assert rules["actor-serve@a1"]["key_exprs"] == ["zenrl/v1/jobs/*/episode_log/actor-a1-$*"]
    policy = next(p for p in rewritten["policies"] if p["id"] == "actor-a1")
    assert "actor-publish" not in policy["rules"] and "actor-publish@a1" in policy["rules"]
    assert acl["subjects"] != rewritten["subjects"]  # the input is left as it was
    for bad in (["a-1"], ["a1", "a1"], ["a1\n"], []):
        with pytest.raises(ValueError):
            per_host_actor_rules(acl, bad)


BLAS_AFTER_START = """
import json, threading
from threadpoolctl import threadpool_info
from services.common.settings import load_settings
from services.roles import start_role
running = start_role("evaluator", load_settings())
print(json.dumps([pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"]))
running.stop()
"""


@pytest.mark.parametrize(("setting", "threads"), [(None, 1), ("0", 2), ("2", 2)])
def test_a_service_process_caps_numpys_blas_threads(setting, threads, tmp_path):
    """A service caps numpy's BLAS pool at ZENRL_BLAS_THREADS (default 1): OpenBLAS's threads on
    cores the other services use made the numpy PPO step 1.6x slower per row."""
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if not k.startswith("ZENRL_")}
    # The library's own default is one thread per core: 2 here, on any machine.
    env.update(OPENBLAS_NUM_THREADS="2", ZENRL_VAR_DIR=str(tmp_path))
    if setting is not None:
        env["ZENRL_BLAS_THREADS"] = setting
    done = subprocess.run(
        [sys.executable, "-c", BLAS_AFTER_START],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    # Its stderr in the failure: once, under the full suite's load, this process died of SIGABRT.
    assert done.returncode == 0, f"exit {done.returncode}: {done.stderr[-3000:]}"
    pools = json.loads(done.stdout.strip().splitlines()[-1])
    assert pools == [threads, threads]  # numpy's OpenBLAS and scipy's


def test_negative_thread_counts_are_refused():
    with pytest.raises(ValueError, match="ZENRL_BLAS_THREADS"):
        load_settings({"ZENRL_BLAS_THREADS": "-1"})
