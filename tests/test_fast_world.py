"""The compiled world (sim_bridge/world/_kernels.py) against the numpy reference, bit for bit.

The numba kernels exist only for speed; they may never change an episode. Every test here
steps a numba World and a numpy World from one seed with the same actions and asserts that
everything either exposes is *identical* (``np.array_equal``, no tolerance): positions,
captures, queues, gains, associations, energies, rewards, completion slots.
"""

from __future__ import annotations

import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import ROOT, variant
from hypothesis import given, settings
from hypothesis import strategies as st

from policies.learner.observation import guidance
from sim_bridge.world import model as world_module
from sim_bridge.world.mission import Mission, load_mission
from sim_bridge.world.model import HOLD, World, _load_kernels, associate, associate_fleet, kernel_for

pytest.importorskip("sim_bridge.world._kernels", reason="numba (the 'fast' extra) is not installed")

STATE = ("cell", "departed", "energy_j", "captured", "gu_pos", "gu_data", "assoc", "gain", "t")
RESULT = ("reward", "done", "new_cells", "uploaded_bits", "hovered")
WORLD = ("gu_speed", "gu_heading", "done", "completion_slot", "at_completion", "task_slot", "collisions", "hovers")


def _same(a: World, b: World, where: str) -> None:
    for f in STATE:
        assert np.array_equal(getattr(a.state, f), getattr(b.state, f)), f"{where}: state.{f}"
    for f in WORLD:
        assert np.array_equal(getattr(a, f), getattr(b, f), equal_nan=True), f"{where}: {f}"
    assert a.rng.bit_generator.state == b.rng.bit_generator.state, f"{where}: random stream"


def _run(mission: Mission, envs: int, slots: int, seed: int, hold: bool = False) -> dict[str, int]:
    """Step both worlds ``slots`` times (resetting finished envs); returns what was exercised."""
    ref = World(mission, envs, seed=seed, kernel="numpy")
    fast = World(mission, envs, seed=seed, kernel="numba")
    assert (ref.kernel, fast.kernel) == ("numpy", "numba")
    rng = np.random.default_rng(seed + 1)
    seen = {"served": 0, "completed": 0, "resets": 0, "partial": 0}
    for t in range(slots):
        if hold:  # the PettingZoo env's path: the priority rule with HOLD, then advance
            act = rng.integers(0, HOLD + 1, (envs, mission.uav.count))
            fly = ref.active & ~ref.done[:, None]
            out = []
            for w in (ref, fast):
                new, moved = w._resolve(act, fly)
                out.append(w.advance(new, moved & (act != HOLD)))
        else:
            act = rng.integers(0, 4, (envs, mission.uav.count))
            out = [ref.step(act), fast.step(act)]
        for f in RESULT:
            assert np.array_equal(getattr(out[0], f), getattr(out[1], f)), f"slot {t}: {f}"
        _same(ref, fast, f"slot {t}")
        seen["served"] += int((ref.state.assoc >= 0).sum())
        seen["partial"] += int(ref.done.any() and not ref.done.all())
        if ref.done.any():
            seen["completed"] += int((ref.completion_slot >= 0).sum())
            seen["resets"] += 1
            d = ref.done.copy()
            ref.reset(envs=d)
            fast.reset(envs=d)
    return seen


@pytest.mark.parametrize("name", ["paper-default", "paper-fleet-band", "clustered", "small", "large"])
@pytest.mark.parametrize("envs", [1, 16])
def test_shipped_missions_step_identically(name: str, envs: int) -> None:
    seen = _run(load_mission(f"missions/{name}.toml"), envs, 120 if name != "large" else 60, seed=7)
    assert seen["served"] > 0  # the channel and association were exercised


