"""MAPPO on the mission with TorchRL: a baseline from a well-kept MARL library, for comparison with HDWDRL.

    pip install '.[marl]'
    python examples/torchrl_ppo.py --mission small --frames 100000 --seed 0

What it shows is the wiring, not a tuned learner: ``policies.learner.env.parallel_env`` goes through
TorchRL's own ``PettingZooWrapper`` (action masks from ``infos[agent]["action_mask"]``, the
global ``state()`` for the critic), one policy network shared by all UAVs samples masked
categorical moves, and a centralised critic on ``state()`` (MAPPO) is trained with
``ClipPPOLoss`` and GAE. The vector reward [coverage, communication] is scalarised with fixed
weights (``reward_weights``, 0.5/0.5 by default): TorchRL's PPO wants one reward per agent.
At the end the greedy policy flies the held-out episodes of ``planner evaluate --seed
eval_seed`` (same world, same episodes, same sequential collision-free decision) and the
script prints the success rate and the mean completion slot T over successes.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, SamplerWithoutReplacement, TensorDictReplayBuffer
from torchrl.envs import PettingZooWrapper
from torchrl.modules import MaskedCategorical, ProbabilisticActor
from torchrl.objectives import ClipPPOLoss, ValueEstimators
from tqdm import tqdm

from policies.learner.env import CoverageCommEnv, parallel_env
from policies.learner.observation import local_states
from policies.planners.protocol import Planner, PlanningView
from policies.planners.rollout import run_episodes


@dataclass
class Config:
    """Every hyper-parameter in one place (CleanRL style); the command line sets the first four."""

    mission: str = "small"  # a shipped mission's name or a mission file
    frames: int = 100_000  # environment steps (slots) to train on, all UAVs act in each
    seed: int = 0
    out: str | None = None  # write the result (and the config) here as JSON
    frames_per_batch: int = 2_000
    epochs: int = 4  # PPO passes over each batch
    minibatch: int = 500
    lr: float = 3e-4
    gamma: float = 0.99
    lmbda: float = 0.95
    clip: float = 0.2
    entropy_coef: float = 0.01
    max_grad_norm: float = 1.0
    hidden: int = 128
    reward_weights: tuple[float, float] = (0.5, 0.5)  # [coverage, communication] -> one reward
    eval_episodes: int = 100
    eval_seed: int = 12_345  # held out: training episodes are drawn from `seed`


class ScalarRewardEnv(CoverageCommEnv):
    """The environment with a fixed-weight scalar reward, and only the mask in infos.

    TorchRL's wrapper sizes the reward per agent as one number and builds its info spec from
    the reset infos, so the 2-D reward is weighted here and the extra infos (C, R, T at the
    end) are dropped rather than appearing mid-episode under keys the spec lacks.
    """

    def __init__(self, *args: Any, weights: tuple[float, float], **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.weights = np.asarray(weights, np.float32)

    @staticmethod
    def _masks_only(infos: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
        return {a: {"action_mask": i["action_mask"]} for a, i in infos.items()}

    def reset(self, seed: int | None = None, options: dict | None = None):
        obs, infos = super().reset(seed=seed, options=options)
        return obs, self._masks_only(infos)

    def step(self, actions: dict[str, int]):
        obs, rew, term, trunc, infos = super().step(actions)
        rew = {a: float(r @ self.weights) for a, r in rew.items()}
        return obs, rew, term, trunc, self._masks_only(infos)


def make_env(cfg: Config) -> PettingZooWrapper:
    """The TorchRL view of the mission: one group "agents" holding every UAV."""
    base = parallel_env(cfg.mission)
    env = ScalarRewardEnv(base.mission, seed=cfg.seed, weights=cfg.reward_weights)
    return PettingZooWrapper(env, group_map={"agents": list(env.possible_agents)}, use_mask=True, return_state=True)


def mlp(n_in: int, n_out: int, hidden: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(n_in, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(), nn.Linear(hidden, n_out)
    )


class CentralCritic(nn.Module):
    """V(state) once per slot, copied to every agent (PPO's loss wants one value per agent)."""

    def __init__(self, state_dim: int, n_agents: int, hidden: int) -> None:
        super().__init__()
        self.net, self.n_agents = mlp(state_dim, 1, hidden), n_agents

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        v = self.net(state)  # (..., 1)
        return v.unsqueeze(-2).expand(*v.shape[:-1], self.n_agents, 1)


class TorchRLPlanner(Planner):
    """The trained policy as a project planner, so ``run_episodes`` flies the exact episodes of
    ``planner evaluate``: greedy over the legal moves, decided in priority order (collision-free)."""

    name = "torchrl-mappo"

    def __init__(self, actor_net: nn.Module, mission: Any) -> None:
        self.net, self.mission = actor_net, mission

    @torch.no_grad()
    def act(self, view: PlanningView) -> np.ndarray:
        logits = self.net(torch.as_tensor(local_states(view.state, self.mission), dtype=torch.float32))[..., :4]

        def choose(m: int, mask: np.ndarray) -> np.ndarray:
            masked = logits[:, m].masked_fill(~torch.as_tensor(mask), -torch.inf)
            return masked.argmax(-1).numpy()  # all-masked rows pick 0: not flown, the UAV holds

        return view.decide(choose)


def train(cfg: Config) -> dict[str, Any]:
    """Train MAPPO for ``cfg.frames`` slots, then evaluate the greedy policy; returns the numbers."""
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(1)  # tiny networks: a second intra-op thread only adds contention (10x slower here)
    np.random.seed(cfg.seed)
    env = make_env(cfg)
    n_agents = len(env.group_map["agents"])
    obs_dim = env.observation_spec["agents", "observation"].shape[-1]
    n_act = env.full_action_spec["agents", "action"].space.n
    state_dim = env.observation_spec["state"].shape[-1]

    actor_net = mlp(obs_dim, n_act, cfg.hidden)  # one network, shared by every UAV
    actor = ProbabilisticActor(
        TensorDictModule(actor_net, in_keys=[("agents", "observation")], out_keys=[("agents", "logits")]),
        in_keys={"logits": ("agents", "logits"), "mask": ("agents", "action_mask")},
        out_keys=[("agents", "action")],
        distribution_class=MaskedCategorical,
        return_log_prob=True,
        log_prob_key=("agents", "sample_log_prob"),
    )
    critic = TensorDictModule(
        CentralCritic(state_dim, n_agents, cfg.hidden), in_keys=["state"], out_keys=[("agents", "state_value")]
    )
    # The advantage is standardised per agent (its dimension, -2 of (batch, agent, 1), kept out of
    # the statistics): one agent's scale does not set another's.
    loss = ClipPPOLoss(actor, critic, clip_epsilon=cfg.clip, entropy_coeff=cfg.entropy_coef, normalize_advantage=True,
                       normalize_advantage_exclude_dims=(-2,))  # fmt: skip
    loss.set_keys(
        reward=("agents", "reward"),
        action=("agents", "action"),
        sample_log_prob=("agents", "sample_log_prob"),
        value=("agents", "state_value"),
        done=("agents", "done"),
        terminated=("agents", "terminated"),
    )
    loss.make_value_estimator(ValueEstimators.GAE, gamma=cfg.gamma, lmbda=cfg.lmbda)
    optim = torch.optim.Adam(loss.parameters(), cfg.lr)

    collector = Collector(env, actor, frames_per_batch=cfg.frames_per_batch, total_frames=cfg.frames)
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(cfg.frames_per_batch), sampler=SamplerWithoutReplacement(), batch_size=cfg.minibatch
    )
    start, returns = time.perf_counter(), []
    initial = nn.utils.parameters_to_vector(actor_net.parameters()).detach().clone()
    with tqdm(total=cfg.frames, desc="mappo", unit="slot") as bar:
        for batch in collector:
            with torch.no_grad():
                loss.value_estimator(
                    batch, params=loss.critic_network_params, target_params=loss.target_critic_network_params
                )
            buffer.extend(batch.reshape(-1))
            for _ in range(cfg.epochs * (cfg.frames_per_batch // cfg.minibatch)):
                parts = loss(buffer.sample())
                total = parts["loss_objective"] + parts["loss_critic"] + parts["loss_entropy"]
                optim.zero_grad()
                total.backward()
                nn.utils.clip_grad_norm_(loss.parameters(), cfg.max_grad_norm)
                optim.step()
            collector.update_policy_weights_()
            returns.append(float(batch.get(("next", "agents", "reward")).sum(-2).mean()))
            bar.update(batch.numel())
            bar.set_postfix(reward_per_slot=f"{returns[-1]:.4f}")
    collector.shutdown()
    train_s = time.perf_counter() - start

    actor_net.eval()
    mission = env._env.mission
    res = run_episodes(mission, TorchRLPlanner(actor_net, mission), cfg.eval_episodes, cfg.eval_seed).means()
    # How far PPO moved the shared actor (L2 over its weights): zero would mean the loss never reached it.
    change = float((nn.utils.parameters_to_vector(actor_net.parameters()).detach() - initial).norm())
    out = {"config": dataclasses.asdict(cfg), "train_s": train_s, "reward_per_slot": returns, "policy_change": change}
    out |= res
    print(
        f"{cfg.mission}: {cfg.frames} frames in {train_s:.0f} s; greedy on {cfg.eval_episodes} episodes of seed "
        f"{cfg.eval_seed}: success rate {res['success_rate']:.2f}, mean T {res['completion_slot']:.2f}, "
        f"C(T) {res['coverage']:.3f}, R(T) {res['communication']:.3f}"
    )
    if cfg.out:
        Path(cfg.out).parent.mkdir(parents=True, exist_ok=True)
        Path(cfg.out).write_text(json.dumps(out, indent=2))
    return out


def main(argv: list[str] | None = None) -> None:
    d = Config()
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--mission", default=d.mission, help=f"mission name or file (default {d.mission})")
    p.add_argument("--frames", type=int, default=d.frames, help=f"training slots (default {d.frames})")
    p.add_argument("--seed", type=int, default=d.seed, help=f"training seed (default {d.seed})")
    p.add_argument("--out", default=None, help="write the result as JSON here")
    p.add_argument("--frames-per-batch", type=int, default=d.frames_per_batch, help="slots per PPO batch")
    p.add_argument("--eval-episodes", type=int, default=d.eval_episodes, help="held-out episodes")
    p.add_argument("--eval-seed", type=int, default=d.eval_seed, help="seed of the held-out episodes")
    a = p.parse_args(argv)
    fpb = min(a.frames_per_batch, a.frames)
    train(Config(mission=a.mission, frames=a.frames, seed=a.seed, out=a.out, frames_per_batch=fpb,
                 minibatch=min(d.minibatch, fpb), eval_episodes=a.eval_episodes, eval_seed=a.eval_seed))  # fmt: skip


if __name__ == "__main__":
    try:
        main()
    except KeyboardInterrupt:  # Ctrl-C: one line and the shell's status for it, no traceback
        print("torchrl_ppo: interrupted", file=sys.stderr)
        sys.exit(130)
