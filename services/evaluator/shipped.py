"""``--policy shipped``: each task's one shipped policy, as ``policies/index.toml`` names it (as
RL Zoo users expect of a model zoo: a task's reported policy by name, not by path)."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from services.evaluator.contenders import CHECKPOINT_PREFIX, PolicyNotFound

SHIPPED = "shipped"
_REPO_POLICIES = Path(__file__).resolve().parents[2] / "policies"


def policies_dir() -> Path:
    """The repository's policies/ (a source checkout or an editable install), else ./policies."""
    return _REPO_POLICIES if (_REPO_POLICIES / "index.toml").is_file() else Path("policies")


def shipped_index(directory: Path | None = None) -> dict[str, dict[str, Any]]:
    index = (directory or policies_dir()) / "index.toml"
    try:
        return {task: dict(entry) for task, entry in tomllib.loads(index.read_text()).items()}
    except FileNotFoundError:
        raise PolicyNotFound(
            f"no {index}: `shipped` names the repository's policies (run from a checkout)"
        ) from None


def resolve_shipped(task: str, name: str, directory: Path | None = None) -> str:
    """``name``, with ``shipped`` replaced by ``checkpoint:<the task's shipped file>``."""
    if name != SHIPPED:
        return name
    base = directory or policies_dir()
    entry = shipped_index(base).get(task)
    if entry is None:
        raise PolicyNotFound(f"task {task} ships no policy (policies/index.toml)")
    return f"{CHECKPOINT_PREFIX}{base / entry['file']}"
