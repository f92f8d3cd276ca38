"""Served against modelled: does the mission the user flies match the world model's episode?

``planner bench fidelity`` flies, for each seed, the world model's episode (what ``planner
evaluate --episodes 1 --seed S`` reports) and the served mission (``planner demo --seed S``: the
simulator in its own process, the service over zenoh and MAVLink), and compares them slot by
slot: C(t) and R(t) as the service counted them, the simulator's truth at the served T, the
legs that were late and the photos that were missed. Under lockstep the two must be identical;
free-running, the difference is what the wall clock costs.
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from policies.registry import make_planner
from sim_bridge.world.mission import Mission
from sim_bridge.world.model import World


@dataclass
class Episode:
    """One episode's per-slot record: C(t), R(t) for t = 1..T (or to the end), and T (-1: not met)."""

    coverage: list[float]
    communication: list[float]
    completion_slot: int
    cells: list[list[int]] = field(default_factory=list)  # the cells photographed at the end, (row, col)


@dataclass
class FidelityRow:
    seed: int
    model_T: int
    served_T: int
    true_coverage: float  # the simulator's C at the served T (NaN: no report)
    true_communication: float
    late_legs: int
    missed_photos: int
    identical: bool  # the same T and the same C(t), R(t) in every slot
    slots_differing: int  # slots whose C or R differ from the model's
    model: Episode = field(repr=False)
    served: Episode = field(repr=False)
    fidelity: str = ""


def model_episode(mission: Mission, method: str | None, policy: str | None, seed: int) -> Episode:
    """The world model's episode of ``seed`` (one environment: ``planner evaluate --episodes 1``)."""
    planner, _ = make_planner(mission, method, policy, seed=seed)
    world = World(mission, 1, seed=seed, stop_at_completion=True)
    planner.reset(world)
    cov, comm = [], []
    while not world.done.all():
        world.step(planner.act(world))
        cov.append(float(world.state.coverage[0]))
        comm.append(float(np.clip(world.state.comm_ratio[0], 0.0, 1.0)))
    cells = [[int(r), int(c)] for r, c in np.argwhere(world.state.captured[0])]
    return Episode(cov, comm, int(world.completion_slot[0]), cells)


def _differing(a: Episode, b: Episode) -> int:
    n = max(len(a.coverage), len(b.coverage))
    out = 0
    for k in range(n):
        if (
            k >= len(a.coverage)
            or k >= len(b.coverage)
            or abs(a.coverage[k] - b.coverage[k]) > 1e-9
            or abs(a.communication[k] - b.communication[k]) > 1e-6
        ):
            out += 1
    return out


def served_episode(
    mission: Mission,
    mission_path: str,
    method: str | None,
    policy: str | None,
    seed: int,
    speedup: float,
    lockstep: bool,
    base_port: int,
    zenoh: str,
    out: Path,
    stop=None,
    firmware: str | None = None,
    sitl: str | None = None,
):
    """``planner demo --seed seed`` (no fallback planner, as ``evaluate``), its Summary; with
    ``firmware``, the vehicles are real autopilot SITL processes (sim_bridge.vehicles.firmware)."""
    from planner.demo import run_demo

    planner, _ = make_planner(mission, method, policy, seed=seed)
    summary, _ = run_demo(mission, mission_path, planner, speedup, seed, base_port, zenoh,
                          str(out / f"{mission.mission.name}-{seed}.sqlite"), out / f"flight-{seed}.png",
                          stop=stop, fallback=None, lockstep=lockstep, firmware=firmware, sitl=sitl)  # fmt: skip
    return summary


