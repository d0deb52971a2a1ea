"""Small fakes shared by the tests: a job source standing in for the API on a bus."""

from __future__ import annotations

from typing import Any

from shared.bus import keys, qos
from shared.bus.interface import Bus
from shared.bus.messages import Control, JobSpec, encode_message


class FakeJobSource:
    """Serves ``jobs/active`` like the API does and can publish control messages."""

    def __init__(self, bus: Bus) -> None:
        self.bus = bus
        self.jobs: list[JobSpec] = []
        self._handle = bus.serve(keys.jobs_active(), self._answer)

    def _answer(self, selector: str) -> list[tuple[str, bytes]]:
        return [(keys.jobs_active(), encode_message(spec)) for spec in self.jobs]

    def add(self, job_id: str, experiment: dict[str, Any]) -> JobSpec:
        spec = JobSpec(job_id=job_id, experiment=experiment)
        self.jobs.append(spec)
        return spec

    def stop(self, job_id: str) -> None:
        pub = self.bus.publisher(keys.control(job_id), qos.CONTROL)
        pub.put(encode_message(Control(job_id=job_id, command="stop", reason="test")))
        pub.close()

    def close(self) -> None:
        self._handle.close()


def tiny_cartpole_experiment(**overrides: Any) -> dict[str, Any]:
    experiment: dict[str, Any] = {
        "name": "tiny",
        "task": "cartpole",
        "seed": 3,
        "algorithm": {
            "name": "ppo",
            "config": {"n_steps": 256, "batch_size": 64, "n_epochs": 2},
        },
        "budget": {"env_steps": 1500},
        "actors": {"count": 2, "batch_size": 64},
        "evaluation": {
            "every_updates": 2,
            "episodes": 2,
            "final_episodes": 3,
            "baselines": ["pole_angle", "random"],
        },
        "checkpoint": {"every_updates": 2},
    }
    experiment.update(overrides)
    return experiment