def test_both_random_draws_compiled_step_identically() -> None:
    """48 environments: the mobility noise (2 B N = 4,800 float64) is drawn compiled too, not
    only the fading (28,800 float32), the draws of every batched training slot."""
    assert _load_kernels().MIN_COMPILED_DRAWS <= 2 * 48 * 50
    seen = _run(load_mission("missions/paper-default.toml"), 48, 100, seed=3)
    assert seen["resets"] > 0  # draws of reset() interleaved with the compiled ones


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_compiled_normals_are_numpys_value_for_value(dtype) -> None:
    """fill_normal gives Generator.standard_normal's values and leaves the same generator
    state: from fresh seeds and from a state holding a buffered 32-bit half (after an odd
    number of float32 uniforms), over enough values that the ziggurat's rare paths run many
    times (the tail, the only source of |z| > r, ~2.6e-4 of values; the wedges ~1.5 %)."""
    k = _load_kernels()
    for seed in range(3):
        for odd in (0, 3):
            ref, fast = np.random.default_rng(seed), np.random.default_rng(seed)
            ref.random(odd, dtype=np.float32)
            fast.random(odd, dtype=np.float32)
            for n in (1, 5, 4096, 400_000):
                want = ref.standard_normal(n, dtype=dtype)
                got = np.empty(n, dtype)
                k.fill_normal(fast, got, min_size=0)
                assert np.array_equal(want.view(np.uint8), got.view(np.uint8)), (seed, odd, n)
                assert fast.bit_generator.state == ref.bit_generator.state, (seed, odd, n)
            assert (np.abs(want) > 3.6541528853610088).sum() > 20  # the tail ran
    # another bit generator: numpy's own draw
    mt_ref, mt = np.random.Generator(np.random.MT19937(1)), np.random.Generator(np.random.MT19937(1))
    got = np.empty(5000, dtype)
    k.fill_normal(mt, got)
    assert np.array_equal(got, mt_ref.standard_normal(5000, dtype=dtype))


def test_oversubscribed_deferred_acceptance_identical() -> None:
    """Two sub-channels per UAV and 200 users: several proposal rounds per slot."""
    m = variant(users={"count": 200}, channel={"subchannels": 2}, task={"termination": "thresholds"})
    seen = _run(m, 8, 150, seed=3)
    assert seen["served"] > 0 and seen["completed"] > 0 and seen["partial"] > 0


def test_fleet_scope_clusters_ratio_reward_identical() -> None:
    m = variant(
        users={"count": 120, "layout": "clusters", "clusters": 4, "cluster_spread_m": 80.0,
               "cluster_min_distance_m": 300.0},
        channel={"subchannel_scope": "fleet", "subchannels": 7},
        task={"reward": "ratio", "termination": "thresholds"},
    )  # fmt: skip
    seen = _run(m, 8, 150, seed=11)
    assert seen["served"] > 0 and seen["completed"] > 0


def test_fast_users_reflect_identically() -> None:
    """Users fast enough to leave the area every slot: the reflection branch and its heading wrap."""
    m = variant(users={"mean_speed_mps": 30.0, "speed_std_mps": 10.0})
    _run(m, 4, 40, seed=5)
    # the branch ran: a reflected user's displacement is shorter than the distance it walked
    ref = World(m, 4, seed=5, kernel="numpy")
    before = ref.state.gu_pos.copy()
    ref.step(np.zeros((4, m.uav.count), int))
    walked = np.maximum(ref.gu_speed, 0.0) * m.slot.total_s
    assert (np.linalg.norm(ref.state.gu_pos - before, axis=-1) < walked - 1e-6).any()


def test_hold_path_of_the_env_identical() -> None:
    _run(load_mission("missions/paper-default.toml"), 4, 80, seed=2, hold=True)


def test_simulator_advance_identical() -> None:
    """``advance`` as the MAVLink simulator calls it: its own cells, ``flying`` and no capture."""
    m = load_mission("missions/paper-default.toml")
    ref, fast = World(m, 1, seed=4, kernel="numpy"), World(m, 1, seed=4, kernel="numba")
    rng = np.random.default_rng(0)
    for t in range(60):
        new = np.clip(ref.state.cell + rng.integers(-1, 2, ref.state.cell.shape), 0, m.area.rows - 1)
        moved = (new != ref.state.cell).any(-1)
        flying = rng.random((1, m.uav.count)) < 0.8
        out = [w.advance(new.copy(), moved.copy(), flying=flying, capture=False) for w in (ref, fast)]
        for f in RESULT:
            assert np.array_equal(getattr(out[0], f), getattr(out[1], f)), f"slot {t}: {f}"
        _same(ref, fast, f"slot {t}")


def test_bad_actions_are_refused_without_a_change() -> None:
    m = load_mission("missions/paper-default.toml")
    w = World(m, 2, seed=0, kernel="numba")
    before = w.state.cell.copy()
    with pytest.raises(ValueError):
        w.step(np.full((2, m.uav.count), 4))
    assert np.array_equal(w.state.cell, before) and w.state.t.tolist() == [0, 0]


