"""Speed benchmarks (``planner bench env``): numbers for docs/BENCHMARKS.md, not for tests.

Each figure is the median of several timed repeats, since this machine is noisy.
"""

from __future__ import annotations

import io
import json
import math
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from sim_bridge.world.mission import Mission
from sim_bridge.world.model import World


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


def baseline_module(ref: str, path: str) -> ModuleType | None:
    """Module ``path`` (e.g. "sim_bridge/world/model.py") as it is at git revision ``ref``, for an A/B
    inside one run; None when there is no git checkout or no such revision.

    Its own imports resolve to the current tree, so only that one file is the old code: what
    is measured is that file's change, on the same interpreter, in the same process."""
    root = Path(__file__).resolve().parents[1]
    try:
        src = subprocess.run(["git", "-C", str(root), "show", f"{ref}:{path}"], check=True, capture_output=True,
                             text=True).stdout  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        return None
    name = f"_baseline_{ref}_{path.replace('/', '_').removesuffix('.py')}".replace("-", "_").replace(".", "_")
    mod = ModuleType(name)
    mod.__file__ = f"<{ref}:{path}>"
    sys.modules[name] = mod  # dataclasses look their module up while the source runs
    exec(compile(src, mod.__file__, "exec"), mod.__dict__)
    return mod


def _paired(new: list[float], old: list[float]) -> float:
    """Median of the per-repeat ratios: robust to load that drifts between repeats."""
    return statistics.median(a / b for a, b in zip(new, old, strict=True))


def bench_env(mission: Mission, envs: int = 256, seconds: float = 2.0, repeats: int = 5,
              baseline: str | None = "main") -> dict[str, Any]:  # fmt: skip
    """Slots per second of one environment and UAV-steps per second of ``envs`` batched ones.

    With ``baseline`` (a git revision), the world model of that revision is measured in the
    same run, repeats alternating with the current one so that load on the machine hits both
    alike, and the ratios current / baseline are reported."""
    rng = np.random.default_rng(0)
    m = mission.uav.count
    a1 = rng.integers(0, 4, (512, 1, m))
    ab = rng.integers(0, 4, (64, envs, m))
    old = baseline_module(baseline, "sim_bridge/world/model.py") if baseline else None
    variants = {"current": World} | ({"baseline": old.World} if old is not None else {})
    worlds = {k: (cls(mission, 1, seed=0), cls(mission, envs, seed=0)) for k, cls in variants.items()}
    for single, batched in worlds.values():
        _rate(single, a1, 0.2)  # warm-up (and numba's compilation, or its cache load)
        _rate(batched, ab, 0.2)
    singles: dict[str, list[float]] = {k: [] for k in worlds}
    batches: dict[str, list[float]] = {k: [] for k in worlds}
    for _ in range(repeats):
        for k, (single, batched) in worlds.items():
            singles[k].append(_rate(single, a1, seconds))
            batches[k].append(_rate(batched, ab, seconds) * envs * m)
    out: dict[str, Any] = {
        "mission": mission.mission.name,
        "uavs": m,
        "users": mission.users.count,
        "kernel": worlds["current"][0].kernel,
        "single_slots_per_s": statistics.median(singles["current"]),
        "single_slots_per_s_all": singles["current"],
        "envs": envs,
        "batched_uav_steps_per_s": statistics.median(batches["current"]),
        "batched_uav_steps_per_s_all": batches["current"],
    }
    # The floor no kernel can go under: the slot's random draws (fading and mobility), which both
    # versions must make identically for the episodes to stay the same; drawn as the current
    # world draws them (compiled from MIN_COMPILED_DRAWS values on, numpy's below).
    k = worlds["current"][0]._k
    fill = k.fill_normal if k is not None else (lambda g, a: g.standard_normal(dtype=a.dtype, out=a))
    for key, b, rate in (
        ("single", 1, out["single_slots_per_s"]),
        ("batched", envs, out["batched_uav_steps_per_s"] / (envs * m)),
    ):
        g = np.random.default_rng(0)
        noise, z = np.empty((2, b, mission.users.count)), np.empty((2, b, m, mission.users.count), np.float32)
        us = statistics.median(_median_us(lambda g=g, noise=noise, z=z: (fill(g, noise), fill(g, z)),
                                          seconds / 4, repeats))  # fmt: skip
        out[f"{key}_draws_us"] = us
        out[f"{key}_draws_share"] = us * 1e-6 * rate  # of the current slot time
    if old is not None:
        out |= {
            "baseline": baseline,
            "baseline_single_slots_per_s": statistics.median(singles["baseline"]),
            "baseline_batched_uav_steps_per_s": statistics.median(batches["baseline"]),
            # ratio of medians and median of the paired per-repeat ratios (robust to drifting load)
            "single_ratio": statistics.median(singles["current"]) / statistics.median(singles["baseline"]),
            "batched_ratio": statistics.median(batches["current"]) / statistics.median(batches["baseline"]),
            "single_ratio_paired": _paired(singles["current"], singles["baseline"]),
            "batched_ratio_paired": _paired(batches["current"], batches["baseline"]),
        }
    return out


