"""The service flying real ArduCopter 4.6 SITL (``HDWDRL_ARDUPILOT_SITL``; skipped without).

Each vehicle is the firmware itself, with its built-in quad physics, at its launch spot: the
service arms it when it is ready, takes it off in GUIDED, flies the shipped policy's legs,
photographs each cell on arrival (IMAGE_START_CAPTURE, answered by CAMERA_FEEDBACK), and brings
it home; the simulator's users are served from the positions the firmware reports.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys

import pytest
from conftest import ROOT

from planner.fidelity import model_episode
from sim_bridge.firmware import available
from sim_bridge.mission import load_mission

SKIP = "no ArduCopter SITL: set HDWDRL_ARDUPILOT_SITL (docs/AUTOPILOTS.md)"
pytestmark = pytest.mark.skipif(not available("ardupilot-sitl"), reason=SKIP)
BASE, ZPORT = 37580, 37950  # this module's ports (tests/conftest.py OWN_PORTS)


def demo(mission: str, seed: int, tmp_path, *extra: str, timeout: float = 600) -> tuple[dict, str]:
    cmd = [sys.executable, "-m", "planner.cli", "demo", "--mission", mission, "--firmware", "ardupilot-sitl",
           "--seed", str(seed), "--base-port", str(BASE), "--zenoh", f"tcp/127.0.0.1:{ZPORT}",
           "--out", str(tmp_path), "--json", *extra]  # fmt: skip
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    assert p.returncode in (0, 1), p.stdout[-2000:] + p.stderr[-3000:]
    return json.loads(p.stdout.strip().splitlines()[-1]), p.stderr


def test_small_mission_on_arducopter_is_the_models_mission(tmp_path) -> None:
    """Two ArduCopter SITL vehicles fly the small mission: both thresholds in the slot the world
    model promises for the seed, every photo taken (none missed: the firmware's CAMERA_FEEDBACK
    counted by the camera rule), both back on the ground at their homes, the separation floor
    held, no firmware process left."""
    s, err = demo("small", 0, tmp_path)
    model = model_episode(load_mission(ROOT / "missions" / "small.toml"), "hdwdrl", None, 0)
    assert s["success"], err[-3000:]
    assert s["missed_photos"] == 0 and s["completion_slot"] == model.completion_slot, (s, model.completion_slot)
    assert s["coverage"] >= 0.8 and s["communication"] >= 0.98
    assert " 0 breaches of 20 m / 5 m" in s["separation"], s["separation"]
    landed = re.match(r"landed at home: (\d+) of (\d+) vehicles", s["landing"])
    assert landed and landed[1] == landed[2] == "2", s["landing"]
    assert s["command_stats"].get("capture_ok", 0) >= 10  # the firmware took the photos it was asked for
    ps = subprocess.run(["pgrep", "-f", f"tcp:{BASE + 100}:wait"], capture_output=True, text=True)
    assert ps.stdout.strip() == ""
