"""Sweep expansion, tables, and resuming after an interruption (with a fake API client)."""

from __future__ import annotations

import json

import pytest

from services.sweep import run_sweep
from shared.sweep import Sweep, expand, markdown, tables

SWEEP_TOML = """
name = "mini"
experiment = "base.toml"
seeds = [0, 1]

[overrides]
"budget.env_steps" = 5000

[[axes]]
name = "Network"
values = [
  { label = "10", set = { "algorithm.config.hidden_sizes" = [10] } },
  { label = "60x60", set = { "algorithm.config.hidden_sizes" = [60, 60] } },
]

[[axes]]
name = "Activation"
values = [
  { label = "tanh", set = { "algorithm.config.activation" = "tanh" } },
  { label = "relu", set = { "algorithm.config.activation" = "relu" } },
]

[[criteria]]
name = "Success"
above = 100.0
"""

BASE_TOML = """
name = "base"
task = "cartpole"
[algorithm]
name = "ppo"
[budget]
env_steps = 1000
"""


@pytest.fixture
def sweep_file(tmp_path):
    (tmp_path / "base.toml").write_text(BASE_TOML)
    path = tmp_path / "mini.toml"
    path.write_text(SWEEP_TOML)
    return path


def test_expand_sets_paths_and_seeds(sweep_file):
    import tomllib

    sweep = Sweep.model_validate(tomllib.loads(SWEEP_TOML))
    runs = expand(sweep, tomllib.loads(BASE_TOML))
    assert len(runs) == 2 * 2 * 2
    assert len({r.run_id for r in runs}) == len(runs)
    first = runs[0]
    assert first.experiment["budget"]["env_steps"] == 5000
    assert first.experiment["algorithm"]["config"] == {"hidden_sizes": [10], "activation": "tanh"}
    assert first.labels == {"Network": "10", "Activation": "tanh"}


def test_tables_are_fractions_per_label():
    import tomllib

    sweep = Sweep.model_validate(tomllib.loads(SWEEP_TOML))
    results = [
        {"labels": {"Network": "10", "Activation": "tanh"}, "value": 150.0},
        {"labels": {"Network": "10", "Activation": "relu"}, "value": 50.0},
        {"labels": {"Network": "60x60", "Activation": "tanh"}, "value": None},
        {"labels": {"Network": "60x60", "Activation": "relu"}, "value": 101.0},
    ]
    grouped = tables(sweep, results)
    assert grouped["Network"] == [
        {"Network": "10", "runs": 2, "Success": 0.5},
        {"Network": "60x60", "runs": 2, "Success": 0.5},
    ]
    assert grouped["Activation"][0] == {"Activation": "tanh", "runs": 2, "Success": 0.5}
    assert "| 10 | 2 | 0.500 |" in markdown(sweep, grouped)


class FakeClient:
    """Finishes every job at once; can be told to fail (interrupt) on the n-th submission."""

    def __init__(self, interrupt_at: int | None = None) -> None:
        self.submitted: list[dict] = []
        self.interrupt_at = interrupt_at
        self.stopped: list[str] = []

    def submit(self, experiment, seed=None, actors=None):
        self.submitted.append(experiment)
        return {"id": f"job-{len(self.submitted)}"}

    def wait(self, job_id, timeout, on_update=None):
        if self.interrupt_at is not None and len(self.submitted) == self.interrupt_at:
            raise KeyboardInterrupt
        hidden = self.submitted[-1]["algorithm"]["config"]["hidden_sizes"]
        value = 200.0 if len(hidden) > 1 else 10.0
        rows = [{"policy": "learned", "mean_return": value}]
        return {
            "id": job_id,
            "state": "done",
            "env_steps": 5000,
            "final_evaluation": {"rows": rows},
        }

    def stop(self, job_id):
        self.stopped.append(job_id)


def test_sweep_resumes_after_interruption(sweep_file, tmp_path):
    state, out = tmp_path / "state", tmp_path / "out"
    interrupted = FakeClient(interrupt_at=3)
    with pytest.raises(KeyboardInterrupt):
        run_sweep(str(sweep_file), interrupted, state, out)
    assert interrupted.stopped == ["job-3"]
    lines = (state / "mini" / "results.jsonl").read_text().splitlines()
    assert len(lines) == 2
    resumed = FakeClient()
    results = run_sweep(str(sweep_file), resumed, state, out)
    assert len(resumed.submitted) == 6  # only the runs not recorded before
    assert len(results) == 8
    assert {json.loads(line)["run_id"] for line in lines} <= {r["run_id"] for r in results}
    table = (out / "mini_tables.md").read_text()
    assert "| 60x60 | 4 | 1.000 |" in table
    assert "| 10 | 4 | 0.000 |" in table
    assert (out / "mini_runs.csv").read_text().count("\n") == 9


def test_a_reduced_variant_keeps_its_own_results(sweep_file, tmp_path):
    state, out = tmp_path / "state", tmp_path / "out"
    run_sweep(str(sweep_file), FakeClient(), state, out, seeds=[0], set_values={"budget.x": 1})
    [variant] = [p.name for p in state.iterdir()]
    assert variant.startswith("mini-")
    full = FakeClient()
    run_sweep(str(sweep_file), full, state, out)
    assert len(full.submitted) == 8  # nothing from the reduced variant counts as done
    assert (out / f"{variant}_tables.md").exists() and (out / "mini_tables.md").exists()


def test_a_resumed_sweep_reruns_the_runs_whose_experiment_changed(sweep_file, tmp_path):
    state, out = tmp_path / "state", tmp_path / "out"
    run_sweep(str(sweep_file), FakeClient(), state, out)
    unchanged = FakeClient()
    run_sweep(str(sweep_file), unchanged, state, out)
    assert unchanged.submitted == []  # the same experiments: every run counts as done
    # The base experiment changes under the recorded runs: none of them counts any more.
    (tmp_path / "base.toml").write_text(BASE_TOML.replace("[budget]", "note = 1\n[budget]"))
    changed = FakeClient()
    results = run_sweep(str(sweep_file), changed, state, out)
    assert len(changed.submitted) == 8
    assert {r["job_id"] for r in results} == {f"job-{i}" for i in range(1, 9)}
    assert all(e["algorithm"]["note"] == 1 for e in changed.submitted)  # under [algorithm]
    # One axis value changes in the sweep file: only that value's runs (2 labels x 2 seeds) rerun.
    sweep_file.write_text(SWEEP_TOML.replace('activation" = "relu"', 'activation" = "gelu"'))
    edited = FakeClient()
    results = run_sweep(str(sweep_file), edited, state, out)
    assert len(edited.submitted) == 4
    assert all(e["algorithm"]["config"]["activation"] == "gelu" for e in edited.submitted)
    assert len(results) == 8
    assert (out / "mini_runs.csv").read_text().count("\n") == 9


def test_records_that_name_no_experiment_run_again(sweep_file, tmp_path):
    state, out = tmp_path / "state", tmp_path / "out"
    run_sweep(str(sweep_file), FakeClient(), state, out)
    results_path = state / "mini" / "results.jsonl"
    records = [json.loads(line) for line in results_path.read_text().splitlines()]
    for record in records[:3]:  # as a sweep wrote them before records named their experiment
        del record["experiment_sha256"]
    results_path.write_text("".join(json.dumps(r) + "\n" for r in records))
    resumed = FakeClient()
    run_sweep(str(sweep_file), resumed, state, out)
    assert len(resumed.submitted) == 3
