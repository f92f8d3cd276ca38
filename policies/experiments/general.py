"""Training the mission-agnostic policy (issue 25): rollout policy iteration across generated missions.

The per-mission learner (policies/learner/hdwdrl.py) trains one network on one mission's
replay; the general network must see many missions, whose observations differ in the length
of their sets (other UAVs, users). Policy iteration suits that: it needs no replay of
transitions and no target network, only, for states of many missions, how good each move is.

Each round (as policies/experiments/improve.py does for one mission; Lagoudakis and Parr,
ICML 2003; Lazaric, Ghavamzadeh and Munos, JMLR 2016):

1. **Costs by rollout**, mission by mission (``missions`` generator training seeds, in
   ``jobs`` processes): the look-ahead (policies/learner/lookahead.py) over a base planner flies
   ``episodes`` episodes; in every slot it prices, for ``deviators`` UAVs drawn at random, each
   of their four moves by the mean simulated completion slot of the mission when that UAV
   makes that move and everyone flies the base afterwards. The base is, in round 0, the best
   reference planner of that mission (by ``policies.experiments.generator.check``), and from
   round 1 on the general policy of the round before. Each priced UAV is a row: its
   size-free observation, the moves it was offered, their costs, and C, R and its rewards.
2. **Cost-sensitive fit** of the shared network, on the fused score <w_t, Q> the policy acts on
   (w_t from the network's own step weights, fused with alpha_k by the paper's delta_t).
   Anchored (the default: the policy flies on the best reference planner, general_policy's
   anchor, and the networks are shown its move), each move's lead over the anchor's move is
   regressed onto the slots it saves (``_deviation_loss``: a lead is a predicted saving, and the
   anchor margin a threshold in slots). Not anchored, the cheapest move must lead every move
   dearer by ``g`` slots by ``cost_per_slot * min(g, cost_cap_slots)`` (moves within
   ``min_gap_slots`` of the cheapest are free). The step-level head is fitted to HDWDRL's step
   target (policies/learner/weighting.py ``step_target``).
   A minibatch is ``batch_rows`` rows of each of ``batch_missions`` missions (rows of one
   mission share their set lengths).
3. **Selection.** Every ``eval_every`` updates the policy flies ``val_missions`` validation
   missions (generator training-side seeds from ``val_first_seed``, none trained on); the
   measure is the mean margin T(policy) - T(best reference) over them, for each of the
   ``anchor_margins`` (the best one is kept with the weights); a round keeps its best state,
   and a round that does not improve it ends the iteration.

The episode level is alpha_k = 0.5 here (the actor on the mission's parameters is flown when
a checkpoint has one, but this trainer does not fit it yet). ``planner train-general`` runs it.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from policies.experiments.generator import draw
from policies.learner.general_obs import observe
from policies.learner.general_policy import choose_anchor, mean_T
from policies.learner.lookahead import LookaheadPlanner
from sim_bridge.world.mission import Mission
from sim_bridge.world.model import N_ACTIONS, World

OBS_FIELDS = ("local", "global", "scalars", "others", "others_mask", "users", "users_mask")
ROW_FIELDS = (*OBS_FIELDS, "anchor", "mask", "cost", "coverage", "comm", "reward")


@dataclass
class GeneralConfig:
    """Every setting of the general policy's training (module docstring)."""

    rounds: int = 2
    missions: int = 48  # training missions a round (generator seeds first_seed ...)
    first_seed: int = 0
    episodes: int = 2  # rollout episodes per mission
    samples: int = 2  # simulated futures per candidate move
    deviators: int = 4  # UAVs whose moves are priced each slot
    margin: float = 0.25  # the look-ahead's threshold for flying a deviation while rolling out
    steps: int = 3000  # fitting updates a round
    batch_missions: int = 4
    batch_rows: int = 64
    lr: float = 1e-3
    cost_per_slot: float = 1.0
    cost_cap_slots: float = 1.0
    min_gap_slots: float = 0.05
    step_weight_loss: float = 1.0  # weight of the step-level head's squared error to its target
    lambda_reward: float = 0.4  # the step target's lambdas (the paper's mission's)
    lambda_deficit: float = 0.4
    lambda_episode: float = 0.2
    eval_every: int = 500
    val_missions: int = 12
    val_first_seed: int = 900_000  # training side of the split, never among the training missions
    val_episodes: int = 4
    hidden: int = 128
    anchored: bool = True  # fly on the best reference planner (general_policy: the anchor)
    anchor_margins: tuple[float, ...] = (0.25, 0.5, 1.0, 2.0)  # validated; the best one is kept
    saving_weight: float = 4.0  # anchored: the weight of a row's error on a move that saves slots (they are ~2 %)
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("rounds", "missions", "episodes", "samples", "deviators", "steps", "batch_missions",
                     "batch_rows", "eval_every", "val_missions", "val_episodes", "hidden"):  # fmt: skip
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.first_seed + self.missions > self.val_first_seed:
            raise ValueError("the training missions would reach the validation seeds: lower --missions")


