"""The vectorised greedy decision and the cached observation tables change no decision.

``decide_greedy`` must give, for every UAV, exactly the mask and the move the priority loop
(:func:`decide_sequential`) gives with a greedy ``choose``; the learned planner, which now
uses it, must fly the same moves as through the loop.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import variant

from policies.learner import checkpoint
from policies.learner.observation import layout, local_states
from policies.learner.policy import LearnedPlanner
from policies.planners.protocol import FleetView
from sim_bridge.world.model import World, _load_kernels, decide_greedy, decide_sequential


def _loop(cell, blocking, can_fly, shape, scores, launch):
    masks = np.zeros(scores.shape, bool)

    def choose(m: int, mask: np.ndarray) -> np.ndarray:
        masks[:, m] = mask
        return np.where(mask, scores[:, m], -np.inf).argmax(axis=1)

    return decide_sequential(cell, blocking, can_fly, shape, choose, launch), masks


KERNELS = ["numpy"] + (["numba"] if _load_kernels() is not None else [])


@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("uavs,side", [(2, 3), (6, 10), (24, 6), (100, 20)])
def test_greedy_equals_the_priority_loop(uavs: int, side: int, kernel: str) -> None:
    """Crowded random fleets (a third waiting on the launch cell, ties in the scores), through
    the numpy fixed point and the compiled loop."""
    rng = np.random.default_rng(uavs)
    for trial in range(60):
        B = int(rng.integers(1, 5))
        cell = rng.integers(0, side, (B, uavs, 2))
        cell[:, : uavs // 3] = 0
        blocking = rng.random((B, uavs)) < 0.7
        can_fly = blocking | (rng.random((B, uavs)) < 0.5)
        scores = rng.random((B, uavs, 4)).round(1)
        launch = None if trial % 4 == 0 else (0, 0)
        want_a, want_m = _loop(cell, blocking, can_fly, (side, side), scores, launch)
        got_a, got_m = decide_greedy(cell, blocking, can_fly, (side, side), scores, launch, kernel=kernel)
        assert np.array_equal(got_m, want_m), trial
        assert np.array_equal(got_a, want_a), trial


@pytest.mark.parametrize("kernel", KERNELS)
def test_greedy_takes_numpys_argmax_on_nan_and_infinite_scores(kernel: str) -> None:
    """A policy gone wrong (NaN or -inf Q-values): the same moves as numpy's argmax in the loop,
    a NaN first, ties to the first move, move 0 (a hold: not legal) where nothing is legal."""
    rng = np.random.default_rng(5)
    for trial in range(100):
        cell = rng.integers(0, 4, (2, 6, 2))
        blocking = rng.random((2, 6)) < 0.7
        can_fly = blocking | (rng.random((2, 6)) < 0.5)
        scores = rng.random((2, 6, 4)).round(1)
        scores[rng.random(scores.shape) < 0.1] = np.nan
        scores[rng.random(scores.shape) < 0.2] = -np.inf
        want = _loop(cell, blocking, can_fly, (4, 4), scores, (0, 0))
        got = decide_greedy(cell, blocking, can_fly, (4, 4), scores, (0, 0), kernel=kernel)
        assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1]), trial


def test_a_chain_of_followers_needs_many_rounds() -> None:
    """UAVs in a row, each wanting its predecessor's cell: a follower may enter only once its
    leader has left, which the fixed point learns one UAV per round (hand-checked answer)."""
    M = 8
    cell = np.array([[[0, c] for c in range(M - 1, -1, -1)]])  # UAV 0 at the east end
    blocking = np.ones((1, M), bool)
    scores = np.zeros((1, M, 4))
    scores[..., 2] = 1.0  # everyone wants east
    scores[0, 0, 2] = -1.0  # except the leader, who prefers north
    scores[0, 0, 0] = 2.0
    want = _loop(cell, blocking, blocking, (3, M), scores, None)
    for kernel in KERNELS:
        acts, masks = decide_greedy(cell, blocking, blocking, (3, M), scores, kernel=kernel)
        assert acts.tolist() == [[0] + [2] * (M - 1)], kernel  # the leader goes north, each follower its cell
        assert np.array_equal(acts, want[0]) and np.array_equal(masks, want[1]), kernel


def test_learned_planner_flies_the_moves_of_the_loop(paper) -> None:
    """The shipped policy, evaluated through ``decide_greedy`` and through the loop: same moves."""
    agent, _ = checkpoint.load_policy(checkpoint.shipped(paper), paper)
    planner = LearnedPlanner(agent, paper)
    w = World(paper, 4, seed=21)
    planner.reset(w)
    for _ in range(40):
        x = local_states(w.state, paper)
        cov, comm = w.state.coverage, np.clip(w.state.comm_ratio, 0.0, 1.0)
        wt = agent.weights(x, cov, comm, planner.alpha)
        loop = agent.decide(w.decide, x, wt)
        fast = agent.decide(w.decide, x, wt, decide_greedy=w.decide_greedy)
        assert np.array_equal(loop, fast)
        assert np.array_equal(planner.act(w), loop)
        w.step(loop)
        if w.done.any():
            w.reset(envs=w.done)


def test_fleet_view_records_the_loops_masks(paper) -> None:
    """The service tells flown from refused moves by ``FleetView.masks``: the vectorised
    decision must leave there what the loop leaves."""
    w = World(paper, 1, seed=5)
    rng = np.random.default_rng(0)
    for _ in range(30):
        can_fly = w.active & ~w.done[:, None]
        scores = rng.random((1, paper.uav.count, 4))
        views = [FleetView(paper, w.state, can_fly, w.state.departed & can_fly) for _ in range(2)]
        loop = views[0].decide(lambda m, mask, sc=scores: np.where(mask, sc[:, m], -np.inf).argmax(axis=1))
        fast = views[1].decide_greedy(scores)
        assert np.array_equal(loop, fast) and np.array_equal(views[0].masks, views[1].masks)
        w.step(loop)
        if w.done.any():
            w.reset()


@pytest.mark.parametrize("uavs", [6, 20])
def test_other_uavs_blocks_are_theirs_in_priority_order(uavs: int) -> None:
    """x_t's P_-m and U_-m are the other UAVs' own P and U, in priority order (both code paths:
    the cached gather below 16 UAVs, the cut-out copies from 16 on)."""
    m = variant(uav={"count": uavs}, users={"count": 8 * uavs}, area={"width_m": 2000.0, "height_m": 2000.0})
    w = World(m, 3, seed=1)
    rng = np.random.default_rng(1)
    for _ in range(12):
        w.step(rng.integers(0, 4, (3, uavs)))
    assert (w.state.assoc >= 0).any()
    x = local_states(w.state, m)
    lay = layout(m)
    for k in range(uavs):
        others = [j for j in range(uavs) if j != k]
        assert np.array_equal(x[:, k, lay.other_pos], x[:, others, lay.own_pos].reshape(3, -1))
        assert np.array_equal(x[:, k, lay.other_users], x[:, others, lay.own_users].reshape(3, -1))


@pytest.mark.skipif("numba" not in KERNELS, reason="numba is not installed")
@pytest.mark.parametrize("name", ["greedy", "lawnmower", "coverage"])
@pytest.mark.parametrize("source", ["paper-default", "paper-fleet-band", 3, 11, 1000042])
def test_reference_planners_compiled_fly_the_moves_of_their_python(name: str, source, monkeypatch) -> None:
    """The lawnmower, greedy and coverage planners run their target choice and priority loop
    compiled once the kernels are loaded (a 100-UAV anchor decides in well under a
    millisecond): slot by slot, in 3 worlds at once and through the fleet view (its masks
    too), they must fly exactly the moves of their Python, episodes to the end."""
    from policies.experiments.generator import draw
    from policies.planners import reference
    from policies.planners.reference import make_planner
    from sim_bridge.world.model import warm_kernels

    mission = variant(source) if isinstance(source, str) else draw(source)
    assert warm_kernels(mission)
    python = lambda: None  # noqa: E731  (kernels_ready() as in a process that never loaded them)
    calls = []

    class Spy:  # the loaded kernels, counting the compiled loop's calls
        def __getattr__(self, attr):
            if attr == "target_decide":
                calls.append(1)
            return getattr(_load_kernels(), attr)

    monkeypatch.setattr(reference, "kernels_ready", Spy)
    w = World(mission, 3, seed=7)
    fast, slow = make_planner(name), make_planner(name)
    fast.reset(w), slow.reset(w)
    slots = 0
    while slots < mission.slots_per_budget:
        slots += 1
        with monkeypatch.context() as mp:
            mp.setattr(reference, "kernels_ready", python)
            want = slow.act(w)
        got = fast.act(w)
        assert np.array_equal(got, want)
        can_fly = w.active & ~w.done[:, None]
        views = [FleetView(mission, w.state, can_fly, w.state.departed & can_fly) for _ in range(2)]
        one, two = make_planner(name), make_planner(name)
        one.reset(views[0]), two.reset(views[1])
        with monkeypatch.context() as mp:
            mp.setattr(reference, "kernels_ready", python)
            want = one.act(views[0])
        assert np.array_equal(two.act(views[1]), want) and np.array_equal(views[0].masks, views[1].masks)
        w.step(got)
        if w.done.all():
            break
    assert len(calls) == 2 * slots  # every slot's fast moves were the compiled loop's
