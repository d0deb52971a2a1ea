"""``zenrl/Tetherball-v0``, its analytical controller and demonstrations, and a REPS job on the
in-memory bus."""

from __future__ import annotations

import json

import numpy as np
import pytest

from services.evaluator.contenders import resolve_policy
from shared.evaluation import matches_against
from shared.experiment import EvaluationSection
from shared.tasks import get_task
from shared.tasks.tetherball import ENV_ID, TETHERBALL
from shared.tasks.tetherball.demonstrations import (
    DEMONSTRATION_SEEDS,
    demonstrate_turn,
    record_demonstrations,
)
from shared.tasks.tetherball.env import (
    KIND_SPEED_EDGES,
    TURN_KINDS,
    RewardWeights,
    TetherballEnv,
    kind_of_turn,
    turn_return,
)
from shared.tasks.tetherball.match import MatchRules, match_over, mirror_context
from tests.fakes import check_env_without_warnings
from tests.test_pipeline_memory import run_job

pytestmark = pytest.mark.timeout(300)


def test_check_env():
    # The one warning allowed: theta is a DMP weight in its own units (rad/s^2 of forcing,
    # where the paper's Sigma = 100 I lives), not a [-1, 1] box.
    check_env_without_warnings(ENV_ID, allow=("symmetric and normalized",))


def test_a_turn_is_one_step_with_the_four_reward_terms():
    env = TetherballEnv()
    try:
        obs, _ = env.reset(seed=4)
        assert obs.shape == (8,) and env.observation_space.contains(obs)
        _, reward, terminated, truncated, info = env.step(np.zeros(16, np.float32))
        assert terminated and not truncated
        assert info["outcome"] in ("hit", "wrong_direction", "miss")
        terms = [info[k] for k in ("p1_distance", "p2_jerk", "p3_miss", "p4_own_base")]
        assert reward == pytest.approx(sum(terms))
        assert all(t <= 0.0 for t in terms)
        with pytest.raises(RuntimeError, match="reset"):
            env.step(np.zeros(16, np.float32))
        env.reset(seed=4)
        with pytest.raises(ValueError, match="finite"):
            env.step(np.full(16, np.nan, np.float32))
    finally:
        env.close()


def test_the_reward_terms():
    from shared.tasks.tetherball.court import TurnResult

    weights = RewardWeights()
    hit, terms = turn_return(TurnResult("hit", 0.0, 0.0, False, 0.5), weights)
    assert hit == 0.0 and terms["p3_miss"] == 0.0
    miss, terms = turn_return(TurnResult("miss", 0.1, 2e6, True, 0.5), weights)
    assert terms["p1_distance"] == pytest.approx(-(1 - np.exp(-1.0)))
    assert terms["p2_jerk"] == pytest.approx(-0.2)
    assert terms["p3_miss"] == -1.0 and terms["p4_own_base"] == -0.5
    assert miss == pytest.approx(sum(terms.values()))
    assert "p5_opponent_miss" not in terms  # the paper's reward has four terms


def test_the_opponent_miss_term_scores_a_point_only_after_a_hit():
    from shared.tasks.tetherball.court import TurnResult

    weights = RewardWeights(opponent_miss=0.8)
    hit, missed = TurnResult("hit", 0.0, 0.0, False, 0.5), TurnResult("miss", 0.2, 0.0, False, 1)
    wrong = TurnResult("wrong_direction", 0.0, 0.0, False, 1.0)
    assert turn_return(hit, weights, missed) == (
        0.8,
        pytest.approx(
            {
                "p1_distance": 0.0,
                "p2_jerk": 0.0,
                "p3_miss": 0.0,
                "p4_own_base": 0.0,
                "p5_opponent_miss": 0.8,
            }
        ),
    )
    assert turn_return(hit, weights, wrong)[1]["p5_opponent_miss"] == 0.8
    assert turn_return(hit, weights, hit)[1]["p5_opponent_miss"] == 0.0
    assert turn_return(hit, weights, None)[1]["p5_opponent_miss"] == 0.0  # the match was over
    assert turn_return(missed, weights, missed)[1]["p5_opponent_miss"] == 0.0  # our miss

    # Outside a rally the step plays player 1's return only for p5, and reports it.
    env = TetherballEnv(opening="throw", reward={"opponent_miss": 0.8})
    plain = TetherballEnv(opening="throw")
    try:
        env.use_analytical_player()
        plain.use_analytical_player()
        for seed in range(3):
            env.reset(seed=seed)
            plain.reset(seed=seed)
            _, reward, _, _, info = env.step(np.zeros(env.action_space.shape, np.float32))
            _, plain_reward, _, _, plain_info = plain.step(np.zeros(16, np.float32))
            assert "opponent_outcome" not in plain_info
            point = info["outcome"] == "hit" and info["opponent_outcome"] != "hit"
            assert info["p5_opponent_miss"] == (0.8 if point else 0.0)
            assert reward == pytest.approx(plain_reward + info["p5_opponent_miss"])
    finally:
        env.close()
        plain.close()