def test_kernel_association_matches_reference_functions() -> None:
    """The kernel's matching on random gains equals :func:`associate` / :func:`associate_fleet`."""
    from sim_bridge.world import _kernels

    rng = np.random.default_rng(0)
    for trial in range(200):
        b, m, n, cap = 3, int(rng.integers(1, 6)), int(rng.integers(1, 40)), int(rng.integers(1, 5))
        gain = rng.random((b, m, n)).round(2)  # rounded: ties in gains and in rank
        eligible = rng.random((b, m, n)) < 0.6
        for fleet, ref_fn in ((False, associate), (True, associate_fleet)):
            want = ref_fn(gain, eligible, cap)
            for k in range(b):
                score = np.where(eligible[k], gain[k], -1.0)
                got = np.full(n, -1, np.int64)
                buf = (np.empty(n, np.int64), np.empty(n), np.empty(n, np.int64), np.empty(n))
                if fleet:
                    _kernels._match_fleet(score, cap, buf[0], buf[1], buf[3], got)
                else:
                    _kernels._match_per_uav(score, cap, *buf, got)
                assert np.array_equal(got, want[k]), (trial, fleet, k)


def test_hand_computed_gain_and_upload() -> None:
    """One UAV straight above one user, no fading spread (K huge): |h|^2 = beta = alpha / h^2."""
    m = variant(uav={"count": 1}, users={"count": 1, "mean_speed_mps": 0.0, "speed_std_mps": 0.0},
                channel={"rician_k": 1e12})  # fmt: skip
    w = World(m, 1, seed=0, kernel="numba")
    w.step(np.array([[0]]))  # north: airborne over cell (1, 0)
    cx, cy = 0.5 * m.area.cell_m, 1.5 * m.area.cell_m
    w.state.gu_pos[0, 0] = (cx, cy)
    w.gu_speed[:] = 0.0
    d0 = w.state.gu_data[0, 0]
    w.step(np.array([[2]]))  # east to (1, 1): 100 m away horizontally
    ch = m.channel
    beta = ch.ref_gain / (m.uav.altitude_m**2 + m.area.cell_m**2)
    assert w.state.assoc[0, 0] == 0
    assert w.state.gain[0, 0] == pytest.approx(beta, rel=1e-5)
    rate = ch.bandwidth_hz / ch.subchannels * np.log2(1 + w.state.gain[0, 0] * ch.tx_power_w / ch.noise_w)
    assert d0 - w.state.gu_data[0, 0] == pytest.approx(rate * m.slot.comm_s, rel=1e-12)


#: Grid shapes and fleets the observation kernels are checked on: 1 x 1 up to 12 x 12, 1-9 UAVs.
_GRIDS_AND_FLEETS = {"h": st.integers(1, 12), "w": st.integers(1, 12), "envs": st.integers(1, 3),
                     "uavs": st.integers(1, 9)}  # fmt: skip


@settings(max_examples=300, deadline=None)
@given(
    **_GRIDS_AND_FLEETS,
    seed=st.integers(0, 2**32 - 1),
    captured_share=st.floats(0.0, 1.0),
)
def test_guidance_kernel_identical(h: int, w: int, envs: int, uavs: int, seed: int, captured_share: float) -> None:
    """The observation's guidance features (distance to the nearest uncaptured cell per move,
    uncaptured cells and territory per half-plane) from the compiled kernel equal numpy's, on
    any grid shape, capture map and fleet placement (shared cells, edges, all or nothing captured)."""
    rng = np.random.default_rng(seed)
    state = SimpleNamespace(
        cell=np.stack([rng.integers(0, h, (envs, uavs)), rng.integers(0, w, (envs, uavs))], axis=-1),
        captured=rng.random((envs, h, w)) < captured_share,
        gu_pos=rng.random((envs, 5, 2)) * 100.0 * np.array([w, h]),
        gu_data=rng.random((envs, 5)),
        present=None,
        data0_total=5.0,
    )
    mission = SimpleNamespace(area=SimpleNamespace(cell_m=100.0))
    assert _load_kernels() is not None
    fast, ref = guidance(state, mission), guidance(state, mission, kernel="numpy")
    assert np.array_equal(fast, ref), np.argwhere(fast != ref)[:5]


