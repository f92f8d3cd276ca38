"""MAVProxy, the ground station many pilots use from a terminal, on a simulated PX4 vehicle."""

from __future__ import annotations

import importlib.util
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sim_bridge.vehicle import SoftwareUav

# the script next to this interpreter (the project's venv), else one on PATH
_HERE = Path(sys.executable).parent / "mavproxy.py"
MAVPROXY = str(_HERE) if _HERE.exists() else shutil.which("mavproxy.py")


@pytest.mark.skipif(MAVPROXY is None or importlib.util.find_spec("MAVProxy") is None, reason="MAVProxy not installed")
def test_mavproxy_attaches_names_the_px4_mode_and_fetches_every_parameter(small, tmp_path) -> None:
    """Started non-interactively on the connection string `planner sim` prints for it, MAVProxy
    finds the vehicle (autopilot and camera), shows its PX4 mode by name, and downloads all of its
    parameters, the same number the vehicle holds."""
    uav = SoftwareUav(small, 1, port=26999, client=("127.0.0.1", 27000), strict=True).start()
    try:
        cmd = [MAVPROXY, "--master", "udpout:127.0.0.1:26999", "--non-interactive", "--state-basedir", str(tmp_path)]
        p = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        lines: list[str] = []
        end = time.monotonic() + 60
        try:
            while time.monotonic() < end:
                line = p.stdout.readline()
                if not line:
                    break
                lines.append(line)
                if line.startswith("Received ") and "parameters" in line:
                    break
        finally:
            p.terminate()
            p.communicate(timeout=20)
        out = "".join(lines)
        assert "Detected vehicle 1:1 " in out and "Detected vehicle 1:100 " in out, out  # autopilot, camera
        assert re.search(r"Mode (LOITER|HOLD|MANUAL|POSCTL|READY)", out), out
        got = re.search(r"Received (\d+) parameters", out)
        assert got and int(got.group(1)) == len(uav.params), out
    finally:
        uav.stop()
