"""Every hyper-parameter of one training run, in one dataclass (CleanRL style).

Torch-free, so that a checkpoint's configuration can be read, and a trained policy flown,
without importing torch (policies/learner/policy.py).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from policies.learner.methods import METHODS, MISSION_PLANNERS
from policies.planners.reference import PLANNERS
from sim_bridge.world.mission import Mission


@dataclass
class Config:
    """All hyper-parameters of one training run (the mission's [training] plus the method)."""

    method: str
    seed: int
    episodes: int
    gamma: float
    softmax_tau: float
    ema_alpha: float
    lr_actor_critic: float
    lr_step_weight: float
    lr_dqn: float
    replay_size: int
    target_update_steps: int
    batch_size: int
    hidden: int
    epsilon_start: float
    epsilon_end: float
    epsilon_decay_slots: int
    delta_0: float
    delta_beta: float
    delta_min: float
    delta_max: float
    lambda_reward: float
    lambda_deficit: float
    lambda_episode: float
    static_weight_cov: float
    # Open choices (docs/PAPER.md), not in the mission because they are not the paper's.
    # Increment rewards x H*W: a new cell is worth 1, so is 1/HW of the data. The literal "ratio"
    # rewards (C(t), R(t) in [0, 1] every slot) are left unscaled: x H*W they make Q ~ 1000.
    reward_scale: float = 100.0
    learning_starts: int = 256  # transitions per UAV before the first update
    alpha_noise: float = 0.1  # exploration of the episode-level actor
    ac_updates: int = 20  # actor-critic gradient steps after each episode
    ac_hidden: int = 32  # width of the episode-level actor's and critic's hidden layers
    alpha_bounds: tuple[float, float] = (0.01, 0.99)  # exploration keeps alpha_k inside these
    huber_delta: float = 1.0
    grad_clip: float = 10.0
    share_parameters: bool = False  # one decision module for all UAVs (not the paper's)
    n_envs: int = 8  # environments stepped together by the learner (1: the paper's loop)
    updates_per_step: int = 1  # DQN updates after each (batched) slot
    # "termination": episodes run to the paper's termination (default: better at the paper's 300
    # episodes, which then hold more slots to learn from); "completion": they end at T, and
    # the slot that completes both thresholds pays each head what is left of its task, split
    # over the UAVs (docs/PAPER.md), so that finishing sooner is always worth more.
    train_until: str = "termination"
    # "own": each UAV is paid for what it captured and delivered (the paper's per-agent credit);
    # "team": every UAV is paid the fleet's gain, so a UAV that lets another take a cell loses nothing.
    reward_credit: str = "own"
    n_step: int = 1  # n-step returns; above 1, an episode's transitions enter the replay when it ends
    # Learning from a teacher (DQfD, Hester et al. 2018; docs/PAPER.md): episodes flown by a
    # reference planner fill a second, permanent replay; the Q-networks are pre-trained on it
    # and every later update adds teacher samples with a large-margin loss that keeps the
    # teacher's move the greedy one where the TD targets do not show a better one.
    # "auto": the best reference planner of the mission (success, then mean T, on teacher_seed);
    # "none": no teacher (the paper's learner); a planner name (policies/planners/reference.py); or
    # "lookahead", the mission's shipped policy (else the lawnmower) improved by rollouts in the
    # world model (policies/learner/lookahead.py): one step of approximate policy iteration.
    teacher: str = "none"
    teacher_episodes: int = 256  # teacher episodes in the permanent replay (at most replay_size rows)
    teacher_pretrain_updates: int = 2000  # updates on teacher samples alone, before the first slot
    teacher_batch: int = 16  # teacher samples added to every online update's batch
    teacher_margin: float = 0.8  # l(a_E, a): the margin, in reward units (a new cell is worth 1)
    teacher_weight: float = 1.0  # lambda_E of the large-margin loss
    teacher_seed: int = 2_000_003  # never a training, evaluation or test seed
    eval_every: int = 10  # greedy evaluation period (episodes); 0 disables
    eval_episodes: int = 10
    eval_seed: int = 1_000_003  # never a training seed

    @classmethod
    def from_mission(cls, mission: Mission, method: str, seed: int = 0, **overrides: Any) -> Config:
        if method not in METHODS:
            raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
        t = mission.training
        base = {f.name: getattr(t, f.name) for f in dataclasses.fields(cls) if hasattr(t, f.name)}
        scale = float(mission.area.rows * mission.area.cols) if mission.task.reward == "increment" else 1.0
        base.update(method=method, seed=seed, reward_scale=scale)
        base.update(overrides)
        cfg = cls(**base)
        for name in ("lr_actor_critic", "lr_step_weight", "lr_dqn", "batch_size", "episodes", "n_envs"):
            if not getattr(cfg, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(cfg, name)}")
        if cfg.reward_credit not in ("own", "team"):
            raise ValueError(f"reward_credit must be 'own' or 'team', got {cfg.reward_credit!r}")
        if cfg.teacher != "none":
            if cfg.teacher != "auto" and cfg.teacher not in PLANNERS and cfg.teacher not in MISSION_PLANNERS:
                names = ", ".join([*PLANNERS, *MISSION_PLANNERS])
                raise ValueError(f"unknown teacher {cfg.teacher!r}; choose auto, none or one of {names}")
            if cfg.n_step != 1:
                raise ValueError("a teacher needs n_step = 1 (its samples are one-step transitions)")
            if not cfg.teacher_episodes > 0:
                raise ValueError(f"teacher_episodes must be positive, got {cfg.teacher_episodes}")
        return cfg

    # which parts the method has
    @property
    def uses_eac(self) -> bool:
        return self.method in ("hdwdrl", "hdwdrl-no-sws")

    @property
    def uses_step_net(self) -> bool:
        return self.method in ("hdwdrl", "hdwdrl-no-eac")

    @property
    def conditions_on_weight(self) -> bool:
        return self.method == "dynamic"


#: Run identity, set by the commands themselves (compare's and a sweep's seeds, methods and
#: lengths): never a variant's or a grid's setting.
RUN_FIELDS = frozenset({"method", "seed", "episodes", "eval_every"})


def setting_types() -> dict[str, type]:
    """The Config fields a variant (``planner compare``) or a sweep's grid may set, with their
    types: every scalar field (from the annotations; tuples excluded) but the run's identity.
    One table for both, so they accept the same settings."""
    kinds = {"int": int, "float": float, "str": str, "bool": bool}
    return {
        f.name: kinds[str(f.type)]
        for f in dataclasses.fields(Config)
        if str(f.type) in kinds and f.name not in RUN_FIELDS
    }


def parse_setting(kind: type, text: str) -> Any:
    """A setting's value from text (``key=value`` in a variant); ValueError if it is not one."""
    if kind is bool:
        low = text.strip().lower()
        if low not in ("true", "false"):
            raise ValueError(text)
        return low == "true"
    return kind(text.strip())
