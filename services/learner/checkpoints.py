"""Checkpoints of one job under ``var/checkpoints/<job>/``.

- ``state-<updates>.pt``: everything a restarted learner needs (algorithm state with optimiser
  and RNG, counters, weights version), written to a temporary file and renamed, so a learner
  killed mid-write leaves the previous checkpoint intact. The newest three are kept.
- ``policy-v<version>.msgpack`` and ``policy-final.msgpack``: an encoded Weights message, the
  same bytes as on the bus, for ``zenrl eval --policy checkpoint:PATH`` and other clients.
- ``version``: the last weights version published, so a restarted learner keeps counting up
  even past versions published after the last checkpoint.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

import torch

from shared.bus.messages import Weights, encode_message

log = logging.getLogger(__name__)
KEEP = 3


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as handle:
        handle.write(data)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)


class CheckpointDir:
    def __init__(self, root: Path, job_id: str) -> None:
        self.path = Path(root) / job_id
        self.path.mkdir(parents=True, exist_ok=True)

    def save_state(self, state: dict[str, Any], updates: int) -> Path:
        target = self.path / f"state-{updates:08d}.pt"
        tmp = target.with_name(target.name + ".tmp")
        torch.save(state, tmp)
        os.replace(tmp, target)
        for old in self._states()[:-KEEP]:
            old.unlink(missing_ok=True)
        return target

    def _states(self) -> list[Path]:
        return sorted(self.path.glob("state-*.pt"))

    def load_latest_state(self) -> dict[str, Any] | None:
        """The newest readable state, skipping (and reporting) any that fail to load."""
        for candidate in reversed(self._states()):
            try:
                return dict(torch.load(candidate, weights_only=False))
            except Exception as exc:  # a truncated or corrupt file: fall back to an older one
                log.error("checkpoint %s unreadable (%s); trying an older one", candidate, exc)
        return None

    def write_policy(self, weights: Weights, final: bool = False) -> Path:
        name = "policy-final.msgpack" if final else f"policy-v{weights.version:08d}.msgpack"
        target = self.path / name
        _atomic_write(target, encode_message(weights))
        return target

    def record_version(self, version: int) -> None:
        _atomic_write(self.path / "version", str(version).encode())

    def last_version(self) -> int:
        try:
            return int((self.path / "version").read_text().strip())
        except (FileNotFoundError, ValueError):
            return -1