def test_the_analytical_controller_plays_through_the_env():
    task = get_task("tetherball")
    env = task.make_env()
    try:
        controller = resolve_policy(task, "analytical")(env)
        outcomes = []
        for seed in range(8):
            obs, _ = env.reset(seed=seed)
            controller.reset()
            _, _, _, _, info = env.step(controller.act(obs, np.random.default_rng(0)))
            outcomes.append(task.outcome(True, False, info, 0.0))
        assert any(o.success for o in outcomes)  # it hits some ...
        assert {o.label for o in outcomes} <= {"hit", "wrong_direction", "miss"}
    finally:
        env.close()


def test_imitated_demonstrations_replay_the_analytical_strokes():
    contexts, thetas = record_demonstrations(4, 0, {})
    assert contexts.shape == (4, 8) and thetas.shape == (4, 16)
    assert np.all(np.isfinite(thetas)) and len({tuple(t) for t in thetas}) == 4
    env = TetherballEnv()
    try:
        approaches = []
        for i in range(4):
            obs, _ = env.reset(seed=DEMONSTRATION_SEEDS + i)
            np.testing.assert_allclose(obs, contexts[i], rtol=1e-6)  # the pair's own context
            _, _, _, _, info = env.step(thetas[i].astype(np.float32))
            approaches.append(info["min_distance"])
        # Four bases per joint smooth the stroke, but it still comes to the ball.
        assert np.median(approaches) < 0.15
    finally:
        env.close()


def test_a_learned_tempo_is_thetas_last_entry_and_scales_the_stroke():
    import math

    from shared.tasks.tetherball.dmp import DMPParams, stroke_steps
    from shared.tasks.tetherball.params import TetherballParams
    from shared.tasks.tetherball.players import TEMPO_REFERENCE_S, DMPStroke

    plain, timed = DMPStroke(DMPParams()), DMPStroke(DMPParams(), tempo=True)
    assert (plain.size, timed.size) == (16, 17)
    assert plain.demonstrated_params(0.3) == plain.dmp  # no tempo: always the paper's tau = 1
    assert timed.demonstrated_params(TEMPO_REFERENCE_S).tau == pytest.approx(1.0)
    assert timed.demonstrated_params(None).tau == 1.0
    assert timed.demonstrated_params(0.01).tau == pytest.approx(2.0)  # clipped to the bound
    late = timed.demonstrated_params(1.0)
    assert late.tau == pytest.approx(TEMPO_REFERENCE_S / 1.0)
    weights = np.linspace(-20.0, 20.0, 16)
    theta = timed.action(weights, late)
    assert theta.shape == (17,) and timed.params(theta).tau == pytest.approx(late.tau)
    world = TetherballParams()
    slow = timed.player(world, theta)
    fast = timed.player(world, np.append(weights, math.log(2.0 * late.tau)))
    assert len(slow.q) == stroke_steps(late, world.time_step)
    # The same shape at twice the speed: sample k of the fast stroke is sample 2k of the slow.
    np.testing.assert_allclose(fast.q[10], slow.q[20], atol=1e-2)
    with pytest.raises(ValueError, match="17 entries"):
        timed.player(world, weights)


def test_demonstrations_with_a_tempo_put_their_hit_at_the_reference_time():
    contexts, thetas = record_demonstrations(4, 0, {"tempo": True})
    assert thetas.shape == (4, 17)
    env = TetherballEnv(tempo=True)
    try:
        assert env.action_space.shape == (17,)
        assert env.action_space.high[-1] == pytest.approx(np.log(2.0))
        assert np.all(np.abs(thetas[:, -1]) <= env.action_space.high[-1] + 1e-6)
        assert len({round(float(t), 6) for t in thetas[:, -1]}) > 1  # timed turn by turn
        approaches = []
        for i in range(4):
            obs, _ = env.reset(seed=DEMONSTRATION_SEEDS + i)
            np.testing.assert_allclose(obs, contexts[i], rtol=1e-6)
            _, _, _, _, info = env.step(thetas[i].astype(np.float32))
            approaches.append(info["min_distance"])
        # The time-scaled imitation comes to the ball (played at tau = 1 it passes ~12 cm off).
        assert np.median(approaches) < 0.05
    finally:
        env.close()


