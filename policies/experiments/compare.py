"""The paper's comparison (Fig. 2): every method trained on several seeds, read side by side.

``planner compare`` trains each (method, seed) pair in a process pool, then writes into its
output folder:

* ``curves.png``: greedy-evaluation C(T), R(T) and T against training episode, the mean
  over seeds with a +-1 std band (the analogue of the paper's Fig. 2);
* ``compare.md`` and ``compare.json``: per method, the first training episode at which the
  greedy policy meets both thresholds, and the final policy's C(T), R(T), T and success rate
  on 100 held-out episodes, next to the reference planners and the lower bound;
* one folder per run with its ``episodes.csv``, TensorBoard scalars and checkpoint.
"""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from policies.learner import checkpoint
from policies.learner.config import parse_setting, setting_types
from policies.learner.hdwdrl import Config, LearnedPlanner, train
from policies.learner.methods import METHODS
from policies.planners.bound import mission_bound
from policies.planners.reference import make_planner
from policies.planners.rollout import run_episodes
from sim_bridge.world.mission import Mission, load_mission

#: Greedy success rate at which a method "meets both thresholds" during training.
MEETS = 0.9
FINAL_EPISODES = 100
#: The final figures use episodes that neither training nor its periodic evaluations saw.
FINAL_SEED = 2026
#: Reference planners read beside the learned methods (policies/planners/reference.py).
REFERENCES = ("lawnmower", "greedy", "coverage", "comm", "random")


def parse_variant(spec: str) -> tuple[str, dict[str, Any]]:
    """``"static[static_weight_cov=0.1]"`` -> ``("static", {"static_weight_cov": 0.1})``; a bare
    method name has no overrides. Raises ValueError with a one-line reason."""
    name, _, rest = spec.partition("[")
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r} in {spec!r}; choose one of {', '.join(METHODS)}")
    over: dict[str, Any] = {}
    if rest:
        if not rest.endswith("]"):
            raise ValueError(f"{spec!r}: expected METHOD[key=value,...]")
        for item in filter(None, rest[:-1].split(",")):
            key, eq, value = item.partition("=")
            key = key.strip()
            types = setting_types()
            if not eq or key not in types:
                raise ValueError(f"{spec!r}: {item!r} is not key=value with key a training setting "
                                 "(a field of policies/learner/config.py's Config, e.g. delta_0)")  # fmt: skip
            try:
                over[key] = parse_setting(types[key], value)
            except ValueError:
                raise ValueError(f"{spec!r}: {key} must be a {types[key].__name__}") from None
    return name, over


def _train_one(args: tuple) -> dict[str, Any]:
    """One run: (mission path, method spec, seed, episodes, out folder, eval_every[, overrides]).

    ``overrides`` (a sweep's grid point) apply on top of the spec's own."""
    mission_path, spec, seed, episodes, out, eval_every, *extra = args
    import torch

    torch.set_num_threads(1)
    mission = load_mission(mission_path)
    method, over = parse_variant(spec)
    over = {**over, **(extra[0] if extra else {})}
    cfg = Config.from_mission(mission, method, seed=seed, episodes=episodes, eval_every=eval_every, **over)
    res = train(mission, cfg, out_dir=Path(out), progress=False)
    checkpoint.save(Path(out) / "policy.pt", res.agent, mission, {"trained_episodes": episodes, "seed": seed})
    final = _final(mission, LearnedPlanner(res.agent, mission), FINAL_SEED)
    return {
        "method": spec,
        "seed": seed,
        "wall_s": res.wall_s,
        "slots": res.slots,
        "evaluations": res.evaluations,
        "final": final,
    }


def _final(mission: Mission, planner, seed: int) -> dict[str, Any]:
    return run_episodes(mission, planner, FINAL_EPISODES, seed).means()


def first_meeting(evaluations: list[dict[str, float]], threshold: float = MEETS) -> int | None:
    for e in evaluations:
        if e["success_rate"] >= threshold:
            return int(e["episode"])
    return None


def _plural(n: int, word: str) -> str:
    return f"{n} {word}" if n == 1 else f"{n} {word}s"


def _ms(values: list[float]) -> str:
    """Mean +- std over seeds ("n/a" when none has a value; the value alone for one seed)."""
    v = np.array([x for x in values if x is not None and not math.isnan(x)], float)
    if v.size == 0:
        return "n/a"
    digits = 3 if v.mean() < 2 else 1
    return f"{v.mean():.{digits}f}" if v.size == 1 else f"{v.mean():.{digits}f} +- {v.std():.{digits}f}"


