"""Tetherball reproductions (reps-tetherball paper): Figs. 3-7 and Table I.

``zenrl figures tetherball fig3|fig4|fig5|fig6 [--seeds 3] [--episodes 2500]``
    contextual REPS learning curves, in process, one curve per setting, averaged over
    ``--seeds`` runs: Fig. 3 bases per joint (3, 4, 5), Fig. 4 demonstrations (1, 5, 10, 20),
    Fig. 5 rollouts per iteration (10, 25, 50), Fig. 6 value features (linear, squared,
    kernel). Every other setting is the experiment's (``experiments/tetherball_reps.toml``).
    The curve is the mean return (and hit rate) of the exploring rollouts per block of
    ``--block`` episodes. ``<tag>_<fig>.csv`` / ``.png`` / ``.json``.
``zenrl figures tetherball fig7 [--episodes 2500] [--eval-every 10] [--eval-episodes 20]``
    single-player hit rate of the learned player (greedy, on fixed throws) every
    ``--eval-every`` iterations against the analytical player's on the same throws; also
    writes the final policy (``<tag>_policy.msgpack``) and the first, before any REPS update
    (``<tag>_start_policy.msgpack``: eq. 9's fit to the demonstrations). ``--own-match-turns
    N`` also plays the greedy player N turns of its own matches at each evaluation, and the
    analytical player N turns of its own. ``--start-policy PATH`` starts REPS from a policy
    file instead of the experiment's demonstrations (its Sigma still scaled by the
    experiment's ``initial_sd_scale``): the same start under other REPS settings.
``zenrl figures tetherball table1 --policy PATH [--matches 25] [--max-turns N]``
    Table I: full matches of the learned player against the analytical one
    (``zenrl match --task tetherball`` under the hood; ``--max-turns`` overrides the rules'
    turn limit of 40); ``<tag>_table1.json`` / ``.md``.
``zenrl figures tetherball select --policies PATH... [--matches 25] [--seed 5000]``
    model selection: each policy (``fig7 --keep-evaluated`` writes one per evaluation) plays
    its own matches, apart from Table I's, and the one with the most wins net of losses is
    chosen; ``<tag>_select.json`` / ``.md``.
``zenrl figures tetherball rally --policy PATH [--frames 16] [--stride 3]``
    a sequence of frames (side and top views) of one match's first turns; ``<tag>_rally.png``.
``zenrl figures tetherball openloop [--turns 60] [--demos 20] [--commit-s 0.5,0.75]``
    what an open-loop stroke can know when a turn starts (:mod:`.tetherball_openloop`).

Every command takes ``--seed``, ``--experiment``, ``--tag``, ``--out`` (default
``docs/results/tetherball``) and ``--workers`` (parallel runs).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from services.evaluator.figure_files import pyplot, write_csv
from services.evaluator.phases import build_learner
from shared.bus.messages import TransitionBatch, Weights, encode_message
from shared.experiment import load_experiment
from shared.policies.loading import TASK_ARGS_META, LearnedController, policy_from_weights
from shared.tasks import get_task

TASK = "tetherball"
EXPERIMENT = "experiments/tetherball_reps.toml"
LEARN_SEEDS = 2_000_000  # learning throws are seeded apart from evaluations and demonstrations
EVAL_SEEDS = 3_000_000
OWN_MATCH_SEED = 4_000_000  # fig7 --own-match-turns: the greedy player's own matches start here

# Each figure: the setting it varies, where it lives, and the values (the paper's).
SWEEPS: dict[str, tuple[str, str, tuple[Any, ...]]] = {
    "fig3": ("bases per joint", "task_args.n_basis", (3, 4, 5)),
    "fig4": ("demonstrations", "config.demonstrations", (1, 5, 10, 20)),
    "fig5": ("rollouts per iteration", "config.rollouts_per_iteration", (10, 25, 50)),
    "fig6": ("value features", "config.value_features", ("linear", "squared", "kernel")),
}


def _batch(obs: np.ndarray, theta: np.ndarray, reward: float, episode: int) -> TransitionBatch:
    one = np.asarray(obs, np.float32)[None]
    return TransitionBatch(
        job_id="local", actor_id="local", run_id="figures", seq=episode, obs=one,
        action=np.asarray(theta, np.float32)[None], reward=np.array([reward], np.float32),
        next_obs=one, terminated=np.array([True]), truncated=np.array([False]),
        episode_id=np.array([episode], np.int64), step_index=np.zeros(1, np.int64),
        policy_version=np.zeros(1, np.int64),
    )  # fmt: skip


def _greedy_stroke(env: Any, policy: Any) -> Callable[[np.ndarray], np.ndarray]:
    """obs -> theta: a policy's mean stroke, clipped; with ``policy=None`` the analytical
    player already set on ``env`` strokes, and theta is ignored (at rest)."""
    if policy is None:
        rest = np.zeros(env.action_space.shape, np.float32)
        return lambda obs: rest
    controller = LearnedController(policy)
    return lambda obs: controller.act(obs, np.random.default_rng(0))


def greedy_hit_rate(env: Any, policy: Any, seeds: Sequence[int]) -> float:
    """Hit rate of a policy's mean stroke (or, with ``policy=None``, of the analytical
    player already set on ``env``) on the throws of ``seeds``."""
    stroke = _greedy_stroke(env, policy)
    hits = 0
    for seed in seeds:
        obs, _ = env.reset(seed=int(seed))
        hits += env.step(stroke(obs))[4]["outcome"] == "hit"
    return hits / max(1, len(seeds))


def own_match_hit_rate(env: Any, policy: Any, turns: int) -> tuple[float, float]:
    """Hit rate of a policy's mean stroke (or, with ``policy=None``, of the analytical player
    already set on ``env``) over ``turns`` turns of its own matches against the analytical
    player, and the analytical player's hit rate in its returns of them: ``env`` has
    ``opening="rally"``, and its matches start from :data:`OWN_MATCH_SEED`. Unlike fixed
    throws, these turns follow the player's own strokes, as in Table I."""
    stroke = _greedy_stroke(env, policy)
    obs, _ = env.reset(seed=OWN_MATCH_SEED)
    hits = returns = returned = 0
    for _ in range(turns):
        info = env.step(stroke(obs))[4]
        hits += info["outcome"] == "hit"
        if "opponent_outcome" in info:  # absent where the turn ended the match
            returns += 1
            returned += info["opponent_outcome"] == "hit"
        obs, _ = env.reset()
    return hits / max(1, turns), returned / returns if returns else math.nan


