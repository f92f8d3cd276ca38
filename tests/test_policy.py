"""The numpy policy that evaluate and serve fly: the torch agent's decisions without torch."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch
from conftest import MISSIONS, ROOT

from policies import checkpoint
from policies.errors import CheckpointError
from policies.hdwdrl import Config, HdwdrlAgent
from policies.methods import METHODS
from policies.observation import global_context, local_state_dim, local_states
from policies.policy import LearnedPlanner, NumpyPolicy
from sim_bridge.world import World


def _pair(mission, method: str, share: bool = False, seed: int = 0) -> tuple[HdwdrlAgent, NumpyPolicy]:
    torch.manual_seed(seed)
    cfg = Config.from_mission(mission, method, share_parameters=share)
    agent = HdwdrlAgent(cfg, mission.uav.count, local_state_dim(mission)).eval()
    with torch.no_grad():  # a trained-looking episode state, not the default
        agent.episode_state.copy_(torch.tensor([0.7, 0.9, 0.4, 0.6]))
    state = {k: v.numpy() for k, v in agent.state_dict().items()}
    return agent, NumpyPolicy(cfg, mission.uav.count, local_state_dim(mission), state)


@pytest.mark.parametrize(("method", "share"), [(m, False) for m in METHODS] + [("hdwdrl", True)])
def test_forward_passes_match_torch(paper, method: str, share: bool) -> None:
    agent, policy = _pair(paper, method, share)
    w = World(paper, 5, seed=1)
    rng = np.random.default_rng(1)
    for _ in range(8):
        w.step(rng.integers(0, 4, (5, paper.uav.count)))
    x = local_states(w.state, paper)
    wt = rng.dirichlet([1, 1], (5, paper.uav.count))
    np.testing.assert_allclose(policy.q_values(x, wt), agent.q_values(x, wt), rtol=1e-5, atol=1e-6)
    assert policy.episode_alpha(policy.episode_state) == pytest.approx(agent.episode_alpha(policy.episode_state))
    if agent.step_net is not None:
        g = global_context(w.state.coverage, w.state.comm_ratio, 0.3)
        np.testing.assert_allclose(policy.step_weights(x, g), agent.step_weights(x, g), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("method", ["hdwdrl", "dynamic"])
def test_rollouts_take_the_same_moves(small, method: str) -> None:
    """Flown by either implementation, the same policy makes the same moves slot after slot."""
    agent, policy = _pair(small, method, seed=3)
    a, b = LearnedPlanner(agent, small), LearnedPlanner(policy, small)
    wa, wb = World(small, 16, seed=5), World(small, 16, seed=5)
    a.reset(wa)
    b.reset(wb)
    while not wa.done.all():
        xa, xb = a.act(wa), b.act(wb)
        np.testing.assert_array_equal(xa, xb)
        wa.step(xa)
        wb.step(xb)


def test_checkpoint_round_trip_without_torch(small, tmp_path) -> None:
    agent, _ = _pair(small, "hdwdrl")
    pt = checkpoint.save(tmp_path / "p.pt", agent, small, {"note": "x"})
    assert pt.with_suffix(".npz").exists()
    policy, info = checkpoint.load_policy(pt, small)
    assert info["note"] == "x" and isinstance(policy, NumpyPolicy)
    x = local_states(World(small, 2, seed=0).state, small)
    wt = np.full((2, small.uav.count, 2), 0.5)
    np.testing.assert_allclose(policy.q_values(x, wt), agent.q_values(x, wt), rtol=1e-5, atol=1e-6)
    # a flipped byte in the arrays is refused in one line, like one in the .pt
    npz = pt.with_suffix(".npz")
    data = bytearray(npz.read_bytes())
    data[len(data) // 2] ^= 0xFF
    npz.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=r"p\.npz: weights do not match p\.json"):
        checkpoint.load_policy(pt, small)


def test_evaluating_a_learned_policy_never_imports_torch() -> None:
    """`planner evaluate --method hdwdrl` flies the numpy policy: torch is never imported."""
    code = (
        "import sys; from planner.cli import main; "
        f"rc = main(['evaluate', '--mission', '{MISSIONS / 'paper-default.toml'}', '--method', 'hdwdrl', "
        "'--episodes', '4', '--json']); "
        "assert rc == 0; assert 'torch' not in sys.modules, 'torch was imported'"
    )
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    assert '"method": "hdwdrl"' in p.stdout
