"""The stack's supervisor, on cheap stand-in children: no zenoh, no services, a few seconds."""

from __future__ import annotations

import logging
import sys
import time

import pytest

import services.launcher as launcher
from services.launcher import RestartPolicy, Stack

SLEEPER = [sys.executable, "-c", "import time; time.sleep(60)"]
CRASHER = [sys.executable, "-c", "import sys; sys.exit(3)"]


@pytest.fixture
def stand_in_children(monkeypatch):
    """Every service sleeps, except those named in the returned set, which exit at once with 3;
    the start-up readiness waits (router port, API /healthz) pass at once."""
    crashing: set[str] = set()
    monkeypatch.setattr(
        launcher, "zenrl_command", lambda service: CRASHER if service in crashing else SLEEPER
    )
    monkeypatch.setattr(Stack, "_wait_port", lambda self, port, timeout: None)
    monkeypatch.setattr(Stack, "wait_ready", lambda self, timeout: None)
    return crashing


def wait_for(predicate, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


def assert_all_reaped(stack: Stack) -> None:
    assert not stack.supervisor_running
    assert {name: process.poll() is not None for name, process in stack.processes.items()} == {
        name: True for name in stack.processes
    }


def test_backoff_doubles_up_to_the_cap_and_resets_after_a_long_uptime():
    policy = RestartPolicy()
    delays, previous = [], None
    for _ in range(10):
        previous = policy.delay_s(previous, uptime_s=1.0)
        delays.append(previous)
    assert delays == [0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 30.0, 30.0, 30.0, 30.0]
    assert policy.delay_s(30.0, uptime_s=59.9) == 30.0
    assert policy.delay_s(30.0, uptime_s=60.0) == 0.5
    # A day of crash loop at the cap stays at the cap (no overflow from counting crashes).
    for _ in range(5000):
        previous = policy.delay_s(previous, uptime_s=0.1)
    assert previous == 30.0


def test_a_child_that_keeps_dying_waits_longer_each_time(tmp_path, stand_in_children, caplog):
    stand_in_children.add("learner")
    stack = Stack(var_dir=tmp_path, supervise=False)
    try:
        stack.spawn("learner", "learner")
        now = time.monotonic()  # the supervisor's clock, stepped by hand from here
        waits = []
        for _ in range(8):
            stack.processes["learner"].wait(timeout=10)
            stack.supervise_once(now)  # notices the exit, schedules the restart
            delay = stack._children["learner"].restart_at - now
            stack.supervise_once(now + delay - 0.01)
            assert stack.processes["learner"].poll() is not None, "restarted before its delay"
            now += delay
            stack.supervise_once(now)
            waits.append(round(delay, 3))
        assert waits == [0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 30.0, 30.0]
        assert stack.restarts["learner"] == 8
        # Up a minute this time: the next restart is quick again.
        stack.processes["learner"].wait(timeout=10)
        stack.supervise_once(now + 60.0)
        assert stack._children["learner"].restart_at == pytest.approx(now + 60.5)
        warnings = [r for r in caplog.records if r.name == "zenrl.launcher"]
        assert all(r.levelno == logging.WARNING for r in warnings if "exited" in r.getMessage())
        assert "learner exited with 3" in warnings[0].getMessage()
        assert "restart 1 in 0.5 s" in warnings[0].getMessage()
    finally:
        stack.stop(timeout=5)
    assert_all_reaped(stack)


def test_a_sigkilled_child_is_reaped_and_restarted(tmp_path, stand_in_children, caplog):
    caplog.set_level(logging.WARNING, logger="zenrl.launcher")
    with Stack(var_dir=tmp_path, actors=1) as stack:
        assert stack.supervisor_running
        killed = stack.processes["actor-1"]
        stack.kill("actor-1")
        wait_for(lambda: stack.restarts["actor-1"] == 1, 5, "the restart")
        restarted = stack.processes["actor-1"]
        assert restarted.pid != killed.pid
        assert restarted.poll() is None
        assert killed.returncode == -9
        assert (tmp_path / "logs" / "actor-1.log").exists()
        [warning] = [r for r in caplog.records if r.levelno == logging.WARNING]
        assert warning.name == "zenrl.launcher"
        assert warning.getMessage().startswith("actor-1 exited with -9 after ")
        assert warning.getMessage().endswith(" s up; restart 1 in 0.5 s")
        assert {name for name, count in stack.restarts.items() if count} == {"actor-1"}
    assert_all_reaped(stack)


def test_spawn_of_a_running_child_returns_it(tmp_path, stand_in_children):
    stack = Stack(var_dir=tmp_path, supervise=False)
    try:
        first = stack.spawn("actor-1", "sim_actor")
        assert stack.spawn("actor-1", "sim_actor") is first
        with pytest.raises(ValueError, match="already runs"):
            stack.spawn("actor-1", "api")
    finally:
        stack.stop(timeout=5)
    assert_all_reaped(stack)


def test_stop_ends_the_supervisor_and_every_child(tmp_path, stand_in_children):
    stack = Stack(var_dir=tmp_path, actors=3)
    stack.start()
    assert len(stack.processes) == 7
    stack.stop(timeout=5)
    assert_all_reaped(stack)
    time.sleep(0.6)  # a stopped supervisor brings nothing back
    assert_all_reaped(stack)


def test_without_supervision_nothing_is_restarted(tmp_path, stand_in_children):
    with Stack(var_dir=tmp_path, actors=1, supervise=False) as stack:
        assert not stack.supervisor_running
        killed = stack.processes["actor-1"]
        stack.kill("actor-1")
        time.sleep(1.2)  # past the first delay and two supervisor periods
        assert stack.processes["actor-1"] is killed
        assert set(stack.restarts.values()) == {0}
    assert_all_reaped(stack)