def trained_ranges() -> dict[str, list[float]]:
    """The generator's ranges, as a general checkpoint records them (``outside_ranges``)."""
    from policies.experiments.generator import CELL_M, RANGES

    r = RANGES
    return {"side": list(r.side), "fleet": list(r.fleet), "users": list(r.users), "rho_c": list(r.rho_c),
            "rho_r": list(r.rho_r), "cell_m": [CELL_M, CELL_M]}  # fmt: skip


# --------------------------------------------------------------------------- bases
def best_reference(mission: Mission, episodes: int = 4, seed: int = 0) -> tuple[str, float]:
    """The reference planner with the lowest mean T on ``mission`` (a miss counts as the budget's
    end + 1), and that T (the anchor an anchored policy flies on: ``choose_anchor``)."""
    name, scores = choose_anchor(mission, episodes, seed)
    return name, scores[name]


class PricedLookahead(LookaheadPlanner):
    """The look-ahead with deviations of ``deviators`` UAVs drawn each slot instead of all of
    them (the cost of a slot then grows with that number, not with the fleet)."""

    def __init__(self, mission: Mission, base, deviators: int, **kw) -> None:
        super().__init__(mission, base=base, **kw)
        self.n_dev = min(deviators, mission.uav.count)
        self.priced = np.zeros(0, np.int64)

    def candidates(self, base_acts: np.ndarray) -> np.ndarray:
        M = base_acts.shape[1]
        self.priced = np.sort(self.rng.choice(M, self.n_dev, replace=False))
        cand = np.repeat(base_acts[:, None, :], 1 + 3 * self.n_dev, axis=1)
        for k, m in enumerate(self.priced):
            for j in range(3):
                cand[:, 1 + 3 * k + j, m] = (base_acts[:, m] + 1 + j) % N_ACTIONS
        return cand


# --------------------------------------------------------------------------- 1. costs by rollout
def rollout_rows(mission: Mission, base, cfg: GeneralConfig, seed: int) -> dict[str, np.ndarray]:
    """One mission's rows (module docstring, step 1); ``base``: a factory of base planners."""
    from policies.experiments.improve import _offered

    planner = PricedLookahead(mission, base, cfg.deviators, samples=cfg.samples, margin=cfg.margin, seed=seed)
    world = World(mission, cfg.episodes, seed=seed, stop_at_completion=True)
    planner.reset(world)
    rows: dict[str, list[np.ndarray]] = {k: [] for k in ROW_FIELDS}
    while not world.done.all():
        obs = observe(world.state, mission)
        live = ~world.done
        cov, comm = world.state.coverage.copy(), np.clip(world.state.comm_ratio, 0.0, 1.0)
        acts = planner.act(world)
        base, sc, priced = planner.base_acts, planner.candidate_scores, planner.priced
        shown = getattr(planner.base, "last_anchor", None)  # a general base: its anchor's moves
        anchor = base if shown is None else shown
        mask = _offered(world, base)[:, priced]  # (B, k, 4)
        B = base.shape[0]
        cost = np.empty((B, len(priced), 4))
        for k, m in enumerate(priced):
            cost[np.arange(B), k, base[:, m]] = sc[:, 0]
            for j in range(3):
                cost[np.arange(B), k, (base[:, m] + 1 + j) % 4] = sc[:, 1 + 3 * k + j]
        result = world.step(acts)
        sel = live[:, None] & (mask.sum(-1) >= 2)  # (B, k)
        b_idx, k_idx = np.nonzero(sel)
        m_idx = priced[k_idx]
        for f in OBS_FIELDS:
            rows[f].append(getattr(obs, "global_" if f == "global" else f)[b_idx, m_idx])
        rows["anchor"].append(anchor[b_idx, m_idx].astype(np.int64))
        rows["mask"].append(mask[b_idx, k_idx])
        rows["cost"].append(cost[b_idx, k_idx].astype(np.float32))
        rows["coverage"].append(cov[b_idx].astype(np.float32))
        rows["comm"].append(comm[b_idx].astype(np.float32))
        rows["reward"].append(result.reward[b_idx, m_idx].astype(np.float32))
    return {k: np.concatenate(v) for k, v in rows.items()}


