"""Rollout policy iteration: a trained policy improved by learning the costs of its own rollouts.

The look-ahead planner (policies/learner/lookahead.py) shows that simulating a policy's futures finds
better moves than the policy: on the paper's mission it shortens the shipped policy's T by
about 0.4 slots, but it takes a deviation of one UAV per slot and costs seconds per slot.
Distilling its *choices* into the policy kept almost nothing (docs/RESULTS.md, "As a
teacher"): a chosen deviation is one bit per slot, and which of many equally good moves a
noisy search picked is mostly noise. What it measures is far richer: for every UAV and every
one of its four moves, the simulated completion slot of the mission when that UAV makes that
move and the whole fleet flies the policy afterwards, i.e. a Monte-Carlo estimate of
Q^pi(s, a_m) in slots. This module teaches the policy those costs, for all UAVs at once.

Each round (classification-based policy iteration: Lagoudakis and Parr, "Reinforcement
learning as classification: leveraging modern classifiers", ICML 2003; Lazaric, Ghavamzadeh
and Munos, "Analysis of classification-based policy iteration algorithms", JMLR 2016):

1. **Costs by rollout.** Fly the look-ahead over the current policy on ``episodes`` fresh
   episodes; in every slot, for every UAV with a choice, record its input (the local state and
   the fused weights, exactly what the policy decides on), the moves it was offered under the
   policy's joint move, and the simulated mean completion slot of each offered move
   (:func:`rollout_costs`, in ``jobs`` processes).
2. **Cost-sensitive fit.** Fine-tune the Q ensemble so that, on the scalarised Q the policy
   acts on, the cheapest move leads every move that costs ``g`` slots more by
   ``cost_per_slot * min(g, cost_cap_slots)`` (a hinge per move; moves within
   ``min_gap_slots`` of the cheapest, the search's noise, are free), plus ``anchor`` times the
   squared change of the Q-values, which keeps the policy where the costs say nothing
   (:func:`fit`). The step-level net, the episode actor and the observation are unchanged.
3. **Selection.** Every ``eval_every`` updates the policy flies ``val_episodes`` validation
   episodes (seed ``val_seed``, never trained on); a round keeps its best policy, and the next
   round rolls out that one. A round that does not improve the validation T ends the
   iteration, so the result is never worse on validation than the policy it started from.

All settings are in :class:`ImproveConfig`. ``planner improve`` runs it; docs/PAPER.md says
what this adds to the paper, docs/RESULTS.md what it buys.
"""

from __future__ import annotations

import copy
import csv
import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from policies.experiments.sweep import VALIDATION_SEED
from policies.learner.lookahead import LookaheadPlanner, base_from
from policies.learner.observation import local_states
from sim_bridge.world.mission import Mission
from sim_bridge.world.model import World


@dataclass
class ImproveConfig:
    """Every setting of rollout policy iteration (module docstring)."""

    rounds: int = 2  # roll out, fit, select; stops early when a round does not improve
    episodes: int = 600  # rollout episodes per round
    samples: int = 4  # simulated futures per candidate move (the look-ahead's)
    lookahead_margin: float = 0.25  # the look-ahead's own threshold: which moves it flies while rolling out
    steps: int = 6000  # fine-tuning updates per round
    batch_size: int = 128  # rows per UAV per update
    lr: float = 2e-4  # Adam, Q ensemble only
    cost_per_slot: float = 1.0  # lead (in the scalarised Q's units) asked per slot of simulated T
    cost_cap_slots: float = 1.0  # gaps above this ask no larger lead
    min_gap_slots: float = 0.05  # moves this close to the cheapest are free (the search's noise)
    anchor: float = 0.1  # weight of the squared change of the Q-values
    eval_every: int = 1000  # updates between validations
    val_episodes: int = 300
    val_seed: int = VALIDATION_SEED
    seed: int = 0  # rollout episodes of round r use seeds seed * 1000 + 100 r + job

    def __post_init__(self) -> None:
        for name in ("rounds", "episodes", "samples", "steps", "batch_size", "eval_every", "val_episodes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        for name in ("lr", "cost_per_slot", "cost_cap_slots"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        for name in ("min_gap_slots", "anchor", "lookahead_margin"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must not be negative, got {getattr(self, name)}")


