"""Training end to end on the small mission: it learns, it saves, and what it saves acts the same."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import numpy as np
import pytest
import torch
from conftest import MISSIONS, ROOT, variant

from policies.learner import checkpoint
from policies.learner.errors import CheckpointError
from policies.learner.hdwdrl import Config, LearnedPlanner, train
from policies.learner.methods import TEACHER_CANDIDATES
from policies.planners.reference import make_planner
from policies.planners.rollout import run_episodes
from sim_bridge.world.model import World


@pytest.fixture(scope="module")
def trained(small):
    """hdwdrl on small.toml for 40 episodes (a few seconds), epsilon annealed over 1500 slots, in the
    paper's loop (one environment, one update per slot: 40 episodes are too few for 8 at once)."""
    cfg = Config.from_mission(small, "hdwdrl", seed=0, episodes=40, eval_every=0, epsilon_decay_slots=1500, n_envs=1)
    return train(small, cfg, progress=False)


def _mean_t(results, budget: int = 86) -> float:
    return float(np.where(results.completion_slot > 0, results.completion_slot, budget).mean())


def test_short_training_beats_random(small, trained) -> None:
    """A pilot would see the trained fleet finish the small mission much sooner than random moves."""
    learned = run_episodes(small, LearnedPlanner(trained.agent, small), 30, seed=777)
    rnd = run_episodes(small, make_planner("random", seed=1), 30, seed=777)
    assert learned.collisions.sum() == 0
    assert (learned.completion_slot > 0).mean() >= 0.8
    assert _mean_t(learned) < 0.6 * _mean_t(rnd)


def test_checkpoint_round_trip_gives_identical_actions(small, trained, tmp_path) -> None:
    pt = checkpoint.save(tmp_path / "p.pt", trained.agent, small)
    agent, info = checkpoint.load(pt, small)
    assert info["method"] == "hdwdrl" and info["n_agents"] == 2
    a, b = LearnedPlanner(trained.agent, small), LearnedPlanner(agent, small)
    wa, wb = World(small, 8, seed=5), World(small, 8, seed=5)
    a.reset(wa)
    b.reset(wb)
    while not wa.done.all():
        xa, xb = a.act(wa), b.act(wb)
        assert np.array_equal(xa, xb)
        wa.step(xa)
        wb.step(xb)
    assert not list(tmp_path.glob(".*")), "temporary files left behind"


def test_checkpoint_for_another_mission_is_refused(small, trained, tmp_path) -> None:
    pt = checkpoint.save(tmp_path / "p.pt", trained.agent, small)
    other = variant("small", uav={"count": 3})
    with pytest.raises(CheckpointError, match=r"differs from 'small' in uav\.count \(2 in training, 3 here\)"):
        checkpoint.load(pt, other)
    # a different name or training schedule does not matter: the physics and task are the same
    same = variant("small", mission={"name": "renamed"}, training={"episodes": 5})
    checkpoint.load(pt, same)


def test_corrupt_checkpoints_give_one_line(small, trained, tmp_path) -> None:
    pt = checkpoint.save(tmp_path / "p.pt", trained.agent, small)
    blob = pt.read_bytes()
    pt.write_bytes(blob[:-10] + b"0123456789")
    with pytest.raises(CheckpointError, match="weights do not match"):
        checkpoint.load(pt, small)
    meta = pt.with_suffix(".json")
    meta.write_text("{not json")
    with pytest.raises(CheckpointError, match="unreadable checkpoint metadata"):
        checkpoint.load(pt, small)
    meta.unlink()
    with pytest.raises(CheckpointError, match=r"not a usable checkpoint: p\.json is missing"):
        checkpoint.load(pt, small)
    # a .pt that is not a torch file but whose hash matches its metadata
    junk = tmp_path / "junk.pt"
    checkpoint.save(junk, trained.agent, small)
    info = json.loads(junk.with_suffix(".json").read_text())
    junk.write_bytes(b"not a zip file at all")
    import hashlib

    info["weights_sha256"] = hashlib.sha256(b"not a zip file at all").hexdigest()
    junk.with_suffix(".json").write_text(json.dumps(info))
    with pytest.raises(CheckpointError, match="unusable weights"):
        checkpoint.load(junk, small)


def _planner(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "planner.cli", *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT
    )


