"""Run episodes of a mission with a planner and summarise them the way the paper reports.

C(T), R(T) and T are taken at the completion slot T, the first slot at which both
C >= rho_c and R >= rho_r (docs/PAPER.md); an episode that never gets there within the
energy budget is a failure, and its C and R are taken at the end. T's mean and std are
over the successful episodes only (and ``null`` when there are none). ``lower_bound_slots`` is
provable; ``estimate_slots`` and ``estimate_episode_slots`` assume mean channel gain and are
beaten by fading in some episodes (policies/planners/bound.py).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from policies.planners.bound import mission_bound
from policies.planners.rollout import EpisodeResults, run_episodes
from sim_bridge.world.mission import Mission

__all__ = ["format_summary", "run_episodes", "summarise"]


def _stat(x: np.ndarray) -> dict[str, float | None]:
    if x.size == 0:
        return {"mean": None, "std": None}
    return {"mean": float(np.mean(x)), "std": float(np.std(x))}


def _reached(slot: np.ndarray) -> dict[str, float | None]:
    """Mean and std of the first slot a threshold was met, over the episodes that met it."""
    ok = slot >= 0
    return {**_stat(slot[ok].astype(float)), "n": int(ok.sum())}


def summarise(mission: Mission, method: str, seed: int, r: EpisodeResults) -> dict[str, Any]:
    ok = r.completion_slot >= 0
    bound = mission_bound(mission)
    out: dict[str, Any] = {
        "mission": mission.mission.name,
        "method": method,
        "episodes": int(r.coverage.size),
        "seed": seed,
        "success_rate": float(ok.mean()),
        "coverage": _stat(r.coverage),
        "communication": _stat(r.communication),
        "completion_time_slots": _reached(r.completion_slot),
        "coverage_time_slots": _reached(r.coverage_slot),
        "communication_time_slots": _reached(r.communication_slot),
        "episode_slots": _stat(r.episode_slots.astype(float)),
        "collisions": int(r.collisions.sum()),
        "hovers_per_episode": float(r.hovers.mean()),
        "lower_bound_slots": bound.completion_slots,
        "estimate_slots": bound.completion_slots_estimate,
        "estimate_episode_slots": _stat(r.episode_estimate.astype(float)),
        # how often fading beat the per-episode mean-gain estimate (successes only)
        "below_estimate_share": float((r.completion_slot[ok] < r.episode_estimate[ok]).mean()) if ok.any() else None,
        "energy_budget_slots": bound.energy_slots,
        "full": r.final_coverage is not None,
    }
    if r.final_coverage is not None:  # only a --full run flies on to the paper's termination
        out["final_coverage"] = _stat(r.final_coverage)
        out["final_communication"] = _stat(r.final_communication)
    return out


def format_summary(s: dict[str, Any]) -> str:
    def pm(d: dict[str, float | None], fmt: str = ".3f") -> str:
        if d["mean"] is None:
            return "n/a"
        return f"{d['mean']:{fmt}} +- {d['std']:{fmt}}"

    lines = [
        f"mission {s['mission']}, method {s['method']}, {s['episodes']} episodes, seed {s['seed']}",
        f"  success rate        {s['success_rate']:.2%}  (C >= rho_c and R >= rho_r within the energy budget)",
        f"  C(T)                {pm(s['coverage'])}",
        f"  R(T)                {pm(s['communication'])}",
        f"  T (slots)           {pm(s['completion_time_slots'], '.2f')}"
        f"  over {s['completion_time_slots']['n']} successes",
        f"  C >= rho_c at slot  {pm(s['coverage_time_slots'], '.2f')}  in {s['coverage_time_slots']['n']} episodes",
        f"  R >= rho_r at slot  {pm(s['communication_time_slots'], '.2f')}"
        f"  in {s['communication_time_slots']['n']} episodes",
        f"  lower bound on T    {s['lower_bound_slots']} slots (provable, from the mission)",
        f"  estimate of T       {s['estimate_slots']} slots (mission), {pm(s['estimate_episode_slots'], '.2f')} "
        "(per episode); at mean channel gain, fading can beat it"
        + (f": T below it in {s['below_estimate_share']:.1%}" if s["below_estimate_share"] is not None else ""),
        f"  collisions          {s['collisions']}",
        f"  held moves/episode  {s['hovers_per_episode']:.2f}",
    ]
    if "fallback" in s:
        f = s["fallback"]
        lines.append(f"  fallback ({f['planner']})   decided {f['slots']} slots in {f['episodes']} episodes "
                     "(the planner made no progress)")  # fmt: skip
    return "\n".join(lines)
