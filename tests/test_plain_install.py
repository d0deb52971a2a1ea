"""zenrl as a new user gets it: ``pip install .`` with no extras, into a fresh venv, used from a
folder that is not the source tree.

Every service the embedded stack starts (router, API, learner, evaluator, actor) must run from
the installed package alone: a run-time import that only an extra brings (filterpy was one, for
the tetherball estimator) fails here. Then ``zenrl train`` runs a tiny CartPole job to done
through all of them, and every task's modules import.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

pytestmark = [pytest.mark.e2e, pytest.mark.timeout(600)]

_EXPERIMENT = """
name = "plain_install"
task = "cartpole"
seed = 3

[algorithm]
name = "ppo"

[algorithm.config]
n_steps = 256
batch_size = 64
n_epochs = 2

[budget]
env_steps = 1500

[actors]
count = 1
batch_size = 64

[evaluation]
every_updates = 2
episodes = 2
final_episodes = 3
baselines = ["pole_angle", "random"]
"""


@pytest.fixture(scope="module")
def plain_venv(tmp_path_factory: pytest.TempPathFactory) -> Path:
    venv = tmp_path_factory.mktemp("plain") / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    # torch first, pinned, as the Makefile and the Dockerfile do: never a CUDA build.
    pip = [str(venv / "bin" / "python"), "-m", "pip", "install", "--quiet"]
    for args in (["torch==2.13.0"], [str(REPO)]):
        done = subprocess.run(pip + args, capture_output=True, text=True, timeout=480, check=False)
        assert done.returncode == 0, done.stderr[-3000:]
    return venv


def _run_in(tmp_path: Path, argv: list[str], timeout: float) -> subprocess.CompletedProcess[str]:
    """``argv`` run in ``tmp_path``, far from the source tree, with no PYTHONPATH and none of the
    test run's ZENRL_* settings; it must exit 0."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("ZENRL_", "PYTHON"))}
    env["ZENRL_VAR_DIR"] = str(tmp_path / "var")
    done = subprocess.run(
        argv, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=timeout, check=False
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return done


def test_every_task_imports_from_the_plain_install(plain_venv: Path, tmp_path: Path) -> None:
    code = (
        "import importlib, pkgutil, shared.tasks as t\n"
        "names = [m.name for m in pkgutil.walk_packages(t.__path__, 'shared.tasks.')]\n"
        "for name in names: importlib.import_module(name)\n"
        "import services.api.app, services.learner.service, services.evaluator.service\n"
        "import services.sim_actor.actor\n"
        "print(t.__file__, len(names))\n"
    )
    done = _run_in(tmp_path, [str(plain_venv / "bin" / "python"), "-c", code], timeout=120)
    location, count = done.stdout.split()
    assert str(plain_venv) in location  # the installed package, not the source tree
    assert int(count) >= 6


def test_the_plain_install_trains_a_job_through_every_service(
    plain_venv: Path, tmp_path: Path
) -> None:
    (tmp_path / "tiny.toml").write_text(_EXPERIMENT)
    argv = [str(plain_venv / "bin" / "zenrl"), "train", "tiny.toml", "--actors", "1", "--json"]
    done = _run_in(tmp_path, argv, timeout=300)
    job = json.loads(done.stdout.strip().splitlines()[-1])
    assert job["state"] == "done", job
    roles = {service["role"] for service in job["services"]}
    assert {"actor", "learner", "evaluator"} <= roles, job["services"]