def reps_run(
    config: Mapping[str, Any], task_args: Mapping[str, Any], seed: int, episodes: int,
    eval_every: int = 0, eval_episodes: int = 20, eval_task_args: Mapping[str, Any] | None = None,
    own_match_turns: int = 0,
) -> dict[str, Any]:  # fmt: skip
    """One REPS learning run in process: per iteration, the exploring rollouts' mean return
    and hit rate, and (every ``eval_every`` iterations) the greedy hit rate on fixed throws,
    played on an env of ``eval_task_args`` where they differ from ``task_args`` (a rally's
    turns depend on the turns before them, so they cannot be fixed); with
    ``own_match_turns``, also the greedy hit rate in that many turns of its own matches
    (:func:`own_match_hit_rate`, on ``eval_task_args`` with ``opening="rally"``). Besides
    the final policy it returns each evaluated one (``evaluated``: iteration, params, meta)."""
    from shared.tasks.tetherball.env import TetherballEnv

    task = get_task(TASK)
    env = TetherballEnv(**dict(task_args))
    eval_env = env
    own_env = None
    try:
        if eval_task_args is not None and dict(eval_task_args) != dict(task_args):
            eval_env = TetherballEnv(**dict(eval_task_args))
        if own_match_turns:
            own_env = TetherballEnv(**{**dict(eval_task_args or task_args), "opening": "rally"})
        learner = build_learner(task, task_args, "reps", config, seed, env.observation_space,
                                env.action_space)  # fmt: skip
        rng = np.random.default_rng([seed, 0x7E7B])
        eval_seeds = [EVAL_SEEDS + i for i in range(eval_episodes)]
        rows: list[dict[str, float]] = []
        played = iteration = 0
        start_params = learner.get_variables()[0]
        evaluated: list[tuple[int, dict[str, np.ndarray], dict]] = []
        while played < episodes:
            params, meta = learner.get_variables()
            policy = policy_from_weights(params, meta)
            greedy = own = opponent = float("nan")
            if eval_every and iteration % eval_every == 0:
                evaluated.append((iteration, params, meta))
                greedy = greedy_hit_rate(eval_env, policy, eval_seeds)
                if own_env is not None:
                    own, opponent = own_match_hit_rate(own_env, policy, own_match_turns)
            returns, hits = [], []
            while not learner.ready() and played < episodes:
                obs, _ = env.reset(seed=LEARN_SEEDS + 10_000 * seed + played)
                theta, _ = policy.select_action(obs, rng)
                _, reward, _, _, info = env.step(policy.clip_action(theta))
                learner.observe(_batch(obs, theta, float(reward), played))
                returns.append(float(reward))
                hits.append(info["outcome"] == "hit")
                played += 1
            if learner.ready():
                learner.update()
            rows.append({"iteration": float(iteration), "episodes": float(played),
                         "mean_return": float(np.mean(returns)),
                         "hit_rate": float(np.mean(hits)), "greedy_hit_rate": greedy,
                         "own_match_hit_rate": own,
                         "opponent_own_match_hit_rate": opponent})  # fmt: skip
            iteration += 1
        params, meta = learner.get_variables()
        return {
            "rows": rows,
            "params": params,
            "start_params": start_params,
            "meta": meta,
            "evaluated": evaluated,
        }
    finally:
        env.close()
        if eval_env is not env:
            eval_env.close()


