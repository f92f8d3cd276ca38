"""The planner protocol: one interface for reference, learned and user planners, on every command."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from conftest import MISSIONS, ROOT
from test_service import finish, serve

from planner.decide import Decider
from policies.learner import checkpoint
from policies.planners.reference import PLANNERS
from policies.registry import PlannerError, make_planner, planner_names
from sim_bridge.world.model import World

SMALL = str(MISSIONS / "small.toml")
EXAMPLE = "examples/custom_planner.py:NearestCell"
PAPER_POLICY = str(checkpoint.SHIPPED_DIR / "paper-default-hdwdrl.pt")


def planner(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "planner.cli", *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT
    )


def test_one_registry_of_names() -> None:
    """`--method` accepts every reference planner, the look-ahead and every learned method, from one list."""
    from policies.learner.methods import METHODS, MISSION_PLANNERS

    assert planner_names() == [*sorted(PLANNERS), *MISSION_PLANNERS, *METHODS]


@pytest.mark.parametrize("name", ["lawnmower", "greedy", "comm", "random"])
def test_reference_planner_decides_the_same_in_service_and_offline(paper, name: str) -> None:
    """The service's decision stage, fed the world's own state, picks the moves the same
    reference planner picks offline, slot by slot."""
    offline, _ = make_planner(paper, name, seed=4)
    served, _ = make_planner(paper, name, seed=4)
    decider = Decider(paper, served)
    w = World(paper, 1, seed=7)
    offline.reset(w)
    for _ in range(25):
        if w.done[0]:
            break
        can_fly = w.active & ~w.done[:, None]
        d = decider.decide(w.state, can_fly, w.state.departed & can_fly)
        acts = offline.act(w)
        legal = d.actions >= 0
        assert np.array_equal(d.actions[legal], acts[0][legal])
        assert np.allclose(d.weights, 0.5)  # no task weighting of its own: neutral weights published
        w.step(acts)
        assert np.array_equal(d.cells[legal], w.state.cell[0][legal])


def test_custom_planner_example_runs() -> None:
    """`python examples/custom_planner.py MISSION EPISODES` evaluates the 20-line planner beside the lawnmower."""
    p = subprocess.run([sys.executable, "examples/custom_planner.py", SMALL, "10"], capture_output=True, text=True,
                       timeout=120, cwd=ROOT)  # fmt: skip
    assert p.returncode == 0, p.stderr
    assert "method nearest-cell, 10 episodes" in p.stdout and "method lawnmower, 10 episodes" in p.stdout
    assert p.stdout.count("collisions          0") == 2


def test_custom_planner_in_evaluate() -> None:
    """`planner evaluate --method FILE.py:NAME` flies a user's planner and names it in the result."""
    p = planner("evaluate", "--mission", SMALL, "--method", EXAMPLE, "--episodes", "10", "--json")
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert out["method"] == "nearest-cell" and out["episodes"] == 10 and out["collisions"] == 0
    assert out["success_rate"] > 0.5


@pytest.mark.parametrize("sim_small", [(26300, 28030, 0)], indirect=True)
def test_serve_flies_a_reference_planner(sim_small, tmp_path) -> None:
    """`planner serve --method lawnmower` flies the lawnmower against the simulator to both thresholds."""
    base, zport, _ = sim_small
    s = finish(serve(SMALL, base, zport, tmp_path / "m.sqlite", "--method", "lawnmower"))
    assert s["success"] and s["coverage"] >= 0.8 and s["communication"] >= 0.98


@pytest.mark.parametrize("sim_small", [(26350, 28035, 0)], indirect=True)
def test_serve_flies_the_custom_planner_example(sim_small, tmp_path) -> None:
    """`planner serve --method examples/custom_planner.py:NearestCell` flies a user's planner in service."""
    base, zport, _ = sim_small
    s = finish(serve(SMALL, base, zport, tmp_path / "m.sqlite", "--method", EXAMPLE))
    assert s["success"] and s["coverage"] >= 0.8 and s["lost_vehicles"] == []


