"""The mission generator (issue 25): one seed, one valid mission of the documented distribution,
always the same; training and held-out seeds apart; every mission completable in its budget."""

from __future__ import annotations

import subprocess
import sys
import tomllib

import pytest
from conftest import ROOT
from hypothesis import given, settings
from hypothesis import strategies as st

from policies.experiments.generator import HELD_OUT_BASE, RANGES, check, draw, split, to_toml
from sim_bridge.world.mission import mission_from_dict, mission_to_dict
from sim_bridge.world.model import World


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2 * HELD_OUT_BASE))
def test_every_seed_gives_a_valid_mission_in_the_ranges(seed: int) -> None:
    """Any seed: a mission that validates (the camera rule's one photo one cell, the launch cell
    in the grid, the energy for a slot), inside every documented range, the same on a second
    draw, named and described by its seed and its side of the split, and the same after a trip
    through its TOML file."""
    m = draw(seed)
    r = RANGES
    assert r.side[0] <= m.area.rows <= r.side[1] and r.side[0] <= m.area.cols <= r.side[1]
    assert r.fleet[0] <= m.uav.count <= min(r.fleet[1], m.area.rows * m.area.cols // 4)
    assert r.users[0] <= m.users.count <= r.users[1]
    assert r.rho_c[0] <= m.task.rho_c <= r.rho_c[1] and r.rho_r[0] <= m.task.rho_r <= r.rho_r[1]
    assert m.camera.centred_offsets(m.uav.altitude_m) == ((0, 0),)
    assert mission_to_dict(draw(seed)) == mission_to_dict(m)
    assert m.mission.name == f"gen-{seed}" and f"{split(seed)} seed {seed}" in m.mission.description
    assert mission_to_dict(mission_from_dict(tomllib.loads(to_toml(m)))) == mission_to_dict(m)


def test_the_distribution_reaches_every_corner_of_its_ranges() -> None:
    """Over 300 training seeds: both user layouts and both bands about half the time each, grids
    from 6 to 20 a side, fleets from 2 to 24, 20 to 400 users, launch cells off the corner, and
    thresholds across their ranges; no two seeds give the same mission."""
    ms = [draw(s) for s in range(300)]
    share = lambda f: sum(map(f, ms)) / len(ms)  # noqa: E731
    assert 0.4 < share(lambda m: m.users.layout == "clusters") < 0.6
    assert 0.4 < share(lambda m: m.channel.subchannel_scope == "fleet") < 0.6
    sides = {m.area.rows for m in ms} | {m.area.cols for m in ms}
    assert min(sides) == 6 and max(sides) == 20
    fleets = [m.uav.count for m in ms]
    assert min(fleets) == 2 and max(fleets) == 24
    users = [m.users.count for m in ms]
    assert min(users) < 40 and max(users) > 380
    assert share(lambda m: tuple(m.uav.initial_cell) != (0, 0)) > 0.9
    assert min(m.task.rho_c for m in ms) < 0.73 and max(m.task.rho_c for m in ms) > 0.92
    assert len({repr(mission_to_dict(m)) for m in ms}) == len(ms)


def test_training_and_held_out_seeds_never_meet() -> None:
    """Seeds below 1,000,000 train, from it on they are held out; negative seeds are refused."""
    assert split(0) == split(HELD_OUT_BASE - 1) == "train"
    assert split(HELD_OUT_BASE) == split(HELD_OUT_BASE + 49) == "held-out"
    with pytest.raises(ValueError, match="non-negative"):
        draw(-1)


@pytest.mark.parametrize("seed", [0, 3, 11, 42, HELD_OUT_BASE, HELD_OUT_BASE + 7])
def test_a_reference_planner_completes_each_mission_in_its_budget(seed: int) -> None:
    """The budget is meant to be enough: on a sample of seeds (training and held-out) the best
    reference planner completes every episode in the world model, and the world runs a slot."""
    m = draw(seed)
    result = check(m, episodes=2)
    assert result["feasible"] == 1.0, result
    w = World(m, 1, seed=seed)
    w.step(w.slot_start_masks().argmax(axis=-1))
    assert w.state.t[0] == 1


def test_generate_writes_files_planner_flies(tmp_path) -> None:
    """`planner generate --seed 5 --count 2 --out DIR` writes gen-5.toml and gen-6.toml, one line
    each; `planner evaluate` flies one of them; a negative seed is one line, exit 2."""
    p = subprocess.run([sys.executable, "-m", "planner.cli", "generate", "--seed", "5", "--count", "2", "--out",
                        str(tmp_path)], cwd=ROOT, capture_output=True, text=True, timeout=120)  # fmt: skip
    assert p.returncode == 0, p.stderr
    assert len(p.stdout.strip().splitlines()) == 2 and sorted(f.name for f in tmp_path.iterdir()) == [
        "gen-5.toml",
        "gen-6.toml",
    ]
    e = subprocess.run([sys.executable, "-m", "planner.cli", "evaluate", "--mission", str(tmp_path / "gen-5.toml"),
                        "--method", "lawnmower", "--episodes", "2", "--json"], cwd=ROOT, capture_output=True,
                       text=True, timeout=120)  # fmt: skip
    assert e.returncode == 0, e.stderr
    bad = subprocess.run([sys.executable, "-m", "planner.cli", "generate", "--seed", "-3"], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)  # fmt: skip
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1 and "--seed" in bad.stderr