def test_the_task_offers_demonstrations_to_reps():
    assert TETHERBALL.demonstrations is record_demonstrations
    assert "analytical" in TETHERBALL.controllers


def test_a_reps_job_runs_on_the_bus(tmp_path):
    experiment = {
        "name": "tiny-tetherball",
        "task": "tetherball",
        "seed": 2,
        "algorithm": {
            "name": "reps",
            "config": {
                "rollouts_per_iteration": 10,
                "demonstrations": 3,
                "value_features": "linear",
            },
        },
        "budget": {"env_steps": 30},
        "actors": {"count": 2, "batch_size": 2},
        "evaluation": {
            "every_updates": 10,
            "episodes": 2,
            "final_episodes": 4,
            "final_matches": 2,
            "baselines": ["analytical"],
        },
        "checkpoint": {"every_updates": 10},
    }
    statuses, evaluations = run_job(tmp_path, experiment)
    assert statuses[-1].state == "done", statuses[-1].message
    assert statuses[-1].weights_version >= 2  # REPS updated from the actors' turns
    final = [e for e in evaluations if e.phase == "final"]
    assert final and [r.policy for r in final[0].rows] == ["learned", "analytical"]
    # ... and full matches against the baseline: the ones `zenrl match` plays with its file
    matches = final[0].matches
    assert [(m.policy, m.opponent, m.matches) for m in matches] == [
        ("analytical", "learned", 2),
        ("learned", "analytical", 2),
    ]
    task = get_task("tetherball")
    policy = f"checkpoint:{tmp_path / 'job-1' / 'policy-final.msgpack'}"
    opponents = {"analytical": resolve_policy(task, "analytical")}
    seed = EvaluationSection().seed  # the job's evaluation seed, which the experiment left
    again = matches_against(task, ("learned", resolve_policy(task, policy)), opponents, 2, seed)
    assert again == list(matches)


# -- matches and the figures' learning runs ----------------------------------------------------


def test_mirroring_is_an_involution_that_flips_the_sense():
    from shared.tasks.tetherball.match import mirror_context, mirror_theta

    context = np.arange(8, dtype=float) + 1.0
    mirrored = mirror_context(context)
    assert mirrored[0] == -1.0 and mirrored[3] == -4.0 and mirrored[7] == -8.0
    assert mirrored[1] == 2.0 and mirrored[6] == 7.0
    np.testing.assert_array_equal(mirror_context(mirrored), context)
    theta = np.arange(16, dtype=float)
    np.testing.assert_array_equal(mirror_theta(theta, 4)[:4], -theta[:4])
    np.testing.assert_array_equal(mirror_theta(theta, 4)[4:], theta[4:])


def test_matches_are_scored_by_the_opponents_misses():
    from shared.tasks.tetherball.court import Court
    from shared.tasks.tetherball.dmp import DMPParams
    from shared.tasks.tetherball.match import (
        AnalyticalSide,
        LearnedSide,
        MatchRules,
        play_match,
        play_matches,
        scores_for_opponent,
    )
    from shared.tasks.tetherball.params import TetherballParams
    from shared.tasks.tetherball.players import DMPStroke

    world = TetherballParams()
    court = Court(world)
    try:
        resting = LearnedSide(
            "resting", lambda s: np.zeros(16), DMPStroke(DMPParams())
        )  # never swings
        rules = MatchRules(max_turns=6)
        result = play_match(court, (resting, AnalyticalSide()), np.random.default_rng(1), rules)
        # Every turn that is not a hit scores for the other player, but a ball that comes round
        # along the player's own way and goes past it untouched, which winds on its way.
        for player in (0, 1):
            own = [
                (outcome, along) for who, outcome, _, along, _ in result.turn_log if who == player
            ]
            assert len(own) == result.turns[player]
            assert sum(outcome == "hit" for outcome, _ in own) == result.hits[player]
            scored = sum(scores_for_opponent(outcome, along) for outcome, along in own)
            assert result.score[1 - player] == scored
        assert scores_for_opponent("miss", False) and scores_for_opponent("wrong_direction", True)
        assert not scores_for_opponent("miss", True) and not scores_for_opponent("hit", False)
        assert sum(result.turns) == rules.max_turns or result.ended_by != "max_turns"
        rows = play_matches(court, (resting, AnalyticalSide()), 4, 5, rules)
        assert [r["policy"] for r in rows] == ["resting", "analytical"]
        # A resting paddle is only struck by a ball that flies into it.
        assert rows[0]["hit_rate"] < rows[1]["hit_rate"]
        # The resting player's misses send the ball round to the analytical player along its
        # way: those it lets pass score for nobody.
        assert rows[1]["along_passed_untouched"] > 0
        assert rows[0]["score"] == (
            rows[1]["turns"] - rows[1]["hits"] - rows[1]["along_passed_untouched"]
        )
        assert rows[0]["matches_won"] + rows[1]["matches_won"] <= 4
        assert rows[0]["matches_won"] + rows[1]["matches_won"] + rows[0]["matches_drawn"] == 4
        assert rows[0]["ended_by"] == rows[1]["ended_by"]
        assert sum(rows[0]["ended_by"].values()) == 4
        assert sum(r["stopped_after_own_hit"] for r in rows) <= rows[0]["ended_by"]["stopped"]
        assert rows[1]["hit_speed_median"] > 0.0  # the analytical player's hits send the ball on
        for row in rows:  # every turn falls in one speed band and comes one way
            for key in ("by_speed", "by_incoming"):
                cells = np.array(list(row[key].values()))
                assert cells.sum(axis=0).tolist() == [row["hits"], row["turns"]]
        again = play_matches(court, (resting, AnalyticalSide()), 4, 5, rules)
        assert again == rows  # seeded
        with pytest.raises(ValueError, match="unknown tetherball match rule"):
            TETHERBALL.two_player_matches({}, 1, 0, {}, {"max_turn": 3})
    finally:
        court.close()


