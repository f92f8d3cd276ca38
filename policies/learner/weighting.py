"""The hierarchical weighting of section III-C in numpy: fusion, the step-level target, and the
state+history rule of the dynamic baseline. Torch-free: the deployed policy runs it too."""

from __future__ import annotations

import numpy as np

from policies.learner.config import Config


def normalize(v: np.ndarray, empty: str = "uniform") -> np.ndarray:
    """L1-normalise the last axis. A zero vector becomes uniform, or stays zero (``empty="zero"``)."""
    s = v.sum(axis=-1, keepdims=True)
    fallback = np.full_like(v, 1.0 / v.shape[-1]) if empty == "uniform" else np.zeros_like(v)
    return np.where(s > 0, v / np.where(s > 0, s, 1.0), fallback)


def mixing_coefficient(cfg: Config, coverage: np.ndarray, comm: np.ndarray) -> np.ndarray:
    """delta_t = clip(delta_0 + beta d_t, delta_min, delta_max), d_t = |(1-C) - (1-R)|."""
    d = np.abs((1 - coverage) - (1 - comm))
    # np.clip's value, without its Python-level wrapper (a third of this function's time)
    return np.minimum(np.maximum(cfg.delta_0 + cfg.delta_beta * d, cfg.delta_min), cfg.delta_max)


def fuse(w_ep: np.ndarray, w_st: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """w_t = Normalize((1 - delta_t) w_k^ep + delta_t w_t^st)."""
    delta = np.asarray(delta)[..., None]
    return normalize((1 - delta) * w_ep + delta * w_st)


def step_target(
    cfg: Config, reward: np.ndarray, coverage: np.ndarray, comm: np.ndarray, w_ep: np.ndarray
) -> np.ndarray:
    """w_t^target = Normalize(l1 G_t + l2 b_t + l3 w_k^ep) for the step-level network.

    G_t = Normalize([max(r_cov, 0), max(r_comm, 0)]) (zero when the step earned nothing, so
    the term then drops out) and b_t = Normalize([1 - C(t), 1 - R(t)]).
    """
    g = normalize(np.maximum(reward, 0.0), empty="zero")
    b = normalize(np.stack([1 - coverage, 1 - comm], axis=-1))
    b = np.broadcast_to(b, g.shape)
    return normalize(cfg.lambda_reward * g + cfg.lambda_deficit * b + cfg.lambda_episode * w_ep)


class DynamicWeights:
    """The [song2024energy]-style baseline: weights from the current state and history.

    w_t = Normalize(b_t + (1 - Gbar_t)): the current deficits b_t = [1-C, 1-R] plus, per
    task, how little it progressed recently (Gbar_t, an EMA over slots of the normalised
    fleet progress [dC, dR]). No learning, no episode-level prior; the Q-network is
    conditioned on w_t (a weight-conditioned vector Q, the closest public form,
    Envelope-style). Vectorised over B environments; the same for every UAV of one.
    """

    def __init__(self, n_envs: int, ema: float) -> None:
        self.ema = ema
        self.g_bar = np.full((n_envs, 2), 0.5)
        self._last = np.zeros((n_envs, 2))
        self._has_last = np.zeros(n_envs, bool)

    def reset(self, envs: np.ndarray | None = None) -> None:
        """Forget the history of ``envs`` (a (B,) bool mask; all when None): a new episode."""
        sel = slice(None) if envs is None else np.asarray(envs, bool)
        self.g_bar[sel] = 0.5
        self._has_last[sel] = False

    def weights(self, coverage: np.ndarray, comm: np.ndarray, fold: bool = True) -> np.ndarray:
        """(B, 2) weights now; also folds the progress since the last call into the history.

        ``fold=False`` is a second look within the same slot (the learner's, after resetting
        some environments): the history is left as it is, and a fresh environment starts its
        record from here.
        """
        coverage, comm = np.asarray(coverage, float), np.asarray(comm, float)
        now = np.stack(np.broadcast_arrays(coverage, comm), -1).reshape(self.g_bar.shape)
        if fold:
            g = normalize((now - self._last).clip(0), empty="zero")
            self.g_bar = np.where(self._has_last[:, None], (1 - self.ema) * self.g_bar + self.ema * g, self.g_bar)
        self._last = now
        self._has_last[:] = True
        b = normalize(np.stack([1 - coverage, 1 - comm], -1))
        return normalize(b + (1 - self.g_bar))
