"""A policy file records the env arguments it was made on, and ``zenrl eval`` / ``zenrl match``
play it on them unless ``--task-arg`` says otherwise (as RLlib restores a checkpoint's
env_config)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from services.cli import main as cli_main
from services.evaluator.contenders import PolicyNotFound, play_task_args
from shared.bus.messages import Weights, encode_message
from shared.policies.loading import TASK_ARGS_META


def controller_file(path: Path, task_args: Any = None) -> str:
    """CartPole's pole_angle controller as a policy file, recording ``task_args`` if given."""
    meta: dict[str, Any] = {
        "family": "controller",
        "task": "cartpole",
        "controller": "pole_angle",
        "params": {},
    }
    if task_args is not None:
        meta[TASK_ARGS_META] = task_args
    weights = Weights(job_id="test", learner_id="test", seq=0, version=1, params={}, meta=meta)
    path.write_bytes(encode_message(weights))
    return f"checkpoint:{path}"


def eval_length(capsys, policy: str, *task_args: str) -> tuple[float, str]:
    argv = ["eval", "--task", "cartpole", "--policy", policy, "--episodes", "2", "--json"]
    for item in task_args:
        argv += ["--task-arg", item]
    assert cli_main(argv) == 0
    out, err = capsys.readouterr()
    return json.loads(out.strip().splitlines()[-1])["mean_length"], err


def test_eval_plays_a_policy_on_the_task_args_its_file_records(tmp_path, capsys):
    # pole_angle balances far past 7 steps, so the episode length is the recorded time limit
    recorded = controller_file(tmp_path / "p.msgpack", {"max_episode_steps": 7})
    length, err = eval_length(capsys, recorded)
    assert length == 7 and "task args from the policy file: {'max_episode_steps': 7}" in err
    length, err = eval_length(capsys, recorded, "max_episode_steps=4")
    assert length == 4 and "from the policy file" not in err  # the user's value wins
    length, _ = eval_length(capsys, controller_file(tmp_path / "none.msgpack"))
    assert length > 7  # a file that records nothing plays on the task's defaults


def test_two_files_that_record_different_values_need_the_user_to_choose(tmp_path):
    a = controller_file(tmp_path / "a.msgpack", {"max_episode_steps": 7, "render_mode": None})
    b = controller_file(tmp_path / "b.msgpack", {"max_episode_steps": 9})
    with pytest.raises(
        ValueError,
        match=r"a\.msgpack records task arg max_episode_steps=7 "
        r"and .*b\.msgpack records 9",
    ):
        play_task_args([a, b], {})
    assert play_task_args([a, b, "pole_angle"], {"max_episode_steps": 5}) == {
        "max_episode_steps": 5,
        "render_mode": None,
    }
    with pytest.raises(SystemExit, match="choose one with --task-arg max_episode_steps="):
        cli_main(["match", "--task", "cartpole", "--policies", f"{a},{b}", "--episodes", "1"])


def test_a_file_whose_task_args_are_not_a_map_is_named(tmp_path):
    bad = controller_file(tmp_path / "bad.msgpack", [1, 2])
    with pytest.raises(PolicyNotFound, match=r"bad\.msgpack: meta 'task_args' is \[1, 2\]"):
        play_task_args([bad], {})
    with pytest.raises(SystemExit, match=r"zenrl: checkpoint:.*bad\.msgpack: meta 'task_args'"):
        cli_main(["eval", "--task", "cartpole", "--policy", bad, "--episodes", "1"])
