"""The ``planner`` command line: one sub-command per use of the project.

Every user error (a broken mission file, an unknown method, a bad number) ends in one line
on stderr and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

from policies.errors import CheckpointError
from sim_bridge.mission import MissionError, load_mission


class CliError(Exception):
    """A user error found after parsing; printed as one line."""


class _Parser(argparse.ArgumentParser):
    """argparse prints the usage block before an error; an operator wants just the error."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")


def _number(kind: type, low: float, strict: bool):
    """An argparse type: a number of ``kind`` above ``low`` (or at least ``low``), one-line errors."""
    word = "an integer" if kind is int else "a number"
    rule = "must be positive" if strict else "must not be negative"

    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not {word}: {text!r}") from None
        if not (v > low if strict else v >= low):
            raise argparse.ArgumentTypeError(f"{rule}, got {v}")
        return v

    return parse


_positive_int = _number(int, 0, strict=True)
_nonneg_int = _number(int, 0, strict=False)
_positive_float = _number(float, 0.0, strict=True)


def _seed(text: str) -> int:
    v = _nonneg_int(text)
    if v >= 2**32:
        raise argparse.ArgumentTypeError(f"must be below 2**32, got {v}")
    return v


def _probability(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not 0.0 <= v < 1.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 1), got {v}")
    return v


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from planner.evaluate import format_summary, run_episodes, summarise
    from policies.methods import METHODS
    from policies.reference import PLANNERS, make_planner

    mission = load_mission(args.mission)
    if args.method is None and args.policy is None:
        raise CliError("give --method or --policy")
    if args.policy is not None or args.method in METHODS:
        # The numpy policy: importing torch would be most of the run's time (policies/policy.py).
        from policies import checkpoint
        from policies.policy import LearnedPlanner
        path = args.policy or checkpoint.shipped(mission, args.method)
        if args.policy is None and not checkpoint.paths(path)[0].exists():
            raise CliError(f"no shipped {args.method} policy for mission '{mission.mission.name}'; give --policy PATH")
        agent, info = checkpoint.load_policy(path, mission)
        if args.method is not None and args.method != info["method"]:
            raise CliError(f"{path} is a {info['method']} policy, not {args.method}")
        planner = LearnedPlanner(agent, mission)
        name = info["method"]
    elif args.method in PLANNERS:
        planner, name = make_planner(args.method, seed=args.seed), args.method
    else:  # argparse's choices make this unreachable; kept as the one place that says so
        raise CliError(f"unknown method {args.method!r}")
    results = run_episodes(
        mission, planner, args.episodes, args.seed, progress=not args.json and sys.stderr.isatty(), full=args.full
    )
    summary = summarise(mission, name, args.seed, results)
    if args.policy is not None:
        summary["policy"] = str(args.policy)
    print(json.dumps(summary) if args.json else format_summary(summary))
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    from policies import checkpoint
    from policies.hdwdrl import Config, train

    mission = load_mission(args.mission)
    try:
        cfg = Config.from_mission(
            mission,
            args.method,
            seed=args.seed,
            episodes=args.episodes,
            eval_every=args.eval_every,
            eval_episodes=args.eval_episodes,
            train_until=args.train_until,
        )
    except ValueError as exc:
        raise CliError(str(exc)) from None
    out = Path(args.out)
    res = train(mission, cfg, out_dir=out, progress=sys.stderr.isatty() or args.progress)
    meta = {"trained_episodes": args.episodes, "seed": args.seed}
    pt = checkpoint.save(out / "policy.pt", res.agent, mission, meta)
    if res.best is not None:
        checkpoint.save(out / "best.pt", res.best, mission, {**meta, "selected_at_episode": res.best_episode})
    last = res.episodes[-1]
    print(
        f"trained {args.method} on {mission.mission.name}: {args.episodes} episodes, {res.slots} slots in "
        f"{res.wall_s:.1f} s ({res.slots / res.wall_s:.0f} slots/s)"
    )
    if res.evaluations:
        e = res.evaluations[-1]
        print(
            f"  greedy evaluation: success {e['success_rate']:.0%}, C(T) {e['coverage']:.3f}, "
            f"R(T) {e['communication']:.3f}, T {e['completion_slot']:.1f}"
        )
    print(f"  last episode: C(T) {last['coverage']:.3f}, R(T) {last['communication']:.3f}, T {last['completion_slot']}")
    print(f"  checkpoint {pt} (+ .json), log {out / 'episodes.csv'}, TensorBoard {out / 'tb'}")
    if res.best is not None:
        print(f"  best greedy evaluation at episode {res.best_episode}: {out / 'best.pt'} (the one to fly)")
    return 0


