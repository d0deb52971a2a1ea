"""``zenrl eval``, ``match``, ``tune`` and ``figures``: the commands that need no stack.

They play policies in this process (hand-crafted controllers or policy files) on the task's
env; ``services.cli`` builds the parser and dispatches here. Errors a user can make (an unknown
task or policy, a bad ``--task-arg``) leave as one ``zenrl: ...`` line, not a traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from services.common.settings import Settings


def parse_set(items: list[str]) -> dict[str, Any]:
    """``--set`` / ``--task-arg`` items (``PATH=VALUE``, the value in TOML syntax) as a dict."""
    from shared.sweep import parse_set_items

    try:
        return parse_set_items(items)
    except ValueError as exc:
        raise SystemExit(f"zenrl: {exc}") from None


def _play_args(policies: list[str], task_args: list[str]) -> dict[str, Any]:
    """The env arguments to play on: those the policy files record, under the ``--task-arg``
    items; says on stderr which came from a file, so the user sees what was played."""
    from services.evaluator.contenders import PolicyNotFound, play_task_args

    given = parse_set(task_args)
    try:
        env_args = play_task_args(policies, given)
    except (PolicyNotFound, ValueError) as exc:
        raise SystemExit(f"zenrl: {exc.args[0]}") from None
    recorded = {key: value for key, value in env_args.items() if key not in given}
    if recorded:
        print(
            f"zenrl: task args from the policy file: {recorded} (--task-arg KEY=VALUE overrides)",
            file=sys.stderr,
        )
    return env_args


def _evaluate_rows(
    task_name: str, policies: list[str], episodes: int, seed: int, task_args: list[str]
) -> list[Any]:
    from services.evaluator.contenders import PolicyNotFound, resolve_policy
    from shared.evaluation import match
    from shared.tasks import get_task

    try:
        task = get_task(task_name)
        contenders = {name: resolve_policy(task, name) for name in policies}
    except (KeyError, PolicyNotFound) as exc:
        raise SystemExit(f"zenrl: {exc.args[0]}") from None
    env_args = _play_args(policies, task_args)
    try:  # a wrong --task-arg fails here, named, and not as a traceback from inside the env
        task.make_env(**env_args).close()
    except (TypeError, ValueError) as exc:
        raise SystemExit(f"zenrl: --task-arg {env_args}: {exc}") from None
    return match(task, contenders, episodes, seed, env_args)


def _shipped(task: str, names: list[str]) -> list[str]:
    """``shipped`` as the task's shipped file (policies/index.toml); other names as given."""
    from services.evaluator.contenders import PolicyNotFound
    from services.evaluator.shipped import resolve_shipped

    try:
        return [resolve_shipped(task, name) for name in names]
    except PolicyNotFound as exc:
        raise SystemExit(f"zenrl: {exc.args[0]}") from None


def _play_seed(args: argparse.Namespace) -> str:
    """Fill in ``args.seed`` (report seeds by default) and say on stderr which role they have:
    the role goes into the --json result too."""
    from shared.seeds import SeedRole, first_seed, last_seed, role_of

    if args.seed is None:
        args.seed = first_seed(SeedRole.REPORT)
    role = role_of(args.seed, args.episodes)
    label = role.value if role is not None else "none"
    last = last_seed(args.seed, args.episodes)
    print(f"zenrl: seeds {args.seed}..{last} ({label} seeds; shared/seeds.py)", file=sys.stderr)
    return label


def cmd_eval(args: argparse.Namespace, settings: Settings) -> int:
    from services.common.report import format_table, row_json

    seed_role = _play_seed(args)
    [policy] = _shipped(args.task, [args.policy])
    [row] = _evaluate_rows(args.task, [policy], args.episodes, args.seed, args.task_arg)
    result = row_json(args.task, row)
    print(format_table([result]), file=sys.stderr if args.json else sys.stdout)
    if args.json:
        print(json.dumps({**result, "seed": args.seed, "seed_role": seed_role}, sort_keys=True))
    return 0


def cmd_match(args: argparse.Namespace, settings: Settings) -> int:
    from services.common.report import format_table, row_json

    names = _shipped(args.task, [p.strip() for p in args.policies.split(",") if p.strip()])
    if not names:
        raise SystemExit("zenrl: --policies needs at least one policy")
    seed_role = _play_seed(args)
    if _two_player(args.task):
        return _match_two_players(args, names, seed_role)
    played = _evaluate_rows(args.task, names, args.episodes, args.seed, args.task_arg)
    rows = [row_json(args.task, r) for r in played]
    print(format_table(rows), file=sys.stderr if args.json else sys.stdout)
    if args.trajectories:
        if args.task != "emitter":
            raise SystemExit("zenrl: --trajectories is available for the emitter task")
        from services.evaluator.contenders import resolve_policy
        from shared.tasks import get_task
        from studies.emitter.figures import plot_trajectories

        task = get_task(args.task)
        plot_trajectories(
            {name: resolve_policy(task, name) for name in names},
            Path(args.trajectories),
            seed=args.seed,
        )
        print(f"trajectories for two fixed emitters: {args.trajectories}", file=sys.stderr)
    if args.json:
        print(
            json.dumps(
                {
                    "task": args.task,
                    "episodes": args.episodes,
                    "seed": args.seed,
                    "seed_role": seed_role,
                    "results": rows,
                },
                sort_keys=True,
            )
        )
    return 0


