"""The commands that fly or serve a mission: ``sim``, ``serve``, ``bridge``, ``router``,
``zenoh-auth`` and ``demo`` (all of them at once, on one machine)."""

from __future__ import annotations

import argparse
import json
import re
from collections.abc import Callable
from pathlib import Path

from planner.cli.common import (
    DEFAULT_ZENOH,
    CliError,
    _add,
    _add_log_args,
    _add_planner_args,
    _add_zenoh_args,
    _demo_endpoint,
    _demo_speedup,
    _linger,
    _live_view,
    _nonneg_float,
    _planner,
    _port,
    _positive_float,
    _positive_int,
    _probability,
    _setup_logging,
    _signing,
    _signing_key,
    _stop_on_signals,
    _zenoh_endpoints,
)
from sim_bridge.bus.auth import DEFAULT_MAX_RATE_HZ
from sim_bridge.world.mission import LAUNCH_SPACING_M, load_mission


def add_commands(command: Callable[[str, str], argparse.ArgumentParser]) -> None:
    """Add this module's commands; ``command(name, text)`` makes one sub-parser."""

    sm = command("sim", "run the simulated world: MAVLink UAVs, GU/channel simulator, telemetry bridge")
    _add(sm, "--mission", required=True)
    _add(sm, "--speedup", default=1.0)
    _add(sm, "--seed")
    _add(sm, "--base-port")
    sm.add_argument("--strict", action="store_true",
                    help="vehicles behave as PX4 does (default cruise 5 m/s, ...; docs/AUTOPILOTS.md)")  # fmt: skip
    sm.add_argument("--launch-spacing", type=_nonneg_float, default=LAUNCH_SPACING_M,
                    help="launch spots this far apart in the launch cell, m (0: all on its centre, where they land "
                    "one after another; 20 m or more apart they land together, as planner demo's)")  # fmt: skip
    _add(sm, "--autopilot")
    sm.add_argument("--base-client-port", type=_port, default=None,
                    help="where UAV 1 sends first (default: 14540 at base 14580, else the base + 700)")  # fmt: skip
    _add_zenoh_args(sm, legacy="--zenoh-listen", extra="--zenoh-connect")
    _add(sm, "--key-prefix")
    _add(sm, "--signing-key")
    sm.add_argument("--drop-rate", type=_probability, default=0.0, help="simulated MAVLink packet loss, 0 <= p < 1")
    sm.add_argument("--duration", type=_positive_float, help="stop after this many seconds (default: at Ctrl-C)")
    sm.add_argument("--lockstep", action="store_true",
                    help="simulated time runs only while the planner's targets of a slot are flown (as PX4 SITL "
                    "with its simulator): the served mission is the world model's episode of --seed at any speed "
                    "and load; the planner must say so too (serve --lockstep)")  # fmt: skip
    _add(sm, "--firmware")
    _add(sm, "--sitl")
    sm.add_argument(
        "--heartbeat-timeout",
        type=_positive_float,
        default=60.0,
        metavar="S",
        help="--firmware: every vehicle must heartbeat within this many seconds of its start",
    )
    sm.add_argument("--lockstep-timeout", type=_positive_float, default=30.0, metavar="S",
                    help="how long a silent (or restarting) planner is waited for before the lockstep is released "
                    "to the wall clock (and, free-running, before a planner that spoke the handshake is no "
                    "longer waited for)")  # fmt: skip
    sm.set_defaults(func=_cmd_sim)
    sv = command("serve", "run the planner service against MAVLink vehicles and zenoh")
    _add(sv, "--mission", required=True)
    _add_planner_args(sv, "the mission's shipped hdwdrl policy", fallback="greedy")
    _add(sv, "--seed", help="seed of a planner that draws (random)")
    sv.add_argument(
        "--vehicles", nargs="+", metavar="URL",
        help="pymavlink connection per UAV (default: udpout:127.0.0.1:<--base-port>+i, as `planner sim` listens)",
    )  # fmt: skip
    _add(sv, "--base-port", help="UDP port of UAV 1's MAVLink where --vehicles is not given (PX4 SITL: 14580); "
         "UAV i: +i-1")  # fmt: skip
    sv.add_argument("--sysids", type=_positive_int, nargs="+", help="system id of each vehicle (default: 1..M)")
    _add_zenoh_args(sv, legacy="--zenoh-connect", extra="--zenoh-listen")
    _add(sv, "--key-prefix")
    _add(sv, "--signing-key")
    _add(sv, "--web")
    _add(sv, "--web-host")
    _add(sv, "--web-tiles")
    sv.add_argument("--db", metavar="FILE", help="SQLite file of the mission (default: runs/<mission>.sqlite)")
    sv.add_argument("--fresh", action="store_true", help="delete the database first")
    sv.add_argument("--resume", action="store_true", help="continue the mission the database holds (same simulator)")
    sv.add_argument("--sync", choices=["sim", "timer"], default="sim", help="slot clock: the simulator's or our own")
    _add(sv, "--speedup", default=1.0, help="time warp of the vehicles' flight (the slot's length and time-up)")
    sv.add_argument("--lockstep", action="store_true",
                    help="the simulator runs in lockstep (sim --lockstep): a leg is late only when its vehicle "
                    "never arrives, whatever the wall clock says")  # fmt: skip
    sv.add_argument(
        "--slot-timeout",
        type=_positive_float,
        default=120.0,
        help="give up after this many seconds without a slot from the simulator",
    )
    sv.add_argument("--preflight-timeout", type=_positive_float, default=60.0, metavar="S",
                    help="wait this long for every vehicle's telemetry, and again for each one to climb after its "
                    "take-off, before flying without it (real vehicles may need longer for a GPS fix)")  # fmt: skip
    _add(sv, "--json")
    _add_log_args(sv)
    sv.set_defaults(func=_cmd_serve)
    br = command("bridge", "republish MAVLink vehicles (any: PX4 SITL, real ones) on zenoh")
    _add(br, "--mission", required=True, help="mission file or shipped name (its name is the zenoh key prefix)")
    br.add_argument(
        "--vehicles",
        nargs="+",
        required=True,
        metavar="URL",
        help="pymavlink connection per vehicle, not the planner's (PX4 SITL: udpout:127.0.0.1:14280+i)",
    )
    _add_zenoh_args(br, legacy="--zenoh-connect", extra="--zenoh-listen")
    _add(br, "--key-prefix")
    _add(br, "--signing-key")
    _add_log_args(br)
    br.set_defaults(func=_cmd_bridge)
    rt = command("router", "a zenoh router: a site's hub; connected routers join sites (docs/DEPLOYMENT.md)")
    rt.add_argument("--listen", nargs="*", default=[], metavar="ENDPOINT", help="endpoints to listen on")
    rt.add_argument("--connect", nargs="*", default=[], metavar="ENDPOINT", help="other routers to connect to")
    _add(rt, "--zenoh-config")
    rt.set_defaults(func=_cmd_router)
    za = command("zenoh-auth", "credentials and access control for a mission's zenoh, as config files "
                 "(one hub, or two sites' routers: docs/RELIABILITY.md, docs/DEPLOYMENT.md)")  # fmt: skip
    _add(za, "--mission", required=True)
    _add(za, "--out", required=True)
    za.add_argument("--endpoint", type=_endpoint_arg, default=DEFAULT_ZENOH,
                    help=f"the hub's endpoint: the simulator listens there (default {DEFAULT_ZENOH})")  # fmt: skip
    za.add_argument("--sites", type=_endpoint_arg, nargs=2, metavar=("ROUTER_A", "ROUTER_B"),
                    help="two sites instead: the endpoints of router A (field) and router B (operations)")  # fmt: skip
    za.add_argument("--tls", action="store_true",
                    help="mutual TLS (a mission CA and a certificate per user) instead of passwords; needs tls/ "
                    "endpoints")  # fmt: skip
    za.add_argument("--max-rate", type=_nonneg_float, default=DEFAULT_MAX_RATE_HZ, metavar="HZ",
                    help="per publisher and key, at most HZ messages a second pass the hub or routers (streams: "
                    "status, plans, telemetry, users' reports; 0: no limit)")  # fmt: skip
    _add(za, "--key-prefix")
    za.set_defaults(func=_cmd_zenoh_auth)
    dm = command("demo", "simulator + bridge + service on a mission, to the end, with a flight plot")
    _add(dm, "--mission", default="paper-default")
    _add_planner_args(dm, "the mission's shipped hdwdrl policy", fallback="greedy")
    _add(
        dm,
        "--speedup",
        default=None,
        help="time warp (simulated seconds per wall-clock second) (default: 50; "
        "--firmware ardupilot-sitl: 5; px4-sitl and mixed: 1, as PX4's SIH runs in real time only)",
    )
    _add(dm, "--seed")
    _add(dm, "--base-port")
    _add(dm, "--zenoh")
    _add(dm, "--zenoh-config", help="a zenoh JSON5 configuration file for both the simulator and the service (a "
         "router, TLS, ...) instead of the demo's own passwords on loopback")  # fmt: skip
    dm.add_argument("--zenoh-port", type=_port, help="deprecated: use --zenoh tcp/127.0.0.1:PORT")
    _add(dm, "--key-prefix")
    _add(dm, "--signing-key")
    _add(dm, "--web")
    _add(dm, "--web-host")
    _add(dm, "--web-tiles")
    _add(dm, "--autopilot")
    _add(dm, "--out", default="runs/demo", help="output folder: flight plot and mission database")
    _add(dm, "--firmware")
    _add(dm, "--sitl")
    dm.add_argument("--free-running", action="store_true",
                    help="no lockstep: simulated time follows the wall clock, as real vehicles fly (default: "
                    "lockstep, the flight is the world model's episode of --seed)")  # fmt: skip
    _add(dm, "--json")
    _add_log_args(dm)
    dm.set_defaults(func=_cmd_demo)


