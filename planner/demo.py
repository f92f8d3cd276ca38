"""``planner demo``: the whole system on one machine, start to finish.

The simulator (``planner sim``: software UAVs, GU/channel simulator, telemetry bridge) runs as
a separate process, as it would on a real deployment; the planner service runs here, talks to
it only over zenoh and MAVLink, flies the mission to the end with the chosen planner (the
shipped policy by default), prints the summary and draws the flight. Everything it started
is stopped before it returns: the simulator process (SIGINT, then SIGKILL if it hangs),
every zenoh session and socket.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np

from planner.service import PlannerService, ServiceOptions, Summary
from planner.store import Store
from policies.planners.protocol import Planner
from sim_bridge.bus.auth import DEFAULT_MAX_RATE_HZ, add_rate_limits, write_local_auth
from sim_bridge.bus.contract import DEFAULT_PREFIX, Keys, open_session
from sim_bridge.bus.mavlink import SIGNING_ENV, signing_key
from sim_bridge.world.mission import LAUNCH_SPACING_M, Mission

log = logging.getLogger("planner")


def _endpoint(zenoh: int | str) -> str:
    """A zenoh endpoint from an endpoint, or from a loopback TCP port."""
    return f"tcp/127.0.0.1:{zenoh}" if isinstance(zenoh, int) else zenoh


def start_simulator(mission_path: str, speedup: float, seed: int, base_port: int, zenoh: int | str,
                    extra: list[str] | None = None, signing: str | None = None) -> subprocess.Popen:  # fmt: skip
    """``planner sim`` in its own process, listening on ``zenoh`` (an endpoint, or a loopback port)."""
    cmd = [sys.executable, "-m", "planner.cli", "sim", "--mission", str(mission_path), "--speedup", f"{speedup:g}",
           "--seed", str(seed), "--base-port", str(base_port),
           "--zenoh", _endpoint(zenoh), *(extra or [])]  # fmt: skip
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    if signing is not None:  # the passphrase by environment, never on a command line others can read
        env[SIGNING_ENV] = signing
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)


def stop_process(proc: subprocess.Popen, timeout: float = 10.0) -> str:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    return out or ""


def _wait_started(proc: subprocess.Popen, timeout: float = 60.0) -> None:
    """Block until the simulator reports it is up (its "simulating ..." line); if it exits first
    (a port in use, a bad mission), raise RuntimeError with its one-line reason."""
    import selectors
    import time

    deadline, seen = time.monotonic() + timeout, []
    with selectors.DefaultSelector() as sel:
        sel.register(proc.stdout, selectors.EVENT_READ)
        while sel.select(max(deadline - time.monotonic(), 0)):
            line = proc.stdout.readline()
            if line.startswith("simulating"):
                return
            if not line:  # it exited
                proc.wait()
                errors = [x for x in seen if "error" in x] or seen[-1:] or [f"exit status {proc.returncode}"]
                raise RuntimeError(f"the simulator did not start: {errors[-1].removeprefix('planner: error: ')}")
            seen.append(line.strip())
    raise RuntimeError(f"the simulator did not start within {timeout:.0f} s")


def tlog_track(path: str | Path, sysid: int, grid) -> np.ndarray:
    """(n, 4) wall time, x east, y north, height above the origin of vehicle ``sysid``, from the
    GLOBAL_POSITION_INT frames of its flight log: the whole flight, take-off and return included."""
    from pymavlink import mavutil

    rows = []
    log = mavutil.mavlink_connection(str(path))
    try:
        while (msg := log.recv_match(type="GLOBAL_POSITION_INT")) is not None:
            if msg.get_srcSystem() == sysid:
                x, y, z = grid.frame.to_local(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3)
                rows.append((msg._timestamp, float(x), float(y), float(z)))
    finally:
        log.close()
    return np.array(rows, float).reshape(-1, 4)


def plot_flight(service: PlannerService, path: Path) -> Path:
    """The flight: tracks flown (from the flight logs, so take-off and return are there), slot
    cues along them, the final coverage and users; beside it C(t) and R(t) against the thresholds.

    Falls back on the commanded cell centres for a vehicle without a flight log."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    m, st = service.mission, service.state
    L, H, W = m.area.cell_m, m.area.rows, m.area.cols
    for link in service.links.values():
        link.flush_tlog()
    slots = np.array([(r[0], r[1], r[2], r[3]) for r in service.store.slots()], float).reshape(-1, 4)
    fig = plt.figure(figsize=(13, 6.6))
    ax = fig.add_axes((0.05, 0.08, 0.48, 0.84))
    cax = fig.add_axes((0.54, 0.08, 0.012, 0.84))  # the colour bar, apart from both panels
    cr = fig.add_axes((0.68, 0.55, 0.30, 0.37))
    ax.imshow(st.captured, origin="lower", extent=(0, W * L, 0, H * L), cmap="Greens", vmin=0, vmax=1.6, alpha=0.8)
    for k in range(W + 1):
        ax.axvline(k * L, color="w", lw=0.5)
    for k in range(H + 1):
        ax.axhline(k * L, color="w", lw=0.5)
    handles = []
    for k, s in enumerate(st.sysids):
        color = f"C{k % 10}"
        log = service.links[s].tlog
        track = tlog_track(log, s, st.grid) if log is not None and Path(log).exists() else np.zeros((0, 4))
        if len(track) >= 2:
            (h,) = ax.plot(track[:, 1], track[:, 2], "-", lw=1.3, color=color, label=f"UAV {s} (flown)")
            if len(slots):  # where the UAV was at each slot's start; every 5th numbered
                at = np.clip(np.searchsorted(track[:, 0], slots[:, 1]), 0, len(track) - 1)
                ax.plot(track[at, 1], track[at, 2], "o", ms=2.5, color=color)
                for slot, i in zip(slots[:, 0].astype(int), at, strict=True):
                    if slot % 5 == 0:
                        ax.annotate(str(slot), (track[i, 1], track[i, 2]), fontsize=6, color=color,
                                    xytext=(3, 3), textcoords="offset points")  # fmt: skip
        elif service.tracks[s]:
            xy = np.array(service.tracks[s])
            (h,) = ax.plot(xy[:, 0], xy[:, 1], "-o", ms=3, lw=1.5, color=color, label=f"UAV {s} (commanded)")
        else:
            continue
        handles.append(h)
    present = st.gu_present & st.gu_reported
    data0 = m.users.initial_data_mbit
    sc = ax.scatter(st.gu_pos[present, 0], st.gu_pos[present, 1], c=st.gu_data[present] / 1e6, cmap="autumn_r",
                    vmin=0, vmax=data0, s=25, edgecolors="k", linewidths=0.5, zorder=5)  # fmt: skip
    bar = fig.colorbar(sc, cax=cax)
    bar.set_ticks([0, data0 / 2, data0])
    bar.set_ticklabels(["0 (all sent)", f"{data0 / 2:g}", f"{data0:g} (start)"])
    bar.set_label("user data left at the end (Mbit)")
    r0, c0 = m.uav.initial_cell
    (launch,) = ax.plot((c0 + 0.5) * L, (r0 + 0.5) * L, "k*", ms=14, label="launch cell", zorder=6)
    homes = [ax.plot(*service.home_xy[s], "^", ms=7, color=f"C{k % 10}", mec="k", mew=0.6, zorder=7,
                     label="homes")[0] for k, s in enumerate(st.sysids) if s in service.home_xy]  # fmt: skip
    handles += homes[:1]  # each vehicle's own home, its launch spot (they stand apart)
    summ = service.summary(service.last_slot)
    title = f"T = {summ.completion_slot} slots" if summ.success else "thresholds not met"
    ax.set_title(f"{m.mission.name}: {title}, C = {summ.coverage:.2f}, R = {summ.communication:.3f}")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_xlim(-0.5 * L, (W + 0.5) * L)
    ax.set_ylim(-0.5 * L, (H + 0.5) * L)
    ax.set_aspect("equal")
    fig.legend(handles=[*handles, launch], loc="lower left", bbox_to_anchor=(0.68, 0.08), fontsize=8, ncol=2,
               title="tracks (dots: slot starts, every 5th numbered)", title_fontsize=8)  # fmt: skip
    if len(slots):
        cr.plot(slots[:, 0], slots[:, 2], color="C0", label="C(t)")
        cr.plot(slots[:, 0], slots[:, 3], color="C1", label="R(t)")
    cr.axhline(m.task.rho_c, color="C0", ls="--", lw=0.8)
    cr.axhline(m.task.rho_r, color="C1", ls="--", lw=0.8)
    if summ.success:
        cr.axvline(summ.completion_slot, color="k", ls=":", lw=0.8, label=f"T = {summ.completion_slot}")
    cr.set_xlabel("slot")
    cr.set_ylim(0, 1.02)
    cr.set_title("coverage and communication (dashed: thresholds)", fontsize=9)
    if cr.get_legend_handles_labels()[0]:  # a flight stopped before its first slot has no curve yet
        cr.legend(fontsize=7, loc="lower right")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def run_demo(
    mission: Mission,
    mission_path: str,
    planner: Planner,
    speedup: float,
    seed: int,
    base_port: int,
    zenoh: int | str,
    db: str,
    png: Path,
    stop: threading.Event | None = None,
    autopilot: str = "px4",
    key_prefix: str = DEFAULT_PREFIX,
    signing: str | None = None,
    web=None,
    auth_dir: Path | None = None,
    fallback: str | None = "greedy",
    lockstep: bool = True,
    firmware: str | None = None,
    sitl: str | None = None,
    zenoh_config: str | None = None,
) -> tuple[Summary, Path]:
    """Fly ``planner`` (any planner: policies.registry.make_planner) against a fresh simulator.

    With ``auth_dir``, zenoh is authenticated: credentials and access control generated there
    (sim_bridge.bus.auth), so no other process on the machine can feed the planner. With
    ``zenoh_config`` both sides open zenoh by that file instead (a router, TLS: its own rules)."""
    keys = Keys(mission.mission.name, key_prefix)
    if firmware:  # real autopilots (sim_bridge.vehicles.firmware): their own clock, their own ports
        from sim_bridge.vehicles.firmware import fleet_firmwares, service_urls

        extra = ["--firmware", firmware, "--key-prefix", key_prefix, *(["--sitl", sitl] if sitl else [])]
        urls = service_urls(fleet_firmwares(firmware, mission.uav.count), base_port)
        lockstep = False
    else:
        # Vehicles as strict as PX4, standing apart at launch as a real fleet would.
        extra = ["--strict", "--launch-spacing", f"{LAUNCH_SPACING_M:g}", "--autopilot", autopilot, "--key-prefix",
                 key_prefix]  # fmt: skip
        urls = [f"udpout:127.0.0.1:{base_port + i}" for i in range(mission.uav.count)]
    if lockstep:  # simulated time runs only while the slot's targets are flown: the model's episode
        extra.append("--lockstep")
    auth = None
    if auth_dir and not zenoh_config:
        auth = write_local_auth(auth_dir, _endpoint(zenoh), mission.mission.name, key_prefix)
        # and per-publisher rate limits at the hub, as `planner zenoh-auth` writes them
        add_rate_limits(auth, keys.root, mission.uav.count, mission.users.count, DEFAULT_MAX_RATE_HZ)
    planner_config = str(auth["planner"]) if auth else zenoh_config
    if auth or zenoh_config:
        extra += ["--zenoh-config", str(auth["sim"]) if auth else zenoh_config]
    proc = start_simulator(mission_path, speedup, seed, base_port, zenoh, extra, signing=signing)
    try:
        _wait_started(proc, timeout=180.0 if firmware else 60.0)  # firmware: every heartbeat first
        with open_session(connect=[_endpoint(zenoh)], config_file=planner_config) as session:
            vehicles = {i + 1: url for i, url in enumerate(urls)}
            store = Store(db, mission)
            opts = ServiceOptions(speedup=speedup, slot_timeout_s=30.0, tlog_dir=str(Path(db).parent),
                                  signing_key=None if signing is None else signing_key(signing),
                                  fallback=fallback, lockstep=lockstep)  # fmt: skip
            service = PlannerService(mission, planner, session, vehicles, store, opts, keys=keys, stop=stop)
            service.web = web  # a planner.web.LiveView, or None
            try:
                service.start()
                summary = service.run()
                service.wait_landed()
                plot_flight(service, png)
            finally:
                service.close()
                store.close()
    finally:
        out = stop_process(proc)
        if proc.returncode not in (0, 130, 2, -signal.SIGINT):
            log.warning("simulator exited with %s:\n%s", proc.returncode, out[-2000:])
    summary.separation = next((line for line in out.splitlines() if line.startswith("minimum separation")), "")
    summary.landing = next((line for line in out.splitlines() if line.startswith("landed at home")), "")
    summary.fidelity = next((line for line in out.splitlines() if line.startswith("slots: ")), "")
    return summary, png
