"""The commands about a mission rather than of it: ``export-plan`` (routes as QGroundControl
plans), ``report`` (a stored mission as one HTML page) and ``bench`` (speed and fidelity
benchmarks)."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Callable
from pathlib import Path

from planner.cli.common import (
    CliError,
    _add,
    _add_planner_args,
    _demo_speedup,
    _method,
    _planner,
    _positive_float,
    _positive_int,
    _stop_on_signals,
)
from sim_bridge.world.mission import load_mission


def add_commands(command: Callable[[str, str], argparse.ArgumentParser]) -> None:
    """Add this module's commands; ``command(name, text)`` makes one sub-parser."""

    ex = command("export-plan", "routes per UAV as QGroundControl .plan files")
    _add(ex, "--mission", required=True)
    ex.add_argument("--db", metavar="FILE", help="a service database: export the routes flown")
    _add_planner_args(ex, "the mission's shipped hdwdrl policy; without --db: the routes it plans in the world model")
    _add(ex, "--seed", help="seed of the world-model episode planned (without --db)")
    _add(ex, "--out", default=None, help="output folder (default: runs/plans/<database name>, or "
         "runs/plans/<mission>-seed<seed> for planned routes)")  # fmt: skip
    _add(ex, "--json")
    ex.set_defaults(func=_cmd_export_plan)
    rp = command("report", "one self-contained HTML page of a stored mission (map, C(t), R(t), per slot)")
    _add(rp, "--mission", help="the mission the database must hold (default: the one it holds)")
    rp.add_argument("--db", metavar="FILE", required=True, help="the service's database of the mission")
    rp.add_argument("--out", metavar="FILE", help="the page to write (default: runs/reports/<database name>.html)")
    rp.set_defaults(func=_cmd_report)
    be = command("bench", "speed benchmarks")
    be.add_argument(
        "what",
        choices=["env", "sim", "upload", "decide", "train", "evaluate", "scale", "fidelity"],
        help="world model, simulated world, MAVSDK upload, decision, training, evaluation, "
        "scaling (world step, observation, decision for M in 6, 24, 96 UAVs and N in 50, 400, 2000 users), "
        "fidelity (the served mission against the world model's episode, per seed)",
    )
    be.add_argument("--seeds", type=_positive_int, default=3, help="bench fidelity: this many seeds, from --seed")
    _add(be, "--seed", default=1, help="bench fidelity: the first seed")
    _add(
        be,
        "--speedup",
        default=None,
        help="bench fidelity: the time warp (default 50; --firmware: 5 for ardupilot-sitl, else 1)",
    )
    _add(be, "--firmware")
    _add(be, "--sitl")
    be.add_argument("--lockstep", action="store_true", help="bench fidelity: the simulator in lockstep")
    be.add_argument("--policy", metavar="FILE", help="bench fidelity: a checkpoint instead of --method; bench decide: "
                    "a general checkpoint, timed on every --uavs fleet")  # fmt: skip
    be.add_argument("--plot", metavar="PNG", help="bench fidelity: draw C(t), R(t) and T, served against modelled")
    _add(be, "--base-port", default=24580, help="bench fidelity: UDP port of UAV 1")
    _add(be, "--episodes", help="training episodes (bench train; default: its own)")
    be.add_argument("--uavs", type=_positive_int, nargs="+", default=[6, 100], help="fleet sizes (bench decide)")
    be.add_argument("--method", type=_method, metavar="NAME",
                    help="bench decide: time this planner on the mission's fleet (default: the shipped policy, "
                    "and scaled fleets)")  # fmt: skip
    _add(be, "--mission", default="paper-default")
    be.add_argument("--envs", type=_positive_int, default=256, help="batched environments (bench env)")
    be.add_argument("--baseline", default="main", metavar="REV",
                    help="bench env/scale/evaluate: also time this git revision's code in the same run and "
                    "print the ratios ('' to skip)")  # fmt: skip
    be.add_argument("--seconds", type=_positive_float, default=1.0, help="measuring time per point")
    be.add_argument("--repeats", type=_positive_int, default=3, help="repetitions (the median is reported)")
    be.add_argument(
        "--speedups",
        type=_positive_float,
        nargs="+",
        default=[1, 10, 50, 100, 200, 500, 1000],
        help="time warps to try (bench sim)",
    )
    _add(be, "--json")
    be.set_defaults(func=_cmd_bench)


