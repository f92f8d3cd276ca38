"""The size-free HDWDRL networks (issue 25): one set of weights shared by every UAV of any mission.

They read :class:`policies.learner.general_obs.GeneralObs`. An encoder turns one UAV's view into
a fixed-size vector: two small convolutional stacks (the egocentric window, the resampled
grid), a permutation-invariant pooling over the other UAVs and over the users (a shared
per-element MLP, then the masked mean and the masked maximum: Deep Sets), and the scalars with
the anchor planner's move for this UAV (one-hot; zeros without an anchor), so that the Q-values
say what a move is worth against the move the anchor would fly (general_policy). On it
sit HDWDRL's multi-head Q (one head per task, as ``policies.learner.networks.MultiHeadQ``: the
coverage and the communication value of each of the four moves) and the step-level weighting
network (its temperature-scaled softmax over the two tasks). The episode-level actor-critic
reads only the fleet's progress and stays as it is.

Sizes do not depend on the mission: the same module flies 2 UAVs on 6x6 cells and 100 on
20x20. Masked rows (padding, this UAV's own row, users no longer taking part) never change the
output; nor does the order of the UAVs or of the users.
"""

from __future__ import annotations

import torch
from torch import nn

from policies.learner.general_obs import EPISODE_FEATURES, GLOBAL_CHANNELS, GLOBAL_G, LOCAL_CHANNELS, LOCAL_K, SCALARS
from sim_bridge.world.model import N_ACTIONS

SET_FEATURES = 4  # others: dx, dy, departed, is-self; users: dx, dy, data left, present


def _conv(channels: int, size: int, out: int) -> nn.Sequential:
    """Two 3x3 convolutions (the second with stride 2), flattened, to ``out`` features."""
    half = (size + 1) // 2
    return nn.Sequential(
        nn.Conv2d(channels, 16, 3, padding=1), nn.ReLU(), nn.Conv2d(16, 32, 3, stride=2, padding=1), nn.ReLU(),
        nn.Flatten(), nn.Linear(32 * half * half, out), nn.ReLU(),
    )  # fmt: skip


class SetPool(nn.Module):
    """Deep Sets: a shared MLP per element, then the masked mean and max (``2 * width`` out)."""

    def __init__(self, width: int = 32) -> None:
        super().__init__()
        self.phi = nn.Sequential(nn.Linear(SET_FEATURES, width), nn.ReLU(), nn.Linear(width, width), nn.ReLU())

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        h = self.phi(x)  # (..., n, width)
        m = mask.unsqueeze(-1).to(h.dtype)
        count = m.sum(dim=-2).clamp(min=1.0)
        mean = (h * m).sum(dim=-2) / count
        top = torch.where(mask.unsqueeze(-1), h, torch.full_like(h, -1e9)).amax(dim=-2)
        top = torch.where(mask.any(dim=-1, keepdim=True), top, torch.zeros_like(top))  # an empty set: zeros
        return torch.cat([mean, top], dim=-1)


class GeneralEncoder(nn.Module):
    """One UAV's observation -> ``hidden`` features (module docstring)."""

    def __init__(self, hidden: int = 128, width: int = 32) -> None:
        super().__init__()
        self.local = _conv(len(LOCAL_CHANNELS), LOCAL_K, 64)
        self.glob = _conv(len(GLOBAL_CHANNELS), GLOBAL_G, 64)
        self.others = SetPool(width)
        self.users = SetPool(width)
        self.scalars = nn.Sequential(nn.Linear(len(SCALARS) + N_ACTIONS, 32), nn.ReLU())
        self.trunk = nn.Sequential(nn.Linear(64 + 64 + 4 * width + 32, hidden), nn.ReLU())

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """``obs``: the GeneralObs arrays as tensors, any leading shape (envs, UAVs), and
        ``anchor`` (..., 4): the anchor planner's move, one-hot (zeros when there is none)."""
        lead = obs["scalars"].shape[:-1]
        flat = lambda a: a.reshape(-1, *a.shape[len(lead) :])  # noqa: E731
        parts = [
            self.local(flat(obs["local"])),
            self.glob(flat(obs["global"])),
            self.others(flat(obs["others"]), flat(obs["others_mask"])),
            self.users(flat(obs["users"]), flat(obs["users_mask"])),
            self.scalars(torch.cat([flat(obs["scalars"]), flat(obs["anchor"])], dim=-1)),
        ]
        return self.trunk(torch.cat(parts, dim=-1)).reshape(*lead, -1)


class GeneralAgentNets(nn.Module):
    """HDWDRL's per-UAV decision networks on the shared encoder: Q values per task and move
    (..., 2, 4) and the step weights over the two tasks (..., 2), softmax at temperature ``tau``."""

    def __init__(self, hidden: int = 128, tau: float = 0.5) -> None:
        super().__init__()
        self.encoder = GeneralEncoder(hidden)
        head = lambda out: nn.Sequential(nn.Linear(hidden, hidden // 2), nn.ReLU(), nn.Linear(hidden // 2, out))  # noqa: E731
        self.q_heads = nn.ModuleList([head(N_ACTIONS) for _ in range(2)])
        self.weight_net = head(2)
        self.hidden, self.tau = hidden, tau

    def forward(self, obs: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        return self.heads(self.encoder(obs))

    def heads(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The Q heads and the step weights on encoded features ``h`` (..., hidden): what a
        fine-tune trains on a frozen encoder (policies/experiments/general.py ``fine_tune``)."""
        q = torch.stack([head(h) for head in self.q_heads], dim=-2)
        w = torch.softmax(self.weight_net(h) / self.tau, dim=-1)
        return q, w


def episode_actor(hidden: int = 32) -> nn.Sequential:
    """The episode-level actor: the mission's parameters
    (:data:`policies.learner.general_obs.EPISODE_FEATURES`) to the logit of alpha_k."""
    return nn.Sequential(nn.Linear(len(EPISODE_FEATURES), hidden), nn.ReLU(), nn.Linear(hidden, 1))


def anchor_one_hot(moves, lead: tuple[int, ...]) -> torch.Tensor:
    """(lead..., 4) float32: the anchor's moves one-hot, or zeros for ``moves`` None."""
    out = torch.zeros(*lead, N_ACTIONS)
    if moves is not None:
        out.scatter_(-1, torch.as_tensor(moves, dtype=torch.int64).reshape(*lead, 1), 1.0)
    return out


def as_tensors(obs, anchor=None) -> dict[str, torch.Tensor]:
    """A GeneralObs as the dict of tensors the networks read; ``anchor`` (B, M) the anchor
    planner's moves (None: no anchor)."""
    return {
        "anchor": anchor_one_hot(anchor, obs.scalars.shape[:-1]),
        "local": torch.from_numpy(obs.local), "global": torch.from_numpy(obs.global_),
        "scalars": torch.from_numpy(obs.scalars), "others": torch.from_numpy(obs.others),
        "others_mask": torch.from_numpy(obs.others_mask), "users": torch.from_numpy(obs.users),
        "users_mask": torch.from_numpy(obs.users_mask),
    }  # fmt: skip