def _rows_task(task: tuple) -> dict[str, Any]:
    """One mission's rollouts in a worker: generator seed (or the mission as a dict), settings,
    the base (None: the best reference; else a general checkpoint), the rollout seed, and
    optionally the anchor to fly on (else the best reference in a short check)."""
    import torch

    from policies.learner import checkpoint
    from policies.learner.general_policy import GeneralPlanner
    from policies.planners.reference import make_planner
    from sim_bridge.world.mission import mission_from_dict

    torch.set_num_threads(1)
    source, cfg, base_path, seed, *given = task
    m = mission_from_dict(source) if isinstance(source, dict) else draw(source)
    name = given[0] if given else best_reference(m, seed=seed)[0]
    if base_path is None:
        base, flown = (lambda: make_planner(name, seed)), name
    else:
        policy, _ = checkpoint.load_general(base_path)
        base, flown = (lambda: GeneralPlanner(policy, m, anchor=name)), f"general on {name}"
    return {
        "seed": source if isinstance(source, int) else None,
        "base": flown,
        "rows": rollout_rows(m, base, cfg, seed),
    }


# --------------------------------------------------------------------------- 2. the fit
def _tensors(rows: dict[str, np.ndarray], idx: np.ndarray, anchored: bool = True) -> dict[str, Any]:
    import torch

    from policies.learner.general_net import anchor_one_hot

    out = {k: torch.as_tensor(rows[k][idx]) for k in ROW_FIELDS if k != "anchor"}
    out["anchor"] = anchor_one_hot(rows["anchor"][idx] if anchored else None, (len(idx),))
    return out


def _fused(policy, b: dict[str, Any]):
    """The rows' fused scores <w_t, Q> (n, 4), as the planner flies them (w_t carries no gradient:
    the step head has its own target), and the step head's weights (n, 2); from the encoded
    features ``b["h"]`` where the batch has them (a fine-tune's frozen encoder)."""
    import torch

    from policies.learner.weighting import fuse

    q, w_st = policy.nets.heads(b["h"]) if "h" in b else policy.nets({k: b[k] for k in (*OBS_FIELDS, "anchor")})
    cov, comm = b["coverage"].numpy().astype(np.float64), b["comm"].numpy().astype(np.float64)
    w_np = fuse(np.array([0.5, 0.5]), w_st.detach().numpy().astype(np.float64), policy.fusion.delta(cov, comm))
    return torch.einsum("nh,nha->na", torch.as_tensor(w_np, dtype=torch.float32), q), w_st


def fit_step(policy, batch: list[dict[str, Any]], cfg: GeneralConfig, opt) -> dict[str, float]:
    """One update on minibatches of several missions (module docstring, step 2)."""
    import torch

    from policies.learner.weighting import step_target

    hinge_sum, weight_sum = 0.0, 0.0
    opt.zero_grad(set_to_none=True)
    for b in batch:
        s, w_st = _fused(policy, b)
        cov, comm = b["coverage"].numpy().astype(np.float64), b["comm"].numpy().astype(np.float64)
        mask, cost = b["mask"], b["cost"]
        if cfg.anchored:
            hinge = _deviation_loss(s, mask, cost, b["anchor"].argmax(-1, keepdim=True), cfg)
        else:
            cost = torch.where(mask, cost, torch.full_like(cost, float("inf")))
            best = cost.argmin(-1, keepdim=True)
            gap = torch.where(mask, cost - cost.gather(1, best), torch.zeros_like(cost))
            need = cfg.cost_per_slot * gap.clamp(max=cfg.cost_cap_slots)
            counted = mask & (gap > cfg.min_gap_slots)
            hinge = (torch.relu(s - s.gather(1, best) + need) * counted).sum(-1).mean()
        lam = _Lambdas(cfg.lambda_reward, cfg.lambda_deficit, cfg.lambda_episode)
        target = step_target(lam, b["reward"].numpy().astype(np.float64), cov, comm, np.array([0.5, 0.5]))
        weight = ((w_st - torch.as_tensor(target, dtype=torch.float32)) ** 2).sum(-1).mean()
        loss = (hinge + cfg.step_weight_loss * weight) / len(batch)
        loss.backward()
        hinge_sum += float(hinge.detach())
        weight_sum += float(weight.detach())
    opt.step()
    return {"hinge": hinge_sum / len(batch), "step_weight": weight_sum / len(batch)}