def _cmd_compare(args: argparse.Namespace) -> int:
    from policies.compare import compare, format_table, parse_variant
    from policies.methods import METHODS

    methods = tuple(args.methods or METHODS)
    for spec in methods:
        try:
            parse_variant(spec)
        except ValueError as exc:
            raise CliError(str(exc)) from None
    summary = compare(
        args.mission,
        Path(args.out),
        seeds=args.seeds,
        episodes=args.episodes,
        methods=methods,
        jobs=args.jobs,
        eval_every=args.eval_every,
        progress=sys.stderr.isatty(),
    )
    print(format_table(summary), end="")
    print(
        f"written: {Path(args.out) / 'compare.md'}, {Path(args.out) / 'curves.png'}, {Path(args.out) / 'compare.json'}"
    )
    return 0


def _cmd_bound(args: argparse.Namespace) -> int:
    from dataclasses import asdict

    from policies.bound import mission_bound

    mission = load_mission(args.mission)
    b = mission_bound(mission)
    if args.json:
        print(json.dumps({"mission": mission.mission.name, **asdict(b)}))
        return 0
    scope = "per UAV" if mission.channel.subchannel_scope == "uav" else "for the fleet"
    print(f"mission {mission.mission.name}: T >= {b.completion_slots} slots (provable)")
    print(f"  coverage  C >= {mission.task.rho_c:g}: >= {b.coverage_slots} slots (C = 1: >= {b.full_coverage_slots})")
    print(
        f"  communication R >= {mission.task.rho_r:g}: >= {b.communication_slots} slots "
        f"(users served at least once, {mission.channel.subchannels} sub-channels {scope})"
    )
    print(
        f"  estimate at mean channel gain (not a bound, fading can beat it): T ~ {b.completion_slots_estimate} "
        f"slots; R >= {mission.task.rho_r:g} ~ {b.communication_slots_estimate} slots, "
        f"{b.service_slots_estimate} slots of service per user at the best mean rate"
    )
    print(f"  energy budget: {b.energy_slots} slots")
    return 0


def _cmd_optimum(args: argparse.Namespace) -> int:
    from policies.optimum import OptimumUnavailable, format_result, solve

    mission = load_mission(args.mission)
    try:
        res = solve(mission, time_limit_s=args.time_limit, workers=args.workers)
    except OptimumUnavailable as exc:
        raise CliError(str(exc)) from None
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(res.to_json()) + "\n")
    print(json.dumps(res.to_json()) if args.json else format_result(res, args.out))
    # 0: a plan was found and the World replays it exactly; 1: none found in time, or no valid replay
    return 0 if res.replay is not None and res.replay["ok"] else 1