def test_a_delayed_context_is_read_later_and_knows_the_velocity_better():
    with pytest.raises(ValueError, match="context_delay_s"):
        TetherballEnv(context_delay_s=-0.1)
    errors = {}
    for delay in (0.0, 0.1):
        env = TetherballEnv(context_delay_s=delay)
        try:
            errors[delay] = []
            for seed in range(4):
                context, _ = env.reset(seed=seed)
                _, velocity = env.court.sim.ball_state()
                errors[delay].append(float(np.linalg.norm(context[3:6] - velocity)))
        finally:
            env.close()
    # Right after the opponent's hit the filter has seen at most one frame of the new flight.
    assert np.median(errors[0.1]) < 0.5 * np.median(errors[0.0])


def test_a_match_opening_starts_the_turn_inside_a_match():
    env = TetherballEnv(opening="match")
    try:
        first, _ = env.reset(seed=7)
        _, reward, terminated, _, info = env.step(np.zeros(env.action_space.shape, np.float32))
        assert terminated and info["outcome"] in ("hit", "wrong_direction", "miss")
        again, _ = env.reset(seed=7)
        np.testing.assert_array_equal(first, again)  # the match's start is the seed's
        others = [env.reset(seed=seed)[0] for seed in (8, 9)]
        assert not any(np.array_equal(first, o) for o in others)
    finally:
        env.close()


def test_a_rally_continues_the_match_its_own_strokes_play():
    env = TetherballEnv(opening="rally")
    try:
        rest = np.zeros(env.action_space.shape, np.float32)
        dt = env.world.time_step
        # A throw, its settling and at most the opponent's first turn: a new match's start.
        new_match_ticks = round((0.2 + env.court.rules.turn_limit_s) / dt) + 1
        env.reset(seed=3)
        env.reset(seed=3)  # no stroke since the last reset: a new match, not a continuation
        assert env.court.tick <= new_match_ticks
        continued, contexts = 0, []
        for _ in range(6):
            before = env.court.tick
            info = env.step(rest)[4]
            # The step played the turn and player 1's return; the reset goes on from there.
            assert "opponent_outcome" in info or match_over(env.court, MatchRules())
            after_return = env.court.tick
            obs, _ = env.reset()
            contexts.append(obs)
            continued += env.court.tick == after_return > before  # no new throw: it went on
            # The camera's filter kept tracking through both turns: the context is at most a
            # frame old (a ball at 3 m/s moves 10 cm a frame), not a turn old (metres).
            position, _ = env.court.sim.ball_state()
            assert np.linalg.norm(env.court.context()[:3] - position) < 0.3
        assert continued >= 1
        env.reset(seed=3)
        env.reset(seed=3)
        again = []
        for _ in range(6):
            env.step(rest)
            again.append(env.reset()[0])
        np.testing.assert_array_equal(np.stack(contexts), np.stack(again))  # seeded, in order
    finally:
        env.close()