def _deviation_loss(s, mask, cost, base, cfg: GeneralConfig):
    """Anchored: each offered move's score over the anchor's, ``s(a) - s(base)``, regressed
    (Huber) onto the slots it saves, ``cost(base) - cost(a)`` clipped to +-``cost_cap_slots``
    and 0 within ``min_gap_slots`` (the futures' noise), times ``cost_per_slot``; errors on a
    move that saves slots weigh ``saving_weight`` (about 2 % of the moves priced). So a score
    lead is a predicted saving in slots, and ``anchor_margin`` a threshold in slots; a move no
    better than the anchor's is pushed below it rather than left free."""
    import torch

    ok = mask & mask.gather(1, base)  # rows whose anchor move was offered
    gain = (cost.gather(1, base) - cost).clamp(-cfg.cost_cap_slots, cfg.cost_cap_slots)
    gain = torch.where(gain.abs() < cfg.min_gap_slots, torch.zeros_like(gain), gain) * cfg.cost_per_slot
    lead = s - s.gather(1, base)
    err = torch.nn.functional.smooth_l1_loss(lead, gain, reduction="none", beta=0.1)
    weight = torch.where(gain > 0, cfg.saving_weight, 1.0)  # the rare savings are what the policy is for
    return (err * weight * ok).sum(-1).mean()


@dataclass(frozen=True)
class _Lambdas:
    """The three fields of a Config that ``step_target`` reads."""

    lambda_reward: float = 0.4
    lambda_deficit: float = 0.4
    lambda_episode: float = 0.2


# --------------------------------------------------------------------------- 3. the iteration
def validation(
    policy, missions: list[Mission], refs: list[tuple[str, float]], cfg: GeneralConfig
) -> tuple[float, float | None, dict[float | None, float]]:
    """The best mean margin T(policy) - T(best reference) over the validation missions (slots;
    < 0: better), the anchor margin that gave it (each of ``cfg.anchor_margins`` is flown;
    None: not anchored), and every anchor margin's mean margin."""
    from policies.learner.general_policy import GeneralPlanner

    out: dict[float | None, float] = {}
    for a in cfg.anchor_margins if cfg.anchored else (None,):
        flown = dataclasses.replace(policy, anchor_margin=a)
        ts = [mean_T(m, GeneralPlanner(flown, m, anchor=name), cfg.val_episodes, 0)
              for m, (name, _) in zip(missions, refs, strict=True)]  # fmt: skip
        out[a] = float(np.mean(np.array(ts) - np.array([ref[1] for ref in refs])))
    best = min(out, key=out.get)
    return out[best], best, out