def _cmd_bench(args: argparse.Namespace) -> int:
    from planner.bench import bench_env, bench_sim, bench_upload

    mission = load_mission(args.mission)
    if args.what == "sim":
        rows = bench_sim(mission, speedups=tuple(args.speedups), seconds=args.seconds)
        if args.json:
            print(json.dumps(rows))
            return 0
        print(f"mission {mission.mission.name}: simulated world, {args.seconds:g} s per speedup")
        print("  speedup   CPU (% of a core)   telemetry Hz/vehicle   slots/s (expected)   holds")
        for r in rows:
            hold = "yes" if r["holds"] else "NO"
            print(f"  {r['speedup']:7g}   {r['cpu_percent_of_one_core']:17.1f}   {r['telemetry_hz_per_vehicle']:20.1f}"
                  f"   {r['slots_per_s']:6.2f} ({r['slots_expected_per_s']:.2f})      {hold}")  # fmt: skip
        return 0
    if args.what == "decide":
        from planner.bench import bench_decide

        rows = [bench_decide(mission, n) for n in args.uavs]
        rows += [bench_decide(mission, n, share=True) for n in args.uavs if n != mission.uav.count]
        if args.json:
            print(json.dumps(rows))
            return 0
        for r in rows:
            print(f"{r['uavs']:4d} UAVs, {r['users']} users, {r['grid']} grid ({r['policy']}): decision "
                  f"p50 {r['p50_ms']:.3f} ms, p99 {r['p99_ms']:.3f} ms, max {r['max_ms']:.3f} ms")  # fmt: skip
        return 0
    if args.what == "train":
        from planner.bench import bench_train

        rows = bench_train(mission, episodes=args.episodes, progress=sys.stderr.isatty())
        if args.json:
            print(json.dumps(rows))
            return 0
        for r in rows:
            print(f"{r['learner']:>10}: {r['episodes']} episodes ({r['n_envs']} envs, {r['updates_per_step']} "
                  f"update(s)/slot) in {r['wall_s']:.1f} s, {r['slots_per_s']:.0f} slots/s; last policy on "
                  f"100 held-out episodes: success {r['test_success']:.0%}, T {r['test_T']:.2f}")  # fmt: skip
        print(f"  wall-time ratio: {rows[1]['speedup']:.2f}x")
        return 0
    if args.what == "evaluate":
        from planner.bench import bench_evaluate

        rows = bench_evaluate(args.mission, repeats=args.repeats)
        if args.json:
            print(json.dumps(rows))
            return 0
        for r in rows:
            mode = "to the paper's termination (--full)" if r["full"] else "to T (default)"
            print(f"planner evaluate --method {r['method']}, 100 episodes, {mode}: {r['wall_s_median']:.2f} s")
        return 0
    if args.what == "upload":
        r = bench_upload(mission)
        if args.json:
            print(json.dumps(r))
            return 0
        print(
            f"MAVSDK mission_raw, {r['items']} items on loopback, {r['repeats']} runs: upload median "
            f"{r['upload_ms_median']:.1f} ms (max {r['upload_ms_max']:.1f}), "
            f"download median {r['download_ms_median']:.1f} ms"
        )
        return 0
    r = bench_env(mission, envs=args.envs, seconds=args.seconds, repeats=args.repeats)
    if args.json:
        print(json.dumps(r))
        return 0
    print(f"mission {r['mission']} ({r['uavs']} UAVs, {r['users']} users), median of {args.repeats}")
    print(f"  single environment : {r['single_slots_per_s']:,.0f} slots/s")
    print(f"  {r['envs']} environments   : {r['batched_uav_steps_per_s']:,.0f} UAV-steps/s")
    return 0


def _cmd_sim(args: argparse.Namespace) -> int:
    import signal
    import threading
    import time

    from sim_bridge.simulator import SimulatedWorld

    mission = load_mission(args.mission)
    stop = threading.Event()

    def on_signal(signum, frame):  # Ctrl-C or a service manager's SIGTERM: stop cleanly
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    world = SimulatedWorld(
        mission,
        speedup=args.speedup,
        seed=args.seed,
        base_port=args.base_port,
        base_client_port=args.base_client_port,
        zenoh_listen=tuple(args.zenoh_listen),
        zenoh_connect=tuple(args.zenoh_connect),
        zenoh_config=args.zenoh_config,
        drop_rate=args.drop_rate,
        strict=args.strict,
        launch_spacing_m=args.launch_spacing,
        autopilot=args.autopilot,
    )
    try:
        world.start()
    except OSError as exc:
        raise CliError(f"cannot start the simulator: {exc.strerror or exc}") from None
    try:
        print(f"simulating {mission.mission.name}: {mission.uav.count} UAVs, {mission.users.count} users, "
              f"speedup {args.speedup:g}, zenoh {', '.join(args.zenoh_listen) or 'config'}", flush=True)  # fmt: skip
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
    print("simulator stopped", flush=True)
    return 0