def _bench_fidelity(args: argparse.Namespace, mission) -> int:
    from planner.fidelity import as_json, fidelity, summarise
    from policies.registry import PlannerError, make_planner

    try:
        make_planner(mission, args.method, args.policy, seed=args.seed)  # refused here, in one line
    except PlannerError as exc:
        raise CliError(str(exc)) from None
    quiet = args.json

    def line(r) -> None:
        if not quiet:
            print(f"seed {r.seed:5d}: model T {r.model_T:3d}  served T {r.served_T:3d}  true C(T) "
                  f"{r.true_coverage:.3f} R(T) {r.true_communication:.3f}  late legs {r.late_legs}  missed photos "
                  f"{r.missed_photos}  {'identical' if r.identical else f'{r.slots_differing} slots differ'}",
                  flush=True)  # fmt: skip

    logging.getLogger("planner").setLevel(logging.ERROR)  # the demo's slot lines would drown the table
    seeds = list(range(args.seed, args.seed + args.seeds))
    if args.firmware and args.lockstep:
        raise CliError("--lockstep needs the software vehicles: real firmware runs on its own clock")
    args.speedup = _demo_speedup(args)
    stop = _stop_on_signals()
    try:
        rows = fidelity(mission, str(args.mission), seeds, args.method, args.policy, args.speedup, args.lockstep,
                        args.base_port, f"tcp/127.0.0.1:{args.base_port - 130}", progress=line, stop=stop,
                        firmware=args.firmware, sitl=args.sitl)  # fmt: skip
    except RuntimeError as exc:
        raise CliError(str(exc)) from None
    if stop.is_set():
        return 130
    if args.plot:
        from planner.fidelity import plot

        mode = "lockstep" if args.lockstep else "free-running"
        if args.firmware:
            mode += f" on {args.firmware}"
        plot(rows, mission, Path(args.plot), f"{mission.mission.name}, {args.method or args.policy or 'hdwdrl'}, "
             f"{mode} at {args.speedup:g}x: served against modelled")  # fmt: skip
    if args.json:
        print(json.dumps(as_json(rows, mission)))
        return 0
    s = summarise(rows, mission)
    mode = "lockstep" if args.lockstep else "free-running"
    print(f"{mission.mission.name}, {args.method or args.policy or 'hdwdrl'}, {mode} at {args.speedup:g}x: "
          f"{s['identical']} of {s['seeds']} identical to the model; mean |served T - model T| "
          f"{s['mean_abs_T_gap']:.2f} slots (served {s['served_T_mean']:.2f}, model {s['model_T_mean']:.2f}); "
          f"truth met in every run: {s['truth_met_every_run']}; late legs {s['late_legs']}, missed photos "
          f"{s['missed_photos']}")  # fmt: skip
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from planner.bench import bench_env, bench_sim, bench_upload

    mission = load_mission(args.mission)
    if args.what == "fidelity":
        return _bench_fidelity(args, mission)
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

        if args.policy is not None:  # the general policy, on every fleet size
            rows = [bench_decide(mission, n, general=args.policy) for n in args.uavs]
        elif args.method is not None:  # one planner on the mission's own fleet
            rows = [bench_decide(mission, mission.uav.count, method=args.method)]
        else:
            rows = [bench_decide(mission, n) for n in args.uavs]
            rows += [bench_decide(mission, n, share=True) for n in args.uavs if n != mission.uav.count]
        if args.json:
            print(json.dumps(rows))
            return 0
        for r in rows:
            print(f"{r['uavs']:4d} UAVs, {r['users']} users, {r['grid']} grid ({r['policy']}): decision "
                  f"p50 {r['p50_ms']:.3f} ms, p99 {r['p99_ms']:.3f} ms, max {r['max_ms']:.3f} ms")  # fmt: skip
        return 0
    if args.what == "scale":
        from planner.bench import bench_scale

        rows = bench_scale(mission, seconds=args.seconds, repeats=args.repeats, baseline=args.baseline or None)
        if args.json:
            print(json.dumps(rows))
            return 0
        both = "step_ratio" in rows[0]
        print(
            "  M     N  grid    world step us   observation us   decision us" + ("   (before -> after)" if both else "")
        )
        for r in rows:
            parts = []
            for part in ("step", "observation", "decision"):
                after = r[f"{part}_us_after"]
                parts.append(f"{r[f'{part}_us_before']:.0f} -> {after:.0f} ({r[f'{part}_ratio']:.1f}x)" if both
                             else f"{after:.0f}")  # fmt: skip
            print(f"{r['uavs']:3d} {r['users']:5d}  {r['grid']:6s}  " + "   ".join(parts))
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

        try:
            rows = bench_evaluate(args.mission, repeats=args.repeats, baseline=args.baseline or None)
        except ValueError as exc:
            print(f"planner: {exc}", file=sys.stderr)
            return 2
        if args.json:
            print(json.dumps(rows))
            return 0
        for r in rows:
            mode = "to the paper's termination (--full)" if r["full"] else "to T (default)"
            line = f"planner evaluate --method {r['method']}, 100 episodes, {mode}: {r['wall_s_median']:.2f} s"
            if "baseline" in r:
                same = "same" if r["same_results"] else "DIFFERENT"
                line += (f"; {r['baseline']}: {r['baseline_wall_s_median']:.2f} s, {r['speedup']:.2f}x "
                         f"(paired {r['speedup_paired']:.2f}x), {same} success, C, R, T")  # fmt: skip
            print(line)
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
    r = bench_env(mission, envs=args.envs, seconds=args.seconds, repeats=args.repeats, baseline=args.baseline or None)
    if args.json:
        print(json.dumps(r))
        return 0
    print(f"mission {r['mission']} ({r['uavs']} UAVs, {r['users']} users), median of {args.repeats}, "
          f"kernel {r['kernel']}")  # fmt: skip
    if "baseline" in r:
        print(f"  single environment : {r['single_slots_per_s']:,.0f} slots/s, {r['baseline']} "
              f"{r['baseline_single_slots_per_s']:,.0f}: {r['single_ratio']:.2f}x")  # fmt: skip
        print(f"  {r['envs']} environments   : {r['batched_uav_steps_per_s']:,.0f} UAV-steps/s, {r['baseline']} "
              f"{r['baseline_batched_uav_steps_per_s']:,.0f}: {r['batched_ratio']:.2f}x")  # fmt: skip
        print(f"  random draws of a slot (the floor): {r['single_draws_share']:.0%} of a single slot, "
              f"{r['batched_draws_share']:.0%} of a batched one")  # fmt: skip
        return 0
    print(f"  single environment : {r['single_slots_per_s']:,.0f} slots/s")
    print(f"  {r['envs']} environments   : {r['batched_uav_steps_per_s']:,.0f} UAV-steps/s")
    return 0


