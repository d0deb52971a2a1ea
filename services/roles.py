"""Each zenrl service, started on a thread of this process from its settings.

``zenrl <service>`` (and so compose and the embedded stack) and the Ray backend
(:mod:`services.ray_stack`) start a service through :func:`start_role`: the same service
object, the same bus, the same options. Only who owns the process differs.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from services.common.jobs import new_instance_id
from services.common.settings import Settings

log = logging.getLogger(__name__)

ROLES = ("router", "api", "learner", "evaluator", "actor")
BUS_WAIT_S = 60.0  # a client retries until a router answers, this long at most


@dataclass
class RunningRole:
    """A service running on a thread; :meth:`stop` ends it and closes its bus."""

    role: str
    instance_id: str
    thread: threading.Thread
    stop_event: threading.Event
    close: Callable[[], None]
    failure: list[BaseException] = field(default_factory=list)

    @property
    def alive(self) -> bool:
        return self.thread.is_alive()

    def stop(self, timeout: float = 15.0) -> None:
        self.stop_event.set()
        self.thread.join(timeout)
        self.close()

    def wait(self, stop: threading.Event) -> int:
        """Block until ``stop`` is set or the service ends; 1 if it failed."""
        while not stop.is_set() and self.thread.is_alive():
            stop.wait(0.5)
        self.stop()
        return 1 if self.failure else 0


def open_service_bus(settings: Settings) -> Any:
    """The service's zenoh bus; a client retries for a router up to ``BUS_WAIT_S``."""
    from services.common.zenoh_bus import open_bus

    return open_bus(settings, wait_s=BUS_WAIT_S)


def _build(role: str, settings: Settings, instance_id: str) -> tuple[Any, Any]:
    """(the service, its bus) for a role that runs ``service.run(stop, max_jobs)``."""
    from services.common.threads import limit_blas_threads

    limit_blas_threads(settings.blas_threads)
    if role == "learner":
        from services.learner.service import LearnerOptions, LearnerService

        if settings.torch_threads > 0:
            import torch

            torch.set_num_threads(settings.torch_threads)
        options = LearnerOptions(learner_id=instance_id, checkpoint_root=settings.checkpoint_root)
        bus = open_service_bus(settings)
        return LearnerService(bus, options), bus
    if role == "evaluator":
        from services.evaluator.service import EvaluatorOptions, EvaluatorService

        bus = open_service_bus(settings)
        return EvaluatorService(bus, EvaluatorOptions(evaluator_id=instance_id)), bus
    if role == "actor":
        from services.sim_actor.actor import ActorOptions, SimActor

        bus = open_service_bus(settings)
        return SimActor(bus, ActorOptions(actor_id=instance_id)), bus
    raise ValueError(f"unknown role {role!r}; known: {ROLES}")


def check_actor_id(settings: Settings, actor_id: str) -> None:
    """A per-host identity may only use ids actor-<host>-*: the router would drop every put and
    token of another id without a word, and the actor would idle on the job."""
    if settings.user.startswith("actor-") and not actor_id.startswith(f"{settings.user}-"):
        raise SystemExit(
            f"zenrl: actor id {actor_id!r} is not one that user {settings.user!r} may use; "
            f"set ZENRL_HOST_LABEL={settings.user.removeprefix('actor-')} (docs/scale-out.md)"
        )


def check_algorithm(name: str, config: dict[str, Any]) -> None:
    """The API refuses a job whose algorithm section no learner could build (422)."""
    from shared.algorithms.registry import validate_algorithm

    validate_algorithm(name, config)


def start_role(
    role: str,
    settings: Settings,
    instance_id: str | None = None,
    max_jobs: int | None = None,
    algorithm_check: Callable[[str, dict[str, Any]], None] | None = None,
) -> RunningRole:
    """Start ``role`` on a background thread; returns once its bus is open (the API: once it
    listens). ``instance_id`` defaults to a fresh ``<role>-<host>-<hex>``."""
    instance_id = instance_id or new_instance_id(role, settings.host_label)
    stop = threading.Event()
    if role == "router":
        if not settings.listen:
            settings = settings.with_overrides(listen=("tcp/127.0.0.1:7447",))
        bus = open_service_bus(settings.with_overrides(mode="router"))
        log.info("router listening on %s", ", ".join(settings.listen))
        thread = threading.Thread(target=stop.wait, name="router", daemon=True)
        thread.start()
        return RunningRole(role, instance_id, thread, stop, bus.close)
    if role == "api":
        from services.api.main import ApiServer

        bus = open_service_bus(settings)
        server = ApiServer(settings, bus, algorithm_check or check_algorithm).start()

        def close_api() -> None:
            server.stop()
            bus.close()

        watcher = threading.Thread(target=stop.wait, name="api", daemon=True)
        watcher.start()
        return RunningRole(role, instance_id, watcher, stop, close_api)
    if role == "actor":
        check_actor_id(settings, instance_id)
    service, bus = _build(role, settings, instance_id)
    running = RunningRole(role, instance_id, threading.Thread(), stop, bus.close)

    def serve() -> None:
        try:
            service.run(stop, max_jobs=max_jobs)
        except BaseException as exc:  # the owner sees it through ``failure`` and logs
            log.exception("%s %s failed", role, instance_id)
            running.failure.append(exc)

    running.thread = threading.Thread(target=serve, name=role, daemon=True)
    running.thread.start()
    return running
