"""The ``planner`` command line: one sub-command per use of the project.

Every user error (a broken mission file, an unknown method, a bad number) ends in one line
on stderr and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import re
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path

# One BLAS thread, set before numpy loads OpenBLAS: every product here is small (a policy's
# layers, the world's few matrices), and a second BLAS thread that spins on a core another
# process holds made the 100-UAV decision 8x slower (docs/BENCHMARKS.md). A user's own
# setting wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from policies.errors import CheckpointError
from sim_bridge.mission import LAUNCH_SPACING_M, MissionError, load_mission, resolve_mission_path
from sim_bridge.zenoh_auth import DEFAULT_MAX_RATE_HZ

#: Commands whose runs go to a process pool (policies.sweep.execute): Ctrl-C and SIGTERM end
#: them, workers included, and leave at once.
POOL_COMMANDS = ("train", "improve", "compare", "sweep")
#: Settings of `planner train` that have options of their own (not `--set`).
TRAIN_OPTIONS = ("episodes", "eval_every", "eval_episodes", "train_until", "teacher")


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
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
        if not (v > low if strict else v >= low):
            raise argparse.ArgumentTypeError(f"{rule}, got {v}")
        return v

    return parse


_positive_int = _number(int, 0, strict=True)
_nonneg_int = _number(int, 0, strict=False)
_nonneg_float = _number(float, 0.0, strict=False)
_positive_float = _number(float, 0.0, strict=True)


def _speedup(text: str) -> float:
    """A time warp the clocks can keep: finite, 0.001..10,000 (1e-300 would make a slot last
    forever, inf every slot instantaneous)."""
    v = _positive_float(text)
    if not 1e-3 <= v <= 1e4:
        raise argparse.ArgumentTypeError(f"must be within 0.001..10000, got {v:g}")
    return v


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


def _method(text: str) -> str:
    """An argparse type for ``--method``: a registered planner name or MODULE:NAME / FILE.py:NAME."""
    from policies.planning import planner_names

    names = planner_names()
    if text in names or ":" in text:
        return text
    raise argparse.ArgumentTypeError(f"invalid choice: {text!r} (choose from {', '.join(names)}, or MODULE:NAME)")


def _add_planner_args(p: argparse.ArgumentParser, default: str, fallback: str = "none") -> None:
    """``--method`` / ``--policy`` / ``--fallback``, the same on every command that flies a planner."""
    from policies.checkpoint import SHIPPED_DIR
    from policies.methods import METHODS
    from policies.planning import planner_names
    from policies.reference import PLANNERS

    # A learned method flies its shipped policy; one that ships none for any mission needs --policy.
    bare = [m for m in METHODS if not any(SHIPPED_DIR.glob(f"*-{m}.pt"))]
    p.add_argument(
        "--method",
        type=_method,
        metavar="NAME",
        help=f"planner: {', '.join(planner_names())} (a learned method flies its shipped policy unless --policy "
        f"is given{'; ' + ', '.join(bare) + ' ship none: give --policy' if bare else ''}), or your own as "
        f"MODULE:NAME or FILE.py:NAME (docs/PLANNERS.md); default: {default}",
    )
    p.add_argument("--policy", metavar="FILE", help="checkpoint (.pt) written by planner train, for this mission")
    p.add_argument(
        "--fallback",
        choices=["none", *sorted(PLANNERS)],
        default=fallback,
        help="reference planner that decides while the fleet makes no progress (a policy flying in a circle), "
        "until the next new cell or delivery; none: the planner alone (docs/PLANNERS.md)",
    )


def _planner(args: argparse.Namespace, mission):
    """The planner a command flies, from its ``--method`` / ``--policy``; one-line errors."""
    from policies.planning import PlannerError, guarded, make_planner

    try:
        planner, info = make_planner(mission, args.method, args.policy, seed=args.seed)
        if args.command in ("evaluate", "export-plan"):  # the service wraps its own (ServiceOptions.fallback)
            planner = guarded(planner, mission, args.fallback, seed=args.seed)
        return planner, info
    except PlannerError as exc:
        raise CliError(str(exc)) from None


DEFAULT_ZENOH = "tcp/127.0.0.1:7447"


def _zenoh_endpoints(args: argparse.Namespace) -> list[str]:
    """The mission's zenoh endpoint (``--zenoh``; ``sim`` listens on it, ``serve`` connects to it),
    from the one flag every command shares, or from a deprecated alias (with a warning)."""
    if args.zenoh is not None:
        return [args.zenoh]
    legacy = getattr(args, "zenoh_legacy", None)
    if legacy is not None:
        flag = {"sim": "--zenoh-listen", "serve": "--zenoh-connect", "bridge": "--zenoh-connect"}[args.command]
        print(f"planner: warning: {flag} is deprecated; use --zenoh ENDPOINT", file=sys.stderr)
        return list(legacy)
    return [] if args.zenoh_config else [DEFAULT_ZENOH]


def _demo_endpoint(args: argparse.Namespace) -> str:
    """``demo`` runs both sides, so it needs one concrete endpoint (``--zenoh``, or the old ``--zenoh-port``)."""
    if args.zenoh is None and args.zenoh_port is not None:
        print("planner: warning: --zenoh-port is deprecated; use --zenoh ENDPOINT", file=sys.stderr)
        return f"tcp/127.0.0.1:{args.zenoh_port}"
    return args.zenoh or DEFAULT_ZENOH


def _signing(args: argparse.Namespace) -> str | None:
    """The MAVLink 2 signing passphrase: --signing-key, else the environment (so that it need not
    appear on a command line other users can read), else None (no signing)."""
    from sim_bridge.mavlink_link import SIGNING_ENV

    p = getattr(args, "signing_key", None) or os.environ.get(SIGNING_ENV) or None
    if p is not None and len(p) < 8:
        raise CliError("a signing passphrase needs at least 8 characters")
    return p


def _signing_key(args: argparse.Namespace) -> bytes | None:
    from sim_bridge.mavlink_link import signing_key

    p = _signing(args)
    return None if p is None else signing_key(p)


def _live_view(args: argparse.Namespace):
    """The browser view of --web PORT (None without it), started; a taken port is a usage error."""
    if args.web is None:
        return None
    from planner.web import LiveView

    try:
        view = LiveView(args.web, args.web_host).__enter__()
    except OSError as exc:
        raise CliError(f"cannot serve the live view on {args.web_host}:{args.web}: {exc.strerror or exc}") from None
    print(f"live view: {view.url}", file=sys.stderr, flush=True)
    return view


def _stop_on_signals():
    """An Event set by Ctrl-C (SIGINT) or a service manager's SIGTERM: long-running commands stop
    cleanly (vehicles sent home, sessions closed) and exit 130."""
    import signal
    import threading

    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    return stop


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from planner.evaluate import format_summary, run_episodes, summarise
    from policies.planning import StallGuard

    mission = load_mission(args.mission)
    if args.method is None and args.policy is None:
        raise CliError("give --method or --policy")
    planner, info = _planner(args, mission)
    name = info["method"]
    results = run_episodes(
        mission, planner, args.episodes, args.seed, progress=not args.json and sys.stderr.isatty(), full=args.full
    )
    summary = summarise(mission, name, args.seed, results)
    if isinstance(planner, StallGuard):
        summary["fallback"] = {"planner": planner.fallback.name, "episodes": int((planner.engaged > 0).sum()),
                               "slots": int(planner.slots.sum())}  # fmt: skip
    if args.policy is not None:
        summary["policy"] = str(args.policy)
    print(json.dumps(summary) if args.json else format_summary(summary))
    return 0 if summary["success_rate"] == 1.0 else 1  # 1: the mission was missed in some episode


def _cmd_train(args: argparse.Namespace) -> int:
    from policies.methods import METHODS

    if args.method not in METHODS:  # before torch is imported: a usage error should be instant
        raise CliError(f"--method {args.method} is not a learned method; train one of {', '.join(METHODS)}")
    from policies.config import parse_setting, setting_types
    from policies.hdwdrl import Config
    from policies.sweep import VALIDATION_EPISODES as VALIDATION

    mission = load_mission(args.mission)
    kinds, sets = setting_types(), {}
    for item in args.set:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or key not in kinds or key in TRAIN_OPTIONS:
            raise CliError(f"--set {item}: expected KEY=VALUE with KEY a Config setting not set by another option")
        try:
            sets[key] = parse_setting(kinds[key], text)
        except ValueError:
            raise CliError(f"--set {item}: {text!r} is not a valid {kinds[key].__name__}") from None
    try:
        cfg = Config.from_mission(
            mission,
            args.method,
            seed=args.seed,
            episodes=args.episodes,
            eval_every=args.eval_every,
            eval_episodes=args.eval_episodes,
            train_until=args.train_until,
            teacher="auto" if args.teacher == "both" else args.teacher,
            **sets,
        )
    except ValueError as exc:
        raise CliError(str(exc)) from None
    out = Path(args.out)
    over = {k: getattr(cfg, k) for k in TRAIN_OPTIONS}
    over.update(sets)
    if args.seeds > 1:
        from policies.sweep import train_best_of

        seeds = list(range(args.seed, args.seed + args.seeds))
        # "both": every other run learns from scratch (the paper's learner) instead of from the teacher
        teachers = ["auto" if k % 2 == 0 else "none" for k in range(args.seeds)] if args.teacher == "both" else None
        overs = [{**over, "teacher": teachers[k]} if teachers else over for k in range(args.seeds)]
        run, runs = train_best_of(str(args.mission), args.method, overs, seeds, out, jobs=args.jobs,
                                  backend=args.backend, ray_address=args.ray_address,
                                  progress=sys.stderr.isatty() or args.progress)  # fmt: skip
    else:
        from policies.hdwdrl import train_to_folder

        run, runs = train_to_folder(mission, cfg, out, progress=sys.stderr.isatty() or args.progress), []
    if args.json:
        print(json.dumps({**run, "seeds": [r["seed"] for r in runs] or [args.seed],
                          "validation": {r["seed"]: r["validation"] for r in runs}}, default=float))  # fmt: skip
        return 0
    for r in runs:
        v = r["validation"]
        mark = "  <- kept" if r["seed"] == run["seed"] else ""
        how = f"teacher {r['teacher']}" if r["teacher"] != "none" else "no teacher"
        print(f"seed {r['seed']} ({how}): validation ({VALIDATION} episodes) success {v['success_rate']:.0%}, "
              f"T {v['completion_slot']:.2f}, in {r['wall_s']:.0f} s{mark}")  # fmt: skip
    print(
        f"trained {args.method} on {mission.mission.name}: {args.episodes} episodes, {run['slots']} slots in "
        f"{run['wall_s']:.1f} s ({run['slots'] / run['wall_s']:.0f} slots/s)"
        + (f", seed {run['seed']}" if runs else "")
    )
    if run["teacher"] != "none":
        print(f"  taught by the {run['teacher']} planner (pre-trained on its episodes, then kept as a margin loss)")
    e = run["last_evaluation"]
    if e:
        print(
            f"  greedy evaluation: success {e['success_rate']:.0%}, C(T) {e['coverage']:.3f}, "
            f"R(T) {e['communication']:.3f}, T {e['completion_slot']:.1f}"
        )
    last = run["last_episode"]
    print(f"  last episode: C(T) {last['coverage']:.3f}, R(T) {last['communication']:.3f}, T {last['completion_slot']}")
    where = f"{out}/seed<k>/, the kept seed's files copied to {out}" if runs else str(out)
    print(f"  checkpoints policy.pt / best.pt (+ .npz, .json), episodes.csv, TensorBoard tb/: {where}")
    if run["best"]:
        print(f"  best greedy evaluation at episode {run['best_episode']}: {out / 'best.pt'} (the one to fly)")
    return 0


def _cmd_improve(args: argparse.Namespace) -> int:
    from policies import checkpoint
    from policies.improve import ImproveConfig, improve

    mission = load_mission(args.mission)
    policy = Path(args.policy) if args.policy else checkpoint.shipped(mission)
    if not checkpoint.paths(policy)[0].exists():
        raise CliError(f"--policy {policy}: no such checkpoint (train one with planner train)")
    checkpoint.load_policy(policy, mission)  # refuse a checkpoint of another mission before any rollout
    try:
        cfg = ImproveConfig(rounds=args.rounds, episodes=args.episodes, seed=args.seed, steps=args.steps,
                            val_episodes=args.val_episodes)  # fmt: skip
    except ValueError as exc:
        raise CliError(str(exc)) from None
    s = improve(mission, policy, Path(args.out), cfg, jobs=args.jobs, progress=sys.stderr.isatty() or args.progress)
    if args.json:
        print(json.dumps(s, default=float))
        return 0
    print(f"improved {policy} on {mission.mission.name}: validation T ({cfg.val_episodes} episodes of seed "
          f"{cfg.val_seed}) {s['start_T']:.2f} -> {s['best_T']:.2f} in {s['wall_s']:.0f} s")  # fmt: skip
    for r in s["rounds"]:
        print(f"  round {r['round']}: {r['rows']} rows, validation T {r['validation_T']:.2f} "
              f"({'kept' if r['kept'] else 'no gain: stopped'}), rollouts {r['rollout_s']:.0f} s, "
              f"fit {r['fit_s']:.0f} s")  # fmt: skip
    print(f"  the policy to fly: {s['best']} (validations: improve.csv, improve.png, TensorBoard tb/ in {args.out})")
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
        backend=args.backend,
        ray_address=args.ray_address,
    )
    if args.json:
        print(json.dumps(summary, default=float))
        return 0
    print(format_table(summary), end="")
    print(
        f"written: {Path(args.out) / 'compare.md'}, {Path(args.out) / 'curves.png'}, {Path(args.out) / 'compare.json'}"
    )
    return 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    from policies.sweep import SweepError, format_summary, load_sweep, ray_available, sweep

    try:
        load_sweep(args.config)  # every mistake in the file before any run starts
        if args.backend == "ray" and not ray_available():
            raise SweepError("Ray is not installed: pip install '.[ray]' (or --backend pool)")
    except SweepError as exc:
        raise CliError(str(exc)) from None
    out = Path(args.out)
    summary = sweep(args.config, out, jobs=args.jobs, backend=args.backend, ray_address=args.ray_address,
                    progress=sys.stderr.isatty())  # fmt: skip
    if args.json:
        print(json.dumps({k: v for k, v in summary.items() if k != "runs"}, default=float))
        return 0
    print(format_summary(summary), end="")
    print(f"written: {out / 'summary.md'}, {out / 'summary.json'}, one folder per run under {out}")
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
        res = solve(mission, time_limit_s=args.time_limit, workers=args.workers,
                    progress=lambda line: print(f"planner: optimum: {line}", file=sys.stderr, flush=True))  # fmt: skip
    except OptimumUnavailable as exc:
        raise CliError(str(exc)) from None
    except KeyboardInterrupt:
        # After an interrupted search, CP-SAT's native threads abort the interpreter's normal
        # teardown ("terminate called without an active exception", SIGABRT): leave at once.
        print("planner: interrupted", file=sys.stderr, flush=True)
        sys.stdout.flush()
        os._exit(130)
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(res.to_json()) + "\n")
    print(json.dumps(res.to_json()) if args.json else format_result(res, args.out))
    # 0: a plan was found and the World replays it exactly; 1: none found in time, or no valid replay
    return 0 if res.replay is not None and res.replay["ok"] else 1


def _bench_fidelity(args: argparse.Namespace, mission) -> int:
    from planner.fidelity import as_json, fidelity, summarise
    from policies.planning import PlannerError, make_planner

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

        if args.method is not None:  # one planner on the mission's own fleet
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


def _cmd_sim(args: argparse.Namespace) -> int:
    import time

    from sim_bridge.bus import ZenohError
    from sim_bridge.firmware import FirmwareError, FirmwareFleet, fleet_firmwares
    from sim_bridge.simulator import SimulatedWorld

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
        base_client_port=args.base_client_port,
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
    from sim_bridge.bus import Keys, ZenohError
    from sim_bridge.mavlink_link import ConnectionFailed
    from sim_bridge.telemetry_bridge import run_bridge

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
    from sim_bridge.bus import ZenohError, open_session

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
    from sim_bridge.bus import Keys
    from sim_bridge.zenoh_auth import add_rate_limits, write_local_auth, write_sites_auth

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


def _setup_logging(args: argparse.Namespace) -> None:
    """The service's log on stderr, with levels: INFO (a status line per slot) by default,
    ``-q`` warnings only, ``-v`` debug (also the libraries' INFO)."""
    import logging

    level = logging.DEBUG if args.verbose else logging.WARNING if args.quiet else logging.INFO
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    logging.getLogger("planner").setLevel(level)


def _add_log_args(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("-q", "--quiet", action="store_true", help="log warnings and errors only")
    g.add_argument("-v", "--verbose", action="store_true", help="log debug detail (every vehicle's move)")


def _cmd_serve(args: argparse.Namespace) -> int:
    from dataclasses import asdict

    from planner.service import PlannerService, ServiceError, ServiceOptions
    from planner.store import DatabaseLock, Store, StoreError
    from sim_bridge.bus import Keys, ZenohError, open_session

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
        view = _live_view(args)  # a taken web port: refused before anything connects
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
        except ServiceError as exc:
            raise CliError(str(exc)) from None
        finally:
            service.close()
            store.close()
            lock.release()
            if view is not None:
                view.close()
    print(json.dumps(asdict(summary)) if args.json else summary.text(), flush=True)
    return 130 if stop.is_set() else 0 if summary.success else 1


def _demo_speedup(args: argparse.Namespace) -> float:
    """demo's and bench fidelity's time warp: as given, else 50 (software vehicles) or the firmware's."""
    if args.speedup is not None:
        return args.speedup
    if args.firmware:
        from sim_bridge.firmware import default_speedup

        return default_speedup(args.firmware)
    return 50.0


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
    view = _live_view(args)
    try:
        summary, png = run_demo(mission, str(args.mission), planner, args.speedup, args.seed, args.base_port,
                                _demo_endpoint(args), str(db), out / f"{mission.mission.name}-flight.png",
                                stop, autopilot=args.autopilot, key_prefix=args.key_prefix,
                                signing=_signing(args), web=view, auth_dir=out / "zenoh-auth",
                                zenoh_config=args.zenoh_config,
                                fallback=None if args.fallback == "none" else args.fallback,
                                lockstep=not args.free_running, firmware=args.firmware, sitl=args.sitl)  # fmt: skip
    except RuntimeError as exc:  # the simulator did not start: its own one-line reason
        raise CliError(str(exc)) from None
    finally:
        if view is not None:
            view.close()
    if args.json:
        print(json.dumps({**asdict(summary), "flight_plot": str(png), "database": str(db)}), flush=True)
    else:
        print(summary.text())
        print(f"flight plot: {png}; mission database: {db}")
        print(f"as QGroundControl plans: planner export-plan --mission {args.mission} --db {db}")
    return 130 if stop.is_set() else 0 if summary.success else 1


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


class _Help(argparse.HelpFormatter):
    """Help that shows each flag's default (argparse's ArgumentDefaultsHelpFormatter, minus the
    meaningless 'default: None' and 'default: False')."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        d = action.default
        if "%(default)" in text or d is None or d is False or d == argparse.SUPPRESS or not action.option_strings:
            return text
        return f"{text} (default: %(default)s)"


def _key_prefix(text: str) -> str:
    """A zenoh key prefix: one or more '/'-separated chunks of letters, digits, '-' and '_' (no
    wildcards), so that it can neither match nor be matched by another mission's keys."""
    import re

    if not re.fullmatch(r"[A-Za-z0-9_-]+(/[A-Za-z0-9_-]+)*", text):
        raise argparse.ArgumentTypeError(f"not a key prefix (chunks of letters, digits, - and _ joined by /): {text!r}")
    return text


def _port(text: str) -> int:
    v = _positive_int(text)
    if v > 65535:
        raise argparse.ArgumentTypeError(f"not a port (1..65535): {v}")
    return v


#: Flags shared by several commands: one definition each, so each is validated the same way
#: everywhere (tests/test_cli_conventions.py checks that no command defines its own).
_SHARED: dict[str, dict] = {
    "--mission": {"metavar": "FILE", "help": "mission TOML file, or the name of a shipped one (e.g. paper-default)"},
    "--seed": {"type": _seed, "default": 0, "help": "random seed (episodes, users, fading)"},
    "--episodes": {"type": _positive_int, "help": "episodes"},
    "--eval-every": {"type": _nonneg_int, "help": "greedy evaluation period in training episodes (0: never)"},
    "--json": {"action": "store_true", "help": "print one JSON object on stdout (for scripts) instead of text"},
    "--out": {"metavar": "PATH", "help": "output folder"},
    "--speedup": {"type": _speedup, "help": "time warp (simulated seconds per wall-clock second)"},
    "--base-port": {
        "type": _port,
        "default": 14580,
        "help": "UDP port of UAV 1's MAVLink (PX4 SITL: 14580); UAV i: +i-1",
    },
    "--firmware": {
        "choices": ["px4-sitl", "ardupilot-sitl", "mixed"],
        "help": "fly real autopilot firmware instead of the software vehicles: PX4 v1.14 SITL (SIH, real time only), "
        "ArduCopter 4.6 SITL, or alternating; free-running, at the launch spots (docs/AUTOPILOTS.md, 'Real firmware')",
    },
    "--sitl": {
        "metavar": "PATH",
        "help": "--firmware: the folder holding arducopter or PX4's run.sh (default: $HDWDRL_ARDUPILOT_SITL / "
        "$HDWDRL_PX4_SITL)",
    },
    "--autopilot": {
        "choices": ["px4", "ardupilot", "mixed"],
        "default": "px4",
        "help": "the simulated vehicles' autopilot personality (mixed: alternating PX4 and ArduCopter)",
    },
    "--signing-key": {
        "metavar": "PASSPHRASE",
        "help": "MAVLink 2 signing: vehicles refuse (and count) unsigned or wrongly signed frames, the service "
        "signs all it sends; the key is the passphrase's SHA-256 as MAVProxy's `signing setup` makes it "
        "(default: $PLANNER_SIGNING_KEY, or no signing)",
    },
    "--web": {"type": _port, "metavar": "PORT", "help": "serve a live view of the mission in the browser on this port"},
    "--web-host": {"default": "127.0.0.1", "help": "address of the live view (loopback: this machine only)"},
    "--key-prefix": {
        "type": _key_prefix,
        "default": "hdw",
        "help": "zenoh key prefix of the mission's keys (PREFIX/MISSION/...): missions that share a zenoh "
        "network need distinct prefixes or mission names",
    },
    "--zenoh": {
        "metavar": "ENDPOINT",
        "help": f"the mission's zenoh endpoint: sim listens on it, serve connects to it, "
        f"demo does both (default {DEFAULT_ZENOH}, or the --zenoh-config file's endpoints)",
    },
    "--zenoh-config": {
        "metavar": "FILE",
        "help": "a zenoh JSON5 configuration file (router, TLS, ...) instead of "
        "the embedded defaults (peer mode, multicast scouting off)",
    },
}


def _add(p: argparse.ArgumentParser, flag: str, **override) -> None:
    """Add a shared flag; ``override`` may change its default, help or required, never its type."""
    assert "type" not in override, "a shared flag keeps its validation"
    p.add_argument(flag, **{**_SHARED[flag], **override})


def _add_zenoh_args(p: argparse.ArgumentParser, legacy: str, extra: str) -> None:
    """``--zenoh`` and ``--zenoh-config``, plus the command's two old flags: ``legacy`` (now an
    alias of ``--zenoh``) and ``extra`` (the other direction's endpoints, kept for old scripts)."""
    _add(p, "--zenoh")
    _add(p, "--zenoh-config")
    p.add_argument(legacy, dest="zenoh_legacy", nargs="*", metavar="ENDPOINT", help="deprecated: use --zenoh")
    verb = "listen on" if extra == "--zenoh-listen" else "connect to"
    p.add_argument(extra, nargs="*", metavar="ENDPOINT", default=[],
                   help=f"also {verb} these zenoh endpoints (deprecated: use --zenoh-config)")  # fmt: skip


def _add_executor_args(p: argparse.ArgumentParser, backend: str = "auto") -> None:
    """Where training runs go: --jobs, --backend, --ray-address (train's seeds, compare, sweep)."""
    p.add_argument("--jobs", type=_positive_int, default=2, help="runs in parallel (local Ray CPUs or processes)")
    p.add_argument(
        "--backend",
        choices=["auto", "ray", "pool"],
        default=backend,
        help="auto: Ray when installed (pip install '.[ray]'), else a process pool; the results are the same",
    )
    p.add_argument("--ray-address", metavar="ADDR", help="a running Ray cluster (ray://head:10001)")


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("hdwdrl-planner")
    except PackageNotFoundError:  # run from a source tree that was never installed
        return "unknown"


def build_parser() -> argparse.ArgumentParser:
    from policies.methods import METHODS, TEACHER_CANDIDATES

    p = _Parser(
        prog="planner",
        description="HDWDRL multi-UAV coverage + communication planner",
        formatter_class=_Help,
        epilog="exit status: 0 success, 1 mission not achieved, 2 usage or input error, 130 interrupted (Ctrl-C)",
    )
    p.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser, metavar="COMMAND")

    def command(name: str, text: str) -> argparse.ArgumentParser:
        return sub.add_parser(name, help=text, description=text, formatter_class=_Help)

    ev = command("evaluate", "run episodes of a mission with a planner and report C(T), R(T), T")
    _add(ev, "--mission", required=True)
    _add_planner_args(ev, "none, give --method or --policy")
    _add(ev, "--episodes", default=100)
    _add(ev, "--seed")
    _add(ev, "--json")
    ev.add_argument(
        "--full",
        action="store_true",
        help="run every episode to the paper's termination (not just to T) and report C, R at the end too",
    )
    ev.set_defaults(func=_cmd_evaluate)

    tr = command("train", "train a policy offline on a mission")
    _add(tr, "--mission", required=True)
    tr.add_argument(
        "--method", required=True, type=_method, metavar="NAME", help=f"learned method: {', '.join(METHODS)}"
    )
    _add(tr, "--episodes", default=2500, help="training episodes (2500: a policy to fly; planner compare uses 300)")
    _add(tr, "--seed")
    _add(tr, "--out", required=True, help="output folder: checkpoints, episodes.csv, TensorBoard")
    _add(tr, "--eval-every", default=50)
    tr.add_argument(
        "--eval-episodes",
        type=_positive_int,
        default=50,
        help="episodes per greedy evaluation (the best one is best.pt)",
    )
    tr.add_argument(
        "--train-until",
        choices=["termination", "completion"],
        default="termination",
        help="end training episodes at the paper's termination or at T (docs/PAPER.md)",
    )
    tr.add_argument(
        "--teacher",
        choices=["both", "auto", "none", *TEACHER_CANDIDATES, "lookahead"],
        default="both",
        help="reference planner to learn from first: auto, the mission's best one; none, the paper's learner "
        "(as in planner compare); both: with --seeds, every other run without a teacher (docs/PAPER.md)",
    )
    tr.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a setting of policies/config.py's Config, e.g. n_envs=16 or lr_dqn=5e-4 (repeatable)",
    )
    tr.add_argument(
        "--seeds",
        type=_positive_int,
        default=2,
        help="independent runs, seeds SEED..SEED+N-1, trained in parallel; the one with the best T on validation "
        "episodes of their own is kept (1: a single run)",
    )
    _add_executor_args(tr, backend="pool")  # two runs: not worth starting Ray for
    tr.add_argument("--progress", action="store_true", help="show the progress bar even when not on a terminal")
    _add(tr, "--json")
    tr.set_defaults(func=_cmd_train)

    im = command("improve", "improve a trained policy by rollout policy iteration (policies/improve.py)")
    _add(im, "--mission", required=True)
    im.add_argument("--policy", metavar="FILE", help="checkpoint to improve (default: the mission's shipped policy)")
    _add(im, "--out", required=True, help="output folder: round<r>.pt, best.pt, improve.csv, TensorBoard tb/")
    im.add_argument("--rounds", type=_positive_int, default=2, help="rounds of rollouts and fitting")
    _add(im, "--episodes", default=600, help="rollout episodes per round")
    im.add_argument("--steps", type=_positive_int, default=6000, help="fitting updates per round")
    im.add_argument("--val-episodes", type=_positive_int, default=300,
                    help="validation episodes (seed 7777) that choose among the fitted policies")  # fmt: skip
    _add(im, "--seed")
    im.add_argument("--jobs", type=_positive_int, default=2, help="processes for the rollouts")
    im.add_argument("--progress", action="store_true", help="show progress bars even when not on a terminal")
    _add(im, "--json")
    im.set_defaults(func=_cmd_improve)

    cp = command("compare", "train every method on several seeds and compare (the paper's Fig. 2)")
    _add(cp, "--mission", required=True)
    cp.add_argument("--seeds", type=_positive_int, default=5, help="training seeds per method")
    _add(cp, "--episodes", default=300, help="training episodes per run")
    cp.add_argument(
        "--methods",
        nargs="+",
        metavar="METHOD[key=value,...]",
        help=f"methods ({', '.join(METHODS)}), each optionally with overrides, e.g. "
        "'static[static_weight_cov=0.1]' or 'hdwdrl[delta_0=0.15]' (default: all five as configured)",
    )
    _add_executor_args(cp)
    _add(cp, "--eval-every", default=10)
    _add(cp, "--out", default="runs/compare")
    _add(cp, "--json")
    cp.set_defaults(func=_cmd_compare)

    sw = command("sweep", "train missions x methods x seeds x hyper-parameters from one TOML file (docs/RESULTS.md)")
    sw.add_argument("--config", required=True, metavar="FILE", help="sweep TOML (policies/sweep.py)")
    _add_executor_args(sw)
    _add(sw, "--out", default="runs/sweep")
    _add(sw, "--json")
    sw.set_defaults(func=_cmd_sweep)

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
    sm.add_argument("--base-client-port", type=_port, default=14540, help="where UAV 1 sends first (MAVSDK: 14540)")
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

    ex = command("export-plan", "routes per UAV as QGroundControl .plan files")
    _add(ex, "--mission", required=True)
    ex.add_argument("--db", metavar="FILE", help="a service database: export the routes flown")
    _add_planner_args(ex, "the mission's shipped hdwdrl policy; without --db: the routes it plans in the world model")
    _add(ex, "--seed", help="seed of the world-model episode planned (without --db)")
    _add(ex, "--out", default=None, help="output folder (default: runs/plans/<database name>, or "
         "runs/plans/<mission>-seed<seed> for planned routes)")  # fmt: skip
    _add(ex, "--json")
    ex.set_defaults(func=_cmd_export_plan)

    bd = command("bound", "lower bound on the completion time T of a mission")
    _add(bd, "--mission", required=True)
    _add(bd, "--json")
    bd.set_defaults(func=_cmd_bound)

    op = command("optimum", "exact coverage optimum (fewest slots to C >= rho_c) by CP-SAT, replayed in the World")
    _add(op, "--mission", required=True)
    op.add_argument("--time-limit", type=_positive_float, default=600.0, help="seconds for all solves together")
    op.add_argument("--workers", type=_positive_int, default=2, help="CP-SAT search workers")
    _add(op, "--json", help="print one JSON object (routes included)")
    op.add_argument("--out", metavar="FILE", help="write the result with the routes as JSON here")
    op.set_defaults(func=_cmd_optimum)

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
    be.add_argument("--policy", metavar="FILE", help="bench fidelity: a checkpoint instead of --method")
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
    return p