def _setting(experiment: Any, path: str, value: Any) -> tuple[dict, dict]:
    config, task_args = dict(experiment.algorithm.config), dict(experiment.task_args)
    where, key = path.split(".", 1)
    (config if where == "config" else task_args)[key] = value
    return config, task_args


def _run_one(job: tuple[dict, dict, int, int]) -> list[dict[str, float]]:
    config, task_args, seed, episodes = job
    return reps_run(config, task_args, seed, episodes)["rows"]


def _blocks(rows: list[dict[str, float]], block: int, episodes: int) -> list[tuple[float, float]]:
    """(mean return, hit rate) per block of ``block`` episodes, weighting iterations by their
    rollouts."""
    edges = np.arange(block, episodes + 1, block)
    played = np.array([r["episodes"] for r in rows])
    sizes = np.diff(np.concatenate([[0.0], played]))
    out = []
    for hi in edges:
        mask = (played > hi - block) & (played <= hi)
        weight = sizes[mask]
        ret = np.array([r["mean_return"] for r in rows])[mask]
        hit = np.array([r["hit_rate"] for r in rows])[mask]
        out.append((float(np.average(ret, weights=weight)), float(np.average(hit, weights=weight))))
    return out


def sweep(args: argparse.Namespace) -> dict[str, Any]:
    label, path, values = SWEEPS[args.figure]
    experiment = load_experiment(args.experiment)
    jobs = [(*_setting(experiment, path, v), args.seed + s, args.episodes)
            for v in values for s in range(args.seeds)]  # fmt: skip
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        runs = list(pool.map(_run_one, jobs))
    curves: dict[str, list[list[tuple[float, float]]]] = {}
    for (config, task_args, _, _), rows in zip(jobs, runs, strict=True):
        value = (config if path.startswith("config") else task_args)[path.split(".", 1)[1]]
        curves.setdefault(str(value), []).append(_blocks(rows, args.block, args.episodes))
    table = []
    for i, episodes in enumerate(range(args.block, args.episodes + 1, args.block)):
        row: dict[str, Any] = {"episodes": episodes}
        for value, runs_of in curves.items():
            row[f"return_{value}"] = float(np.mean([r[i][0] for r in runs_of]))
            row[f"hit_rate_{value}"] = float(np.mean([r[i][1] for r in runs_of]))
        table.append(row)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_csv(table, out / f"{args.tag}_{args.figure}.csv")
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(9.0, 3.4))
    xs = [r["episodes"] for r in table]
    for value in curves:
        axes[0].plot(xs, [r[f"return_{value}"] for r in table], label=f"{value}")
        axes[1].plot(xs, [r[f"hit_rate_{value}"] for r in table], label=f"{value}")
    axes[0].set_ylabel("average return")
    axes[1].set_ylabel("hit rate")
    for ax in axes:
        ax.set_xlabel("episodes")
        ax.grid(alpha=0.3)
    axes[1].legend(title=label, fontsize=8)
    fig.suptitle(f"{args.figure}: {label} ({args.seeds} seeds)", fontsize=10)
    fig.tight_layout()
    fig.savefig(out / f"{args.tag}_{args.figure}.png", dpi=120)
    plt.close(fig)
    summary = {"figure": args.figure, "varies": path, "seeds": args.seeds,
               "episodes": args.episodes, "block": args.block, "experiment": args.experiment,
               "final_block": {v: {"return": float(np.mean([r[-1][0] for r in c])),
                                   "hit_rate": float(np.mean([r[-1][1] for r in c]))}
                               for v, c in curves.items()}}  # fmt: skip
    (out / f"{args.tag}_{args.figure}.json").write_text(json.dumps(summary, indent=2))
    for value, final in summary["final_block"].items():
        line = (f"{args.figure} {value}: last {args.block} episodes return "
                f"{final['return']:+.2f}, hit rate {final['hit_rate']:.0%}")  # fmt: skip
        print(line, file=sys.stderr)
    return summary


