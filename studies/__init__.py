"""The paper studies: each task's reproductions (figures, tables) and the protocols they share.

A study trains in process, through :class:`shared.algorithms.loop.TrainingLoop`, and plays
policies with :mod:`shared.evaluation`; nothing here talks to the bus. ``zenrl figures TASK ...``
runs ``main`` of the task's module in :data:`STUDIES`, imported only when asked for (a study may
pull in matplotlib or torch).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Sequence

# task name (as in shared.tasks) -> the module whose main(argv) is `zenrl figures TASK`
STUDIES: dict[str, str] = {
    "active_sensing": "studies.active_sensing.figures",
    "emitter": "studies.emitter.figures",
    "khepera": "studies.khepera.figures",
    "sonar_nav": "studies.sonar_nav.figures",
    "tetherball": "studies.tetherball.figures",
}


def study_main(task: str) -> Callable[[Sequence[str]], int]:
    """The ``main(argv)`` of ``task``'s study; ``KeyError`` naming the known ones."""
    if task not in STUDIES:
        raise KeyError(f"no figures for task {task!r} (known: {', '.join(sorted(STUDIES))})")
    main: Callable[[Sequence[str]], int] = importlib.import_module(STUDIES[task]).main
    return main