def _cmd_sim(args: argparse.Namespace) -> int:
    import time

    from sim_bridge.bus.contract import ZenohError
    from sim_bridge.simulator import SimulatedWorld
    from sim_bridge.vehicles.firmware import FirmwareError, FirmwareFleet, fleet_firmwares

    mission = load_mission(args.mission)
    fleet = None
    if args.firmware:  # real autopilots (SITL) instead of the software vehicles
        if args.lockstep:
            raise CliError("--lockstep needs the software vehicles: real firmware runs on its own clock")
        try:
            kinds = fleet_firmwares(args.firmware, mission.uav.count)
            fleet = FirmwareFleet(mission, kinds, speedup=args.speedup, base_port=args.base_port,
                                  sitl={k: args.sitl for k in set(kinds)} if args.sitl else None)  # fmt: skip
        except FirmwareError as exc:
            raise CliError(str(exc)) from None
    stop = _stop_on_signals()
    world = SimulatedWorld(
        mission,
        speedup=args.speedup,
        seed=args.seed,
        base_port=args.base_port,
        base_client_port=args.base_client_port,  # None: SimulatedWorld's port_layout
        zenoh_listen=tuple(_zenoh_endpoints(args)),
        zenoh_connect=tuple(args.zenoh_connect),
        zenoh_config=args.zenoh_config,
        drop_rate=args.drop_rate,
        strict=args.strict,
        launch_spacing_m=args.launch_spacing,
        autopilot=args.autopilot,
        prefix=args.key_prefix,
        signing_key=_signing_key(args),
        lockstep=args.lockstep,
        lockstep_timeout_s=args.lockstep_timeout,
        fleet=fleet,
        heartbeat_timeout_s=args.heartbeat_timeout,
    )
    try:
        world.start()
    except OSError as exc:
        raise CliError(f"cannot start the simulator: {exc.strerror or exc}") from None
    except ZenohError as exc:
        raise CliError(str(exc)) from None
    except FirmwareError as exc:  # a firmware that does not start or answer: its one line (all stopped)
        raise CliError(str(exc)) from None
    try:
        zenoh = " ".join(_zenoh_endpoints(args)) or args.zenoh_config
        print(f"simulating {mission.mission.name}: {mission.uav.count} UAVs, {mission.users.count} users, "
              f"speedup {args.speedup:g}, zenoh {zenoh}", flush=True)  # fmt: skip
        for v in world.fleet:
            print(f"  UAV {v.sysid}: {v.connection_help()}", flush=True)
        t0 = time.monotonic()
        while not stop.wait(1.0):
            print(f"t {time.monotonic() - t0:6.1f} s  {world.status_line()}", flush=True)
            if args.duration and time.monotonic() - t0 >= args.duration:
                break
    finally:
        world.stop()
    print(world.separation.text(), flush=True)
    print(world.landing_text(), flush=True)
    print(world.fidelity_text(), flush=True)
    print("simulator stopped", flush=True)
    return 130 if stop.is_set() else 0