#: Commands whose --out is a file (the rest: a folder).
_OUT_IS_FILE = ("optimum",)


def _check_out(args: argparse.Namespace) -> None:
    """A command's --out is usable before any work starts (a training must not find out after
    46 s that it cannot write): a folder, or one that can be made (its nearest existing parent
    a writable folder); for a file, its folder so. Nothing is created here: a command refused
    for another reason leaves no empty folder behind."""
    out = getattr(args, "out", None)
    if not out:
        return
    path = Path(out)
    if args.command in _OUT_IS_FILE:
        if path.is_dir():
            raise CliError(f"--out {out}: is a folder; give a file name")
        path = path.parent
    if path.exists() and not path.is_dir():
        raise CliError(f"--out {out}: {path} exists and is not a folder")
    existing = next((p for p in (path, *path.absolute().parents) if p.exists()), Path("/"))
    if not existing.is_dir():
        raise CliError(f"--out {out}: cannot create the folder {path} ({existing} is not a folder)")
    try:  # the one sure test (root passes os.access anywhere, yet cannot write /proc): try it
        os.rmdir(tempfile.mkdtemp(prefix=".planner-out-check-", dir=existing))
    except OSError as exc:
        what = "is not writable" if existing == path else f"cannot be created in {existing}"
        raise CliError(f"--out {out}: the folder {path} {what} ({exc.strerror or exc})") from None