def fig7(args: argparse.Namespace) -> dict[str, Any]:
    from shared.tasks.tetherball.env import TetherballEnv

    experiment = load_experiment(args.experiment)
    config, task_args = dict(experiment.algorithm.config), dict(experiment.task_args)
    if args.start_policy is not None:  # the experiment's REPS from a saved start instead
        config.update(init_policy=args.start_policy, demonstrations=0, demonstration_rounds=0)
    eval_args = dict(experiment.evaluation_task_args)
    run = reps_run(config, task_args, args.seed, args.episodes, args.eval_every,
                   args.eval_episodes, eval_args, args.own_match_turns)  # fmt: skip
    env = TetherballEnv(**eval_args)
    try:
        env.use_analytical_player()
        analytical = greedy_hit_rate(env, None, [EVAL_SEEDS + i for i in range(args.eval_episodes)])
    finally:
        env.close()
    own_analytical = float("nan")
    if args.own_match_turns:
        own_env = TetherballEnv(**{**eval_args, "opening": "rally"})
        try:
            own_env.use_analytical_player()
            own_analytical = own_match_hit_rate(own_env, None, args.own_match_turns)[0]
        finally:
            own_env.close()
    rows = []
    for k, r in enumerate(run["rows"]):
        if r["greedy_hit_rate"] != r["greedy_hit_rate"]:
            continue  # not an evaluation: reps_run evaluates every eval_every iterations
        row = {
            "iteration": r["iteration"],
            "episodes": r["episodes"],
            "learned_hit_rate": r["greedy_hit_rate"],
            "analytical_hit_rate": analytical,
            # the exploring strokes' hit rate from this evaluation to the next
            "exploring_hit_rate": float(
                np.mean([q["hit_rate"] for q in run["rows"][k : k + args.eval_every]])
            ),
        }
        if args.own_match_turns:
            row.update(learned_own_match_hit_rate=r["own_match_hit_rate"],
                       analytical_own_match_hit_rate=own_analytical,
                       analytical_returns_hit_rate=r["opponent_own_match_hit_rate"])  # fmt: skip
        rows.append(row)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_csv(rows, out / f"{args.tag}_fig7.csv")
    meta = dict(run["meta"], experiment=Path(args.experiment).name, seed=args.seed,
                episodes=args.episodes, **{TASK_ARGS_META: eval_args})  # fmt: skip
    start = dict(meta, updates=0, episodes=0)
    saved = [("policy", run["params"], meta), ("start_policy", run["start_params"], start)]
    if args.keep_evaluated:  # the start is iteration 0's, already saved as start_policy
        saved += [(f"policy_iter{i:03d}", params, dict(meta, **its_meta))
                  for i, params, its_meta in run["evaluated"] if i > 0]  # fmt: skip
    for name, params, its_meta in saved:
        weights = Weights(job_id=f"figures-{args.tag}", learner_id="figures", seq=0,
                          version=int(its_meta.get("updates", 0)), params=params,
                          meta=its_meta)  # fmt: skip
        (out / f"{args.tag}_{name}.msgpack").write_bytes(encode_message(weights))
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.0, 3.6))
    ax.plot([r["iteration"] for r in rows], [r["learned_hit_rate"] for r in rows], "k-o", ms=3,
            label=f"learned (greedy), {args.eval_episodes} fixed turns")  # fmt: skip
    ax.axhline(analytical, ls="--", label="analytical, the same turns")
    if args.own_match_turns:
        ax.plot(
            [r["iteration"] for r in rows],
            [r["learned_own_match_hit_rate"] for r in rows],
            "b-s",
            ms=3,
            label=f"learned (greedy), {args.own_match_turns} own-match turns",
        )
        ax.axhline(own_analytical, ls=":", color="b", label="analytical, its own matches")
        ax.plot([r["iteration"] for r in rows], [r["analytical_returns_hit_rate"] for r in rows],
                "r-^", ms=3, label="analytical, returning the learned player's")  # fmt: skip
    ax.set_xlabel("iteration")
    ax.set_ylabel("hit rate")
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / f"{args.tag}_fig7.png", dpi=120)
    plt.close(fig)
    summary = {"episodes": args.episodes, "seed": args.seed,
               "eval_episodes": args.eval_episodes, "analytical_hit_rate": analytical,
               "learned_hit_rate": [r["learned_hit_rate"] for r in rows]}  # fmt: skip
    if args.own_match_turns:
        summary.update(own_match_turns=args.own_match_turns,
                       analytical_own_match_hit_rate=own_analytical,
                       learned_own_match_hit_rate=[r["learned_own_match_hit_rate"]
                                                   for r in rows],
                       analytical_returns_hit_rate=[r["analytical_returns_hit_rate"]
                                                    for r in rows])  # fmt: skip
    (out / f"{args.tag}_fig7.json").write_text(json.dumps(summary, indent=2))
    print(f"fig7: analytical {analytical:.0%}; learned from {rows[0]['learned_hit_rate']:.0%} "
          f"to {rows[-1]['learned_hit_rate']:.0%}", file=sys.stderr)  # fmt: skip
    return summary