def train_general(out: str | Path, cfg: GeneralConfig | None = None, jobs: int = 2, backend: str = "pool",
                  progress: bool = True) -> dict[str, Any]:  # fmt: skip
    """Rounds of rollouts and fits (module docstring); writes ``out/general.pt`` (the best
    policy), ``out/train-general.csv`` (validations), ``out/train-general.json`` (the summary) and
    TensorBoard scalars in ``out/tb``; returns the summary."""
    import torch
    from torch.utils.tensorboard import SummaryWriter
    from tqdm import trange

    from policies.experiments.runs import execute
    from policies.learner import checkpoint
    from policies.learner.general_net import GeneralAgentNets
    from policies.learner.general_policy import GeneralPolicy

    cfg = cfg or GeneralConfig()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    t0 = time.perf_counter()
    policy = GeneralPolicy(GeneralAgentNets(hidden=cfg.hidden), ranges=trained_ranges())
    val = [draw(cfg.val_first_seed + k) for k in range(cfg.val_missions)]
    refs = [best_reference(m, cfg.val_episodes) for m in val]
    writer = SummaryWriter(str(out / "tb"))
    summary: dict[str, Any] = {"config": dataclasses.asdict(cfg), "val_reference": refs, "rounds": []}
    best_margin, base_path = float("inf"), None
    with open(out / "train-general.csv", "w", newline="") as fh:
        table = csv.writer(fh)
        table.writerow(
            ["round", "step", "validation_margin", "anchor_margin", "by_anchor_margin", "hinge", "step_weight"]
        )
        for r in range(cfg.rounds):
            tasks = [(cfg.first_seed + k, cfg, base_path, cfg.seed * 1000 + 100 * r + k) for k in range(cfg.missions)]
            parts = execute(_rows_task, tasks, jobs=jobs, backend=backend, progress=progress,
                            desc=f"round {r} missions")  # fmt: skip
            data = [p["rows"] for p in parts if len(p["rows"]["cost"])]
            np.savez_compressed(
                out / f"rows{r}.npz", **{f"{i}.{k}": v for i, d in enumerate(data) for k, v in d.items()}
            )
            opt = torch.optim.Adam(policy.nets.parameters(), lr=cfg.lr)
            start = validation(policy, val, refs, cfg)[0] if r else float("inf")
            round_best: tuple[float, Any, float | None] = (start, None, None)
            stats: dict[str, float] = {}
            policy.nets.train()
            for step in trange(1, cfg.steps + 1, desc=f"round {r} fit", disable=not progress):
                picks = rng.choice(len(data), min(cfg.batch_missions, len(data)), replace=False)
                batch = [_tensors(data[i], rng.integers(len(data[i]["cost"]), size=cfg.batch_rows), cfg.anchored)
                         for i in picks]  # fmt: skip
                stats = fit_step(policy, batch, cfg, opt)
                if step % cfg.eval_every == 0 or step == cfg.steps:
                    policy.nets.eval()
                    margin, anchor_margin, each = validation(policy, val, refs, cfg)
                    policy.nets.train()
                    table.writerow([r, step, margin, anchor_margin, " ".join(f"{k}:{v:+.3f}" for k, v in each.items()),
                                    stats["hinge"], stats["step_weight"]])  # fmt: skip
                    fh.flush()
                    writer.add_scalar("general/validation_margin", margin, r * cfg.steps + step)
                    writer.add_scalar("general/hinge", stats["hinge"], r * cfg.steps + step)
                    if margin < round_best[0]:
                        weights = {k: v.clone() for k, v in policy.nets.state_dict().items()}
                        round_best = (margin, weights, anchor_margin)
            policy.nets.eval()
            kept = round_best[1] is not None and round_best[0] < best_margin
            summary["rounds"].append({"round": r, "rows": int(sum(len(d["cost"]) for d in data)),
                                      "bases": [p["base"] for p in parts], "validation_margin": round_best[0],
                                      "anchor_margin": round_best[2], "kept": kept})  # fmt: skip
            if not kept:
                if base_path is not None:
                    policy = checkpoint.load_general(base_path)[0]
                break
            policy.nets.load_state_dict(round_best[1])
            policy.anchor_margin = round_best[2]
            best_margin = round_best[0]
            base_path = str(checkpoint.save_general(out / f"round{r}.pt", policy, {"validation_margin": best_margin}))
    writer.close()
    extra = {"trained": {"generator_seeds": [cfg.first_seed, cfg.first_seed + cfg.missions - 1],
                         "validation_seeds": [cfg.val_first_seed, cfg.val_first_seed + cfg.val_missions - 1],
                         "validation_margin": best_margin, "config": dataclasses.asdict(cfg)}}  # fmt: skip
    path = checkpoint.save_general(out / "general.pt", policy, extra)
    summary.update(best=str(path), validation_margin=best_margin, wall_s=time.perf_counter() - t0)
    if cfg.anchored:
        summary["rows_report"] = rows_report(out)
    (out / "train-general.json").write_text(json.dumps(summary, indent=1, default=float) + "\n")
    return summary