def test_train_and_evaluate_from_the_command_line(tmp_path) -> None:
    """planner train writes a checkpoint, CSV and TensorBoard; planner evaluate --policy loads it."""
    small = str(MISSIONS / "small.toml")
    out = tmp_path / "run"
    p = _planner(
        "train",
        "--mission",
        small,
        "--method",
        "static",
        "--episodes",
        "3",
        "--seed",
        "1",
        "--out",
        str(out),
        "--eval-every",
        "3",
        "--progress",
    )
    assert p.returncode == 0, p.stderr
    # the bar counts the episodes of both seeds together, to the last one
    assert re.search(r"2 seeds \((pool|ray)\): 100%.*\| 6/6 ", p.stderr), p.stderr[-1500:]
    # by default two seeds: the first learns from the mission's best reference planner (and says
    # which), the second from scratch; the kept one's checkpoint records how it was trained
    kept = json.loads((out / "seeds.json").read_text())
    teachers = {r["seed"]: r["teacher"] for r in kept["runs"]}
    assert teachers[1] in TEACHER_CANDIDATES and teachers[2] == "none"
    assert f"seed 1 (teacher {teachers[1]})" in p.stdout and "seed 2 (no teacher)" in p.stdout
    assert json.loads((out / "policy.json").read_text())["teacher"] == teachers[kept["chosen_seed"]]
    assert (out / "policy.pt").exists() and (out / "policy.json").exists()
    # the two seeds (1 and 2) trained in parallel; the better on validation is kept
    assert sorted(r["seed"] for r in kept["runs"]) == [1, 2] and "<- kept" in p.stdout
    assert json.loads((out / "best.json").read_text())["seed"] == kept["chosen_seed"]
    best_t = min(r["validation"]["completion_slot"] for r in kept["runs"])
    assert next(r for r in kept["runs"] if r["seed"] == kept["chosen_seed"])["validation"]["completion_slot"] == best_t
    rows = (out / "seed1" / "episodes.csv").read_text().splitlines()
    assert len(rows) == 4 and "epsilon" in rows[0] and "alpha" in rows[0] and "loss_q" in rows[0]
    assert list((out / "seed2" / "tb").glob("events.out.tfevents.*"))
    p = _planner("evaluate", "--mission", small, "--policy", str(out / "policy.pt"), "--episodes", "4", "--json")
    s = json.loads(p.stdout)
    assert p.returncode == (0 if s["success_rate"] == 1.0 else 1), p.stderr
    assert s["method"] == "static" and s["episodes"] == 4 and s["collisions"] == 0
    # the same checkpoint against the paper's mission: refused, one line, nothing overwritten
    before = (out / "policy.pt").read_bytes()
    p = _planner("evaluate", "--mission", str(MISSIONS / "paper-default.toml"), "--policy", str(out / "policy.pt"))
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and "trained on mission 'small'" in p.stderr
    assert (out / "policy.pt").read_bytes() == before


@pytest.mark.parametrize(
    ("args", "expect"),
    [
        (["train", "--mission", "M", "--method", "ppo", "--out", "x"], "invalid choice: 'ppo'"),
        (["train", "--mission", "M", "--method", "hdwdrl", "--episodes", "0", "--out", "x"], "must be positive"),
        (["evaluate", "--mission", "M", "--policy", "/nonexistent/p.pt"], "no such checkpoint"),
        (["evaluate", "--mission", "M"], "give --method or --policy"),
    ],
)
def test_training_cli_bad_input(args: list[str], expect: str, tmp_path) -> None:
    args = [str(MISSIONS / "small.toml") if a == "M" else a for a in args]
    p = _planner(*args)
    assert p.returncode == 2
    assert len(p.stderr.strip().splitlines()) == 1 and expect in p.stderr, p.stderr


def test_negative_learning_rate_in_mission_file(tmp_path) -> None:
    bad = tmp_path / "m.toml"
    bad.write_text((MISSIONS / "small.toml").read_text().replace("lr_dqn = 1.0e-3", "lr_dqn = -1.0e-3"))
    p = _planner("train", "--mission", str(bad), "--method", "hdwdrl", "--out", str(tmp_path / "o"))
    assert p.returncode == 2 and "training.lr_dqn" in p.stderr
    assert not (tmp_path / "o").exists()


