"""The launch: from vehicles on the ground (or found in the air) to a fleet on its launch layers.

Telemetry from every vehicle, MAVLink signing checked before anything flies, each vehicle's
home read (every height is commanded relative to it), then one take-off at a time, highest
layer first, each waiting until the one before has climbed (``rules.launch_layer``), and the
service's settings (speed, photos on arrival, the return altitude of its layer) on every
vehicle it flies. A mixin of :class:`planner.service.PlannerService`: it reads the service's
state and links and is never used on its own.
"""

from __future__ import annotations

import logging
import math
import time

from planner.airspace import rules as airspace
from planner.errors import ServiceError
from planner.mavlink_out import mav
from sim_bridge.bus.mavlink import SIGNING_ENV

log = logging.getLogger("planner")
#: The geofence uploads (all vehicles at once) are waited for this long (wall s), retries included.
FENCE_TIMEOUT_S = 15.0

#: link before it blames MAVLink signing for one that never came (wall seconds).
SIGNING_CHECK_S = 8.0


#: ArduCopter answers FAILED, PX4 DENIED or TEMPORARILY_REJECTED.
NOT_READY = (mav.MAV_RESULT_FAILED, mav.MAV_RESULT_DENIED, mav.MAV_RESULT_TEMPORARILY_REJECTED)


STAGGER_TIMEOUT_S = 30.0  # take-off of the next UAV at the latest this long after the previous one


