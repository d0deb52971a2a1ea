"""A job's policy file as the API finds it: what the learner writes under
``<ZENRL_VAR_DIR>/checkpoints/<job>/`` (services/learner/checkpoints.py), read from the API's own
var directory. That is the learner's on the embedded stack and in compose (one volume); a learner
on another machine keeps its files there, and the API finds none.

The names are the learner's: not imported from it, which would load torch into the API.
"""

from __future__ import annotations

import re
from pathlib import Path

FINAL = "policy-final.msgpack"
_CHECKPOINT = re.compile(r"policy-v(\d+)\.msgpack")  # a ".tmp" being written does not match


def policy_file(checkpoint_root: Path, job_id: str) -> Path | None:
    """The job's final policy once the learner wrote it, else its newest checkpointed one;
    None when there is neither (or ``job_id`` would lead out of ``checkpoint_root``)."""
    directory = checkpoint_root / job_id
    try:
        if directory.resolve().parent != checkpoint_root.resolve() or not directory.is_dir():
            return None
        final = directory / FINAL
        if final.is_file():
            return final
        versions = [
            (int(match.group(1)), path)
            for path in directory.iterdir()
            if (match := _CHECKPOINT.fullmatch(path.name)) and path.is_file()
        ]
    except OSError:  # unreadable (permissions, a volume gone): no file the API can serve
        return None
    return max(versions)[1] if versions else None
