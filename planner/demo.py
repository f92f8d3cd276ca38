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
from policies.planning import Planner
from sim_bridge.bus import DEFAULT_PREFIX, Keys, open_session
from sim_bridge.mission import Mission
from sim_bridge.zenoh_auth import write_local_auth

log = logging.getLogger("planner")


def _endpoint(zenoh: int | str) -> str:
    """A zenoh endpoint from an endpoint, or from a loopback TCP port."""
    return f"tcp/127.0.0.1:{zenoh}" if isinstance(zenoh, int) else zenoh


def start_simulator(mission_path: str, speedup: float, seed: int, base_port: int, zenoh: int | str,
                    extra: list[str] | None = None) -> subprocess.Popen:  # fmt: skip
    """``planner sim`` in its own process, listening on ``zenoh`` (an endpoint, or a loopback port)."""
    cmd = [sys.executable, "-m", "planner.cli", "sim", "--mission", str(mission_path), "--speedup", f"{speedup:g}",
           "--seed", str(seed), "--base-port", str(base_port), "--base-client-port", str(base_port + 1000),
           "--zenoh", _endpoint(zenoh), *(extra or [])]  # fmt: skip
    env = dict(os.environ, PYTHONUNBUFFERED="1")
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


def plot_flight(service: PlannerService, path: Path) -> Path:
    """UAV tracks over the final coverage map, with the users coloured by the data they still hold."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    m, st = service.mission, service.state
    L, H, W = m.area.cell_m, m.area.rows, m.area.cols
    fig, ax = plt.subplots(figsize=(7, 7))
    ax.imshow(st.captured, origin="lower", extent=(0, W * L, 0, H * L), cmap="Greens", vmin=0, vmax=1.6, alpha=0.8)
    for k in range(W + 1):
        ax.axvline(k * L, color="w", lw=0.5)
    for k in range(H + 1):
        ax.axhline(k * L, color="w", lw=0.5)
    for s, track in service.tracks.items():
        if track:
            xy = np.array(track)
            ax.plot(xy[:, 0], xy[:, 1], "-o", ms=3, lw=1.5, label=f"UAV {s}")
    present = st.gu_present & st.gu_reported
    sc = ax.scatter(st.gu_pos[present, 0], st.gu_pos[present, 1], c=st.gu_data[present] / 1e6, cmap="autumn_r",
                    vmin=0, vmax=m.users.initial_data_mbit, s=25, edgecolors="k", linewidths=0.5, zorder=5)  # fmt: skip
    fig.colorbar(sc, ax=ax, fraction=0.046, pad=0.04, label="user data left (Mbit)")
    r0, c0 = m.uav.initial_cell
    ax.plot((c0 + 0.5) * L, (r0 + 0.5) * L, "k*", ms=14, label="launch")
    s = service.summary(service.last_slot)
    title = f"T = {s.completion_slot} slots" if s.success else "thresholds not met"
    ax.set_title(f"{m.mission.name}: {title}, C = {s.coverage:.2f}, R = {s.communication:.3f}")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_xlim(0, W * L)
    ax.set_ylim(0, H * L)
    ax.legend(loc="upper left", fontsize=7, ncol=2)
    fig.tight_layout()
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
    auth_dir: Path | None = None,
) -> tuple[Summary, Path]:
    """Fly ``planner`` (any planner: policies.planning.make_planner) against a fresh simulator.

    With ``auth_dir``, zenoh is authenticated: credentials and access control generated there
    (sim_bridge.zenoh_auth), so no other process on the machine can feed the planner."""
    keys = Keys(mission.mission.name, key_prefix)
    # Vehicles as strict as PX4, standing apart at launch as a real fleet would.
    extra = ["--strict", "--launch-spacing", "30", "--autopilot", autopilot, "--key-prefix", key_prefix]
    auth = write_local_auth(auth_dir, _endpoint(zenoh), mission.mission.name, key_prefix) if auth_dir else None
    if auth:
        extra += ["--zenoh-config", str(auth["sim"])]
    proc = start_simulator(mission_path, speedup, seed, base_port, zenoh, extra)
    try:
        _wait_started(proc)
        with open_session(connect=[_endpoint(zenoh)], config_file=auth and str(auth["planner"])) as session:
            vehicles = {i + 1: f"udpout:127.0.0.1:{base_port + i}" for i in range(mission.uav.count)}
            store = Store(db, mission)
            opts = ServiceOptions(speedup=speedup, slot_timeout_s=30.0)
            service = PlannerService(mission, planner, session, vehicles, store, opts, keys=keys, stop=stop)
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
    return summary, png