def table1(args: argparse.Namespace) -> list[dict]:
    experiment = load_experiment(args.experiment)
    rules = _rules(args)
    _require_files([args.policy])
    rows = _against_analytical((args.policy, args.matches, args.seed,
                                dict(experiment.task_args), rules))  # fmt: skip
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    lines = ["| player | hit rate | matches won | total score |", "|---|---:|---:|---:|"]
    lines += [f"| {r['policy']} | {r['hit_rate']:.0%} | {r['matches_won']}/{r['matches']} | "
              f"{r['score']} |" for r in rows]  # fmt: skip
    for key, label in (("by_speed", "ball at {}"), ("by_incoming", "ball coming {}")):
        columns = list(rows[0][key]) if rows else []
        lines += ["", "| player | " + " | ".join("hit rate, " + label.format(c)
                                                 for c in columns) + " |",
                  "|---|" + "---:|" * len(columns)]  # fmt: skip
        lines += ["| " + r["policy"] + " | " + " | ".join(
            f"{h / n:.0%} ({h} of {n})" if n else "-" for h, n in r[key].values()) + " |"
            for r in rows]  # fmt: skip
    if rows:
        ended = rows[0]["ended_by"]
        lines += ["", f"{rows[0]['matches_drawn']} of {rows[0]['matches']} matches drawn. "
                  f"Ended: wound up {ended['wound_up']}, ball stopped {ended['stopped']} ("
                  + ", ".join(f"after a hit of {r['policy']} {r['stopped_after_own_hit']}"
                              for r in rows)
                  + f"), at the turn limit {ended['max_turns']}. The ball left the hits at "
                  + ", ".join(f"{r['hit_speed_median']:.2f} m/s ({r['policy']})" for r in rows)
                  + " (median). Balls coming along a player's way that went past it untouched "
                  "(scoring for nobody): "
                  + ", ".join(f"{r['along_passed_untouched']} ({r['policy']})" for r in rows)
                  + "."]  # fmt: skip
    (out / f"{args.tag}_table1.md").write_text("\n".join(lines) + "\n")
    (out / f"{args.tag}_table1.json").write_text(json.dumps(
        {"matches": args.matches, "seed": args.seed, "policy": args.policy, "rules": rules,
         "rows": rows},
        indent=2))  # fmt: skip
    print("\n".join(lines))
    return rows