def fidelity(
    mission: Mission,
    mission_path: str,
    seeds: list[int],
    method: str | None = None,
    policy: str | None = None,
    speedup: float = 50.0,
    lockstep: bool = False,
    base_port: int = 24580,
    zenoh: str = "tcp/127.0.0.1:24447",
    out: Path | None = None,
    progress=None,
    stop=None,
    firmware: str | None = None,
    sitl: str | None = None,
) -> list[FidelityRow]:
    """One :class:`FidelityRow` per seed (``progress(row)`` after each, for a live line); a set
    ``stop`` (threading.Event: Ctrl-C) ends the flight under way and the run, with the rows so far."""
    rows = []
    with tempfile.TemporaryDirectory(prefix="fidelity-") as tmp:
        folder = Path(out) if out is not None else Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        for seed in seeds:
            model = model_episode(mission, method, policy, seed)
            s = served_episode(mission, mission_path, method, policy, seed, speedup, lockstep, base_port, zenoh,
                               folder, stop, firmware, sitl)  # fmt: skip
            if stop is not None and stop.is_set():
                break
            served = Episode([h[1] for h in s.history], [h[2] for h in s.history], s.completion_slot)
            truth = {int(k): (c, r) for k, c, r in s.truth}
            at = truth.get(s.completion_slot if s.success else s.slots, (math.nan, math.nan))
            diff = _differing(model, served)
            row = FidelityRow(seed, model.completion_slot, s.completion_slot, at[0], at[1], s.late_legs,
                              s.missed_photos, diff == 0 and model.completion_slot == s.completion_slot, diff,
                              model, served, s.fidelity)  # fmt: skip
            rows.append(row)
            if progress is not None:
                progress(row)
    return rows


def summarise(rows: list[FidelityRow], mission: Mission) -> dict:
    """Mean |served T - model T| and the truth checks over the rows (what docs/RESULTS.md quotes)."""
    ok = [r for r in rows if r.served_T > 0 and r.model_T > 0]
    gap = [abs(r.served_T - r.model_T) for r in ok]
    t = mission.task
    return {
        "seeds": len(rows),
        "identical": sum(r.identical for r in rows),
        "mean_abs_T_gap": float(np.mean(gap)) if gap else math.nan,
        "served_T_mean": float(np.mean([r.served_T for r in ok])) if ok else math.nan,
        "model_T_mean": float(np.mean([r.model_T for r in ok])) if ok else math.nan,
        "truth_met_every_run": all(
            r.true_coverage >= t.rho_c - 1e-9 and r.true_communication >= t.rho_r - 1e-9 for r in rows if r.served_T > 0
        ),
        "served_failures": sum(r.served_T < 0 for r in rows),
        "late_legs": sum(r.late_legs for r in rows),
        "missed_photos": sum(r.missed_photos for r in rows),
    }


def as_json(rows: list[FidelityRow], mission: Mission) -> dict:
    return {"rows": [asdict(r) for r in rows], "summary": summarise(rows, mission)}


def plot(rows: list[FidelityRow], mission: Mission, path: Path, title: str = "") -> Path:
    """C(t) and R(t) of every seed, the model's (lines) against the served mission's (dots), and
    the served T against the model's T: what a reader checks at a glance."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4.2), gridspec_kw={"width_ratios": [2, 1]})
    for k, r in enumerate(rows):
        c = f"C{k % 10}"
        t = np.arange(1, len(r.model.coverage) + 1)
        ax.plot(t, r.model.coverage, "-", color=c, lw=1, alpha=0.8)
        ax.plot(t, r.model.communication, "--", color=c, lw=1, alpha=0.8)
        ts = np.arange(1, len(r.served.coverage) + 1)
        ax.plot(ts, r.served.coverage, "o", color=c, ms=3)
        ax.plot(ts, r.served.communication, "s", color=c, ms=3, mfc="none")
    ax.axhline(mission.task.rho_c, color="k", lw=0.6, ls=":")
    ax.axhline(mission.task.rho_r, color="k", lw=0.6, ls=":")
    ax.set_xlabel("slot t")
    ax.set_ylabel("C(t) (solid, dots), R(t) (dashed, squares)")
    ax.set_ylim(0, 1.02)
    ax.set_title("model: lines; served: markers (one colour per seed)", fontsize=9)
    ok = [r for r in rows if r.model_T > 0 and r.served_T > 0]
    mt, stt = [r.model_T for r in ok], [r.served_T for r in ok]
    bx.scatter(mt, stt, c=[f"C{k % 10}" for k in range(len(ok))], zorder=3)
    lo, hi = min(mt + stt, default=0) - 1, max(mt + stt, default=1) + 1
    bx.plot([lo, hi], [lo, hi], "k-", lw=0.6)
    bx.set_xlim(lo, hi)
    bx.set_ylim(lo, hi)
    bx.set_xlabel("model T (slots)")
    bx.set_ylabel("served T (slots)")
    bx.set_title("completion slot per seed", fontsize=9)
    fig.suptitle(title or mission.mission.name, fontsize=10)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