@settings(max_examples=300, deadline=None)
@given(
    **_GRIDS_AND_FLEETS,
    users=st.integers(1, 40),
    slots=st.integers(1, 6),
    seed=st.integers(0, 2**32 - 1),
    with_present=st.booleans(),
    off_grid=st.booleans(),
    buffer=st.sampled_from([1, 7, 1 << 18]),
    dtype=st.sampled_from([np.float64, np.float32]),
)
def test_local_state_kernel_identical(
    h: int, w: int, envs: int, uavs: int, users: int, slots: int, seed: int, with_present: bool, off_grid: bool,
    buffer: int, dtype: type,
) -> None:  # fmt: skip
    """The whole local state x_t (positions, GU lists ranked by id with more users than
    sub-channels, the others' parts, the 3x3 window, the guidance features with users who left)
    from the compiled kernels equals numpy's bit for bit: what the policy sees in flight and in
    training does not depend on whether numba is installed. A UAV one cell off the grid (a
    service's stale report) takes the numpy path and gives numpy's answer, as does a state held
    in float32 (whose arithmetic numpy rounds in float32); the data terms come in buffers of any
    size (``_TERMS_BUFFER``) with the same sums."""
    from policies.learner import observation

    rng = np.random.default_rng(seed)
    cell = np.stack([rng.integers(0, h, (envs, uavs)), rng.integers(0, w, (envs, uavs))], axis=-1)
    if off_grid:
        cell[0, 0] = (-1, w - 1)
    present = rng.random((envs, users)) < 0.7 if with_present else None
    assoc = rng.integers(-1, uavs, (envs, users))
    state = SimpleNamespace(
        cell=cell,
        captured=rng.random((envs, h, w)) < rng.random(),
        gu_pos=(rng.random((envs, users, 2)) * 100.0 * np.array([w, h])).astype(dtype),
        gu_data=(rng.random((envs, users)) * 3e6).astype(dtype),
        assoc=assoc if present is None else np.where(present, assoc, -1),
        present=present,
        data0_total=4e6 * users,
    )
    mission = SimpleNamespace(
        area=SimpleNamespace(cell_m=100.0, width_m=100.0 * w, height_m=100.0 * h),
        uav=SimpleNamespace(count=uavs),
        channel=SimpleNamespace(subchannels=slots),
    )
    assert _load_kernels() is not None
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(observation, "_TERMS_BUFFER", buffer)
        fast = observation.local_states(state, mission, kernel="numba")
    ref = observation.local_states(state, mission, kernel="numpy")
    assert np.array_equal(fast.view(np.uint32), ref.view(np.uint32)), np.argwhere(fast != ref)[:5]


def test_local_state_kernel_refuses_a_buffer_too_short_for_its_layout() -> None:
    """The compiled observation writes without bounds checks, so it checks the buffer first: one
    value short of the layout (2 UAVs, 1 sub-channel: 2 + 4 + 2 + 4 + 9 = 21) and it writes
    nothing and says so; the exact size is taken."""
    k = _load_kernels()
    args = (np.zeros((1, 2, 2), np.int64), np.full((1, 3), -1, np.int64), np.zeros((1, 3, 2)), np.zeros((1, 3)),
            np.zeros((1, 2, 2), bool), 200.0, 200.0, 100.0, 1.0, 1)  # fmt: skip
    short = np.full((1, 2, 20), 7.0, np.float32)
    assert not k.local_obs(*args, short)
    assert (short == 7.0).all()
    assert k.local_obs(*args, np.zeros((1, 2, 21), np.float32))


def test_guidance_kernel_runs_on_the_world_states() -> None:
    """The same on real episodes of paper-default, so the policy's input is unchanged."""
    m = load_mission("missions/paper-default.toml")
    world = World(m, 4, seed=11)
    rng = np.random.default_rng(12)
    while not world.done.all():
        assert np.array_equal(guidance(world.state, m), guidance(world.state, m, kernel="numpy"))
        world.step(rng.integers(0, 4, (4, m.uav.count)))


def test_short_runs_do_not_load_the_kernels(monkeypatch) -> None:
    """An evaluation too small to earn back numba's loading (~0.6 s) runs in numpy unless the
    process has loaded the kernels already; a large one, or any once they are loaded, compiled."""
    paper, large = load_mission("missions/paper-default.toml"), load_mission("missions/large.toml")
    monkeypatch.setattr(world_module, "_KERNELS_WARM", False)
    assert kernel_for(paper, 100) == "numpy"
    assert kernel_for(large, 100) is None  # 960,000 UAV-user pairs a slot
    monkeypatch.setattr(world_module, "_KERNELS_WARM", True)
    assert kernel_for(paper, 100) is None


def test_a_paper_evaluation_never_imports_numba() -> None:
    """What a user sees: `planner evaluate` of 100 paper-default episodes starts no compiler."""
    code = (
        "import sys; from sim_bridge.world.mission import load_mission;"
        "from policies.planners.rollout import run_episodes;"
        "from policies.planners.reference import LawnmowerPlanner; m = load_mission('missions/paper-default.toml');"
        "r = run_episodes(m, LawnmowerPlanner(), 100, 2026); assert 'numba' not in sys.modules;"
        "print(r.completion_slot.mean())"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert float(out.stdout) == pytest.approx(17.03)  # docs/RESULTS.md, seed 2026
