"""The service flying real autopilot firmware: ArduCopter 4.6 SITL (``HDWDRL_ARDUPILOT_SITL``) and
PX4 v1.14 SITL with SIH (``HDWDRL_PX4_SITL``); each skips without its firmware.

Each vehicle is the firmware itself, with its own physics, at its launch spot: the service arms it
when its estimator is ready, takes it off (ArduCopter in GUIDED), flies the shipped policy's legs,
photographs each cell on arrival and brings it home; the simulator's users are served from the
positions the firmware reports. ArduCopter takes IMAGE_START_CAPTURE and answers CAMERA_FEEDBACK;
PX4 refuses it as unsupported, takes DO_DIGICAM_CONTROL (camera_trigger) and answers
CAMERA_IMAGE_CAPTURED. ArduCopter flies at 5x, PX4 in real time (SIH has no time warp).
"""

from __future__ import annotations

import json
import re
import subprocess
import sys

import pytest
from conftest import ROOT

from planner.fidelity import model_episode
from sim_bridge.vehicles.firmware import ARDUPILOT, PX4, available
from sim_bridge.world.mission import load_mission

#: Per firmware: this module's ports (tests/conftest.py OWN_PORTS), the flight's time limit, and
#: a command-line pattern that only its firmware processes of this test carry.
FLEETS = {
    ARDUPILOT: (37580, 37950, 600, f"tcp:{37580 + 100}:wait"),
    PX4: (38580, 38950, 900, "hdwdrl-sitl-.*/px4-sitl-"),
}


def demo(kind: str, mission: str, seed: int, tmp_path) -> tuple[dict, str]:
    base, zport, timeout, _ = FLEETS[kind]
    cmd = [sys.executable, "-m", "planner.cli", "demo", "--mission", mission, "--firmware", kind,
           "--seed", str(seed), "--base-port", str(base), "--zenoh", f"tcp/127.0.0.1:{zport}",
           "--out", str(tmp_path), "--json"]  # fmt: skip
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    assert p.returncode in (0, 1), p.stdout[-2000:] + p.stderr[-3000:]
    return json.loads(p.stdout.strip().splitlines()[-1]), p.stderr


@pytest.mark.parametrize("kind", [ARDUPILOT, PX4])
def test_small_mission_on_the_firmware_is_the_models_mission(kind: str, tmp_path) -> None:
    """Two SITL vehicles fly the small mission: both thresholds in the slot the world model
    promises for the seed, every photo taken (none missed: the firmware's own photo reports
    counted by the camera rule), both back on the ground at their homes, the separation floor
    held, no firmware process left."""
    if not available(kind):
        pytest.skip(f"no {kind}: set {'HDWDRL_ARDUPILOT_SITL' if kind == ARDUPILOT else 'HDWDRL_PX4_SITL'} "
                    "(docs/AUTOPILOTS.md)")  # fmt: skip
    s, err = demo(kind, "small", 0, tmp_path)
    model = model_episode(load_mission(ROOT / "missions" / "small.toml"), "hdwdrl", None, 0)
    assert s["success"], err[-3000:]
    assert s["missed_photos"] == 0 and s["completion_slot"] == model.completion_slot, (s, model.completion_slot)
    assert s["coverage"] >= 0.8 and s["communication"] >= 0.98
    assert " 0 breaches of 20 m / 5 m" in s["separation"], s["separation"]
    landed = re.match(r"landed at home: (\d+) of (\d+) vehicles", s["landing"])
    assert landed and landed[1] == landed[2] == "2", s["landing"]
    assert s["command_stats"].get("capture_ok", 0) >= 10  # the firmware took the photos it was asked for
    ps = subprocess.run(["pgrep", "-f", FLEETS[kind][3]], capture_output=True, text=True)
    assert ps.stdout.strip() == ""