def bench_sim(mission: Mission, speedups: tuple[float, ...] = (1, 10, 50, 100, 200), seconds: float = 5.0,
              base_port: int = 26000) -> list[dict[str, Any]]:  # fmt: skip
    """CPU use of the simulated world, and whether telemetry and slots keep their rates.

    For each speedup: start the world, take the fleet off and send it across the grid, then
    count, over ``seconds`` of wall time, this process's CPU time, the telemetry samples the
    bridge publishes per vehicle (PX4's 10 Hz is the target) and the slots closed (target
    ``speedup / t_slot`` per second).
    """
    from planner.mavlink_out import VehicleLink
    from sim_bridge.bus.contract import open_session
    from sim_bridge.simulator import SimulatedWorld
    from sim_bridge.world.mission import mission_from_dict, mission_to_dict

    # A budget 1000 times the paper's, so that neither the batteries nor the world's 85-slot
    # energy horizon end the run at high time warps: the load is measured in steady state.
    d = mission_to_dict(mission)
    d["uav"]["energy_budget_j"] *= 1000
    mission = mission_from_dict(d)
    out = []
    for k, speedup in enumerate(speedups):
        port = base_port + 200 * k
        zport = 27700 + k
        world = SimulatedWorld(mission, speedup=speedup, base_port=port, base_client_port=port + 100,
                               zenoh_listen=(f"tcp/127.0.0.1:{zport}",), start_timeout_s=5.0)  # fmt: skip
        counts: dict[str, int] = {}
        with world, open_session(connect=[f"tcp/127.0.0.1:{zport}"]) as s:

            def count(sample, counts=counts) -> None:
                key = str(sample.key_expr).split("/")[-1]
                counts[key] = counts.get(key, 0) + 1

            sub = s.declare_subscriber(world.keys.telemetry(), count)
            links = [VehicleLink(f"udpout:127.0.0.1:{v.port}", v.sysid).start() for v in world.fleet]
            amsl = mission.mission.origin.altitude_m + mission.uav.altitude_m
            for link in links:
                link.arm()
                link.takeoff(amsl)
            world.clock_started.wait(30.0)
            far = world.gu.frame.to_wgs84(mission.area.width_m - 50, mission.area.height_m - 50, mission.uav.altitude_m)
            for link in links:
                link.goto(*far)
            time.sleep(0.5)
            counts.clear()
            slots0, cpu0, t0 = world.slots_closed, time.process_time(), time.perf_counter()
            time.sleep(seconds)
            wall = time.perf_counter() - t0
            cpu = time.process_time() - cpu0
            slots = world.slots_closed - slots0
            n = counts.get("telemetry", 0)
            sub.undeclare()
            for link in links:
                link.stop()
        per_vehicle_hz = n / wall / mission.uav.count
        expected_slots = wall * speedup / mission.slot.total_s
        out.append({
            "speedup": speedup,
            "cpu_percent_of_one_core": 100 * cpu / wall,
            "telemetry_hz_per_vehicle": per_vehicle_hz,
            "slots_per_s": slots / wall,
            "slots_expected_per_s": expected_slots / wall,
            "holds": per_vehicle_hz >= 9.5 and slots >= 0.95 * expected_slots - 1,
        })  # fmt: skip
    return out


