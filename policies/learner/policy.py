"""A trained HDWDRL policy as it acts: fused weights, scalarised Q, priority-ordered choice.

Two implementations share :class:`PolicyMixin`, the part that turns Q-values and step
weights into moves: :class:`~policies.learner.hdwdrl.HdwdrlAgent` (torch, what the learner trains)
and :class:`NumpyPolicy` (numpy, what ``planner evaluate`` and ``planner serve`` fly). The
numpy one exists because a policy this small costs far less to run than torch costs to
import (about 1 s) and to call (tens of microseconds per operator), and a service that
decides every slot should not carry torch's threads; it is built from the same weights and
agrees with the torch forward pass to float32 rounding (tests/test_policy.py).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from policies.learner.config import Config
from policies.learner.observation import GLOBAL_CONTEXT_DIM, ObsLayout, global_context, local_states
from policies.learner.weighting import DynamicWeights, fuse, mixing_coefficient
from policies.planners.protocol import Planner, PlanningView
from sim_bridge.world.mission import Mission
from sim_bridge.world.model import Chooser, _load_kernels

#: From this many UAVs on, the vectorised greedy decision is faster than the loop (measured by
#: ``planner bench scale``, docs/BENCHMARKS.md); below, the loop's few small calls win.
GREEDY_FROM_UAVS = 2

#: From this many first-layer weights (all modules of one network together) on, the first layer
#: runs as a :class:`FleetLayer`: the weights no longer fit in cache and reading them is the
#: decision's cost (100 UAVs: 27 M floats per network, ``planner bench decide``).
FLEET_LAYER_FROM = 4_000_000


class PolicyMixin:
    """Weights and moves from ``q_values``, ``step_weights`` and ``episode_alpha``.

    A subclass provides ``cfg``, ``n_agents``, ``has_step_net`` and those three methods.
    """

    cfg: Config
    n_agents: int
    has_step_net: bool

    def q_values(self, x: np.ndarray, w: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def step_weights(self, x: np.ndarray, g: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def _fixed_alpha(self) -> float:
        """alpha_k of a method without an episode level."""
        return self.cfg.static_weight_cov if self.cfg.method == "static" else 0.5

    def weights(
        self,
        x: np.ndarray,
        coverage: np.ndarray,
        comm: np.ndarray,
        alpha: float | np.ndarray,
        dyn: np.ndarray | None = None,
    ) -> np.ndarray:
        """(B, M, 2) fused weights w_t = [w_cov, w_comm] for every UAV in every environment."""
        b = x.shape[0]
        a = np.asarray(alpha, np.float64).reshape(-1, 1)  # one alpha_k, or one per environment
        w_ep = np.concatenate([a, 1 - a], -1)[:, None, :]  # (1 or B, 1, 2), broadcast over UAVs
        if self.cfg.method == "dynamic":
            return np.broadcast_to(dyn[:, None, :], (b, self.n_agents, 2)).copy()
        if not self.has_step_net:
            return np.broadcast_to(w_ep, (b, self.n_agents, 2)).copy()
        w_st = self.step_weights(x, global_context(coverage, comm, alpha))
        return fuse(w_ep, w_st, mixing_coefficient(self.cfg, coverage, comm)[:, None])

    def decide(
        self,
        decide_fn: Callable[[Chooser], np.ndarray],
        x: np.ndarray,
        w: np.ndarray,
        epsilon: float = 0.0,
        rng: np.random.Generator | None = None,
        decide_greedy: Callable[[np.ndarray], np.ndarray] | None = None,
    ) -> np.ndarray:
        """Priority-ordered epsilon-greedy choice on the scalarised Q = <w_t, Q_heads>.

        ``decide_fn(choose)`` runs the priority order with masks: ``World.decide`` in training,
        :func:`~policies.planners.actions.decide_sequential` on the service's fleet state. Without
        exploration, ``decide_greedy(scores)`` (the view's vectorised equivalent, same moves)
        is used when given and the fleet is large enough for it to be faster.
        """
        q = self.q_values(x, w)
        scalar = np.einsum("bmh,bmha->bma", w, q)
        if decide_greedy is not None and not (epsilon > 0 and rng is not None) and self.n_agents >= GREEDY_FROM_UAVS:
            return decide_greedy(scalar)

        def choose(m: int, mask: np.ndarray) -> np.ndarray:
            s = np.where(mask, scalar[:, m], -np.inf)
            a = s.argmax(axis=1)
            if epsilon > 0 and rng is not None:
                explore = rng.random(len(a)) < epsilon
                if explore.any():
                    rand = np.where(mask, rng.random(mask.shape), -1.0).argmax(axis=1)
                    a = np.where(explore, rand, a)
            return a

        return decide_fn(choose)


def _relu(x: np.ndarray) -> np.ndarray:
    return np.maximum(x, 0.0, out=x)


def fleet_layout(n_agents: int, obs_dim: int) -> ObsLayout | None:
    """The local-state layout of ``n_agents`` UAVs whose local state has ``obs_dim`` entries
    (the sub-channel count solved from the size), or None if no layout has that size."""
    m = n_agents
    rest = obs_dim - ObsLayout(m, 0).dim
    if m < 2 or rest <= 0 or rest % (4 * m):
        return None
    lay = ObsLayout(m, rest // (4 * m))
    return lay if lay.dim == obs_dim else None


class FleetLayer:
    """The first layer of one module per UAV, computed from what the fleet's UAVs share.

    Most of UAV m's local state is the fleet's own positions and GU lists in another order
    (its own first, the others after), so ``x_m @ W_m`` equals ``f @ W'_m`` where ``f`` holds
    every UAV's position and GU rows once, in fleet order, and ``W'_m`` is ``W_m`` with its
    rows permuted to match (built once here). The fleet vector is the same for every module, so
    the M products become one, and its zero entries (the padding of the GU lists: most of it
    in a large fleet) select rows of ``W'`` that need not be read at all. Only the 3x3 window,
    the guidance features and per-UAV extras stay a per-module product.

    Exact in real arithmetic; in float32 the sums run in another order than the dense layer's,
    so the outputs differ in the last bits (tests/test_policy.py bounds them).
    """

    def __init__(self, w: np.ndarray, b: np.ndarray, lay: ObsLayout, shared_extra: int = 0) -> None:
        """``w`` (M, i, o), ``b`` (M, 1, o) of a first layer whose input is the local state,
        then ``shared_extra`` columns equal for every UAV (the global context g), then any
        per-UAV extras (the weights w_t of ``dynamic``)."""
        m, i, o = w.shape
        self.m, self.o, self.b = m, o, b
        blk = lay.slots * 4
        # rank[k, j]: UAV j's place among UAV k's others (-1 for j == k)
        j, k = np.meshgrid(np.arange(m), np.arange(m))
        rank = np.where(j < k, j, j - 1)
        own = j == k
        pos = np.where(
            own[..., None], lay.own_pos.start + np.arange(2), lay.other_pos.start + 2 * rank[..., None] + np.arange(2)
        )
        users = np.where(own[..., None], lay.own_users.start + np.arange(blk),
                         lay.other_users.start + blk * rank[..., None] + np.arange(blk))  # fmt: skip
        shared = np.broadcast_to(lay.dim + np.arange(shared_extra), (m, shared_extra))
        # (M, F): fleet order is every position and the shared extras (never zero: one dense
        # product), then every GU row (mostly padding: only the rows of present entries are read)
        cols = np.concatenate([pos.reshape(m, -1), shared, users.reshape(m, -1)], axis=1)
        self.dense_rows = 2 * m + shared_extra
        self.w_fleet = np.ascontiguousarray(w[np.arange(m)[:, None], cols].transpose(1, 0, 2).reshape(-1, m * o))
        local = np.r_[lay.capture.start : lay.dim, lay.dim + shared_extra : i]
        self.w_local = np.ascontiguousarray(w[:, local])  # (M, L, o)
        self.lay = lay
        self._k = _load_kernels()
        if self._k is not None:  # load it now, not in the first decision
            self._k.rows_gemv(np.zeros((1, 1), np.float32), np.zeros(1, np.int64), self.w_fleet[:1, :1].copy(),
                              np.zeros((1, 1), np.float32))  # fmt: skip

    def __call__(self, x: np.ndarray, shared: np.ndarray | None = None, own: np.ndarray | None = None) -> np.ndarray:
        """(M, B, o) pre-activations for local states ``x`` (B, M, D), the shared extras (B, e)
        and the per-UAV extras (B, M, e'), in the ensemble layout of :class:`NumpyPolicy`."""
        b = x.shape[0]
        lay = self.lay
        parts = [x[:, :, lay.own_pos].reshape(b, -1)]
        if shared is not None:
            parts.append(shared.astype(np.float32, copy=False))
        users = x[:, :, lay.own_users].reshape(b, -1)  # (B, M S 4), fleet order
        nz = np.flatnonzero((users != 0).any(axis=0))
        d = self.dense_rows
        if self._k is not None and b <= 4:  # one pass over the selected rows, none copied
            vals = np.concatenate([*parts, users[:, nz]], axis=1)
            out = np.zeros((b, self.m * self.o), np.float32)
            self._k.rows_gemv(vals, np.concatenate([np.arange(d), d + nz]), self.w_fleet, out)
        else:
            out = np.concatenate(parts, axis=1) @ self.w_fleet[:d]  # (B, M o)
            # read only the rows of W' that a non-zero entry selects, unless that is most of them
            if len(nz) < 0.7 * users.shape[1]:
                out += users[:, nz] @ self.w_fleet[d + nz]
            else:
                out += users @ self.w_fleet[d:]
        loc = x[:, :, lay.capture.start :]
        if own is not None:
            loc = np.concatenate([loc, own.astype(np.float32, copy=False)], axis=-1)
        loc = np.ascontiguousarray(loc.transpose(1, 0, 2), np.float32)  # (M, B, L)
        return np.matmul(loc, self.w_local) + out.reshape(b, self.m, self.o).transpose(1, 0, 2) + self.b


class NumpyPolicy(PolicyMixin):
    """The greedy policy of a trained agent in numpy, built from its state dict.

    Layers follow the torch modules of policies/learner/hdwdrl.py: an ensemble layer is
    ``x (K, n, i) @ W (K, i, o) + b (K, 1, o)``; the Q backbone has two ReLU layers, each head
    a ReLU layer and a linear one; the step-level net two ReLU layers, a linear one and a
    softmax at temperature tau; the episode actor a plain MLP with a sigmoid.
    """

    def __init__(self, cfg: Config, n_agents: int, obs_dim: int, state: dict[str, np.ndarray]) -> None:
        self.cfg, self.n_agents, self.obs_dim = cfg, n_agents, obs_dim
        f32 = {k: np.ascontiguousarray(v, np.float32) for k, v in state.items()}
        self._backbone = [(f32[f"q.backbone.0.{i}.weight"], f32[f"q.backbone.0.{i}.bias"]) for i in (0, 2)]
        self._heads = [
            [(f32[f"q.heads.{h}.{i}.weight"], f32[f"q.heads.{h}.{i}.bias"]) for i in (0, 2)] for h in range(2)
        ]
        self.has_step_net = "step_net.net.0.weight" in f32
        self._step = [(f32[f"step_net.net.{i}.weight"], f32[f"step_net.net.{i}.bias"]) for i in (0, 2, 4)] if (
            self.has_step_net
        ) else []  # fmt: skip
        self._actor = [(f32[f"actor.net.{i}.weight"], f32[f"actor.net.{i}.bias"]) for i in (0, 2, 4)] if (
            "actor.net.0.weight" in f32
        ) else []  # fmt: skip
        self.episode_state = np.asarray(state["episode_state"], np.float32)
        # A large fleet's first layers run as FleetLayers; their dense weights are then dropped
        # (they live on, rows permuted, in the FleetLayer).
        self._fleet_q = self._fleet_step = None
        lay = None if cfg.share_parameters else fleet_layout(n_agents, obs_dim)
        if lay is not None and self._backbone[0][0].size >= FLEET_LAYER_FROM:
            self._fleet_q = FleetLayer(*self._backbone[0], lay)
            self._backbone[0] = None
            if self._step:
                self._fleet_step = FleetLayer(*self._step[0], lay, shared_extra=GLOBAL_CONTEXT_DIM)
                self._step[0] = None

    # -- (B, M, D) <-> (K, n, D) ensemble batches, as HdwdrlAgent._to_ens / _from_ens
    def _to_ens(self, x: np.ndarray) -> np.ndarray:
        t = np.ascontiguousarray(np.asarray(x, np.float32).transpose(1, 0, 2))
        return t.reshape(1, -1, t.shape[-1]) if self.cfg.share_parameters else t

    def _from_ens(self, t: np.ndarray, b: int) -> np.ndarray:
        if self.cfg.share_parameters:
            t = t.reshape(self.n_agents, b, *t.shape[2:])
        return t.swapaxes(0, 1)

    @staticmethod
    def _layer(x: np.ndarray, wb: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        return np.matmul(x, wb[0]) + wb[1]

    def q_values(self, x: np.ndarray, w: np.ndarray) -> np.ndarray:
        """(B, M, 2, 4) task-specific Q-values."""
        b = x.shape[0]
        if self._fleet_q is not None:
            h = _relu(self._fleet_q(x, own=w if self.cfg.conditions_on_weight else None))
        else:
            inp = np.concatenate([x, w], axis=-1) if self.cfg.conditions_on_weight else x
            h = _relu(self._layer(self._to_ens(inp), self._backbone[0]))
        for wb in self._backbone[1:]:
            h = _relu(self._layer(h, wb))
        heads = [self._layer(_relu(self._layer(h, first)), last) for first, last in self._heads]
        return self._from_ens(np.stack(heads, axis=2), b)

    def step_weights(self, x: np.ndarray, g: np.ndarray) -> np.ndarray:
        """(B, M, 2) w_t^st from the step-level net for local states x (B, M, D) and g (B, 7)."""
        b = x.shape[0]
        if self._fleet_step is not None:
            h = _relu(self._fleet_step(x, shared=g))
        else:
            d = x.shape[-1]  # [x_m, g] per UAV, built in the ensemble layout (M, B, D + 7)
            inp = np.empty((self.n_agents, b, d + g.shape[-1]), np.float32)
            inp[..., :d] = x.transpose(1, 0, 2)
            inp[..., d:] = g
            h = _relu(self._layer(inp.reshape(1, -1, inp.shape[-1]) if self.cfg.share_parameters else inp,
                                  self._step[0]))  # fmt: skip
        for wb in self._step[1:-1]:
            h = _relu(self._layer(h, wb))
        z = self._layer(h, self._step[-1]) / np.float32(self.cfg.softmax_tau)
        z = np.exp(z - z.max(axis=-1, keepdims=True))
        return self._from_ens(z / z.sum(axis=-1, keepdims=True), b).astype(np.float64)

    def episode_alpha(self, s_ep: np.ndarray) -> float:
        """alpha_k = f_phi(s_ep); fixed by the method when it has no episode level."""
        if not self._actor:
            return self._fixed_alpha()
        h = np.asarray(s_ep, np.float32)
        for wb in self._actor[:-1]:
            h = np.maximum(h @ wb[0].T + wb[1], 0.0)
        z = float((h @ self._actor[-1][0].T + self._actor[-1][1])[0])
        return float(1.0 / (1.0 + np.exp(-z)))


class LearnedPlanner(Planner):
    """A trained agent as a planner: ``act(view)`` is the greedy policy, batched over B.

    ``agent`` is a :class:`NumpyPolicy` or a torch :class:`~policies.learner.hdwdrl.HdwdrlAgent`. The
    same object flies offline (``view`` a World) and in service (a FleetView), so what the
    policy sees in training is what it sees in flight; ``weights`` keeps the last w_t.
    """

    def __init__(self, agent: PolicyMixin, mission: Mission, name: str | None = None) -> None:
        self.agent = agent
        self.mission = mission
        self.name = name or agent.cfg.method
        self.alpha = agent.episode_alpha(np.asarray(agent.episode_state, np.float32))
        self._dyn = DynamicWeights(1, agent.cfg.ema_alpha)

    def reset(self, view: PlanningView) -> None:
        self._dyn = DynamicWeights(view.B, self.agent.cfg.ema_alpha)

    def act(self, view: PlanningView) -> np.ndarray:
        s = view.state
        x = local_states(s, self.mission)
        # R(t) is in [0, 1] in the world model; the service's estimate from user reports is
        # clipped to the same range so the policy never sees a value it was not trained on.
        cov, comm = s.coverage, np.minimum(np.maximum(s.comm_ratio, 0.0), 1.0)
        dyn = self._dyn.weights(cov, comm) if self.agent.cfg.method == "dynamic" else None
        w = self.agent.weights(x, cov, comm, self.alpha, dyn)
        self.weights = w
        return self.agent.decide(view.decide, x, w, decide_greedy=getattr(view, "decide_greedy", None))
