"""The size-free observation (issue 25): the same shapes for every mission, bounded values, and
the geometry checked by hand (egocentric windows, outside cells, resampling that keeps means)."""

from __future__ import annotations

import numpy as np
from conftest import variant
from hypothesis import given, settings
from hypothesis import strategies as st

from policies.experiments.generator import draw
from policies.learner.general_obs import GLOBAL_G, LOCAL_K, NEAREST_UAVS, NEAREST_USERS, SCALARS, observe, resample
from sim_bridge.world.mission import mission_from_dict
from sim_bridge.world.model import World


def _world(mission, seed: int = 0, slots: int = 3) -> World:
    w = World(mission, 2, seed=seed)
    for _ in range(slots):
        w.step(w.slot_start_masks().argmax(axis=-1))
    return w


def test_every_mission_gets_the_same_shapes_and_bounded_values() -> None:
    """The shipped missions and generated ones (grids 5x5 to 20x20, 2 to 24 UAVs, 10 to 400
    users): the maps and scalars have one shape for all, only the sets of other UAVs and users
    are as long as the mission's; maps and scalars lie in [0, 1], relative positions in [-1, 1]."""
    missions = [variant(n) for n in ("small", "paper-default", "clustered", "large")] + [draw(s) for s in range(4)]
    shapes = set()
    for m in missions:
        o = observe(_world(m).state, m)
        B, M, N = 2, m.uav.count, m.users.count
        shapes.add((o.local.shape[2:], o.global_.shape[2:], o.scalars.shape[2:]))
        assert o.local.shape[:2] == o.global_.shape[:2] == o.scalars.shape[:2] == (B, M)
        assert o.others.shape == (B, M, NEAREST_UAVS, 4) and o.users.shape == (B, M, NEAREST_USERS, 4)
        for a in (o.local, o.global_, o.scalars):
            assert a.dtype == np.float32 and a.min() >= 0.0 and a.max() <= 1.0
        assert np.abs(o.others).max() <= 1.0 and np.abs(o.users).max() <= 1.0
        assert (o.others_mask.sum(-1) == min(M - 1, NEAREST_UAVS)).all()  # every other UAV up to K, never itself
        assert (o.users_mask.sum(-1) <= min(N, NEAREST_USERS)).all()
    assert shapes == {((4, LOCAL_K, LOCAL_K), (4, GLOBAL_G, GLOBAL_G), (len(SCALARS),))}


def test_the_sets_hold_the_nearest_users_with_data_and_the_nearest_other_uavs() -> None:
    """Each UAV's user set is the NEAREST_USERS users nearest to it among those still holding
    data (no farther one taken while a nearer one is left out), its UAV set the nearest others."""
    m = draw(2)
    w = _world(m)
    w.state.gu_data[0, ::3] = 0.0  # a third of the users delivered everything: never in a set
    o = observe(w.state, m)
    span = max(m.area.rows, m.area.cols)
    xy = w.state.cell[0, :, ::-1] + 0.5
    uxy = w.state.gu_pos[0] / m.area.cell_m
    live = w.state.gu_data[0] > 0
    for u in range(m.uav.count):
        d = np.hypot(*(uxy - xy[u]).T)
        picked = np.sort(np.hypot(*o.users[0, u][o.users_mask[0, u], :2].T) * span)
        np.testing.assert_allclose(picked, np.sort(d[live])[: len(picked)], atol=1e-4)
        assert len(picked) == min(live.sum(), NEAREST_USERS)
        od = np.delete(np.hypot(*(xy - xy[u]).T), u)
        got = np.sort(np.hypot(*o.others[0, u][o.others_mask[0, u], :2].T) * span)
        np.testing.assert_allclose(got, np.sort(od)[: len(got)], atol=1e-4)


def _six_by_six():
    d = variant("small").model_dump(mode="json")
    d["area"] |= {"width_m": 600.0, "height_m": 600.0}
    d["uav"]["count"] = 2
    return mission_from_dict(d)


def test_a_uav_in_the_corner_sees_the_outside_south_and_west() -> None:
    """UAV 1 on the south-west corner cell of a 6x6 grid, north up in its 9x9 window: the
    bottom 4 rows and the left 4 columns are outside the grid (and read as captured, no users),
    the rest is inside; the cell north-east of it, captured here, reads 0 in 'uncaptured'."""
    m = _six_by_six()
    w = World(m, 1, seed=0)
    s = w.state
    s.cell[0] = [(0, 0), (3, 3)]
    s.captured[0] = False
    s.captured[0, 1, 1] = True
    o = observe(s, m)
    outside, uncaptured = o.local[0, 0, 1], o.local[0, 0, 0]
    h = LOCAL_K // 2
    want = np.zeros((LOCAL_K, LOCAL_K))
    want[h + 1 :, :] = 1.0  # rows south of row 0 (the window's bottom rows)
    want[:, :h] = 1.0  # columns west of column 0
    assert np.array_equal(outside, want)
    assert uncaptured[h - 1, h + 1] == 0.0 and uncaptured[h, h] == 1.0  # north-east: captured; its own: not
    assert np.array_equal(uncaptured * outside, np.zeros_like(want))  # outside is never "uncaptured"


