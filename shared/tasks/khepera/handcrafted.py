"""The handcrafted switching function of Section 3.4, written from Table 2's intent.

It acts from the observation (the feature bits) only, and chooses admissible modules only:

* stuck -> go backward (5);
* holding a ball: stick near -> hit the stick (4); stick in view -> go to the stick (2);
  otherwise explore (1);
* no ball: an object near -> examine it and grasp it if it is a ball (3); otherwise explore.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from shared.tasks.khepera.features import (
    F_HOLDING,
    F_OBJECT_NEAR,
    F_STICK_NEAR,
    F_STICK_VISIBLE,
    F_STUCK,
    N_FEATURES,
)
from shared.tasks.khepera.modules import (
    EXAMINE_GRASP,
    EXPLORE,
    GO_BACKWARD,
    GO_TO_STICK,
    HIT_STICK,
    admissible,
)


def admissible_modules(obs: Any) -> np.ndarray:
    """The bool [5] mask (or [n, 5] for a batch) of modules that may run, from observations."""
    return admissible(np.asarray(obs, dtype=np.float32))


class HandcraftedSwitch:
    """Table 2's rules as a memoryless switching function S(features) -> module."""

    def reset(self) -> None:
        pass

    def act(self, obs: Any, rng: np.random.Generator) -> int:
        f = np.asarray(obs, dtype=np.float32).reshape(N_FEATURES) > 0.5
        if f[F_STUCK]:
            return GO_BACKWARD
        if f[F_HOLDING]:
            if f[F_STICK_NEAR]:
                return HIT_STICK
            return GO_TO_STICK if f[F_STICK_VISIBLE] else EXPLORE
        return EXAMINE_GRASP if f[F_OBJECT_NEAR] else EXPLORE


class RandomAdmissible:
    """Uniformly random among the admissible modules of the observation: the floor to clear."""

    def reset(self) -> None:
        pass

    def act(self, obs: Any, rng: np.random.Generator) -> int:
        allowed = np.flatnonzero(admissible_modules(obs))
        return int(rng.choice(allowed))
