"""The whole simulated world in one object: software UAVs, GU/channel simulator, telemetry bridge.

``planner sim`` runs one :class:`SimulatedWorld` in the foreground. The vehicles speak MAVLink
on PX4 SITL's ports; the telemetry bridge reads them over MAVLink like any other vehicle and
republishes on zenoh; the GU/channel simulator closes a slot every ``t_slot / speedup`` wall
seconds, publishing every user's report and the true C(t), R(t). Its first slot begins with
the planner's first plan on zenoh once the fleet is in the air (so that slot 1 is the first
slot flown, as in the model), or ``start_timeout_s`` after take-off when no planner speaks.
Captures reach the GU simulator straight from the vehicles' cameras (coverage truth).

The slot (the planner's handshake, :class:`sim_bridge.bus.contract.Status` ``phase``): after the
simulator closes slot k, the planner decides, its vehicles acknowledge their targets
("commanded"), they fly, each photographs its cell on arrival, and the planner says so
("photographed"); then the simulator closes slot k + 1 at the vehicles' positions. Free-running
(the default), simulated time follows the wall clock throughout (the vehicles hover while the
planner thinks, and spend energy doing so), and a slot closes at the planner's "photographed" but
not before its length (``t_slot / speedup``); for a planner that does not speak the handshake, at
the latest ``slot_timeout_factor`` slot lengths after it began. With
``lockstep=True``, as PX4 SITL with its simulator, simulated time runs only between the
planner's "commanded" and its vehicles' arrival (at least one slot length, longer while a vehicle
is still on its leg): at any time warp and any load, the served mission is the world model's
episode of the same seed. A planner silent for ``lockstep_timeout_s`` (or that says "ended")
releases the lockstep: the vehicles fly on free-running, so nothing stalls for ever. One that
comes back before then (a restarted or resumed service: a new liveliness token) finds the open
slot still open and hears its start again (the users' reports and the status of the last close),
so a planner killed mid-slot loses no slot of the world's.

With ``clock=False`` no slot closes by itself: tests call :meth:`SimulatedWorld.close_slot`
to move in lockstep with their own commands.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import zenoh

from sim_bridge.bus.bridge import TelemetryBridge
from sim_bridge.bus.contract import Decoder, Keys, Status, open_session
from sim_bridge.bus.mavlink import ConnectionFailed
from sim_bridge.vehicles.airframe import Capture
from sim_bridge.vehicles.common import Strict
from sim_bridge.vehicles.fleet import Fleet
from sim_bridge.vehicles.px4 import PX4_SITL_VEHICLE_PORT, port_layout
from sim_bridge.world.gu_sim import GuChannelSim
from sim_bridge.world.mission import AT_HOME_M, Mission

log = logging.getLogger(__name__)
DEFAULT_ZENOH_ENDPOINT = "tcp/127.0.0.1:7447"
#: The separation floor between airborne vehicles: apart by this much horizontally ...
SEPARATION_HORIZONTAL_M = 20.0
#: ... or by this much vertically, at all times.
SEPARATION_VERTICAL_M = 5.0
#: Lockstep: the longest a slot's flight is stretched (simulated seconds past its length) while
#: a vehicle is still on its leg (a first leg that descends from a launch layer needs ~30 s).
LOCKSTEP_MAX_EXTRA_S = 60.0
#: Lockstep: simulated seconds granted at a time while a vehicle is still on its leg.
LOCKSTEP_STEP_S = 0.25
#: Lockstep: the most simulated seconds the vehicles fly before they all wait for each other
#: (and the separation is sampled, all at one simulated time): 20 m at the paper's 20 m/s.
LOCKSTEP_SYNC_S = 1.0


@dataclass
class Separation:
    """The closest two airborne vehicles came over a flight (from positions sampled on the wall
    clock, linear in between, which is exact for the straight legs the vehicles fly)."""

    min_3d_m: float = math.inf
    horizontal_m: float = math.inf  # of the closest pair, at that moment
    vertical_m: float = math.inf
    pair: tuple[int, int] = (0, 0)
    violations: int = 0  # sample intervals in which some pair was inside both limits
    samples: int = 0
    first_breaches: list[str] = field(default_factory=list)  # the first few, for a pilot to look at

    def text(self) -> str:
        if not math.isfinite(self.min_3d_m):
            return "minimum separation: never two vehicles airborne"
        floor = f"{SEPARATION_HORIZONTAL_M:g} m / {SEPARATION_VERTICAL_M:g} m"
        return (f"minimum separation {self.min_3d_m:.1f} m (UAVs {self.pair[0]} and {self.pair[1]}: "
                f"{self.horizontal_m:.1f} m horizontal, {self.vertical_m:.1f} m vertical); "
                f"{self.violations} breaches of {floor}"
                + (f" (first: {self.first_breaches[0]})" if self.first_breaches else ""))  # fmt: skip


class SeparationMonitor:
    """Samples every vehicle's position and keeps the :class:`Separation` of the airborne ones.

    Between two samples the relative motion of each pair is taken as linear. ``paused``: while
    it holds, the sampling thread takes no sample (in lockstep, while the vehicles fly a step,
    each on its own thread: their positions are then of different simulated times)."""

    def __init__(self, fleet: Fleet, period_s: float = 0.005, paused: Callable[[], bool] | None = None) -> None:
        self.fleet = fleet
        self.period_s = period_s
        self.paused = paused
        self.result = Separation()
        self._last: dict[int, tuple[float, float, float]] = {}
        self._lock = threading.Lock()

    def run(self, stop: threading.Event) -> None:
        """Sample until ``stop`` is set (the world runs this on a thread of its own)."""
        while not stop.wait(self.period_s):
            if self.paused is None or not self.paused():
                self.sample()

    def sample(self) -> None:
        with self._lock:
            self._sample()

    def _sample(self) -> None:
        now = {}
        for v in self.fleet:
            s = v.state()
            if s.in_air:
                now[s.sysid] = (s.x_m, s.y_m, s.z_m)
        ids = sorted(now)
        r = self.result
        r.samples += 1
        breach = False
        for i, a in enumerate(ids):
            for b in ids[i + 1 :]:
                p1 = np.subtract(now[a], now[b])
                p0 = np.subtract(self._last[a], self._last[b]) if a in self._last and b in self._last else p1
                d = p1 - p0  # relative motion over the interval, taken as linear
                dd = float(d @ d)
                t = 0.0 if dd == 0 else float(np.clip(-(p0 @ d) / dd, 0.0, 1.0))
                closest = p0 + t * d
                dist = float(np.linalg.norm(closest))
                h, vert = float(np.hypot(closest[0], closest[1])), abs(float(closest[2]))
                if dist < r.min_3d_m:
                    r.min_3d_m, r.horizontal_m, r.vertical_m, r.pair = dist, h, vert, (a, b)
                if h < SEPARATION_HORIZONTAL_M and vert < SEPARATION_VERTICAL_M:
                    breach = True
                    if len(r.first_breaches) < 10:
                        r.first_breaches.append(
                            f"UAVs {a} and {b} {h:.1f} m apart horizontally, {vert:.1f} m vertically at "
                            f"({now[a][0]:.0f}, {now[a][1]:.0f}, {now[a][2]:.0f}) / "
                            f"({now[b][0]:.0f}, {now[b][1]:.0f}, {now[b][2]:.0f})"
                        )
        r.violations += breach
        self._last = now


def fleet_autopilots(kind: str, n: int) -> list[str]:
    """The personality of each of ``n`` vehicles: all "px4", all "ardupilot", or "mixed" (alternating)."""
    if kind == "mixed":
        return ["px4" if i % 2 == 0 else "ardupilot" for i in range(n)]
    if kind not in ("px4", "ardupilot"):
        raise ValueError(f"autopilot must be px4, ardupilot or mixed, got {kind!r}")
    return [kind] * n


class SimulatedWorld:
    """Software fleet, users and channel, and the telemetry bridge, on one mission. Vehicle i's
    API link listens on ``base_port`` + i - 1 and sends first to ``base_client_port`` + i - 1
    (default: ``sim_bridge.vehicles.px4.port_layout``, PX4's 14540 at its base 14580, else the
    base + 700), so every port a world opens moves with its base."""

    def __init__(
        self,
        mission: Mission,
        *,
        speedup: float = 1.0,
        seed: int = 0,
        base_port: int = PX4_SITL_VEHICLE_PORT,
        base_client_port: int | None = None,
        zenoh_listen: tuple[str, ...] = (DEFAULT_ZENOH_ENDPOINT,),
        zenoh_connect: tuple[str, ...] = (),
        zenoh_config: str | None = None,
        drop_rate: float = 0.0,
        clock: bool = True,
        start_timeout_s: float = 60.0,
        prefix: str = "hdw",
        strict: bool | Strict = False,
        ground_alt_m: tuple[float, ...] | None = None,
        launch_spacing_m: float = 0.0,
        autopilot: str = "px4",
        signing_key: bytes | None = None,
        lockstep: bool = False,
        lockstep_timeout_s: float = 30.0,
        slot_timeout_factor: float = 3.0,
        fleet=None,
        heartbeat_timeout_s: float = 60.0,
    ) -> None:
        if not slot_timeout_factor >= 1.0:
            raise ValueError(f"slot_timeout_factor must be at least 1, got {slot_timeout_factor}")
        if fleet is not None and lockstep:
            raise ValueError("real firmware runs on its own clock: no lockstep")
        self.mission = mission
        self.lockstep = lockstep
        self.lockstep_timeout_s = lockstep_timeout_s
        self.slot_timeout_factor = slot_timeout_factor
        self.signing_key = signing_key  # vehicles and the telemetry bridge sign, and refuse unsigned frames
        self.speedup = speedup
        self.keys = Keys(mission.mission.name, prefix)
        self.clock = clock
        self.start_timeout_s = start_timeout_s
        #: ``fleet``: vehicles of another kind (sim_bridge.vehicles.firmware.FirmwareFleet: real autopilots),
        #: else the software ones; the world asks their bridge links, positions and photos alike.
        self.heartbeat_timeout_s = heartbeat_timeout_s
        software = fleet is None
        if software:
            fleet = Fleet(
                mission,
                base_port=base_port,
                base_client_port=port_layout(base_port)["base_client_port"]
                if base_client_port is None
                else base_client_port,
                speedup=speedup,
                drop_rate=drop_rate,
                seed=seed,
                on_capture=self._on_capture,
                strict=strict,
                ground_alt_m=ground_alt_m,
                launch_spacing_m=launch_spacing_m,
                autopilots=fleet_autopilots(autopilot, mission.uav.count),
                signing_key=signing_key,
                **self._instance_ports(strict, base_port),
            )
        self.fleet = fleet
        if Strict.of(strict).autopilot_speed and software:
            # What a user does to a real PX4 for this mission: allow the mission's speed (its
            # default limit, 12 m/s, is below the paper's 20). The cruise stays at PX4's 5 m/s:
            # setting the mission speed is the planner's job.
            for v in self.fleet:
                if "MPC_XY_VEL_MAX" in v.params:  # PX4's; ArduCopter has no such cap
                    v.set_param("MPC_XY_VEL_MAX", max(v.param("MPC_XY_VEL_MAX"), mission.uav.speed_mps))
        self._zenoh = (zenoh_listen, zenoh_connect, zenoh_config)
        self.seed = seed
        self.session = None
        self.gu: GuChannelSim | None = None
        self.bridge: TelemetryBridge | None = None
        self._stop = threading.Event()
        self._clock_thread: threading.Thread | None = None
        self._pending_captures: list[Capture] = []
        self._cap_lock = threading.Lock()
        self.slots_closed = 0
        self.clock_started = threading.Event()
        self.first_plan = threading.Event()
        self._plan_sub = None
        self._status_sub = None
        self._token_sub = None
        self._said: dict[str, int] = {"commanded": -1, "photographed": -1, "ended": -1}  # planner: phase -> slot
        self._tokens: list[tuple[str, bool]] = []  # planner liveliness tokens heard: (key, alive)
        self.planners: set[str] = set()  # the planners' tokens alive now
        self._new_planner = False  # a planner appeared since the last slot closed (a restart, a resume)
        self._heard: list[bytes] = []  # planner statuses as received (decoded on the clock thread)
        self._heard_lock = threading.Lock()
        self._heard_event = threading.Event()
        self._decoder = Decoder()
        self.planner_seen = 0.0  # monotonic time of the planner's last status
        #: Fidelity counters: slots whose flight lockstep stretched for a vehicle still on its leg
        #: (and by how much, simulated s), slots closed on the time-up instead of the planner's word.
        self.stretched_slots = 0
        self.stretched_s = 0.0
        self.timed_out_slots = 0
        self.lockstep_released = ""  # why the lockstep ended early ("" while it holds or never did)
        self.monitor = SeparationMonitor(
            self.fleet, paused=lambda: any(getattr(v, "time_left", 0.0) > 1e-9 for v in self.fleet)
        )
        self._monitor_thread: threading.Thread | None = None

    @staticmethod
    def _instance_ports(strict: bool | Strict, base_port: int) -> dict[str, int]:
        """Strict vehicles have PX4 SITL's three MAVLink instances (``port_layout``: PX4's own
        ports at its base 14580, elsewhere within 1,000 of the base): one client each, so each
        user gets its own."""
        if not Strict.of(strict).one_client_per_port:
            return {}
        layout = port_layout(base_port)
        keys = ("base_gcs_port", "gcs_client_port", "base_onboard_port", "base_onboard_client_port")
        return {k: layout[k] for k in keys}

    @property
    def bridge_urls(self) -> list[str]:
        """Where the telemetry bridge talks to each vehicle: its onboard link when it has one (a
        strict vehicle answers one client per port, and the API port is the planner's); the
        firmware's own (its GCS link or second serial port)."""
        if hasattr(self.fleet, "bridge_urls"):
            return self.fleet.bridge_urls
        ports = [v.instances[-1][0][1] if len(v.instances) > 2 else v.port for v in self.fleet]
        return [f"udpout:127.0.0.1:{port}" for port in ports]

    # -- lifecycle
    def start(self) -> SimulatedWorld:
        listen, connect, cfg = self._zenoh
        self.session = open_session(listen=listen, connect=connect, config_file=cfg)
        try:
            self.gu = GuChannelSim(self.mission, self.positions, seed=self.seed, session=self.session, keys=self.keys)
            # Setting an Event is all this callback does (never block in a zenoh callback).
            first = self.first_plan.set  # any plan of a vehicle (not the handshake) starts the clock
            self._plan_sub = self.session.declare_subscriber(
                self.keys.plan(), lambda sample: first() if str(sample.key_expr) != self.keys.handshake else None
            )
            self._status_sub = self.session.declare_subscriber(self.keys.handshake, self._on_status)
            self._token_sub = self.session.liveliness().declare_subscriber(
                self.keys.alive_planner(), self._on_token, history=True
            )
            if hasattr(self.fleet, "attach"):  # real firmware: positions and photos as the bridge reports them
                self.fleet.attach(self.session, self.keys, self._on_capture)
            self.fleet.start()
            self._monitor_thread = threading.Thread(target=self.monitor.run, args=(self._stop,), daemon=True)
            self._monitor_thread.start()
            try:
                self.bridge = TelemetryBridge(self.session, self.keys, self.bridge_urls,
                                              signing_key=self.signing_key).start()  # fmt: skip
            except ConnectionFailed as exc:
                raise (self.fleet.unreachable(exc) if hasattr(self.fleet, "unreachable") else exc) from None
            if hasattr(self.fleet, "wait_heartbeats"):
                self.fleet.wait_heartbeats(self.bridge.alive, self.heartbeat_timeout_s)
            if self.clock:
                self._clock_thread = threading.Thread(target=self._run_clock, name="slot clock", daemon=True)
                self._clock_thread.start()
        except BaseException:
            self.stop()
            raise
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._clock_thread is not None:
            self._clock_thread.join(timeout=5.0)
        if self._monitor_thread is not None:
            self._monitor_thread.join(timeout=5.0)
        if self.bridge is not None:
            self.bridge.stop()
        for sub in (self._plan_sub, self._status_sub, self._token_sub):
            if sub is not None:
                sub.undeclare()
        self._plan_sub = self._status_sub = self._token_sub = None
        self.fleet.stop()
        if self.gu is not None:
            self.gu.close()
        if self.session is not None:
            self.session.close()
            self.session = None

    def __enter__(self) -> SimulatedWorld:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def separation(self) -> Separation:
        return self.monitor.result

    # -- the world's view of the vehicles
    def _on_capture(self, cap: Capture) -> None:
        # Called on a vehicle thread under its lock: only queue, the slot clock applies it.
        if not cap.covers:  # off the centre or the height: the camera model says no cell
            return
        with self._cap_lock:
            self._pending_captures.append(cap)

    def positions(self) -> tuple[np.ndarray, np.ndarray]:
        h = self.mission.uav.altitude_m
        states = [v.state() for v in self.fleet]
        xyz = np.array([(s.x_m, s.y_m, s.agl_m) for s in states])  # users are on each vehicle's ground
        airborne = np.array([s.in_air and s.agl_m >= 0.9 * h for s in states])
        return xyz, airborne

    def close_slot(self) -> dict:
        """Apply the captures since the last slot, then close the slot at the vehicles' cells."""
        with self._cap_lock:
            caps, self._pending_captures = self._pending_captures, []
        L = self.mission.area.cell_m
        for c in caps:
            for row, col in c.cells:  # the camera rule's cells, from where the photo was taken
                self.gu.capture((col + 0.5) * L, (row + 0.5) * L)
        self.slots_closed += 1
        return self.gu.step_slot()

    def _on_status(self, sample) -> None:
        """A status on the mission's key (zenoh's thread): kept for the clock, nothing more."""
        payload = bytes(sample.payload.to_bytes())
        with self._heard_lock:
            if len(self._heard) < 1000:  # bounded: a flood cannot grow it (the clock drains it)
                self._heard.append(payload)
        self._heard_event.set()

    def _on_token(self, sample) -> None:
        """A planner's liveliness token came or went (zenoh's thread): kept for the clock."""
        with self._heard_lock:
            if len(self._tokens) < 1000:
                self._tokens.append((str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))
        self._heard_event.set()

    def _listen(self) -> None:
        """Apply the planner's statuses and tokens heard so far (clock thread). A planner that
        appears while another was answering the handshake (a restarted or resumed service) gets
        the slot closed at once, so that it hears a status to start from; one that is gone is
        no longer waited for."""
        with self._heard_lock:
            heard, self._heard = self._heard, []
            tokens, self._tokens = self._tokens, []
        for key, alive in tokens:
            if alive and key not in self.planners:
                self.planners.add(key)
                self._new_planner = self._said["commanded"] >= 0
            elif not alive:
                self.planners.discard(key)
        for payload in heard:
            st = self._decoder.decode(payload, Status)
            if st is None or st.source != "planner":
                continue
            self.planner_seen = time.monotonic()
            if st.phase:
                self._said[st.phase] = max(self._said[st.phase], st.slot)

    def _await(self, pred, deadline: float | None) -> bool:
        """Wait (clock thread) until ``pred()`` holds, the deadline passes or the world stops."""
        while not self._stop.is_set():
            self._listen()
            if pred():
                return True
            if deadline is not None and time.monotonic() >= deadline:
                return False
            self._heard_event.wait(0.001)
            self._heard_event.clear()
        return False

    def _said_at_least(self, phase: str, slot: int) -> bool:
        return self._said[phase] >= slot

    @property
    def in_lockstep(self) -> bool:
        return self.lockstep and not self.lockstep_released

    def _release_lockstep(self, why: str) -> None:
        if self.in_lockstep:
            self.lockstep_released = why
            log.warning("lockstep released: %s; simulated time follows the wall clock", why)
        for v in self.fleet:
            v.run_free()

    def _planner_wait(self, phase: str, slot: int) -> bool:
        """Lockstep: wait for the planner's ``phase`` of ``slot``; False when the lockstep ended."""
        ok = self._await(lambda: self._said_at_least(phase, slot) or self._said["ended"] >= 0 or self._new_planner,
                         time.monotonic() + self.lockstep_timeout_s)  # fmt: skip
        if self._stop.is_set() or self._new_planner:
            return False
        if self._said["ended"] >= 0:
            self._release_lockstep("the planner ended the mission")
            return False
        if not ok:
            self._release_lockstep(
                f"no '{phase}' from the planner for slot {slot + 1} in {self.lockstep_timeout_s:g} s"
            )
            return False
        return True

    def _fly(self, seconds: float) -> None:
        """Lockstep: grant every vehicle ``seconds`` of simulated time and wait until it is flown,
        LOCKSTEP_SYNC_S at a time for all together. Each vehicle flies its grant on a thread of
        its own, so on a loaded machine one may have flown a whole slot while another has not
        begun: a snapshot then puts side by side positions of different simulated times (a
        breach of the separation floor the world never had). So in lockstep the separation is
        sampled at the end of each step, when every vehicle is at the same simulated time, and
        not while a step is being flown (``SeparationMonitor.paused``)."""
        left = seconds
        while left > 1e-9 and not self._stop.is_set():
            step = min(LOCKSTEP_SYNC_S, left)
            for v in self.fleet:
                v.grant(step)
            self._await(lambda: all(v.time_left <= 1e-9 or not v.running for v in self.fleet), None)
            self.monitor.sample()
            left -= step

    def _fly_slot(self) -> None:
        """Lockstep: one slot's flight, stretched while a vehicle is still on its leg."""
        self._fly(self.mission.slot.total_s)
        extra = 0.0
        while any(v.on_leg for v in self.fleet) and extra < LOCKSTEP_MAX_EXTRA_S and not self._stop.is_set():
            self._fly(LOCKSTEP_STEP_S)
            extra += LOCKSTEP_STEP_S
        if extra:
            self.stretched_slots += 1
            self.stretched_s += extra

    def _run_clock(self) -> None:
        """Start with the first plan once the fleet is up (or a timeout after take-off), then run
        the slots: in lockstep, or free-running on the planner's word (see the module docstring)."""
        up_since = None
        told = 0.0
        while not self._stop.is_set():
            if time.monotonic() - told >= 0.25:  # the users' start, for the planner's first decision
                self.gu.publish_start()
                told = time.monotonic()
            _, airborne = self.positions()
            if airborne.any() and up_since is None:
                up_since = time.monotonic()
            if airborne.all() and self.first_plan.is_set():
                break
            if up_since is not None and time.monotonic() - up_since > self.start_timeout_s:
                break
            time.sleep(0.002)
        if self._stop.is_set():
            return
        if self.lockstep:
            for v in self.fleet:
                v.hold()
        self.clock_started.set()
        period = self.mission.slot.total_s / self.speedup
        begun = time.monotonic()
        flown = -1  # the last slot whose flight was granted (lockstep): never flown twice
        while not self._stop.is_set() and not self.gu.done:
            k = self.slots_closed
            if self.in_lockstep and self._new_planner:
                # A planner came back (a restart, a resume): in lockstep nothing moved while it was
                # gone, so the open slot stays open. It hears the slot's start again and finishes
                # the slot (deciding it, or re-sending what it had decided and photographing).
                self._new_planner = False
                self.gu.republish()
                log.info("slot %d: a planner came back; the slot stays open for it", k + 1)
            if self.in_lockstep and self._planner_wait("commanded", k):
                if flown < k:
                    self._fly_slot()
                    flown = k
                if self._planner_wait("photographed", k):
                    self.close_slot()
                    begun = time.monotonic()
                    continue
            if self._stop.is_set():
                break
            if self.in_lockstep and self._new_planner:
                continue  # the slot stays open (above)
            if self._new_planner:  # free-running: the slot closes now, with what was flown of it
                self._new_planner = False
                self.close_slot()
                begun = time.monotonic()
                continue

            # Free-running: the planner's word, not before the slot's length. A planner that speaks
            # the handshake keeps the slot open until it says "photographed" (it knows its legs'
            # time-up; silent for lockstep_timeout_s, it no longer does); one that never said
            # "commanded" gets the slot closed without it after slot_timeout_factor slot lengths.
            def closes(k: int = k, b: float = begun) -> bool:
                return self._said_at_least("photographed", k) and time.monotonic() >= b + period

            engaged = self._said["commanded"] >= 0 and self._said["ended"] < 0 and bool(self.planners)

            def commanded(k: int = k, engaged: bool = engaged) -> bool:
                gone = engaged and not self.planners  # the planner died: no "commanded" is coming
                return (self._said_at_least("commanded", k) or closes() or self._new_planner
                        or self._said["ended"] >= 0 or gone)  # fmt: skip

            ok = self._await(
                commanded, begun + (self.lockstep_timeout_s if engaged else self.slot_timeout_factor * period)
            )
            if ok and engaged and not self.planners and not closes() and not self._new_planner:
                # the planner died before commanding the slot: the world's blind clock, as for a
                # client without the handshake, until a planner comes back (it closes the slot)
                self._await(lambda: self._new_planner, begun + self.slot_timeout_factor * period)
                ok = False
            elif ok and not closes() and not self._new_planner and self._said["ended"] < 0:
                ok = self._await(lambda: closes() or self._new_planner or not self.planners,
                                 time.monotonic() + self.lockstep_timeout_s)  # fmt: skip
            elif self._said["ended"] >= 0:  # the planner is done: the world's own clock, one slot a length
                self._await(lambda b=begun: time.monotonic() >= b + period, None)
            if self._new_planner:
                continue  # closed at the top
            if self._stop.is_set():
                break
            if not ok and self._said["ended"] < 0:  # after the mission there is no planner to wait for
                self.timed_out_slots += 1
                log.info("slot %d closed on the time-up, without the planner's word", k + 1)
            self.close_slot()
            begun = time.monotonic()

    def fidelity_text(self) -> str:
        """How the slots were closed: what a user reads to know the flight was the model's."""
        mode = "lockstep" if self.lockstep else "free-running"
        text = f"slots: {self.slots_closed} closed ({mode})"
        if self.lockstep:
            text += f", {self.stretched_slots} stretched for a vehicle still on its leg (+{self.stretched_s:.1f} s)"
        text += f", {self.timed_out_slots} closed on the time-up"
        if self.lockstep_released:
            text += f"; lockstep released: {self.lockstep_released}"
        return text

    def landing_text(self) -> str:
        """Where the fleet ended: how many vehicles are on the ground at their homes (within
        AT_HOME_M, plus the GPS accuracy of a vehicle whose positions are GPS estimates: real
        firmware), and the least battery left: what a crew checks when the mission is over."""
        states = [(s, math.dist((s.x_m, s.y_m), v.home[:2]), AT_HOME_M + getattr(v, "position_uncertainty_m", 0.0))
                  for v in self.fleet for s in [v.state()]]  # fmt: skip
        away = [f"{s.sysid} " + ("in the air" if s.in_air else f"{d:.1f} m from home (more than {tol:.1f} m)")
                for s, d, tol in states if s.in_air or d > tol]  # fmt: skip
        least = min(s.battery_fraction for s, _, _ in states) if states else 1.0
        return (f"landed at home: {len(states) - len(away)} of {len(states)} vehicles"
                + (f" (not: {', '.join(away)})" if away else "")
                + f"; least battery left {100 * least:.0f} %")  # fmt: skip

    def status_line(self) -> str:
        _, airborne = self.positions()
        w = self.gu.world
        return (
            f"slot {int(w.state.t[0]):3d}  C {w.state.coverage[0]:.3f}  R {max(0.0, w.state.comm_ratio[0]):.3f}  "
            f"airborne {int(airborne.sum())}/{len(airborne)}  captures {len(self.fleet.captures)}  "
            f"bridge {len(self.bridge.alive())} alive, {self.bridge.published} msgs"
            + ("  (waiting for take-off)" if self.clock and not self.clock_started.is_set() else "")
            + ("  (world finished)" if self.gu.done else "")
        )
