"""The offline commands: ``evaluate``, ``train``, ``improve``, ``compare``, ``sweep``, ``bound``,
``generate``, ``optimum`` (the world model, the learner and the experiments; nothing here flies)."""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable
from pathlib import Path

from planner.cli.common import (
    CliError,
    _add,
    _add_executor_args,
    _add_planner_args,
    _method,
    _planner,
    _positive_float,
    _positive_int,
)
from sim_bridge.world.mission import load_mission


def add_commands(command: Callable[[str, str], argparse.ArgumentParser]) -> None:
    """Add this module's commands; ``command(name, text)`` makes one sub-parser."""
    from policies.learner.methods import METHODS, TEACHER_CANDIDATES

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
    _add(tr, "--mission", help="mission TOML file, or the name of a shipped one (required unless --resume)")
    tr.add_argument(
        "--method",
        type=_method,
        metavar="NAME",
        help=f"learned method: {', '.join(METHODS)} (required unless --resume)",
    )
    _add(tr, "--episodes", default=None,
         help="training episodes (default 2500: a policy to fly; planner compare uses 300); with --init, "
         "rollout episodes of the general policy on the mission (default 300)")  # fmt: skip
    tr.add_argument("--init", metavar="general|FILE",
                    help="fine-tune the general policy (the shipped one, or a general checkpoint FILE) for this "
                    "mission instead of training a per-mission one: rollouts priced move by move, the fit from its "
                    "weights, the anchor margin validated (policies/experiments/general.py fine_tune); OUT/best.pt "
                    "is the policy to fly, with --policy")  # fmt: skip
    _add(tr, "--seed")
    _add(tr, "--out", help="output folder: checkpoints, episodes.csv, TensorBoard (required unless --resume)")
    tr.add_argument("--resume", metavar="DIR",
                    help="go on with an interrupted train in DIR, with the settings it was started with "
                    "(DIR/train.json): each run from its last snapshot, finished runs kept; --jobs, --backend, "
                    "--progress and --json still apply")  # fmt: skip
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
        help="a setting of policies/learner/config.py's Config, e.g. n_envs=16 or lr_dqn=5e-4 (repeatable)",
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
    im = command("improve", "improve a trained policy by rollout policy iteration (policies/experiments/improve.py)")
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
    tg = command("train-general", "train the one policy for every mission on generated missions "
                 "(policies/experiments/general.py)")  # fmt: skip
    _add(tg, "--out", required=True, help="output folder: general.pt, round<r>.pt, train-general.csv/.json, tb/")
    tg.add_argument("--missions", type=_positive_int, default=48, help="generated training missions per round")
    tg.add_argument("--rounds", type=_positive_int, default=2, help="rounds of rollouts and fitting")
    _add(tg, "--episodes", default=2, help="rollout episodes per mission")
    tg.add_argument("--steps", type=_positive_int, default=3000, help="fitting updates per round")
    _add(tg, "--eval-every", default=500, help="fitting updates between validations (0: only after the last)")
    tg.add_argument("--val-missions", type=_positive_int, default=12,
                    help="validation missions (generator seeds from 900000, never trained on)")  # fmt: skip
    _add(tg, "--seed")
    tg.add_argument("--jobs", type=_positive_int, default=2, help="processes for the rollouts")
    tg.add_argument("--progress", action="store_true", help="show progress bars even when not on a terminal")
    _add(tg, "--json")
    tg.set_defaults(func=_cmd_train_general)
    zs = command("zero-shot", "the general policy against the best reference planner on missions it never saw")
    zs.add_argument("--policy", metavar="FILE", help="a general checkpoint (default: the shipped general.pt)")
    zs.add_argument("--held-out", type=_positive_int, default=50, metavar="N",
                    help="generated missions of the held-out seeds 1000000 ... + N - 1")  # fmt: skip
    zs.add_argument("--mission-files", nargs="*", metavar="FILE",
                    help="mission files too (default: all in missions/; bare --mission-files: none)")  # fmt: skip
    _add(zs, "--episodes", default=8, help="world-model episodes per mission, the same for every planner")
    _add(zs, "--seed", default=1000, help="the episodes' first seed (the anchor is chosen on seed 0)")
    zs.add_argument("--jobs", type=_positive_int, default=2, help="processes (a mission each)")
    _add(zs, "--out", default="runs/zero-shot", help="output folder: zero-shot.csv/.json/.png")
    zs.add_argument("--progress", action="store_true", help="show progress bars even when not on a terminal")
    _add(zs, "--json")
    zs.set_defaults(func=_cmd_zero_shot)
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
    sw.add_argument("--config", required=True, metavar="FILE", help="sweep TOML (policies/experiments/sweep.py)")
    _add_executor_args(sw)
    _add(sw, "--out", default="runs/sweep")
    _add(sw, "--json")
    sw.set_defaults(func=_cmd_sweep)
    bd = command("bound", "lower bound on the completion time T of a mission")
    _add(bd, "--mission", required=True)
    _add(bd, "--json")
    bd.set_defaults(func=_cmd_bound)
    ge = command("generate", "missions from the generator's distribution (policies/experiments/generator.py)")
    _add(ge, "--seed", default=0, help="the first generator seed (from 1000000 on: held out, never trained on)")
    ge.add_argument("--count", type=_positive_int, default=1, help="this many missions, seeds --seed onwards")
    _add(ge, "--out", default="runs/generated", help="folder of the mission files (gen-<seed>.toml)")
    ge.add_argument("--check", action="store_true",
                    help="also fly the reference planners on each (4 episodes): does one complete it?")  # fmt: skip
    _add(ge, "--json")
    ge.set_defaults(func=_cmd_generate)
    op = command("optimum", "exact coverage optimum (fewest slots to C >= rho_c) by CP-SAT, replayed in the World")
    _add(op, "--mission", required=True)
    op.add_argument("--time-limit", type=_positive_float, default=600.0, help="seconds for all solves together")
    op.add_argument("--workers", type=_positive_int, default=2, help="CP-SAT search workers")
    _add(op, "--json", help="print one JSON object (routes included)")
    op.add_argument("--out", metavar="FILE", help="write the result with the routes as JSON here")
    op.set_defaults(func=_cmd_optimum)


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from planner.evaluate import format_summary, run_episodes, summarise
    from policies.planners.protocol import StallGuard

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