class LaunchSequence:
    """Pre-flight and take-off of :class:`~planner.service.PlannerService` (module docstring)."""

    def preflight(self) -> None:
        """Wait for every vehicle's telemetry, then arm and take off those still on the ground."""
        st = self.state
        every = lambda: all(u.alive for u in st.uavs.values())  # noqa: E731
        warn = min(self.opt.no_telemetry_warn_s, self.opt.preflight_timeout_s)
        if not self._wait(every, warn) and not any(u.alive for u in st.uavs.values()):
            peers = len(list(self.session.info.peers_zid())) + len(list(self.session.info.routers_zid()))
            log.warning("no telemetry from any vehicle after %.0f s on zenoh %s (%d peers connected, key %s): "
                        "is the simulator or a telemetry bridge running?", warn, self.opt.zenoh_endpoints or "config",
                        peers, self.keys.telemetry())  # fmt: skip
        if not self._wait(every, max(self.opt.preflight_timeout_s - warn, 0.0)) and not self.stop_event.is_set():
            missing = [s for s, u in st.uavs.items() if not u.alive]
            log.warning("no telemetry from vehicles %s: starting without them", missing)
            for s in missing:
                st.vehicle_gone(s)
        if self.stop_event.is_set():
            return  # an operator's stop: nothing to launch (and no 3 s wait for home positions)
        h = self.mission.uav.altitude_m
        self._check_signing()
        self._read_homes()
        self._check_signing(answered=True)
        self.store.save_fleet([(s, link.dialect.name, *(link.home_latlon or (None, None)), self.state.home_amsl[s])
                               for s, link in self.links.items()])  # fmt: skip
        self._upload_fences()
        ground = [s for s, u in st.uavs.items() if u.reachable and not u.airborne and s not in self.rtl]
        self.phase = "take-off"
        # The highest layer first: where the vehicles share one launch spot, each later one climbs
        # to a layer below those already up, never through them.
        ground.sort(key=lambda s: -st.uavs[s].index)
        for k, s in enumerate(ground):  # staggered: the next one waits until this one has climbed
            # Each waits over its launch spot on its own layer until its first target (the lowest
            # layer is the mission height): movers leaving the launch cell pass the others apart.
            if not self._launch(s, self.flight_amsl[s] + airspace.launch_layer(st.uavs[s].index)):
                continue  # it refused: nothing to wait for
            if k + 1 < len(ground):
                u = st.uavs[s]
                stagger = min(STAGGER_TIMEOUT_S, self.opt.preflight_timeout_s)
                self._wait(lambda u=u: u.rel_alt >= airspace.STAGGER_ALT_M or not u.alive, stagger)
        launched = set(ground)  # these climb to their launch layer; the others were up already
        for s, u in st.uavs.items():  # up already (a resume): flown from here, photographing
            if s not in launched and u.reachable and u.airborne and s not in self.rtl and not u.released:
                self._configure(s)

        def up(u) -> bool:
            return u.rel_alt >= (h + airspace.launch_layer(u.index) - 1.0 if u.sysid in launched else 0.9 * h)

        def flown(u) -> bool:
            return u.reachable and u.sysid not in self.rtl and not u.released

        t0 = time.monotonic()
        self._wait(lambda: all(up(u) for u in st.uavs.values() if flown(u)), self.opt.preflight_timeout_s)
        for u in st.uavs.values():
            if flown(u) and u.sysid in launched and not u.airborne and not self.stop_event.is_set():
                # It took the take-off but stayed on the ground (a pre-flight check after the ACK,
                # a stuck motor): left on the ground, told to land (disarm), never commanded.
                why = f"did not take off within {time.monotonic() - t0:.0f} s"
                log.warning("vehicle %d accepted take-off but %s: not flown, the mission goes on without it",
                            u.sysid, why)  # fmt: skip
                st.release(u.sysid, why)
                self.store.event("released", f"{u.sysid} {why}")
                self.links[u.sysid].land()
        self._launched = True

    def _check_signing(self, answered: bool = False) -> None:
        """Stop before anything flies if MAVLink signing keeps a vehicle's link deaf or mute (keys
        that differ, or one side without a key), naming the vehicle: otherwise each command would
        go unacknowledged and the launch fail minutes later for no stated reason. First (before
        the homes are read): wait until every link has heard its vehicle's HEARTBEAT, at most
        ``SIGNING_CHECK_S`` from the links' start; then (``answered``, after the home requests
        had their time): a vehicle that signs and answered nothing."""
        if not answered:  # _wait pumps the intake meanwhile (a flood must not pile up for 8 s)
            left = self._links_started + SIGNING_CHECK_S - time.monotonic()
            self._wait(lambda: all(link.identified.is_set() for link in self.links.values()), max(left, 0.0))
        for s, link in self.links.items():
            why = link.signing_problem()
            if why is None and not answered and not link.identified.is_set() and self.state.uavs[s].alive:
                # Its telemetry arrives (the bridge hears it), its command link hears nothing: a
                # vehicle that refuses a client's frames does not answer it at all.
                cause = ("the signing keys probably differ" if link.signing_key is not None else
                         f"does the fleet sign? give --signing-key or {SIGNING_ENV}")  # fmt: skip
                why = (f"its telemetry arrives but its MAVLink link {link.connection} heard nothing in "
                       f"{SIGNING_CHECK_S:g} s: a wrong --vehicles URL, or a vehicle that refuses this "
                       f"service's frames ({cause})")  # fmt: skip
            if why is not None and (answered or not link.identified.is_set()):
                raise ServiceError(f"vehicle {s}: {why}")

    def _read_homes(self, timeout_s: float = 3.0) -> None:
        """Each vehicle's home altitude (HOME_POSITION): every height is commanded relative to it,
        so a vehicle whose home is above or below the mission origin still flies at the mission's
        height above its ground. A vehicle that reports none flies relative to the origin."""
        origin = self.mission.mission.origin.altitude_m
        for link in self.links.values():
            if not link.home_seen.is_set():
                link.request_home()
        deadline = time.monotonic() + timeout_s
        for s, link in self.links.items():
            link.identified.wait(max(0.0, deadline - time.monotonic()))  # its dialect, from the HEARTBEAT
            link.home_seen.wait(max(0.0, deadline - time.monotonic()))
            home = link.home_amsl_m
            if home is None:
                log.warning("vehicle %d reports no HOME_POSITION: flying %g m above the mission origin's "
                            "altitude (%g m)", s, self.mission.uav.altitude_m, origin)  # fmt: skip
            self.flight_amsl[s] = (origin if home is None else home) + self.mission.uav.altitude_m
            self.state.home_amsl[s] = origin if home is None else home  # the height of its photos
            u = self.state.uavs[s]
            if link.home_latlon is not None:
                x, y, _ = self.state.grid.frame.to_local(*link.home_latlon)
                self.home_xy[s] = (float(x), float(y))
            elif not u.airborne and math.isfinite(u.x):  # still on the ground: where it stands
                self.home_xy[s] = (u.x, u.y)

    def _launch(self, sysid: int, alt: float) -> bool:
        """Arm and take off to ``alt`` (AMSL) the way the vehicle's autopilot wants it (its dialect,
        from the HEARTBEAT: ArduCopter takes off in GUIDED, to an altitude above home).

        A vehicle that refuses (a COMMAND_ACK other than ACCEPTED: its mode change, arming or the
        take-off denied) never leaves its mode: one line, it is not flown, the mission goes on with
        the others; False. Silence is not a refusal (a lossy link loses ACKs): the next step is tried.
        """
        link = self.links[sysid]
        dialect = link.dialect
        log.info("vehicle %d: %s", sysid, dialect.name)
        home = self.flight_amsl[sysid] - self.mission.uav.altitude_m
        takeoff_alt = alt - home if dialect.takeoff_above_home else alt
        steps = [("arming", link.arm), ("take-off", lambda: link.takeoff(takeoff_alt))]
        if (guided := dialect.guided_mode) is not None:
            steps.insert(0, ("guided mode", lambda: link.command("guided", mav.MAV_CMD_DO_SET_MODE, *guided)))
        for what, send in steps:
            result = send()
            if what == "arming" and result in NOT_READY:  # a pilot waits for "ready to arm" too
                log.info("vehicle %d not ready to arm (MAV_RESULT %d): trying again for up to %.0f s", sysid, result,
                         self.opt.arm_wait_s)  # fmt: skip
                deadline = time.monotonic() + self.opt.arm_wait_s
                while result in NOT_READY and time.monotonic() < deadline and not self.stop_event.is_set():
                    self._wait(lambda: False, 1.0)  # the loop goes on (telemetry, statuses) meanwhile
                    result = send()
            if result is None:
                log.warning("vehicle %d did not answer %s", sysid, what)
            elif result != mav.MAV_RESULT_ACCEPTED:
                why = f"refused {what} (MAV_RESULT {result})"
                log.warning("vehicle %d %s: it never left its mode; not flown, the mission goes on without it",
                            sysid, why)  # fmt: skip
                self.state.release(sysid, why)
                self.store.event("released", f"{sysid} {why}")
                return False
        self._configure(sysid)
        return True

    def _upload_fences(self) -> None:
        """The mission's geofence (``airspace.fence_polygon``: the area and the homes, wider by
        the stopping distance from the mission speed, at least 30 m: ``fence_margin``)
        on every vehicle before any take-off, by the mission protocol (MAV_MISSION_TYPE_FENCE),
        all at once. PX4 enforces an uploaded fence by its GF_ACTION (Hold by default);
        ArduCopter needs it switched on: FENCE_TYPE 4 (the polygon only: its default 7 adds a
        300 m circle and a 100 m ceiling a large area or a high layer would break) and
        FENCE_ENABLE 1, with its FENCE_ACTION as the operator set it. A vehicle that refuses or
        does not answer flies without one: one line."""
        m = self.mission
        homes = list(self.home_xy.values())
        self.fence_xy = airspace.fence_polygon(m.area.cols * m.area.cell_m, m.area.rows * m.area.cell_m, homes,
                                               airspace.fence_margin(m.uav.speed_mps))  # fmt: skip
        frame = self.state.grid.frame
        polygon = [(float(lat), float(lon)) for lat, lon, _ in (frame.to_wgs84(x, y, 0.0) for x, y in self.fence_xy)]
        links = {s: link for s, link in self.links.items() if self.state.uavs[s].reachable}
        sent = {s: link.send_fence(polygon) for s, link in links.items()}  # each on its own link thread
        deadline = time.monotonic() + FENCE_TIMEOUT_S
        for s, link in links.items():
            sent[s].done.wait(max(0.0, deadline - time.monotonic()))
            result = sent[s].result
            if result != 0:
                why = "no answer" if result is None else f"MAV_MISSION_RESULT {result}"
                log.warning("vehicle %d refused the geofence (%s): it flies without one", s, why)
                self.store.event("fence_refused", f"{s} {why}")
                continue
            if link.dialect.name == "arducopter":
                for name, value in (("FENCE_TYPE", 4), ("FENCE_ENABLE", 1)):
                    if link.set_param(name, value) != 0:
                        log.warning("vehicle %d did not take %s %d: its fence may be off", s, name, value)
            self.store.event("fence", f"{s} {len(polygon)} vertices")

    def _configure(self, sysid: int) -> None:
        """What the service sets on a vehicle it flies, once it is in the air: the mission's
        speed, photos on arrival, and its own return altitude. Also for a vehicle found in the air
        (a resumed mission): the camera is this service's, not a setting the vehicle keeps."""
        link = self.links[sysid]
        if link.set_speed(self.mission.uav.speed_mps) != 0:  # every guided target carries it too
            log.warning("vehicle %d refused or did not answer DO_CHANGE_SPEED", sysid)
        self._start_camera(sysid)
        # Its own return altitude, so that the fleet comes home in layers (PX4's RTL climbs first).
        layer = airspace.return_layer(self.state.uavs[sysid].index, self.mission.uav.altitude_m)
        name, unit = link.dialect.return_alt_param
        if link.set_param(name, layer * unit) != 0:
            log.warning("vehicle %d did not take %s %g: it returns at its own altitude", sysid, name, layer * unit)

    def _start_camera(self, sysid: int) -> None:
        """Photos on arrival: the service sends IMAGE_START_CAPTURE to the vehicle's camera when
        its telemetry shows it over its target at the mission height (``_fly_slot``), as a ground
        station does with a guided vehicle. No distance triggering: a photo counted from where a
        late command found the vehicle falls short of the centre."""
        self.links[sysid].camera = "arrival"