#: Missions with a shipped hdwdrl policy that must beat every reference planner.
SHIPPED = ["paper-default", "clustered", "paper-fleet-band", "small", "large"]


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_policy_beats_every_reference_planner(name: str) -> None:
    """The policy the service flies by default finishes sooner on average than the lawnmower,
    the greedy frontier, and the coverage-only and communication-only planners, on episodes
    that neither its training nor its selection saw; it always succeeds and never collides."""
    mission = variant(name)
    agent, info = checkpoint.load_policy(checkpoint.shipped(mission), mission)
    assert info["method"] == "hdwdrl"
    budget = mission.slots_per_budget + 1
    episodes = 40 if name == "large" else 100  # 24 UAVs, 400 users: keep the test under half a minute
    r = run_episodes(mission, LearnedPlanner(agent, mission), episodes, seed=4242)
    assert (r.completion_slot > 0).mean() >= 0.99 and r.collisions.sum() == 0
    learned = _mean_t(r, budget)
    for ref in ("lawnmower", "greedy", "coverage", "comm"):
        # the communication-only planner costs ~1.5 s an episode on large and is ~40 slots behind
        # there (most episodes never finish): 10 episodes show it
        n = 10 if (name, ref) == ("large", "comm") else episodes
        other = _mean_t(run_episodes(mission, make_planner(ref, seed=0), n, seed=4242), budget)
        assert learned < other, f"{ref}: {other:.2f} slots against the learned {learned:.2f}"


def test_shipped_paper_default_policy_is_within_half_a_slot_of_the_coverage_optimum() -> None:
    """On the paper's mission the shipped policy (trained, then improved by rollout policy
    iteration: planner improve) finishes in at most 16.5 slots on average, half a slot above
    the exact coverage optimum of 16 (planner optimum), on episodes it never saw."""
    mission = variant("paper-default")
    agent, _ = checkpoint.load_policy(checkpoint.shipped(mission), mission)
    r = run_episodes(mission, LearnedPlanner(agent, mission), 100, seed=4242)
    assert (r.completion_slot > 0).all() and r.collisions.sum() == 0
    assert r.completion_slot.min() >= 16  # no planner can beat the optimum: a check of the check
    assert r.completion_slot.mean() <= 16.5


def test_set_reaches_the_run_and_refuses_what_it_cannot_set(tmp_path) -> None:
    """`planner train --set KEY=VALUE` changes that setting of the run (its policy file says so);
    an unknown key, a value of the wrong type, or a key another option owns is one line, exit 2."""
    out = tmp_path / "o"
    p = _planner("train", "--mission", str(MISSIONS / "small.toml"), "--method", "hdwdrl", "--episodes", "4",
                 "--eval-every", "0", "--seeds", "1", "--teacher", "none", "--set", "hidden=8",
                 "--set", "lr_dqn=5e-4", "--out", str(out))  # fmt: skip
    assert p.returncode == 0, p.stderr[-1500:]
    cfg = json.loads((out / "policy.json").read_text())["config"]
    assert (cfg["hidden"], cfg["lr_dqn"]) == (8, 5e-4)
    for bad, says in (("bogus=1", "bogus"), ("hidden=wide", "'wide' is not a valid int"), ("episodes=3", "episodes")):
        p = _planner("train", "--mission", str(MISSIONS / "small.toml"), "--method", "hdwdrl", "--set", bad,
                     "--out", str(tmp_path / "x"))  # fmt: skip
        assert p.returncode == 2 and says in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr
        assert not (tmp_path / "x").exists()


