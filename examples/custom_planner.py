"""A planner of your own in 20 lines, flown offline and in the service (docs/PLANNERS.md).

python examples/custom_planner.py [MISSION] [EPISODES]        # evaluate it beside the lawnmower
planner evaluate --mission M --method examples/custom_planner.py:NearestCell
planner serve    --mission M --method examples/custom_planner.py:NearestCell   # against `planner sim`
"""

from __future__ import annotations

import sys

import numpy as np

from policies.planners.protocol import Planner, PlanningView, move_toward


class NearestCell(Planner):
    """Each UAV flies to the nearest cell nobody photographed or claimed yet; once the grid is
    done, to the user with the most data left."""

    name = "nearest-cell"

    def act(self, view: PlanningView) -> np.ndarray:
        s, envs = view.state, np.arange(view.B)
        rows, cols = np.divmod(np.arange(view.H * view.W), view.W)
        todo = ~s.captured.reshape(view.B, -1)  # (B, H*W) cells left to photograph
        user = s.gu_pos[envs, s.gu_data.argmax(axis=1)] // view.cell_m  # (B, 2) x, y -> col, row

        def choose(m: int, mask: np.ndarray) -> np.ndarray:  # UAV m, its (B, 4) legal moves
            here = s.cell[:, m]
            dist = np.abs(rows - here[:, :1]) + np.abs(cols - here[:, 1:])
            cell = np.where(todo, dist, np.iinfo(np.int64).max).argmin(axis=1)
            left = todo.any(axis=1, keepdims=True)
            todo[envs, cell] = False  # claimed: the next UAV picks another cell
            target = np.where(left, np.stack([rows[cell], cols[cell]], axis=-1), user[:, ::-1].astype(np.int64))
            return move_toward(view, m, mask, target)

        return view.decide(choose)


if __name__ == "__main__":
    from planner.evaluate import format_summary, run_episodes, summarise
    from policies.planners.reference import make_planner
    from sim_bridge.world.mission import load_mission

    mission = load_mission(sys.argv[1] if len(sys.argv) > 1 else "missions/paper-default.toml")
    episodes = int(sys.argv[2]) if len(sys.argv) > 2 else 100
    for planner in (NearestCell(), make_planner("lawnmower")):
        results = run_episodes(mission, planner, episodes, seed=0)
        print(format_summary(summarise(mission, planner.name, 0, results)))