def _cmd_report(args: argparse.Namespace) -> int:
    from planner.report import write_report
    from planner.store import StoreError, stored_mission

    if not Path(args.db).is_file():
        raise CliError(f"--db {args.db}: no such database")
    try:
        mission = load_mission(args.mission) if args.mission else stored_mission(args.db)
    except StoreError as exc:
        raise CliError(str(exc)) from None
    out = Path(args.out) if args.out else Path("runs/reports") / f"{Path(args.db).stem}.html"
    try:
        out = write_report(args.db, mission, out)
    except StoreError as exc:
        raise CliError(str(exc)) from None
    except OSError as exc:
        raise CliError(f"--out {out}: cannot write the page ({exc.strerror or exc})") from None
    print(out)
    return 0


def _cmd_export_plan(args: argparse.Namespace) -> int:
    from planner.export import flown_from_db, routes_from_rollout, write_plans

    mission = load_mission(args.mission)
    if args.db and (args.method or args.policy):
        raise CliError("--db exports the routes flown; --method/--policy plan new ones: give one of them")
    if args.db:
        if not Path(args.db).exists():
            raise CliError(f"{args.db}: no such database")
        from planner.store import Store, StoreError

        try:
            Store(args.db, mission, read_only=True).close()  # refuses another mission's database
            routes, fleet = flown_from_db(args.db, mission)
        except StoreError as exc:
            raise CliError(str(exc)) from None
    else:
        routes, fleet = routes_from_rollout(mission, _planner(args, mission)[0], args.seed), None
    if not any(any(step is not None for step in steps) for steps in routes.values()):
        raise CliError("no route to export")
    # One folder per database (two exports never overwrite each other); planned routes by seed.
    name = Path(args.db).stem if args.db else f"{mission.mission.name}-seed{args.seed}"
    out = args.out or Path("runs/plans") / name
    files = write_plans(mission, routes, out, fleet)
    if args.json:
        print(json.dumps({"mission": mission.mission.name, "plans": [str(p) for p in files]}))
    else:
        for p in files:
            print(p)
    return 0
