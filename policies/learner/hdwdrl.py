"""HDWDRL (paper section III) and the baselines it is compared with, in one learner.

Read top to bottom, CleanRL style: the learner and the training loop; the networks and the
agent they make are in policies/learner/networks.py (so a checkpoint can rebuild an agent
without importing the learner). Three torch-free pieces live beside it, because the flying policy needs
them without torch: every hyper-parameter in one dataclass (:class:`Config`,
policies/learner/config.py, from the mission's ``[training]`` table: section IV and Table II; the
few the paper leaves open are marked there and discussed in docs/PAPER.md), the weighting
(episode level, step level, fusion: policies/learner/weighting.py), and how weights and Q-values
become moves (policies/learner/policy.py).

The methods differ only where the paper says they differ:

=================  ======================  =====================  ==========================
method             episode weight w_ep      step weight w_st        fused weight w_t
=================  ======================  =====================  ==========================
``hdwdrl``         actor-critic alpha_k     net, self-supervised   (1-delta) w_ep + delta w_st
``hdwdrl-no-eac``  fixed [0.5, 0.5]         net, self-supervised   (1-delta) w_ep + delta w_st
``hdwdrl-no-sws``  actor-critic alpha_k     none                   w_ep
``static``         fixed [w, 1-w]           none                   w_ep
``dynamic``        none                     state+history rule     w_st, and Q sees w (Envelope)
=================  ======================  =====================  ==========================

All use the same multi-head Q-network (one head per task, each with its own Bellman
target, eq. 8-9), the same replay, epsilon schedule and priority-ordered masked choice.
Each UAV has its own decision module (its own Q and step-level networks), as the paper
says; the M modules are stored as one batched ensemble so they train in one pass.
"""

from __future__ import annotations

import copy
import csv
import dataclasses
import io
import json
import math
import random
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from policies.learner.config import Config
from policies.learner.methods import TEACHER_CANDIDATES
from policies.learner.networks import HdwdrlAgent, MultiHeadQ
from policies.learner.observation import (
    EpisodeTracker,
    global_context,
    local_state_dim,
    local_states,
)
from policies.learner.policy import LearnedPlanner
from policies.learner.weighting import DynamicWeights, step_target
from policies.planners.protocol import Planner
from policies.planners.reference import make_planner
from policies.planners.rollout import run_episodes
from sim_bridge.world.mission import Mission
from sim_bridge.world.model import N_ACTIONS, World


