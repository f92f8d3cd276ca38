"""The service flying real PX4 v1.14 SITL with SIH (``HDWDRL_PX4_SITL``; skipped without).

Each vehicle is the firmware itself, with PX4's simulator-in-hardware physics, at its launch
spot, in real time (SIH has no time warp): the service arms it when its estimator is ready, takes
it off (NAV_TAKEOFF), flies the shipped policy's legs (DO_REPOSITION), photographs each cell on
arrival (IMAGE_START_CAPTURE is refused as unsupported, DO_DIGICAM_CONTROL is taken by
camera_trigger and answered by CAMERA_IMAGE_CAPTURED), and brings it home.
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

SKIP = "no PX4 SITL: set HDWDRL_PX4_SITL (docs/AUTOPILOTS.md)"
pytestmark = pytest.mark.skipif(not available("px4-sitl"), reason=SKIP)
BASE, ZPORT = 38580, 38950  # this module's ports (tests/conftest.py OWN_PORTS)


def demo(mission: str, seed: int, tmp_path, *extra: str, timeout: float = 900) -> tuple[dict, str]:
    cmd = [sys.executable, "-m", "planner.cli", "demo", "--mission", mission, "--firmware", "px4-sitl",
           "--seed", str(seed), "--base-port", str(BASE), "--zenoh", f"tcp/127.0.0.1:{ZPORT}",
           "--out", str(tmp_path), "--json", *extra]  # fmt: skip
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    assert p.returncode in (0, 1), p.stdout[-2000:] + p.stderr[-3000:]
    return json.loads(p.stdout.strip().splitlines()[-1]), p.stderr


def test_small_mission_on_px4_is_the_models_mission(tmp_path) -> None:
    """Two PX4 SITL vehicles fly the small mission: both thresholds in the slot the world
    model promises for the seed, every photo taken (none missed: the firmware's
    CAMERA_IMAGE_CAPTURED counted by the camera rule), both back on the ground at their homes, the separation floor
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
    ps = subprocess.run(["pgrep", "-f", "hdwdrl-sitl-.*/px4-"], capture_output=True, text=True)
    assert ps.stdout.strip() == ""
