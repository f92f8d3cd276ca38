"""Real autopilot firmware as the simulated world's vehicles: ArduCopter and PX4 SITL processes.

:class:`FirmwareFleet` starts one software-in-the-loop autopilot per UAV of a mission, each at
its launch spot with its own system id and ports, and stands where :class:`sim_bridge.vehicles.vehicle.Fleet`
stands in :class:`sim_bridge.simulator.SimulatedWorld`: the world's telemetry bridge reads each
firmware over MAVLink like any vehicle, the GU/channel simulator serves the users from the
positions the firmware reports (the bridge's telemetry on zenoh), and the coverage truth is the
photos the firmware reports (ArduPilot's CAMERA_FEEDBACK, PX4's CAMERA_IMAGE_CAPTURED), judged
by the project's camera rule. Nothing of the firmware is re-implemented here: it flies its own
physics (ArduCopter's built-in ``quad`` model, PX4's SIH).

Where the binaries are: ``HDWDRL_ARDUPILOT_SITL`` / ``HDWDRL_PX4_SITL`` (or an explicit path)
name the folder holding ``arducopter`` (+ ``copter.parm``) or PX4's ``run.sh`` (+ ``px4``,
``etc/``); docs/AUTOPILOTS.md says how to build them. Every failure to start (no binary, a port
in use, no heartbeat in time) is one :class:`FirmwareError` line, and every instance already
started is stopped (its whole process group), so no firmware outlives a failed start.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import signal
import subprocess
import tempfile
import threading
import time
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from sim_bridge.bus.contract import Capture, Decoder, Keys, Telemetry
from sim_bridge.vehicles.airframe import Capture as Photo
from sim_bridge.vehicles.px4 import port_layout
from sim_bridge.world.geo import Grid, LocalFrame
from sim_bridge.world.mission import LAUNCH_SPACING_M, Mission

log = logging.getLogger(__name__)

ARDUPILOT, PX4 = "ardupilot-sitl", "px4-sitl"
FIRMWARES = (PX4, ARDUPILOT, "mixed")
ENV = {ARDUPILOT: "HDWDRL_ARDUPILOT_SITL", PX4: "HDWDRL_PX4_SITL"}
_EXE = {ARDUPILOT: "arducopter", PX4: "run.sh"}
_BUILD = {
    ARDUPILOT: "build it from ArduPilot 4.6 with `./waf configure --board sitl && ./waf copter`",
    PX4: "build it from PX4 v1.14 with `make px4_sitl_default`",
}
#: Ports, from the fleet's base port P (default 14580, PX4 SITL's API port): PX4 instance j has
#: its API link on P + j, its GCS link from P + 3990 + j to P - 30 + j at the default (PX4's
#: stock 14580, 18570, 14550 + j), from P + 500 + j elsewhere (``px4.port_layout``: every port
#: within 1,000 of the base); ArduCopter instance j has SERIAL0..2 on TCP P + 100 + 10 j
#: + 0, 2, 3 and RC input on UDP P + 105 + 10 j.
ARDUPILOT_OFFSET = 100
#: PX4 SITL lays out at most ten instances' ports without overlap.
PX4_MAX_INSTANCES = 10


class FirmwareError(Exception):
    """A firmware that cannot be started or does not answer: one line for the user."""


def fleet_firmwares(kind: str, n: int) -> list[str]:
    """Each vehicle's firmware: all of one kind, or "mixed" (ArduCopter, PX4, ArduCopter, ...)."""
    if kind == "mixed":
        return [ARDUPILOT if i % 2 == 0 else PX4 for i in range(n)]
    if kind not in ENV:
        raise FirmwareError(f"unknown firmware {kind!r}: choose one of {', '.join(FIRMWARES)}")
    return [kind] * n


