"""Seed roles (shared/seeds.py): disjoint ranges, a role per evaluation, choices refused on
report seeds, and the commands' defaults."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from shared.seeds import RANGES, SeedRole, check_choice_seeds, first_seed, role_of

ROOT = Path(__file__).resolve().parents[1]


def test_the_ranges_are_disjoint_and_ordered() -> None:
    ordered = [RANGES[role] for role in (SeedRole.TRAIN, SeedRole.SELECT, SeedRole.REPORT)]
    for earlier, later in zip(ordered, ordered[1:], strict=False):
        assert earlier.stop <= later.start
    assert role_of(0, 100) is SeedRole.TRAIN
    assert role_of(first_seed(SeedRole.SELECT), 500) is SeedRole.SELECT
    assert role_of(first_seed(SeedRole.REPORT), 1000) is SeedRole.REPORT
    assert role_of(999_990, 20) is None  # straddles train and select
    assert role_of(3_000_000, 1) is None


def test_a_choice_refuses_report_seeds_and_names_the_ranges() -> None:
    assert check_choice_seeds(1_000_000, 200, "zenrl tune") is SeedRole.SELECT
    assert check_choice_seeds(0, 200, "zenrl tune") is SeedRole.TRAIN
    with pytest.raises(ValueError, match=r"include report seeds.*--seed 1000000"):
        check_choice_seeds(2_000_000, 10, "zenrl tune")
    with pytest.raises(ValueError, match="include report seeds"):
        check_choice_seeds(1_999_990, 20, "zenrl tune")  # the last ten are report seeds
    with pytest.raises(ValueError, match="no one role"):
        check_choice_seeds(999_990, 20, "zenrl tune")


def test_a_jobs_evaluation_never_plays_report_seeds() -> None:
    from pydantic import ValidationError

    from shared.experiment import EvaluationSection

    assert EvaluationSection().seed == first_seed(SeedRole.SELECT)
    EvaluationSection(seed=first_seed(SeedRole.SELECT), final_matches=75)
    with pytest.raises(ValidationError, match=r"evaluation\.seed.*include report seeds"):
        EvaluationSection(seed=first_seed(SeedRole.REPORT))
    # the final matches count too: 25 episodes fit below the report range, 75 matches do not
    EvaluationSection(seed=1_999_970, episodes=5, final_episodes=25)
    with pytest.raises(ValidationError, match="include report seeds"):
        EvaluationSection(seed=1_999_970, episodes=5, final_episodes=25, final_matches=75)


def test_an_actors_training_seed_skips_the_select_and_report_ranges() -> None:
    from shared.seeds import training_env_seed

    held_out = range(first_seed(SeedRole.SELECT), RANGES[SeedRole.REPORT].stop)
    # the first draw where it is outside them: what a job's actors always used
    plain = np.random.SeedSequence([0, 1])
    assert training_env_seed(plain) == int(plain.generate_state(1)[0]) not in held_out
    # find entropy whose first draw lands in the held-out ranges; the next draw is used
    for k in range(200_000):
        seq = np.random.SeedSequence([7, k])
        if int(seq.generate_state(1)[0]) in held_out:
            break
    else:
        pytest.fail("no first draw in the held-out ranges")
    chosen = training_env_seed(seq)
    assert chosen not in held_out and chosen == int(seq.generate_state(2)[1])


def test_training_seeds_keep_every_draw_outside_the_held_out_ranges_in_its_place() -> None:
    from shared.seeds import training_seeds

    held_out = range(first_seed(SeedRole.SELECT), RANGES[SeedRole.REPORT].stop)
    # entropy whose first 4,000 draws hold some in the select or report range
    for k in range(1000):
        seq = np.random.SeedSequence([11, k])
        plain = [int(d) for d in seq.generate_state(4000)]
        if sum(d in held_out for d in plain) >= 2:
            break
    else:
        pytest.fail("no entropy with held-out draws")
    seeds = training_seeds(seq, 4000)
    assert len(seeds) == 4000 and not any(s in held_out for s in seeds)
    kept = [i for i, d in enumerate(plain) if d not in held_out]
    assert [seeds[i] for i in kept] == [plain[i] for i in kept]
    # the replacements are the next later draws, in order, outside the ranges
    later = [int(d) for d in seq.generate_state(4100)[4000:] if int(d) not in held_out]
    replaced = [seeds[i] for i, d in enumerate(plain) if d in held_out]
    assert replaced == later[: len(replaced)]
    assert training_seeds(seq, 4000) == seeds  # a rerun draws the same


def _zenrl(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "services.cli", *argv],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )


def test_eval_plays_report_seeds_by_default_and_says_so() -> None:
    done = _zenrl(
        "eval", "--task", "cartpole", "--policy", "pole_angle", "--episodes", "2", "--json"
    )
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result["seed"] == first_seed(SeedRole.REPORT) and result["seed_role"] == "report"
    given = _zenrl("eval", "--task", "cartpole", "--policy", "random", "--episodes", "2",
                   "--seed", "5", "--json")  # fmt: skip
    assert json.loads(given.stdout.strip().splitlines()[-1])["seed_role"] == "train"


def test_tune_refuses_report_seeds(tmp_path: Path) -> None:
    done = _zenrl("tune", "--task", "cartpole", "--policy", "pole_angle", "--grid", "gain=1.0",
                  "--episodes", "2", "--seed", str(first_seed(SeedRole.REPORT)))  # fmt: skip
    assert done.returncode != 0
    assert "include report seeds" in done.stderr
