"""Key expressions, the in-memory bus, bounded inboxes and sequence tracking."""

from __future__ import annotations

import pytest

from shared.bus import keys
from shared.bus.inbox import Inbox, SequenceTracker
from shared.bus.keyexpr import intersects
from shared.bus.memory import InMemoryBus
from shared.bus.qos import EXPERIENCE


@pytest.mark.parametrize(
    ("a", "b", "expected"),
    [
        ("a/b/c", "a/b/c", True),
        ("a/*/c", "a/b/c", True),
        ("a/*", "a/b/c", False),
        ("a/**", "a/b/c", True),
        ("a/**/c", "a/c", True),
        ("a/**/c", "a/x/y/c", True),
        ("a/b", "a/c", False),
        ("**", "x", True),
    ],
)
def test_intersects(a, b, expected):
    assert intersects(a, b) is expected
    assert intersects(b, a) is expected


def test_ids_cannot_inject_wildcards():
    with pytest.raises(ValueError):
        keys.transitions("job/*", "a")
    with pytest.raises(ValueError):
        keys.weights("**")
    assert keys.parse_member(keys.job_member("j1", "actor", "a1")) == ("j1", "actor", "a1")
    assert keys.job_of(keys.weights("j1")) == "j1"


def test_memory_bus_pub_sub_query_and_liveliness():
    bus = InMemoryBus()
    got = []
    pub = bus.publisher(keys.transitions("j1", "a1"), EXPERIENCE)
    assert not pub.has_subscribers()
    handle = bus.subscribe(keys.transitions("j1"), lambda k, p: got.append((k, p)))
    assert pub.wait_for_subscribers(0.1)
    pub.put(b"x")
    assert got == [(keys.transitions("j1", "a1"), b"x")]
    handle.close()
    pub.put(b"y")
    assert len(got) == 1
    bus.serve("q/a", lambda sel: [("q/a", b"answer")])
    assert bus.query("q/*", 0.1) == [("q/a", b"answer")]
    events = []
    bus.watch_alive(keys.alive(), lambda k, alive: events.append(alive))
    token = bus.declare_alive(keys.alive("actor", "a1"))
    assert bus.alive(keys.alive("actor"), 0.1) == [keys.alive("actor", "a1")]
    token.close()
    assert bus.alive(keys.alive("actor"), 0.1) == []
    assert events == [True, False]


def test_inbox_is_bounded_and_counts_overflow():
    inbox = Inbox(2)
    assert inbox.offer("k", b"1") and inbox.offer("k", b"2")
    assert not inbox.offer("k", b"3")
    assert inbox.overflow == 1
    assert inbox.take(0.01) == ("k", b"1")
    assert inbox.drain() == [("k", b"2")]
    assert inbox.take(0.01) is None


def test_sequence_tracker_counts_gaps_and_duplicates():
    tracker = SequenceTracker()
    assert tracker.observe("r1", 0)
    assert tracker.observe("r1", 1)
    assert tracker.observe("r1", 4)  # 2 and 3 missing
    assert not tracker.observe("r1", 4)
    assert not tracker.observe("r1", 2)
    assert tracker.observe("r2", 0)  # a restarted sender has a new id
    assert (tracker.gaps, tracker.duplicates) == (2, 2)