def test_rewinding_undoes_a_turn_exactly():
    """A demonstration played inside ``rewinding()`` leaves the rally as it found it: the next
    turns are bit for bit those of a rally where it was never played (and, as a control, not
    those of one where it was played without rewinding)."""
    theta = np.random.default_rng(1).normal(0.0, 20.0, 16).astype(np.float32)

    def rally(demonstrate: str) -> list[tuple[float, np.ndarray]]:
        env = TetherballEnv(opening="rally", context_delay_s=0.1)
        try:
            context, _ = env.reset(seed=5)
            played = []
            for _ in range(3):
                if demonstrate == "rewound":
                    with env.rewinding():
                        demonstrate_turn(env, context)
                elif demonstrate == "kept":
                    demonstrate_turn(env, context)
                    env.reset()  # the rally's next turn: the analytical player returns it
                reward = env.step(theta)[1]
                context, _ = env.reset()
                played.append((reward, context))
            return played
        finally:
            env.close()

    plain, rewound, kept = rally("none"), rally("rewound"), rally("kept")
    for (r0, c0), (r1, c1) in zip(plain, rewound, strict=True):
        assert r0 == r1
        np.testing.assert_array_equal(c0, c1)
    assert any(not np.array_equal(c0, c2) for (_, c0), (_, c2) in zip(plain, kept, strict=True))


def test_demonstration_rounds_are_recorded_in_the_imitating_policys_own_matches():
    task_args = {"opening": "match", "context_delay_s": 0.1}
    fitted_to = []

    def imitate_policy(contexts: np.ndarray, thetas: np.ndarray):
        fitted_to.append(len(contexts))
        mean = thetas.mean(axis=0)
        return lambda context: mean

    contexts, thetas = record_demonstrations(
        2, 0, task_args, rounds=2, imitate_policy=imitate_policy
    )
    assert contexts.shape == (6, 8) and thetas.shape == (6, 16)
    assert fitted_to == [2, 4]  # each round imitates everything recorded before it
    first, _ = record_demonstrations(2, 0, task_args)
    np.testing.assert_array_equal(contexts[:2], first)  # the first round is the plain one
    assert np.all(np.isfinite(thetas))
    with pytest.raises(ValueError, match="need a policy"):
        record_demonstrations(2, 0, task_args, rounds=1)


def test_a_context_by_kind_of_turn_is_one_block_per_kind():
    along = np.array([1.0, 0.0, 0.5, 0.0, -2.0, 0.0, 1.4, 0.0])  # clockwise: player 0's way
    slow_return, fast_return = along.copy(), along.copy()
    slow_return[4], fast_return[4] = 2.0, 4.0
    assert [kind_of_turn(c) for c in (along, slow_return, fast_return)] == [0, 1, 2]
    assert kind_of_turn(mirror_context(slow_return)) == 0  # the mirror turns the sense round
    slower = slow_return.copy()
    slower[4] = 1.5
    fine = KIND_SPEED_EDGES["by_kind_fine"]
    assert [kind_of_turn(c, fine) for c in (along, slower, slow_return, fast_return)] == [
        0,
        1,
        2,
        3,
    ]
    plain = TetherballEnv(opening="match", context_delay_s=0.1)
    try:
        for features_name, edges in KIND_SPEED_EDGES.items():
            kinds = len(TURN_KINDS[features_name])
            by_kind = TetherballEnv(
                opening="match", context_delay_s=0.1, context_features=features_name
            )
            try:
                assert by_kind.observation_space.shape == (9 * kinds,)
                seen = set()
                for seed in range(6):
                    context, _ = plain.reset(seed=seed)
                    features, _ = by_kind.reset(seed=seed)
                    assert by_kind.observation_space.contains(features)
                    kind = kind_of_turn(plain.court.context(), edges)
                    seen.add(kind)
                    blocks = features.reshape(kinds, 9)
                    block = np.r_[context, 1.0].astype(np.float32)
                    np.testing.assert_array_equal(blocks[kind], block)
                    assert not np.any(np.delete(blocks, kind, axis=0))
                assert len(seen) >= 2
            finally:
                by_kind.close()
    finally:
        plain.close()
    with pytest.raises(ValueError, match="context_features"):
        TetherballEnv(context_features="nonlinear")