def bench_upload(mission: Mission, items: int = 100, repeats: int = 10, port: int = 26900) -> dict[str, Any]:
    """MAVSDK (the C++ library's ctypes binding) uploading and downloading ``items`` on loopback."""
    import mavsdk
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.mission_raw import MissionItem, MissionRaw

    from sim_bridge.vehicles.px4 import Px4Uav
    from sim_bridge.world.geo import Grid

    grid = Grid.from_mission(mission)
    cells = [(k // grid.cols % grid.rows, k % grid.cols) for k in range(items)]
    plan = []
    for seq, (r, c) in enumerate(cells):
        lat, lon, _ = grid.cell_center_wgs84(r, c)
        plan.append(MissionItem(seq=seq, frame=6, command=16, current=int(seq == 0), autocontinue=1, param1=0.0,
                                param2=1.0, param3=0.0, param4=float("nan"), x=round(lat * 1e7), y=round(lon * 1e7),
                                z=mission.uav.altitude_m, mission_type=0))  # fmt: skip
    mavsdk.log_subscribe(lambda level, message, file, line: level < mavsdk.LogLevel.WARN)  # keep stdout clean
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    uav = Px4Uav(mission, 1, port=port, client=("127.0.0.1", port + 1))
    try:
        sdk.add_any_connection(uav.connection_url)
        uav.start()
        system = sdk.first_autopilot(5.0)
        if system is None:
            raise RuntimeError("MAVSDK did not discover the vehicle")
        raw = MissionRaw(system)
        up, down = [], []
        for _ in range(repeats):
            t0 = time.perf_counter()
            raw.upload_mission(plan)
            up.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            got = raw.download_mission()
            down.append(time.perf_counter() - t0)
            if len(got) != items:
                raise RuntimeError(f"downloaded {len(got)} items, uploaded {items}")
    finally:
        sdk.destroy()
        uav.stop()
    return {"items": items, "repeats": repeats, "upload_ms_median": 1e3 * statistics.median(up),
            "upload_ms_max": 1e3 * max(up), "download_ms_median": 1e3 * statistics.median(down)}  # fmt: skip


def bench_decide(mission: Mission, uavs: int, slots: int = 300, seed: int = 0, share: bool = False,
                 method: str | None = None, general: str | None = None) -> dict[str, Any]:  # fmt: skip
    """Decision latency of one slot: observation + weights + policy + masking + waypoints + the
    MAVLink encoding of every guided target, on a fleet of ``uavs`` (a scaled copy of the
    mission with an untrained agent when it is not the shipped policy's fleet). ``method``: time
    that planner instead (any ``--method``, on the mission's own fleet), as the service runs it.
    ``general``: a general checkpoint, flown on the scaled mission (its anchor chosen before the
    timing starts, as the service does at start-up)."""
    import torch

    from planner.decide import Decider
    from policies.learner import checkpoint
    from policies.learner.config import Config
    from policies.learner.networks import HdwdrlAgent
    from policies.learner.observation import local_state_dim
    from policies.learner.policy import NumpyPolicy
    from sim_bridge.world.mission import mission_from_dict, mission_to_dict

    torch.set_num_threads(1)
    if general is not None:
        from policies.learner.general_policy import GeneralPlanner

        if uavs != mission.uav.count:
            mission = scaled_mission(mission, uavs, max(mission.users.count, 4 * uavs))
        planner = GeneralPlanner(checkpoint.load_general(general)[0], mission)
        agent, policy = planner, f"general, one network for all UAVs, on {planner.anchor_name or 'no anchor'}"
    elif uavs != mission.uav.count:
        d = mission_to_dict(mission)
        side = int(np.ceil(np.sqrt(max(4 * uavs, 100))))  # 4 cells per UAV, at least the paper's 10x10
        d["area"].update(width_m=side * d["area"]["cell_m"], height_m=side * d["area"]["cell_m"])
        d["uav"]["count"] = uavs
        d["users"]["count"] = max(mission.users.count, 4 * uavs)
        mission = mission_from_dict(d)
        cfg = Config.from_mission(mission, "hdwdrl", share_parameters=share)
        net = HdwdrlAgent(cfg, uavs, local_state_dim(mission))
        # the service flies the numpy policy (policies/learner/policy.py), so that is what is timed
        agent = NumpyPolicy(cfg, uavs, local_state_dim(mission), {k: v.numpy() for k, v in net.state_dict().items()})
        policy = "untrained, " + ("one module shared by all UAVs" if share else "one module per UAV")
    elif method is not None:
        from policies.registry import make_planner

        agent, info = make_planner(mission, method, seed=seed)
        policy = f"planner {info['method']}"
    else:
        agent, _ = checkpoint.load_policy(checkpoint.shipped(mission), mission)
        policy = "shipped, one module per UAV"
    decider = Decider(mission, agent)
    world = World(mission, 1, seed=seed)
    rng = np.random.default_rng(seed)
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink.dialects.v20 import common as mav

    enc = mav.MAVLink(None, srcSystem=190, srcComponent=mav.MAV_COMP_ID_MISSIONPLANNER)
    lat = []
    for _ in range(slots):
        if world.done[0]:
            world.reset()
        can_fly = world.active & ~world.done[:, None]
        t0 = time.perf_counter()
        d = decider.decide(world.state, can_fly, world.state.departed & can_fly)
        for m in range(uavs):
            if d.actions[m] >= 0:
                w = d.waypoints[m]
                enc.command_int_encode(m + 1, 1, mav.MAV_FRAME_GLOBAL, mav.MAV_CMD_DO_REPOSITION, 0, 0, -1, 1, 0,
                                       float("nan"), round(w[0] * 1e7), round(w[1] * 1e7), w[2]).pack(enc)  # fmt: skip
        lat.append(time.perf_counter() - t0)
        world.step(rng.integers(0, 4, (1, uavs)))
    ms = np.array(lat) * 1e3
    return {"uavs": uavs, "users": mission.users.count, "grid": f"{mission.area.rows}x{mission.area.cols}",
            "policy": policy, "slots": slots, "p50_ms": float(np.percentile(ms, 50)),
            "p99_ms": float(np.percentile(ms, 99)), "max_ms": float(ms.max())}  # fmt: skip


def bench_train(mission: Mission, episodes: int | None = None, seed: int = 0, test_episodes: int = 100,
                test_seed: int = 2026, progress: bool = False) -> list[dict[str, Any]]:  # fmt: skip
    """Training wall time and the quality it buys: the paper's loop against the default learner.

    Both train ``hdwdrl`` for the same episodes and seed, one after the other in this process,
    and the policy each ends with (its last, not its best) is tested greedily on
    ``test_episodes`` held-out episodes. "paper loop" is one environment and one update per
    slot, episodes to the paper's termination (the learner of version 0.1, with today's
    observation); "default" is the learner's defaults.
    """
    import torch

    from policies.learner.hdwdrl import Config, LearnedPlanner, train
    from policies.planners.rollout import run_episodes

    torch.set_num_threads(1)
    rows = []
    paper_loop = {"n_envs": 1, "updates_per_step": 1, "train_until": "termination"}
    for label, overrides in (("paper loop", paper_loop), ("default", {})):
        kw = {"episodes": episodes} if episodes else {}
        cfg = Config.from_mission(mission, "hdwdrl", seed=seed, eval_every=0, **kw, **overrides)
        res = train(mission, cfg, progress=progress)
        test = run_episodes(mission, LearnedPlanner(res.agent, mission), test_episodes, test_seed).means()
        rows.append({"learner": label, "episodes": cfg.episodes, "n_envs": cfg.n_envs,
                     "updates_per_step": cfg.updates_per_step, "wall_s": res.wall_s, "slots": res.slots,
                     "slots_per_s": res.slots / res.wall_s, "test_success": test["success_rate"],
                     "test_T": test["completion_slot"]})  # fmt: skip
    rows[1]["speedup"] = rows[0]["wall_s"] / rows[1]["wall_s"]
    return rows


def _tree_at(ref: str, dest: Path) -> bool:
    """Unpack git revision ``ref`` of this checkout into ``dest`` (``git archive``): a whole old
    tree to run as a user would, where one old module in this process is not enough."""
    root = Path(__file__).resolve().parents[1]
    try:
        tar = subprocess.run(["git", "-C", str(root), "archive", ref], check=True, capture_output=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return False
    with tarfile.open(fileobj=io.BytesIO(tar)) as tf:
        tf.extractall(dest, filter="data")
    return True


def _evaluate_once(cmd: list[str], cwd: Path) -> tuple[float, dict[str, Any]]:
    """One ``planner evaluate --json`` process from ``cwd`` (whose tree it imports first):
    its wall time, imports included, and its summary."""
    env = os.environ | {"PYTHONPATH": str(cwd)}
    t0 = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=cwd, env=env)
    wall = time.perf_counter() - t0
    if done.returncode:
        tail = (done.stderr.strip().splitlines() or ["(no output)"])[-1]
        raise ValueError(f"bench evaluate: {' '.join(cmd[3:])} in {cwd} failed: {tail}")
    return wall, json.loads(done.stdout.strip().splitlines()[-1])


def _same_results(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """Success, C(T), R(T) and T of two evaluate summaries agree (keys both versions print)."""
    keys = (("success_rate",), ("coverage", "mean"), ("communication", "mean"), ("completion_time_slots", "mean"))

    def get(d: dict[str, Any], path: tuple[str, ...]) -> Any:
        for k in path:
            d = d[k]
        return d

    return all(math.isclose(get(a, k), get(b, k), rel_tol=1e-12, abs_tol=1e-12) for k in keys)


def bench_evaluate(mission_file: str, methods: tuple[str, ...] = ("lawnmower", "hdwdrl"), episodes: int = 100,
                   seed: int = 2026, repeats: int = 3,
                   baseline: str | None = None) -> list[dict[str, Any]]:  # fmt: skip
    """Wall time of ``planner evaluate`` as a user runs it (a fresh process: imports included),
    stopping each episode at T (the default) and flying on to the paper's termination (--full).

    With ``baseline`` (a git revision), that revision's whole tree is unpacked into a temporary
    folder and its ``planner evaluate`` (its own default mode, its own shipped policy) is run
    in turn with the current default, one warm-up round first, so that both see the same load
    and the same page cache; the ratio is baseline / current of the medians."""
    root = Path(__file__).resolve().parents[1]
    mission_path = Path(mission_file).resolve()
    with tempfile.TemporaryDirectory(prefix="bench-evaluate-") as tmp:
        old_root = Path(tmp)
        if baseline and not _tree_at(baseline, old_root):
            raise ValueError(f"bench evaluate: no git revision {baseline!r} in {root}")
        rows = []
        for method in methods:
            for full in (False, True):
                cmd = [sys.executable, "-m", "planner.cli", "evaluate", "--mission", str(mission_path), "--method",
                       method, "--episodes", str(episodes), "--seed", str(seed), "--json"]  # fmt: skip
                row: dict[str, Any] = {"method": method, "full": full}
                if baseline and not full:
                    # the old tree's copy of the mission where it has one (its format may be older)
                    rel = mission_path.relative_to(root) if mission_path.is_relative_to(root) else None
                    old_mission = old_root / rel if rel is not None and (old_root / rel).exists() else mission_path
                    old_cmd = [*cmd[:5], str(old_mission), *cmd[6:]]
                    walls, old_walls = [], []
                    for i in range(repeats + 1):  # round 0 warms the page cache and numba's, not timed
                        w_old, s_old = _evaluate_once(old_cmd, old_root)
                        w_new, s_new = _evaluate_once(cmd, root)
                        if i:
                            old_walls.append(w_old)
                            walls.append(w_new)
                    row |= {"baseline": baseline, "baseline_walls": old_walls,
                            "baseline_wall_s_median": statistics.median(old_walls),
                            "speedup": statistics.median(old_walls) / statistics.median(walls),
                            "speedup_paired": 1.0 / _paired(walls, old_walls),
                            "same_results": _same_results(s_new, s_old)}  # fmt: skip
                else:
                    walls = [_evaluate_once(cmd + ["--full"] * full, root)[0] for _ in range(repeats)]
                rows.append(row | {"wall_s_median": statistics.median(walls), "walls": walls})
    return rows


def _median_us(fn: Any, seconds: float, repeats: int) -> list[float]:
    """Per-call microseconds of ``fn()``, one figure per repeat of about ``seconds`` each."""
    fn()  # warm-up (compilation, caches)
    out = []
    for _ in range(repeats):
        n, t0 = 0, time.perf_counter()
        while (elapsed := time.perf_counter() - t0) < seconds:
            fn()
            n += 1
        out.append(1e6 * elapsed / n)
    return out


def scaled_mission(mission: Mission, uavs: int, users: int) -> Mission:
    """The mission with ``uavs`` UAVs and ``users`` users on a grid of at least 4 cells per UAV
    (at least the paper's 10 x 10), as ``bench_decide`` scales it."""
    from sim_bridge.world.mission import mission_from_dict, mission_to_dict

    d = mission_to_dict(mission)
    side = int(np.ceil(np.sqrt(max(4 * uavs, 100))))
    d["area"].update(width_m=side * d["area"]["cell_m"], height_m=side * d["area"]["cell_m"])
    d["uav"]["count"] = uavs
    d["users"]["count"] = users
    return mission_from_dict(d)


def _warm_world(cls: type, mission: Mission, slots: int) -> World:
    """A world of ``cls`` (either version) from seed 0 after ``slots`` random slots."""
    w = cls(mission, 1, seed=0)
    rng = np.random.default_rng(0)
    for _ in range(slots):
        w.step(rng.integers(0, 4, (1, mission.uav.count)))
    return w


def _time_parts(cls: type, obs: Any, greedy: bool, mission: Mission, agent: Any, seconds: float, repeats: int,
                warm_slots: int) -> dict[str, float]:  # fmt: skip
    """Median microseconds of a world step, an observation and a decision for one version."""
    m = mission.uav.count
    stepper, w = _warm_world(cls, mission, warm_slots), _warm_world(cls, mission, warm_slots)
    acts = np.random.default_rng(1).integers(0, 4, (64, 1, m))
    k = [0]

    def step() -> None:
        stepper.step(acts[k[0] % 64])
        k[0] += 1
        if stepper.done.any():
            stepper.reset()

    x = obs(w.state, mission)

    def decide() -> None:
        weights = agent.weights(x, w.state.coverage, w.state.comm_ratio, 0.5)
        agent.decide(w.decide, x, weights, decide_greedy=w.decide_greedy if greedy else None)

    parts = {"step": step, "observation": lambda: obs(w.state, mission), "decision": decide}
    return {p: statistics.median(_median_us(fn, seconds, repeats)) for p, fn in parts.items()}


def bench_scale(mission: Mission, uavs: tuple[int, ...] = (6, 24, 96), users: tuple[int, ...] = (50, 400, 2000),
                seconds: float = 0.3, repeats: int = 5, baseline: str | None = "main",
                warm_slots: int = 12) -> list[dict[str, Any]]:  # fmt: skip
    """World step, observation and decision of one environment for every fleet and user count,
    for the current code and (with ``baseline``) that git revision's world.py and observation.py.

    Each version gets worlds from one seed stepped ``warm_slots`` random slots (UAVs airborne,
    users served): the step is timed going on from there, the observation and the decision on
    that state. The decision is the learned planner's with an untrained agent, one module per
    UAV as in the paper: step weights, Q-values and the masked priority-ordered choice, the
    observation excluded; the baseline decides through its world's loop (``decide_sequential``),
    the current code through :func:`~sim_bridge.world.model.decide_greedy`.
    """
    import torch

    from policies.learner.config import Config
    from policies.learner.networks import HdwdrlAgent
    from policies.learner.observation import local_state_dim, local_states
    from policies.learner.policy import NumpyPolicy

    torch.set_num_threads(1)
    old_world = baseline_module(baseline, "sim_bridge/world/model.py") if baseline else None
    old_obs = baseline_module(baseline, "policies/learner/observation.py") if baseline else None
    rows = []
    for m in uavs:
        for n in users:
            ms = scaled_mission(mission, m, n)
            cfg = Config.from_mission(ms, "hdwdrl")
            torch.manual_seed(0)
            net = HdwdrlAgent(cfg, m, local_state_dim(ms))
            agent = NumpyPolicy(cfg, m, local_state_dim(ms), {k: v.numpy() for k, v in net.state_dict().items()})
            del net
            row: dict[str, Any] = {"uavs": m, "users": n, "grid": f"{ms.area.rows}x{ms.area.cols}"}
            versions = {"after": (World, local_states, True)}
            if old_world is not None and old_obs is not None:
                versions["before"] = (old_world.World, old_obs.local_states, False)
            for label, (cls, obs, greedy) in versions.items():
                for part, us in _time_parts(cls, obs, greedy, ms, agent, seconds, repeats, warm_slots).items():
                    row[f"{part}_us_{label}"] = us
            if "before" in versions:
                for part in ("step", "observation", "decision"):
                    row[f"{part}_ratio"] = row[f"{part}_us_before"] / row[f"{part}_us_after"]
            rows.append(row)
    return rows
