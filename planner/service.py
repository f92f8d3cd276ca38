"""``planner serve``: the mission loop, stage by stage.

intake (zenoh) -> state -> observation -> policy -> action -> waypoint -> MAVLink, once per
slot. The loop owns all state; zenoh callbacks only queue (``planner.intake``), command links
send on their own threads (``planner.mavlink_out``), and each slot is persisted in one
SQLite transaction (``planner.store``) so a restarted planner resumes where it stopped.

The slot, as the paper has it (flight, decision, photo, communication), and as real vehicles fly
it: the planner decides, sends each UAV its target and waits until the vehicles have acknowledged
them (a vehicle that never answers is declared lost and flown around), says so on zenoh
(``Status.phase = "commanded"``), then watches the telemetry and photographs each cell when its
vehicle is over it at the mission height (IMAGE_START_CAPTURE; the camera rule of
``sim_bridge.world.camera`` decides what the photo covers), and says "photographed" once every moved
vehicle has arrived and shot, or its time is up (late legs and missed photos are counted). With
``sync="sim"`` the next decision follows the simulator's status that closes the slot (a lockstep
simulator runs simulated time only between the two words, so the served mission is the model's
episode); with ``sync="timer"`` (real vehicles, no simulator) the next slot begins when the
fleet has photographed, but not before the slot's length ``t_slot / speedup``.

One file of about 900 lines, on purpose: the phases of a slot (decide, command, fly, photograph,
close) are one state machine over one slot's state (its legs, the photos pending evidence, the
handshake with the simulator), and cutting it between modules would make every phase read the
others' private fields. What stands apart does: the launch and the homecoming
(``planner.airspace``), the options and the summary (``planner.options``).
"""

from __future__ import annotations

import logging
import math
import resource
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh

from planner.airspace import rules as airspace
from planner.airspace.homecoming import FleetReturn, Homecoming
from planner.airspace.launch import LaunchSequence
from planner.decide import Decider, Decision
from planner.errors import ServiceError
from planner.intake import Intake
from planner.mavlink_out import VehicleLink, mav
from planner.options import ServiceOptions, Summary
from planner.state import MissionState
from planner.store import Store
from planner.web import snapshot
from policies.learner.policy import PolicyMixin
from policies.planners.protocol import Planner, StallGuard
from policies.registry import guarded
from sim_bridge.bus.contract import Capture, Keys, Plan, Status, encode
from sim_bridge.bus.mavlink import ConnectionFailed
from sim_bridge.world.mission import Mission

log = logging.getLogger("planner")
#: A vehicle is at its target (and may photograph) within this much horizontally ...
ARRIVAL_M = 1.5
#: ... and vertically (for a photo, also where the camera rule counts it).
ARRIVAL_ALT_M = 1.5
#: Planning the slot's time-up: the descent rate assumed for a leg that changes height (m/s;
#: PX4's MPC_Z_VEL_MAX_DN and ArduCopter's WPNAV_SPEED_DN default to 1.5).
LEG_DESCENT_MPS = 1.0
#: Free-running, a leg's time-up allows this much (simulated s) beyond its flight time: a real
#: multicopter accelerates, brakes and settles (PX4 v1.14 SIH: a 100 m leg planned at 20 m/s,
#: 5 s, takes about 11 s; ArduCopter 4.6 about 12 s at its WPNAV_ACCEL limit).
LEG_SETTLE_S = 10.0
#: A photo's CAMERA_IMAGE_CAPTURED is waited for this long (wall s) after the camera's ACK.
PHOTO_WAIT_S = 1.0
#: A pilot's (or a failsafe's) mode undone by a target sent within this long (wall s) before the
#: switch was heard is put back (``_check_modes``): the target was on its way as they switched.
MODE_UNDONE_S = 1.0
#: Between slots (and before the first, and on the way home) the live view is redrawn this often (wall s).
WEB_PERIOD_S = 0.5
#: How long a photo heard only on zenoh waits for its vehicle's own report or its telemetry
#: (wall seconds), and how many may wait at once.
CAPTURE_CONFIRM_S = 3.0
MAX_PENDING_CAPTURES = 1024
#: How long after its links start the service waits for every vehicle's HEARTBEAT on its own
SPEED_CHECK_SLOT = 10  # by then every vehicle has flown several legs at full speed
#: Arming refusals that mean "not yet" (pre-arm checks failing while the estimator converges):


@dataclass
class _Leg:
    """One vehicle's flight of this slot: where to (local x, y, AMSL), whether a photo is due
    there, and how it went."""

    sysid: int
    x: float
    y: float
    alt_amsl: float
    photo: bool
    seq: int
    cell: tuple[int, int]
    flight_s: float  # simulated seconds the leg needs (horizontal at cruise, vertical at LEG_DESCENT_MPS)
    arrived: bool = False
    shot: threading.Event | None = None  # the capture command's completion
    photos_before: int = 0
    shot_at: float = 0.0  # monotonic time of the camera's answer
    asked: int = 0  # the way (mavlink_out.CAPTURE_WAYS) the photo was asked for ...
    retried: int = 0  # ... and how often it was asked again, the next way, after a refusal
    done: bool = False


