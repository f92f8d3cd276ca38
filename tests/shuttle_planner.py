"""A planner that flies in a circle, for the stall guard's tests: every UAV goes north on even
slots and south on odd ones, so after its first two cells it never captures another."""

from __future__ import annotations

import numpy as np

from policies.planners.protocol import Planner, PlanningView


class Shuttle(Planner):
    name = "shuttle"

    def reset(self, view: PlanningView) -> None:
        self.t = 0

    def act(self, view: PlanningView) -> np.ndarray:
        move = self.t % 2  # 0 north, 1 south
        self.t += 1
        return view.decide(lambda m, mask: np.full(view.B, move))
