"""A distribution of missions: what a mission-agnostic policy trains on, and is tested on unseen.

``draw(seed)`` turns one integer into one valid mission, always the same for the same seed:

* the grid: 6 to 20 cells a side (rows and columns drawn apart), 100 m cells at 50 m with the
  paper's 90 degree camera, so one photo over a centre is one cell (the camera rule);
* the fleet: 2 to 24 UAVs, never more than a quarter of the cells, launching from any cell;
* the users: 20 to 400, uniform (half the missions) or around 2 to 5 hotspots 40-120 m wide,
  drawn per episode at least a third of the area's diagonal from the launch cell; each holds
  the paper's 100 Mbit, or less when there are many (a fleet-wide band serves at most
  ``subchannels`` of them a slot);
* the band: per UAV or fleet-wide (half each), 10 sub-channels, the paper's channel otherwise;
* the thresholds: rho_c in 0.70-0.95 and rho_r in 0.90-0.99 (two decimals);
* the energy budget: enough slots to photograph the area three times over per UAV, plus the
  grid's half-perimeter and 10 slots (the paper's own 85 slots give 3.5 times over).

The seeds are split once and for all: below ``HELD_OUT_BASE`` they are for training, from it on
held out (evaluation only). ``split(seed)`` says which; nothing trains on a held-out seed.
``check(m)`` flies the reference planners in the world model and reports whether the best of
them completes the mission within its budget (the generator's missions are meant to be feasible;
a test holds it to that on a sample). ``to_toml(m)`` writes a mission file ``planner`` loads.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim_bridge.world.mission import Mission, mission_from_dict, mission_to_dict

#: Seeds from here on are held out: evaluated, never trained on.
HELD_OUT_BASE = 1_000_000
#: The camera and the cell every generated mission shares (one photo = one cell at 50 m, 90 deg).
CELL_M, ALTITUDE_M = 100.0, 50.0


@dataclass(frozen=True)
class Ranges:
    """What the generator draws from (inclusive)."""

    side: tuple[int, int] = (6, 20)
    fleet: tuple[int, int] = (2, 24)
    users: tuple[int, int] = (20, 400)
    rho_c: tuple[float, float] = (0.70, 0.95)
    rho_r: tuple[float, float] = (0.90, 0.99)
    clusters: tuple[int, int] = (2, 5)
    spread_m: tuple[float, float] = (40.0, 120.0)


RANGES = Ranges()


def split(seed: int) -> str:
    """ "train" or "held-out": which side of the split a generator seed is on."""
    if seed < 0:
        raise ValueError(f"generator seeds are non-negative, got {seed}")
    return "held-out" if seed >= HELD_OUT_BASE else "train"


def draw(seed: int, ranges: Ranges = RANGES) -> Mission:
    """The mission of generator seed ``seed`` (module docstring)."""
    split(seed)
    rng = np.random.default_rng([seed, 0x6D697373])  # the seed and a tag: streams of other uses never meet
    rows, cols = (int(v) for v in rng.integers(ranges.side[0], ranges.side[1] + 1, size=2))
    cells = rows * cols
    fleet = int(rng.integers(ranges.fleet[0], min(ranges.fleet[1], cells // 4) + 1))
    users = int(rng.integers(ranges.users[0], ranges.users[1] + 1))
    launch = (int(rng.integers(rows)), int(rng.integers(cols)))
    rho_c = round(float(rng.uniform(*ranges.rho_c)), 2)
    rho_r = round(float(rng.uniform(*ranges.rho_r)), 2)
    scope = "fleet" if rng.random() < 0.5 else "uav"
    clustered = rng.random() < 0.5
    subchannels = 10
    # The data a user holds: the paper's 100 Mbit for up to 50 users; beyond, the paper's total
    # (5,000 Mbit) shared out, so that a fleet-wide band (10 users a slot) can still empty them.
    data_mbit = round(min(100.0, 5000.0 / users), 1)
    slot_s = 5.0 + 0.01 + 0.1 + 0.75
    power = 497.25
    slots = math.ceil(3 * rho_c * cells / fleet + (rows + cols) + 10)
    if scope == "fleet":  # every user needs some slots of the band: as many rounds as users / 10
        slots = max(slots, math.ceil(2 * users / subchannels) + rows + cols + 10)
    users_section: dict = {
        "count": users, "mean_speed_mps": 0.6, "mean_heading_rad": math.pi / 2, "memory": 0.9,
        "speed_std_mps": 0.2, "heading_std_rad": 0.4, "initial_data_mbit": data_mbit,
    }  # fmt: skip
    if clustered:
        k = int(rng.integers(ranges.clusters[0], min(ranges.clusters[1], users) + 1))
        w, h = cols * CELL_M, rows * CELL_M
        lx, ly = (launch[1] + 0.5) * CELL_M, (launch[0] + 0.5) * CELL_M
        far = max(math.dist((lx, ly), c) for c in ((0, 0), (w, 0), (0, h), (w, h)))
        users_section |= {
            "layout": "clusters", "clusters": k, "cluster_spread_m": round(float(rng.uniform(*ranges.spread_m)), 1),
            "cluster_min_distance_m": round(min(math.hypot(w, h) / 3, 0.6 * far), 1),
        }  # fmt: skip
    band = "fleet-wide" if scope == "fleet" else "per-UAV"
    data = {
        "mission": {
            "name": f"gen-{seed}",
            "description": f"generated ({split(seed)} seed {seed}): {fleet} UAVs, {users} users "
            f"({'clustered' if clustered else 'uniform'}), {rows}x{cols} cells, {band} band",
            "origin": {"latitude_deg": 47.397742, "longitude_deg": 8.545594, "altitude_m": 488.0},
        },
        "area": {"width_m": cols * CELL_M, "height_m": rows * CELL_M, "cell_m": CELL_M},
        "uav": {
            "count": fleet, "speed_mps": 20.0, "altitude_m": ALTITUDE_M, "initial_cell": list(launch),
            "propulsion_power_w": power, "energy_budget_j": round(slots * power * slot_s, 1),
            "camera_fov_deg": [90.0, 90.0],
        },
        "slot": {"flight_s": 5.0, "decision_s": 0.01, "coverage_s": 0.1, "comm_s": 0.75},
        "users": users_section,
        "channel": {
            "bandwidth_hz": 16.0e6, "subchannels": subchannels, "subchannel_scope": scope, "qos_threshold": 2.0e-5,
            "tx_power_w": 0.18, "path_loss_exponent": 2.0, "rician_k": 1.0, "ref_gain": 5.0e-5, "noise_w": 1.0e-14,
        },
        "task": {"rho_c": rho_c, "rho_r": rho_r, "termination": "full", "reward": "increment"},
    }  # fmt: skip
    base = mission_to_dict(_paper())
    data["training"] = base["training"]
    return mission_from_dict(data, source=f"generator seed {seed}")


def _paper() -> Mission:
    from sim_bridge.world.mission import load_mission, resolve_mission_path

    return load_mission(resolve_mission_path("paper-default"))  # its training settings


def check(m: Mission, episodes: int = 4, seed: int = 0) -> dict[str, float]:
    """The reference planners in the world model on ``m``: each one's success rate and mean T
    (over its successes), and ``feasible`` (1.0 when the best one completes every episode)."""
    from policies.planners.reference import make_planner
    from policies.planners.rollout import run_episodes

    out: dict[str, float] = {}
    best = 0.0
    for name in ("lawnmower", "greedy", "coverage", "comm"):
        r = run_episodes(m, make_planner(name, seed), episodes, seed).means()
        out[f"{name}_success"], out[f"{name}_T"] = r["success_rate"], r["completion_slot"]
        best = max(best, r["success_rate"])
    out["feasible"] = float(best == 1.0)
    return out


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"no TOML for {type(v).__name__}")


def to_toml(m: Mission) -> str:
    """The mission as a TOML file (tables of scalars, lists and inline tables; None left out)."""
    lines = [f"# {m.mission.description}", "# written by policies.experiments.generator.to_toml", ""]
    for section, values in mission_to_dict(m).items():
        lines.append(f"[{section}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in values.items() if v is not None]
        lines.append("")
    return "\n".join(lines)