class PlannerService(LaunchSequence, Homecoming):
    def __init__(
        self,
        mission: Mission,
        planner: Planner | PolicyMixin,
        session,
        vehicles: dict[int, str],
        store: Store,
        options: ServiceOptions | None = None,
        keys: Keys | None = None,
        stop: threading.Event | None = None,
    ) -> None:
        self.mission = mission
        self.opt = options or ServiceOptions()
        self.keys = keys or Keys(mission.mission.name)
        self.session = session
        self.state = MissionState(mission, list(vehicles))
        # Any planner (a trained agent flies greedily), behind the stall guard unless told not to.
        self.decider = Decider(mission, guarded(planner, mission, self.opt.fallback))
        self._guard = self.decider.planner if isinstance(self.decider.planner, StallGuard) else None
        self._stalled = False
        self.store = store
        d = self.opt.tlog_dir
        logs = {s: Path(d) / f"{mission.mission.name}-uav{s}.tlog" if d else None for s in vehicles}
        link = dict(speed_mps=mission.uav.speed_mps, tlog_append=self.opt.tlog_append, signing_key=self.opt.signing_key)
        self.links = {s: VehicleLink(conn, s, tlog=logs[s], **link) for s, conn in vehicles.items()}
        self.intake = Intake(session, self.keys, sysids=list(vehicles), users=mission.users.count)
        self.stop_event = stop or threading.Event()
        self.web = None  # a planner.web.LiveView to publish each slot to (serve/demo --web)
        self.phase = "pre-flight"  # planner.web.PHASES: what the live view says the mission is doing
        self._web_shown = 0.0  # monotonic time of the live view's last snapshot between slots
        self._decision: Decision | None = None  # the last slot's decision (the live view's targets)
        self.rtl: set[int] = set()
        self.sim_status: Status | None = None
        self.completion_slot = -1
        self.at_completion = (math.nan, math.nan)
        self.latencies: list[float] = []
        self._logged: set[str] = set()
        self._plan_pubs: dict[int, object] = {}
        self._status_pub = self._handshake_pub = None
        self.last_slot = -1
        self.tracks: dict[int, list[tuple[float, float]]] = {s: [] for s in vehicles}  # commanded cell centres
        self.flight_amsl: dict[int, float] = {}  # per vehicle: its home altitude + the mission's height
        self.points: dict[int, tuple[float, float]] = {}  # last target per vehicle (local x, y)
        self._legs: dict[int, _Leg] = {}  # this slot's legs, per vehicle sent somewhere
        self.history: list[list[float]] = []  # [slot, C, R] by this service's count, per slot closed
        self.truth: dict[int, tuple[float, float]] = {}  # slot -> (C, R) the simulator reported
        self.late_legs = 0
        self.missed_photos = 0
        self.missed_slots = 0  # closed by the simulator while this service was not running
        self._extra_m: dict[int, float] = {}  # ... and its height above the mission height (m)
        self.home_xy: dict[int, tuple[float, float]] = {}  # per vehicle: where it lands (local x, y)
        self.fence_xy: list[tuple[float, float]] = []  # the geofence uploaded before take-off (local x, y)
        self._homecoming: FleetReturn | None = None  # the end of the mission, while the fleet comes home
        self._none_reachable_since: float | None = None
        self._token = self._rival_sub = None  # the planner's liveliness token, and its watch on rivals
        self._links_started = 0.0  # monotonic time the MAVLink links were started (_check_signing)
        #: (sysid, image index) -> (photo, arrival): heard on zenoh, not yet counted (_settle_captures)
        self._bus_captures: dict[tuple[int, int], tuple[Capture, float]] = {}
        self._disputed: set = set()  # claimed completion slots (and unconfirmed ones) already logged
        self._launched = False  # preflight is over: a vehicle out of its flown modes was switched by someone
        self._flown_mode: dict[int, str] = {}  # per vehicle: the last mission mode it was seen in

    # ------------------------------------------------------------------ helpers
    def _once(self, kind: str, text: str) -> None:
        if kind not in self._logged:
            self._logged.add(kind)
            log.warning(text)

    def _pump(self) -> None:
        """Apply everything queued by the intake to the state (in this thread)."""
        st = self.state
        self._take_photos()
        for kind, msg in self.intake.drain():
            try:
                self._apply(kind, msg)
            except Exception as exc:  # a message that validated but still cannot be used: count, carry on
                self.intake.decoder.errors["unusable"] += 1
                self._once("unusable", f"refusing an input ({kind}): {exc.__class__.__name__}: {exc}")
        self._settle_captures()  # after the telemetry that may corroborate them
        for kind, n in list(self.intake.decoder.errors.items()) + list(st.refused.items()):
            if n and kind not in ("completion_disputed", "completion_unconfirmed"):  # these have their own lines
                self._once(kind, f"refusing inputs ({kind}): {self.intake.decoder.first.get(kind, kind)}")
        for kind, n in list(self.intake.dropped.items()):
            if n:
                self._once(f"dropped_{kind}", f"dropping zenoh inputs ({kind}): a flood, or ids outside the mission")
        for s in st.mark_stale(self.opt.telemetry_timeout_s):
            log.warning("vehicle %d: link lost (no telemetry for %.1f s): planning around it", s,
                        self.opt.telemetry_timeout_s)  # fmt: skip
            self.store.event("link_lost", str(s))
        for s in st.reinstated:
            log.warning("vehicle %d: telemetry is back: reinstated", s)
            self.store.event("link_back", str(s))
        st.reinstated.clear()
        now = time.monotonic()
        for s, u in st.uavs.items():
            if u.link_lost and s not in self.rtl and now - u.link_lost_since > self.opt.vehicle_giveup_s:
                self._send_home([s], f"given up after {self.opt.vehicle_giveup_s:.0f} s without telemetry")
        reachable = any(u.reachable for u in st.uavs.values())
        self._none_reachable_since = None if reachable else (self._none_reachable_since or now)
        self._check_modes()
        if self.web is not None and now - self._web_shown >= WEB_PERIOD_S:
            self._show()

    def _show(self) -> None:
        """The live view's picture now (this thread owns the state; the HTTP threads read copies)."""
        self._web_shown = time.monotonic()
        closed = int(self.history[-1][0]) if self.history else -1  # the completing slot is closed, not flown
        self.web.publish(snapshot(self, max(self.last_slot, closed), self._decision))

    def _settle_captures(self, final: bool = False) -> None:
        """Photos heard only on zenoh (the bridge's copies, or anyone's on the open default):
        one the vehicle also reported on its own MAVLink link has counted already; from a
        vehicle whose link reports its photos, one it never reported within
        ``CAPTURE_CONFIRM_S`` is refused (``capture_unreported``); from a vehicle whose link
        reports none, one counts only where its telemetry track corroborates it
        (``MissionState.corroborated``), else it is refused (``capture_uncorroborated``).
        ``final``: the mission is over, whatever still waits was never confirmed."""
        st, now = self.state, math.inf if final else time.monotonic()
        for key, (cap, arrived) in list(self._bus_captures.items()):
            if key in st.captures_seen:
                del self._bus_captures[key]
                continue
            reports = self.links[cap.sysid].photos_heard > 0
            if not reports and st.corroborated(cap):
                st.apply_capture(cap)
                del self._bus_captures[key]
            elif now - arrived > CAPTURE_CONFIRM_S:
                st.refused["capture_unreported" if reports else "capture_uncorroborated"] += 1
                del self._bus_captures[key]
        if len(self._bus_captures) > MAX_PENDING_CAPTURES:  # a flood of fresh image numbers
            for key in list(self._bus_captures)[: len(self._bus_captures) - MAX_PENDING_CAPTURES]:
                del self._bus_captures[key]
                st.refused["capture_dropped"] += 1

    def _take_photos(self) -> None:
        """The photos each vehicle reported on its command link, into the state (the bridge's
        copies on zenoh carry the same image numbers: a photo counts once)."""
        for s, link in self.links.items():
            for index, lat, lon, alt, rel in link.take_photos():
                try:
                    cap = Capture(sysid=s, image_index=max(index, 0), lat=lat, lon=lon, alt_m=alt, time_s=time.time(),
                                  rel_alt_m=rel)  # fmt: skip
                except ValueError:  # an unknown position: counted as the intake counts bad input
                    self.intake.decoder.errors["invalid"] += 1
                    continue
                self.state.apply_capture(cap)

    def _vehicle_mode(self, sysid: int) -> str:
        """The vehicle's mode: from its own HEARTBEAT on the command link while that is fresh,
        else from the bridge's telemetry (the same HEARTBEAT, relayed)."""
        link = self.links[sysid]
        if link.mode != "unknown" and time.monotonic() - link.mode_seen < self.opt.telemetry_timeout_s:
            return link.mode
        return self.state.uavs[sysid].mode

    def _check_modes(self) -> None:
        """A vehicle in the air that leaves the modes the service flies it in (HEARTBEAT custom_mode:
        a pilot took it to Position or Loiter, a failsafe to Hold, Return or Land) is no longer
        commanded: one line, its cell keeps blocking while it flies, the others go on. The service
        never switches it back (that would fight the pilot).

        Every change of mode its link heard counts, not only the last: a target already on its
        way when the pilot switched (PX4 takes a DO_REPOSITION in Position as "go there and
        Hold") turns the vehicle back into a mode the service flies within a second. Then the
        service's own target undid the pilot's choice, and it puts the pilot's mode back."""
        changes = {s: link.mode_changes() for s, link in self.links.items()}
        if not self._launched:
            return
        for s, u in self.state.uavs.items():
            if u.released or s in self.rtl or not u.reachable or not u.airborne:
                continue
            link = self.links[s]
            flown = link.dialect.flown_modes
            left = next(((t, m, c) for t, m, _, c in changes.get(s, ()) if m != "unknown" and m not in flown), None)
            mode = self._vehicle_mode(s)
            if left is None and (mode == "unknown" or mode in flown):
                if mode != "unknown":
                    self._flown_mode[s] = mode
                continue
            was = self._flown_mode.get(s, "its mission mode")
            taken = left[1] if left is not None else mode
            log.warning("vehicle %d left %s for %s (pilot or failsafe): no longer commanded, planned around",
                        s, was, taken)  # fmt: skip
            self.state.release(s, f"{was} -> {taken}")
            link.let_go()  # not even a retry of the last target
            link.camera = "off"  # no more photos commanded either
            self.store.event("released", f"{s} {was}->{taken}")
            if left is not None and link.mode in flown and link.last_goto_sent > left[0] - MODE_UNDONE_S:
                log.warning("vehicle %d: a target sent as it switched put it in %s; back to %s",
                            s, link.mode, taken)  # fmt: skip
                link.restore_mode(left[2])
                self.store.event("mode_restored", f"{s} {taken}")

    def _apply(self, kind: str, msg) -> None:
        """One decoded input into the state (the loop's thread)."""
        st = self.state
        if kind == "telemetry":
            st.apply_telemetry(msg)
        elif kind == "capture":
            # A photo heard only on zenoh is not believed at once: it waits until the vehicle
            # reports it on its own link, or its telemetry corroborates it (``_settle_captures``).
            if (msg.sysid, msg.image_index) not in st.captures_seen and msg.sysid in st.uavs:
                self._bus_captures.setdefault((msg.sysid, msg.image_index), (msg, time.monotonic()))
            elif msg.sysid not in st.uavs:
                st.refused["unknown_sysid"] += 1
        elif kind == "gu":
            st.apply_gu(msg)
        elif kind == "status":
            # The simulator's slot only moves forward, a few at a time (more while we restart):
            # a status far ahead is not believed, so one bad message cannot end the mission.
            # Nor a slot ahead of the users' reports (published before each status): a forged
            # status far ahead would otherwise stall the loop until the world caught up.
            last = self.sim_status.slot if self.sim_status is not None else max(self.last_slot, 0)
            reported = st.sim_slot + 1 if self.mission.users.count and st.sim_slot >= 0 else last + 1000
            if msg.source == "simulator" and last <= msg.slot <= min(last + 1000, reported):
                self.sim_status = msg
                self.truth[msg.slot] = (msg.coverage, msg.communication)
                if msg.completion_slot >= 0 and not self._own_met() and self.completion_slot < 0:
                    self._dispute(msg)
            elif msg.source == "simulator":
                st.refused["implausible_slot"] += 1
        elif kind == "uav_down":
            if msg in st.uavs and not st.uavs[msg].lost:
                st.vehicle_gone(msg)
                log.warning("vehicle %d: the bridge stopped hearing it (liveliness ended): planning around it", msg)
                self.store.event("vehicle_lost", str(msg))
        elif kind == "uav_up":
            st.vehicle_back(msg)
        elif kind == "gu_down":
            st.gu_gone(msg)
            self.store.event("gu_gone", str(msg))

    def _wait(self, pred, timeout: float | None, poll: float = 0.005) -> bool:
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self.stop_event.is_set():
            self._pump()
            if pred():
                return True
            if deadline is not None and time.monotonic() > deadline:
                return False
            self.intake.wake.wait(poll)  # set by the intake when a slot message arrives
            self.intake.wake.clear()
        return False

    # ------------------------------------------------------------------ phases
    def start(self) -> None:
        # The decision is a few hundred microseconds of numpy calls, each of which may release
        # the GIL; with the default 5 ms switch interval, every release could hand the
        # interpreter to a zenoh or link thread for 5 ms. A short interval keeps the slot's
        # decision within the paper's t_d = 10 ms. (The numpy policy runs on this thread only.)
        sys.setswitchinterval(2e-4)
        self._claim_mission()
        self.intake.start()
        # The token only once the intake listens: the simulator answers a new planner's token
        # with the slot's status at once (a resume), which a planner not yet subscribed would miss.
        self._token = self.session.liveliness().declare_token(self.keys.alive_planner(str(self.session.info.zid())))
        self._links_started = time.monotonic()
        for link in self.links.values():
            try:
                link.start()
            except ConnectionFailed as exc:  # a vehicle URL that cannot be opened: its one line
                raise ServiceError(f"vehicle {link.target}: {exc}") from None
        self._status_pub = self.session.declare_publisher(self.keys.status)
        self._handshake_pub = self.session.declare_publisher(self.keys.handshake)
        self._plan_pubs = {s: self.session.declare_publisher(self.keys.plan(s)) for s in self.links}
        last, rtl = self.store.restore(self.state)
        self.rtl |= rtl
        self.last_slot = last
        if last >= 0:
            log.info("resuming from slot %d (%d cells captured)", last, int(self.state.captured.sum()))

    def _claim_mission(self, settle_s: float = 0.3) -> None:
        """One planner per mission on a zenoh network: refuse if another holds the planner token
        (``start`` declares this one's, once its intake listens).

        Tokens already declared arrive with the subscriber's history during its declaration;
        ``settle_s`` covers a peer still being routed. A rival that appears later is logged (it
        refuses itself on seeing ours).
        """
        live = self.session.liveliness()
        mine = self.keys.alive_planner(str(self.session.info.zid()))
        rivals: set[str] = set()
        seen = threading.Event()

        def cb(sample) -> None:  # only records (never block or publish in a zenoh callback)
            key = str(sample.key_expr)
            if key != mine:
                (rivals.add if sample.kind == zenoh.SampleKind.PUT else rivals.discard)(key)
                seen.set()

        self._rival_sub = live.declare_subscriber(self.keys.alive_planner(), cb, history=True)
        seen.wait(settle_s)
        if rivals:
            self._rival_sub.undeclare()
            self._rival_sub = None
            raise ServiceError(f"another planner already serves mission '{self.mission.mission.name}' on this "
                               f"zenoh network ({sorted(rivals)[0]}); stop it first")  # fmt: skip

    def close(self) -> None:
        if self._homecoming is not None:  # stopping before all came home: the rest return at once
            hc, self._homecoming = self._homecoming, None
            for s in [*hc.group, *hc.later]:
                if s not in hc.sent:
                    log.info("vehicle %d: return to launch (%s)", s, hc.why)
                    self.links[s].command("rtl", mav.MAV_CMD_NAV_RETURN_TO_LAUNCH, timeout=1.0)
        for link in self.links.values():
            link.stop()
        self.intake.stop()
        for h in (self._token, self._rival_sub):
            if h is not None:
                h.undeclare()
        self._token = self._rival_sub = None
        for p in [*self._plan_pubs.values(), self._status_pub, self._handshake_pub]:
            if p is not None:
                p.undeclare()
        self._plan_pubs, self._status_pub, self._handshake_pub = {}, None, None

    def _check_speed(self) -> None:
        """The slot timing needs the mission's speed: say so, once per vehicle, if one flies slower
        (an autopilot that caps it, e.g. PX4's MPC_XY_VEL_MAX below the mission speed)."""
        want = self.mission.uav.speed_mps
        for s, u in self.state.uavs.items():
            if u.alive and not u.lost and u.departed and u.max_speed < 0.8 * want:
                self._once(f"slow {s}", f"vehicle {s} flies at most {u.max_speed:.1f} m/s, not the mission's "
                           f"{want:g} m/s: check its speed limit (PX4 MPC_XY_VEL_MAX)")  # fmt: skip

    def _home_amsl(self, s: int) -> float:
        """Vehicle ``s``'s home altitude (HOME_POSITION; the mission origin's if it reported none)."""
        return self.flight_amsl.get(s, self._origin_flight_amsl()) - self.mission.uav.altitude_m

    def _amsl(self, s: int) -> float:
        """Vehicle ``s``'s height now, AMSL (its home altitude + its height above home)."""
        return self._home_amsl(s) + self.state.uavs[s].rel_alt

    def _origin_flight_amsl(self) -> float:
        return self.mission.mission.origin.altitude_m + self.mission.uav.altitude_m

    def _wall(self, sim_s: float) -> float:
        """A generous wall-clock allowance for ``sim_s`` simulated seconds of flight."""
        return 10.0 + 3.0 * sim_s / max(self.opt.speedup, 1e-9)

    def _slot_ready(self) -> bool:
        return self.sim_status is not None and self.sim_status.slot > self.last_slot

    def step(self, slot: int, stamp: float | None = None) -> Decision:
        """One decision: state -> observation -> policy -> masked actions -> waypoints -> MAVLink."""
        st = self.state
        for s in st.sysids:
            if s not in self.rtl and st.uavs[s].reachable and not st.uavs[s].released and self._needs_home(s):
                self._send_home([s], "energy for the way back")
        fs, can_fly, blocking = st.fleet_state()
        homeward = np.array([s in self.rtl for s in st.sysids])[None]
        can_fly = can_fly & ~homeward
        d = self.decider.decide(fs, can_fly, blocking)
        self.latencies.append(d.latency_s)
        self._note_guard(slot)
        self.store.save_commanded(slot, st.sysids, d, can_fly[0])  # before anything is sent
        self._command(slot, d, can_fly, fs.cell[0], stamp)
        return d

    def _command(self, slot: int, d: Decision, can_fly: np.ndarray, start: np.ndarray, stamp: float | None) -> None:
        """A decision out to the fleet: the vehicles' targets, the planned cells, the plans on
        zenoh. ``start``: each vehicle's cell when the slot began (the first point of its track)."""
        st = self.state
        self._send_targets(d, can_fly, stamp)
        for m, s in enumerate(st.sysids):
            if can_fly[0, m]:
                st.commanded[s] = (int(d.cells[m, 0]), int(d.cells[m, 1]))
                L = self.mission.area.cell_m
                if not self.tracks[s]:
                    r0, c0 = start[m]
                    self.tracks[s].append(((c0 + 0.5) * L, (r0 + 0.5) * L))
                self.tracks[s].append(((d.cells[m, 1] + 0.5) * L, (d.cells[m, 0] + 0.5) * L))
            r, c = d.cells[m]
            lat, lon, alt = d.waypoints[m]
            plan = Plan(sysid=s, slot=slot, action=int(d.actions[m]), row=int(r), col=int(c), lat=float(lat),
                        lon=float(lon), alt_m=float(alt), w_cov=float(np.clip(d.weights[m, 0], 0, 1)),
                        w_comm=float(np.clip(d.weights[m, 1], 0, 1)))  # fmt: skip
            self._plan_pubs[s].put(encode(plan))

    def _note_guard(self, slot: int) -> None:
        """Tell the operator when the fallback takes the decision over, and when it gives it back."""
        g = self._guard
        if g is None or bool(g.stalled[0]) == self._stalled:
            return
        self._stalled = bool(g.stalled[0])
        if self._stalled:
            log.warning("slot %d: %s made no progress (the fleet came back to where it was, or %d slots without a "
                        "new cell or delivery): %s decides until there is", slot, g.primary.name, g.patience_slots,
                        g.fallback.name)  # fmt: skip
            self.store.event("fallback", f"{slot} {g.fallback.name}")
        else:
            log.info("slot %d: progress again: %s decides", slot, g.primary.name)
            self.store.event("fallback_end", str(slot))

    def _log_slot(self, slot: int, d: Decision) -> None:
        """The operator's one line per slot (INFO): progress, fleet, users, decision time; the
        per-vehicle moves at DEBUG."""
        st = self.state
        up = [u for u in st.uavs.values() if u.reachable]
        lost = sorted(s for s, u in st.uavs.items() if u.alive and not u.reachable)
        users_left = int((st.gu_present & (st.gu_data > 0)).sum())
        log.info(
            "slot %3d  C %.3f  R %.3f  airborne %d/%d  lost %s  users left %d  decision %.2f ms",
            slot, st.coverage, float(np.clip(st.comm_ratio, 0, 1)), sum(u.airborne for u in up), len(st.uavs),
            ",".join(map(str, lost)) or "-", users_left, d.latency_s * 1e3,
        )  # fmt: skip
        if log.isEnabledFor(logging.DEBUG):
            for m, s in enumerate(st.sysids):
                log.debug("slot %d: vehicle %d move %d -> cell %s", slot, s, d.actions[m], tuple(d.cells[m]))

    def _send_targets(self, d: Decision, can_fly: np.ndarray, stamp: float | None) -> None:
        """The slot's guided targets, separated (``planner.airspace.rules``): the first UAV into a cell
        flies to its centre at the mission height over its home, later ones to a waiting point or
        a layer up. Each becomes a :class:`_Leg`; a leg to a centre at the mission height is
        photographed on arrival (``_fly_slot``); any other leg cannot photograph its cell, which
        stays uncaptured in the state, so the planner plans for it."""
        st, L = self.state, self.mission.area.cell_m
        # A pilot who took a vehicle while the slot was decided: its mode (from the command
        # link's own HEARTBEAT, sent at once on a mode change) is read again now, so that no
        # target goes to it (a DO_REPOSITION would switch a vehicle in Position to Hold).
        self._check_modes()
        moves = []
        self._legs = {}
        for m, s in enumerate(st.sysids):
            u = st.uavs[s]
            if not u.alive or u.lost or s in self.rtl or u.released:
                continue
            start = self.points.get(s, (u.x, u.y))
            if not all(math.isfinite(v) for v in start):
                continue
            goes = bool(can_fly[0, m] and d.actions[m] >= 0)
            high = self._extra_m.get(s, airspace.launch_layer(u.index))  # above the mission height now
            moves.append(airspace.Move(s, start, (int(d.cells[m, 0]), int(d.cells[m, 1])) if goes else None, high))
        points = airspace.assign(moves, L, self.mission.uav.speed_mps)
        extra = {mv.sysid: mv.start_alt_m for mv in moves}
        waits = airspace.waits_for(moves, points, extra)
        hold_s = self.mission.slot.flight_s / max(self.opt.speedup, 1e-9)  # one slot's flight, at most
        issued: dict[int, int] = {}  # each vehicle's target number on its link (filled as they go out)
        for mv in moves:
            p = points.get(mv.sysid)
            if p is None:
                continue
            s = mv.sysid
            lat, lon, _ = st.grid.frame.to_wgs84(p.x, p.y, 0.0)
            alt = self.flight_amsl.get(s, self._origin_flight_amsl())
            photo = p.centre and p.extra_alt_m == 0 and self.links[s].camera == "arrival"
            after = self._on_their_way((p.x, p.y), waits[s], issued) if s in waits else None
            issued[s] = self.links[s].goto(float(lat), float(lon), alt + p.extra_alt_m, stamp=stamp, after=after,
                                           after_s=hold_s, over_m=airspace.LAYER_M)  # fmt: skip
            dz = abs(alt + p.extra_alt_m - self._amsl(s)) if math.isfinite(self._amsl(s)) else 0.0
            need = math.dist(mv.start, (p.x, p.y)) / self.mission.uav.speed_mps + dz / LEG_DESCENT_MPS
            self._legs[s] = _Leg(s, p.x, p.y, alt + p.extra_alt_m, photo, issued[s], mv.target, need)
            self.points[s] = (p.x, p.y)
            self._extra_m[s] = p.extra_alt_m

    def _await_commands(self, slot: int) -> None:
        """Wait until the slot's targets are answered on their links (accepted, refused, or given
        up after the retries), then say "commanded".

        In lockstep nothing moves until then, so every target is waited for, and a vehicle that
        never answered its target (after its link's retries: 2 s at the defaults; at most
        ``command_timeout_s`` past one slot's hold) is declared lost: one line, no more commands,
        planned around; the mission goes on, and the simulator's clock with it. Free-running,
        the vehicles fly meanwhile: the wait is one slot's length at most, a target still
        unanswered keeps being retried by its link (a pilot or a failsafe may have the vehicle:
        ``_check_modes`` tells), and its leg is watched for as long as the others."""
        legs = list(self._legs.values())
        warp = max(self.opt.speedup, 1e-9)
        if self.opt.lockstep:
            budget = self.opt.command_timeout_s + self.mission.slot.flight_s / warp
        else:
            budget = self.mission.slot.total_s / warp
        self._wait(lambda: all(self.links[g.sysid].answered(g.seq) for g in legs), budget, poll=0.001)
        for g in legs:
            link = self.links[g.sysid]
            if link.accepted(g.seq):
                if g.seq in link.went_over:
                    g.photo, g.alt_amsl = False, g.alt_amsl + airspace.LAYER_M  # a layer higher, camera off
                continue
            silent = not link.answered(g.seq) or g.seq in link.unanswered
            if not silent or self.opt.lockstep:
                g.done = True  # refused, or given up on: it does not fly this leg
            if silent and self.opt.lockstep and not self.stop_event.is_set():
                why = "no answer to its target after every retry: declared lost"
                log.warning("vehicle %d: %s, planned around (slot %d)", g.sysid, why, slot + 1)
                self.state.release(g.sysid, why)
                link.let_go()
                self.store.event("released", f"{g.sysid} {why}")
        self._publish_status(slot, "commanded")

    def _at_height(self, g: _Leg, u) -> bool:
        """Whether the vehicle of leg ``g`` is at its height: within ARRIVAL_ALT_M of the target (a
        real autopilot holds its height a metre or so off it: PX4 SIH's held 1 m high) and, for a
        photo, where the camera rule counts one for the leg's cell."""
        near = abs(self._amsl(g.sysid) - g.alt_amsl) <= ARRIVAL_ALT_M
        if g.photo and g.cell is not None:
            return near and g.cell in self.state.camera.cells(u.x, u.y, u.rel_alt)
        return near

    def _fly_slot(self, slot: int) -> None:
        """The slot's flight: photograph each cell when its vehicle is over it at the mission
        height, wait for every leg to end or its time to be up (``run`` then saves the slot and
        says "photographed").

        Time-up: lockstep, ``lockstep_wait_s`` (wall time says nothing of simulated progress);
        free-running, the slowest leg's flight time and LEG_SETTLE_S (warped) plus ``arrival_grace_s``. A vehicle
        not there by then flew a late leg; a photo due and not taken is a missed photo."""
        legs = [g for g in self._legs.values() if not g.done]
        warp = max(self.opt.speedup, 1e-9)
        t0 = time.monotonic()
        # Free-running, a leg is late when its vehicle arrives after the slot's length or, for a
        # longer leg (a descent from a launch layer), after its own flight time; 0.2 s of telemetry
        # slack either way.
        due = {g.sysid: t0 + max(self.mission.slot.total_s, g.flight_s) / warp + 0.2 for g in legs}
        if self.opt.lockstep:
            budget = self.opt.lockstep_wait_s
        else:
            flight = max((g.flight_s for g in legs), default=0.0)
            budget = (flight * 1.5 + LEG_SETTLE_S) / warp + self.opt.arrival_grace_s
        late: set[int] = set()

        def progress() -> bool:
            now = time.monotonic()
            for g in legs:
                if g.done:
                    continue
                u = self.state.uavs[g.sysid]
                if not g.arrived:
                    if not u.reachable or u.released or g.sysid in self.rtl:
                        g.done = True
                        continue
                    here = math.isfinite(u.x) and math.dist((u.x, u.y), (g.x, g.y)) <= ARRIVAL_M
                    if not (here and self._at_height(g, u)):
                        continue
                    g.arrived = True
                    if not self.opt.lockstep and now > due[g.sysid]:
                        late.add(g.sysid)
                    if not g.photo:
                        g.done = True
                        continue
                    g.photos_before = self.links[g.sysid].photos_heard
                    g.asked = self.links[g.sysid].capture_way
                    g.shot = self.links[g.sysid].capture()
                    continue
                if g.shot is not None and g.shot.is_set():
                    link = self.links[g.sysid]
                    if link.capture_way != g.asked and g.retried < 2:  # refused: the next way (CAPTURE_WAYS)
                        g.asked, g.retried, g.shot = link.capture_way, g.retried + 1, link.capture()
                        continue
                    if not g.shot_at:
                        g.shot_at = now
                    heard = link.photos_heard > g.photos_before
                    refused = link.capture_result not in (None, mav.MAV_RESULT_ACCEPTED)
                    g.done = heard or refused or now - g.shot_at > PHOTO_WAIT_S
            return all(g.done for g in legs)

        self._wait(progress, budget, poll=0.001)
        self._take_photos()
        for g in legs:
            if not g.arrived:
                late.add(g.sysid)
        self.late_legs += len(late)
        for g in self._legs.values():
            if g.photo and g.cell is not None and not self.state.captured[g.cell]:
                self.missed_photos += 1
        if late:
            log.warning("slot %d: late legs: vehicles %s not at their targets in time", slot + 1, sorted(late))

    def _on_their_way(
        self, point: tuple[float, float], sysids: list[int], issued: dict[int, int]
    ) -> Callable[[], bool]:
        """Whether the vehicles ``sysids``, still at ``point``, are all on their way out: each has
        accepted its target of this slot (``issued``), or its telemetry shows it 20 m away. One
        whose telemetry stopped may still be there: the wait runs out and the follower goes over
        it. Polled by the link of the vehicle that flies to ``point``."""
        floor = airspace.HORIZONTAL_FLOOR_M

        def left(s: int) -> bool:
            u, seq = self.state.uavs[s], issued.get(s)
            if not u.reachable:
                return False
            return (seq is not None and self.links[s].accepted(seq)) or math.dist((u.x, u.y), point) >= floor

        return lambda: all(left(s) for s in sysids)

    def _publish_status(self, slot: int, phase: str = "") -> None:
        st = self.state
        status = Status(
            source="planner",
            phase=phase,
            slot=max(slot, 0),
            coverage=st.coverage,
            communication=float(np.clip(st.comm_ratio, 0, 1)),
            completion_slot=self.completion_slot,
            uavs=sum(1 for u in st.uavs.values() if u.reachable),
            users=int(st.gu_present.sum()),
        )
        (self._handshake_pub if phase else self._status_pub).put(encode(status))

    def _check_completion(self, slot: int) -> bool:
        """Both thresholds met, by the stricter of two counts: this service's own (photos judged
        by the camera rule, the users' reports) and, where a simulator reports one, its truth.

        Neither is taken alone. A claimed completion is never believed from one message (anyone on
        the zenoh network can publish a Status): it ends the mission only when this service's own
        count agrees; a claim it does not share is logged once and counted as disputed. And where
        the simulator reports no completion although this service counts one (a photo the world
        did not count), the mission goes on: logged once per slot and counted as
        ``completion_unconfirmed``. A service fed photos off the footprint never reports success.
        """
        st = self.state
        sim = self.sim_status if self.opt.sync == "sim" else None
        own_met = self._own_met()
        met, cov, comm = own_met, st.coverage, st.comm_ratio
        if sim is not None and sim.completion_slot >= 0 and not own_met:
            self._dispute(sim)
        elif sim is not None and own_met and sim.completion_slot < 0:
            met = False
            if ("unconfirmed", slot) not in self._disputed:
                self._disputed.add(("unconfirmed", slot))
                st.refused["completion_unconfirmed"] += 1
                log.warning("slot %d: this service counts C %.3f, R %.3f but the simulator does not (C %.3f, "
                            "R %.3f): the stricter count holds, the mission goes on", slot, st.coverage,
                            st.comm_ratio, sim.coverage, sim.communication)  # fmt: skip
        elif sim is not None and own_met:
            cov, comm = min(cov, sim.coverage), min(comm, sim.communication)
        if met and self.completion_slot < 0:
            self.completion_slot = slot
            self.at_completion = (cov, comm)
            log.info("slot %d: both thresholds met (C %.3f, R %.3f)", slot, cov, comm)
        return met

    def _own_met(self) -> bool:
        """Both thresholds met by this service's own count (its photos, its users' reports)."""
        st, task = self.state, self.mission.task
        return st.coverage >= task.rho_c - 1e-12 and st.comm_ratio >= task.rho_r - 1e-12

    def _dispute(self, claim: Status) -> None:
        """A simulator's status that claims completion this service's own count does not share:
        logged once per claimed slot and counted; nothing ends. Judged when the status arrives,
        and again at the slot's check, so that a claim overtaken by the next status is seen too."""
        st = self.state
        if claim.completion_slot in self._disputed:
            return
        self._disputed.add(claim.completion_slot)
        st.refused["completion_disputed"] += 1
        log.warning("status claims completion at slot %d (C %.3f, R %.3f) but this service saw "
                    "C %.3f, R %.3f: not ending the mission", claim.completion_slot, claim.coverage,
                    claim.communication, st.coverage, st.comm_ratio)  # fmt: skip
        self.store.event("completion_disputed", f"{claim.completion_slot} {st.coverage:.3f}")

    def run(self) -> Summary:
        """The whole mission: preflight, one decision per slot until done, RTL, summary."""
        opt = self.opt
        self.preflight()
        self.phase = "mission"
        max_slots = opt.max_slots or self.mission.slots_per_budget
        period = self.mission.slot.total_s / opt.speedup
        next_tick = time.monotonic()  # sync=timer: the slot's earliest end
        slot = self.last_slot
        # A resume: the slot after the last saved one may have been decided and commanded before
        # the restart (the write-ahead record): it is finished with that decision, not decided again.
        pending = self.store.pending(self.state.sysids)
        first = self.last_slot < 0 and pending is None  # a fresh mission: the first decision starts slot 1 at once
        if self.last_slot >= 0:  # done with it: a lockstep simulator waiting for this word closes it
            self._publish_status(self.last_slot, "photographed")
        while not self.stop_event.is_set():
            resumed, pending = pending, None
            if resumed is not None:
                slot = resumed[0]
                log.info("resuming slot %d as it was commanded before the restart", slot)
            elif opt.sync == "sim" and first:
                slot, first = 0, False
                self._await_users()
            elif opt.sync == "sim":
                if not self._wait(lambda: self._slot_ready() or self._fleet_gone(), opt.slot_timeout_s):
                    if not self.stop_event.is_set():  # an operator's stop is not a simulator fault
                        log.warning("no slot from the simulator: stopping")
                    break
                if not self._slot_ready():
                    break  # the fleet is gone (logged below)
                slot = self.sim_status.slot
                self._record_missed(slot)
            elif slot >= 0 or not first:  # timer: the fleet has photographed; not before the slot's length
                self._wait(lambda t=next_tick: time.monotonic() >= t or self._fleet_gone(), None, poll=0.002)
                slot += 1
            else:
                slot, first = 0, False
            if self._fleet_gone():
                break
            if slot > 0:
                self.history.append([slot, self.state.coverage, float(np.clip(self.state.comm_ratio, 0, 1))])
            if resumed is None and self._check_completion(slot):  # a resumed slot was checked when it began
                self.store.save_slot(slot, self.state, None, self.rtl)
                self.store.mark_completed(self.completion_slot)
                break
            flying = [s for s in self.state.sysids if s not in self.rtl and not self.state.uavs[s].released]
            if not flying or slot >= max_slots:
                log.warning("stopping at slot %d: %s", slot, "no vehicle left" if not flying else "slot limit")
                break
            triggered = opt.sync == "sim" and self.sim_status is not None  # slot 0 has no trigger
            next_tick = time.monotonic() + period
            at_close = (self.state.coverage, self.state.comm_ratio)  # C(slot), R(slot), before this slot's photos
            if resumed is None:
                d = self.step(slot, stamp=self.intake.last_status_arrival if triggered else None)
            else:
                d, flying_then = resumed[1], resumed[2][None]
                self._command(slot, d, flying_then, self.state.fleet_state()[0].cell[0], None)
            self._await_commands(slot)
            self._log_slot(slot, d)
            self._decision = d
            if self.web is not None:
                self.web.publish(snapshot(self, slot, d))
            if slot == SPEED_CHECK_SLOT:
                self._check_speed()
            self._fly_slot(slot)
            self.store.save_slot(slot, self.state, d, self.rtl, at_close, legs=self._leg_rows())
            self._publish_status(slot, "photographed")  # once saved: a kill from here on loses nothing
            self._publish_status(slot)
            self.last_slot = slot
        if self._fleet_gone() and not self.stop_event.is_set():
            log.warning("stopping at slot %d: no telemetry from any vehicle for %.0f s: sending every vehicle home",
                        slot, opt.telemetry_timeout_s + opt.fleet_giveup_s)  # fmt: skip
        why = "stopped by the operator" if self.stop_event.is_set() else "mission complete" if (
            self.completion_slot >= 0) else "mission ended"  # fmt: skip
        self._publish_status(max(slot, 0), "ended")  # no more slots: a lockstep simulator lets time run
        # Every vehicle ever heard, the silent ones too (the MAVLink link may still reach a
        # vehicle whose telemetry path, bridge or zenoh, is what failed): those we see first, in
        # landing order; a silent one gets its RTL when its turn comes (it cannot be watched).
        self._come_home([s for s, u in self.state.uavs.items() if u.alive and not u.released], why)
        self._publish_status(slot)
        return self.summary(slot)

    def _leg_rows(self) -> list[tuple[int, float, float, float, bool]]:
        """The slot's targets as flown (``Store.save_slot``'s legs): where each went, how high
        above its home, and whether it photographed there."""
        frame = self.state.grid.frame
        rows = []
        for g in self._legs.values():
            lat, lon, _ = frame.to_wgs84(g.x, g.y, 0.0)
            rows.append((g.sysid, float(lat), float(lon), g.alt_amsl - self._home_amsl(g.sysid), bool(g.photo)))
        return rows

    def _record_missed(self, slot: int) -> None:
        """Slots the simulator closed while no service decided them (free-running, across a
        restart; or on its time-up): one line, an event, and their rows in the database, with no
        decision (the database has every slot, and says which were flown undecided)."""
        missed = list(range(self.last_slot + 1, slot)) if self.last_slot >= 0 else []
        if not missed:
            return
        self.missed_slots += len(missed)
        log.warning("slot %s closed by the simulator without a decision of this service: recorded as missed",
                    f"{missed[0]}" if len(missed) == 1 else f"{missed[0]}-{missed[-1]}")  # fmt: skip
        self.store.event("slots_missed", f"{missed[0]} {missed[-1]}")
        for k in missed:
            self.store.save_slot(k, self.state, None, self.rtl)

    def _await_users(self, timeout_s: float = 10.0) -> None:
        """Before the first decision: every user's report of where it starts (the simulator
        repeats slot 0's until its first slot). The model's first decision sees them; a planner
        deciding without them flies another episode."""
        st = self.state
        if not self._wait(lambda: bool(st.gu_reported[st.gu_present].all()), timeout_s):
            missing = int((~st.gu_reported & st.gu_present).sum())
            if missing and not self.stop_event.is_set():
                log.warning("no start report from %d of %d users after %.0f s: deciding without them", missing,
                            len(st.gu_reported), timeout_s)  # fmt: skip

    def summary(self, slots: int) -> Summary:
        st = self.state
        self._settle_captures(final=True)
        ok = self.completion_slot >= 0
        # Unfinished: R over every user, those that left with the data they held (never as served).
        cov, comm = self.at_completion if ok else (st.coverage, min(st.comm_ratio, st.comm_ratio_all))
        lat = np.array(self.latencies) * 1e3 if self.latencies else np.zeros(1)
        stats: dict[str, int] = {}
        for link in self.links.values():
            for k, v in link.stats.items():
                stats[k] = stats.get(k, 0) + v
        refused = dict(self.intake.decoder.errors) | dict(st.refused)
        refused |= {f"dropped_{k}": v for k, v in self.intake.dropped.items() if v}
        e2e = np.array([x for link in self.links.values() for x in link.latencies]) * 1e3
        if e2e.size == 0:
            e2e = np.zeros(1)
        return Summary(
            mission=self.mission.mission.name,
            slots=max(slots, 0),
            completion_slot=self.completion_slot,
            coverage=float(cov),
            communication=float(min(max(comm, 0.0), 1.0)),
            success=ok,
            energy_used_j={s: self.mission.uav.energy_budget_j - self._energy_left(s) for s in st.sysids},
            lost_vehicles=sorted(s for s, u in st.uavs.items() if u.lost or u.link_lost or not u.alive),
            users_left=int((~st.gu_present).sum()),
            disputed_completions=int(st.refused.get("completion_disputed", 0)),
            refused_inputs=refused,
            command_stats=stats,
            decision_latency_ms_p50=float(np.percentile(lat, 50)),
            decision_latency_ms_p99=float(np.percentile(lat, 99)),
            end_to_end_ms_p50=float(np.percentile(e2e, 50)),
            end_to_end_ms_p99=float(np.percentile(e2e, 99)),
            max_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            fallback_slots=0 if self._guard is None else int(self._guard.slots[0]),
            late_legs=self.late_legs,
            missed_photos=self.missed_photos,
            missed_slots=self.missed_slots,
            history=[list(h) for h in self.history],
            truth=[[k, c, r] for k, (c, r) in sorted(self.truth.items())],
            released={s: u.released for s, u in st.uavs.items() if u.released},
        )