def rows_report(out: str | Path, round_: int = 0, leads: tuple[float, ...] = (0.25, 0.5, 1.0)) -> dict[str, Any]:
    """What a trained policy makes of its own training rows (``out/rows<round_>.npz`` and
    ``out/general.pt``): over every offered move but the anchor's, the share that saves at least
    half a slot and a whole one, how well the score's lead over the anchor's ranks the savers
    (ROC AUC: the chance that a saver leads more than a non-saver), and for each lead threshold
    how many moves pass it and what share of them save half a slot."""
    import torch

    from policies.learner import checkpoint

    policy, _ = checkpoint.load_general(Path(out) / "general.pt")
    z = np.load(Path(out) / f"rows{round_}.npz")
    missions = sorted({k.split(".", 1)[0] for k in z.files}, key=int)
    gains, lead_all = [], []
    for i in missions:
        rows = {f: z[f"{i}.{f}"] for f in ROW_FIELDS}
        n = len(rows["cost"])
        with torch.no_grad():
            s = _fused(policy, _tensors(rows, np.arange(n)))[0].numpy()
        base = rows["anchor"]
        other = rows["mask"].copy()
        other[np.arange(n), base] = False
        gains.append((rows["cost"][np.arange(n), base][:, None] - rows["cost"])[other])
        lead_all.append((s - s[np.arange(n), base][:, None])[other])
    gain, lead = np.concatenate(gains), np.concatenate(lead_all)
    saves = gain >= 0.5
    rank = lead.argsort().argsort().astype(np.float64)
    auc = (rank[saves].mean() - (saves.sum() - 1) / 2) / max((~saves).sum(), 1) if saves.any() else float("nan")
    return {"moves": len(gain), "save_half_slot": float(saves.mean()), "save_one_slot": float((gain >= 1).mean()),
            "roc_auc": float(auc),
            "by_lead": {f"{t:g}": {"moves": int((lead > t).sum()),
                                   "saving_share": float(saves[lead > t].mean()) if (lead > t).any() else None}
                        for t in leads}}  # fmt: skip


# --------------------------------------------------------------------------- 4. fine-tuning
@dataclass
class FineTuneConfig:
    """The settings of ``planner train --init general`` (:func:`fine_tune`)."""

    episodes: int = 300  # rollout episodes priced on the mission
    chunk: int = 8  # episodes a worker task flies (the pool's unit of work)
    deviators: int = 4  # UAVs priced each slot (fewer when the fleet is smaller)
    samples: int = 2
    steps: int = 2000  # updates of the heads on the frozen encoder's features
    batch_rows: int = 256
    lr: float = 1e-3
    val_episodes: int = 32
    val_seed: int = 500_000  # none of the rollouts' seeds, nor the anchor check's, nor zero-shot's
    anchor_margins: tuple[float, ...] = (0.25, 0.5, 1.0, 2.0)
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("episodes", "chunk", "deviators", "samples", "steps", "batch_rows", "val_episodes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")


