"""The mission logic of the supervisor: which goal each group pursues.

Pure and shared by the supervisor process and the lockstep twin.
"""

from __future__ import annotations

import numpy as np

from swarm.abstraction import abstract_error
from swarm.scenario import Goal
from swarm.summary import error_within

__all__ = ["GoalSequencer"]


class GoalSequencer:
    """Steps through a list of goals (DESIGN.md section 2, supervisor).

    The next goal becomes active when the current one is reached (every error
    component within tolerance) or, if it has ``after_s``, once that time has
    passed, whichever comes first.

    Args:
        goals: the sequence; the last one is final.
        tolerance: (position m, angle rad, shape m^2).
    """

    def __init__(self, goals: tuple[Goal, ...], tolerance: tuple[float, float, float]) -> None:
        if not goals:
            raise ValueError("at least one goal is needed")
        self.goals = goals
        self.tolerance = tolerance
        self.index = 0

    @property
    def current(self) -> np.ndarray:
        """(5,) the active desired abstract state."""
        return np.array(self.goals[self.index].x)

    @property
    def final(self) -> bool:
        return self.index == len(self.goals) - 1

    def update(self, t_s: float, x: np.ndarray | None) -> bool:
        """Advance if due; returns True when the active goal changed."""
        changed = False
        while not self.final:
            nxt = self.goals[self.index + 1]
            reached = x is not None and error_within(abstract_error(self.current, x),
                                                     self.tolerance)
            if reached or (nxt.after_s is not None and t_s >= nxt.after_s):
                self.index += 1
                changed = True
            else:
                break
        return changed