#: The file in a train's --out that says how it was started, and what it holds: the arguments
#: that define its runs (not where or how visibly they run).
TRAIN_FILE = "train.json"
RUN_ARGS = ("mission", "method", "seed", "seeds", "episodes", "eval_every", "eval_episodes", "train_until", "teacher",
            "set")  # fmt: skip


def _resumed(args: argparse.Namespace) -> None:
    """``--resume DIR``: the run-defining arguments from DIR/train.json, --out = DIR."""
    given = [f for f, v in (("--mission", args.mission), ("--method", args.method), ("--out", args.out)) if v]
    if given:
        raise CliError(f"--resume takes the run's settings from its {TRAIN_FILE}: drop {', '.join(given)}")
    folder = Path(args.resume)
    try:
        saved = json.loads((folder / TRAIN_FILE).read_text())
        if not isinstance(saved, dict) or set(saved) != set(RUN_ARGS):
            raise ValueError("not the arguments of a train")
    except FileNotFoundError:
        raise CliError(f"--resume {folder}: no {TRAIN_FILE} there (not a folder planner train wrote)") from None
    except (OSError, ValueError) as exc:
        raise CliError(f"--resume {folder}: unreadable {TRAIN_FILE} ({exc})") from None
    for key, value in saved.items():
        setattr(args, key, value)
    args.out = str(folder)


def _cmd_train(args: argparse.Namespace) -> int:
    from policies.learner.methods import METHODS

    if args.init is not None:
        return _fine_tune(args)
    if args.episodes is None:
        args.episodes = 2500
    if args.resume is not None:
        _resumed(args)
    missing = [f for f, v in (("--mission", args.mission), ("--method", args.method), ("--out", args.out)) if v is None]
    if missing:
        raise CliError(f"the following arguments are required: {', '.join(missing)} (or --resume DIR)")
    if args.method not in METHODS:  # before torch is imported: a usage error should be instant
        raise CliError(f"--method {args.method} is not a learned method; train one of {', '.join(METHODS)}")
    from policies.experiments.sweep import VALIDATION_EPISODES as VALIDATION
    from policies.learner.config import parse_setting, setting_types
    from policies.learner.hdwdrl import Config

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
    resume = args.resume is not None
    if not resume:  # what --resume needs to train the same runs again
        out.mkdir(parents=True, exist_ok=True)
        started = {k: str(Path(v).resolve()) if k == "mission" else v for k, v in vars(args).items() if k in RUN_ARGS}
        (out / TRAIN_FILE).write_text(json.dumps(started, indent=1))
    over = {k: getattr(cfg, k) for k in TRAIN_OPTIONS}
    over.update(sets)
    if args.seeds > 1:
        from policies.experiments.sweep import train_best_of

        seeds = list(range(args.seed, args.seed + args.seeds))
        # "both": every other run learns from scratch (the paper's learner) instead of from the teacher
        teachers = ["auto" if k % 2 == 0 else "none" for k in range(args.seeds)] if args.teacher == "both" else None
        overs = [{**over, "teacher": teachers[k]} if teachers else over for k in range(args.seeds)]
        run, runs = train_best_of(str(args.mission), args.method, overs, seeds, out, jobs=args.jobs,
                                  backend=args.backend, ray_address=args.ray_address,
                                  progress=sys.stderr.isatty() or args.progress, resume=resume)  # fmt: skip
    else:
        from policies.learner.hdwdrl import train_to_folder

        run, runs = train_to_folder(mission, cfg, out, progress=sys.stderr.isatty() or args.progress, resume=resume), []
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


