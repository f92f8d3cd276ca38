"""The numpy policy that evaluate and serve fly: the torch agent's decisions without torch."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import numpy as np
import pytest
import torch
from conftest import MISSIONS, ROOT, variant

from policies.learner import checkpoint
from policies.learner import policy as policy_module
from policies.learner.config import Config
from policies.learner.errors import CheckpointError
from policies.learner.methods import METHODS
from policies.learner.networks import HdwdrlAgent
from policies.learner.observation import global_context, layout, local_state_dim, local_states
from policies.learner.policy import FleetLayer, LearnedPlanner, NumpyPolicy
from sim_bridge.world.model import World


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


def _fleet_pair(monkeypatch, mission, method: str, seed: int = 0) -> tuple[NumpyPolicy, NumpyPolicy]:
    """The same weights as a dense policy and as one whose first layers are FleetLayers (the
    threshold lowered so that a small fleet gets them too)."""
    torch.manual_seed(seed)
    cfg = Config.from_mission(mission, method)
    agent = HdwdrlAgent(cfg, mission.uav.count, local_state_dim(mission)).eval()
    state = {k: v.numpy() for k, v in agent.state_dict().items()}
    dense = NumpyPolicy(cfg, mission.uav.count, local_state_dim(mission), state)
    monkeypatch.setattr(policy_module, "FLEET_LAYER_FROM", 0)
    fleet = NumpyPolicy(cfg, mission.uav.count, local_state_dim(mission), state)
    assert dense._fleet_q is None and isinstance(fleet._fleet_q, FleetLayer)
    return dense, fleet


@pytest.mark.parametrize("kernel", ["numba", "numpy"])
@pytest.mark.parametrize("envs", [1, 6])
@pytest.mark.parametrize("method", ["hdwdrl", "dynamic"])
def test_fleet_layer_equals_the_dense_layer(monkeypatch, method: str, envs: int, kernel: str) -> None:
    """A large fleet's policy computes its first layers from the fleet's shared entries: the same
    Q-values and step weights as the dense layers, to float32 rounding, on real local states
    (GU lists partly empty) and on fully occupied ones, with and without the compiled kernel."""
    m = variant("paper-default", uav={"count": 12}, users={"count": 120})
    dense, fleet = _fleet_pair(monkeypatch, m, method)
    if kernel == "numpy":
        fleet._fleet_q._k = None
        if fleet._fleet_step is not None:
            fleet._fleet_step._k = None
    elif fleet._fleet_q._k is None:
        pytest.skip("numba (the 'fast' extra) is not installed")
    w = World(m, envs, seed=2)
    rng = np.random.default_rng(3)
    for _ in range(10):
        w.step(rng.integers(0, 4, (envs, m.uav.count)))
    x = local_states(w.state, m)
    assert 0 < (x != 0).mean() < 0.5  # padding is there to skip
    # every GU list full: 120 users, 10 each on 12 UAVs (nothing to skip)
    assoc = np.broadcast_to(np.arange(m.users.count) % m.uav.count, w.state.assoc.shape).copy()
    full = local_states(dataclasses.replace(w.state, assoc=assoc), m)
    assert (full[..., layout(m).other_users].reshape(envs, m.uav.count, -1, 4)[..., 0] == 1).all()
    wt = rng.dirichlet([1, 1], (envs, m.uav.count))
    g = global_context(w.state.coverage, w.state.comm_ratio, 0.3)
    for xs in (x, full):
        np.testing.assert_allclose(fleet.q_values(xs, wt), dense.q_values(xs, wt), rtol=1e-5, atol=1e-6)
        if dense.has_step_net:
            np.testing.assert_allclose(fleet.step_weights(xs, g), dense.step_weights(xs, g), rtol=1e-5, atol=1e-6)


def test_fleet_layer_flies_the_same_moves(monkeypatch) -> None:
    """Flown through FleetLayers, the policy makes the dense policy's moves slot after slot."""
    m = variant("paper-default", uav={"count": 12}, users={"count": 120})
    dense, fleet = _fleet_pair(monkeypatch, m, "hdwdrl", seed=4)
    a, b = LearnedPlanner(dense, m), LearnedPlanner(fleet, m)
    wa, wb = World(m, 1, seed=6), World(m, 1, seed=6)
    a.reset(wa)
    b.reset(wb)
    for _ in range(40):
        xa, xb = a.act(wa), b.act(wb)
        np.testing.assert_array_equal(xa, xb)
        wa.step(xa)
        wb.step(xb)
