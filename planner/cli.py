"""The ``planner`` command line: one sub-command per use of the project.

Every user error (a broken mission file, an unknown method, a bad number) ends in one line
on stderr and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

from sim_bridge.mission import MissionError, load_mission


class _Parser(argparse.ArgumentParser):
    """argparse prints the usage block before an error; an operator wants just the error."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if v <= 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {v}")
    return v


def _nonneg_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"must not be negative, got {v}")
    return v


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {v}")
    return v


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from planner.evaluate import format_summary, run_episodes, summarise
    from policies.reference import make_planner

    mission = load_mission(args.mission)
    planner = make_planner(args.method, seed=args.seed)
    results = run_episodes(mission, planner, args.episodes, args.seed, progress=not args.json and sys.stderr.isatty())
    summary = summarise(mission, args.method, args.seed, results)
    print(json.dumps(summary) if args.json else format_summary(summary))
    return 0


def _cmd_bound(args: argparse.Namespace) -> int:
    from dataclasses import asdict

    from policies.bound import mission_bound

    mission = load_mission(args.mission)
    b = mission_bound(mission)
    if args.json:
        print(json.dumps({"mission": mission.mission.name, **asdict(b)}))
        return 0
    print(f"mission {mission.mission.name}: T >= {b.completion_slots} slots")
    print(f"  coverage  C >= {mission.task.rho_c:g}: >= {b.coverage_slots} slots (C = 1: >= {b.full_coverage_slots})")
    print(
        f"  communication R >= {mission.task.rho_r:g}: >= {b.communication_slots} slots "
        f"({b.service_slots} slots of service per user at the best mean rate)"
    )
    print(f"  energy budget: {b.energy_slots} slots")
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from planner.bench import bench_env

    mission = load_mission(args.mission)
    r = bench_env(mission, envs=args.envs, seconds=args.seconds, repeats=args.repeats)
    if args.json:
        print(json.dumps(r))
        return 0
    print(f"mission {r['mission']} ({r['uavs']} UAVs, {r['users']} users), median of {args.repeats}")
    print(f"  single environment : {r['single_slots_per_s']:,.0f} slots/s")
    print(f"  {r['envs']} environments   : {r['batched_uav_steps_per_s']:,.0f} UAV-steps/s")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from policies.reference import PLANNERS

    p = _Parser(prog="planner", description="HDWDRL multi-UAV coverage + communication planner")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    ev = sub.add_parser("evaluate", help="run episodes of a mission and report C(T), R(T), T")
    ev.add_argument("--mission", required=True, help="mission TOML file")
    ev.add_argument("--method", required=True, choices=sorted(PLANNERS), help="planner to evaluate")
    ev.add_argument("--episodes", type=_positive_int, default=100)
    ev.add_argument("--seed", type=_nonneg_int, default=0)
    ev.add_argument("--json", action="store_true", help="print one JSON object")
    ev.set_defaults(func=_cmd_evaluate)

    bd = sub.add_parser("bound", help="lower bound on the completion time T of a mission")
    bd.add_argument("--mission", required=True)
    bd.add_argument("--json", action="store_true")
    bd.set_defaults(func=_cmd_bound)

    be = sub.add_parser("bench", help="speed benchmarks")
    be.add_argument("what", choices=["env"], help="what to benchmark")
    be.add_argument("--mission", default="missions/paper-default.toml")
    be.add_argument("--envs", type=_positive_int, default=256)
    be.add_argument("--seconds", type=_positive_float, default=2.0)
    be.add_argument("--repeats", type=_positive_int, default=5)
    be.add_argument("--json", action="store_true")
    be.set_defaults(func=_cmd_bench)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except MissionError as exc:
        print(f"planner: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("planner: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