def _cmd_bridge(args: argparse.Namespace) -> int:
    from sim_bridge.bus.bridge import run_bridge
    from sim_bridge.bus.contract import Keys, ZenohError
    from sim_bridge.bus.mavlink import ConnectionFailed

    _setup_logging(args)
    mission = load_mission(args.mission)
    stop = _stop_on_signals()
    try:
        rc = run_bridge(Keys(mission.mission.name, args.key_prefix), args.vehicles, stop, listen=args.zenoh_listen,
                        connect=_zenoh_endpoints(args), config_file=args.zenoh_config,
                        signing_key=_signing_key(args))  # fmt: skip
    except (ConnectionFailed, ZenohError) as exc:
        raise CliError(str(exc)) from None
    return 130 if stop.is_set() else rc


def _cmd_router(args: argparse.Namespace) -> int:
    from sim_bridge.bus.contract import ZenohError, open_session

    if not args.listen and not args.zenoh_config:
        raise CliError("give --listen ENDPOINT (or a --zenoh-config file)")
    stop = _stop_on_signals()
    try:
        session = open_session(listen=args.listen, connect=args.connect, mode="router", config_file=args.zenoh_config)
    except ZenohError as exc:
        raise CliError(str(exc)) from None
    with session:
        to = f"; connected to {', '.join(args.connect)}" if args.connect else ""
        print(f"zenoh router {session.zid()} listening on {', '.join(args.listen) or 'its config'}{to}", flush=True)
        while not stop.wait(0.5):
            pass
    return 130


