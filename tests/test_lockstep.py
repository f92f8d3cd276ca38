"""Lockstep: a served mission is the world model's episode of the same seed, slot by slot.

The simulator (software PX4 vehicles over MAVLink, users and channel on zenoh) runs simulated
time only while the planner's targets of a slot are flown; the service photographs each cell on
arrival. Whatever the load, the cells, C(t), R(t) and T the service counts, and the simulator's
truth, are those of ``planner evaluate --episodes 1 --seed S``.
"""

from __future__ import annotations

import sqlite3

import numpy as np
import pytest
from conftest import MISSIONS, serve_mission

from planner.fidelity import model_episode
from policies.registry import make_planner
from sim_bridge.simulator import SimulatedWorld
from sim_bridge.world.mission import load_mission

BASE, ZPORT = 32600, 32950  # this module's ports (its GCS links: +500, onboard: -300; tests/conftest.py OWN_PORTS)
SPEEDUP = 100.0


def fly(mission_name: str, method: str, seed: int, tmp_path, lockstep: bool = True, during=None):
    """One served mission in this process: the simulated world and the service, to T; returns the
    service's Summary, the world (stopped) and the cells photographed by both counts."""
    mission = load_mission(MISSIONS / f"{mission_name}.toml")
    planner, _ = make_planner(mission, method, None, seed=seed)
    world = SimulatedWorld(mission, speedup=SPEEDUP, seed=seed, base_port=BASE, base_client_port=BASE + 100,
                           zenoh_listen=(f"tcp/127.0.0.1:{ZPORT}",), strict=True, launch_spacing_m=30.0,
                           lockstep=lockstep)  # fmt: skip
    with world:
        svc, s = serve_mission(mission, BASE, ZPORT, tmp_path, planner, (lambda svc: during(svc, world)) if during
                               else None, timeout=240, land=False, speedup=SPEEDUP, fallback=None,
                               lockstep=lockstep)  # fmt: skip
    cells = {  # the cells photographed: by the service's count, and by the simulator's truth
        "service": sorted(map(tuple, np.argwhere(svc.state.captured).tolist())),
        "truth": sorted(map(tuple, np.argwhere(world.gu.world.state.captured[0]).tolist())),
    }
    return s, world, cells


CASES = [
    (mission, method, seed)
    for mission in ("small", "paper-default", "clustered")
    for method in ("hdwdrl", "lawnmower", "greedy")
    for seed in (1, 2, 3)
]


@pytest.mark.parametrize(("mission_name", "method", "seed"), CASES)
def test_the_served_mission_is_the_models_episode(mission_name: str, method: str, seed: int, tmp_path) -> None:
    """What the operator sees fly is what the model promised: the same T, and in every slot the
    same C(t) and R(t), counted by the service from its vehicles' photos and its users' reports,
    and reported by the simulator as the truth; no leg late, no photo missed."""
    mission = load_mission(MISSIONS / f"{mission_name}.toml")
    model = model_episode(mission, method, None, seed)
    s, world, photographed = fly(mission_name, method, seed, tmp_path)
    assert model.completion_slot > 0
    assert s.success and s.completion_slot == model.completion_slot, (s.completion_slot, model.completion_slot)
    served_c = [h[1] for h in s.history]
    served_r = [h[2] for h in s.history]
    assert served_c == pytest.approx(model.coverage, abs=1e-12)
    assert served_r == pytest.approx(model.communication, abs=1e-9)
    truth = {int(k): (c, r) for k, c, r in s.truth}
    for t in range(1, model.completion_slot + 1):
        assert truth[t] == pytest.approx((model.coverage[t - 1], model.communication[t - 1]), abs=1e-6), t
    with sqlite3.connect(tmp_path / "m.sqlite") as db:  # what the flight plot and export-plan read
        stored = dict(db.execute("SELECT slot, coverage FROM slots").fetchall())
    assert [stored[t] for t in range(1, model.completion_slot + 1)] == pytest.approx(model.coverage, abs=1e-12)
    cells = sorted(map(tuple, model.cells))
    assert photographed["service"] == cells and photographed["truth"] == cells  # the same cells, not only as many
    assert s.late_legs == 0 and s.missed_photos == 0
    assert world.separation.violations == 0, world.separation.text()
    assert not world.lockstep_released or "ended" in world.lockstep_released


def test_a_vehicle_that_never_answers_stalls_nothing(tmp_path, caplog) -> None:
    """Under lockstep, a vehicle whose autopilot stops answering its commands (its telemetry still
    flows) is declared lost once its target has gone unanswered for the stated timeout: one log
    line, it is flown around, and the simulator's clock goes on with the others to the end."""
    import logging

    from conftest import wait_until

    def during(svc, world) -> None:
        assert wait_until(lambda: svc.last_slot >= 2, 60)
        v = world.fleet[1]  # system id 2: commands in, nothing out (a hung autopilot task)
        with v._lock:
            v._handlers["COMMAND_INT"] = v._handlers["COMMAND_LONG"] = lambda msg, sender: None

    with caplog.at_level(logging.WARNING, logger="planner"):
        s, world, _ = fly("paper-default", "lawnmower", 1, tmp_path, during=during)
    lines = [r.getMessage() for r in caplog.records if "declared lost" in r.getMessage()]
    assert len(lines) == 1 and lines[0].startswith("vehicle 2: no answer to its target"), lines
    assert "declared lost" in s.released.get(2, "")
    assert s.success, s.text()
    assert "ended" in world.lockstep_released  # never released for a planner that went silent


def test_bench_fidelity_reports_the_served_mission_against_the_model(tmp_path) -> None:
    """`planner bench fidelity --lockstep --json` flies the demo for a seed and says, per seed, the
    model's T, the served T, the simulator's truth at that T, late legs and missed photos, and
    whether every slot matched; --plot draws it."""
    import json
    import subprocess
    import sys

    from conftest import ROOT

    png = tmp_path / "fidelity.png"
    cmd = [sys.executable, "-m", "planner.cli", "bench", "fidelity", "--mission", "small", "--seeds", "1", "--seed",
           "4", "--lockstep", "--base-port", "33600", "--json", "--plot", str(png)]  # fmt: skip
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    out = json.loads(p.stdout)
    (row,) = out["rows"]
    model = model_episode(load_mission(MISSIONS / "small.toml"), None, None, 4)
    assert row["model_T"] == model.completion_slot == row["served_T"] and row["identical"]
    assert row["true_coverage"] >= 0.8 and row["true_communication"] >= 0.98
    assert out["summary"]["identical"] == 1 and out["summary"]["mean_abs_T_gap"] == 0.0
    assert png.stat().st_size > 10_000
