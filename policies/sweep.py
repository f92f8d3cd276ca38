"""Sweeps: missions x methods x seeds x hyper-parameters from one TOML file, on Ray or a process pool.

``planner sweep --config sweep.toml --out runs/sweep`` trains every combination and writes one
run folder: a sub-folder per run (``episodes.csv``, TensorBoard, ``policy.pt``), ``summary.json``
(every run's evaluations and final figures) and ``summary.md`` (final T and success, mean +- std
over seeds, per mission, method and grid point). The sweep file::

    [sweep]
    missions = ["missions/paper-default.toml", "missions/clustered.toml"]  # relative to the file
    methods = ["hdwdrl", "static[static_weight_cov=0.1]"]                  # planner compare's specs
    seeds = [0, 1, 2]                                                       # or a count: seeds = 3
    episodes = 300
    eval_every = 10

    [grid]                      # optional: every Config field, each a list of values to cross
    teacher = ["none", "auto"]
    gamma = [0.9, 0.97]

Where the runs go (:func:`execute`, also behind ``planner compare``): on Ray when it is installed
(``pip install '.[ray]'``), a local Ray with ``jobs`` CPUs or the cluster at ``ray_address``;
otherwise the standard library's process pool. A run depends only on its mission, method,
overrides and seed (training is seeded and single-threaded), so the figures are identical
whichever executor ran them. On a cluster the mission files and the output folder must be on
a file system every node sees (the workers write the checkpoints).
"""

from __future__ import annotations

import importlib.util
import itertools
import json
import multiprocessing
import os
import tomllib
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Any

import numpy as np

from policies.config import Config, setting_types
from sim_bridge.mission import MissionError, load_mission

BACKENDS = ("auto", "ray", "pool")


class SweepError(ValueError):
    """A sweep file that cannot be run; the message is one line naming the file and the key."""


def ray_available() -> bool:
    return importlib.util.find_spec("ray") is not None


def execute(
    fn: Callable[[Any], dict[str, Any]],
    tasks: Sequence[Any],
    jobs: int = 2,
    backend: str = "auto",
    ray_address: str | None = None,
    progress: bool = True,
    desc: str = "runs",
    episodes: Callable[[Any], tuple[int, int]] | None = None,
) -> list[dict[str, Any]]:
    """``[fn(t) for t in tasks]`` on Ray or a process pool, in the order of ``tasks``.

    ``backend``: "ray", "pool", or "auto" (Ray if installed, else the pool; a ``ray_address``
    asks for Ray). ``fn`` must be a module-level function (both executors pickle it).
    ``episodes(task)``: (episodes done, episodes in all) of a training task, read from what it
    writes as it goes: the bar then counts the episodes of every run together, with an ETA,
    instead of sitting at 0 of 2 runs for half an hour.
    """
    from tqdm import tqdm

    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if backend == "auto":
        backend = "ray" if (ray_address or ray_available()) else "pool"
    if backend == "ray" and not ray_available():
        raise ValueError("Ray is not installed: pip install '.[ray]' (or --backend pool)")
    results: list[dict[str, Any] | None] = [None] * len(tasks)
    if episodes is None:
        bar = tqdm(total=len(tasks), desc=f"{desc} ({backend})", disable=not progress)
    else:
        total = sum(episodes(t)[1] for t in tasks)
        bar = tqdm(total=total, desc=f"{len(tasks)} {desc} ({backend})", unit="ep", disable=not progress)

    def tick(finished: int = 0) -> None:
        """A run finished (counted by runs), or the episodes so far (counted by episodes)."""
        if episodes is None:
            bar.update(finished)
        else:
            done = sum(min(*episodes(t)) if results[k] is None else episodes(t)[1] for k, t in enumerate(tasks))
            bar.update(done - bar.n)

    if backend == "ray":
        import ray

        started = not ray.is_initialized()
        if started:
            kw: dict[str, Any] = {"address": ray_address} if ray_address else {"num_cpus": max(1, jobs)}
            ray.init(include_dashboard=False, log_to_driver=False, configure_logging=False, **kw)
        remote = ray.remote(num_cpus=1)(fn)
        index = {remote.remote(t): k for k, t in enumerate(tasks)}
        pending = list(index)
        try:
            while pending:
                # a bounded wait: Ctrl-C reaches Python between two waits, not after the last run
                done, pending = ray.wait(pending, num_returns=1, timeout=0.5)
                for ref in done:
                    results[index[ref]] = ray.get(ref)
                tick(len(done))
        except KeyboardInterrupt:
            for ref in pending:
                ray.cancel(ref, force=True)
            raise
        finally:
            bar.close()
            if started:
                ray.shutdown()
    else:
        jobs = max(1, min(jobs, len(tasks), os.cpu_count() or 1))
        # forkserver: a worker starts from a clean interpreter, not a fork of this one (whose Ray,
        # numba or zenoh threads a fork would copy half-way: workers then crash under load)
        ctx = multiprocessing.get_context("forkserver")
        # Ctrl-C ends the process at once (os._exit), before the pool's queues release their
        # semaphores; the resource tracker (a child, started with this environment) then removes
        # them, as it is there to do, but also printed a UserWarning about each one to the user
        os.environ.setdefault("PYTHONWARNINGS", "ignore:resource_tracker:UserWarning")
        pool = ProcessPoolExecutor(jobs, mp_context=ctx, initializer=_start_worker, initargs=(os.getpid(),))
        try:
            futures = {pool.submit(fn, t): k for k, t in enumerate(tasks)}
            pending = set(futures)
            while pending:
                # a bounded wait, as with Ray: this thread runs Python at least every 0.5 s
                done, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
                for f in done:
                    results[futures[f]] = f.result()
                tick(len(done))
        except KeyboardInterrupt:  # Ctrl-C: stop the workers now rather than after their runs
            workers = list(getattr(pool, "_processes", {}).values()) + multiprocessing.active_children()
            for proc in workers:
                proc.terminate()
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        finally:
            bar.close()
        pool.shutdown()
    return [r for r in results if r is not None]