def fine_tune(mission: Mission, init: str | Path, out: str | Path, cfg: FineTuneConfig | None = None,
              jobs: int = 2, progress: bool = True) -> dict[str, Any]:  # fmt: skip
    """The general policy at ``init`` fine-tuned for ``mission``: ``cfg.episodes`` rollout episodes
    of its anchor (the reference planner it flies on there) with UAVs' moves priced against the
    anchor's, the anchored fit on those rows from its weights, and the anchor margin chosen on
    ``cfg.val_episodes`` held-out episodes of the mission, against the policy as it came (kept
    if nothing beats it). Writes
    ``out/best.pt`` (a general checkpoint: it still flies any mission), ``out/fine-tune.json``,
    ``out/fine-tune.csv`` (validations) and TensorBoard scalars in ``out/tb``; returns the summary."""
    import torch
    from torch.utils.tensorboard import SummaryWriter
    from tqdm import trange

    from policies.experiments.runs import execute
    from policies.learner import checkpoint
    from policies.learner.general_policy import GeneralPlanner
    from sim_bridge.world.mission import mission_to_dict

    cfg = cfg or FineTuneConfig()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    policy, info = checkpoint.load_general(init)
    anchor, scores = choose_anchor(mission)
    gcfg = GeneralConfig(episodes=1, samples=cfg.samples, deviators=cfg.deviators, anchor_margins=cfg.anchor_margins)
    chunks = [min(cfg.chunk, cfg.episodes - k) for k in range(0, cfg.episodes, cfg.chunk)]
    d = mission_to_dict(mission)
    # the anchor flies the rollouts, in chunks of episodes over the workers (the networks' ~ms per
    # slot in every simulated future would be most of the budget); a row prices a UAV's moves
    # against the anchor's, as the fit reads them
    tasks = [(d, dataclasses.replace(gcfg, episodes=n), None, cfg.seed * 100_003 + 17 * k, anchor)
             for k, n in enumerate(chunks)]  # fmt: skip
    parts = execute(_rows_task, tasks, jobs=jobs, backend="pool", progress=progress, desc="fine-tune rollouts")
    rows = {k: np.concatenate([p["rows"][k] for p in parts]) for k in ROW_FIELDS}
    rollout_s = time.perf_counter() - t0

    def val_T(p) -> float:
        return mean_T(mission, GeneralPlanner(p, mission, anchor=anchor), cfg.val_episodes, cfg.val_seed)

    start_T = val_T(policy)
    best = (start_T, policy.anchor_margin, None)  # the policy as it came is the bar
    # The shared encoder stays as the many missions trained it; the heads (Q per task, step
    # weights) learn this mission's savings on its features, encoded once: a step is then
    # two small MLPs, not the encoder's forward and backward (~40x the time on two cores).
    n = len(rows["cost"])
    every = _tensors(rows, np.arange(n))
    with torch.no_grad():
        feats = torch.cat([policy.nets.encoder({k: every[k][i:i + 4096] for k in (*OBS_FIELDS, "anchor")})
                           for i in range(0, n, 4096)]) if n else torch.zeros(0, policy.nets.hidden)  # fmt: skip
    heads = [*policy.nets.q_heads.parameters(), *policy.nets.weight_net.parameters()]
    opt = torch.optim.Adam(heads, lr=cfg.lr)
    writer = SummaryWriter(str(out / "tb"))
    stats: dict[str, float] = {}
    for step in trange(1, cfg.steps + 1, desc="fine-tune fit", disable=not progress or n == 0):
        if n == 0:
            break
        idx = torch.as_tensor(rng.integers(n, size=cfg.batch_rows))
        batch = {k: v[idx] for k, v in every.items() if k not in OBS_FIELDS} | {"h": feats[idx]}
        stats = fit_step(policy, [batch], gcfg, opt)
        if step % 100 == 0:
            writer.add_scalar("fine_tune/deviation_loss", stats["hinge"], step)
    tried: dict[str, float] = {}
    for a in cfg.anchor_margins:
        t_a = val_T(dataclasses.replace(policy, anchor_margin=a))
        tried[f"{a:g}"] = t_a
        writer.add_scalar("fine_tune/validation_T", t_a, int(a * 100))
        if t_a < best[0] - 1e-9:
            best = (t_a, a, {k: v.clone() for k, v in policy.nets.state_dict().items()})
    writer.close()
    kept = best[2] is not None
    if kept:
        policy.nets.load_state_dict(best[2])
        policy.anchor_margin = best[1]
    else:
        policy, _ = checkpoint.load_general(init)
    summary: dict[str, Any] = {
        "mission": mission.mission.name, "init": str(init), "anchor": anchor, "anchor_check_T": scores,
        "rows": n, "episodes": cfg.episodes, "validation_episodes": cfg.val_episodes, "validation_seed": cfg.val_seed,
        "start_T": start_T, "by_anchor_margin": tried, "best_T": best[0], "anchor_margin": policy.anchor_margin,
        "fine_tuned": kept, "rollout_s": rollout_s, "config": dataclasses.asdict(cfg),
    }  # fmt: skip
    extra = {k: v for k, v in info.items() if k in ("trained",)}
    extra["fine_tuned"] = {k: summary[k] for k in ("mission", "episodes", "anchor", "start_T", "best_T", "fine_tuned")}
    path = checkpoint.save_general(out / "best.pt", policy, extra)
    summary.update(best=str(path), wall_s=time.perf_counter() - t0)
    (out / "fine-tune.json").write_text(json.dumps(summary, indent=1, default=float) + "\n")
    with open(out / "fine-tune.csv", "w", newline="") as fh:
        table = csv.writer(fh)
        table.writerow(["anchor_margin", "validation_T"])
        table.writerow(["as it came", start_T])
        table.writerows([[a, T] for a, T in tried.items()])
    return summary


