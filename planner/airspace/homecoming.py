"""The homecoming: the fleet's way home and down, at the end of the mission or when energy runs low.

A vehicle whose energy would not cover the way back goes home on its own (an RTL); at the end
the fleet climbs to its return layers (``rules.plan_homecoming``), flies over the homes and
lands as each landing spot frees, and vehicles that cannot be watched (silent, homeless) get
an RTL once the group is down. A mixin of :class:`planner.service.PlannerService`: it reads
the service's state and links and is never used on its own.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

from planner.airspace import rules as airspace
from sim_bridge.world.mission import AT_HOME_M

log = logging.getLogger("planner")

DESCENT_MPS = 1.0  # conservative landing speed for the energy-to-home estimate


#: at 3 m while still closing in came down 2.2 m from its home (telemetry a slot-fraction old at
#: 50x time warp on a loaded machine). It holds at the point it was sent to, so it gets this close;
#: if it never does (a poor GPS), it lands after the fly-home deadline anyway.
HOME_ARRIVAL_M = 0.5


#: 4.6 told to land while passing over its home at 2 m/s came down 2 m beyond it.
HOME_SETTLED_MPS = 0.3


@dataclass
class FleetReturn:
    """The fleet's way home at the end of the mission (``Service._come_home``)."""

    why: str
    plan: airspace.HomePlan
    group: list[int]  # watched: climbed, flown over their homes and landed by the service
    later: list[int]  # silent or homeless: an RTL once the group is down
    returning: list[int] = field(default_factory=list)  # on their own RTL since before the end
    phase: str = "climb"  # ("wait" for the returning ones first), then "fly": over the homes, landing as each may
    climb_s: float = 0.0  # simulated seconds of the longest climb
    deadline: float = 0.0  # monotonic: the phase's end at the latest
    expected_s: float = 0.0  # simulated seconds until the last touchdown
    sent: set[int] = field(default_factory=set)  # told to land (or to return)
    landing_s: float = 0.0  # simulated seconds of landings one after another (shared spots)
    final: float = math.inf  # monotonic: after this nobody waits for a landing spot
    warned: set[str] = field(default_factory=set)