def _start_worker(parent: int) -> None:
    """Set up a pool worker: Ctrl-C is the parent's to handle (it stops the workers, rather than
    each printing a traceback), and the worker ends as soon as the parent has gone.

    The parent's terminate() on Ctrl-C misses a worker whose start a signal interrupted (it is
    not yet in the pool's table); such a worker would wait on the call queue forever, and keep
    the forkserver and the resource tracker alive with it. Watching the parent also covers a
    parent killed with SIGKILL, which no handler sees.
    """
    import signal
    import threading

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    threading.Thread(target=_exit_with, args=(parent,), name="parent-watch", daemon=True).start()


def _exit_with(parent: int) -> None:
    """End this process as soon as process ``parent`` has ended (a pidfd turns readable then)."""
    import select
    import time

    try:
        fd = os.pidfd_open(parent)
    except (AttributeError, OSError):  # no pidfd (old kernel, not Linux): poll instead
        while _alive(parent):
            time.sleep(0.2)
    else:
        select.select([fd], [], [])
    os._exit(1)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    return True


# --------------------------------------------------------------------------- the sweep file
def load_sweep(path: str | Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """The sweep file's settings and its runs (one dict per mission x method x grid point x seed).

    Everything is checked before any training starts: missions load, method specs parse,
    grid keys are Config fields with values of the field's type.
    """
    from policies.compare import parse_variant

    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise SweepError(f"{path}: no such file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise SweepError(f"{path}: not TOML ({exc})") from None
    sw = doc.get("sweep")
    if not isinstance(sw, dict):
        raise SweepError(f"{path}: missing [sweep] table")
    unknown = set(doc) - {"sweep", "grid"} or set(sw) - {"missions", "methods", "seeds", "episodes", "eval_every"}
    if unknown:
        raise SweepError(f"{path}: unknown key(s) {', '.join(sorted(unknown))}")

    def need_list(key: str, kind: type) -> list:
        v = sw.get(key)
        if not isinstance(v, list) or not v or not all(isinstance(x, kind) for x in v):
            raise SweepError(f"{path}: [sweep] {key} must be a non-empty list of {kind.__name__}")
        return v

    missions = [m if Path(m).is_absolute() else str((path.parent / m).resolve()) for m in need_list("missions", str)]
    for m in missions:
        try:
            load_mission(m)
        except MissionError as exc:
            raise SweepError(f"{path}: [sweep] missions: {exc}") from None
    methods = need_list("methods", str)
    for spec in methods:
        try:
            parse_variant(spec)
        except ValueError as exc:
            raise SweepError(f"{path}: [sweep] methods: {exc}") from None
    seeds = sw.get("seeds", 3)
    if isinstance(seeds, int) and not isinstance(seeds, bool) and seeds > 0:
        seeds = list(range(seeds))
    elif not (isinstance(seeds, list) and seeds and all(isinstance(s, int) and s >= 0 for s in seeds)):
        raise SweepError(f"{path}: [sweep] seeds must be a positive count or a list of seeds >= 0")
    settings = {"episodes": sw.get("episodes", 300), "eval_every": sw.get("eval_every", 10)}
    if not (isinstance(settings["episodes"], int) and settings["episodes"] > 0):
        raise SweepError(f"{path}: [sweep] episodes must be a positive integer")
    if not (isinstance(settings["eval_every"], int) and settings["eval_every"] >= 0):
        raise SweepError(f"{path}: [sweep] eval_every must be an integer >= 0")
    grid = doc.get("grid", {})
    types = setting_types()
    for key, values in grid.items():
        if key not in types:
            raise SweepError(f"{path}: [grid] {key} is not a training setting (see policies/config.py)")
        kind = float if types[key] is float else types[key]
        ok = (
            isinstance(values, list)
            and values
            and all(
                isinstance(v, kind) or (kind is float and isinstance(v, int) and not isinstance(v, bool))
                for v in values
            )
        )
        if not ok:
            raise SweepError(f"{path}: [grid] {key} must be a non-empty list of {kind.__name__}")
    points = [dict(zip(grid, combo, strict=True)) for combo in itertools.product(*grid.values())] or [{}]
    runs = [
        {"mission": m, "method": spec, "grid": point, "seed": s, **settings}
        for m in missions
        for spec in methods
        for point in points
        for s in seeds
    ]
    for r in runs[: len(missions) * len(methods) * len(points)]:  # one per combination: bad values refuse here
        try:
            name, over = parse_variant(r["method"])
            Config.from_mission(load_mission(r["mission"]), name, seed=0, **{**over, **r["grid"]})
        except ValueError as exc:
            raise SweepError(f"{path}: {r['method']} with {r['grid']}: {exc}") from None
    return {"file": str(path), "seeds": seeds, **settings, "grid": grid}, runs


def run_label(run: dict[str, Any]) -> str:
    """``mission/method/key=value,...`` (grid point), the summary's row name."""
    point = ",".join(f"{k}={v}" for k, v in run["grid"].items())
    return f"{Path(run['mission']).stem}/{run['method']}" + (f"/{point}" if point else "")


def episodes_done(folder: str | Path) -> int:
    """Episodes a training run has finished so far: the rows of its ``episodes.csv`` (written
    and flushed one per episode by ``policies.hdwdrl.train``); 0 before it starts."""
    try:
        with open(Path(folder) / "episodes.csv", "rb") as f:
            return max(0, sum(1 for _ in f) - 1)
    except OSError:
        return 0


def _train_run(task: tuple[dict[str, Any], str]) -> dict[str, Any]:
    """One sweep run (module level: Ray and the pool pickle it)."""
    from policies.compare import _train_one

    run, out = task
    res = _train_one((run["mission"], run["method"], run["seed"], run["episodes"], out, run["eval_every"], run["grid"]))
    return {**run, "label": run_label(run), "folder": out, **{k: res[k] for k in ("wall_s", "evaluations", "final")}}


def sweep(
    path: str | Path,
    out_dir: Path,
    jobs: int = 2,
    backend: str = "auto",
    ray_address: str | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Run a sweep file; write ``summary.json`` and ``summary.md`` into ``out_dir``; return the summary."""
    from policies.compare import _folder

    settings, runs = load_sweep(path)
    out_dir.mkdir(parents=True, exist_ok=True)
    tasks = [(r, str(out_dir.resolve() / _folder(run_label(r).replace("/", "__")) / f"seed{r['seed']}")) for r in runs]
    results = execute(_train_run, tasks, jobs=jobs, backend=backend, ray_address=ray_address, progress=progress,
                      episodes=lambda t: (episodes_done(t[1]), int(t[0]["episodes"])))  # fmt: skip
    table = []
    for label in dict.fromkeys(r["label"] for r in results):
        mine = [r for r in results if r["label"] == label]
        t = np.array([r["final"]["completion_slot"] for r in mine], float)
        ok = t[np.isfinite(t)]
        table.append(
            {
                "label": label,
                "seeds": [r["seed"] for r in mine],
                "success_rate": float(np.mean([r["final"]["success_rate"] for r in mine])),
                "T_mean": float(ok.mean()) if ok.size else None,
                "T_std": float(ok.std()) if ok.size else None,
                "T_per_seed": [float(x) for x in t],
                "wall_s": float(np.mean([r["wall_s"] for r in mine])),
            }
        )
    summary = {**settings, "runs": results, "table": table}
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=1, default=float))
    (out_dir / "summary.md").write_text(format_summary(summary))
    return summary


def format_summary(s: dict[str, Any]) -> str:
    lines = [
        f"Sweep `{s['file']}`: {s['episodes']} episodes per run, seeds {s['seeds']}; final = the policy after "
        "training on 100 held-out episodes (seed 2026), mean +- std over seeds.",
        "",
        "| run | success | T (slots) | T per seed | wall (s) |",
        "|---|---|---|---|---|",
    ]
    for row in s["table"]:
        t = "never" if row["T_mean"] is None else f"{row['T_mean']:.2f} +- {row['T_std']:.2f}"
        per = " ".join("-" if not np.isfinite(x) else f"{x:.2f}" for x in row["T_per_seed"])
        lines.append(f"| {row['label']} | {row['success_rate']:.3f} | {t} | {per} | {row['wall_s']:.0f} |")
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- best of several seeds
#: Episodes that choose among training seeds: neither a training, an evaluation nor a test seed.
VALIDATION_SEED = 7777
VALIDATION_EPISODES = 100


def _train_seed(task: tuple[str, str, dict[str, Any], int, str]) -> dict[str, Any]:
    """One seed of ``train_best_of``: train into its folder, then validate its best checkpoint."""
    import torch

    from policies import checkpoint
    from policies.hdwdrl import train_to_folder
    from policies.policy import LearnedPlanner
    from policies.rollout import run_episodes

    torch.set_num_threads(1)
    mission_path, method, over, seed, out = task
    mission = load_mission(mission_path)
    cfg = Config.from_mission(mission, method, seed=seed, **over)
    run = train_to_folder(mission, cfg, Path(out))
    agent, _ = checkpoint.load_policy(run["best"] or run["checkpoint"], mission)
    run["validation"] = run_episodes(
        mission, LearnedPlanner(agent, mission), VALIDATION_EPISODES, VALIDATION_SEED
    ).means()
    return run


def _validation_key(run: dict[str, Any]) -> tuple[float, float]:
    v = run["validation"]
    t = v["completion_slot"]
    return (v["success_rate"], -t if np.isfinite(t) else -np.inf)


def train_best_of(
    mission_path: str,
    method: str,
    overrides: list[dict[str, Any]],
    seeds: list[int],
    out: Path,
    jobs: int = 2,
    backend: str = "auto",
    ray_address: str | None = None,
    progress: bool = True,
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Train one policy per seed (in parallel), keep the one with the best validation T.

    ``overrides[k]`` are the Config settings of the run with ``seeds[k]`` (runs may differ in
    more than their seed, e.g. one with a teacher and one without).

    Each run goes to ``out/seed<k>``; the chosen run's ``best.*`` and ``policy.*`` files are
    copied into ``out`` and ``out/seeds.json`` lists every run with its validation figures
    (``VALIDATION_EPISODES`` episodes of ``VALIDATION_SEED``). Returns (chosen run, all runs).
    """
    import shutil

    tasks = [(mission_path, method, over, s, str(out / f"seed{s}")) for over, s in zip(overrides, seeds, strict=True)]
    mission = load_mission(mission_path)

    def episodes(task: tuple) -> tuple[int, int]:
        cfg = Config.from_mission(mission, method, seed=task[3], **task[2])
        return episodes_done(task[4]), cfg.episodes

    runs = execute(_train_seed, tasks, jobs=jobs, backend=backend, ray_address=ray_address, progress=progress,
                   desc="seeds", episodes=episodes)  # fmt: skip
    chosen = max(runs, key=_validation_key)
    for name in ("best", "policy"):
        for ext in (".pt", ".npz", ".json"):
            src = out / f"seed{chosen['seed']}" / f"{name}{ext}"
            if src.exists():
                shutil.copyfile(src, out / f"{name}{ext}")
    (out / "seeds.json").write_text(json.dumps({"chosen_seed": chosen["seed"], "runs": runs}, indent=1, default=float))
    return chosen, runs