# --------------------------------------------------------------------------- 1. costs by rollout
FIELDS = ("x", "w", "mask", "cost", "uav")


def rollout_costs(
    mission: Mission, policy: str | Path, episodes: int, seed: int, samples: int = 4, margin: float = 0.25
) -> dict[str, np.ndarray]:
    """Rows of (local state x, fused weights w, offered moves, cost of each move, UAV index).

    The episodes are flown by the look-ahead over ``policy`` (a checkpoint), so the states are
    those of the policy with its clearest mistakes corrected. ``cost[a]`` is the mean simulated
    completion slot when this UAV flies move ``a`` and every other UAV the policy's move, then
    everyone the policy (the look-ahead's candidate scores); ``mask`` the moves legal under the
    policy's joint move (the priority rule given its predecessors' moves). Rows are kept for
    live episodes and UAVs with at least two legal moves.
    """
    planner = LookaheadPlanner(mission, base=base_from(mission, policy), samples=samples, margin=margin, seed=seed)
    world = World(mission, episodes, seed=seed, stop_at_completion=True)
    planner.reset(world)
    rows: dict[str, list[np.ndarray]] = {k: [] for k in FIELDS}
    M = mission.uav.count
    while not world.done.all():
        x = local_states(world.state, mission).astype(np.float32)
        live = ~world.done
        acts = planner.act(world)
        base, sc = planner.base_acts, planner.candidate_scores
        mask = _offered(world, base)  # (B, M, 4): what each UAV was offered under the policy's move
        B = base.shape[0]
        cost = np.empty((B, M, 4))
        rows_b = np.arange(B)
        for m in range(M):  # candidate 0 is the policy's joint move, 1 + 3 m + j UAV m's j-th other move
            cost[rows_b, m, base[:, m]] = sc[:, 0]
            for j in range(3):
                cost[rows_b, m, (base[:, m] + 1 + j) % 4] = sc[:, 1 + 3 * m + j]
        sel = live[:, None] & (mask.sum(-1) >= 2)
        rows["x"].append(x[sel])
        rows["w"].append(np.asarray(planner.weights, np.float32)[sel])
        rows["mask"].append(mask[sel])
        rows["cost"].append(cost[sel].astype(np.float32))
        rows["uav"].append(np.nonzero(sel)[1])
        world.step(acts)
    return {k: np.concatenate(v) for k, v in rows.items()}


def _offered(world: World, acts: np.ndarray) -> np.ndarray:
    """(B, M, 4) the moves each UAV is offered by the priority rule when the fleet requests ``acts``."""
    masks: list[np.ndarray] = []

    def record(m: int, mask: np.ndarray) -> np.ndarray:
        masks.append(mask.copy())
        return acts[:, m]

    world.decide(record)
    return np.stack(masks, axis=1)


def _rollout_task(task: tuple[Mission, str, int, int, int, float]) -> dict[str, np.ndarray]:
    """One process's share of a round's rollouts (a module-level function: the pool pickles it)."""
    import torch

    torch.set_num_threads(1)
    return rollout_costs(*task)