def main(argv: Sequence[str] | None = None) -> int:
    # `kill -USR1 <pid>` prints every thread's stack on stderr, without stopping the process:
    # what a hung command is doing (written by the C handler, so even if Python cannot run)
    import contextlib
    import faulthandler
    import signal

    # (not where stderr is no file: main() called in-process, under pytest's capture)
    if hasattr(signal, "SIGUSR1"):
        with contextlib.suppress(AttributeError, ValueError, OSError):
            faulthandler.register(signal.SIGUSR1, all_threads=True)
    parser = build_parser()
    args = parser.parse_args(argv)
    if hasattr(args, "mission"):
        args.mission = resolve_mission_path(args.mission)
    if args.command in POOL_COMMANDS:
        # SIGTERM as Ctrl-C: its default would end this process alone, and the pool's workers
        # (children of the forkserver) trained on, on every core, with no one to read their results
        signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        _check_out(args)
        return int(args.func(args) or 0)
    except (MissionError, CliError, CheckpointError) as exc:
        print(f"planner: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("planner: interrupted", file=sys.stderr, flush=True)
        if args.command in POOL_COMMANDS:
            # Their workers are stopped already (policies.sweep.execute); the interpreter's exit
            # would still join the process pool's manager thread, which can wait on a worker
            # that was starting when Ctrl-C came (a run beside two busy loops once took over 30 s
            # to end): leave at once.
            sys.stdout.flush()
            os._exit(130)
        return 130


if __name__ == "__main__":
    sys.exit(main())