def _two_player(task_name: str) -> bool:
    from shared.tasks import get_task

    try:
        return get_task(task_name).two_player_matches is not None
    except KeyError as exc:
        raise SystemExit(f"zenrl: {exc.args[0]}") from None


def _match_two_players(args: argparse.Namespace, names: list[str], seed_role: str) -> int:
    """A two-player task: ``--episodes`` full matches between the two policies."""
    from services.common.report import format_match_table
    from services.evaluator.contenders import PolicyNotFound, resolve_policy
    from shared.tasks import get_task

    task = get_task(args.task)
    assert task.two_player_matches is not None
    if len(names) != 2:
        raise SystemExit(f"zenrl: a {task.name} match is between two policies, got {names}")
    try:
        # The same policy may play itself: label the second one apart.
        labels = [names[0], names[1] if names[1] != names[0] else f"{names[1]} (2)"]
        contenders = {
            label: resolve_policy(task, name) for label, name in zip(labels, names, strict=True)
        }
        rows = task.two_player_matches(
            contenders, args.episodes, args.seed, _play_args(names, args.task_arg)
        )
    except (PolicyNotFound, ValueError) as exc:
        raise SystemExit(f"zenrl: {exc.args[0]}") from None
    print(format_match_table(rows), file=sys.stderr if args.json else sys.stdout)
    if args.json:
        print(
            json.dumps(
                {
                    "task": args.task,
                    "matches": args.episodes,
                    "seed": args.seed,
                    "seed_role": seed_role,
                    "results": rows,
                },
                sort_keys=True,
            )
        )
    return 0


def cmd_tune(args: argparse.Namespace, settings: Settings) -> int:
    from shared.bus.messages import encode_message
    from shared.seeds import SeedRole, check_choice_seeds, first_seed
    from shared.tasks import get_task
    from studies.common.tune import parse_grid, tune, tuned_weights

    if args.seed is None:
        args.seed = first_seed(SeedRole.SELECT)
    try:  # a choice: never on report seeds, and the role is recorded with the tuned file
        seed_role = check_choice_seeds(args.seed, args.episodes, "zenrl tune")
    except ValueError as exc:
        raise SystemExit(f"zenrl tune: {exc}") from None
    try:
        task = get_task(args.task)
        grid = parse_grid(args.grid)
        task_args = parse_set(args.task_arg)
        best, rows = tune(
            task, args.policy, grid, args.episodes, args.seed, task_args, args.objective
        )
    except (KeyError, ValueError) as exc:
        raise SystemExit(f"zenrl tune: {exc.args[0]}") from None
    out = sys.stderr if args.json else sys.stdout
    for row in rows:
        print(
            f"{row['params']}  return {row['mean_return']:+.3f} +- {row['ci95_return']:.3f}  "
            f"success {row['success_rate']:.0%}  {row['outcomes']}",
            file=out,
        )
    print(f"best ({args.objective}): {best}", file=out)
    tuning = {
        "episodes": args.episodes,
        "seed": args.seed,
        "seed_role": seed_role.value,
        "objective": args.objective,
        "task_args": task_args,
    }
    if args.out:
        path = Path(args.out)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(encode_message(tuned_weights(task, args.policy, best, rows, tuning)))
        print(f"wrote {path} (use checkpoint:{path})", file=out)
    if args.json:
        print(
            json.dumps(
                {
                    "task": args.task,
                    "controller": args.policy,
                    "best": best,
                    "rows": rows,
                    **tuning,
                },
                sort_keys=True,
            )
        )
    return 0


def cmd_figures(args: argparse.Namespace, settings: Settings) -> int:
    from studies import study_main

    try:
        figures = study_main(args.task)
    except KeyError as exc:
        raise SystemExit(f"zenrl: {exc.args[0]}") from None
    return int(figures(args.rest) or 0)


def run_report(argv: list[str]) -> int:
    """``zenrl report ...``: the cross-task table on report seeds (studies/report.py)."""
    from studies.report import main as report_main

    return report_main(argv)


def cmd_report(args: argparse.Namespace, settings: Settings) -> int:
    return run_report(args.rest)  # reached only without options: main() takes those first