def test_a_cylindrical_context_measures_the_orbit_about_the_pole():
    from shared.tasks.tetherball.env import cylindrical_context

    # At azimuth 0 moving counter-clockwise: half a turn still to go to player 0's plane.
    ball = cylindrical_context(np.array([1.0, 0.0, 0.5, 0.0, 2.0, -0.1, 1.2, 0.3]))
    np.testing.assert_allclose(ball, [np.pi, 1.0, 0.5, 0.0, 2.0, -0.1, 1.2, 0.3], atol=1e-12)
    # At azimuth -90 deg, flying outwards: three quarters of a turn to go.
    ball = cylindrical_context(np.array([0.0, -0.8, 0.4, 0.0, -1.0, 0.0, 1.2, 0.0]))
    np.testing.assert_allclose(ball[:5], [1.5 * np.pi, 0.8, 0.4, 1.0, 0.0], atol=1e-12)
    with pytest.raises(ValueError, match="context_frame"):
        TetherballEnv(context_frame="polar")
    env = TetherballEnv(context_frame="cylindrical")
    try:
        obs, _ = env.reset(seed=2)
        assert env.observation_space.contains(obs)
        np.testing.assert_allclose(obs, cylindrical_context(env.court.context()), rtol=1e-5)
    finally:
        env.close()


def test_a_learned_side_with_a_delay_reads_its_context_later_in_a_match():
    from shared.tasks.tetherball.court import Court
    from shared.tasks.tetherball.dmp import DMPParams
    from shared.tasks.tetherball.match import AnalyticalSide, LearnedSide, MatchRules, play_match
    from shared.tasks.tetherball.params import TetherballParams
    from shared.tasks.tetherball.players import DMPStroke

    court = Court(TetherballParams())
    try:
        asked_at: dict[float, list[int]] = {}
        for delay in (0.0, 0.1):
            asked_at[delay] = []
            seen = asked_at[delay]

            def policy(context: np.ndarray, seen: list[int] = seen) -> np.ndarray:
                seen.append(court.tick)
                return np.zeros(16)

            side = LearnedSide("resting", policy, DMPStroke(DMPParams()), context_delay_s=delay)
            rules = MatchRules(max_turns=1)
            for seed in range(6):  # a match whose first turn is the learned side's
                play_match(court, (side, AnalyticalSide()), np.random.default_rng(seed), rules)
                if seen:
                    break
        steps = round(0.1 / court.world.time_step)
        assert asked_at[0.1][0] - asked_at[0.0][0] == steps
    finally:
        court.close()


def test_a_figures_learning_run_reports_each_iteration():
    from shared.algorithms.reps_math import from_demonstrations
    from studies.tetherball.learning import reps_run
    from studies.tetherball.sweeps import _blocks

    config = {"rollouts_per_iteration": 10, "demonstrations": 3, "value_features": "linear"}
    run = reps_run(config, {}, 0, 30, eval_every=1, eval_episodes=2)
    rows = run["rows"]
    assert [r["episodes"] for r in rows] == [10.0, 20.0, 30.0]
    assert all(0.0 <= r["hit_rate"] <= 1.0 and r["mean_return"] <= 0.0 for r in rows)
    assert all(r["greedy_hit_rate"] in (0.0, 0.5, 1.0) for r in rows)
    assert run["meta"]["family"] == "linear_gaussian" and run["meta"]["updates"] == 3
    # The first policy is eq. 9's fit to the same demonstrations; three updates moved it.
    fit = from_demonstrations(*record_demonstrations(3, 0, {}), 1.0, 1e-6, 1e-6)
    start = run["start_params"]
    np.testing.assert_allclose(start["a"], fit.a)
    np.testing.assert_allclose(start["A"], fit.A)
    assert not np.allclose(start["a"], run["params"]["a"])
    blocks = _blocks(rows, 15, 30)
    assert len(blocks) == 2


def test_a_learning_run_can_also_play_its_greedy_player_in_its_own_matches():
    from studies.tetherball.learning import own_match_hit_rate, reps_run

    config = {"rollouts_per_iteration": 5, "demonstrations": 3, "value_features": "linear"}
    run = reps_run(config, {}, 0, 10, eval_every=1, eval_episodes=1, own_match_turns=3)
    assert all(r["own_match_hit_rate"] in (0.0, 1 / 3, 2 / 3, 1.0) for r in run["rows"])
    # the analytical player's returns of those turns: up to 3 (a turn may end the match)
    assert all(
        r["opponent_own_match_hit_rate"] in (0.0, 1 / 3, 0.5, 2 / 3, 1.0) for r in run["rows"]
    )
    env = TetherballEnv(opening="rally")
    try:
        env.use_analytical_player()
        first = own_match_hit_rate(env, None, 4)
        assert own_match_hit_rate(env, None, 4) == first  # each call starts the same matches
        assert 0.0 <= first[1] <= 1.0
    finally:
        env.close()


