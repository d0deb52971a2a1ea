"""Every algorithm declares what it needs of its host (issue 24): a `LearnerSpec` that the
learner service reads instead of probing the algorithm, and the protocol doc's table of them."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import pytest

from shared.algorithms.base import Learner, LearnerSpec
from shared.algorithms.registry import ALGORITHMS, build_algorithm
from shared.experiment import load_experiment
from shared.tasks import get_task
from tests.golden.training import RUNS

ROOT = Path(__file__).resolve().parents[1]


def built(name: str) -> Learner:
    run = RUNS[name]  # the golden training run's experiment and config
    experiment = load_experiment(ROOT / "experiments" / run.experiment)
    algorithm = experiment.algorithm.model_copy(
        update={"name": name, "config": {**experiment.algorithm.config, **run.config}}
    )
    experiment = experiment.model_copy(update={"algorithm": algorithm})
    env = get_task(experiment.task).make_env(**experiment.task_args)
    try:
        return build_algorithm(experiment, env.observation_space, env.action_space)
    finally:
        env.close()


def doc_table() -> dict[str, dict[str, str]]:
    text = (ROOT / "docs" / "protocol.md").read_text()
    section = text[text.index("## What a learner declares") :]
    section = section[: section.index("\n## ", 10)]
    rows: dict[str, dict[str, str]] = {}
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 6 and cells[0].startswith("`") and cells[1] in ("yes", "no"):
            for name in re.findall(r"`(\w+)`", cells[0]):
                columns = ("on", "pacing", "data", "deltas", "extras")
                rows[name] = dict(zip(columns, cells[1:], strict=True))
    return rows


def test_every_registered_algorithm_has_a_golden_run_and_a_row_in_the_doc() -> None:
    assert set(ALGORITHMS) <= set(RUNS)
    assert set(doc_table()) == set(ALGORITHMS)


@pytest.mark.parametrize("name", sorted(ALGORITHMS))
def test_each_algorithm_is_a_learner_and_the_doc_says_what_its_spec_says(name: str) -> None:
    learner: Any = built(name)
    assert isinstance(learner, Learner)
    spec = learner.spec
    assert isinstance(spec, LearnerSpec) and spec.name == name
    row = doc_table()[name]
    assert row["on"] == ("yes" if spec.on_policy else "no")
    assert row["data"] == spec.data_kind
    assert row["deltas"] == ("yes" if spec.deltas else "no")
    assert row["extras"] == ", ".join(f"`{e}`" for e in spec.extras)
    if spec.pacing is None:
        assert row["pacing"] == ""
    else:
        assert row["pacing"].endswith(spec.pacing)
        field = re.fullmatch(r"`(\w+)` \w+", row["pacing"])
        assert field is not None
        assert getattr(learner.config, field.group(1)) == spec.per_version


def test_a_spec_paces_in_rows_or_episodes_with_an_amount() -> None:
    assert LearnerSpec("x", True, pacing="rows", per_version=8).pacing_meta() == {
        "rows_per_version": 8
    }
    assert LearnerSpec("x", False).pacing_meta() == {}
    with pytest.raises(ValueError, match="go together"):
        LearnerSpec("x", True, pacing="episodes")
    with pytest.raises(ValueError, match="at least 1"):
        LearnerSpec("x", True, pacing="rows", per_version=0)