def test_an_interrupted_training_resumes_exactly_where_it_stopped(small, tmp_path) -> None:
    """What a user sees after Ctrl-C (or a reboot) and ``--resume``: the run goes on from its last
    snapshot and ends with the very episodes, evaluations and weights of a run never stopped."""
    from policies.learner import hdwdrl

    cfg = Config.from_mission(small, "hdwdrl", seed=3, episodes=12, eval_every=4, eval_episodes=4, teacher="none")
    whole = train(small, cfg, out_dir=tmp_path / "whole", progress=False)

    def stop_at(k: int, row: dict) -> None:
        if k == 9:  # after the snapshot of episode 8's evaluation, before the end
            raise KeyboardInterrupt

    out = tmp_path / "stopped"
    with pytest.raises(KeyboardInterrupt):
        train(small, cfg, out_dir=out, progress=False, on_episode=stop_at)
    assert (out / hdwdrl.SNAPSHOT).exists()
    assert len((out / "episodes.csv").read_text().splitlines()) == 1 + 9  # the interrupted run wrote episode 9
    resumed = train(small, cfg, out_dir=out, progress=False, resume=True)

    def same(a: list[dict], b: list[dict]) -> bool:  # as JSON: NaN (no completion) equals NaN
        def text(rows: list[dict]) -> str:
            return json.dumps([{k: v for k, v in r.items() if k != "wall_s"} for r in rows], sort_keys=True)

        return text(a) == text(b)

    assert same(resumed.episodes, whole.episodes) and len(resumed.episodes) == 12
    assert same(resumed.evaluations, whole.evaluations) and resumed.best_episode == whole.best_episode
    a, b = whole.agent.state_dict(), resumed.agent.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert len((out / "episodes.csv").read_text().splitlines()) == 1 + 12  # episode 9 once, not twice
    # other settings than the snapshot's: refused, not mixed
    other = Config.from_mission(small, "hdwdrl", seed=4, episodes=12, eval_every=4, eval_episodes=4, teacher="none")
    (out / hdwdrl.SNAPSHOT).write_bytes(b"")
    with pytest.raises(ValueError, match="not a usable training snapshot"):
        train(small, other, out_dir=out, progress=False, resume=True)


@pytest.mark.parametrize(
    ("args", "expect"),
    [
        (["train", "--resume", "NOWHERE"], "no train.json there"),
        (["train", "--resume", "TMP", "--mission", "M"], "drop --mission"),
        (["train", "--method", "hdwdrl"], "required: --mission, --out (or --resume DIR)"),
    ],
)
def test_resume_bad_input(args: list[str], expect: str, tmp_path) -> None:
    """--resume of a folder no train wrote, or with settings of its own: one line, exit 2."""
    subst = {"M": str(MISSIONS / "small.toml"), "NOWHERE": str(tmp_path / "nowhere"), "TMP": str(tmp_path)}
    p = _planner(*[subst.get(a, a) for a in args])
    assert p.returncode == 2
    assert len(p.stderr.strip().splitlines()) == 1 and expect in p.stderr, p.stderr


def test_train_stopped_with_ctrl_c_goes_on_with_resume(tmp_path) -> None:
    """What a user sees: Ctrl-C during ``planner train``, later ``planner train --resume DIR``, and
    the policy is the one an uninterrupted train makes (same weights), its bar starting where the
    run stopped."""
    import signal
    import time

    common = ["--mission", str(MISSIONS / "small.toml"), "--method", "hdwdrl", "--episodes", "30", "--seed", "5",
              "--eval-every", "5", "--eval-episodes", "4", "--teacher", "none", "--seeds", "1"]  # fmt: skip
    whole = _planner("train", *common, "--out", str(tmp_path / "whole"))
    assert whole.returncode == 0, whole.stderr
    out = tmp_path / "stopped"
    # SIGINT as a terminal delivers it, even where the suite itself runs in the background (a
    # shell starts background jobs with SIGINT ignored, and Python keeps an ignored SIGINT ignored)
    proc = subprocess.Popen([sys.executable, "-m", "planner.cli", "train", *common, "--out", str(out)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # fmt: skip
    deadline = time.monotonic() + 240
    while not (out / "resume.pt").exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err  # stopped after its first snapshot (it cannot end that soon)
    assert not (out / "policy.pt").exists()
    again = _planner("train", "--resume", str(out), "--progress")
    assert again.returncode == 0, again.stderr
    assert re.search(r"hdwdrl:\s+100%.*\| 30/30 ", again.stderr), again.stderr[-800:]
    a = torch.load(tmp_path / "whole" / "policy.pt", weights_only=True)
    b = torch.load(out / "policy.pt", weights_only=True)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert not (out / "resume.pt").exists()  # finished: the checkpoints are the run
    # resuming a finished run trains nothing again
    t0 = time.monotonic()
    assert _planner("train", "--resume", str(out), "--json").returncode == 0
    assert time.monotonic() - t0 < 60
