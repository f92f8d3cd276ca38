"""MAVProxy, the ground station many pilots use from a terminal, on simulated PX4 and ArduCopter vehicles."""

from __future__ import annotations

import importlib.util
import math
import re
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from conftest import variant, wait_until

from sim_bridge.vehicles.link import mavlink2 as m2
from sim_bridge.vehicles.px4 import Px4Uav
from sim_bridge.vehicles.vehicle import MavlinkVehicle

# the script next to this interpreter (the project's venv), else one on PATH
_HERE = Path(sys.executable).parent / "mavproxy.py"
MAVPROXY = str(_HERE) if _HERE.exists() else shutil.which("mavproxy.py")


@pytest.mark.skipif(MAVPROXY is None or importlib.util.find_spec("MAVProxy") is None, reason="MAVProxy not installed")
def test_mavproxy_attaches_names_the_px4_mode_and_fetches_every_parameter(small, tmp_path) -> None:
    """Started non-interactively on the connection string `planner sim` prints for it, MAVProxy
    finds the vehicle (autopilot and camera), shows its PX4 mode by name, and downloads all of its
    parameters, the same number the vehicle holds."""
    uav = Px4Uav(small, 1, port=26999, client=("127.0.0.1", 27000), strict=True).start()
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


# ---------------------------------------------------------------------------------- missions


class MavproxySession:
    """MAVProxy driven through its stdin, as a pilot's script would type into its prompt (its
    --non-interactive mode reads no commands); every line it prints is kept, read on a thread
    so that no wait ever blocks past its deadline."""

    def __init__(self, port: int, state_dir: Path) -> None:
        cmd = [MAVPROXY, "--master", f"udpout:127.0.0.1:{port}", "--state-basedir", str(state_dir), "--no-state"]
        self.proc = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
        )
        self.lines: list[str] = []
        self._new = threading.Condition()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            with self._new:
                self.lines.append(line.rstrip("\n"))
                self._new.notify_all()

    def send(self, line: str) -> None:
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()

    def wait_for(self, pattern: str, timeout: float, start: int = 0) -> int:
        """Index of the first line from ``start`` on that matches ``pattern``; fails after ``timeout`` s."""
        rx = re.compile(pattern)
        end = time.monotonic() + timeout
        with self._new:
            while True:
                for k in range(start, len(self.lines)):
                    if rx.search(self.lines[k]):
                        return k
                left = end - time.monotonic()
                if left <= 0:
                    pytest.fail(f"MAVProxy never printed {pattern!r}:\n" + "\n".join(self.lines[-40:]))
                self._new.wait(left)

    def close(self) -> None:
        self.proc.terminate()
        try:
            self.proc.communicate(timeout=20)
        except subprocess.TimeoutExpired:  # pragma: no cover - a hung MAVProxy
            self.proc.kill()
            self.proc.communicate(timeout=5)


#: One line of MAVProxy's `wp list`: command frame lat lon alt p1..p4 cur auto.
_WP_LINE = re.compile(
    r"^(\d+) (\d+) (-?\d+\.\d{10}) (-?\d+\.\d{10}) (-?\d+\.\d+|nan) p1=(\S+) p2=(\S+) p3=(\S+) p4=(\S+) "
    r"cur=(\d) auto=(\d)$"
)


def _waypoint_file(path: Path, uav: MavlinkVehicle, ardupilot: bool) -> int:
    """A QGC WPL 110 file (what `wp load` reads): a take-off, six waypoints, a loiter and RTL; for
    ArduCopter, line 0 is home, as its ground stations write it (a stale one here, 1 km off).
    Returns the number of items."""
    lat0, lon0, alt0 = uav.frame.to_wgs84(*uav.home)
    rows = []
    if ardupilot:
        rows.append((0, 16, 0, 0, 0, 0, lat0 + 0.01, lon0, alt0))  # a stale home, 1 km north
    rows.append((3, 22, 0, 0, 0, 0, 0.0, 0.0, 20.0))
    for k in range(6):
        rows.append((3, 16, 0, 0, 0, 0, lat0 + 0.0003 * (k + 1), lon0 + 0.0002 * (k % 3), 30.0 + k))
    rows.append((3, 19, 5, 0, 0, 0, lat0, lon0 + 0.001, 40.0))  # LOITER_TIME 5 s
    rows.append((2, 20, 0, 0, 0, 0, 0.0, 0.0, 0.0))  # RTL
    text = ["QGC WPL 110"]
    for seq, (frame, cmd, p1, p2, p3, p4, x, y, z) in enumerate(rows):
        text.append(f"{seq}\t0\t{frame}\t{cmd}\t{p1}\t{p2}\t{p3}\t{p4}\t{x:.8f}\t{y:.8f}\t{z:.3f}\t1")
    path.write_text("\n".join(text) + "\n")
    return len(rows)


def _printed(value: str) -> float:
    return math.nan if value == "nan" else float(value)