def _endpoint_arg(text: str) -> str:
    """A zenoh endpoint such as tcp/127.0.0.1:7447 (protocol, host, port 1-65535)."""
    m = re.fullmatch(r"(tcp|udp|tls|quic)/(\[[0-9a-fA-F:]+\]|[A-Za-z0-9.-]+):(\d{1,5})", text)
    if not m or not 0 < int(m[3]) < 65536:
        raise argparse.ArgumentTypeError(f"not a zenoh endpoint: {text!r} (e.g. tcp/127.0.0.1:7447)")
    return text


def _cmd_zenoh_auth(args: argparse.Namespace) -> int:
    from sim_bridge.bus.auth import add_rate_limits, write_local_auth, write_sites_auth
    from sim_bridge.bus.contract import Keys

    mission = load_mission(args.mission)
    try:
        if args.sites:
            files = write_sites_auth(args.out, *args.sites, mission.mission.name, args.key_prefix, tls=args.tls)
        else:
            files = write_local_auth(args.out, args.endpoint, mission.mission.name, args.key_prefix, tls=args.tls)
        if args.max_rate > 0:
            root = Keys(mission.mission.name, args.key_prefix).root
            add_rate_limits(files, root, mission.uav.count, mission.users.count, args.max_rate)
    except (OSError, ValueError) as exc:
        raise CliError(str(exc)) from None
    for name, path in files.items():
        print(f"{name}: --zenoh-config {path}")
    return 0


