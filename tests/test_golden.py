"""Behaviour stays as recorded: every shipped policy and its task's controllers print the same
`zenrl eval`/`zenrl match --json` on fixed seeds as in ``tests/golden/data`` (issue 24's golden
set, recorded before the house was redesigned; ``python -m tests.golden.record`` rewrites it)."""

from __future__ import annotations

import json

import pytest

from tests.golden.cases import Case, cases, differences

CASES = cases()


def test_the_golden_set_covers_every_shipped_policy_and_only_recorded_cases() -> None:
    recorded = {path.stem for path in CASES[0].path.parent.glob("*.json")}
    assert recorded == {case.name for case in CASES}
    assert len(CASES) >= 22


@pytest.mark.parametrize("case", CASES, ids=lambda case: case.name)
def test_the_cli_prints_what_it_printed_when_recorded(case: Case) -> None:
    expected = json.loads(case.path.read_text())
    assert differences(expected, case.run()) == []


def test_differences_tell_a_changed_count_from_rounding() -> None:
    assert differences({"a": [1.0, 2]}, {"a": [1.0 + 1e-13, 2]}) == []
    assert differences({"a": [1.0, 2]}, {"a": [1.001, 2]}) == [".a[0]: 1.0, now 1.001"]
    assert differences({"n": 3}, {"n": 3.0}) == [".n: 3, now 3.0"]
    assert differences({"o": {"goal": 3}}, {"o": {"goal": 2, "fell": 1}}) == [
        ".o.fell: only in one",
        ".o.goal: 3, now 2",
    ]