@pytest.mark.skipif(MAVPROXY is None or importlib.util.find_spec("MAVProxy") is None, reason="MAVProxy not installed")
@pytest.mark.parametrize(("personality", "port"), [("px4", 32160), ("arducopter", 32162)])
def test_mavproxy_uploads_and_lists_the_mission_the_vehicle_holds(tmp_path, personality: str, port: int) -> None:
    """A pilot types `wp load survey.txt` then `wp list` into MAVProxy: the upload goes through
    the vehicle's mission protocol (ArduCopter's asks with MISSION_REQUEST, PX4's with
    MISSION_REQUEST_INT), and the list MAVProxy prints is, line for line, the mission the vehicle
    holds (command, frame, position to 1e-7 degree, altitude, parameters). On ArduCopter its
    first line is the vehicle's home, whatever line 0 of the file said."""
    from sim_bridge.vehicles.ardupilot import ArduCopterUav

    cls = ArduCopterUav if personality == "arducopter" else Px4Uav
    uav = cls(variant("small"), 1, port=port, send_to_client=False, strict=True).start()
    plan = tmp_path / "survey.txt"
    n = _waypoint_file(plan, uav, personality == "arducopter")
    session = MavproxySession(port, tmp_path)
    try:
        session.wait_for(r"Detected vehicle 1:1 ", 30)
        start = len(session.lines)
        session.send(f"wp load {plan}")
        session.wait_for(rf"Sent all {n} waypoints", 30, start)
        assert wait_until(lambda: len(uav.mission_items) == n, 10), session.lines[-20:]
        start = len(session.lines)
        session.send("wp list")
        first = session.wait_for(rf"Requesting {n} waypoints", 30, start)
        last = session.wait_for(_WP_LINE.pattern, 30, first)
        session.wait_for(_WP_LINE.pattern, 30, last + n - 1)
        listed = [m for line in session.lines[first:] if (m := _WP_LINE.match(line))][:n]
    finally:
        session.close()
        held = uav.mission_items
        uav.stop()
    assert len(listed) == n == len(held)
    for m, it in zip(listed, held, strict=True):
        cmd, frame, lat, lon, alt, *params = m.groups()
        assert (int(cmd), int(frame)) == (it.command, it.frame)
        if it.is_nav and it.has_position:
            assert (round(float(lat) * 1e7), round(float(lon) * 1e7)) == (it.x, it.y)
        assert float(alt) == pytest.approx(it.z, abs=1e-5)
        for shown, value in zip(params[:4], (it.param1, it.param2, it.param3, it.param4), strict=True):
            assert (math.isnan(_printed(shown)) and math.isnan(value)) or _printed(shown) == pytest.approx(
                value, abs=0.05
            )
        assert int(params[5]) == it.autocontinue
    if personality == "arducopter":
        lat0, lon0, _ = uav.frame.to_wgs84(*uav.home)
        home = listed[0]
        assert int(home.group(2)) == m2.MAV_FRAME_GLOBAL
        assert (round(float(home.group(3)) * 1e7), round(float(home.group(4)) * 1e7)) == (
            round(lat0 * 1e7), round(lon0 * 1e7),
        )  # fmt: skip


@pytest.mark.skipif(MAVPROXY is None or importlib.util.find_spec("MAVProxy") is None, reason="MAVProxy not installed")
def test_mavproxy_guided_flies_an_arducopter_there_both_ways(tmp_path) -> None:
    """A pilot types `guided LAT LON ALT` into MAVProxy with an ArduCopter hovering in GUIDED:
    the vehicle flies there, whether MAVProxy sends it as DO_REPOSITION (its default) or, with
    `set guided_use_reposition 0`, as ArduPilot's guided mission item (current = 2); the stored
    mission stays empty."""
    from sim_bridge.vehicles.ardupilot import GUIDED, ArduCopterUav

    uav = ArduCopterUav(variant("small"), 1, port=32164, send_to_client=False, strict=True, speedup=20.0).start()
    guided_items: list = []  # which of MAVProxy's two forms reached the mission server
    go_to = uav.mission_server._guided
    uav.mission_server._guided = lambda item: guided_items.append(item) or go_to(item)
    session = MavproxySession(32164, tmp_path)
    try:
        assert uav.command(m2.MAV_CMD_DO_SET_MODE, m2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED) == 0
        assert uav.command(m2.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        assert uav.command(m2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, 20.0) == 0
        assert wait_until(lambda: uav.state().agl_m > 19.5, 30)
        session.wait_for(r"Detected vehicle 1:1 ", 30)
        for setting, north_m in (("1", 60.0), ("0", 120.0)):
            lat, lon, _ = uav.frame.to_wgs84(uav.home[0], uav.home[1] + north_m, 0.0)
            session.send(f"set guided_use_reposition {setting}")
            session.send(f"guided {lat:.7f} {lon:.7f} 40")

            def there(north_m: float = north_m) -> bool:
                s = uav.state()
                off = math.hypot(s.x_m - uav.home[0], s.y_m - uav.home[1] - north_m)
                return off < 1.0 and abs(s.agl_m - 40.0) < 0.5

            assert wait_until(there, 30), (setting, uav.state(), session.lines[-10:])
        assert len(guided_items) == 1  # the DO_REPOSITION did not come as an item, the second did
        assert uav.mission_items == ()
    finally:
        session.close()
        uav.stop()