def _cmd_bridge(args: argparse.Namespace) -> int:
    import signal
    import threading

    from sim_bridge.bus import Keys
    from sim_bridge.telemetry_bridge import run_bridge

    _setup_logging(args.verbose)
    mission = load_mission(args.mission)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    return run_bridge(Keys(mission.mission.name), args.vehicles, stop, listen=args.zenoh_listen,
                      connect=args.zenoh_connect, config_file=args.zenoh_config)  # fmt: skip


def _setup_logging(verbose: bool) -> None:
    import logging

    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING, format="%(asctime)s %(name)s: %(message)s")
    logging.getLogger("planner").setLevel(logging.INFO)


def _cmd_serve(args: argparse.Namespace) -> int:
    import signal
    import threading
    from dataclasses import asdict

    from planner.service import PlannerService, ServiceOptions
    from planner.store import Store, StoreError
    from policies import checkpoint
    from sim_bridge.bus import Keys, open_session

    _setup_logging(args.verbose)
    mission = load_mission(args.mission)
    agent, _ = checkpoint.load_policy(args.policy or checkpoint.shipped(mission), mission)
    conns = args.vehicles or [f"udpout:127.0.0.1:{14580 + i}" for i in range(mission.uav.count)]
    sysids = args.sysids or list(range(1, len(conns) + 1))
    if len(sysids) != len(conns):
        raise CliError(f"{len(conns)} --vehicles but {len(sysids)} --sysids")
    if len(set(sysids)) != len(sysids) or max(sysids) > 255:
        raise CliError(f"--sysids must be distinct MAVLink system ids (1..255), got {sysids}")
    if len(conns) != mission.uav.count:
        raise CliError(f"mission '{mission.mission.name}' has {mission.uav.count} UAVs, {len(conns)} vehicles given")
    db = Path(args.db or f"runs/{mission.mission.name}.sqlite")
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
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    opts = ServiceOptions(speedup=args.speedup, sync=args.sync, slot_timeout_s=args.slot_timeout)
    with open_session(listen=args.zenoh_listen, connect=args.zenoh_connect, config_file=args.zenoh_config) as session:
        service = PlannerService(mission, agent, session, dict(zip(sysids, conns, strict=True)), store, opts,
                                 keys=Keys(mission.mission.name), stop=stop)  # fmt: skip
        try:
            service.start()
            summary = service.run()
            if not stop.is_set():
                service.wait_landed()
        finally:
            service.close()
            store.close()
    print(json.dumps(asdict(summary)) if args.json else summary.text(), flush=True)
    return 0 if summary.success else 1


def _cmd_demo(args: argparse.Namespace) -> int:
    import threading

    from planner.demo import run_demo

    _setup_logging(args.verbose)
    mission = load_mission(args.mission)
    out = Path(args.out)
    db = out / f"{mission.mission.name}-demo.sqlite"
    for suffix in ("", "-wal", "-shm"):
        Path(str(db) + suffix).unlink(missing_ok=True)
    summary, png = run_demo(mission, args.mission, args.policy, args.speedup, args.seed, args.base_port,
                            args.zenoh_port, str(db), out / f"{mission.mission.name}-flight.png",
                            threading.Event(), autopilot=args.autopilot)  # fmt: skip
    print(summary.text())
    print(f"flight plot: {png}; mission database: {db}")
    return 0 if summary.success else 1


