"""Mission files: the shipped ones load, and a broken one says exactly what is wrong."""

from __future__ import annotations

import math
import tomllib

import pytest
from conftest import MISSIONS, mission_dict

from sim_bridge.world.mission import MissionError, load_mission, mission_from_dict


@pytest.mark.parametrize("name", ["paper-default", "small", "large", "clustered", "paper-fleet-band"])
def test_shipped_missions_load(name: str) -> None:
    m = load_mission(MISSIONS / f"{name}.toml")
    assert m.mission.name == name


def test_paper_default_holds_section_iv_and_table_ii() -> None:
    """The operator's default scenario is the paper's, value for value."""
    m = load_mission(MISSIONS / "paper-default.toml")
    assert (m.uav.count, m.users.count, m.area.rows, m.area.cols) == (6, 50, 10, 10)
    assert (m.uav.speed_mps, m.uav.altitude_m, m.area.cell_m) == (20.0, 50.0, 100.0)
    assert (m.users.mean_speed_mps, m.users.memory) == (0.6, 0.9)
    assert math.isclose(m.users.mean_heading_rad, math.pi / 2)
    assert (m.slot.flight_s, m.slot.decision_s, m.slot.coverage_s, m.slot.comm_s) == (5.0, 0.01, 0.1, 0.75)
    assert (m.uav.propulsion_power_w, m.uav.energy_budget_j) == (497.25, 250e3)
    c = m.channel
    assert (c.bandwidth_hz, c.subchannels, c.qos_threshold, c.tx_power_w) == (16e6, 10, 2e-5, 0.18)
    assert (c.path_loss_exponent, c.rician_k, c.ref_gain, c.noise_w) == (2, 1, 5e-5, 1e-14)
    assert m.users.initial_data_mbit == 100
    assert (m.task.rho_c, m.task.rho_r) == (0.8, 0.98)
    t = m.training
    assert (t.episodes, t.softmax_tau, t.gamma, t.ema_alpha) == (300, 0.5, 0.9, 0.25)
    assert (t.lr_actor_critic, t.lr_step_weight, t.lr_dqn) == (1e-3, 5e-4, 1e-3)
    assert (t.replay_size, t.target_update_steps) == (8000, 5)
    assert (t.delta_0, t.delta_beta, t.delta_min, t.delta_max) == (0.45, 0.20, 0.15, 0.45)
    assert (t.epsilon_start, t.epsilon_end, t.epsilon_decay_slots) == (1.0, 0.0025, 7500)
    assert m.mission.origin.latitude_deg != 0


CLUSTERS = {"users__layout": "clusters", "users__clusters": 3, "users__cluster_spread_m": 50.0}
FAR = {**CLUSTERS, "users__cluster_min_distance_m": 500.0}


def _broken(**edits) -> dict:
    d = mission_dict()
    for dotted, value in edits.items():
        section, key = dotted.split("__")
        if value is KeyError:
            del d[section][key]
        else:
            d[section][key] = value
    return d


