"""``zenrl``: every service is a subcommand; ``train``, ``eval`` and ``match`` are for people.

With ``--json``, the last line of stdout is one JSON object; progress goes to stderr.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import signal
import sys
import threading
import tomllib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from services.cli_offline import (
    cmd_eval,
    cmd_figures,
    cmd_match,
    cmd_report,
    cmd_tune,
    parse_set,
    run_report,
)
from services.common.jobs import stop_on_signals
from services.common.settings import Settings, load_settings
from services.ray_stack import commands as ray_commands

PLAY_TASK_ARG_HELP = (
    "KEY=VALUE env argument (TOML value), over those a checkpoint's policy "
    "file records from its experiment"
)


def _configure_logging(settings: Settings) -> None:
    logging.basicConfig(
        level=settings.log_level.upper(),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    # One line per HTTP poll would drown the progress bar.
    logging.getLogger("httpx").setLevel(logging.WARNING)


# -- services ---------------------------------------------------------------------------------
def cmd_router(args: argparse.Namespace, settings: Settings) -> int:
    return _run_role("router", args, settings)


def cmd_api(args: argparse.Namespace, settings: Settings) -> int:
    from services.api.main import run_api
    from services.roles import check_algorithm, open_service_bus

    bus = open_service_bus(settings)
    try:
        run_api(settings, bus, algorithm_check=check_algorithm)
    finally:
        bus.close()
    return 0


def _run_role(role: str, args: argparse.Namespace, settings: Settings) -> int:
    """Run one service until SIGTERM/SIGINT (services/roles.py: the Ray backend's way too)."""
    from services.roles import start_role

    stop = threading.Event()
    stop_on_signals(stop)
    instance_id, max_jobs = getattr(args, "id", None), getattr(args, "max_jobs", None)
    running = start_role(role, settings, instance_id=instance_id, max_jobs=max_jobs)
    return running.wait(stop)


def cmd_learner(args: argparse.Namespace, settings: Settings) -> int:
    return _run_role("learner", args, settings)


def cmd_evaluator(args: argparse.Namespace, settings: Settings) -> int:
    return _run_role("evaluator", args, settings)


def cmd_actor(args: argparse.Namespace, settings: Settings) -> int:
    return _run_role("actor", args, settings)


# -- the embedded stack -----------------------------------------------------------------------
def cmd_up(args: argparse.Namespace, settings: Settings) -> int:
    if args.ray is not None:
        return ray_commands.cmd_up_ray(args, settings)
    from services.launcher import BusSecurity, Stack

    var_dir = Path(settings.var_dir)
    security = None
    if args.no_tls and not args.secure:
        raise SystemExit("zenrl: --no-tls goes with --secure")
    if args.secure:
        # Fresh passwords and certificates per start: nothing long-lived to leak or rotate.
        security = BusSecurity.generate(var_dir / "bus-secrets", tls=not args.no_tls)
    stack = Stack(
        var_dir=var_dir,
        actors=args.actors,
        api_port=args.port,
        zenoh_port=args.zenoh_port,
        token=settings.api_token,
        security=security,
    )
    stop = threading.Event()
    stop_on_signals(stop)
    with stack:
        print(f"zenrl stack up: dashboard {stack.api_url}/", flush=True)
        print(f"API token: {stack.token}", flush=True)
        print(f"zenoh router: {stack.router_endpoint}; logs in {stack.log_dir}", flush=True)
        if security is not None:
            print(f"locked-down bus: credentials in {security.auth_dictionary.parent}", flush=True)
        policy = stack.restart_policy
        print(
            f"children supervised: one that exits is restarted after {policy.first_delay_s:g} s,"
            f" doubling up to {policy.max_delay_s:g} s",
            flush=True,
        )
        print("Ctrl-C to stop.", flush=True)
        stop.wait()
    return 0


def _load_toml(path: str) -> dict[str, Any]:
    try:
        with open(path, "rb") as handle:
            return tomllib.load(handle)
    except OSError as exc:
        raise SystemExit(f"zenrl: cannot read {path}: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise SystemExit(f"zenrl: {path} is not valid TOML: {exc}") from None


def _validate_experiment(data: dict[str, Any], path: str) -> Any:
    from shared.algorithms.registry import algorithm_config
    from shared.experiment import parse_experiment

    try:
        experiment = parse_experiment(data)
        algorithm_config(experiment)
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in err['loc'])}: {err['msg']}" for err in exc.errors()
        )
        raise SystemExit(f"zenrl: {path}: {problems}") from None
    except ValueError as exc:
        raise SystemExit(f"zenrl: {path}: {exc}") from None
    return experiment


