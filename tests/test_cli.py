"""The ``planner`` command line as an operator uses it: results, JSON, and one-line errors."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from conftest import MISSIONS, ROOT

PAPER = str(MISSIONS / "paper-default.toml")


def planner(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "planner.cli", *args], capture_output=True, text=True, timeout=120, cwd=ROOT
    )


def test_evaluate_json() -> None:
    p = planner("evaluate", "--mission", PAPER, "--method", "lawnmower", "--episodes", "10", "--json")
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    for key in ("method", "episodes", "success_rate", "collisions", "lower_bound_slots"):
        assert key in out
    for key in ("coverage", "communication", "completion_time_slots"):
        assert set(out[key]) >= {"mean", "std"}
    assert out["method"] == "lawnmower" and out["episodes"] == 10
    assert out["collisions"] == 0 and out["lower_bound_slots"] == 15
    assert out["completion_time_slots"]["mean"] >= 15


def test_evaluate_table() -> None:
    p = planner("evaluate", "--mission", PAPER, "--method", "lawnmower", "--episodes", "5", "--seed", "3")
    assert p.returncode == 0, p.stderr
    assert "success rate" in p.stdout and "lower bound on T" in p.stdout


def test_evaluate_exit_status_says_whether_every_episode_succeeded() -> None:
    """0 when the planner met both thresholds in every episode, 1 when it missed in some (the
    random planner on the paper's mission, within its energy budget, in about one episode of five)."""
    for method, seed in (("lawnmower", 3), ("random", 4)):
        p = planner("evaluate", "--mission", PAPER, "--method", method, "--episodes", "10", "--seed", str(seed),
                    "--json")  # fmt: skip
        rate = json.loads(p.stdout)["success_rate"]
        assert p.returncode == (0 if rate == 1.0 else 1), (method, rate, p.stderr)
        assert (method == "lawnmower") == (rate == 1.0)


def test_bound() -> None:
    p = planner("bound", "--mission", PAPER, "--json")
    assert p.returncode == 0
    assert json.loads(p.stdout)["completion_slots"] == 15


@pytest.mark.parametrize(
    ("args", "expect"),
    [
        (["evaluate", "--mission", PAPER, "--method", "magic"], "invalid choice: 'magic'"),
        (["evaluate", "--mission", PAPER, "--method", "random", "--episodes", "-3"], "must be positive"),
        (["evaluate", "--mission", PAPER, "--method", "random", "--episodes", "many"], "not an integer"),
        (["evaluate", "--mission", "/nonexistent.toml", "--method", "random"], "cannot read mission file"),
        (["bound", "--mission", str(ROOT / "pyproject.toml")], "mission: missing key"),
        (["frobnicate"], "invalid choice"),
    ],
)
def test_bad_input_is_one_line(args: list[str], expect: str) -> None:
    p = planner(*args)
    assert p.returncode == 2
    assert p.stdout == ""
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1, p.stderr
    assert expect in lines[0] and "Traceback" not in p.stderr


def test_broken_mission_file(tmp_path) -> None:
    bad = tmp_path / "m.toml"
    bad.write_text((MISSIONS / "small.toml").read_text().replace("count = 2", "count = -2"))
    p = planner("evaluate", "--mission", str(bad), "--method", "random")
    assert p.returncode == 2
    assert p.stderr.strip().startswith(f"planner: error: {bad}: uav.count")
