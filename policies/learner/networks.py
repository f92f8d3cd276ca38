"""The networks of HDWDRL and the agent they make: one decision module per UAV, batched.

Each UAV has its own multi-head Q-network (one head per task, paper eq. 8-9) and, where the
method has one, its own step-level weighting network; the M modules are one ensemble of
stacked weights (:class:`EnsembleLinear`) so they train in one pass. The episode-level
actor-critic is shared by the fleet. What the learner does with them is
policies/learner/hdwdrl.py; how a trained agent flies without torch is policies/learner/policy.py.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import torch
from torch import nn

from policies.learner.config import Config
from policies.learner.observation import GLOBAL_CONTEXT_DIM
from policies.learner.policy import PolicyMixin
from sim_bridge.world.model import N_ACTIONS


class EnsembleLinear(nn.Module):
    """K independent linear layers applied to K batches at once: (K, n, i) -> (K, n, o)."""

    def __init__(self, k: int, i: int, o: int) -> None:
        super().__init__()
        bound = 1.0 / math.sqrt(i)  # nn.Linear's default initialisation, per member
        self.weight = nn.Parameter(torch.empty(k, i, o).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(k, 1, o).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


def _mlp(k: int, sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in itertools.pairwise(sizes):
        layers += [EnsembleLinear(k, a, b), nn.ReLU()]
    return nn.Sequential(*layers[:-1])  # no activation after the last layer


class MultiHeadQ(nn.Module):
    """Shared backbone, one value head per task: Q(x) -> (K, n, 2 heads, 4 actions)."""

    def __init__(self, k: int, obs_dim: int, hidden: int) -> None:
        super().__init__()
        self.backbone = nn.Sequential(_mlp(k, [obs_dim, hidden, hidden]), nn.ReLU())
        self.heads = nn.ModuleList([_mlp(k, [hidden, hidden // 2, N_ACTIONS]) for _ in range(2)])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.backbone(x)
        return torch.stack([head(h) for head in self.heads], dim=2)


class StepWeightNet(nn.Module):
    """f_xi: two ReLU layers on [x_t, g_t], temperature-scaled softmax -> w_t^st (K, n, 2)."""

    def __init__(self, k: int, in_dim: int, hidden: int, tau: float) -> None:
        super().__init__()
        self.net = _mlp(k, [in_dim, hidden, hidden, 2])
        self.tau = tau

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.softmax(self.net(x) / self.tau, dim=-1)


class EpisodeActor(nn.Module):
    """f_phi: MLP with ReLU hidden layers and a sigmoid output, alpha_k = f_phi(s_k^ep)."""

    def __init__(self, hidden: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(4, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, 1)
        )

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.net(s)).squeeze(-1)


class EpisodeCritic(nn.Module):
    """V_psi(s_k^ep, alpha_k): the value of running an episode with weight alpha_k."""

    def __init__(self, hidden: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(5, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, 1)
        )

    def forward(self, s: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([s, alpha.unsqueeze(-1)], dim=-1)).squeeze(-1)


# =============================================================================== the agent
class HdwdrlAgent(PolicyMixin, nn.Module):
    """Everything a trained policy needs to act: Q ensemble, step-level net, episode actor.

    How weights and Q-values become moves is :class:`~policies.learner.policy.PolicyMixin`, shared
    with the numpy policy that the evaluator and the service fly.
    """

    def __init__(self, cfg: Config, n_agents: int, obs_dim: int) -> None:
        super().__init__()
        self.cfg = cfg
        self.n_agents = n_agents
        self.obs_dim = obs_dim
        k = 1 if cfg.share_parameters else n_agents
        q_in = obs_dim + (2 if cfg.conditions_on_weight else 0)
        self.q = MultiHeadQ(k, q_in, cfg.hidden)
        self.step_net = (
            StepWeightNet(k, obs_dim + GLOBAL_CONTEXT_DIM, cfg.hidden, cfg.softmax_tau) if cfg.uses_step_net else None
        )
        self.actor = EpisodeActor(cfg.ac_hidden) if cfg.uses_eac else None
        self.critic = EpisodeCritic(cfg.ac_hidden) if cfg.uses_eac else None
        # The last episode state of training: a deployed policy starts from it.
        self.register_buffer("episode_state", torch.tensor([0.0, 0.0, 0.5, 0.5]))

    @property
    def has_step_net(self) -> bool:
        return self.step_net is not None

    # -- layout helpers: (B, M, D) numpy <-> (K, B*, D) torch ensemble batches
    def _to_ens(self, x: np.ndarray) -> torch.Tensor:
        t = torch.as_tensor(x, dtype=torch.float32).transpose(0, 1)  # (M, B, D)
        if self.cfg.share_parameters:
            t = t.reshape(1, -1, t.shape[-1])
        return t

    def _from_ens(self, t: torch.Tensor, b: int) -> torch.Tensor:
        if self.cfg.share_parameters:
            t = t.reshape(self.n_agents, b, *t.shape[2:])
        return t.transpose(0, 1)  # (B, M, ...)

    def episode_alpha(self, s_ep: np.ndarray, noise: float = 0.0, rng: np.random.Generator | None = None) -> float:
        """alpha_k from the actor; fixed by the method when it has no episode level."""
        if self.actor is None:
            return self._fixed_alpha()
        with torch.no_grad():
            a = float(self.actor(torch.as_tensor(s_ep, dtype=torch.float32)))
        if noise > 0 and rng is not None:
            a = float(np.clip(a + noise * rng.standard_normal(), *self.cfg.alpha_bounds))
        return a

    def step_weights(self, x: np.ndarray, g: np.ndarray) -> np.ndarray:
        """(B, M, 2) w_t^st from the step-level net for local states x (B, M, D) and g (B, 7)."""
        b = x.shape[0]
        inp = np.concatenate([x, np.broadcast_to(g[:, None, :], (b, self.n_agents, g.shape[-1]))], axis=-1)
        with torch.no_grad():
            return self._from_ens(self.step_net(self._to_ens(inp)), b).numpy().astype(np.float64)

    def q_values(self, x: np.ndarray, w: np.ndarray) -> np.ndarray:
        """(B, M, 2, 4) task-specific Q-values."""
        b = x.shape[0]
        inp = np.concatenate([x, w], axis=-1) if self.cfg.conditions_on_weight else x
        with torch.no_grad():
            return self._from_ens(self.q(self._to_ens(inp)), b).numpy()
