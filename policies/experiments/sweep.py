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

Where the runs go (:func:`policies.experiments.runs.execute`, also behind ``planner compare``):
on Ray when it is installed (``pip install '.[ray]'``), a local Ray with ``jobs`` CPUs or the
cluster at ``ray_address``; otherwise the standard library's process pool. A run depends only on its mission, method,
overrides and seed (training is seeded and single-threaded), so the figures are identical
whichever executor ran them. On a cluster the mission files and the output folder must be on
a file system every node sees (the workers write the checkpoints).
"""

from __future__ import annotations

import itertools
import json
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from policies.experiments.runs import execute
from policies.learner.config import Config, setting_types
from sim_bridge.world.mission import MissionError, load_mission


class SweepError(ValueError):
    """A sweep file that cannot be run; the message is one line naming the file and the key."""


# --------------------------------------------------------------------------- the sweep file
def load_sweep(path: str | Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """The sweep file's settings and its runs (one dict per mission x method x grid point x seed).

    Everything is checked before any training starts: missions load, method specs parse,
    grid keys are Config fields with values of the field's type.
    """
    from policies.experiments.compare import parse_variant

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
            raise SweepError(f"{path}: [grid] {key} is not a training setting (see policies/learner/config.py)")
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
    and flushed one per episode by ``policies.learner.hdwdrl.train``); 0 before it starts."""
    try:
        with open(Path(folder) / "episodes.csv", "rb") as f:
            return max(0, sum(1 for _ in f) - 1)
    except OSError:
        return 0


def _train_run(task: tuple[dict[str, Any], str]) -> dict[str, Any]:
    """One sweep run (module level: Ray and the pool pickle it)."""
    from policies.experiments.compare import _train_one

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
    from policies.experiments.compare import _folder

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


def _train_seed(task: tuple[str, str, dict[str, Any], int, str, bool]) -> dict[str, Any]:
    """One seed of ``train_best_of``: train into its folder (``resume``: go on from where it
    stopped, or reuse it if it finished), then validate its best checkpoint."""
    import torch

    from policies.learner import checkpoint
    from policies.learner.hdwdrl import train_to_folder
    from policies.learner.policy import LearnedPlanner
    from policies.planners.rollout import run_episodes

    torch.set_num_threads(1)
    mission_path, method, over, seed, out, resume = task
    mission = load_mission(mission_path)
    cfg = Config.from_mission(mission, method, seed=seed, **over)
    run = train_to_folder(mission, cfg, Path(out), resume=resume)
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
    resume: bool = False,
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Train one policy per seed (in parallel), keep the one with the best validation T.

    ``overrides[k]`` are the Config settings of the run with ``seeds[k]`` (runs may differ in
    more than their seed, e.g. one with a teacher and one without).

    Each run goes to ``out/seed<k>``; the chosen run's ``best.*`` and ``policy.*`` files are
    copied into ``out`` and ``out/seeds.json`` lists every run with its validation figures
    (``VALIDATION_EPISODES`` episodes of ``VALIDATION_SEED``). Returns (chosen run, all runs).
    ``resume``: each seed goes on from its snapshot (``planner train --resume``).
    """
    import shutil

    tasks = [
        (mission_path, method, over, s, str(out / f"seed{s}"), resume) for over, s in zip(overrides, seeds, strict=True)
    ]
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