def test_the_open_loop_diagnostic_plays_both_openings(tmp_path):
    from studies.tetherball.figures import main as figures
    from studies.tetherball.openloop import true_context

    env = TetherballEnv(opening="throw")
    try:
        context, _ = env.reset(seed=5)
        position, velocity = env.court.sim.ball_state()
        truth = true_context(env, context)
        assert np.allclose(truth[:6], np.concatenate([position, velocity]))
        assert np.array_equal(truth[6:], context[6:])  # pivot height and windings: the UKF's
    finally:
        env.close()
    figures(
        ["openloop", "--turns", "2", "--demos", "2", "--commit-s", "0.5", "--out", str(tmp_path)]
    )
    rows = json.loads((tmp_path / "openloop_openloop.json").read_text())["rows"]
    assert [r["opening"] for r in rows] == ["opponent", "throw"]
    rates = ("analytical", "analytical_first_plan", "eq9_ukf_context", "eq9_true_state")
    assert all(r[k] in (0.0, 0.5, 1.0) for r in rows for k in rates)
    assert all(set(r["analytical_committed"]) == {"0.5"} for r in rows)
    assert all(r["velocity_error_p90"] >= r["velocity_error_median"] >= 0.0 for r in rows)
    assert (tmp_path / "openloop_openloop.md").read_text().count("\n") == 4


def test_fig7_with_own_matches_writes_both_players_rates_in_them(tmp_path):
    from studies.tetherball.figures import main as figures

    experiment = tmp_path / "tiny.toml"
    experiment.write_text(
        'name = "tiny"\ntask = "tetherball"\n'
        "[task_args]\nreward = { opponent_miss = 1.0 }\n"
        '[algorithm]\nname = "reps"\n'
        "[algorithm.config]\nrollouts_per_iteration = 5\ndemonstrations = 2\n"
        'value_features = "linear"\n'
        "[budget]\nenv_steps = 10\n"
    )
    figures(
        [
            "fig7",
            "--experiment",
            str(experiment),
            "--episodes",
            "10",
            "--eval-every",
            "1",
            "--eval-episodes",
            "1",
            "--own-match-turns",
            "2",
            "--tag",
            "tiny",
            "--out",
            str(tmp_path),
        ]
    )
    summary = json.loads((tmp_path / "tiny_fig7.json").read_text())
    assert len(summary["learned_own_match_hit_rate"]) == 2  # iterations 0 and 1
    assert all(rate in (0.0, 0.5, 1.0) for rate in summary["learned_own_match_hit_rate"])
    assert all(rate in (0.0, 0.5, 1.0) for rate in summary["analytical_returns_hit_rate"])
    header = (tmp_path / "tiny_fig7.csv").read_text().splitlines()[0]
    assert header.endswith("analytical_own_match_hit_rate,analytical_returns_hit_rate")
    assert (tmp_path / "tiny_fig7.png").stat().st_size > 0


def test_fig7_can_start_reps_from_a_saved_start_policy(tmp_path):
    """--start-policy: REPS starts from the file (not the demonstrations), its Sigma scaled by
    initial_sd_scale, so the start written back is the file's mean with that Sigma."""
    from shared.policies.loading import decode_policy_file
    from studies.tetherball.figures import main as figures

    experiment = tmp_path / "tiny.toml"
    experiment.write_text(
        'name = "tiny"\ntask = "tetherball"\n[algorithm]\nname = "reps"\n'
        "[algorithm.config]\nrollouts_per_iteration = 2\ndemonstrations = 2\n"
        'value_features = "linear"\n[budget]\nenv_steps = 2\n'
    )
    short = [
        "fig7",
        "--experiment",
        str(experiment),
        "--episodes",
        "2",
        "--eval-every",
        "1",
        "--eval-episodes",
        "1",
        "--out",
        str(tmp_path),
    ]
    figures([*short, "--tag", "first"])
    first = decode_policy_file((tmp_path / "first_start_policy.msgpack").read_bytes())
    experiment.write_text(
        experiment.read_text().replace("demonstrations = 2", "initial_sd_scale = 0.5")
    )
    figures(
        [*short, "--start-policy", str(tmp_path / "first_start_policy.msgpack"), "--tag", "again"]
    )
    again = decode_policy_file((tmp_path / "again_start_policy.msgpack").read_bytes())
    np.testing.assert_array_equal(again.params["a"], first.params["a"])
    np.testing.assert_array_equal(again.params["A"], first.params["A"])
    np.testing.assert_allclose(again.params["Sigma"], 0.25 * np.asarray(first.params["Sigma"]))


