"""Real firmware that cannot fly: a missing or non-executable binary, one that never heartbeats, a
port in use. Each is one line and exit status 2, and no firmware process outlives the failure.

All but the last run everywhere (a stand-in "firmware" script that never speaks MAVLink); the
port test needs ArduCopter SITL (``HDWDRL_ARDUPILOT_SITL``) and skips without it."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import ROOT, wait_until

from sim_bridge.vehicles.firmware import ENV, FirmwareError, FirmwareFleet, available, locate
from sim_bridge.world.mission import load_mission

BASE, ZPORT = 36580, 36950  # this module's ports (tests/conftest.py OWN_PORTS)
SMALL = str(ROOT / "missions" / "small.toml")


def sim(*args: str, env: dict | None = None, timeout: float = 90) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "planner.cli", "sim", "--mission", SMALL, "--base-port", str(BASE),
           "--zenoh", f"tcp/127.0.0.1:{ZPORT}", "--duration", "5", *args]  # fmt: skip
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout, env=env)


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return Path(f"/proc/{pid}").exists() and "zombie" not in Path(f"/proc/{pid}/status").read_text().lower()


def silent_firmware(folder: Path) -> Path:
    """An executable 'arducopter' that starts, writes its pid and never says a word."""
    folder.mkdir(parents=True, exist_ok=True)
    exe = folder / "arducopter"
    exe.write_text(f"#!/bin/sh\necho $$ >> {folder / 'pids'}\nexec sleep 300\n")
    exe.chmod(0o755)
    (folder / "copter.parm").write_text("")
    return folder


def test_no_firmware_given_says_what_to_set(tmp_path) -> None:
    """`planner demo --firmware ardupilot-sitl` on a machine without it: one line naming the
    environment variable and how to build the firmware, exit status 2."""
    env = {k: v for k, v in os.environ.items() if k not in ENV.values()}
    cmd = [sys.executable, "-m", "planner.cli", "demo", "--mission", "small", "--firmware", "ardupilot-sitl",
           "--base-port", str(BASE), "--zenoh", f"tcp/127.0.0.1:{ZPORT}", "--out", str(tmp_path)]  # fmt: skip
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=90, env=env)
    assert p.returncode == 2, p.stderr[-2000:]
    line = p.stderr.strip().splitlines()[-1]
    assert "HDWDRL_ARDUPILOT_SITL" in line and "waf" in line, p.stderr


def test_missing_or_not_executable_binaries_are_refused(tmp_path) -> None:
    """A --sitl folder without the binary, or with one that cannot run: one line each, exit 2."""
    p = sim("--firmware", "ardupilot-sitl", "--sitl", str(tmp_path / "nowhere"))
    assert p.returncode == 2 and "arducopter not found" in p.stderr, p.stderr
    folder = tmp_path / "fw"
    folder.mkdir()
    (folder / "run.sh").write_text("#!/bin/sh\n")  # not executable
    p = sim("--firmware", "px4-sitl", "--sitl", str(folder))
    assert p.returncode == 2 and "run.sh is not executable" in p.stderr, p.stderr
    with pytest.raises(FirmwareError, match="unknown firmware"):
        FirmwareFleet(load_mission(SMALL), ["betaflight", "px4-sitl"])


def test_px4_is_refused_a_time_warp(tmp_path) -> None:
    """PX4's SIH runs in real time only: asking it for 5x is one line, not a flight at the wrong speed."""
    folder = tmp_path / "px4"
    folder.mkdir()
    (folder / "run.sh").write_text("#!/bin/sh\n")
    (folder / "run.sh").chmod(0o755)
    p = sim("--firmware", "px4-sitl", "--sitl", str(folder), "--speedup", "5")
    assert p.returncode == 2 and "real time only" in p.stderr, p.stderr


def test_a_firmware_that_never_heartbeats_is_stopped(tmp_path) -> None:
    """Two vehicles whose firmware starts but never speaks (nor opens its MAVLink port): within
    the timeouts, one line naming the vehicle and its link, exit 2, and both processes are gone."""
    folder = silent_firmware(tmp_path / "fw")
    t0 = time.monotonic()
    p = sim("--firmware", "ardupilot-sitl", "--sitl", str(folder), "--heartbeat-timeout", "3")
    assert p.returncode == 2, p.stdout + p.stderr
    line = p.stderr.strip().splitlines()[-1]
    # it never opens its port (real SITL opens it at once, then heartbeats): named with its link
    assert line.startswith("planner: error: ardupilot-sitl ") and "on tcp:127.0.0.1:" in line, p.stderr
    assert time.monotonic() - t0 < 60
    pids = [int(x) for x in (folder / "pids").read_text().split()]
    assert len(pids) == 2
    assert wait_until(lambda: not any(alive(pid) for pid in pids), 10.0), pids


def test_locate_takes_the_folder_or_the_binary(tmp_path, monkeypatch) -> None:
    """The path may name the folder or the binary itself, or come from the environment."""
    folder = silent_firmware(tmp_path / "fw")
    assert locate("ardupilot-sitl", folder / "arducopter") == folder
    monkeypatch.setenv(ENV["ardupilot-sitl"], str(folder))
    assert locate("ardupilot-sitl") == folder and available("ardupilot-sitl")
    monkeypatch.delenv(ENV["ardupilot-sitl"])
    assert not available("ardupilot-sitl")


@pytest.mark.skipif(not available("ardupilot-sitl"), reason="no ArduCopter SITL: set HDWDRL_ARDUPILOT_SITL")
def test_a_port_in_use_stops_every_instance() -> None:
    """UAV 2's MAVLink port is taken by another program: ArduCopter says so, the simulator
    passes its line on (exit 2), and UAV 1's firmware, already running, is stopped too."""
    busy = socket.socket()
    busy.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    busy.bind(("0.0.0.0", BASE + 110))  # UAV 2's SERIAL0 (sim_bridge.vehicles.firmware.layout)
    busy.listen(1)
    try:
        p = sim("--firmware", "ardupilot-sitl", "--speedup", "5")
    finally:
        busy.close()
    assert p.returncode == 2, p.stdout + p.stderr
    assert "Address already in use" in p.stderr.strip().splitlines()[-1], p.stderr
    ps = subprocess.run(["pgrep", "-f", f"tcp:{BASE + 100}:wait"], capture_output=True, text=True)
    assert ps.stdout.strip() == "", ps.stdout