@pytest.mark.parametrize(
    "command",
    [
        ["evaluate"],
        ["serve", "--db", "{tmp}/x.sqlite"],
        ["demo", "--out", "{tmp}/demo"],
        ["export-plan", "--out", "{tmp}/plans"],
    ],
)
def test_policy_for_another_mission_is_refused(command: list[str], tmp_path) -> None:
    """A checkpoint trained on another mission: one line naming the mission it belongs to, exit 2,
    on every command that flies a planner."""
    args = [a.format(tmp=tmp_path) for a in command]
    p = planner(*args, "--mission", SMALL, "--policy", PAPER_POLICY)
    assert p.returncode == 2, p.stdout + p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "trained on mission 'paper-default'" in lines[0]


@pytest.mark.parametrize(
    ("method", "expect"),
    [
        ("magic", "invalid choice: 'magic'"),
        ("nosuch_module_xyz:Planner", "cannot load planner"),
        ("examples/custom_planner.py:Nope", "has no 'Nope'"),
        ("examples/missing.py:X", "no such file"),
    ],
)
@pytest.mark.parametrize("command", ["evaluate", "serve", "export-plan"])
def test_bad_method_is_one_line(command: str, method: str, expect: str) -> None:
    """An unknown planner name or a custom planner that does not load: one line, exit 2."""
    p = planner(command, "--mission", SMALL, "--method", method)
    assert p.returncode == 2, p.stdout + p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and expect in lines[0], p.stderr


def test_reference_planner_refuses_a_policy(small) -> None:
    """`--method lawnmower --policy FILE` is a contradiction, refused rather than ignored."""
    with pytest.raises(PlannerError, match="takes no --policy"):
        make_planner(small, "lawnmower", checkpoint.shipped(small))


def test_export_plan_of_a_reference_planner(tmp_path) -> None:
    """`planner export-plan --method lawnmower` writes one QGroundControl plan per UAV of its rollout."""
    p = planner("export-plan", "--mission", SMALL, "--method", "lawnmower", "--out", str(tmp_path))
    assert p.returncode == 0, p.stderr
    plans = sorted(tmp_path.glob("small-uav*.plan"))
    assert len(plans) == 2
    items = json.loads(plans[0].read_text())["mission"]["items"]
    assert len(items) >= 4  # take-off, waypoints, return


def test_the_guide_example_is_a_working_planner(small) -> None:
    """The planner written out in docs/PLANNERS.md runs as shown: collision-free, every UAV east."""
    import re

    from policies.planners.rollout import run_episodes

    code = re.search(r"```python\n(.*?)```", (ROOT / "docs/PLANNERS.md").read_text(), re.S).group(1)
    space: dict = {}
    exec(code, space)
    r = run_episodes(small, space["GoEast"](), 3, seed=0, full=True)
    assert r.collisions.sum() == 0 and (r.episode_slots > 0).all()


def test_bench_evaluate_times_a_revision_beside_the_tree() -> None:
    """`planner bench evaluate --baseline REV`: that revision's whole tree is run as a user runs
    it, in turn with the current one; here REV is this very commit, so the two agree on every
    figure. A revision that does not exist is one line on stderr and status 2."""
    if subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True).returncode:
        pytest.skip("not a git checkout")
    from planner.bench import bench_evaluate

    rows = bench_evaluate(str(MISSIONS / "small.toml"), methods=("lawnmower",), episodes=10, repeats=1,
                          baseline="HEAD")  # fmt: skip
    to_t, full = rows
    assert (to_t["full"], full["full"]) == (False, True) and "baseline" not in full
    assert to_t["baseline"] == "HEAD" and to_t["same_results"] is True
    assert len(to_t["walls"]) == len(to_t["baseline_walls"]) == 1 and to_t["speedup"] > 0
    p = planner("bench", "evaluate", "--baseline", "no-such-revision")
    assert p.returncode == 2 and p.stderr.strip().count("\n") == 0 and "no git revision" in p.stderr, p.stderr


def test_bench_decide_times_any_planner() -> None:
    """`planner bench decide --method lawnmower --json` times that planner's decisions in the service's stage."""
    p = planner("bench", "decide", "--method", "lawnmower", "--json")
    assert p.returncode == 0, p.stderr
    (row,) = json.loads(p.stdout)
    assert row["policy"] == "planner lawnmower" and row["uavs"] == 6 and 0 < row["p50_ms"] < 100
