"""``zenrl report`` (studies/report.py): the table's figures from policies played on report
seeds, its verdicts, and the spec's checks."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from pydantic import ValidationError

from services.cli import main
from studies.report import ReportSpec, TaskEntry, evaluate_task

SPEC = """
seed = 2_000_000

[[tasks]]
task = "cartpole"
paper = "none: a smoke test"
headline = "the hand-written rule balances"
metric = "{metric}"
target = {target}
learned = ["pole_angle", "pole_angle"]
baselines = ["random"]
episodes = 12
label = "cartpole, smoke"
note = "A note under the section."

[[secondary]]
label = "pole_angle alone"
task = "cartpole"
paper = "balances all 500 steps"
paper_value = 480.0
metric = "length"
policy = "pole_angle"
episodes = 12
note = "Why the gap."

[[secondary]]
label = "pole_angle against random"
task = "cartpole"
paper = "always balances, random never"
paper_value = 1.0
metric = "success"
policy = "pole_angle"
versus = "random"
episodes = 12
"""


def entry(metric: str = "success", target: float = 0.9, **changes: object) -> TaskEntry:
    fields = dict(
        task="cartpole", paper="p", headline="h", metric=metric, target=target,
        learned=["pole_angle", "pole_angle"], baselines=["random"], episodes=12,
    )  # fmt: skip
    return TaskEntry.model_validate({**fields, **changes})


def test_a_policy_that_beats_its_baseline_and_its_target_holds() -> None:
    result = evaluate_task(entry(), 2_000_000, resamples=200)
    assert result.seeds == 2 and result.per_seed == [1.0, 1.0]  # pole_angle balances 500 steps
    assert result.mean.estimate == 1.0
    [random] = result.comparisons
    assert random.baseline_score == 0.0 and random.difference.low == 1.0  # every episode
    assert random.mcnemar_p == pytest.approx(2 * 0.5**12)  # 12 discordant, all one way
    assert not result.holds  # two seeds: three are needed before a headline "holds"
    assert result.verdict == "holds on this seed (only 2 training seeds: 3 needed)"


def test_the_verdict_names_every_miss_with_its_size() -> None:
    missed = evaluate_task(entry(target=1.5), 2_000_000, resamples=200)
    assert "misses the target of 150.0% by 50.0%" in missed.verdict
    lost = evaluate_task(
        entry(learned=["random"] * 3, baselines=["pole_angle"]), 2_000_000, resamples=200
    )
    assert not lost.holds and "against pole_angle the paired 95% interval" in lost.verdict
    shown = evaluate_task(
        entry(learned=["random"] * 3, baselines=["pole_angle"], must_beat=[], target=0.0),
        2_000_000,
        resamples=200,
    )
    assert shown.holds and shown.verdict == "holds"  # compared, not claimed
    length = evaluate_task(entry(metric="length", target=400.0), 2_000_000, resamples=200)
    # Lower is better for a length: 500 steps "miss" a target of 400, and beat random only
    # the other way round (random falls fast, so its episodes are shorter).
    assert "misses the target of 400.00 by 100.00" in length.verdict
    assert length.comparisons[0].difference.estimate < 0


def test_the_spec_refuses_unknown_keys_and_report_refuses_other_seeds(tmp_path: Path) -> None:
    with pytest.raises(ValidationError, match="extra"):
        ReportSpec.model_validate({"tasks": [], "colour": "blue"})
    spec = tmp_path / "report.toml"
    spec.write_text(SPEC.format(metric="success", target=0.9).replace("2_000_000", "0"))
    with pytest.raises(SystemExit, match="not report seeds"):
        main(["report", "--spec", str(spec), "--out", str(tmp_path / "out.md")])
    spec.write_text(
        SPEC.format(metric="success", target=0.9).replace(
            '"pole_angle", ', '"checkpoint:nope.msgpack", '
        )
    )
    with pytest.raises(SystemExit, match="nope.msgpack.*make record-runs"):
        main(["report", "--spec", str(spec), "--out", str(tmp_path / "out.md")])
    with pytest.raises(SystemExit, match="report.toml"):
        main(["report", "--spec", str(tmp_path / "missing" / "report.toml")])


def test_zenrl_report_writes_the_table_and_its_json(tmp_path: Path) -> None:
    spec = tmp_path / "report.toml"
    spec.write_text(SPEC.format(metric="return", target=400.0))
    out, figures = tmp_path / "README.md", tmp_path / "report.json"
    assert main(["report", "--spec", str(spec), "--out", str(out), "--json", str(figures),
                 "--resamples", "100"]) == 0  # fmt: skip
    text = out.read_text()
    row = (
        "| cartpole, smoke | the hand-written rule balances | return | 2 | 500.00 [500.00, 500.00]"
    )
    assert row in text and "\nA note under the section.\n" in text
    assert "`zenrl report`" in text and "report episodes from seed 2000000" in text
    written = json.loads(figures.read_text())
    [result] = written["tasks"]
    assert result["per_seed"] == [500.0, 500.0] and result["comparisons"][0]["baseline"] == "random"
    # The secondary rows: a policy's own score against the paper's figure, and a paired one.
    alone, paired = written["secondary"]
    assert alone["figure"]["estimate"] == 500.0 and alone["gap"] == pytest.approx(20.0)
    assert alone["versus"] is None and alone["first_seed"] == 2_000_000
    assert paired["figure"]["estimate"] == 1.0 and paired["versus_score"]["estimate"] == 0.0
    assert paired["gap"] == pytest.approx(0.0)
    alone_row = "| pole_angle alone | balances all 500 steps | pole_angle | 12 |"
    assert f"{alone_row} 500.00 [500.00, 500.00] | +20.00 |" in text
    assert "| pole_angle vs random | 12 | +100.0 pts [+100.0 pts, +100.0 pts] | +0.0 pts |" in text
    assert "- **pole_angle alone** (pole_angle 500.00 [500.00, 500.00]). Why the gap." in text