def test_fig7_keeps_each_evaluated_policy_and_select_chooses_by_held_out_matches(tmp_path):
    from shared.policies.loading import decode_policy_file
    from studies.tetherball.figures import main as figures
    from studies.tetherball.matches import best_candidate

    experiment = tmp_path / "tiny.toml"
    experiment.write_text(
        'name = "tiny"\ntask = "tetherball"\n[algorithm]\nname = "reps"\n'
        "[algorithm.config]\nrollouts_per_iteration = 2\ndemonstrations = 2\n"
        'value_features = "linear"\n[budget]\nenv_steps = 4\n'
    )
    figures(
        [
            "fig7",
            "--experiment",
            str(experiment),
            "--episodes",
            "4",
            "--eval-every",
            "1",
            "--eval-episodes",
            "1",
            "--keep-evaluated",
            "--tag",
            "tiny",
            "--out",
            str(tmp_path),
        ]
    )
    # iterations 0 (the start, already start_policy) and 1 were evaluated
    assert sorted(p.name for p in tmp_path.glob("tiny_policy_iter*")) == [
        "tiny_policy_iter001.msgpack"
    ]
    kept = decode_policy_file((tmp_path / "tiny_policy_iter001.msgpack").read_bytes())
    assert kept.meta["updates"] == 1
    final = decode_policy_file((tmp_path / "tiny_policy.msgpack").read_bytes())
    assert final.meta["updates"] == 2
    assert not np.array_equal(kept.params["a"], final.params["a"])

    candidates = [
        str(tmp_path / "tiny_start_policy.msgpack"),
        str(tmp_path / "tiny_policy_iter001.msgpack"),
    ]
    summary = figures(
        [
            "select",
            "--experiment",
            str(experiment),
            "--policies",
            *candidates,
            "--matches",
            "2",
            "--max-turns",
            "2",
            "--workers",
            "1",
            "--tag",
            "tiny",
            "--out",
            str(tmp_path),
        ]
    )
    assert summary == 0
    chosen = json.loads((tmp_path / "tiny_select.json").read_text())
    assert [c["policy"] for c in chosen["candidates"]] == candidates
    assert all(c["won"] + c["lost"] + c["drawn"] == 2 for c in chosen["candidates"])
    assert chosen["chosen"] == candidates[best_candidate(chosen["candidates"])]
    assert chosen["seed"] == 1_000_000 and chosen["seed_role"] == "select"
    assert chosen["rules"] == {"max_turns": 2}
    table = [
        "table1",
        "--experiment",
        str(experiment),
        "--policy",
        chosen["chosen"],
        "--matches",
        "1",
        "--tag",
        "tiny",
        "--out",
        str(tmp_path),
    ]
    figures([*table, "--max-turns", "2"])
    rows = json.loads((tmp_path / "tiny_table1.json").read_text())["rows"]
    assert [r["policy"] for r in rows] == ["analytical", "learned"]
    assert sum(r["turns"] for r in rows) <= 2
    assert "matches drawn" in (tmp_path / "tiny_table1.md").read_text()
    with pytest.raises(SystemExit, match="at least 1"):
        figures([*table, "--max-turns", "0"])
    with pytest.raises(SystemExit, match="include report seeds"):  # a choice never reports
        figures(
            ["select", "--policies", candidates[0], "--seed", "2000000", "--out", str(tmp_path)]
        )
    absent = str(tmp_path / "absent.msgpack")
    with pytest.raises(SystemExit, match="no policy file at .*absent.msgpack"):
        figures(
            [
                "select",
                "--experiment",
                str(experiment),
                "--policies",
                candidates[0],
                absent,
                "--out",
                str(tmp_path),
            ]
        )

    def candidate(won, lost, hit, analytical):
        return {"won": won, "lost": lost, "hit_rate": hit, "analytical_hit_rate": analytical}

    # net wins first, then the hit-rate lead, then the later candidate
    assert best_candidate([candidate(5, 1, 0.7, 0.9), candidate(6, 3, 0.9, 0.8)]) == 0
    assert best_candidate([candidate(5, 1, 0.8, 0.9), candidate(6, 2, 0.9, 0.8)]) == 1
    assert best_candidate([candidate(5, 1, 0.9, 0.9), candidate(4, 0, 0.9, 0.9)]) == 1
    with pytest.raises(ValueError, match="no candidate"):
        best_candidate([])