@pytest.mark.parametrize(
    ("edits", "expect"),
    [
        ({"uav__colour": "red"}, "uav.colour: unknown key"),
        ({"uav__count": "six"}, "uav.count"),
        ({"uav__propulsion_power_w": -1.0}, "uav.propulsion_power_w"),
        ({"area__cell_m": 0}, "area.cell_m"),
        ({"uav__count": 101}, "exceeds the 100 cells"),
        ({"task__rho_c": 1.2}, "task.rho_c"),
        ({"task__rho_r": -0.1}, "task.rho_r"),
        ({"users__count": KeyError}, "users.count: missing key"),
        ({"uav__initial_cell": [10, 0]}, "outside the 10x10 grid"),
        ({"area__width_m": 1050.0}, "not a whole number of cells"),
        ({"uav__speed_mps": 10.0}, "cannot reach the next cell"),
        ({"uav__camera_fov_deg": [60.0, 90.0]}, "footprint"),
        ({"training__lr_dqn": -1e-3}, "training.lr_dqn"),
        ({"training__delta_min": 0.5}, "delta_min"),
        ({"task__termination": "never"}, "task.termination"),
        ({"users__layout": "rings"}, "users.layout"),
        ({"channel__subchannel_scope": "band"}, "channel.subchannel_scope"),
        ({**FAR, "users__cluster_spread_m": 0.0}, "users.cluster_spread_m"),
        ({**FAR, "users__clusters": 51}, "clusters=51 is more than the 50 users"),
        (CLUSTERS, "exactly one of cluster_centres_m, cluster_min_distance_m"),
        ({**CLUSTERS, "users__cluster_centres_m": [[100, 100], [900, 900]]}, "lists 2 centres, clusters=3"),
        (
            {**CLUSTERS, "users__cluster_centres_m": [[100, 100], [900, 900], [500, 1000.5]]},
            "users.cluster_centres_m[2] = [500.0, 1000.5] is outside the 1000 x 1000 m area",
        ),
        ({**FAR, "users__cluster_min_distance_m": 1400.0}, "users.cluster_min_distance_m=1400 leaves no point"),
        ({**FAR, "users__cluster_min_distance_m": 1330.0}, "leaves 0.0% of the area"),
        ({"users__layout": "clusters", "users__cluster_spread_m": 50.0}, "needs clusters"),
        ({"users__layout": "clusters", "users__clusters": 2}, "needs cluster_spread_m"),
        ({"users__clusters": 3}, "clusters is only used with layout = 'clusters'"),
    ],
)
def test_invalid_values_name_the_key(edits: dict, expect: str) -> None:
    """An operator who mistypes a mission gets one line naming the key, never a traceback."""
    with pytest.raises(MissionError) as err:
        mission_from_dict(_broken(**edits), source="bad.toml")
    msg = str(err.value)
    assert "\n" not in msg
    assert msg.startswith("bad.toml: ")
    assert expect in msg


def test_unknown_section_is_refused() -> None:
    d = mission_dict()
    d["weather"] = {"wind": 3}
    with pytest.raises(MissionError, match="weather: unknown key"):
        mission_from_dict(d, source="x.toml")


def test_syntax_error_and_missing_file(tmp_path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[uav\ncount = 6\n")
    with pytest.raises(MissionError, match=r"bad\.toml: not valid TOML"):
        load_mission(bad)
    with pytest.raises(MissionError, match="cannot read mission file"):
        load_mission(tmp_path / "nope.toml")
    binary = tmp_path / "bin.toml"
    binary.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(MissionError, match="not valid TOML"):
        load_mission(binary)


def test_shipped_variants_differ_only_in_size() -> None:
    """small and large are the paper's mission scaled: same physics, other sizes."""
    base = tomllib.loads((MISSIONS / "paper-default.toml").read_text())
    for name in ("small", "large"):
        other = tomllib.loads((MISSIONS / f"{name}.toml").read_text())
        for section in ("slot", "channel", "task", "training"):
            assert other[section] == base[section], (name, section)


def test_scenario_missions_differ_from_the_paper_only_where_documented() -> None:
    """paper-fleet-band changes the band's scope, clustered the users' layout and data; the rest
    stays the paper's."""
    base = tomllib.loads((MISSIONS / "paper-default.toml").read_text())
    changed = {
        "paper-fleet-band": {("channel", "subchannel_scope")},
        "clustered": {("users", k) for k in ("layout", "clusters", "cluster_spread_m", "cluster_min_distance_m")}
        | {("users", "initial_data_mbit")},
    }
    for name, keys in changed.items():
        other = tomllib.loads((MISSIONS / f"{name}.toml").read_text())
        for section in ("area", "uav", "slot", "task", "training"):
            assert other[section] == base[section], (name, section)
        diff = {
            (sec, k)
            for sec in ("users", "channel")
            for k in set(base[sec]) | set(other[sec])
            if base[sec].get(k) != other[sec].get(k)
        }
        assert diff == keys, name