def test_moving_the_world_and_the_uav_together_moves_nothing_in_its_window() -> None:
    """Egocentric: shift the captured cells, the users and the other UAV by (2, 1) cells together
    with UAV 1 (all far from the edges): UAV 1's local window is the same, its global maps not."""
    d = variant("large").model_dump(mode="json")
    m = mission_from_dict(d)
    w = World(m, 1, seed=3)
    s = w.state
    rng = np.random.default_rng(0)
    s.cell[0] = 10
    s.cell[0, 0] = (6, 6)
    s.cell[0, 1] = (8, 7)
    s.departed[0] = False  # the rest still in the launch queue: on no map
    s.departed[0, :2] = True
    s.captured[0] = rng.random(s.captured[0].shape) < 0.4
    s.captured[0, :2, :] = s.captured[0, -2:, :] = True  # the edges the shift moves in and out
    s.gu_pos[0] = rng.uniform(300, 1500, size=s.gu_pos[0].shape)
    before = observe(s, m)
    h = LOCAL_K // 2
    assert before.local[0, 0, 3, h - 2, h + 1] == 0.25  # UAV 2, two rows north and one east: 1 of 4
    assert before.local[0, 0, 0].sum() > 0 and before.local[0, 0, 2].sum() > 0  # cells and users in view
    s.cell[0, :2] += (2, 1)
    s.captured[0] = np.roll(s.captured[0], (2, 1), axis=(0, 1))
    s.gu_pos[0] += (100.0, 200.0)  # (x east, y north): one column, two rows
    after = observe(s, m)
    assert np.array_equal(before.local[0, 0, [0, 2, 3]], after.local[0, 0, [0, 2, 3]])
    assert not np.array_equal(before.global_[0, 0, 3], after.global_[0, 0, 3])


@settings(max_examples=50, deadline=None)
@given(st.integers(1, 30), st.integers(1, 30), st.integers(0, 2**31 - 1))
def test_resampling_keeps_the_mean_of_any_map(h: int, w: int, seed: int) -> None:
    """Area-weighted blocks: the mean of the G x G map is the mean of the H x W one, for any size
    (a grid smaller than G is spread over the blocks), and a constant map stays constant."""
    x = np.random.default_rng(seed).random((2, h, w))
    assert np.allclose(resample(x).mean(axis=(-2, -1)), x.mean(axis=(-2, -1)))
    assert np.allclose(resample(np.full((h, w), 0.3)), 0.3)


def test_one_network_reads_every_mission_and_ignores_order_and_padding() -> None:
    """The shared networks (`general_net`): one module gives Q values (2 tasks x 4 moves) and
    step weights (summing to 1) for small's 2 UAVs and large's 24 alike; shuffling the users and
    the other UAVs, or writing garbage into masked rows, changes nothing; the weights take under
    5 MB (the issue's budget for the general checkpoint)."""
    import torch

    from policies.learner.general_net import GeneralAgentNets, as_tensors

    torch.manual_seed(0)
    net = GeneralAgentNets().eval()
    assert sum(p.numel() for p in net.parameters()) * 4 < 5e6
    for name in ("small", "large"):
        m = variant(name)
        o = observe(_world(m).state, m)
        with torch.no_grad():
            q, w = net(as_tensors(o))
            assert q.shape == (2, m.uav.count, 2, 4) and w.shape == (2, m.uav.count, 2)
            assert torch.allclose(w.sum(dim=-1), torch.ones(2, m.uav.count))
            t = as_tensors(o)
            perm_u = torch.randperm(t["users"].shape[2])
            perm_o = torch.randperm(t["others"].shape[2])
            t["users"], t["users_mask"] = t["users"][:, :, perm_u], t["users_mask"][:, :, perm_u]
            t["others"], t["others_mask"] = t["others"][:, :, perm_o], t["others_mask"][:, :, perm_o]
            q2, w2 = net(t)
            assert torch.allclose(q, q2, atol=1e-5) and torch.allclose(w, w2, atol=1e-5)
            t = as_tensors(o)
            t["others"] = torch.where(t["others_mask"].unsqueeze(-1), t["others"], torch.full_like(t["others"], 7.0))
            q3, _ = net(t)
            assert torch.allclose(q, q3, atol=1e-5)  # a UAV's own (masked) row never counts