def _raise_system_exit(signum: int, frame: object) -> None:
    raise SystemExit(128 + signum)


@contextlib.contextmanager
def _stack_client(settings: Settings, actors: int, ray: str | None = None) -> Iterator[Any]:
    """A client of the running stack (``ZENRL_API_URL`` + token, or the zenrl cluster on the
    Ray cluster at ``ray``), else of an embedded one."""
    from services.common.api_client import ApiClient, ApiError
    from services.launcher import Stack

    if ray is not None:
        from services.ray_stack import cluster

        url, token = cluster.api_access(None if ray == "auto" else ray)
        with contextlib.closing(ApiClient(url, token)) as on_ray:
            yield on_ray
        return

    # SIGTERM (a timeout, a supervisor) must unwind through ``finally`` and stop the embedded
    # stack's processes, which run in their own sessions and would otherwise be left behind.
    signal.signal(signal.SIGTERM, _raise_system_exit)
    try:
        client = ApiClient(settings.base_url, settings.api_token, verify=settings.api_verify)
    except ApiError as exc:
        raise SystemExit(f"zenrl: {exc} (ZENRL_API_TLS_CA)") from None
    stack = None
    if not (settings.api_token and client.healthy()):
        client.close()
        stack = Stack(var_dir=Path(settings.var_dir), actors=actors, log_level="WARNING")
        print(
            f"starting the embedded stack ({actors} actors, logs in {stack.log_dir})",
            file=sys.stderr,
        )
        stack.start()
        client = ApiClient(stack.api_url, stack.token)
    try:
        yield client
    finally:
        client.close()
        if stack is not None:
            stack.stop()


def cmd_train(args: argparse.Namespace, settings: Settings) -> int:
    from tqdm import tqdm

    from services.common.report import format_match_table, format_table

    data = _load_toml(args.experiment)
    experiment = _validate_experiment(data, args.experiment)
    with _stack_client(settings, args.actors or experiment.actors.count, args.ray) as client:
        job = client.submit(data, seed=args.seed, actors=args.actors)
        print(f"job {job['id']} submitted", file=sys.stderr)
        total = experiment.budget.env_steps
        bar = tqdm(total=total, unit="step", file=sys.stderr, dynamic_ncols=True)

        def show(state: dict[str, Any]) -> None:
            bar.update(min(total, int(state.get("env_steps", 0))) - bar.n)
            last = state.get("last_evaluation") or {}
            rows = last.get("rows") or []
            if rows:
                bar.set_postfix_str(f"eval {rows[0]['mean_return']:.1f} state {state['state']}")

        try:
            job = client.wait(job["id"], experiment.budget.wall_seconds + 600, show)
        except KeyboardInterrupt:
            client.stop(job["id"])
            raise
        finally:
            bar.close()
    final = (job.get("final_evaluation") or {}).get("rows") or []
    print(
        f"job {job['id']}: {job['state']} after {job['env_steps']} env steps, "
        f"{job['updates']} updates; {job.get('message', '')}",
        file=sys.stderr,
    )
    if final:
        print(format_table(final), file=sys.stderr if args.json else sys.stdout)
    matches = (job.get("final_evaluation") or {}).get("matches") or []
    if matches:
        print(
            f"\n{matches[0]['matches']} full matches against each baseline:\n"
            f"{format_match_table(matches)}",
            file=sys.stderr if args.json else sys.stdout,
        )
    if args.json:
        print(json.dumps(job, sort_keys=True))
    return 0 if job["state"] == "done" else 1


