"""Quality of service per kind of traffic, independent of zenoh's enums.

The zenoh bus maps these onto zenoh priorities and congestion control; ``docs/protocol.md``
explains each choice. In short: data never waits behind nothing more urgent than itself, and
nothing that must arrive is sent with the drop policy.
"""

from __future__ import annotations

from dataclasses import dataclass

PRIORITIES = ("real_time", "interactive_high", "interactive_low", "data_high", "data", "data_low")


@dataclass(frozen=True)
class QoS:
    priority: str  # one of PRIORITIES, highest first
    block: bool  # True: block the publisher when the link is congested; False: drop
    express: bool = False  # True: skip batching (control only: it costs throughput)

    def __post_init__(self) -> None:
        if self.priority not in PRIORITIES:
            raise ValueError(f"unknown priority {self.priority!r}")


# Control messages are rare and must jump the queue.
CONTROL = QoS("interactive_high", block=True, express=True)
# Weights must all arrive and must not queue behind bulk transitions.
WEIGHTS = QoS("data_high", block=True)
# Small, low-rate reports: episode summaries, learner status, evaluations.
REPORTS = QoS("interactive_low", block=True)
# Bulk experience: the lowest priority used, blocking so that nothing is silently lost.
EXPERIENCE = QoS("data", block=True)
