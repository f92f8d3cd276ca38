"""The command line's conventions: version, help with defaults, one validation per flag, JSON for
scripts, exit codes, one-line errors, the service's log, missions shipped with the package."""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import zipfile

import pytest
from conftest import MISSIONS, ROOT, wait_for_slot
from test_service import serve

from planner.cli import build_parser

SMALL = str(MISSIONS / "small.toml")


def planner(*args: str, cwd=ROOT, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "planner.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=cwd)  # fmt: skip


def _subcommands() -> dict[str, argparse.ArgumentParser]:
    p = build_parser()
    sub = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction))
    return dict(sub.choices)


def test_version() -> None:
    """`planner --version` prints the package version."""
    p = planner("--version")
    assert p.returncode == 0 and re.fullmatch(r"planner \d+\.\d+\.\d+\S*\n", p.stdout), p.stdout


def test_every_flag_has_help_and_shows_its_default() -> None:
    """`planner CMD --help` explains every flag, and shows the default of each that has one."""
    for name, sp in _subcommands().items():
        text = sp.format_help()
        for a in sp._actions:
            if isinstance(a, argparse._HelpAction):
                continue
            assert a.help, f"{name} {a.option_strings or a.dest}: no help text"
            if a.option_strings and not (a.default is None or a.default is False or a.default == []):
                assert "default" in sp._get_formatter()._get_help_string(a), (name, a.option_strings)
        # a sweep names them in its file; a router serves any; generate makes them
        assert "--mission" in text or name in ("sweep", "router", "generate")


def test_every_command_on_zenoh_takes_a_zenoh_configuration() -> None:
    """The README's convention: a command that opens zenoh (`--zenoh ENDPOINT`) also takes
    `--zenoh-config FILE` (a router, TLS), demo included."""
    on_zenoh = {n: {o for a in sp._actions for o in a.option_strings} for n, sp in _subcommands().items()}
    on_zenoh = {n: flags for n, flags in on_zenoh.items() if "--zenoh" in flags}
    assert {"sim", "serve", "demo", "bridge"} <= set(on_zenoh)
    assert [n for n, flags in on_zenoh.items() if "--zenoh-config" not in flags] == []


def test_a_flag_is_validated_the_same_on_every_command() -> None:
    """A flag several commands share (--seed, --episodes, --eval-every, ...) accepts and refuses the
    same values everywhere: `--eval-every 0` means 'never' on train and on compare alike."""
    types: dict[str, set] = {}
    for sp in _subcommands().values():
        for a in sp._actions:
            for flag in a.option_strings:
                types.setdefault(flag, set()).add(a.type)
    shared = {f: t for f, t in types.items() if len(t) > 1}
    assert shared == {}, shared
    p = build_parser()
    for cmd in (["train", "--method", "hdwdrl", "--out", "x"], ["compare"]):
        args = p.parse_args([cmd[0], "--mission", SMALL, *cmd[1:], "--eval-every", "0"])
        assert args.eval_every == 0
    for cmd in (["train", "--method", "hdwdrl", "--out", "x"], ["compare"]):
        bad = planner(*cmd, "--mission", SMALL, "--eval-every", "-1")
        assert bad.returncode == 2 and "--eval-every: must not be negative" in bad.stderr, bad.stderr


def test_json_for_scripts(tmp_path) -> None:
    """train, compare and export-plan print one JSON object with --json (as evaluate, serve, bound do)."""
    tr = planner("train", "--mission", SMALL, "--method", "hdwdrl", "--episodes", "3", "--eval-every", "0",
                 "--out", str(tmp_path / "t"), "--json")  # fmt: skip
    assert tr.returncode == 0, tr.stderr
    t = json.loads(tr.stdout)
    assert t["method"] == "hdwdrl" and t["episodes"] == 3 and os.path.exists(t["checkpoint"])
    cp = planner("compare", "--mission", SMALL, "--seeds", "1", "--episodes", "3", "--methods", "static",
                 "--jobs", "1", "--backend", "pool", "--out", str(tmp_path / "c"), "--json")  # fmt: skip
    assert cp.returncode == 0, cp.stderr
    c = json.loads(cp.stdout)
    assert c["seeds"] == 1 and [m["method"] for m in c["methods"]] == ["static"] and "lawnmower" in c["reference"]
    ex = planner("export-plan", "--mission", SMALL, "--method", "greedy", "--out", str(tmp_path / "p"), "--json")
    assert ex.returncode == 0, ex.stderr
    assert len(json.loads(ex.stdout)["plans"]) == 2