# --------------------------------------------------------------------------- 5. zero-shot
def _zero_shot_task(task: tuple[str, str, int, int]) -> dict[str, Any]:
    """One mission in a worker: (general checkpoint, mission file or ``gen:<seed>``, episodes,
    seed) -> the four reference planners' and the general policy's T and success on the same
    episodes."""
    import torch

    from policies.learner import checkpoint
    from policies.learner.general_policy import ANCHORS, GeneralPlanner
    from policies.planners.reference import make_planner
    from policies.planners.rollout import run_episodes
    from sim_bridge.world.mission import load_mission

    torch.set_num_threads(1)
    path, source, episodes, seed = task
    m = draw(int(source[4:])) if source.startswith("gen:") else load_mission(source)
    policy, _ = checkpoint.load_general(path)
    out: dict[str, Any] = {"mission": source, "name": m.mission.name, "uavs": m.uav.count, "users": m.users.count,
                           "grid": f"{m.area.rows}x{m.area.cols}", "budget": m.slots_per_budget}  # fmt: skip
    miss = m.slots_per_budget + 1
    for name in ANCHORS:
        r = run_episodes(m, make_planner(name, seed), episodes, seed)
        ok = r.completion_slot >= 0
        out[f"{name}_T"] = float(np.where(ok, r.completion_slot, miss).mean())
        out[f"{name}_success"] = float(ok.mean())
    t0 = time.perf_counter()
    planner = GeneralPlanner(policy, m)
    r = run_episodes(m, planner, episodes, seed)
    ok = r.completion_slot >= 0
    best = min(ANCHORS, key=lambda n: out[f"{n}_T"])
    out |= {"general_T": float(np.where(ok, r.completion_slot, miss).mean()), "general_success": float(ok.mean()),
            "anchor": planner.anchor_name, "deviations": planner.deviations, "best_reference": best,
            "best_reference_T": out[f"{best}_T"], "wall_s": time.perf_counter() - t0}  # fmt: skip
    out["margin"] = out["general_T"] - out["best_reference_T"]
    return out


def zero_shot(path: str | Path, sources: list[str], episodes: int = 8, seed: int = 1000, jobs: int = 2,
              progress: bool = True) -> list[dict[str, Any]]:  # fmt: skip
    """The general policy at ``path`` against the best of the reference planners on each mission
    (``sources``: mission files, or ``gen:<seed>`` for a generated one), all flown on the same
    ``episodes`` world-model episodes from ``seed`` (none of the seeds the anchor is chosen on).
    The best reference is the best in hindsight on these very episodes: a stricter bar than the
    anchor the policy picked at start."""
    from policies.experiments.runs import execute

    tasks = [(str(path), s, episodes, seed) for s in sources]
    return execute(_zero_shot_task, tasks, jobs=jobs, backend="pool", progress=progress, desc="zero-shot missions")


def zero_shot_summary(rows: list[dict[str, Any]]) -> dict[str, float]:
    """The issue's measures: the share of missions with success >= 99 %, with the general T at or
    below the best reference's (within 1e-9), strictly below it, and the mean margin."""
    n = max(len(rows), 1)
    margins = np.array([r["margin"] for r in rows])
    return {"missions": len(rows), "success_99": sum(r["general_success"] >= 0.99 for r in rows) / n,
            "at_or_below": float((margins <= 1e-9).mean()), "strictly_below": float((margins < -1e-9).mean()),
            "mean_margin": float(margins.mean()), "worst_margin": float(margins.max())}  # fmt: skip


def write_zero_shot(rows: list[dict[str, Any]], out: str | Path) -> dict[str, Any]:
    """``out/zero-shot.csv`` (a row per mission), ``out/zero-shot.json`` (rows and summary) and
    ``out/zero-shot.png`` (each mission's margin, sorted); returns the summary."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    summary = zero_shot_summary(rows)
    with open(out / "zero-shot.csv", "w", newline="") as fh:
        table = csv.DictWriter(fh, fieldnames=list(rows[0]))
        table.writeheader()
        table.writerows(rows)
    (out / "zero-shot.json").write_text(json.dumps({"summary": summary, "missions": rows}, indent=1) + "\n")
    order = sorted(rows, key=lambda r: r["margin"])
    fig, ax = plt.subplots(figsize=(max(6.0, 0.22 * len(rows)), 3.6))
    colours = ["tab:green" if r["margin"] < -1e-9 else "tab:grey" if r["margin"] <= 1e-9 else "tab:red" for r in order]
    ax.bar(range(len(order)), [r["margin"] for r in order], color=colours)
    ax.axhline(0.0, color="black", lw=0.8)
    ax.set_xticks(range(len(order)), [r["name"] for r in order], rotation=90, fontsize=6)
    ax.set_ylabel("T(general) - T(best reference), slots")
    ax.set_title(f"zero-shot on {len(rows)} missions: below {summary['strictly_below']:.0%}, "
                 f"at or below {summary['at_or_below']:.0%}", fontsize=9)  # fmt: skip
    fig.tight_layout()
    fig.savefig(out / "zero-shot.png", dpi=120)
    plt.close(fig)
    return summary
