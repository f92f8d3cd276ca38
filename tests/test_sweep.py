"""planner sweep: one TOML file, every combination trained, the same figures on Ray and on a pool."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from conftest import MISSIONS, ROOT

from policies.experiments.runs import execute, ray_available
from policies.experiments.sweep import SweepError, load_sweep, sweep

SMALL = str(MISSIONS / "small.toml")


def _write(tmp_path, text: str):
    p = tmp_path / "sweep.toml"
    p.write_text(text)
    return p


TINY = f"""
[sweep]
missions = ["{SMALL}"]
methods = ["static", "hdwdrl-no-sws"]
seeds = [3, 4]
episodes = 2
eval_every = 1

[grid]
gamma = [0.9, 0.8]
"""


def test_a_sweep_file_expands_to_every_combination(tmp_path) -> None:
    """2 methods x 2 grid values x 2 seeds = 8 runs, each with its own overrides and seed."""
    settings, runs = load_sweep(_write(tmp_path, TINY))
    assert len(runs) == 8
    combos = {(r["method"], r["grid"]["gamma"], r["seed"]) for r in runs}
    assert combos == {(m, g, s) for m in ("static", "hdwdrl-no-sws") for g in (0.9, 0.8) for s in (3, 4)}
    assert settings["episodes"] == 2 and settings["seeds"] == [3, 4]


def test_missions_are_found_next_to_the_sweep_file(tmp_path) -> None:
    """A relative mission path is read from the sweep file's folder, not from where planner runs."""
    (tmp_path / "m").mkdir()
    (tmp_path / "m" / "small.toml").write_text((MISSIONS / "small.toml").read_text())
    _, runs = load_sweep(_write(tmp_path, '[sweep]\nmissions = ["m/small.toml"]\nmethods = ["static"]\nseeds = 1'))
    assert runs[0]["mission"] == str((tmp_path / "m" / "small.toml").resolve())


@pytest.mark.parametrize(
    ("text", "expect"),
    [
        ("[grid]\ngamma = [0.9]", "missing [sweep] table"),
        (f'[sweep]\nmissions = ["{SMALL}"]\nmethods = ["static"]\nepisodess = 3', "unknown key(s) episodess"),
        ('[sweep]\nmissions = ["nowhere.toml"]\nmethods = ["static"]', "[sweep] missions"),
        (f'[sweep]\nmissions = ["{SMALL}"]\nmethods = ["ppo"]', "unknown method 'ppo'"),
        (f'[sweep]\nmissions = ["{SMALL}"]\nmethods = ["static"]\nseeds = 0', "seeds must be"),
        (f'[sweep]\nmissions = ["{SMALL}"]\nmethods = ["static"]\n[grid]\nwarp = [1]', "[grid] warp is not"),
        (f'[sweep]\nmissions = ["{SMALL}"]\nmethods = ["static"]\n[grid]\nseed = [1]', "[grid] seed is not"),
        (f'[sweep]\nmissions = ["{SMALL}"]\nmethods = ["static"]\n[grid]\nhidden = [64.5]', "list of int"),
        (f'[sweep]\nmissions = ["{SMALL}"]\nmethods = ["static"]\n[grid]\nteacher = ["oracle"]', "unknown teacher"),
        ("[sweep\n", "not TOML"),
    ],
)
def test_bad_sweep_files_are_one_line_naming_the_key(tmp_path, text: str, expect: str) -> None:
    path = _write(tmp_path, text)
    with pytest.raises(SweepError) as err:
        load_sweep(path)
    msg = str(err.value)
    assert expect in msg and str(path) in msg and "\n" not in msg


def _square(x: int) -> dict:
    return {"x": x, "y": x * x}


def test_pool_keeps_the_order_of_the_tasks() -> None:
    assert execute(_square, [3, 1, 2], jobs=2, backend="pool", progress=False) == [_square(k) for k in (3, 1, 2)]
    with pytest.raises(ValueError, match="backend must be one of"):
        execute(_square, [1], backend="slurm")


@pytest.mark.skipif(not ray_available(), reason="Ray is not installed (pip install '.[ray]')")
def test_a_ray_sweep_gives_the_same_figures_as_the_pool(tmp_path) -> None:
    """The same sweep on a 2-worker local Ray and on the process pool: identical evaluations and
    final figures run by run, because a run depends only on its settings and seed."""
    text = TINY.replace('methods = ["static", "hdwdrl-no-sws"]', 'methods = ["static"]').replace("[0.9, 0.8]", "[0.8]")
    path = _write(tmp_path, text)
    on_ray = sweep(path, tmp_path / "ray", jobs=2, backend="ray", progress=False)
    on_pool = sweep(path, tmp_path / "pool", jobs=2, backend="pool", progress=False)
    same = [json.dumps([r["final"], r["evaluations"]]) for r in on_ray["runs"]]  # NaN-safe equality
    assert same == [json.dumps([r["final"], r["evaluations"]]) for r in on_pool["runs"]]
    assert [r["seed"] for r in on_ray["runs"]] == [3, 4]
    for out in (tmp_path / "ray", tmp_path / "pool"):
        assert (out / "summary.md").read_text().count("| small/static/gamma=0.8 |") == 1
        assert len(list(out.glob("*/seed*/policy.pt"))) == 2


def test_sweep_from_the_command_line(tmp_path) -> None:
    """planner sweep --json prints the summary table; a bad file is one line and exit 2."""
    text = TINY.replace('methods = ["static", "hdwdrl-no-sws"]', 'methods = ["static"]').replace("[0.9, 0.8]", "[0.9]")
    path = _write(tmp_path, text.replace("seeds = [3, 4]", "seeds = [5]"))
    cmd = [sys.executable, "-m", "planner.cli", "sweep", "--config", str(path), "--out", str(tmp_path / "o")]
    p = subprocess.run([*cmd, "--backend", "pool", "--json"], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert p.returncode == 0, p.stderr
    table = json.loads(p.stdout)["table"]
    assert [row["label"] for row in table] == ["small/static/gamma=0.9"] and table[0]["seeds"] == [5]
    bad = _write(tmp_path, "[sweep]\nmissions = []")
    p = subprocess.run([*cmd[:5], str(bad)], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and "missions" in p.stderr