def test_a_reader_that_leaves_the_pipe_early_gets_no_traceback() -> None:
    """`planner bound --mission small | true`: the reader is gone before anything is written; the
    command ends quietly with SIGPIPE's status, as shell tools do, not with a BrokenPipeError."""
    cmd = f'{sys.executable} -m planner.cli bound --mission {SMALL} --json | true; echo "rc=${{PIPESTATUS[0]}}" >&2'
    p = subprocess.run(["bash", "-c", cmd], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert "Traceback" not in p.stderr and "BrokenPipe" not in p.stderr, p.stderr
    assert "rc=141" in p.stderr, p.stderr


def test_compare_with_one_seed_reads_cleanly(tmp_path) -> None:
    """`compare --seeds 1`: '1 seed', a value without '+-', no numpy warnings, no 'nan'."""
    # The pool, not a local Ray (tests/test_sweep.py runs Ray): Ray's start-up on a busy
    # 2-core machine took minutes, and this test is about the output.
    p = planner("compare", "--mission", SMALL, "--seeds", "1", "--episodes", "4", "--eval-every", "2",
                "--methods", "static", "--jobs", "1", "--backend", "pool", "--out", str(tmp_path))  # fmt: skip
    assert p.returncode == 0, p.stderr
    assert "1 seed x 4 episodes" in p.stdout and "1 seeds" not in p.stdout
    assert "Warning" not in p.stderr and "Mean of empty slice" not in p.stderr
    assert "nan" not in p.stdout.split("\n| lower bound")[0]
    static = next(x for x in p.stdout.splitlines() if x.startswith("| static |"))
    assert "+-" not in static


@pytest.fixture
def busy_port():
    """A loopback TCP port someone else is listening on."""
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen()
    yield s.getsockname()[1]
    s.close()


@pytest.mark.parametrize(
    "args",
    [
        ["sim", "--base-port", "26700", "--base-client-port", "26800", "--zenoh", "tcp/127.0.0.1:{port}"],
        ["serve", "--zenoh-listen", "tcp/127.0.0.1:{port}", "--db", "{tmp}/s.sqlite"],
        ["demo", "--base-port", "26750", "--zenoh", "tcp/127.0.0.1:{port}", "--out", "{tmp}"],
    ],
)
def test_zenoh_port_in_use_is_one_line(args: list[str], busy_port: int, tmp_path) -> None:
    """A zenoh port already in use: one line saying so, exit 2 (no zenoh traceback, nothing left running)."""
    p = planner(*[a.format(port=busy_port, tmp=tmp_path) for a in args], "--mission", SMALL)
    assert p.returncode == 2, p.stdout + p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and f"127.0.0.1:{busy_port} is already in use" in lines[0], p.stderr


def test_mission_by_name_outside_the_repository(tmp_path) -> None:
    """`--mission paper-default` (or the README's `missions/paper-default.toml`) works from any
    folder: the missions ship with the package."""
    for name in ("paper-default", "missions/paper-default.toml"):
        p = planner("bound", "--mission", name, "--json", cwd=tmp_path)
        assert p.returncode == 0, p.stderr
        assert json.loads(p.stdout)["completion_slots"] == 15
    p = planner("bound", "--mission", "nope", cwd=tmp_path)
    assert p.returncode == 2 and "shipped missions: " in p.stderr and "paper-default" in p.stderr


def test_wheel_carries_the_missions(tmp_path) -> None:
    """The built wheel contains every mission file (package data sim_bridge/missions)."""
    src = tmp_path / "src"  # a copy: building in the checkout would leave build/ behind
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    for name in ("planner", "policies", "sim_bridge", "missions"):
        shutil.copytree(ROOT / name, src / name, ignore=shutil.ignore_patterns("__pycache__"))
    p = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                        str(tmp_path), str(src)], capture_output=True, text=True, timeout=300)  # fmt: skip
    assert p.returncode == 0, p.stderr[-2000:]
    (wheel,) = tmp_path.glob("hdwdrl_planner-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for m in MISSIONS.glob("*.toml"):
        assert f"sim_bridge/missions/{m.name}" in names


_STATUS = re.compile(r"^\S+ \S+ INFO planner: slot +(\d+)  C [\d.]+  R [\d.]+  airborne \d/2  lost \S+  "
                     r"users left \d+  decision [\d.]+ ms$", re.M)  # fmt: skip


@pytest.mark.parametrize(
    ("sim_small", "flag"),
    [((26000, 28000, 0), None), ((26050, 28005, 0), "-q"), ((26100, 28010, 0), "-v")],
    indirect=["sim_small"],
)
def test_serve_logs_a_status_line_per_slot(sim_small, flag: str | None, tmp_path) -> None:
    """`planner serve` prints, at INFO, one status line per slot (slot, C, R, airborne/lost
    vehicles, users left, decision ms) with its level; `-q` only warnings, `-v` also debug."""
    base, zport, _ = sim_small
    proc = serve(SMALL, base, zport, tmp_path / "m.sqlite", *([flag] if flag else []))
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err[-2000:]
    summary = json.loads(out.strip().splitlines()[-1])
    slots = [int(s) for s in _STATUS.findall(err)]
    if flag == "-q":
        assert slots == [] and " INFO " not in err and " DEBUG " not in err
        return
    assert slots == list(range(len(slots))) and len(slots) >= summary["completion_slot"]
    assert (" DEBUG planner: slot 1: vehicle 1 move" in err) == (flag == "-v")


@pytest.mark.parametrize("sim_small", [(26150, 28015, 0)], indirect=True)
def test_serve_stops_on_ctrl_c_with_130(sim_small, tmp_path) -> None:
    """Ctrl-C during a mission: the fleet is sent home as 'stopped by the operator' (not 'mission
    complete', no 'no slot from the simulator'), and serve exits 130."""
    base, zport, _ = sim_small
    db = tmp_path / "m.sqlite"
    proc = serve(SMALL, base, zport, db)
    try:
        assert wait_for_slot(db, 2)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err[-2000:]
    assert "return to launch (stopped by the operator)" in err
    assert "no slot from the simulator" not in err and "mission complete" not in err


@pytest.mark.parametrize("config", [False, True], ids=["own-passwords", "zenoh-config"])
def test_demo_json_with_a_reference_planner(tmp_path, config: bool) -> None:
    """`planner demo --method greedy --json` flies the greedy planner end to end and prints one
    JSON object: the summary, where the flight plot and the database are. With `--zenoh-config
    FILE` (a router's, TLS) both sides open zenoh by that file instead of the demo's own
    passwords, and the demo writes none."""
    extra = []
    if config:
        (tmp_path / "peer.json5").write_text('{ mode: "peer", scouting: { multicast: { enabled: false } } }\n')
        extra = ["--zenoh-config", str(tmp_path / "peer.json5")]
    p = planner("demo", "--mission", "small", "--method", "greedy", "--base-port", "26200", "--zenoh",
                "tcp/127.0.0.1:28020", "--out", str(tmp_path), "--json", "-q", *extra, timeout=240)  # fmt: skip
    assert p.returncode == 0, p.stdout + p.stderr[-2000:]
    out = json.loads(p.stdout)
    assert out["success"] and out["mission"] == "small"
    assert os.path.getsize(out["flight_plot"]) > 10_000 and os.path.exists(out["database"])
    assert " INFO " not in p.stderr  # -q
    assert (tmp_path / "zenoh-auth").exists() != config