def locate(kind: str, path: str | os.PathLike | None = None) -> Path:
    """The folder holding ``kind``'s binary: ``path`` (the folder or the binary itself), else
    the environment variable for it. Missing or not executable: a FirmwareError saying what to set."""
    given = path or os.environ.get(ENV[kind])
    if not given:
        raise FirmwareError(f"{kind}: no firmware given: set {ENV[kind]} (or --sitl) to the folder holding "
                            f"{_EXE[kind]}; {_BUILD[kind]} (docs/AUTOPILOTS.md)")  # fmt: skip
    folder = Path(given).expanduser()
    if folder.is_file():
        folder = folder.parent
    exe = folder / _EXE[kind]
    if not exe.is_file():
        raise FirmwareError(f"{kind}: {exe} not found: set {ENV[kind]} (or --sitl) to the folder holding "
                            f"{_EXE[kind]}; {_BUILD[kind]}")  # fmt: skip
    if not os.access(exe, os.X_OK):
        raise FirmwareError(f"{kind}: {exe} is not executable (chmod +x it)")
    return folder


def layout(kind: str, index: int, base_port: int) -> tuple[str, str, tuple[int, ...]]:
    """Instance ``index`` of ``kind``: the planner's link, the bridge's link, its ports."""
    if kind == ARDUPILOT:
        p = base_port + ARDUPILOT_OFFSET + 10 * index
        # SERIAL0 is the bridge's (the simulation starts once it is connected), SERIAL1 the planner's
        return f"tcp:127.0.0.1:{p + 2}", f"tcp:127.0.0.1:{p}", (p, p + 2, p + 3)
    if index >= PX4_MAX_INSTANCES:
        raise FirmwareError(f"{kind}: at most {PX4_MAX_INSTANCES} instances on one machine")
    api, gcs_remote = base_port + index, base_port - 30 + index
    gcs_local = port_layout(base_port)["base_gcs_port"] + index
    # the API link (PX4's offboard instance) is the planner's; the GCS link sends to the bridge
    return f"udpout:127.0.0.1:{api}", f"udpin:127.0.0.1:{gcs_remote}", (api, gcs_local, gcs_remote)


def instance_numbers(kinds: list[str]) -> list[int]:
    """Each vehicle's instance number among the fleet's vehicles of the same firmware (its ports)."""
    return [kinds[:i].count(k) for i, k in enumerate(kinds)]


def service_urls(kinds: list[str], base_port: int) -> list[str]:
    """Where the planner commands each vehicle of a fleet of ``kinds`` (as FirmwareFleet lays it out)."""
    return [layout(k, j, base_port)[0] for k, j in zip(kinds, instance_numbers(kinds), strict=True)]


def default_speedup(kind: str) -> float:
    """The time warp a firmware flies at unless told: ArduCopter keeps 5x on a busy machine, PX4's
    SIH (and so a mixed fleet) runs in real time only."""
    return 5.0 if kind == ARDUPILOT else 1.0


def available(kind: str) -> bool:
    """Whether ``kind``'s firmware is found by its environment variable (tests skip without)."""
    try:
        locate(kind)
    except FirmwareError:
        return False
    return True


@dataclass(frozen=True)
class VehicleState:
    """What the world needs of a vehicle (as :class:`sim_bridge.vehicles.vehicle.UavState`), from the
    telemetry the firmware reports: local position, height above its home, in the air or not."""

    sysid: int
    x_m: float
    y_m: float
    z_m: float
    agl_m: float
    in_air: bool
    battery_fraction: float