def plot_curves(
    runs: list[dict[str, Any]], path: Path, bound: int, refs: dict[str, dict[str, float]] | None = None
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    keys = [("coverage", "C(T)", 0.8), ("communication", "R(T)", 0.98), ("completion_slot", "T (slots)", bound)]
    for method in dict.fromkeys(r["method"] for r in runs):
        mine = [r for r in runs if r["method"] == method]
        if not mine:
            continue
        ep = np.array([e["episode"] for e in mine[0]["evaluations"]])
        for ax, (key, _, _) in zip(axes, keys, strict=True):
            # T of a greedy evaluation with no success is NaN and leaves a gap in the curve.
            vals = np.array([[e[key] for e in r["evaluations"]] for r in mine], float)
            with warnings.catch_warnings():  # an evaluation where no seed succeeded has no T: a gap
                warnings.simplefilter("ignore", RuntimeWarning)
                mean, std = np.nanmean(vals, axis=0), np.nanstd(vals, axis=0)
            ax.plot(ep, mean, label=method)
            ax.fill_between(ep, mean - std, mean + std, alpha=0.2)
    for ax, (_, label, ref) in zip(axes, keys, strict=True):
        ax.axhline(ref, color="k", ls="--", lw=0.8)
        ax.set_xlabel("training episode")
        ax.set_ylabel(label + " (greedy)")
        ax.grid(alpha=0.3)
    for k, (name, r) in enumerate((refs or {}).items()):
        for ax, (key, _, _) in zip(axes, keys, strict=True):
            if math.isfinite(r[key]):
                ax.axhline(r[key], color=f"C{k % 10}", ls=":", lw=1.2, label=f"{name} (reference)")
    axes[2].set_title("dashed: lower bound; dotted: reference planners", fontsize=9)
    axes[0].set_title("dashed: rho_c", fontsize=9)
    axes[1].set_title("dashed: rho_r", fontsize=9)
    axes[2].legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def compare(
    mission_path: str,
    out_dir: Path,
    seeds: int = 5,
    episodes: int = 300,
    methods: tuple[str, ...] = METHODS,
    jobs: int = 2,
    eval_every: int = 10,
    progress: bool = True,
    backend: str = "auto",
    ray_address: str | None = None,
) -> dict[str, Any]:
    """Train every (method, seed) on Ray or a process pool (:func:`policies.experiments.runs.execute`)."""
    from policies.experiments.runs import execute

    mission = load_mission(mission_path)
    out_dir.mkdir(parents=True, exist_ok=True)
    methods = tuple(methods)
    for spec in methods:
        parse_variant(spec)  # refuse a bad spec before any training starts
    tasks = [
        (mission_path, m, s, episodes, str(out_dir / _folder(m) / f"seed{s}"), eval_every)
        for m in methods
        for s in range(seeds)
    ]
    runs = execute(_train_one, tasks, jobs=jobs, backend=backend, ray_address=ray_address, progress=progress)
    bound = mission_bound(mission).completion_slots
    table = []
    for m in methods:
        mine = [r for r in runs if r["method"] == m]
        meets = [first_meeting(r["evaluations"]) for r in mine]
        table.append(
            {
                "method": m,
                "first_meets_episode": [x for x in meets],
                "final_success_rate": [r["final"]["success_rate"] for r in mine],
                "final_coverage": [r["final"]["coverage"] for r in mine],
                "final_communication": [r["final"]["communication"] for r in mine],
                "final_completion_slot": [r["final"]["completion_slot"] for r in mine],
                "wall_s": [r["wall_s"] for r in mine],
                "slots": [r["slots"] for r in mine],
            }
        )
    refs = {name: _final(mission, make_planner(name, seed=0), FINAL_SEED) for name in REFERENCES}
    summary = {"mission": mission.mission.name, "seeds": seeds, "episodes": episodes, "lower_bound_slots": bound}
    summary.update({"methods": table, "reference": refs})
    (out_dir / "compare.json").write_text(json.dumps({**summary, "runs": runs}, indent=1, default=float))
    plot_curves(runs, out_dir / "curves.png", bound, {k: v for k, v in refs.items() if k != "random"})
    (out_dir / "compare.md").write_text(format_table(summary))
    return summary


def _folder(spec: str) -> str:
    """A run folder name for a method spec: letters, digits, '-', '_', '.' and '='."""
    return "".join(c if c.isalnum() or c in "-_.=" else "_" for c in spec).strip("_")


def format_table(s: dict[str, Any]) -> str:
    lines = [
        f"Mission `{s['mission']}`, {_plural(s['seeds'], 'seed')} x {_plural(s['episodes'], 'episode')}; "
        f"lower bound T >= {s['lower_bound_slots']} slots. 'Meets' = first training episode whose greedy policy "
        f"succeeds in >= {MEETS:.0%} of its evaluation episodes (never: counted as missing). Final = greedy policy "
        "after "
        f"training on {FINAL_EPISODES} held-out episodes (seed {FINAL_SEED}).",
        "",
        "| method | meets at episode | runs that meet | final success | final C(T) | final R(T) | final T (slots) |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in s["methods"]:
        meets = [x for x in row["first_meets_episode"] if x is not None]
        lines.append(
            f"| {row['method']} | {_ms(meets) if meets else 'never'} | {len(meets)}/{len(row['first_meets_episode'])} "
            f"| {_ms(row['final_success_rate'])} | {_ms(row['final_coverage'])} | {_ms(row['final_communication'])} "
            f"| {_ms(row['final_completion_slot'])} |"
        )
    for name, r in s["reference"].items():
        lines.append(
            f"| {name} (reference) | - | - | {r['success_rate']:.3f} | {r['coverage']:.3f} | "
            f"{r['communication']:.3f} | {_ms([r['completion_slot']])} |"
        )
    lines.append(f"| lower bound | - | - | - | - | - | {s['lower_bound_slots']} |")
    return "\n".join(lines) + "\n"
