"""The stall guard (policies.planners.protocol.StallGuard): a planner that stops making progress hands
the decision to a reference planner until the fleet makes progress again."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import MISSIONS
from shuttle_planner import Shuttle
from test_service import finish, serve

from policies.learner import checkpoint
from policies.planners.protocol import FleetView, StallGuard
from policies.planners.reference import make_planner
from policies.planners.rollout import run_episodes
from policies.registry import PlannerError, as_planner, guarded
from sim_bridge.world.model import MOVES, World

SMALL = str(MISSIONS / "small.toml")


def test_a_planner_flying_in_a_circle_is_rescued(small) -> None:
    """The shuttle never completes the mission alone; behind the guard every episode does, the
    fallback deciding only some of the slots (the shuttle gets the decision back after each
    new cell)."""
    alone = run_episodes(small, Shuttle(), 20, seed=3)
    assert (alone.completion_slot < 0).all()
    guard = guarded(Shuttle(), small, "greedy")
    saved = run_episodes(small, guard, 20, seed=3)
    assert (saved.completion_slot >= 0).all()
    assert (guard.engaged >= 1).all()
    flown = saved.episode_slots
    assert (guard.slots > 0).all() and (guard.slots < flown).all()


def test_a_loop_is_caught_on_its_second_lap(small) -> None:
    """The shuttle serves the users under its path (progress) until R >= rho_r; from then on
    nothing it does is progress, and the guard takes over when the fleet is back where it was:
    two slots after the last progress, long before the patience of rows + columns slots."""
    w = World(small, 1, seed=0)
    guard = StallGuard(Shuttle(), make_planner("greedy"))
    guard.reset(w)
    for _ in range(small.slots_per_budget):
        acts = guard.act(w)
        if guard.stalled[0]:
            break
        w.step(acts)
    assert guard.stalled[0] and guard.engaged[0] == 1
    assert w.state.comm_ratio[0] >= small.task.rho_r and w.state.coverage[0] < small.task.rho_c
    assert guard.idle[0] <= 2 < guard.patience_slots


@pytest.mark.parametrize("name", ["lawnmower", "greedy", "coverage"])
def test_a_planner_that_progresses_is_never_overruled(small, paper, name: str) -> None:
    """The guard changes nothing for a planner that makes progress: the same T, C(T), R(T) in
    every episode, and the fallback never decides."""
    for mission in (small, paper):
        raw = run_episodes(mission, make_planner(name), 40, seed=11)
        guard = guarded(make_planner(name), mission, "random")
        kept = run_episodes(mission, guard, 40, seed=11)
        assert guard.slots.sum() == 0
        assert np.array_equal(raw.completion_slot, kept.completion_slot)
        assert np.allclose(raw.coverage, kept.coverage) and np.allclose(raw.communication, kept.communication)


def test_the_shipped_policy_finishes_after_a_vehicle_held_its_cell(small) -> None:
    """What a link cut does in service: vehicle 2 holds its cell for a few slots while vehicle 1
    flies on. The shipped policy alone can then shuttle between captured cells until the energy
    is gone (the CI failure this guard was built for); behind the guard every case finishes."""
    agent, _ = checkpoint.load_policy(checkpoint.shipped(small), small)
    for seed in range(8):
        for cut0 in (1, 3, 5):
            for cut_len in (5, 9):
                w = World(small, 1, seed=seed)
                p = guarded(agent, small, "greedy")
                for t in range(small.slots_per_budget + 1):
                    can = w.active & ~w.done[:, None]
                    if cut0 <= t < cut0 + cut_len:
                        can[0, 1] = False
                    view = FleetView(small, w.state, can, np.ones_like(can))
                    if t == 0:
                        p.reset(view)
                    a = np.asarray(p.act(view))[0]
                    legal = (a >= 0) & view.masks[0, np.arange(w.M), np.clip(a, 0, 3)] & can[0]
                    step = np.where(legal[:, None], MOVES[np.clip(a, 0, 3)], 0)
                    w.advance((w.state.cell[0] + step)[None], legal[None])
                    if w.done[0]:
                        break
                assert w.completion_slot[0] >= 0, (seed, cut0, cut_len)


def test_bad_fallback_is_refused(small) -> None:
    with pytest.raises(PlannerError, match="unknown fallback"):
        guarded(Shuttle(), small, "nope")
    assert guarded(Shuttle(), small, "none").name == "shuttle"
    assert not isinstance(guarded(as_planner(Shuttle(), small), small, None), StallGuard)


@pytest.mark.parametrize("sim_small", [(33270, 33330, 0)], indirect=True)
def test_served_mission_with_a_looping_planner_completes(sim_small, tmp_path) -> None:
    """`planner serve` with a planner that flies in a circle: the operator sees 'made no
    progress ... greedy decides', the mission still reaches both thresholds, and the summary
    says how many slots the fallback decided."""
    base, zport, _ = sim_small
    proc = serve(SMALL, base, zport, tmp_path / "m.sqlite", "--method", "tests/shuttle_planner.py:Shuttle")
    s = finish(proc, timeout=180)
    assert s["success"] and s["coverage"] >= 0.8
    assert 0 < s["fallback_slots"] < s["slots"]


def test_evaluate_reports_what_the_fallback_decided() -> None:
    """`planner evaluate --fallback greedy` flies the planner behind the guard and says how many
    slots and episodes the fallback decided; a bad name is one line and exit 2."""
    import json
    import subprocess
    import sys

    from conftest import ROOT

    cmd = [sys.executable, "-m", "planner.cli", "evaluate", "--mission", SMALL, "--method",
           "tests/shuttle_planner.py:Shuttle", "--episodes", "5"]  # fmt: skip
    p = subprocess.run([*cmd, "--fallback", "greedy", "--json"], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout)
    assert s["success_rate"] == 1.0 and s["fallback"]["planner"] == "greedy"
    assert s["fallback"]["episodes"] == 5 and s["fallback"]["slots"] > 0
    bad = subprocess.run([*cmd, "--fallback", "nope"], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1 and "--fallback" in bad.stderr