def _cmd_export_plan(args: argparse.Namespace) -> int:
    from planner.export import routes_from_db, routes_from_rollout, write_plans

    mission = load_mission(args.mission)
    if args.db:
        if not Path(args.db).exists():
            raise CliError(f"{args.db}: no such database")
        from planner.store import Store, StoreError

        try:
            Store(args.db, mission, read_only=True).close()  # refuses another mission's database
            routes = routes_from_db(args.db)
        except StoreError as exc:
            raise CliError(str(exc)) from None
    else:
        from policies import checkpoint
        from policies.policy import LearnedPlanner

        agent, _ = checkpoint.load_policy(args.policy or checkpoint.shipped(mission), mission)
        routes = routes_from_rollout(mission, LearnedPlanner(agent, mission), args.seed)
    if not routes:
        raise CliError("no route to export")
    for p in write_plans(mission, routes, args.out):
        print(p)
    return 0


def build_parser() -> argparse.ArgumentParser:
    from policies.methods import METHODS
    from policies.reference import PLANNERS

    p = _Parser(prog="planner", description="HDWDRL multi-UAV coverage + communication planner")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    ev = sub.add_parser("evaluate", help="run episodes of a mission and report C(T), R(T), T")
    ev.add_argument("--mission", required=True, help="mission TOML file")
    ev.add_argument(
        "--method",
        choices=sorted(PLANNERS) + list(METHODS),
        help="reference planner, or learned method (its shipped policy unless --policy is given)",
    )
    ev.add_argument("--policy", help="checkpoint (.pt) written by planner train")
    ev.add_argument("--episodes", type=_positive_int, default=100)
    ev.add_argument("--seed", type=_seed, default=0)
    ev.add_argument("--json", action="store_true", help="print one JSON object")
    ev.add_argument(
        "--full",
        action="store_true",
        help="run every episode to the paper's termination (not just to T) and report C, R at the end too",
    )
    ev.set_defaults(func=_cmd_evaluate)

    tr = sub.add_parser("train", help="train a policy offline on a mission")
    tr.add_argument("--mission", required=True)
    tr.add_argument("--method", required=True, choices=list(METHODS))
    tr.add_argument(
        "--episodes",
        type=_positive_int,
        default=2500,
        help="training episodes (default 2500, a policy to fly; the paper's comparison uses 300: planner compare)",
    )
    tr.add_argument("--seed", type=_seed, default=0)
    tr.add_argument("--out", required=True, help="output folder: checkpoint, episodes.csv, TensorBoard")
    tr.add_argument(
        "--eval-every", type=_nonneg_int, default=50, help="greedy evaluation period in episodes (0: never)"
    )
    tr.add_argument(
        "--eval-episodes", type=_positive_int, default=50, help="episodes per greedy evaluation (it chooses best.pt)"
    )
    tr.add_argument(
        "--train-until",
        choices=["termination", "completion"],
        default="termination",
        help="end training episodes at the paper's termination (default) or at T (docs/PAPER.md)",
    )
    tr.add_argument("--progress", action="store_true", help="show the progress bar even when not on a terminal")
    tr.set_defaults(func=_cmd_train)

    cp = sub.add_parser("compare", help="train every method on several seeds and compare (the paper's Fig. 2)")
    cp.add_argument("--mission", required=True)
    cp.add_argument("--seeds", type=_positive_int, default=5)
    cp.add_argument("--episodes", type=_positive_int, default=300)
    cp.add_argument(
        "--methods",
        nargs="+",
        metavar="METHOD[key=value,...]",
        help=f"methods ({', '.join(METHODS)}), each optionally with overrides, e.g. 'static[static_weight_cov=0.1]'"
        " or 'hdwdrl[delta_0=0.15]' (default: the five methods as configured)",
    )
    cp.add_argument("--jobs", type=_positive_int, default=2, help="training processes in parallel")
    cp.add_argument("--eval-every", type=_positive_int, default=10)
    cp.add_argument("--out", default="runs/compare")
    cp.set_defaults(func=_cmd_compare)

    sm = sub.add_parser("sim", help="run the simulated world: MAVLink UAVs, GU/channel simulator, telemetry bridge")
    sm.add_argument("--mission", required=True)
    sm.add_argument("--speedup", type=_positive_float, default=1.0, help="time warp of flight and energy")
    sm.add_argument("--seed", type=_seed, default=0)
    sm.add_argument("--base-port", type=_positive_int, default=14580, help="UDP port of UAV 1 (PX4 SITL: 14580)")
    sm.add_argument("--strict", action="store_true",
                    help="vehicles behave as PX4 does (default cruise 5 m/s, ...; docs/AUTOPILOTS.md)")  # fmt: skip
    sm.add_argument("--launch-spacing", type=float, default=0.0,
                    help="launch spots this far apart in the launch cell, m (0: all on its centre)")  # fmt: skip
    sm.add_argument("--autopilot", choices=["px4", "ardupilot", "mixed"], default="px4",
                    help="the vehicles' autopilot personality (mixed: alternating)")  # fmt: skip
    sm.add_argument("--base-client-port", type=_positive_int, default=14540, help="where UAV 1 sends (MAVSDK: 14540)")
    sm.add_argument("--zenoh-listen", nargs="*", default=["tcp/127.0.0.1:7447"], help="zenoh endpoints to listen on")
    sm.add_argument("--zenoh-connect", nargs="*", default=[], help="zenoh endpoints (router) to connect to")
    sm.add_argument("--zenoh-config", help="a zenoh JSON5 configuration file instead of the embedded defaults")
    sm.add_argument("--drop-rate", type=_probability, default=0.0, help="simulated MAVLink packet loss, 0 <= p < 1")
    sm.add_argument("--duration", type=_positive_float, help="stop after this many seconds")
    sm.set_defaults(func=_cmd_sim)

    sv = sub.add_parser("serve", help="run the planner service against MAVLink vehicles and zenoh")
    sv.add_argument("--mission", required=True)
    sv.add_argument("--policy", help="checkpoint (default: the shipped policy of the mission)")
    sv.add_argument("--vehicles", nargs="+", help="pymavlink connection per UAV (default udpout:127.0.0.1:14580+i)")
    sv.add_argument("--sysids", type=_positive_int, nargs="+", help="system id of each vehicle (default 1..M)")
    sv.add_argument("--zenoh-connect", nargs="*", default=["tcp/127.0.0.1:7447"])
    sv.add_argument("--zenoh-listen", nargs="*", default=[])
    sv.add_argument("--zenoh-config", help="a zenoh JSON5 configuration file instead of the embedded defaults")
    sv.add_argument("--db", help="SQLite file (default runs/<mission>.sqlite)")
    sv.add_argument("--fresh", action="store_true", help="delete the database first")
    sv.add_argument("--resume", action="store_true", help="continue the mission the database holds (same simulator)")
    sv.add_argument("--sync", choices=["sim", "timer"], default="sim", help="slot clock: the simulator's or our own")
    sv.add_argument("--speedup", type=_positive_float, default=1.0, help="time warp of the own slot clock")
    sv.add_argument(
        "--slot-timeout", type=_positive_float, default=120.0, help="give up after this long without a slot"
    )
    sv.add_argument("--json", action="store_true")
    sv.add_argument("-v", "--verbose", action="store_true")
    sv.set_defaults(func=_cmd_serve)

    br = sub.add_parser("bridge", help="republish MAVLink vehicles (any: PX4 SITL, real ones) on zenoh")
    br.add_argument("--mission", required=True, help="mission file (its name is the zenoh key prefix)")
    br.add_argument(
        "--vehicles",
        nargs="+",
        required=True,
        help="pymavlink connection per vehicle, not the planner's (PX4 SITL: udpout:127.0.0.1:14280+i)",
    )
    br.add_argument("--zenoh-connect", nargs="*", default=["tcp/127.0.0.1:7447"])
    br.add_argument("--zenoh-listen", nargs="*", default=[])
    br.add_argument("--zenoh-config", help="a zenoh JSON5 configuration file instead of the embedded defaults")
    br.add_argument("-v", "--verbose", action="store_true")
    br.set_defaults(func=_cmd_bridge)

    dm = sub.add_parser("demo", help="simulator + bridge + service on a mission, to the end, with a flight plot")
    dm.add_argument("--mission", default="missions/paper-default.toml")
    dm.add_argument("--policy")
    dm.add_argument("--speedup", type=_positive_float, default=50.0)
    dm.add_argument("--seed", type=_seed, default=0)
    dm.add_argument("--base-port", type=_positive_int, default=14580)
    dm.add_argument("--zenoh-port", type=_positive_int, default=7447)
    dm.add_argument("--out", default="runs/demo")
    dm.add_argument("--autopilot", choices=["px4", "ardupilot", "mixed"], default="px4",
                    help="the simulated vehicles' autopilot (mixed: alternating PX4 and ArduCopter)")  # fmt: skip
    dm.add_argument("-v", "--verbose", action="store_true")
    dm.set_defaults(func=_cmd_demo)

    ex = sub.add_parser("export-plan", help="routes per UAV as QGroundControl .plan files")
    ex.add_argument("--mission", required=True)
    ex.add_argument("--db", help="a service database: export the routes flown")
    ex.add_argument("--policy", help="without --db: export the routes the policy plans (world model rollout)")
    ex.add_argument("--seed", type=_seed, default=0)
    ex.add_argument("--out", default="runs/plans")
    ex.set_defaults(func=_cmd_export_plan)

    bd = sub.add_parser("bound", help="lower bound on the completion time T of a mission")
    bd.add_argument("--mission", required=True)
    bd.add_argument("--json", action="store_true")
    bd.set_defaults(func=_cmd_bound)

    op = sub.add_parser(
        "optimum", help="exact coverage optimum (fewest slots to C >= rho_c) by CP-SAT, replayed in the World"
    )
    op.add_argument("--mission", required=True)
    op.add_argument("--time-limit", type=_positive_float, default=600.0, help="seconds for all solves together")
    op.add_argument("--workers", type=_positive_int, default=2, help="CP-SAT search workers")
    op.add_argument("--json", action="store_true", help="print one JSON object (routes included)")
    op.add_argument("--out", help="write the result with the routes as JSON here")
    op.set_defaults(func=_cmd_optimum)

    be = sub.add_parser("bench", help="speed benchmarks")
    be.add_argument(
        "what",
        choices=["env", "sim", "upload", "decide", "train", "evaluate"],
        help="world model, simulated world, MAVSDK upload, decision, training, evaluation",
    )
    be.add_argument("--episodes", type=_positive_int, default=None, help="training episodes (bench train)")
    be.add_argument("--uavs", type=_positive_int, nargs="+", default=[6, 100], help="fleet sizes (bench decide)")
    be.add_argument("--mission", default="missions/paper-default.toml")
    be.add_argument("--envs", type=_positive_int, default=256)
    be.add_argument("--seconds", type=_positive_float, default=2.0)
    be.add_argument("--repeats", type=_positive_int, default=5)
    be.add_argument("--speedups", type=_positive_float, nargs="+", default=[1, 10, 50, 100, 200, 500, 1000],
                    help="time warps to try (bench sim)")  # fmt: skip
    be.add_argument("--json", action="store_true")
    be.set_defaults(func=_cmd_bench)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (MissionError, CliError, CheckpointError) as exc:
        print(f"planner: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("planner: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
