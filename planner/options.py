"""What the planner service is told (:class:`ServiceOptions`) and what it reports (:class:`Summary`).

Apart from the slot loop (planner/service.py) so that a caller (``planner serve``, ``demo``, a
test) can build the one and read the other without the loop's imports.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal


@dataclass
class ServiceOptions:
    speedup: float = 1.0
    sync: Literal["sim", "timer"] = "sim"
    telemetry_timeout_s: float = 3.0
    preflight_timeout_s: float = 60.0
    slot_timeout_s: float | None = None  # sync=sim: give up waiting for the simulator after this
    max_slots: int | None = None  # default: the energy budget's slots
    land_timeout_s: float = 60.0
    tlog_dir: str | None = None  # a <mission>-uav<sysid>.tlog per vehicle here (None: no flight logs)
    tlog_append: bool = False  # a resumed mission adds to its logs
    signing_key: bytes | None = None  # MAVLink 2 signing of every command (sim_bridge.bus.mavlink.signing_key)
    #: With no vehicle's telemetry for this long (after telemetry_timeout_s), the mission is given
    #: up: every vehicle is sent home and the service stops (a SIGSTOP of a few seconds is not).
    fleet_giveup_s: float = 6.0
    #: One vehicle silent this long is given up: sent home (best effort) and no longer planned for.
    vehicle_giveup_s: float = 30.0
    #: How the zenoh session was configured, for the operator when no telemetry arrives.
    zenoh_endpoints: str = ""
    no_telemetry_warn_s: float = 5.0
    #: The reference planner that decides while the fleet makes no progress (a policy flying in a
    #: circle; policies.planners.protocol.StallGuard); None: the planner alone, whatever it does.
    fallback: str | None = "greedy"
    #: The simulator runs in lockstep (sync="sim"): wall time says nothing of a leg's progress, so
    #: a leg is late only when its vehicle never arrives; the time-up is ``lockstep_wait_s``.
    lockstep: bool = False
    lockstep_wait_s: float = 30.0
    #: A vehicle whose target goes unanswered after every retry of its link (4 x 0.5 s, and the
    #: mission-upload fallback where that applies), or is still unanswered after this many wall
    #: seconds, is declared lost (not commanded any more, flown around).
    command_timeout_s: float = 15.0
    #: Free-running: wall seconds of slack on top of a leg's flight time before its time is up.
    arrival_grace_s: float = 2.0
    #: A vehicle that refuses arming as not ready (its estimator still converging after boot, as
    #: real firmware does for tens of seconds) is asked again, once a second, for this long (wall s).
    arm_wait_s: float = 90.0


@dataclass
class Summary:
    mission: str
    slots: int
    completion_slot: int  # T, -1 when the thresholds were not met
    coverage: float  # C(T) (or at the end)
    communication: float  # R(T) (or at the end)
    success: bool
    energy_used_j: dict[int, float] = field(default_factory=dict)
    lost_vehicles: list[int] = field(default_factory=list)  # silent at the end (link lost or gone)
    users_left: int = 0  # users whose liveliness ended: counted with the data they held, never as served
    disputed_completions: int = 0  # completion claims that disagreed with what this service saw
    refused_inputs: dict[str, int] = field(default_factory=dict)
    command_stats: dict[str, int] = field(default_factory=dict)
    decision_latency_ms_p50: float = 0.0
    decision_latency_ms_p99: float = 0.0
    end_to_end_ms_p50: float = 0.0  # simulator's slot message on zenoh -> guided target on the wire
    end_to_end_ms_p99: float = 0.0
    max_rss_mb: float = 0.0
    separation: str = ""  # the simulator's minimum separation line, where one measured it (demo)
    landing: str = ""  # the simulator's line on where the vehicles ended (demo)
    fallback_slots: int = 0  # slots the fallback planner decided because the planner made no progress
    late_legs: int = 0  # legs whose vehicle was not at its target within the slot (or ever, in lockstep)
    missed_photos: int = 0  # cells a vehicle was sent to photograph that no photo of it covered
    missed_slots: int = 0  # slots the simulator closed while no service decided them (a restart, free-running)
    fidelity: str = ""  # the simulator's line on how its slots were closed, where one ran (demo)
    #: Per slot k (after it closed): [k, C, R] as this service counted them ...
    history: list[list[float]] = field(default_factory=list)
    #: ... and [k, C, R] as the simulator reported them (its truth), where one reports.
    truth: list[list[float]] = field(default_factory=list)
    #: Vehicles the service stopped commanding and flew around: sysid -> why ("hold -> posctl", a refusal).
    released: dict[int, str] = field(default_factory=dict)

    def text(self) -> str:
        t = f"T = {self.completion_slot} slots" if self.success else "thresholds NOT met"
        lines = [
            f"mission {self.mission}: {t}; C(T) = {self.coverage:.3f}, R(T) = {self.communication:.3f}, "
            f"{self.slots} slots flown",
            "energy used per UAV (kJ): "
            + ", ".join(f"{s}: {e / 1e3:.1f}" for s, e in sorted(self.energy_used_j.items())),
            f"decision latency p50 {self.decision_latency_ms_p50:.2f} ms, p99 {self.decision_latency_ms_p99:.2f} ms; "
            f"zenoh input to MAVLink command p50 {self.end_to_end_ms_p50:.2f} ms, p99 {self.end_to_end_ms_p99:.2f} ms; "
            f"memory {self.max_rss_mb:.0f} MB",
        ]
        if self.lost_vehicles:
            lines.append(f"lost vehicles: {self.lost_vehicles}")
        if self.users_left:
            lines.append(f"users that left (not served): {self.users_left}")
        if self.released:
            lines.append("not commanded, flown around: " + ", ".join(f"vehicle {s} ({why})" for s, why in
                                                                   sorted(self.released.items())))  # fmt: skip
        if self.refused_inputs:
            lines.append("refused inputs: " + ", ".join(f"{k} {v}" for k, v in sorted(self.refused_inputs.items())))
        if self.fallback_slots:
            lines.append(f"fallback planner decided {self.fallback_slots} slots (the planner made no progress)")
        lines.append(f"late legs {self.late_legs}, missed photos {self.missed_photos}"
                     + (f", missed slots {self.missed_slots}" if self.missed_slots else "")
                     + (f"; {self.fidelity}" if self.fidelity else ""))  # fmt: skip
        if self.separation:
            lines.append(self.separation)
        if self.landing:
            lines.append(self.landing)
        return "\n".join(lines)