def _cmd_serve(args: argparse.Namespace) -> int:
    from dataclasses import asdict

    from planner.service import PlannerService, ServiceError, ServiceOptions
    from planner.store import DatabaseLock, Store, StoreError
    from sim_bridge.bus.contract import Keys, ZenohError, open_session

    _setup_logging(args)
    mission = load_mission(args.mission)
    planner, _ = _planner(args, mission)
    conns = args.vehicles or [f"udpout:127.0.0.1:{args.base_port + i}" for i in range(mission.uav.count)]
    sysids = args.sysids or list(range(1, len(conns) + 1))
    if len(sysids) != len(conns):
        raise CliError(f"{len(conns)} --vehicles but {len(sysids)} --sysids")
    if len(set(sysids)) != len(sysids) or max(sysids) > 255:
        raise CliError(f"--sysids must be distinct MAVLink system ids (1..255), got {sysids}")
    if len(conns) != mission.uav.count:
        raise CliError(f"mission '{mission.mission.name}' has {mission.uav.count} UAVs, {len(conns)} vehicles given")
    from planner.mavlink_out import connection_error

    for c in conns:
        if (why := connection_error(c)) is not None:
            raise CliError(f"--vehicles {c!r}: {why}")
    db = Path(args.db or f"runs/{mission.mission.name}.sqlite")
    if args.resume and not db.exists():
        raise CliError(
            f"--resume: {db} does not exist, so there is no mission to continue (without --resume a new one starts)"
        )
    try:
        lock = DatabaseLock(db).acquire()  # before --fresh: never delete a database another service flies
    except StoreError as exc:
        raise CliError(str(exc)) from None
    if args.fresh:
        for suffix in ("", "-wal", "-shm"):
            Path(str(db) + suffix).unlink(missing_ok=True)
    try:
        store = Store(db, mission)
    except StoreError as exc:
        raise CliError(f"{exc}; use another --db or --fresh") from None
    last, done = store.last_slot, store.completed_slot
    if done is not None or (last >= 0 and not args.resume):
        store.close()
        if done is not None:
            raise CliError(f"{db}: that mission was completed at slot {done}; --fresh to fly it again")
        raise CliError(f"{db} holds a mission flown to slot {last}: --resume to continue it, --fresh to start over")
    endpoints = _zenoh_endpoints(args)
    opts = ServiceOptions(speedup=args.speedup, sync=args.sync, slot_timeout_s=args.slot_timeout,
                          preflight_timeout_s=args.preflight_timeout,
                          tlog_dir=str(db.parent), tlog_append=args.resume, signing_key=_signing_key(args),
                          fallback=None if args.fallback == "none" else args.fallback, lockstep=args.lockstep,
                          zenoh_endpoints=", ".join(endpoints) or str(args.zenoh_config))  # fmt: skip
    try:
        view = _live_view(args, mission)  # a taken web port: refused before anything connects
        session = open_session(connect=endpoints, listen=args.zenoh_listen, config_file=args.zenoh_config)
    except (ZenohError, CliError) as exc:
        store.close()
        lock.release()
        if isinstance(exc, ZenohError) and view is not None:
            view.close()
        raise CliError(str(exc)) from None
    stop = _stop_on_signals()
    with session:
        service = PlannerService(mission, planner, session, dict(zip(sysids, conns, strict=True)), store, opts,
                                 keys=Keys(mission.mission.name, args.key_prefix), stop=stop)  # fmt: skip
        service.web = view
        try:
            service.start()
            summary = service.run()
            if not stop.is_set():
                service.wait_landed()
                summary.landing = service.landing_text()
        except BaseException as exc:
            if view is not None:
                view.close()
            if isinstance(exc, ServiceError):
                raise CliError(str(exc)) from None
            raise
        finally:
            service.close()
            store.close()
            lock.release()
    print(json.dumps(asdict(summary)) if args.json else summary.text(), flush=True)
    stopped = stop.is_set()
    if view is not None:
        _linger(view, stop)
        view.close()
    return 130 if stopped else 0 if summary.success else 1


def _cmd_demo(args: argparse.Namespace) -> int:
    from dataclasses import asdict

    from planner.demo import run_demo

    _setup_logging(args)
    mission = load_mission(args.mission)
    out = Path(args.out)
    db = out / f"{mission.mission.name}-demo.sqlite"
    planner, _ = _planner(args, mission)
    args.speedup = _demo_speedup(args)
    for suffix in ("", "-wal", "-shm"):
        Path(str(db) + suffix).unlink(missing_ok=True)
    stop = _stop_on_signals()
    view = _live_view(args, mission)
    try:
        summary, png = run_demo(mission, str(args.mission), planner, args.speedup, args.seed, args.base_port,
                                _demo_endpoint(args), str(db), out / f"{mission.mission.name}-flight.png",
                                stop, autopilot=args.autopilot, key_prefix=args.key_prefix,
                                signing=_signing(args), web=view, auth_dir=out / "zenoh-auth",
                                zenoh_config=args.zenoh_config,
                                fallback=None if args.fallback == "none" else args.fallback,
                                lockstep=not args.free_running, firmware=args.firmware, sitl=args.sitl)  # fmt: skip
    except BaseException as exc:
        if view is not None:
            view.close()
        if isinstance(exc, RuntimeError):  # the simulator did not start: its own one-line reason
            raise CliError(str(exc)) from None
        raise
    if args.json:
        print(json.dumps({**asdict(summary), "flight_plot": str(png), "database": str(db)}), flush=True)
    else:
        print(summary.text())
        print(f"flight plot: {png}; mission database: {db}")
        print(f"as QGroundControl plans: planner export-plan --mission {args.mission} --db {db}")
        print(f"as one page: planner report --mission {args.mission} --db {db}", flush=True)
    stopped = stop.is_set()
    if view is not None:
        _linger(view, stop)
        view.close()
    return 130 if stopped else 0 if summary.success else 1