class FirmwareVehicle:
    """One firmware process: its ports, its launch spot, and its last reported state."""

    def __init__(self, kind: str, folder: Path, mission: Mission, index: int, base_port: int, speedup: float,
                 home_offset_m: tuple[float, float], workroot: Path, sysid: int | None = None) -> None:  # fmt: skip
        self.kind = kind
        self.folder = folder
        self.mission = mission
        self.index = index  # the instance number among the fleet's vehicles of this firmware
        self.sysid = index + 1 if sysid is None else sysid
        self.speedup = speedup
        frame = LocalFrame.from_mission(mission)
        lx, ly = mission.launch_xy_m
        self.home = (lx + home_offset_m[0], ly + home_offset_m[1], 0.0)  # local (x east, y north, z)
        lat, lon, alt = frame.to_wgs84(self.home[0], self.home[1], 0.0)
        self.home_wgs84 = (float(lat), float(lon), float(alt))
        self.workdir = workroot / f"{kind}-{self.sysid}"
        self.proc: subprocess.Popen | None = None
        self._out: deque[str] = deque(maxlen=30)  # the firmware's last lines, for an error message
        self._reader: threading.Thread | None = None
        self._frame = frame
        self._lock = threading.Lock()
        self._state = VehicleState(self.sysid, self.home[0], self.home[1], 0.0, 0.0, False, 1.0)
        self._home_acc_m = self._acc_m = 0.0  # GPS accuracy at home and now (position_uncertainty_m)
        self._flown = False
        self.service_url, self.bridge_url, self.ports = layout(kind, index, base_port)

    # -- lifecycle
    def start(self) -> FirmwareVehicle:
        self.workdir.mkdir(parents=True, exist_ok=True)
        cmd, env = self._ardupilot() if self.kind == ARDUPILOT else self._px4()
        try:
            self.proc = subprocess.Popen(cmd, cwd=self.workdir, env=env, stdout=subprocess.PIPE,
                                         stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, text=True,
                                         errors="replace", start_new_session=True)  # fmt: skip
        except OSError as exc:
            raise FirmwareError(f"{self.kind} {self.sysid}: cannot start {cmd[0]}: {exc.strerror or exc}") from None
        self._reader = threading.Thread(target=self._read, name=f"{self.kind} {self.sysid} output", daemon=True)
        self._reader.start()
        return self

    def _read(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        for line in self.proc.stdout:
            self._out.append(line.rstrip())

    def stop(self) -> None:
        """Stop the firmware and everything it started (its process group): SIGTERM, then SIGKILL."""
        p = self.proc
        if p is None:
            return
        if p.poll() is None:
            for sig, wait in ((signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
                try:
                    os.killpg(p.pid, sig)
                except ProcessLookupError:
                    break
                try:
                    p.wait(timeout=wait)
                    break
                except subprocess.TimeoutExpired:
                    continue
        with contextlib.suppress(ProcessLookupError, PermissionError):  # children left by the leader
            os.killpg(p.pid, signal.SIGKILL)
        if self._reader is not None:
            self._reader.join(timeout=2.0)

    def connection_help(self) -> str:
        pid = self.proc.pid if self.proc is not None else "-"
        return f"{self.kind} (pid {pid}): planner {self.service_url}, telemetry bridge {self.bridge_url}"

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def failure(self) -> str:
        """Why the process ended (its exit status and its last line of output)."""
        code = None if self.proc is None else self.proc.poll()
        last = next((line for line in reversed(self._out) if line.strip()), "no output")
        return f"{self.kind} {self.sysid} exited (status {code}): {last}"

    # -- launch
    def _ardupilot(self) -> tuple[list[str], dict[str, str]]:
        """ArduCopter SITL: its stock defaults plus ours (a camera that reports each photo as
        CAMERA_FEEDBACK; the mission's speed allowed), home at the launch spot, own ports."""
        m = self.mission
        params = {
            "CAM1_TYPE": 1,  # a servo-triggered camera: IMAGE_START_CAPTURE -> CAMERA_FEEDBACK
            "WPNAV_SPEED": 100 * m.uav.speed_mps,  # cm/s: the mission's cruise for guided legs
            "WPNAV_ACCEL": 500,  # cm/s^2: the most ArduCopter allows, for slot-long legs
            "LOIT_SPEED": 100 * m.uav.speed_mps,
            "RTL_ALT": 100 * m.uav.altitude_m,  # cm: come home at the mission height, no climb
            "FS_GCS_ENABLE": 0,  # the planner is not a GCS with a heartbeat the firmware must hear
            "ANGLE_MAX": 4500,  # cdeg: SITL's quad tops out at 10 m/s at the default 30 deg
            # the airframe carries the mission's energy budget, at SITL's 12.6 V pack (mAh): the
            # stock 3300 mAh is 150 kJ, and six vehicles coming home in turn ran it flat
            "BATT_CAPACITY": round(m.uav.energy_budget_j / (12.6 * 3.6)),
            "SIM_BATT_CAP_AH": round(m.uav.energy_budget_j / (12.6 * 3600), 2),
        }
        (self.workdir / "hdwdrl.parm").write_text("".join(f"{k} {v:g}\n" for k, v in params.items()))
        lat, lon, alt = self.home_wgs84
        p = self.ports[0]
        cmd = [str(self.folder / "arducopter"), "--model", "quad", "--speedup", f"{self.speedup:g}",
               "--defaults", f"{self.folder / 'copter.parm'},{self.workdir / 'hdwdrl.parm'}",
               "--home", f"{lat:.8f},{lon:.8f},{alt:.2f},0", "--sysid", str(self.sysid),
               "--serial0", f"tcp:{p}:wait", "--serial1", f"tcp:{p + 2}", "--serial2", f"tcp:{p + 3}",
               "--rc-in-port", str(p + 5), "--irlock-port", str(p + 6), "-w"]  # fmt: skip
        return cmd, dict(os.environ)

    def _px4(self) -> tuple[list[str], dict[str, str]]:
        """PX4 SITL with SIH: its ROMFS copied, with our MAVLink ports (one GCS link per vehicle,
        so that fleets on one machine never share a port) and our parameters (the camera
        trigger over MAVLink, the mission's speed allowed), home at the launch spot."""
        etc = self.workdir / "etc"
        if not etc.exists():
            shutil.copytree(self.folder / "etc", etc)
        rc = etc / "init.d-posix"
        api, gcs_local, gcs_remote = self.ports
        (rc / "px4-rc.mavlink").write_text(
            "#!/bin/sh\n# written by sim_bridge.vehicles.firmware: one GCS link and one API link per vehicle\n"
            f"mavlink start -x -u {gcs_local} -o {gcs_remote} -r 4000000 -f\n"
            f"mavlink stream -r 10 -s GLOBAL_POSITION_INT -u {gcs_local}\n"
            f"mavlink stream -r 2 -s EXTENDED_SYS_STATE -u {gcs_local}\n"
            f"mavlink start -x -u {api} -r 4000000 -f -m onboard -o {api - 40}\n"
        )  # fmt: skip
        m = self.mission
        params = {
            "MAV_SYS_ID": self.sysid,
            "TRIG_MODE": 4,  # distance / on command: DO_DIGICAM_CONTROL takes one photo
            "TRIG_INTERFACE": 3,  # MAVLink: each photo is reported as CAMERA_IMAGE_CAPTURED
            "MPC_XY_VEL_MAX": m.uav.speed_mps,
            "MPC_XY_CRUISE": m.uav.speed_mps,
            "MPC_ACC_HOR": 5.0,  # m/s^2 (its maximum by default): slot-long legs
            # SIH's airframe: 1 N/(m/s) of drag on 1 kg tops out at 10 m/s at the 45 deg tilt
            # limit; a quarter of it is an airframe built for the mission's 20 m/s (27 deg there)
            "SIH_KDV": 0.25,
            # SIH's ground elevation (AMSL m): the mission origin's, as ArduCopter's --home, so a
            # mixed fleet shares one ground (SIH's default put PX4 456 m below its ArduCopters)
            "SIH_LOC_H0": self.home_wgs84[2],
            "RTL_RETURN_ALT": m.uav.altitude_m,
            "RTL_DESCEND_ALT": m.uav.altitude_m,
            "NAV_DLL_ACT": 0,
            "COM_RCL_EXCEPT": 4,  # no RC in SITL: offboard/hold legs are not an RC-loss failsafe
        }
        lines = "".join(f"param set {k} {v:g}\n" for k, v in params.items())
        (rc / "px4-rc.params").write_text("#!/bin/sh\n# written by sim_bridge.vehicles.firmware\n" + lines)
        lat, lon, _ = self.home_wgs84
        env = dict(os.environ, PX4_HOME_LAT=str(round(lat * 1e7)), PX4_HOME_LON=str(round(lon * 1e7)))
        return ["bash", str(self.folder / "run.sh"), str(self.workdir), str(self.index)], env

    # -- what it reports
    def report(self, t: Telemetry) -> None:
        """The bridge's telemetry of this vehicle (zenoh's thread: a quick update only)."""
        x, y, z = self._frame.to_local(t.lat, t.lon, t.alt_m)
        in_air = t.landed in ("in_air", "takeoff", "landing") if t.landed != "unknown" else t.rel_alt_m > 1.0
        with self._lock:
            # Its home is where it stood, as it reports it, until it first takes off (its estimate
            # of the spot it was started on, a metre or two off on a GPS, as real vehicles are).
            self._flown = self._flown or bool(in_air)
            if not self._flown:
                self.home = (float(x), float(y), float(z))
                self._home_acc_m = t.h_acc_m or 0.0
            self._acc_m = t.h_acc_m or 0.0
            self._state = VehicleState(self.sysid, float(x), float(y), float(z), float(t.rel_alt_m), bool(in_air),
                                       max(0.0, t.battery_pct) / 100)  # fmt: skip

    def state(self) -> VehicleState:
        with self._lock:
            return self._state

    @property
    def position_uncertainty_m(self) -> float:
        """How far apart two of its position estimates may be for one spot: the GPS's stated
        accuracy when its home was taken plus now (GPS_RAW_INT h_acc; PX4 SIH's is 0.9 m and its
        estimate wanders by about that on the ground). Judging "landed at home" on estimates
        needs this margin; a simulated vehicle's position is exact (0)."""
        with self._lock:
            return self._home_acc_m + self._acc_m


class FirmwareFleet:
    """The firmware processes of a mission's UAVs (system ids 1..N), for :class:`SimulatedWorld`.

    ``kinds[i]`` is vehicle i's firmware (:func:`fleet_firmwares`); ``sitl`` maps a kind to its
    folder (default: :func:`locate` by environment variable). ArduCopter runs ``speedup`` times
    faster than the wall clock; PX4's SIH runs in real time only, so a fleet with PX4 needs
    ``speedup`` 1.
    """

    def __init__(self, mission: Mission, kinds: list[str], *, speedup: float = 1.0,
                 sitl: dict[str, str | os.PathLike | None] | None = None, base_port: int = 14580,
                 launch_spacing_m: float = LAUNCH_SPACING_M) -> None:  # fmt: skip
        from sim_bridge.vehicles.vehicle import launch_spots

        unknown = sorted(set(kinds) - set(ENV))
        if unknown:
            raise FirmwareError(f"unknown firmware {unknown[0]!r}: choose one of {', '.join(sorted(ENV))}")
        if len(kinds) != mission.uav.count:
            raise FirmwareError(f"{len(kinds)} firmwares for {mission.uav.count} UAVs")
        if PX4 in kinds and speedup != 1.0:
            raise FirmwareError(f"PX4 SITL (SIH) runs in real time only: --speedup 1, not {speedup:g}")
        folders = {k: locate(k, (sitl or {}).get(k)) for k in set(kinds)}
        self.mission = mission
        self.grid = Grid.from_mission(mission)
        self._tmp = Path(tempfile.mkdtemp(prefix="hdwdrl-sitl-"))
        spots = launch_spots(len(kinds), launch_spacing_m)
        # system ids follow the mission's UAVs, whichever firmware flies them
        numbers = instance_numbers(kinds)
        self.vehicles = [FirmwareVehicle(k, folders[k], mission, numbers[i], base_port, speedup, spots[i], self._tmp,
                                         sysid=i + 1) for i, k in enumerate(kinds)]  # fmt: skip
        self.photos: list[Photo] = []
        self._decoder = Decoder()
        self._subs: list = []
        self._on_capture = None
        self._lock = threading.Lock()

    # -- lifecycle
    def start(self) -> FirmwareFleet:
        started: list[FirmwareVehicle] = []
        try:
            for v in self.vehicles:
                started.append(v.start())
            time.sleep(0.5)
            for v in started:
                if not v.running:
                    raise FirmwareError(v.failure())
        except BaseException:
            for v in started:
                v.stop()
            raise
        return self

    def stop(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self._subs = []
        for v in self.vehicles:
            v.stop()
        shutil.rmtree(self._tmp, ignore_errors=True)

    def attach(self, session, keys: Keys, on_capture) -> None:
        """Follow the bridge's telemetry and photos on zenoh (the world's session): positions
        for the users and the separation monitor, photos (by the camera rule) for the truth."""
        self._on_capture = on_capture
        self._subs = [session.declare_subscriber(keys.telemetry(), self._telemetry),
                      session.declare_subscriber(keys.capture(), self._capture)]  # fmt: skip

    def unreachable(self, exc: Exception) -> FirmwareError:
        """The bridge could not connect to a vehicle's MAVLink port (``ConnectionFailed``): which
        firmware instance, and what it last said (a process that never opened its port)."""
        v = next((v for v in self.vehicles if v.bridge_url in str(exc)), self.vehicles[0])
        if not v.running:
            return FirmwareError(v.failure())
        return FirmwareError(f"{v.kind} {v.sysid}: no connection on {v.bridge_url} ({exc}; its last output: "
                             f"{next(iter(reversed(v._out)), 'none')})")  # fmt: skip

    def wait_heartbeats(self, alive, timeout_s: float) -> None:
        """Wait until ``alive()`` (the bridge's live system ids) holds every vehicle; a process
        that ends or a vehicle silent past ``timeout_s`` is a FirmwareError."""
        deadline = time.monotonic() + timeout_s
        want = {v.sysid for v in self.vehicles}
        while True:
            for v in self.vehicles:
                if not v.running:
                    raise FirmwareError(v.failure())
            if want <= set(alive()):
                return
            if time.monotonic() > deadline:
                silent = sorted(want - set(alive()))
                v = self.vehicles[silent[0] - 1]
                raise FirmwareError(f"{v.kind} {v.sysid}: no heartbeat on {v.bridge_url} in {timeout_s:g} s "
                                    f"(vehicles {silent} silent; its last output: "
                                    f"{next(iter(reversed(v._out)), 'none')})")  # fmt: skip
            time.sleep(0.1)

    def _telemetry(self, sample) -> None:
        t = self._decoder.decode(bytes(sample.payload.to_bytes()), Telemetry)
        if t is not None and 1 <= t.sysid <= len(self.vehicles):
            self.vehicles[t.sysid - 1].report(t)

    def _capture(self, sample) -> None:
        """A photo the firmware reported (through the bridge): the cells it covers by the rule."""
        c = self._decoder.decode(bytes(sample.payload.to_bytes()), Capture)
        if c is None or not 1 <= c.sysid <= len(self.vehicles):
            return
        x, y, _ = (float(v) for v in self.grid.frame.to_local(c.lat, c.lon, c.alt_m))
        cell = self.grid.cell_of_local(x, y)
        if cell is None:  # off the area: it covers nothing (and has no cell to be filed under)
            return
        agl = c.rel_alt_m if c.rel_alt_m is not None else c.alt_m - self.vehicles[c.sysid - 1].home_wgs84[2]
        cells = self.mission.camera.cells(x, y, float(agl))
        row, col = cell
        photo = Photo(index=c.image_index, sysid=c.sysid, row=row, col=col, lat_deg=c.lat, lon_deg=c.lon,
                      alt_m=c.alt_m, sim_time_s=c.time_s, wall_time=time.time(), cells=cells)  # fmt: skip
        with self._lock:
            self.photos.append(photo)
        if self._on_capture is not None:
            self._on_capture(photo)

    # -- the Fleet protocol the world uses
    def __len__(self) -> int:
        return len(self.vehicles)

    def __iter__(self) -> Iterator[FirmwareVehicle]:
        return iter(self.vehicles)

    def __getitem__(self, index: int) -> FirmwareVehicle:
        return self.vehicles[index]

    @property
    def captures(self) -> list[Photo]:
        with self._lock:
            return list(self.photos)

    @property
    def bridge_urls(self) -> list[str]:
        return [v.bridge_url for v in self.vehicles]