def cmd_sweep(args: argparse.Namespace, settings: Settings) -> int:
    from services.sweep import run_sweep

    with _stack_client(settings, args.actors) as client:
        results = run_sweep(
            args.sweep,
            client,
            Path(settings.var_dir) / "sweeps",
            Path(args.out),
            seeds=args.seeds,
            set_values=parse_set(args.set),
        )
    failed = [r for r in results if r["state"] != "done"]
    print(
        f"{len(results)} runs recorded, {len(failed)} not done; tables in {args.out}",
        file=sys.stderr,
    )
    if args.json:
        print(json.dumps({"runs": len(results), "not_done": len(failed), "out": args.out}))
    return 0


def cmd_export(args: argparse.Namespace, settings: Settings) -> int:
    import httpx

    from services.common.api_client import ApiClient, ApiError
    from services.export_tensorboard import write_job

    job_id, directory = args.tensorboard
    client = ApiClient(
        args.api or settings.base_url, settings.api_token, verify=settings.api_verify
    )
    try:
        job = client.job(job_id)
        written = write_job(
            job, client.curve(job_id), client.learner_metrics(job_id), Path(directory)
        )
    except ApiError as exc:
        raise SystemExit(
            f"zenrl: {exc}\n(the API serves the store: `zenrl up` for var/, or set ZENRL_API_URL)"
        ) from None
    except httpx.HTTPError as exc:  # refused or timed out: no API at that address
        raise SystemExit(f"zenrl: no API at {args.api or settings.base_url}: {exc}") from None
    finally:
        client.close()
    run = Path(directory) / job_id
    counts = ", ".join(f"{n} {group}" for group, n in written.items())
    print(f"wrote {run} ({counts} scalars); open it with: tensorboard --logdir {directory}")
    return 0


def cmd_healthcheck(args: argparse.Namespace, settings: Settings) -> int:
    from services.healthcheck import healthy

    return 0 if healthy(args.role, settings) else 1


