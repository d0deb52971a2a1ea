"""The active-sensing tools: ``zenrl tune`` and its controller policy files, and a tiny-budget
run of ``zenrl figures active_sensing fig3`` (LSPI learning through the learner interface)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from services.evaluator.contenders import resolve_policy
from shared.bus.messages import encode_message
from shared.evaluation import evaluate
from shared.policies.loading import decode_policy_file, policy_from_weights
from shared.tasks import get_task
from studies.active_sensing.figures import main as figures_main
from studies.common.tune import parse_grid, tune, tuned_weights

TASK = get_task("active_sensing")


def test_parse_grid():
    assert parse_grid(["threshold=0.5,1", "close_cm=30"]) == {
        "threshold": [0.5, 1.0],
        "close_cm": [30.0],
    }
    for bad in (["threshold"], ["threshold=a,b"], ["threshold="], []):
        with pytest.raises(ValueError):
            parse_grid(bad)


def test_tune_picks_the_best_and_the_policy_file_replays_it(tmp_path: Path):
    best, rows = tune(TASK, "pointing", {"threshold": [0.5, 50.0]}, episodes=3, seed=0)
    assert len(rows) == 2 and best["threshold"] in (0.5, 50.0)
    top = max(rows, key=lambda r: (r["mean_return"], r["mean_return"]))
    assert best == top["params"]
    path = tmp_path / "pointing_tuned.msgpack"
    weights = tuned_weights(TASK, "pointing", best, rows, {"episodes": 3})
    path.write_bytes(encode_message(weights))
    loaded = decode_policy_file(path.read_bytes())
    policy = policy_from_weights(loaded.params, loaded.meta)
    assert policy.controller.threshold == best["threshold"]  # type: ignore[attr-defined]
    # The file plays exactly as the controller it stores, on the same seeded episodes.
    replay = evaluate(TASK, "file", resolve_policy(TASK, f"checkpoint:{path}"), 3, 0)
    assert replay.mean_return == pytest.approx(top["mean_return"])


def test_tune_rejects_unknown_controllers_and_parameters():
    with pytest.raises(ValueError, match="no controller"):
        tune(TASK, "staring", {"threshold": [1.0]}, episodes=1, seed=0)
    with pytest.raises(ValueError, match="does not take"):
        tune(TASK, "pointing", {"treshold": [1.0]}, episodes=1, seed=0)


def test_fig3_tiny_budget(tmp_path: Path):
    experiment = tmp_path / "lspi.toml"
    experiment.write_text(
        'name = "tiny"\ntask = "active_sensing"\nseed = 3\n[algorithm]\nname = "lspi"\n'
        "[algorithm.config]\nbatch_episodes = 3\n[budget]\nenv_steps = 100\n"
    )
    out = tmp_path / "out"
    code = figures_main(
        [
            "fig3",
            "--experiment",
            str(experiment),
            "--episodes",
            "6",
            "--baselines",
            "pointing,ball",
            "--baseline-episodes",
            "2",
            "--eval-episodes",
            "2",
            "--out",
            str(out),
        ]
    )
    assert code == 0
    summary = json.loads((out / "fig3_fig3.json").read_text())
    assert summary["updates"] == 2 and len(summary["batches"]) == 2
    assert set(summary["baselines"]) == {"pointing", "ball"}
    assert (out / "fig3_fig3.png").stat().st_size > 0
    policy = decode_policy_file((out / "fig3_policy.msgpack").read_bytes())
    assert policy.meta["family"] == "linear_q" and policy.meta["experiment"] == "tiny"
    assert np.isfinite(policy.params["w"]).all() and np.any(policy.params["w"] != 0)
    # The same policy through the other figures, tiny: Fig. 3(c), Table 1 and the looks plot.
    file = f"checkpoint:{out / 'fig3_policy.msgpack'}"
    opponent = [
        "opponent",
        "--experiment",
        str(experiment),
        "--policy",
        file,
        "--episodes",
        "6",
        "--level-episodes",
        "2",
        "--out",
        str(out),
    ]
    assert figures_main(opponent) == 0
    fig3c = json.loads((out / "fig3c_opponent.json").read_text())
    assert len(fig3c["curves"]["warm start"]) == len(fig3c["curves"]["from scratch"]) == 2
    assert (
        figures_main(
            ["table1", "--policies", f"{file},ball", "--episodes", "2", "--hard", "--out", str(out)]
        )
        == 0
    )
    table = json.loads((out / "table1_table1.json").read_text())
    assert [r["policy"] for r in table["rows"]] == ["fig3_policy", "ball"] and table["hard"]
    assert sum(table["rows"][0][k] for k in ("goal", "miss", "failed_grab", "lost", "timeout")) == 2
    assert figures_main(["looks", "--policy", file, "--episodes", "2", "--out", str(out)]) == 0
    assert (out / "learned_looks.png").stat().st_size > 0
    assert figures_main(["ceiling", "--episodes", "2", "--out", str(out)]) == 0
    oracle = json.loads((out / "oracle_ceiling.json").read_text())
    assert sum(oracle["outcomes"].values()) == 2 and oracle["task_args"] == {}
    assert (
        figures_main(
            [
                "ceiling",
                "--episodes",
                "1",
                "--task-arg",
                "frames_per_decision=2",
                "--tag",
                "two",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    two = json.loads((out / "two_ceiling.json").read_text())
    assert two["task_args"] == {"frames_per_decision": 2}
    with pytest.raises(SystemExit, match="--task-arg"):
        figures_main(["ceiling", "--task-arg", "frames_per_decison=2", "--out", str(out)])