def _against_analytical(job: tuple[str, int, int, dict, dict]) -> list[dict]:
    """The rows of ``matches`` matches from ``seed`` between the policy file and the
    analytical player (``job``: path, matches, seed, task_args, rules)."""
    from services.evaluator.contenders import resolve_policy

    path, matches, seed, task_args, rules = job
    task = get_task(TASK)
    assert task.two_player_matches is not None
    contenders = {"analytical": resolve_policy(task, "analytical"),
                  "learned": resolve_policy(task, _checkpoint(path))}  # fmt: skip
    return task.two_player_matches(contenders, matches, seed, task_args, rules)


def best_candidate(candidates: Sequence[Mapping[str, Any]]) -> int:
    """The candidate that wins the most matches net of those it loses; ties go to the larger
    hit-rate lead over the analytical player, then to the later candidate (more updates)."""
    if not candidates:
        raise ValueError("select: no candidate policies")
    return max(range(len(candidates)), key=lambda k: (
        candidates[k]["won"] - candidates[k]["lost"],
        candidates[k]["hit_rate"] - candidates[k]["analytical_hit_rate"], k))  # fmt: skip


def select(args: argparse.Namespace) -> dict[str, Any]:
    """Model selection on matches of their own: each of ``--policies`` plays ``--matches``
    matches from ``--seed`` (by default 5000, apart from Table I's 0-24 and the 50 more from
    1000) and :func:`best_candidate` is chosen. Table I then plays the chosen one on matches it
    was not chosen on."""
    experiment = load_experiment(args.experiment)
    rules = _rules(args)
    _require_files(args.policies)
    jobs = [(path, args.matches, args.seed, dict(experiment.task_args), rules)
            for path in args.policies]  # fmt: skip
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        tables = list(pool.map(_against_analytical, jobs))
    candidates = []
    for path, table in zip(args.policies, tables, strict=True):
        rows = {r["policy"]: r for r in table}
        learned, analytical = rows["learned"], rows["analytical"]
        candidates.append({
            "policy": path, "won": learned["matches_won"], "lost": analytical["matches_won"],
            "drawn": learned["matches_drawn"], "hit_rate": learned["hit_rate"],
            "analytical_hit_rate": analytical["hit_rate"]})  # fmt: skip
    best = best_candidate(candidates)
    lines = ["| policy | hit rate, learned / analytical | won / lost / drawn |", "|---|---|---|"]
    for k, c in enumerate(candidates):
        name = f"**{Path(c['policy']).name}**" if k == best else Path(c["policy"]).name
        lines.append(f"| {name} | {c['hit_rate']:.0%} / {c['analytical_hit_rate']:.0%} "
                     f"| {c['won']} / {c['lost']} / {c['drawn']} |")  # fmt: skip
    summary = {"matches": args.matches, "seed": args.seed, "experiment": args.experiment,
               "rules": rules, "candidates": candidates,
               "chosen": candidates[best]["policy"]}  # fmt: skip
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{args.tag}_select.md").write_text("\n".join(lines) + "\n")
    (out / f"{args.tag}_select.json").write_text(json.dumps(summary, indent=2))
    print("\n".join(lines) + f"\nchosen: {summary['chosen']}")
    return summary


