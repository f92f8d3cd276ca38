"""Speed benchmarks (``planner bench env``): numbers for docs/BENCHMARKS.md, not for tests.

Each figure is the median of several timed repeats, since this machine is noisy.
"""

from __future__ import annotations

import statistics
import time
from typing import Any

import numpy as np

from sim_bridge.mission import Mission
from sim_bridge.world import World


def _rate(world: World, actions: np.ndarray, seconds: float) -> float:
    """World slots per second stepping pre-drawn random actions, resetting finished envs."""
    n = 0
    k = len(actions)
    t0 = time.perf_counter()
    while (elapsed := time.perf_counter() - t0) < seconds:
        world.step(actions[n % k])
        n += 1
        if world.done.any():
            world.reset(envs=world.done)
    return n / elapsed


def bench_env(mission: Mission, envs: int = 256, seconds: float = 2.0, repeats: int = 5) -> dict[str, Any]:
    rng = np.random.default_rng(0)
    m = mission.uav.count
    single = World(mission, 1, seed=0)
    batched = World(mission, envs, seed=0)
    a1 = rng.integers(0, 4, (512, 1, m))
    ab = rng.integers(0, 4, (64, envs, m))
    _rate(single, a1, 0.2)  # warm-up
    _rate(batched, ab, 0.2)
    singles = [_rate(single, a1, seconds) for _ in range(repeats)]
    batches = [_rate(batched, ab, seconds) * envs * m for _ in range(repeats)]
    return {
        "mission": mission.mission.name,
        "uavs": m,
        "users": mission.users.count,
        "single_slots_per_s": statistics.median(singles),
        "single_slots_per_s_all": singles,
        "envs": envs,
        "batched_uav_steps_per_s": statistics.median(batches),
        "batched_uav_steps_per_s_all": batches,
    }
