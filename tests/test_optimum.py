"""The coverage optimum (policies/experiments/optimum.py) against an exhaustive search over World states,
its replay in the World, and its place between the lower bound and the lawnmower."""

from __future__ import annotations

import itertools
import json
import sys

import numpy as np
import pytest
from conftest import MISSIONS, variant

from planner import cli
from policies.experiments.optimum import replay, requested_actions, solve, target_cells
from policies.planners.bound import coverage_bound
from policies.planners.reference import make_planner
from policies.planners.rollout import run_episodes
from sim_bridge.world.model import N_ACTIONS, World

pytest.importorskip("ortools")  # the optional extra 'optimum' (part of 'dev')


def tiny(rows: int, cols: int, uavs: int, rho_c: float, launch=(0, 0)):
    return variant(
        "small",
        area={"width_m": 100.0 * cols, "height_m": 100.0 * rows},
        uav={"count": uavs, "initial_cell": list(launch)},
        users={"count": 1},
        task={"rho_c": rho_c},
    )


def brute_force(mission, limit: int = 30) -> int:
    """Fewest slots to C >= rho_c by breadth-first search over the World's own states.

    Every joint action (4^M) is applied to every state of a level with ``World.step``
    itself (one environment per pair), so holds, the launch queue and the priority rule
    are exactly the World's. A state (cells, departed, captured) is packed in one int64."""
    M, H, W = mission.uav.count, mission.area.rows, mission.area.cols
    assert M * (H * W).bit_length() + M + H * W < 63
    need = target_cells(mission)
    joint = np.array(list(itertools.product(range(N_ACTIONS), repeat=M)))
    weights = np.concatenate([(H * W) ** np.arange(M), (H * W) ** M * 2 ** np.arange(M + H * W)]).astype(np.int64)

    def pack(s) -> np.ndarray:
        flat = s.cell[..., 0] * W + s.cell[..., 1]
        return np.concatenate([flat, s.departed, s.captured.reshape(len(flat), -1)], axis=1).astype(np.int64) @ weights

    def unpack(keys: np.ndarray) -> tuple:
        flat = (keys[:, None] // (H * W) ** np.arange(M)) % (H * W)
        rest = keys // (H * W) ** M
        bits = ((rest[:, None] >> np.arange(M + H * W)) & 1).astype(bool)
        return np.stack([flat // W, flat % W], axis=-1), bits[:, :M], bits[:, M:].reshape(-1, H, W)

    level = pack(World(mission, 1, seed=0).state)
    seen = level
    for t in range(limit + 1):
        cells, departed, captured = unpack(level)
        if (captured.reshape(len(level), -1).sum(axis=1) >= need).any():
            return t
        k = len(level)
        w = World(mission, k * len(joint), seed=0)
        w.state.cell[...] = np.repeat(cells, len(joint), axis=0)
        w.state.departed[...] = np.repeat(departed, len(joint), axis=0)
        w.state.captured[...] = np.repeat(captured, len(joint), axis=0)
        w.step(np.tile(joint, (k, 1)))
        nxt = np.unique(pack(w.state))
        level = nxt[~np.isin(nxt, seen)]
        seen = np.union1d(seen, level)
    raise AssertionError("no solution within the limit")


CASES = {
    "3x3, 2 UAVs, corner, C = 1": (3, 3, 2, 1.0, (0, 0)),
    "3x3, 3 UAVs, centre launch, C = 1": (3, 3, 3, 1.0, (1, 1)),
    "3x4, 3 UAVs, edge launch, C >= 0.8": (3, 4, 3, 0.8, (0, 1)),
    "4x4, 3 UAVs, corner, C >= 0.8": (4, 4, 3, 0.8, (0, 0)),
}


@pytest.mark.parametrize("case", list(CASES))
def test_optimum_equals_brute_force_and_replays(case: str) -> None:
    mission = tiny(*CASES[case])
    res = solve(mission, time_limit_s=60)
    assert res.status == "optimal"
    assert res.slots == brute_force(mission)
    assert res.replay is not None and res.replay["ok"], res.replay
    # the replay is the World's: fly the actions again and read the first slot of C >= rho_c
    again = replay(mission, res.actions, seed=7)
    assert again["coverage_slot"] == res.slots
    assert again["cells"] == [[tuple(c) for c in r] for r in res.routes]
    assert again["holds"] == res.holds


def test_hold_needs_an_illegal_request() -> None:
    """In the middle of a free neighbourhood a UAV cannot hold: no request is illegal there."""
    mission = tiny(3, 3, 1, 1.0, (1, 1))
    with pytest.raises(ValueError, match="no illegal request"):
        requested_actions(mission, [[(1, 1), (1, 1)]])
    actions, holds = requested_actions(mission, [[(1, 1), (2, 1), (2, 1)]])  # north edge: north is off the grid
    assert holds == [[False, True]] and actions == [[0, 0]]
    assert replay(mission, actions)["holds"] == [[False, True]]


def test_small_between_bound_and_lawnmower(small) -> None:
    res = solve(small, time_limit_s=60)
    assert res.status == "optimal" and res.replay["ok"]
    assert res.slots >= coverage_bound(small, small.task.rho_c)
    # the lawnmower's own coverage time, and its completion time (both thresholds) from run_episodes
    world = World(small, 1, seed=0)
    mower = make_planner("lawnmower")
    mower.reset(world)
    while world.state.coverage[0] < small.task.rho_c - 1e-12:
        world.step(mower.act(world))
    assert res.slots <= int(world.state.t[0])
    done = run_episodes(small, make_planner("lawnmower"), 5, seed=0)
    assert res.slots <= done.completion_slot.min()


def test_cli_json_and_missing_ortools(small, tmp_path, capsys, monkeypatch) -> None:
    path = str(MISSIONS / "small.toml")
    out = tmp_path / "routes.json"
    assert cli.main(["optimum", "--mission", path, "--json", "--out", str(out)]) == 0
    cap = capsys.readouterr()
    printed = json.loads(cap.out)
    assert printed["status"] == "optimal" and printed["replay"]["ok"]
    # as it goes, on stderr: each T tried, its outcome, the best plan and the proven bound
    T = printed["slots"]
    assert f"optimum: T = {T}: searching" in cap.err and f"T = {T}: feasible" in cap.err, cap.err
    assert f"best plan T = {T}, proven T >= {T}" in cap.err, cap.err
    assert json.loads(out.read_text())["slots"] == printed["slots"]
    assert len(printed["actions"]) == small.uav.count and len(printed["actions"][0]) == printed["slots"]
    monkeypatch.setitem(sys.modules, "ortools.sat.python", None)
    assert cli.main(["optimum", "--mission", path]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pip install" in err[0]