def collect(mission: Mission, policy: str | Path, cfg: ImproveConfig, round_: int, jobs: int = 2,
            progress: bool = False) -> dict[str, np.ndarray]:  # fmt: skip
    """A round's rows, its episodes split over ``jobs`` processes (policies/experiments/sweep.py's executor)."""
    from policies.experiments.runs import execute

    jobs = max(1, min(jobs, cfg.episodes))
    share = [cfg.episodes // jobs + (k < cfg.episodes % jobs) for k in range(jobs)]
    tasks = [(mission, str(policy), n, cfg.seed * 1000 + 100 * round_ + k, cfg.samples, cfg.lookahead_margin)
             for k, n in enumerate(share)]  # fmt: skip
    parts = execute(_rollout_task, tasks, jobs=jobs, backend="pool", progress=progress, desc=f"round {round_} rollouts")
    return {k: np.concatenate([p[k] for p in parts]) for k in FIELDS}


# --------------------------------------------------------------------------- 2. cost-sensitive fit
def fit(agent: Any, data: dict[str, np.ndarray], cfg: ImproveConfig, validate: Any, log: Any = None,
        progress: bool = False) -> tuple[float, list[dict[str, float]]]:  # fmt: skip
    """Fine-tune ``agent.q`` on ``data`` (module docstring, step 2); every ``eval_every`` updates
    ``validate(agent) -> mean T``. Leaves the agent at its best validated state (the starting one
    if no validation beat it) and returns (its validation T, the history of validations)."""
    import torch
    from tqdm import trange

    M = agent.n_agents
    rng = np.random.default_rng(cfg.seed)
    x, w = torch.as_tensor(data["x"]), torch.as_tensor(data["w"])
    mask = torch.as_tensor(data["mask"])
    cost = torch.as_tensor(np.where(data["mask"], data["cost"], np.inf))
    best_move = cost.argmin(-1)
    gap = torch.where(mask, cost - cost.min(-1, keepdim=True).values, torch.zeros(()))
    need = cfg.cost_per_slot * gap.clamp(max=cfg.cost_cap_slots)
    counted = mask & (gap > cfg.min_gap_slots)  # legal moves dearer than the search's noise
    per_uav = [np.nonzero(data["uav"] == m)[0] for m in range(M)]
    if any(len(i) == 0 for i in per_uav):
        raise ValueError("every UAV needs rows to fit on: fly more rollout episodes")
    share = agent.cfg.share_parameters
    q_start = copy.deepcopy(agent.q).requires_grad_(False)  # the Q before the fit, for the anchor

    def q_of(net: torch.nn.Module, xs: torch.Tensor) -> torch.Tensor:
        """(M, n, D) rows of each UAV -> (M, n, 2, 4): UAV m's module on UAV m's rows."""
        return net(xs.reshape(1, -1, xs.shape[-1])).reshape(M, -1, 2, 4) if share else net(xs)

    opt = torch.optim.Adam(agent.q.parameters(), lr=cfg.lr)
    history = [{"step": 0, "T": validate(agent)}]
    best = (history[0]["T"], {k: v.clone() for k, v in agent.state_dict().items()})
    agent.train()
    for step in trange(1, cfg.steps + 1, desc="fit", disable=not progress):
        idx = torch.as_tensor(np.stack([rng.choice(i, cfg.batch_size) for i in per_uav]))  # (M, n)
        xb = x[idx]
        q = q_of(agent.q, xb)
        s = torch.einsum("mnh,mnha->mna", w[idx], q)
        lead = s.gather(2, best_move[idx][..., None])
        hinge = (torch.relu(s - lead + need[idx]) * counted[idx]).sum(-1).mean()
        loss = hinge + cfg.anchor * ((q - q_of(q_start, xb)) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if step % cfg.eval_every == 0 or step == cfg.steps:
            agent.eval()
            t = validate(agent)
            agent.train()
            history.append({"step": step, "T": t, "hinge": float(hinge.detach())})
            if log is not None:
                log(step, t, float(hinge.detach()))
            if t < best[0]:
                best = (t, {k: v.clone() for k, v in agent.state_dict().items()})
    agent.eval()
    agent.load_state_dict(best[1])
    return best[0], history


# --------------------------------------------------------------------------- 3. the iteration
def validation_T(mission: Mission, agent: Any, episodes: int, seed: int) -> float:
    """Mean T of the agent's greedy policy (the numpy one that flies) on validation episodes;
    an episode that misses the mission counts as the energy budget's last slot + 1."""
    from policies.learner.policy import LearnedPlanner, NumpyPolicy
    from policies.planners.rollout import run_episodes

    state = {k: v.detach().numpy() for k, v in agent.state_dict().items()}
    pol = NumpyPolicy(agent.cfg, agent.n_agents, agent.obs_dim, state)
    r = run_episodes(mission, LearnedPlanner(pol, mission), episodes, seed)
    t = np.where(r.completion_slot >= 0, r.completion_slot, mission.slots_per_budget + 1)
    return float(t.mean())


def improve(
    mission: Mission, policy: str | Path, out: str | Path, cfg: ImproveConfig | None = None, jobs: int = 2,
    progress: bool = False,
) -> dict[str, Any]:  # fmt: skip
    """Rounds of rollouts and fits from checkpoint ``policy``; writes ``out/round<r>.pt`` for
    every round that improved, ``out/best.pt`` (the best policy, the starting one if no round
    improved), ``out/improve.csv`` and ``out/improve.png`` (the validations) and TensorBoard scalars in ``out/tb``.
    Returns the summary also written to ``out/improve.json``."""
    import torch

    from policies.learner import checkpoint

    cfg = cfg or ImproveConfig()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    agent, info = checkpoint.load(policy, mission)
    t0 = time.perf_counter()
    validate = lambda a: validation_T(mission, a, cfg.val_episodes, cfg.val_seed)  # noqa: E731
    start = validate(agent)
    summary: dict[str, Any] = {"start": str(policy), "start_T": start, "config": dataclasses.asdict(cfg), "rounds": []}
    best_T, current = start, str(policy)
    from torch.utils.tensorboard import SummaryWriter

    writer = SummaryWriter(str(out / "tb"))
    with open(out / "improve.csv", "w", newline="") as fh:
        table = csv.writer(fh)
        table.writerow(["round", "step", "validation_T", "hinge"])
        table.writerow([-1, 0, start, ""])
        for r in range(cfg.rounds):
            t_r = time.perf_counter()
            data = collect(mission, current, cfg, r, jobs=jobs, progress=progress)
            rollout_s = time.perf_counter() - t_r

            def log(step: int, t: float, hinge: float, r: int = r) -> None:
                table.writerow([r, step, t, hinge])
                fh.flush()
                writer.add_scalar("improve/validation_T", t, r * cfg.steps + step)
                writer.add_scalar("improve/hinge", hinge, r * cfg.steps + step)

            t_fit, history = fit(agent, data, cfg, validate, log=log, progress=progress)
            row = {"round": r, "rows": len(data["uav"]), "validation_T": t_fit, "history": history,
                   "rollout_s": rollout_s, "fit_s": time.perf_counter() - t_r - rollout_s}  # fmt: skip
            summary["rounds"].append(row)
            if t_fit >= best_T:  # this round found nothing better than the policy it rolled out
                row["kept"] = False
                break
            row["kept"] = True
            best_T = t_fit
            extra = {"improved_from": str(policy), "improve": {"round": r, "validation_T": t_fit,
                                                               "validation_seed": cfg.val_seed}}  # fmt: skip
            current = str(checkpoint.save(out / f"round{r}.pt", agent, mission, extra))
    writer.close()
    best = checkpoint.load(current, mission)[0]
    path = checkpoint.save(out / "best.pt", best, mission, {**_meta(info), "improved_from": str(policy),
                                                          "improve_validation_T": best_T})  # fmt: skip
    summary.update(best=str(path), best_T=best_T, wall_s=time.perf_counter() - t0)
    (out / "improve.json").write_text(json.dumps(summary, indent=1, default=float) + "\n")
    plot(summary, out / "improve.png", {"start": start})
    return summary


def plot(summary: dict[str, Any], path: str | Path, lines: dict[str, float] | None = None) -> None:
    """Validation T over the fitting updates of every round (``improve.json``'s summary), with
    horizontal ``lines`` (name -> T: reference planners, the look-ahead, the optimum)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    steps = max((h["step"] for r in summary["rounds"] for h in r["history"]), default=1) or 1
    for r in summary["rounds"]:
        h = r["history"]
        x = [r["round"] + s["step"] / steps for s in h]
        ax.plot(x, [s["T"] for s in h], "o-", color="C0", label="validation T" if r["round"] == 0 else None)
    for k, (name, t) in enumerate((lines or {}).items()):
        ax.axhline(t, color=f"C{k + 1}", ls=":", lw=1.2, label=f"{name}: {t:.2f}")
    ax.set_xlabel("round (fitting updates within a round)")
    ax.set_ylabel(f"mean T, {summary['config']['val_episodes']} validation episodes (slots)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _meta(info: dict[str, Any]) -> dict[str, Any]:
    """The training provenance of the starting checkpoint, carried into the improved one."""
    skip = {"format", "method", "config", "mission", "n_agents", "obs_dim", "weights_sha256", "arrays_sha256"}
    return {k: v for k, v in info.items() if k not in skip}