def _checkpoint(path: str) -> str:
    """A policy file's name for :func:`resolve_policy`, with or without its prefix."""
    from services.evaluator.contenders import CHECKPOINT_PREFIX

    return CHECKPOINT_PREFIX + path.removeprefix(CHECKPOINT_PREFIX)


def _require_files(policies: Sequence[str]) -> None:
    """Fail before any match is played, naming every policy that :func:`resolve_policy` cannot
    read (a missing file, or one that is not a policy file) and why."""
    from services.evaluator.contenders import PolicyNotFound, resolve_policy

    task = get_task(TASK)
    missing = []
    for path in policies:
        try:
            resolve_policy(task, _checkpoint(path))
        except PolicyNotFound as exc:
            missing.append(f"{path} ({exc})")
    if missing:
        raise SystemExit(f"zenrl: no policy file at {', '.join(missing)}")


def _rules(args: argparse.Namespace) -> dict[str, int]:
    if args.max_turns is not None and args.max_turns < 1:
        raise SystemExit(f"zenrl: --max-turns must be at least 1, got {args.max_turns}")
    return {} if args.max_turns is None else {"max_turns": args.max_turns}


def rally(args: argparse.Namespace) -> dict[str, Any]:
    """Frames of the first turns of one match, learned (player 0) against analytical: a side
    view (x-z) and a top view (x-y) per frame."""
    from services.evaluator.contenders import resolve_policy
    from shared.tasks.tetherball import match_side
    from shared.tasks.tetherball.env import TetherballEnv
    from shared.tasks.tetherball.match import play_match
    from shared.tasks.tetherball.rope import pivot_point
    from shared.tasks.tetherball.world import arm_points

    task = get_task(TASK)
    experiment = load_experiment(args.experiment)
    env = TetherballEnv(**dict(experiment.task_args))
    world, court = env.world, env.court
    frames: list[dict[str, Any]] = []
    every = int(round(1.0 / (args.fps * world.time_step)))

    def record(c: Any) -> None:
        if c.tick % every == 0 and len(frames) < args.frames * args.stride:
            ball, _ = c.sim.ball_state()
            frames.append({"t": c.tick * world.time_step, "ball": ball,
                           "pivot": pivot_point(world, c.sim.rope),
                           "arms": [arm_points(world, p, c.sim.joint_state(p)[0])
                                    for p in (0, 1)]})  # fmt: skip

    try:
        rng = np.random.default_rng(args.seed)
        learned = resolve_policy(task, f"checkpoint:{args.policy.removeprefix('checkpoint:')}")
        analytical = resolve_policy(task, "analytical")
        sides = (match_side("learned", learned, env, rng),
                 match_side("analytical", analytical, env, rng))  # fmt: skip
        court.on_step = record
        result = play_match(court, sides, np.random.default_rng(args.seed))
    finally:
        env.close()
    shown = frames[:: args.stride][: args.frames]
    plt = pyplot()
    cols = 4
    rows_n = (len(shown) + cols - 1) // cols
    fig, axes = plt.subplots(rows_n * 2, cols, figsize=(3.0 * cols, 2.6 * rows_n * 2))
    for i, frame in enumerate(shown):
        side_ax, top_ax = axes[2 * (i // cols)][i % cols], axes[2 * (i // cols) + 1][i % cols]
        for view, (a, b, ax) in enumerate(((0, 2, side_ax), (0, 1, top_ax))):
            ax.plot([0, 0] if view == 0 else [0], [0, world.pole_height] if view == 0 else [0],
                    "k-" if view == 0 else "ko", lw=3)  # fmt: skip
            ax.plot([frame["pivot"][a], frame["ball"][a]], [frame["pivot"][b], frame["ball"][b]],
                    "-", color="0.5", lw=1)  # fmt: skip
            ax.add_patch(plt.Circle((frame["ball"][a], frame["ball"][b]), world.ball_radius,
                                    color="tab:orange"))  # fmt: skip
            for player, color in ((0, "tab:blue"), (1, "tab:red")):
                arm = frame["arms"][player]
                ax.plot(arm[:, a], arm[:, b], "-o", color=color, ms=2, lw=2)
            ax.set_xlim(-1.7, 1.7)
            ax.set_ylim((0.0, 1.9) if view == 0 else (-1.2, 1.2))
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"t = {frame['t']:.2f} s, {'side' if view == 0 else 'top'}", fontsize=7)
    for j in range(len(shown), rows_n * cols):
        axes[2 * (j // cols)][j % cols].axis("off")
        axes[2 * (j // cols) + 1][j % cols].axis("off")
    fig.suptitle("learned (blue, x < 0) against analytical (red)", fontsize=9)
    fig.tight_layout()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    fig.savefig(out / f"{args.tag}_rally.png", dpi=100)
    plt.close(fig)
    summary = {"frames": len(shown), "fps": args.fps / args.stride, "match": {
        "hits": result.hits, "turns": result.turns, "score": result.score,
        "winner": result.winner, "ended_by": result.ended_by}}  # fmt: skip
    (out / f"{args.tag}_rally.json").write_text(json.dumps(summary, indent=2))
    return summary


def main(argv: Sequence[str]) -> int:
    parser = argparse.ArgumentParser(prog="zenrl figures tetherball")
    sub = parser.add_subparsers(dest="figure", required=True)
    for name in (*SWEEPS, "fig7", "table1", "select", "rally", "openloop"):
        p = sub.add_parser(name)
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--experiment", default=EXPERIMENT)
        p.add_argument("--tag", default=name)
        p.add_argument("--out", default="docs/results/tetherball")
        if name in SWEEPS:
            p.add_argument("--seeds", type=int, default=3)
            p.add_argument("--episodes", type=int, default=2500)
            p.add_argument("--block", type=int, default=100)
            p.add_argument("--workers", type=int, default=2)
        elif name == "fig7":
            p.add_argument("--episodes", type=int, default=2500)
            p.add_argument("--eval-every", type=int, default=10)
            p.add_argument("--eval-episodes", type=int, default=30)
            p.add_argument("--own-match-turns", type=int, default=0,
                           help="also play the greedy player this many turns of its own "
                                "matches at every evaluation")  # fmt: skip
            p.add_argument("--start-policy", default=None,
                           help="start REPS from this policy file (a <tag>_start_policy.msgpack, "
                                "say) instead of the experiment's demonstrations")  # fmt: skip
            p.add_argument(
                "--keep-evaluated",
                action="store_true",
                help="also write each evaluated policy, <tag>_policy_iterNNN.msgpack",
            )
        elif name == "select":
            p.set_defaults(seed=5000)
            p.add_argument("--policies", nargs="+", required=True)
            p.add_argument("--matches", type=int, default=25)
            p.add_argument("--max-turns", type=int, default=None)
            p.add_argument("--workers", type=int, default=2)
        elif name == "table1":
            p.add_argument("--policy", required=True)
            p.add_argument("--matches", type=int, default=25)
            p.add_argument("--max-turns", type=int, default=None,
                           help="end a match after this many turns (MatchRules: 40)")  # fmt: skip
        elif name == "openloop":
            p.add_argument("--turns", type=int, default=60)
            p.add_argument("--demos", type=int, default=20)
            p.add_argument(
                "--commit-s",
                default="0.5,0.75",
                help="comma-separated commitment horizons for the analytical player",
            )
        else:
            p.add_argument("--policy", required=True)
            p.add_argument("--frames", type=int, default=16)
            p.add_argument("--fps", type=float, default=30.0)
            p.add_argument("--stride", type=int, default=3)
    args = parser.parse_args(list(argv))
    if args.figure in SWEEPS:
        sweep(args)
    elif args.figure == "fig7":
        fig7(args)
    elif args.figure == "table1":
        table1(args)
    elif args.figure == "select":
        select(args)
    elif args.figure == "openloop":
        from services.evaluator.tetherball_openloop import openloop

        openloop(args)
    else:
        rally(args)
    return 0