def _settings(cls, **values):
    """A settings dataclass of ``values``; what its own checks refuse, as a one-line error."""
    try:
        return cls(**values)
    except ValueError as exc:
        raise CliError(str(exc)) from None


def _fine_tune(args: argparse.Namespace) -> int:
    """``planner train --init general|FILE``: the general policy fine-tuned for one mission."""
    if args.resume is not None:
        raise CliError("--init starts a fine-tune from the general policy; it takes no --resume")
    missing = [f for f, v in (("--mission", args.mission), ("--out", args.out)) if v is None]
    if missing:
        raise CliError(f"the following arguments are required with --init: {', '.join(missing)}")
    if args.method not in (None, "hdwdrl"):
        raise CliError(f"--init fine-tunes the general hdwdrl policy; --method {args.method} cannot start from it")
    ignored = [f for f, v in (("--set", args.set), ("--seeds", args.seeds != 2)) if v]
    if ignored:
        raise CliError(f"{', '.join(ignored)}: a setting of the per-mission learner, not of --init's fine-tune")
    from policies.experiments.general import FineTuneConfig, fine_tune
    from policies.learner import checkpoint

    mission = load_mission(args.mission)
    init = checkpoint.shipped_general() if args.init == "general" else Path(args.init)
    if args.init == "general" and not checkpoint.paths(init)[0].exists():
        raise CliError(f"--init general: no general policy shipped at {init}; train one with planner train-general")
    checkpoint.load_general(init)  # refused here with one line (not a general checkpoint, another layout)
    cfg = _settings(FineTuneConfig, episodes=args.episodes or 300, seed=args.seed)
    s = fine_tune(mission, init, Path(args.out), cfg, jobs=args.jobs, progress=sys.stderr.isatty() or args.progress)
    if args.json:
        print(json.dumps(s, default=float))
        return 0
    how = f"fine-tuned, anchor margin {s['anchor_margin']:g}" if s["fine_tuned"] else "no gain: kept as it came"
    print(f"fine-tuned {init} for {mission.mission.name} on the {s['anchor']} planner: {s['rows']} rows from "
          f"{s['episodes']} episodes ({s['rollout_s']:.0f} s of rollouts), {s['wall_s']:.0f} s in all")  # fmt: skip
    print(f"  validation T ({s['validation_episodes']} episodes of seed {s['validation_seed']}): "
          f"{s['start_T']:.2f} as it came -> {s['best_T']:.2f} ({how})")  # fmt: skip
    print(f"  the policy to fly: {s['best']} (planner evaluate --mission {args.mission} --policy {s['best']})")
    return 0


def _cmd_improve(args: argparse.Namespace) -> int:
    from policies.experiments.improve import ImproveConfig, improve
    from policies.learner import checkpoint

    mission = load_mission(args.mission)
    policy = Path(args.policy) if args.policy else checkpoint.shipped(mission)
    if not checkpoint.paths(policy)[0].exists():
        raise CliError(f"--policy {policy}: no such checkpoint (train one with planner train)")
    checkpoint.load_policy(policy, mission)  # refuse a checkpoint of another mission before any rollout
    cfg = _settings(ImproveConfig, rounds=args.rounds, episodes=args.episodes, seed=args.seed, steps=args.steps,
                    val_episodes=args.val_episodes)  # fmt: skip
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