PLAY_SEED_HELP = (
    "the first episode's seed (default: the first report seed, 2000000; shared/seeds.py)"
)
TUNE_SEED_HELP = "the first episode's seed (default: the first select seed, 1000000; never report)"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="zenrl", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("router", help="zenoh router").set_defaults(func=cmd_router)
    sub.add_parser("api", help="job API and dashboard").set_defaults(func=cmd_api)
    for name, func in (
        ("learner", cmd_learner),
        ("evaluator", cmd_evaluator),
        ("actor", cmd_actor),
    ):
        p = sub.add_parser(name, help=f"the {name} service")
        p.add_argument("--id", help="instance id (default: generated)")
        p.add_argument("--max-jobs", type=int, default=None, help="exit after this many jobs")
        p.set_defaults(func=func)
    p = sub.add_parser("export", help="a job's curve and learner metrics for other tools")
    p.add_argument(
        "--tensorboard",
        nargs=2,
        metavar=("JOB", "DIR"),
        required=True,
        help="TensorBoard event files under DIR/JOB (pip install 'zenrl[tensorboard]')",
    )
    p.add_argument("--api", help="the API's URL (default: ZENRL_API_URL, else the local one)")
    p.set_defaults(func=cmd_export)
    p = sub.add_parser("healthcheck", help="exit 0 if this container's service works (compose)")
    p.add_argument("role", choices=("router", "api", "client"))
    p.set_defaults(func=cmd_healthcheck)
    p = sub.add_parser("up", help="embedded stack until Ctrl-C")
    p.add_argument("--actors", type=int, default=2)
    p.add_argument("--port", type=int, default=8642, help="API port")
    p.add_argument("--zenoh-port", type=int, default=7447)
    p.add_argument(
        "--secure",
        action="store_true",
        help="locked-down bus: deploy/zenoh/router-acl.json5, a password per role, mutual TLS",
    )
    p.add_argument("--no-tls", action="store_true", help="with --secure: plain TCP links")
    p.add_argument(
        "--ray",
        nargs="?",
        const="local",
        default=None,
        metavar="ADDRESS",
        help="start every process as a Ray actor on the Ray cluster at ADDRESS (none: a new "
        "local Ray head) and return; docs/scale-out.md",
    )
    p.set_defaults(func=cmd_up)
    ray_commands.add_parsers(sub)
    p = sub.add_parser("train", help="train an experiment and print its evaluation table")
    p.add_argument("experiment")
    p.add_argument("--actors", type=int, default=None)
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--json", action="store_true")
    p.add_argument(
        "--ray",
        nargs="?",
        const="auto",
        default=None,
        metavar="ADDRESS",
        help="on the zenrl cluster that `zenrl up --ray` started (default: this machine's Ray)",
    )
    p.set_defaults(func=cmd_train)
    p = sub.add_parser(
        "sweep",
        help="run a sweep of experiments and write tables; rerun to resume (a run whose "
        "experiment changed since it was recorded runs again)",
    )
    p.add_argument("sweep")
    p.add_argument("--actors", type=int, default=2)
    p.add_argument("--seeds", type=int, nargs="*", default=None, help="override the seeds")
    p.add_argument("--set", action="append", default=[], help="PATH=VALUE for every run")
    p.add_argument("--out", default="docs/results", help="where the tables go")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_sweep)
    p = sub.add_parser("figures", help="a task's figures, e.g. `zenrl figures emitter mismatch`")
    p.add_argument("task")
    p.add_argument("rest", nargs=argparse.REMAINDER, help="the figure command and its options")
    p.set_defaults(func=cmd_figures)
    p = sub.add_parser(
        "report", help="the cross-task results table on report seeds", add_help=False
    )
    p.add_argument("rest", nargs=argparse.REMAINDER, help="zenrl report --help")
    p.set_defaults(func=cmd_report)
    p = sub.add_parser("tune", help="grid-search a hand-crafted controller's parameters")
    p.add_argument("--task", required=True)
    p.add_argument("--policy", required=True, help="the task's controller, e.g. pointing")
    p.add_argument("--grid", action="append", default=[], help="NAME=V1,V2,... (repeatable)")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=None, help=TUNE_SEED_HELP)
    p.add_argument("--objective", choices=("return", "success"), default="return")
    p.add_argument("--task-arg", action="append", default=[], help="KEY=VALUE env argument")
    p.add_argument("--out", help="write the tuned controller as a policy file here")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_tune)
    p = sub.add_parser("eval", help="evaluate one policy")
    p.add_argument("--task", required=True)
    p.add_argument(
        "--policy",
        required=True,
        help="controller name, checkpoint:PATH, or shipped (the task's, policies/index.toml)",
    )
    p.add_argument("--episodes", type=int, default=25)
    p.add_argument("--seed", type=int, default=None, help=PLAY_SEED_HELP)
    p.add_argument("--task-arg", action="append", default=[], help=PLAY_TASK_ARG_HELP)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_eval)
    p = sub.add_parser("match", help="play policies on the same seeded episodes")
    p.add_argument("--task", required=True)
    p.add_argument("--policies", required=True, help="comma-separated policies")
    p.add_argument("--trajectories", metavar="PNG", help="emitter: also plot Figs. 8-9 paths")
    p.add_argument("--episodes", type=int, default=25)
    p.add_argument("--seed", type=int, default=None, help=PLAY_SEED_HELP)
    p.add_argument("--task-arg", action="append", default=[], help=PLAY_TASK_ARG_HELP)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_match)
    return parser


def main(argv: list[str] | None = None) -> int:
    given = sys.argv[1:] if argv is None else argv
    if given[:1] == ["report"]:  # its own parser: argparse's REMAINDER drops leading options
        return run_report(given[1:])
    args = build_parser().parse_args(argv)
    try:
        settings = load_settings()
    except ValueError as exc:
        print(f"zenrl: {exc}", file=sys.stderr)
        return 2
    _configure_logging(settings)
    return int(args.func(args, settings))


if __name__ == "__main__":
    sys.exit(main())