class Homecoming:
    """The end of a mission of :class:`~planner.service.PlannerService` (module docstring)."""

    def _energy_left(self, sysid: int) -> float:
        pct = self.state.uavs[sysid].battery_pct
        return self.mission.uav.energy_budget_j * (pct / 100 if pct >= 0 else 1.0)

    def _needs_home(self, sysid: int) -> bool:
        """Energy would not cover the way back (plus one slot of margin)."""
        u, m = self.state.uavs[sysid], self.mission
        r0, c0 = m.uav.initial_cell
        hx, hy = (c0 + 0.5) * m.area.cell_m, (r0 + 0.5) * m.area.cell_m
        dist = math.hypot(u.x - hx, u.y - hy) if math.isfinite(u.x) else 0.0
        need = (
            dist / m.uav.speed_mps + m.uav.altitude_m / DESCENT_MPS
        ) * m.uav.propulsion_power_w + 2 * m.energy_per_slot_j
        return self._energy_left(sysid) < need

    def _stop_work(self, s: int, why: str) -> None:
        """No more targets or photos for vehicle ``s``: it is on its way home."""
        self.rtl.add(s)
        self.links[s].camera = "off"  # no photos on the way home
        self.store.event("rtl", f"{s} {why}")

    def _send_home(self, sysids, why: str) -> None:
        for s in sysids:
            if s not in self.rtl:
                self._stop_work(s, why)
                self.links[s].rtl()
                log.info("vehicle %d: return to launch (%s)", s, why)

    def _come_home(self, sysids: list[int], why: str = "mission complete") -> None:
        """The end of the mission (:class:`planner.airspace.rules.HomePlan`): every vehicle climbs in
        place to its own layer, then all fly at once to the point above their homes, and each
        lands there when the vehicles of lower layers have arrived and those sharing its landing
        spot are down. With homes 20 m apart or more the whole fleet lands at once; with one
        landing spot they land one after another, the lowest first, the others waiting above it.

        A vehicle whose energy would not last until its turn lands where it is, now (said once).
        Silent vehicles and those with no known home get an RTL when the others are down: no
        one can watch them. Vehicles already on their way home by RTL (energy, a resumed
        mission) keep it: the others wait at the mission height, below the return layers, until
        those are over their homes, then take layers above theirs."""
        st, m = self.state, self.mission
        self.phase = "homecoming"
        group, later, returning = [], [], []
        for s in sorted(sysids, key=lambda s: st.uavs[s].index):
            u = st.uavs[s]
            if u.reachable and not u.airborne:
                self.rtl.add(s)  # on the ground already: nothing to do
            elif u.reachable and s in self.home_xy and math.isfinite(u.rel_alt) and math.isfinite(u.x):
                (returning if s in self.rtl else group).append(s)
            else:
                later.append(s)
        base = max((self._home_amsl(s) + m.uav.altitude_m for s in group), default=0.0)
        for s in returning:  # above their RTL layers (RTL_RETURN_ALT, set at preflight)
            base = max(base, self._home_amsl(s) + airspace.return_layer(st.uavs[s].index, m.uav.altitude_m))
        plan = airspace.plan_homecoming({s: self._amsl(s) for s in group}, {s: self.home_xy[s] for s in group}, base)
        hc = FleetReturn(why, plan, group, later, returning)
        self._homecoming = hc
        for s in group + later:
            if s not in self.rtl:
                self._stop_work(s, why)
        # Time to each one's touchdown (simulated seconds), for the energy check and the deadlines.
        climb = max((abs(plan.layer_amsl[s] - self._amsl(s)) / airspace.CLIMB_MPS for s in group), default=0.0)
        fly = max((math.dist((st.uavs[s].x, st.uavs[s].y), self.home_xy[s]) / m.uav.speed_mps for s in group),
                  default=0.0)  # fmt: skip
        descent = {s: plan.descent_m(s, self._home_amsl(s)) / DESCENT_MPS for s in group}
        down: dict[int, float] = {}  # touchdown per vehicle, lowest layer first (after[s] is below s)
        for s in sorted(group, key=plan.layer_amsl.get):
            down[s] = max((down[t] for t in plan.after[s]), default=climb + fly) + descent[s]
        touchdown = down.__getitem__

        hc.expected_s = max((touchdown(s) for s in group), default=0.0)
        hc.landing_s = hc.expected_s - climb - fly
        for s in list(group):
            need = touchdown(s) * m.uav.propulsion_power_w + m.energy_per_slot_j
            if self._energy_left(s) < need:
                log.warning("vehicle %d: its energy (%.0f kJ) does not last until its turn to land (%.0f s away): "
                            "landing where it is", s, self._energy_left(s) / 1e3, touchdown(s))  # fmt: skip
                self.links[s].land()
                hc.sent.add(s)
                self.store.event("land", f"{s} energy for its turn")
        shared = any(plan.after.values())
        log.info("coming home (%s): %d vehicles on layers %s m, %s", why, len(group),
                 "/".join(f"{plan.layer_amsl[s] - base:.0f}" for s in group),
                 "sharing landing spots: one after another" if shared else "landing together")  # fmt: skip
        hc.climb_s = climb
        if returning:
            hc.phase = "wait"
            far = max(math.dist((st.uavs[s].x, st.uavs[s].y), self.home_xy[s]) for s in returning)
            hc.deadline = time.monotonic() + self._wall(far / m.uav.speed_mps + 60.0)
            log.info("coming home: vehicles %s are returning already; the others wait for them", returning)
        else:
            self._climb(hc)
        self._next_home()

    def _climb(self, hc: FleetReturn) -> None:
        """Every vehicle of the group climbs (or descends) in place to its return layer."""
        st = self.state
        hc.phase = "climb"
        for s in hc.group:
            u = st.uavs[s]
            if s not in hc.sent and u.reachable and u.landed != "on_ground":
                self._goto_local(s, u.x, u.y, hc.plan.layer_amsl[s])
        hc.deadline = time.monotonic() + self._wall(hc.climb_s)

    def _goto_local(self, s: int, x: float, y: float, alt_amsl: float) -> None:
        lat, lon, _ = self.state.grid.frame.to_wgs84(x, y, 0.0)
        self.links[s].goto(float(lat), float(lon), float(alt_amsl))

    def _next_home(self) -> bool:
        """Advance the homecoming; True when every vehicle has been told to land or return."""
        hc = self._homecoming
        if hc is None:
            return True
        st, plan, now = self.state, hc.plan, time.monotonic()

        def gone(s: int) -> bool:  # nothing more to wait for
            u = st.uavs[s]
            return s in hc.sent or not u.reachable or u.landed == "on_ground"

        def at_layer(s: int) -> bool:
            return gone(s) or abs(self._amsl(s) - plan.layer_amsl[s]) <= 1.5

        def over_home(s: int) -> bool:
            u = st.uavs[s]
            here = math.dist((u.x, u.y), self.home_xy[s]) <= HOME_ARRIVAL_M and u.speed <= HOME_SETTLED_MPS
            return gone(s) or (at_layer(s) and here)

        def returned(s: int) -> bool:  # on its own RTL: over its home (descending) or down
            u = st.uavs[s]
            return not u.reachable or u.landed == "on_ground" or math.dist((u.x, u.y), self.home_xy[s]) <= 3.0

        if hc.phase == "wait":
            if not all(returned(s) for s in hc.returning) and now < hc.deadline:
                return False
            if late := [s for s in hc.returning if not returned(s)]:
                log.warning("vehicles %s are not home yet: the others climb to their layers anyway", late)
            self._climb(hc)
        if hc.phase == "climb":
            if not all(at_layer(s) for s in hc.group) and now < hc.deadline:
                return False
            late = [s for s in hc.group if not at_layer(s)]
            if late:
                log.warning("vehicles %s did not reach their return layers in time: flying home anyway", late)
            hc.phase = "fly"
            fly = max((math.dist((st.uavs[s].x, st.uavs[s].y), self.home_xy[s]) / self.mission.uav.speed_mps
                       for s in hc.group if not gone(s)), default=0.0)  # fmt: skip
            hc.deadline = now + self._wall(fly)
            hc.final = hc.deadline + self._wall(hc.landing_s) + self.opt.land_timeout_s
            for s in hc.group:
                if not gone(s):
                    self._goto_local(s, *self.home_xy[s], plan.layer_amsl[s])
        # Late: the others' arrival is no longer waited for; very late: nothing is (the batteries).
        late, very_late = now >= hc.deadline, now >= hc.final
        for s in hc.group:
            if s in hc.sent or (not over_home(s) and not late):
                continue
            below = [t for t in hc.group if plan.layer_amsl[t] < plan.layer_amsl[s]]
            arrived = late or all(over_home(t) for t in below)
            near = airspace.HORIZONTAL_FLOOR_M
            shares = [*plan.after[s], *(t for t in hc.returning if math.dist(self.home_xy[t], self.home_xy[s]) < near)]
            spot_free = all(st.uavs[t].landed == "on_ground" or not st.uavs[t].reachable for t in shares)
            if very_late or (arrived and spot_free):
                self.links[s].land()
                hc.sent.add(s)
                log.info("vehicle %d: landing at home (%s)", s, hc.why)
        for flag, what in ((late, "not over their homes in time: landing without waiting for them"),
                           (very_late, "landing spot still taken in time: landing anyway")):  # fmt: skip
            if flag and what not in hc.warned and not all(s in hc.sent for s in hc.group):
                hc.warned.add(what)
                log.warning("coming home: vehicles %s %s", [s for s in hc.group if s not in hc.sent], what)
        if not all(s in hc.sent for s in hc.group):
            return False
        if hc.later and not all(st.uavs[s].landed == "on_ground" or not st.uavs[s].reachable for s in hc.group):
            return False
        for s in hc.later:  # silent or homeless: the autopilot's own RTL, now that the others are down
            if s not in hc.sent:
                self.links[s].rtl()
                hc.sent.add(s)
                log.info("vehicle %d: return to launch (%s; %s)", s, hc.why,
                         "no telemetry" if not st.uavs[s].reachable else "home unknown")  # fmt: skip
        return True

    def _fleet_gone(self) -> bool:
        """No vehicle's telemetry for telemetry_timeout_s + fleet_giveup_s: give the mission up."""
        since = self._none_reachable_since
        return since is not None and time.monotonic() - since > self.opt.fleet_giveup_s

    def wait_landed(self) -> bool:
        """Until every vehicle the service flies home is on the ground (True), or the homecoming's
        deadline passes; then the live view says "landed" and shows where they are."""
        st = self.state
        down = self._wait(
            lambda: (
                self._next_home()
                and all(u.landed == "on_ground" for u in st.uavs.values() if u.reachable and not u.released)
            ),
            self.opt.land_timeout_s + (0.0 if self._homecoming is None else self._wall(self._homecoming.expected_s)),
        )
        self.phase = "landed" if down else "homecoming"
        for s, u in st.uavs.items():  # where each one ended, for `planner report`
            if math.isfinite(u.x) and math.isfinite(u.y):
                self.store.event("ended_at", f"{s} {u.x:.2f} {u.y:.2f} {u.rel_alt:.2f} {u.landed}")
        self.store.event("landed" if down else "not_landed", self.landing_text())
        if self.web is not None:
            self._show()
        return down

    def landing_text(self) -> str:
        """Where the fleet ended, as this service's telemetry says: how many vehicles are on the
        ground within AT_HOME_M of their homes (plus their GPS's stated accuracy, twice: the home
        and the landing are two estimates), which are not and where, and the least battery left.
        The simulator's ``landing_text`` says the same from the vehicles' true positions."""
        st = self.state
        heard = [u for u in st.uavs.values() if u.alive or u.lost or u.link_lost]
        away = []
        for u in heard:
            home = self.home_xy.get(u.sysid)
            d = math.dist((u.x, u.y), home) if home is not None and math.isfinite(u.x) else math.nan
            if not u.reachable:
                away.append(f"{u.sysid} silent")
            elif u.landed != "on_ground":
                away.append(f"{u.sysid} in the air")
            elif not d <= AT_HOME_M + 2 * u.h_acc:  # an unknown home is not at home either
                away.append(f"{u.sysid} " + ("home unknown" if math.isnan(d) else f"{d:.1f} m from home"))
        batteries = [u.battery_pct for u in heard if u.battery_pct >= 0]
        return (f"landed at home: {len(heard) - len(away)} of {len(heard)} vehicles"
                + (f" (not: {', '.join(away)})" if away else "")
                + (f"; least battery left {min(batteries):.0f} %" if batteries else ""))  # fmt: skip