def _cmd_train_general(args: argparse.Namespace) -> int:
    from policies.experiments.general import GeneralConfig, train_general

    cfg = _settings(GeneralConfig, missions=args.missions, rounds=args.rounds, episodes=args.episodes,
                    steps=args.steps, eval_every=args.eval_every or args.steps, val_missions=args.val_missions,
                    seed=args.seed)  # fmt: skip
    s = train_general(Path(args.out), cfg, jobs=args.jobs, progress=sys.stderr.isatty() or args.progress)
    if args.json:
        print(json.dumps(s, default=float))
        return 0
    print(f"general policy: {s['best']} in {s['wall_s']:.0f} s; validation margin T - T(best reference) over "
          f"{cfg.val_missions} missions: {s['validation_margin']:+.2f} slots")  # fmt: skip
    for r in s["rounds"]:
        print(f"  round {r['round']}: {r['rows']} rows, margin {r['validation_margin']:+.2f} "
              f"({'kept' if r['kept'] else 'no gain: stopped'})")  # fmt: skip
    return 0


def _cmd_zero_shot(args: argparse.Namespace) -> int:
    from policies.experiments.general import write_zero_shot, zero_shot
    from policies.experiments.generator import HELD_OUT_BASE
    from policies.learner import checkpoint
    from sim_bridge.world.mission import resolve_mission_path, shipped_missions, shipped_missions_dir

    path = Path(args.policy) if args.policy else checkpoint.shipped_general()
    checkpoint.load_general(path)  # refused here with one line, before any mission flies
    if args.mission_files is None:
        files = [str(shipped_missions_dir() / f"{name}.toml") for name in shipped_missions()]
    else:
        files = [resolve_mission_path(f) for f in args.mission_files]
    for f in files:
        load_mission(f)  # a broken file: one line now, not a worker's traceback later
    sources = [f"gen:{HELD_OUT_BASE + k}" for k in range(args.held_out)] + files
    rows = zero_shot(path, sources, args.episodes, args.seed, args.jobs, sys.stderr.isatty() or args.progress)
    s = write_zero_shot(rows, args.out)
    if args.json:
        print(json.dumps({"summary": s, "missions": rows}, default=float))
        return 0
    for r in rows:
        print(f"{r['name']:>24} {r['grid']:>6} {r['uavs']:>3} UAVs {r['users']:>4} users: "
              f"general T {r['general_T']:7.2f} "
              f"({r['general_success']:.0%}) on {r['anchor']}, best reference {r['best_reference']} "
              f"{r['best_reference_T']:7.2f}: margin {r['margin']:+.2f}")  # fmt: skip
    print(f"{s['missions']} missions: success >= 99 % on {s['success_99']:.0%}, at or below the best reference on "
          f"{s['at_or_below']:.0%}, strictly below on {s['strictly_below']:.0%}, mean margin {s['mean_margin']:+.3f} "
          f"slots, worst {s['worst_margin']:+.2f} ({Path(args.out) / 'zero-shot.png'})")  # fmt: skip
    return 0


def _cmd_compare(args: argparse.Namespace) -> int:
    from policies.experiments.compare import compare, format_table, parse_variant
    from policies.learner.methods import METHODS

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
    from policies.experiments.runs import ray_available
    from policies.experiments.sweep import SweepError, format_summary, load_sweep, sweep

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


def _cmd_generate(args: argparse.Namespace) -> int:
    from policies.experiments.generator import check, draw, split, to_toml

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for seed in range(args.seed, args.seed + args.count):
        m = draw(seed)
        path = out / f"{m.mission.name}.toml"
        path.write_text(to_toml(m), encoding="utf-8")
        row = {"seed": seed, "split": split(seed), "file": str(path), "description": m.mission.description,
               "slots_per_budget": m.slots_per_budget}  # fmt: skip
        if args.check:
            row |= check(m)
        rows.append(row)
        if not args.json:
            extra = ""
            if args.check:
                ok = "feasible" if row["feasible"] else "NOT completed by any reference planner"
                best = min((row[f"{n}_T"] for n in ("lawnmower", "greedy", "coverage", "comm")
                            if row[f"{n}_success"] == 1.0), default=float("nan"))  # fmt: skip
                extra = f"; {ok}, best reference T {best:.1f}"
            print(f"{path}: {m.mission.description}, {m.slots_per_budget} slots of energy{extra}", flush=True)
    if args.json:
        print(json.dumps(rows))
    return 0 if not args.check or all(r["feasible"] for r in rows) else 1


def _cmd_bound(args: argparse.Namespace) -> int:
    from dataclasses import asdict

    from policies.planners.bound import mission_bound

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
    from policies.experiments.optimum import OptimumUnavailable, format_result, solve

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


#: Settings of `planner train` that have options of their own (not `--set`).
TRAIN_OPTIONS = ("episodes", "eval_every", "eval_episodes", "train_until", "teacher")