# =============================================================================== the learner
class Replay:
    """One ring buffer per UAV, every field packed in one (M, capacity, F) float32 array.

    Sampling is then one gather per update instead of one per field; the fields are views
    (slices) of the gathered block.
    """

    def __init__(self, m: int, capacity: int, obs_dim: int) -> None:
        self.m, self.capacity, self.d = m, capacity, obs_dim
        d = obs_dim
        names = [("obs", d), ("next_obs", d), ("reward", 2), ("w", 2), ("next_w", 2)]
        names += [("mask", N_ACTIONS), ("next_mask", N_ACTIONS), ("action", 1), ("done", 1), ("flown", 1)]
        self.fields: dict[str, slice] = {}
        at = 0
        for name, width in names:
            self.fields[name] = slice(at, at + width)
            at += width
        self.data = np.zeros((m, capacity, at), np.float32)
        self.pos = 0
        self.size = 0

    def add(self, obs, action, reward, next_obs, done, w, next_w, next_mask, flown, mask) -> None:
        """Store B transitions per UAV; arguments are (B, M, ...) arrays (B = environments).

        ``mask`` holds the legal moves at ``obs`` (slot-start masks): the large-margin loss of
        the teacher's samples compares the teacher's move with the legal ones only.
        """
        b = obs.shape[0]
        idx = (self.pos + np.arange(b)) % self.capacity
        f = self.fields
        rows = np.empty((b, self.m, self.data.shape[-1]), np.float32)
        rows[..., f["obs"]] = obs
        rows[..., f["next_obs"]] = next_obs
        rows[..., f["reward"]] = reward
        rows[..., f["w"]] = w
        rows[..., f["next_w"]] = next_w
        rows[..., f["next_mask"]] = next_mask
        rows[..., f["mask"]] = mask
        rows[..., f["action"]] = action[..., None]
        rows[..., f["done"]] = np.broadcast_to(np.asarray(done, np.float32).reshape(b, 1, 1), (b, self.m, 1))
        rows[..., f["flown"]] = flown[..., None]
        self.data[:, idx] = rows.transpose(1, 0, 2)
        self.pos = int((self.pos + b) % self.capacity)
        self.size = min(self.size + b, self.capacity)

    def sample(self, n: int, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        idx = rng.integers(0, self.size, (self.m, n))
        block = torch.from_numpy(self.data[np.arange(self.m)[:, None], idx])  # (M, n, F): one gather
        out = {k: block[..., sl] for k, sl in self.fields.items()}
        out["action"] = out["action"][..., 0].long()
        out["next_mask"] = out["next_mask"] > 0.5
        out["mask"] = out["mask"] > 0.5
        for k in ("done", "flown"):
            out[k] = out[k][..., 0]
        return out


def epsilon_at(cfg: Config, slot: int) -> float:
    """The paper's linear schedule eps_t = 1 - t / 7500 (1 - 0.0025), held at its end value."""
    frac = min(slot / cfg.epsilon_decay_slots, 1.0)
    return cfg.epsilon_start - frac * (cfg.epsilon_start - cfg.epsilon_end)


def episode_return(mission: Mission, coverage: float, comm: float, completion_slot: int, slots: int) -> float:
    """The episode-level critic's target: minus the completion time as a share of the budget.

    A failed episode counts as the whole budget plus its shortfalls, so alpha is pushed toward
    the weight that completes both tasks soonest (the objective P1).
    """
    budget = mission.slots_per_budget
    if completion_slot > 0:
        return -completion_slot / budget
    short = max(0.0, mission.task.rho_c - coverage) + max(0.0, mission.task.rho_r - comm)
    return -(max(slots, budget) / budget) - short


def make_teacher(mission: Mission, name: str, seed: int) -> Planner:
    """The teacher planner ``name``: a reference planner, or the look-ahead over the mission."""
    if name == "lookahead":
        from policies.learner.lookahead import LookaheadPlanner

        return LookaheadPlanner(mission, seed=seed)
    return make_planner(name, seed=seed)


def best_reference(mission: Mission, seed: int, episodes: int = 16) -> str:
    """The reference planner with the most successes, then the shortest mean T, on ``seed``.

    Ties go to the earlier name of :data:`TEACHER_CANDIDATES`. ``seed`` must be none of the
    seeds the policy is evaluated on later, or the choice would peek at the test.
    """
    scores: dict[str, tuple[float, float]] = {}
    for name in TEACHER_CANDIDATES:
        m = run_episodes(mission, make_planner(name, seed=seed), episodes, seed).means()
        t = m["completion_slot"]
        scores[name] = (m["success_rate"], -t if math.isfinite(t) else -math.inf)
    return max(scores, key=lambda k: scores[k])


class Learner:
    """Trains an HdwdrlAgent online on ``cfg.n_envs`` environments stepped together.

    Every slot, all environments act with the same networks (batched), every transition goes
    to the replay, and ``cfg.updates_per_step`` DQN updates follow. An environment whose
    episode ends is reset at once and starts its next episode with a fresh episode weight
    alpha_k, so episodes overlap; the episode-level actor-critic and the EMA state s_k^ep are
    updated once per finished episode, in the order they finish. With ``n_envs = 1`` this is
    the paper's loop: one episode after another, one update per slot.
    """

    def __init__(self, mission: Mission, cfg: Config) -> None:
        self.mission, self.cfg = mission, cfg
        self.M = mission.uav.count
        self.B = cfg.n_envs
        self.obs_dim = local_state_dim(mission)
        torch.manual_seed(cfg.seed)
        self.rng = np.random.default_rng(cfg.seed)
        self.agent = HdwdrlAgent(cfg, self.M, self.obs_dim)
        q_in = self.obs_dim + (2 if cfg.conditions_on_weight else 0)
        self.target_q = MultiHeadQ(1 if cfg.share_parameters else self.M, q_in, cfg.hidden)
        self.target_q.load_state_dict(self.agent.q.state_dict())
        for p in self.target_q.parameters():
            p.requires_grad_(False)
        self.q_opt = torch.optim.Adam(self.agent.q.parameters(), lr=cfg.lr_dqn, fused=True)
        self.step_opt = (
            torch.optim.Adam(self.agent.step_net.parameters(), lr=cfg.lr_step_weight, fused=True)
            if self.agent.step_net
            else None
        )
        if self.agent.actor is not None:
            self.actor_opt = torch.optim.Adam(self.agent.actor.parameters(), lr=cfg.lr_actor_critic, fused=True)
            self.critic_opt = torch.optim.Adam(self.agent.critic.parameters(), lr=cfg.lr_actor_critic, fused=True)
        self.replay = Replay(self.M, cfg.replay_size, self.obs_dim)
        if cfg.train_until not in ("termination", "completion"):
            raise ValueError(f"train_until must be 'termination' or 'completion', got {cfg.train_until!r}")
        self.world = World(mission, self.B, seed=cfg.seed, stop_at_completion=cfg.train_until == "completion")
        self.tracker = EpisodeTracker(cfg.ema_alpha)
        self.dyn = DynamicWeights(self.B, cfg.ema_alpha)
        self.episode_buffer: list[tuple[np.ndarray, float, float]] = []
        self.slots = 0  # environment slots, summed over environments (the epsilon schedule's clock)
        self.updates = 0
        # per-environment episode bookkeeping
        self.s_ep = np.zeros((self.B, 4), np.float32)
        self.alpha = np.zeros(self.B)
        self._w_cov = np.zeros(self.B)
        self._traj: list[list[tuple]] = [[] for _ in range(self.B)]  # n-step: each episode so far
        self._q_losses: list[float] = []
        self._step_losses: list[float] = []
        self._start(np.ones(self.B, bool))
        self.x = local_states(self.world.state, mission)
        self.wt = self._weights(self.x)
        self.mask = self.world.slot_start_masks()
        self.teacher_name = "none"
        self.teacher: Replay | None = None
        if cfg.teacher != "none":
            self.teacher_name = best_reference(mission, cfg.teacher_seed) if cfg.teacher == "auto" else cfg.teacher
            self.teacher = self._teacher_replay(self.teacher_name)

    # -- one DQN update, both heads with their own Bellman targets
    def _q_update(self, teacher_only: bool = False) -> float:
        """TD loss on a replay batch; with a teacher, plus the large-margin loss on its samples.

        ``teacher_only``: the batch is all teacher samples (pre-training, DQfD's first phase).
        """
        cfg = self.cfg
        if teacher_only:
            b, nt = self.teacher.sample(cfg.batch_size, self.rng), cfg.batch_size
        else:
            b, nt = self.replay.sample(cfg.batch_size, self.rng), 0
            if self.teacher is not None and cfg.teacher_batch > 0:
                t = self.teacher.sample(cfg.teacher_batch, self.rng)
                b = {k: torch.cat([b[k], t[k]], dim=1) for k in b}
                nt = cfg.teacher_batch
        share = cfg.share_parameters

        def ens(t: torch.Tensor) -> torch.Tensor:  # (M, n, ...) -> ensemble layout
            return t.reshape(1, -1, *t.shape[2:]) if share else t

        def back(t: torch.Tensor) -> torch.Tensor:
            return t.reshape(self.M, -1, *t.shape[2:]) if share else t

        obs, nxt = b["obs"], b["next_obs"]
        if cfg.conditions_on_weight:
            obs, nxt = torch.cat([obs, b["w"]], -1), torch.cat([nxt, b["next_w"]], -1)
        q = back(self.agent.q(ens(obs)))  # (M, n, 2, 4)
        q_a = q.gather(3, b["action"][:, :, None, None].expand(-1, -1, 2, 1)).squeeze(3)
        with torch.no_grad():
            # a* = the action the fused-weight policy would take in x' (eq. 8-9: Q under pi).
            q_next = back(self.agent.q(ens(nxt)))
            scal = torch.einsum("mnh,mnha->mna", b["next_w"], q_next).masked_fill(~b["next_mask"], -1e9)
            a_star = scal.argmax(-1)
            q_tgt = back(self.target_q(ens(nxt))).gather(3, a_star[:, :, None, None].expand(-1, -1, 2, 1)).squeeze(3)
            y = b["reward"] + cfg.gamma**cfg.n_step * (1 - b["done"])[..., None] * q_tgt
        # A UAV with no legal move held its cell whatever it "chose": that sample teaches nothing
        # about the action stored, so it is left out of the loss.
        per = F.smooth_l1_loss(q_a, y, beta=cfg.huber_delta, reduction="none").sum(-1)  # (M, n), both heads
        flown = b["flown"]
        loss = (per * flown).sum() / flown.sum().clamp(min=1.0)
        if nt:
            # J_E = max_a [Q(x, a) + l(a_E, a)] - Q(x, a_E) on the scalarised Q, legal moves only:
            # zero once the teacher's move leads every other legal one by the margin.
            qs = torch.einsum("mnh,mnha->mna", b["w"][:, -nt:], q[:, -nt:])
            a_e = b["action"][:, -nt:, None]
            margin = torch.full_like(qs, cfg.teacher_margin).scatter(2, a_e, 0.0)
            best = (qs + margin).masked_fill(~b["mask"][:, -nt:], -1e9).max(-1).values
            j_e = best - qs.gather(2, a_e).squeeze(2)
            fl = flown[:, -nt:]
            loss = loss + cfg.teacher_weight * (j_e * fl).sum() / fl.sum().clamp(min=1.0)
        self.q_opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(self.agent.q.parameters(), cfg.grad_clip, foreach=True)
        self.q_opt.step()
        self.updates += 1
        if self.updates % cfg.target_update_steps == 0:
            self.target_q.load_state_dict(self.agent.q.state_dict())
        return float(loss.detach())

    def _step_update(self, x: np.ndarray, g: np.ndarray, target: np.ndarray) -> float:
        """L_xi = ||w_st - w_target||^2 on this slot's samples (online, self-supervised)."""
        inp = np.concatenate([x, np.broadcast_to(g[:, None, :], (x.shape[0], self.M, g.shape[-1]))], axis=-1)
        w_st = self.agent._from_ens(self.agent.step_net(self.agent._to_ens(inp)), x.shape[0])
        loss = ((w_st - torch.as_tensor(target, dtype=torch.float32)) ** 2).sum(-1).mean()
        self.step_opt.zero_grad(set_to_none=True)
        loss.backward()
        self.step_opt.step()
        return float(loss.detach())

    def _episode_update(self, s_ep: np.ndarray, alpha: float, ret: float) -> tuple[float, float]:
        """Critic regresses the episode return; the actor climbs V(s, f_phi(s))."""
        # A copy: s_ep is a row of self.s_ep, which the environment's next episode overwrites; kept
        # as a view, every stored episode of that environment would read the latest start state.
        self.episode_buffer.append((np.array(s_ep, copy=True), alpha, ret))
        s = torch.as_tensor(np.array([e[0] for e in self.episode_buffer]), dtype=torch.float32)
        a = torch.as_tensor([e[1] for e in self.episode_buffer], dtype=torch.float32)
        r = torch.as_tensor([e[2] for e in self.episode_buffer], dtype=torch.float32)
        c_loss = a_loss = torch.tensor(0.0)
        for _ in range(self.cfg.ac_updates):
            c_loss = F.mse_loss(self.agent.critic(s, a), r)
            self.critic_opt.zero_grad(set_to_none=True)
            c_loss.backward()
            self.critic_opt.step()
            a_loss = -self.agent.critic(s, self.agent.actor(s)).mean()
            self.actor_opt.zero_grad(set_to_none=True)
            a_loss.backward()
            self.actor_opt.step()
        return float(c_loss.detach()), float(a_loss.detach())

    def _reward(self, world: World, res) -> np.ndarray:
        """(B, M, 2) the learner's rewards for a slot: scaled increments, and with
        ``train_until = "completion"`` what is left of each task paid in the completing slot."""
        cfg, st = self.cfg, world.state
        reward = res.reward * cfg.reward_scale
        if cfg.train_until == "completion" and self.mission.task.reward == "increment":
            done_now = res.done & (world.completion_slot == st.t)  # completed in this very slot
            if done_now.any():
                left = np.stack([1 - st.coverage, 1 - st.comm_ratio], -1).clip(0) * (cfg.reward_scale / self.M)
                reward = reward + np.where(done_now[:, None, None], left[:, None, :], 0.0)
        if cfg.reward_credit == "team":
            reward = np.broadcast_to(reward.sum(axis=1, keepdims=True), reward.shape).copy()
        return reward

    #: teacher episodes flown together (one batched world per round bounds the memory)
    TEACHER_ROUND = 32

    def _teacher_replay(self, name: str) -> Replay:
        """Up to ``teacher_episodes`` episodes flown by planner ``name``, stored as the learner would.

        Same world settings, rewards, observations and weights as the learner's own transitions
        (the weights from the untrained agent at the tracker's initial state); a slot's rows are
        kept only for environments whose episode was still running. Episodes are flown in
        rounds of :attr:`TEACHER_ROUND` until ``teacher_episodes`` are done or the rows reach the
        replay's size (``replay_size`` per UAV); a random subset of that size is kept.
        """
        cfg = self.cfg
        chunks: list[tuple[np.ndarray, ...]] = []
        rows, done, k = 0, 0, 0
        while done < cfg.teacher_episodes and rows < cfg.replay_size:
            n = min(self.TEACHER_ROUND, cfg.teacher_episodes - done)
            chunks += self._teacher_round(name, n, cfg.teacher_seed + k)
            rows = sum(len(c[0]) for c in chunks)
            done, k = done + n, k + 1
        data = [np.concatenate(field) for field in zip(*chunks, strict=True)]
        if rows > cfg.replay_size:
            keep = np.sort(np.random.default_rng(cfg.teacher_seed).choice(rows, cfg.replay_size, replace=False))
            data = [d[keep] for d in data]
        buf = Replay(self.M, len(data[0]), self.obs_dim)
        buf.add(*data)
        return buf

    def _teacher_round(self, name: str, n: int, seed: int) -> list[tuple[np.ndarray, ...]]:
        """n teacher episodes in one batched world: per slot, the live environments' rows."""
        cfg, mission = self.cfg, self.mission
        world = World(mission, n, seed=seed, stop_at_completion=cfg.train_until == "completion")
        planner = make_teacher(mission, name, seed)
        planner.reset(world)
        st = world.state
        dyn = DynamicWeights(n, cfg.ema_alpha)
        alpha = np.full(n, self.agent.episode_alpha(self.tracker.state()))

        def weights(x: np.ndarray) -> np.ndarray:
            d = dyn.weights(st.coverage, st.comm_ratio) if cfg.method == "dynamic" else None
            return self.agent.weights(x, st.coverage, st.comm_ratio, alpha, d)

        # The masks each UAV was offered in the priority order (a UAV may enter a cell that a
        # predecessor leaves in the same slot, so the slot-start masks would be wrong here).
        mask = np.zeros((n, self.M, N_ACTIONS), bool)
        decide = world.decide

        def recording(choose):
            def spy(m: int, legal: np.ndarray) -> np.ndarray:
                mask[:, m] = legal
                return choose(m, legal)

            return decide(spy)

        world.decide = recording  # this world is the teacher's alone
        x = local_states(st, mission)
        w = weights(x)
        chunks = []
        while not world.done.all():
            live = ~world.done
            actions = planner.act(world)
            res = world.step(actions)
            reward = self._reward(world, res)
            x2 = local_states(st, mission)
            w2, mask2 = weights(x2), world.slot_start_masks()
            flown = (~res.hovered).astype(np.float32)
            row = (x, actions, reward, x2, res.done.astype(np.float32), w, w2, mask2, flown, mask.copy())
            chunks.append(tuple(a[live] for a in row))
            x, w = x2, w2
        return chunks

    def pretrain(self, progress: bool = False) -> None:
        """DQfD's first phase: ``teacher_pretrain_updates`` updates on the teacher's samples alone."""
        if self.teacher is None:
            return
        from tqdm import trange

        for _ in trange(self.cfg.teacher_pretrain_updates, desc=f"teacher {self.teacher_name}", disable=not progress):
            self._q_losses.append(self._q_update(teacher_only=True))
        self._q_losses = []

    def _weights(self, x: np.ndarray, fold: bool = True) -> np.ndarray:
        st = self.world.state
        dyn = self.dyn.weights(st.coverage, st.comm_ratio, fold) if self.cfg.method == "dynamic" else None
        return self.agent.weights(x, st.coverage, st.comm_ratio, self.alpha, dyn)

    def _start(self, envs: np.ndarray) -> None:
        """New episodes in ``envs``: the world, the dynamic baseline's history, alpha_k from s_k^ep."""
        self.world.reset(envs=envs)
        self.dyn.reset(envs)
        for b in np.nonzero(envs)[0]:
            self.s_ep[b] = self.tracker.state()
            self.alpha[b] = self.agent.episode_alpha(self.s_ep[b], self.cfg.alpha_noise, self.rng)
        self._w_cov[envs] = 0.0

    def _finish(self, b: int) -> dict[str, float]:
        """Close environment b's episode: episode-level update, EMA state, the episode's row."""
        w = self.world
        done_t = int(w.completion_slot[b])
        cov_t = float(w.at_completion[b, 0]) if done_t > 0 else float(w.state.coverage[b])
        comm_t = float(w.at_completion[b, 1]) if done_t > 0 else float(w.state.comm_ratio[b])
        slots = int(w.state.t[b])
        ret = episode_return(self.mission, cov_t, comm_t, done_t, slots)
        c_loss = a_loss = float("nan")
        if self.agent.actor is not None:
            c_loss, a_loss = self._episode_update(self.s_ep[b], float(self.alpha[b]), ret)
        self.tracker.update(cov_t, comm_t, float(self.alpha[b]))
        self.agent.episode_state.copy_(torch.as_tensor(self.tracker.state()))
        row = {
            "coverage": cov_t,
            "communication": comm_t,
            "completion_slot": done_t,
            "success": float(done_t > 0),
            "slots": slots,
            "epsilon": epsilon_at(self.cfg, self.slots),
            "alpha": float(self.alpha[b]),
            "w_cov_mean": float(self._w_cov[b] / max(slots, 1)),
            "loss_q": float(np.mean(self._q_losses)) if self._q_losses else float("nan"),
            "loss_step": float(np.mean(self._step_losses)) if self._step_losses else float("nan"),
            "loss_critic": c_loss,
            "loss_actor": a_loss,
            "episode_return": ret,
        }
        return row

    def step(self) -> list[dict[str, float]]:
        """One slot in every environment: act, store, learn. Returns the rows of finished episodes."""
        cfg, w, st = self.cfg, self.world, self.world.state
        x, wt = self.x, self.wt
        eps = epsilon_at(cfg, self.slots)
        cov0, comm0 = st.coverage.copy(), st.comm_ratio.copy()
        actions = self.agent.decide(w.decide, x, wt, eps, self.rng)
        res = w.step(actions)
        self.slots += self.B
        self._w_cov += wt[:, :, 0].mean(axis=1)
        reward = self._reward(w, res)  # (B, M, 2)
        x2 = local_states(st, self.mission)
        wt2 = self._weights(x2)
        mask2 = w.slot_start_masks()
        flown = (~res.hovered).astype(np.float32)
        if cfg.n_step == 1:
            self.replay.add(x, actions, reward, x2, res.done.astype(np.float32), wt, wt2, mask2, flown, self.mask)
        else:
            self._store_n_step(x, actions, reward, x2, res.done, wt, wt2, mask2, flown, self.mask)
        if self.agent.step_net is not None:
            w_ep = np.stack([self.alpha, 1 - self.alpha], -1)[:, None, :]
            tgt = step_target(cfg, reward, cov0[:, None], comm0[:, None], w_ep)
            self._step_losses.append(self._step_update(x, global_context(cov0, comm0, self.alpha), tgt))
        if self.replay.size >= cfg.learning_starts:
            for _ in range(cfg.updates_per_step):
                self._q_losses.append(self._q_update())
        rows = []
        if res.done.any():
            for b in np.nonzero(res.done)[0]:
                rows.append(self._finish(int(b)))
            self._q_losses, self._step_losses = [], []
            self._start(res.done)
            x2 = local_states(st, self.mission)
            wt2 = self._weights(x2, fold=False)  # the slot's progress is already folded in
            mask2 = w.slot_start_masks()
        self.x, self.wt, self.mask = x2, wt2, mask2
        return rows

    def _store_n_step(self, x, actions, reward, x2, done, wt, wt2, mask2, flown, mask) -> None:
        """Keep each environment's episode; when it ends, store its n-step transitions.

        Transition t gets y = sum_{k<n} gamma^k r_{t+k} + gamma^n Q(x_{t+n}) (each head), cut at
        the episode's end, where it is terminal. The replay keeps its layout: the stored reward
        is the n-step sum and the Bellman update discounts the stored next state by gamma^n.
        """
        n, g = self.cfg.n_step, self.cfg.gamma
        for b in range(self.B):
            self._traj[b].append((x[b], actions[b], reward[b], x2[b], wt[b], wt2[b], mask2[b], flown[b], mask[b]))
            if not done[b]:
                continue
            tr = self._traj[b]
            L = len(tr)
            obs, act, rew, nxt, w, w2, mk, fl, m0 = (np.stack(v) for v in zip(*tr, strict=True))
            disc = g ** np.arange(n)
            ret = np.zeros_like(rew)
            for k in range(min(n, L)):  # ret[t] = sum_k gamma^k rew[t + k], within the episode
                ret[: L - k] += disc[k] * rew[k:]
            j = np.minimum(np.arange(L) + n - 1, L - 1)  # the last transition inside the window
            term = (np.arange(L) + n - 1 >= L - 1).astype(np.float32)
            self.replay.add(obs, act, ret, nxt[j], term, w, w2[j], mk[j], fl, m0)
            self._traj[b] = []


# =============================================================================== training loop
@dataclass
class TrainResult:
    agent: HdwdrlAgent  # after the last episode
    episodes: list[dict[str, float]] = field(default_factory=list)
    evaluations: list[dict[str, float]] = field(default_factory=list)
    wall_s: float = 0.0
    slots: int = 0
    best: HdwdrlAgent | None = None  # the agent at its best greedy evaluation
    best_episode: int = 0
    teacher: str = "none"  # the planner that taught it (Config.teacher "auto" resolved)


def _eval_key(e: dict[str, float]) -> tuple[float, float]:
    """Order greedy evaluations: more successes first, then a shorter mean T."""
    t = e["completion_slot"]
    return (e["success_rate"], -t if math.isfinite(t) else -math.inf)


def greedy_evaluation(agent: HdwdrlAgent, mission: Mission, episodes: int, seed: int) -> dict[str, float]:
    """Greedy (epsilon = 0) batched episodes on seeds the training never sees."""
    m = run_episodes(mission, LearnedPlanner(agent, mission), episodes, seed).means()
    del m["collisions"]
    return m


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def _episodes(learner: Learner, n: int, k: int = 0):
    """(k, row, whole) for the episodes k+1..n, in the order they finish; ``whole``: the last
    row of a slot, where the learner is between slots and a snapshot is exact."""
    while k < n:
        rows = learner.step()
        for j, row in enumerate(rows):
            k += 1
            yield k, row, j == len(rows) - 1 or k == n
            if k == n:
                return


#: A run folder's snapshot of its training (``planner train --resume``): the learner whole (networks,
#: optimisers, replay, environments mid-episode, random generators) and the loop's records, written
#: between slots at most every SNAPSHOT_EVERY episodes (and at each greedy evaluation).
SNAPSHOT = "resume.pt"
SNAPSHOT_EVERY = 50


def _save_snapshot(path: Path, state: dict) -> None:
    """Written whole or not at all (checkpoint.atomic_write): a kill while writing leaves the previous one."""
    from policies.learner.checkpoint import atomic_write

    blob = io.BytesIO()
    torch.save(state, blob)
    atomic_write(path, blob.getvalue())


def _load_snapshot(path: Path, cfg: Config) -> dict:
    """This run's snapshot (a file the run wrote itself: it is unpickled whole), refused when it
    belongs to other settings than ``cfg``."""
    try:
        state = torch.load(path, weights_only=False, map_location="cpu")
    except Exception as exc:  # truncated, or not ours: torch raises many kinds
        raise ValueError(f"{path}: not a usable training snapshot ({str(exc).splitlines()[0][:120]})") from None
    if state.get("config") != dataclasses.asdict(cfg):
        raise ValueError(f"{path}: a snapshot of a run with other settings than these")
    return state


def train(
    mission: Mission,
    cfg: Config,
    out_dir: Path | None = None,
    progress: bool = True,
    on_episode: Callable[[int, dict[str, float]], None] | None = None,
    resume: bool = False,
) -> TrainResult:
    """Train one method for ``cfg.episodes`` episodes; write CSV, TensorBoard and checkpoints.

    With ``out_dir``, a snapshot (:data:`SNAPSHOT`) is kept there; ``resume`` goes on from it
    where it was taken, exactly: the resumed run's episodes, evaluations and weights are those
    of a run never interrupted (tests/test_training.py). Without a snapshot it starts afresh.
    """
    from tqdm import tqdm

    snap_path = out_dir / SNAPSHOT if out_dir is not None else None
    snap = _load_snapshot(snap_path, cfg) if resume and snap_path is not None and snap_path.exists() else None
    torch.set_num_threads(1)  # small networks: threads cost more than they give, and break bit-reproducibility
    best_eval: dict[str, float] = {}
    fields: list[str] | None = None
    k0 = 0
    if snap is None:
        seed_everything(cfg.seed)
        t0 = time.perf_counter()  # the teacher's episodes and pre-training count as training time
        learner = Learner(mission, cfg)
        learner.pretrain(progress)
        result = TrainResult(agent=learner.agent, teacher=learner.teacher_name)
    else:
        learner, result, best_eval, fields, k0 = (
            snap[key] for key in ("learner", "result", "best_eval", "fields", "k")
        )
        random.setstate(snap["rng"][0])
        np.random.set_state(snap["rng"][1])
        torch.set_rng_state(snap["rng"][2])
        t0 = time.perf_counter() - snap["wall_s"]
    writer = csv_file = csv_writer = None
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        from torch.utils.tensorboard import SummaryWriter

        # purge_step: a resumed run's TensorBoard drops what the interrupted one wrote after the snapshot
        writer = SummaryWriter(str(out_dir / "tb"), purge_step=k0 + 1 if snap is not None else None)
        csv_file = open(out_dir / "episodes.csv", "w", newline="")  # noqa: SIM115 - closed below
        if fields is not None:  # the snapshot's rows again, none of the interrupted run's later ones
            csv_writer = csv.DictWriter(csv_file, fieldnames=fields, restval="")
            csv_writer.writeheader()
            csv_writer.writerows(result.episodes)
            csv_file.flush()
        (out_dir / "config.json").write_text(json.dumps(dataclasses.asdict(cfg), indent=2))
    if snap is None and learner.teacher is not None and cfg.eval_every:
        # The pre-trained policy is a candidate too: training must improve on what it learnt.
        best_eval = greedy_evaluation(learner.agent, mission, cfg.eval_episodes, cfg.eval_seed)
        result.evaluations.append({"episode": 0, **best_eval})
        result.best, result.best_episode = copy.deepcopy(learner.agent), 0
    bar = tqdm(total=cfg.episodes, initial=k0, desc=cfg.method, unit="ep", disable=not progress)
    last_snap, due = k0, False
    try:
        for k, finished, whole in _episodes(learner, cfg.episodes, k0):
            bar.update(1)
            row = {"episode": k, **finished}
            if cfg.eval_every and (k % cfg.eval_every == 0 or k == cfg.episodes):
                ev = greedy_evaluation(learner.agent, mission, cfg.eval_episodes, cfg.eval_seed)
                result.evaluations.append({"episode": k, **ev})
                if result.best is None or _eval_key(ev) > _eval_key(best_eval):
                    best_eval = ev
                    result.best = copy.deepcopy(learner.agent)
                    result.best_episode = k
                row.update({f"eval_{key}": v for key, v in ev.items()})
            row["wall_s"] = time.perf_counter() - t0
            result.episodes.append(row)
            if csv_file is not None:
                if csv_writer is None:
                    keys = list(row) + [
                        f"eval_{k2}" for k2 in ("success_rate", "coverage", "communication", "completion_slot")
                    ]
                    csv_writer = csv.DictWriter(csv_file, fieldnames=list(dict.fromkeys(keys)), restval="")
                    csv_writer.writeheader()
                csv_writer.writerow(row)
                csv_file.flush()
            if writer is not None:
                for key, v in row.items():
                    if key != "episode" and isinstance(v, int | float) and math.isfinite(v):
                        writer.add_scalar(key, v, k)
            bar.set_postfix(
                C=f"{row['coverage']:.2f}",
                R=f"{row['communication']:.2f}",
                T=row["completion_slot"],
                eps=f"{row['epsilon']:.2f}",
            )
            # due at an evaluation or every SNAPSHOT_EVERY episodes, taken at the next slot's end
            due = due or bool(cfg.eval_every and k % cfg.eval_every == 0) or k - last_snap >= SNAPSHOT_EVERY
            if snap_path is not None and whole and due and k < cfg.episodes:
                _save_snapshot(snap_path, {
                    "config": dataclasses.asdict(cfg), "learner": learner, "result": result, "best_eval": best_eval,
                    "fields": csv_writer.fieldnames if csv_writer is not None else None, "k": k,
                    "wall_s": time.perf_counter() - t0,
                    "rng": (random.getstate(), np.random.get_state(), torch.get_rng_state()),
                })  # fmt: skip
                last_snap, due = k, False
            if on_episode is not None:
                on_episode(k, row)
    finally:
        bar.close()
        if writer is not None:
            writer.close()
        if csv_file is not None:
            csv_file.close()
    result.wall_s = time.perf_counter() - t0
    result.slots = learner.slots
    return result


def train_to_folder(mission: Mission, cfg: Config, out: Path, progress: bool = False, resume: bool = False) -> dict:
    """:func:`train`, then ``policy.pt`` (the last agent) and ``best.pt`` (the best evaluated one)
    in ``out``; returns the run's summary (what ``planner train`` prints, kept as ``run.json``).

    ``resume``: a run that finished already is not trained again (its summary is returned), an
    interrupted one goes on from its snapshot, one without a snapshot starts afresh."""
    from policies.learner import checkpoint

    done = out / "run.json"
    if resume and done.exists() and checkpoint.paths(out / "policy.pt")[0].exists():
        summary = json.loads(done.read_text())
        if summary.get("config") == json.loads(json.dumps(dataclasses.asdict(cfg), default=float)):
            return summary["run"]
    res = train(mission, cfg, out_dir=out, progress=progress, resume=resume)
    meta = {"trained_episodes": cfg.episodes, "seed": cfg.seed, "teacher": res.teacher}
    pt = checkpoint.save(out / "policy.pt", res.agent, mission, meta)
    best = None
    if res.best is not None:
        best = checkpoint.save(out / "best.pt", res.best, mission, {**meta, "selected_at_episode": res.best_episode})
    run = {
        "mission": mission.mission.name, "method": cfg.method, "episodes": cfg.episodes, "seed": cfg.seed,
        "slots": res.slots, "wall_s": res.wall_s, "checkpoint": str(pt), "teacher": res.teacher,
        "best": str(best) if best else None, "best_episode": res.best_episode,
        "last_evaluation": res.evaluations[-1] if res.evaluations else None, "last_episode": res.episodes[-1],
    }  # fmt: skip
    done.write_text(json.dumps({"config": dataclasses.asdict(cfg), "run": run}, default=float))
    (out / SNAPSHOT).unlink(missing_ok=True)  # finished: the checkpoints are the run now
    return run
