"""The chaos suite, each scenario once (``tests/chaos/scenarios.py`` says what each asserts).
``make chaos`` runs them longer and writes docs/reliability.md."""

from __future__ import annotations

import pytest

from services.launcher import Stack
from tests.chaos import scenarios

pytestmark = pytest.mark.e2e


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    with Stack(var_dir=tmp_path_factory.mktemp("chaos"), actors=2) as running:
        yield running


@pytest.fixture
def client(stack):
    api = scenarios.Client(stack)
    yield api
    api.close()


def test_bus_fuzz_on_every_key_is_counted_exactly(stack, client) -> None:
    figures = scenarios.bus_fuzz(stack, client, per_key=30)
    assert figures["counted"] == figures["sent"] == 7 * 30


def test_hostile_well_formed_messages_leave_the_job_its_actors(stack, client) -> None:
    scenarios.hostile_messages(stack, client)


@pytest.mark.parametrize("role", ["evaluator", "learner", "actor-1", "api", "router"])
def test_a_sigkilled_role_is_restarted_and_the_job_finishes(stack, client, role) -> None:
    figures = scenarios.kill_role(stack, client, role)
    if role == "evaluator":
        assert figures["taken_over_s"] <= 30.0


def test_stop_is_honoured_within_10_s_with_a_frozen_learner(stack, client) -> None:
    assert scenarios.stop_a_hung_job(stack, client)["honoured_s"] <= 10.0


def test_poisoned_requests_are_refused_and_jobs_still_run(stack, client) -> None:
    scenarios.poisoned_requests(stack, client)
