"""The GU/channel simulator runs the training environment's physics on the vehicles' positions."""

from __future__ import annotations

import numpy as np

from policies.planners.reference import make_planner
from sim_bridge.world.gu_sim import GuChannelSim
from sim_bridge.world.model import World


def _record(mission, seed: int, slots: int):
    """Cells of every UAV after each slot of a lawnmower episode in the training world."""
    w = World(mission, 1, seed=seed)
    p = make_planner("lawnmower")
    p.reset(w)
    cells, trace = [], []
    for _ in range(slots):
        if w.done[0]:
            break
        w.step(p.act(w))
        cells.append(w.state.cell[0].copy())
        trace.append((w.state.coverage[0], w.state.comm_ratio[0], w.state.gu_data[0].copy()))
    return cells, trace


def test_same_moves_same_slots(paper) -> None:
    """Vehicles reported at the cells the training world computed: identical C, R and queues."""
    cells, trace = _record(paper, seed=21, slots=40)
    L = paper.area.cell_m
    k = {"i": 0}

    def positions():
        c = cells[k["i"]]
        xyz = np.column_stack([(c[:, 1] + 0.5) * L, (c[:, 0] + 0.5) * L, np.full(len(c), 50.0)])
        return xyz, np.ones(len(c), bool)

    sim = GuChannelSim(paper, positions, seed=21)
    for i, (cov, comm, data) in enumerate(trace):
        k["i"] = i
        for r, c in cells[i]:  # the cameras photograph the cells reached
            sim.capture((c + 0.5) * L, (r + 0.5) * L)
        st = sim.step_slot()
        assert st["slot"] == i + 1
        assert st["coverage"] == cov
        assert np.array_equal(sim.world.state.gu_data[0], data)
        assert abs(sim.world.state.comm_ratio[0] - comm) < 1e-12


def test_landed_vehicles_serve_nobody_and_arrival_alone_captures_nothing(small) -> None:
    """A vehicle over users but on the ground uploads nothing; without a camera capture the
    cell it reached stays unphotographed in the truth."""
    L = small.area.cell_m
    state = {"air": True}

    def positions():
        xyz = np.array([[1.5 * L, 0.5 * L, 50.0], [0.5 * L, 0.5 * L, 50.0]])
        return xyz, np.array([state["air"], False])

    sim = GuChannelSim(small, positions, seed=0)
    sim.world.state.gu_pos[0] = (1.5 * L, 0.5 * L)  # everybody right below UAV 1's cell
    sim.step_slot()
    assert sim.world.state.gu_data[0].sum() < 10 * 100e6  # flying over them: they upload
    assert not sim.world.state.captured[0, 0, 1]  # no camera capture was reported
    state["air"] = False
    before = sim.world.state.gu_data[0].copy()
    sim.step_slot()
    assert np.array_equal(sim.world.state.gu_data[0], before)


def test_capture_marks_the_cell_below(small) -> None:
    sim = GuChannelSim(small, lambda: (np.zeros((2, 3)), np.zeros(2, bool)), seed=0)
    assert sim.capture(250.0, 150.0)  # cell (1, 2)
    assert not sim.capture(260.0, 160.0)
    assert sim.world.state.captured[0, 1, 2]
    assert not sim.capture(-5.0, 10.0)
