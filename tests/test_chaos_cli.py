"""`planner serve` and `planner sim` against operators' mistakes (issue 12): one service per
mission, inputs that crashed or hung, signals, and a service with nobody to talk to.

Everything runs on loopback; ports 29740-29769 (zenoh, and TCP ports nobody listens on) and
30800-30851 (a simulator) are this module's.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from conftest import MISSIONS, ROOT, wait_until

from sim_bridge.bus.contract import open_session

SMALL = str(MISSIONS / "small.toml")
_ZENOH = 29740


def planner(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "planner.cli", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout)  # fmt: skip


def start(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "planner.cli", *args], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))  # fmt: skip


def one_error_line(p: subprocess.CompletedProcess, *words: str) -> str:
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2, (p.returncode, p.stderr[-2000:])
    assert len(lines) == 1 and lines[0].startswith("planner"), p.stderr[-2000:]
    assert all(w in lines[0] for w in words), lines[0]
    return lines[0]


def serve_args(db: Path, zport: int, *extra: str) -> list[str]:
    return ["serve", "--mission", SMALL, "--db", str(db), "--zenoh", f"tcp/127.0.0.1:{zport}",
            "--vehicles", "udpout:127.0.0.1:29590", "udpout:127.0.0.1:29591", *extra]  # fmt: skip


def stop(proc: subprocess.Popen) -> tuple[int, str]:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        _, err = proc.communicate(timeout=15)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
    return proc.returncode, err


def test_a_second_service_on_the_same_database_refuses_and_fresh_deletes_nothing(tmp_path) -> None:
    """A second `planner serve` on a database another service is flying gets one line and exit 2,
    with or without --fresh; the first one's database is still there."""
    db = tmp_path / "m.sqlite"
    with open_session(listen=[f"tcp/127.0.0.1:{_ZENOH}"]):
        first = start(*serve_args(db, _ZENOH))  # no vehicles: it waits in preflight
        try:
            assert wait_until(lambda: db.exists() and Path(f"{db}.lock").exists(), 30)
            time.sleep(0.5)
            for extra in ((), ("--fresh",)):
                p = planner(*serve_args(db, _ZENOH + 1, *extra))
                one_error_line(p, "in use by another planner service", f"pid {first.pid}")
            assert db.exists() and first.poll() is None
        finally:
            stop(first)


def test_a_second_service_for_the_same_mission_on_the_zenoh_network_refuses(tmp_path) -> None:
    """Two services for one mission on the same zenoh network, on different databases: the
    second says in one line that another planner already serves the mission (exit 2)."""
    with open_session(listen=[f"tcp/127.0.0.1:{_ZENOH + 2}"]) as hub:
        first = start(*serve_args(tmp_path / "a.sqlite", _ZENOH + 2))
        try:

            def token() -> bool:
                return any(r.ok for r in hub.liveliness().get("hdw/small/alive/planner/*", timeout=1.0))

            # started (its database locked: the interpreter and imports are done, which on a busy
            # machine alone can take most of half a minute), then its token on the network (the
            # policy loaded, zenoh open: beside four busy loops and a package install, over 30 s)
            assert wait_until(lambda: Path(f"{tmp_path / 'a.sqlite'}.lock").exists(), 90)
            assert wait_until(token, 120)
            p = planner(*serve_args(tmp_path / "b.sqlite", _ZENOH + 2))
            one_error_line(p, "another planner already serves mission 'small'")
        finally:
            stop(first)


def test_with_no_peers_the_service_says_what_it_tried_within_10_s(tmp_path) -> None:
    """Nothing on the zenoh endpoint: within 10 s the operator reads which endpoint was tried and
    that no telemetry came; SIGTERM then stops the service within 2 s."""
    proc = start(*serve_args(tmp_path / "m.sqlite", _ZENOH + 3))
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stderr), daemon=True)
    reader.start()
    try:
        # the 10 s count from the service's start (its database locked), not from the interpreter's:
        # beside busy loops, Python and its imports alone took more than 10 s
        assert wait_until(lambda: Path(f"{tmp_path / 'm.sqlite'}.lock").exists(), 90), lines
        assert wait_until(lambda: any("no telemetry" in x for x in lines), 10), lines
        said = next(x for x in lines if "no telemetry" in x)
        assert f"tcp/127.0.0.1:{_ZENOH + 3}" in said, said
        t1 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=10)
        assert time.monotonic() - t1 < 2.0
    finally:
        stop(proc)


def _mission_file(tmp_path: Path, old: str, new: str) -> str:
    """small.toml with one line changed (text, so the file stays as an operator would edit it)."""
    text = (MISSIONS / "small.toml").read_text()
    assert old in text
    path = tmp_path / "m.toml"
    path.write_text(text.replace(old, new, 1))
    return str(path)


@pytest.mark.parametrize("name", ["bad*name", "", "a/b", "x y", "$weird"])
def test_a_mission_name_that_is_not_a_key_is_refused(tmp_path, name: str) -> None:
    """A mission name zenoh cannot carry in a key (``*``, ``/``, empty, ...) is refused by the
    mission validator in one line, before anything starts."""
    path = _mission_file(tmp_path, 'name = "small"', f"name = {name!r}".replace("'", '"'))
    one_error_line(planner("bound", "--mission", path), "name")


def test_a_mission_too_large_to_simulate_is_refused_within_seconds(tmp_path) -> None:
    """100,000 users: the validator says so at once instead of `planner sim` spending minutes."""
    path = _mission_file(tmp_path, "count = 10\n", "count = 100000\n")
    t0 = time.monotonic()
    one_error_line(planner("sim", "--mission", path, "--zenoh", f"tcp/127.0.0.1:{_ZENOH + 4}"), "users")
    assert time.monotonic() - t0 < 10


@pytest.mark.parametrize(
    "args, words",
    [
        (["--db", "/etc/hostname/x.sqlite"], ["/etc/hostname/x.sqlite"]),
        (["--vehicles", "udpout:127.0.0.1:70000", "udpout:127.0.0.1:1"], ["70000"]),
        (["--vehicles", "notaconnection", "udpout:127.0.0.1:1"], ["notaconnection"]),
        (["--speedup", "inf"], ["--speedup"]),
        (["--speedup", "1e-300"], ["--speedup"]),
        # nothing listens on these TCP ports (this module's own range): pymavlink's retries, then one line
        (["--vehicles", "tcp:127.0.0.1:29760", "tcp:127.0.0.1:29761"], ["vehicle 1", "tcp:127.0.0.1:29760", "refused"]),
        (["--vehicles", "/dev/ttyNOPE0", "/dev/ttyNOPE1"], ["vehicle 1", "/dev/ttyNOPE0"]),
        (["--db", "{tmp}/never.sqlite", "--resume"], ["--resume", "never.sqlite", "does not exist"]),
    ],
)  # fmt: skip
def test_bad_serve_inputs_get_one_line(tmp_path, args: list[str], words: list[str]) -> None:
    """Inputs that crashed or were accepted: an unwritable --db, a port above 65535, a connection
    string that is not one, an infinite or vanishing --speedup, a TCP vehicle nobody serves, a
    serial device that is not there, --resume of a database that does not exist (it used to
    start a fresh one silently): one line, exit 2."""
    args = [a.format(tmp=tmp_path) for a in args]
    base = ["serve", "--mission", SMALL, "--zenoh", f"tcp/127.0.0.1:{_ZENOH + 5}"]
    if "--db" not in args:
        base += ["--db", str(tmp_path / "m.sqlite")]
    one_error_line(planner(*base, *args), *words)


def test_a_bridge_to_a_vehicle_nobody_serves_gets_one_line() -> None:
    """`planner bridge` to a TCP vehicle with nothing listening: one line naming it, exit 2 (it
    used to print a traceback per thread, then hang)."""
    p = planner("bridge", "--mission", SMALL, "--vehicles", "tcp:127.0.0.1:29762", "--zenoh-listen",
                f"tcp/127.0.0.1:{_ZENOH + 8}", timeout=30)  # fmt: skip
    one_error_line(p, "tcp:127.0.0.1:29762", "refused")


@pytest.mark.parametrize(
    "args, words",
    [
        (["export-plan", "--out", "/proc/nope"], ["--out /proc/nope", "cannot be created"]),
        (["export-plan", "--out", "{file}"], ["not a folder"]),
        (["demo", "--out", "/proc/nope"], ["--out /proc/nope"]),
        (["train", "--method", "hdwdrl", "--episodes", "3", "--out", "/proc/nope"], ["--out /proc/nope"]),
        (["optimum", "--out", "/proc/nope/x.json"], ["/proc/nope"]),
        (["evaluate", "--policy", "{tmp}/garbage.pt", "--episodes", "1"], ["garbage.pt", "not a usable checkpoint"]),
    ],
)  # fmt: skip
def test_outputs_and_checkpoints_that_cannot_work_get_one_line_before_any_work(
    tmp_path, args: list[str], words: list[str]
) -> None:
    """An --out folder that cannot be made or is a file, on every command that writes one (a
    training used to find out after 46 s), and a checkpoint that is not one (it used to be
    reported as a missing .json): one line, exit 2, in seconds."""
    (tmp_path / "afile").write_text("not a folder")
    (tmp_path / "garbage.pt").write_bytes(os.urandom(2000))
    args = [a.format(tmp=tmp_path, file=tmp_path / "afile") for a in args]
    t0 = time.monotonic()
    one_error_line(planner(*args[:1], "--mission", SMALL, *args[1:]), *words)
    assert time.monotonic() - t0 < 30


@pytest.mark.parametrize(
    "args, words",
    [
        (["--endpoint", "notanendpoint"], ["--endpoint", "notanendpoint"]),
        (["--sites", "tcp/127.0.0.1:7501", "tcp/127.0.0.1:70000"], ["--sites", "70000"]),
        (["--out", "/etc/hostname/auth"], ["/etc/hostname/auth"]),
    ],
)
def test_bad_zenoh_auth_inputs_get_one_line(tmp_path, args: list[str], words: list[str]) -> None:
    """An endpoint that is not one, a port above 65535, a folder that cannot be made: one line,
    exit 2, nothing written."""
    base = ["zenoh-auth", "--mission", SMALL]
    if "--out" not in args:
        base += ["--out", str(tmp_path / "auth")]
    one_error_line(planner(*base, *args), *words)
    assert not (tmp_path / "auth").exists()


def test_sim_speedup_must_be_finite_and_sensible() -> None:
    for v in ("inf", "nan", "1e-300"):
        one_error_line(planner("sim", "--mission", SMALL, "--speedup", v), "--speedup")


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_sim_stops_within_2_s_of_a_signal(sig: int) -> None:
    """Ctrl-C or a service manager's SIGTERM: `planner sim` closes its vehicles, users and
    zenoh session and exits within 2 s."""
    proc = subprocess.Popen([sys.executable, "-m", "planner.cli", "sim", "--mission", SMALL, "--speedup", "20",
                             "--base-port", "30800", "--base-client-port", "30850",
                             "--zenoh", f"tcp/127.0.0.1:{_ZENOH + 6 + (sig == signal.SIGTERM)}"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)  # fmt: skip
    try:
        lines: list[str] = []
        threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True).start()
        assert wait_until(lambda: any(x.startswith("t ") for x in lines), 30), lines
        t0 = time.monotonic()
        proc.send_signal(sig)
        proc.wait(timeout=10)
        assert time.monotonic() - t0 < 2.0
        assert proc.returncode in (0, 130)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def _marked(mark: str) -> list[int]:
    """Processes whose environment carries ``mark`` (a command and every child it started)."""
    pids = []
    for d in Path("/proc").iterdir():
        try:
            if d.name.isdigit() and mark.encode() in (d / "environ").read_bytes():
                pids.append(int(d.name))
        except OSError:
            pass
    return pids


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGKILL])
def test_train_stops_with_its_workers_within_2_s_of_a_signal(tmp_path, sig: int) -> None:
    """`planner train` (two seeds on the process pool) ends within 2 s of Ctrl-C or SIGTERM with
    status 130, and leaves no worker training on: SIGTERM used to end the parent alone, and a
    signal that came while the second worker was starting left that worker (and the forkserver)
    behind. After SIGKILL, which the parent cannot handle, the workers end by themselves."""
    mark = f"HDWDRL_TEST_MARK={os.getpid()}-{sig}-{time.monotonic_ns()}"
    env = dict(os.environ, HDWDRL_TEST_MARK=mark.split("=", 1)[1])
    p = subprocess.Popen([sys.executable, "-m", "planner.cli", "train", "--mission", str(MISSIONS / "small.toml"),
                          "--method", "hdwdrl", "--out", str(tmp_path / "run")], cwd=ROOT, env=env,
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # fmt: skip
    try:
        # the workers have started when more than the parent (and the forkserver) carry the mark
        assert wait_until(lambda: len(_marked(mark)) >= 4, 60.0), "the workers did not start"
        t0 = time.monotonic()
        p.send_signal(sig)
        assert p.wait(timeout=10) == (-signal.SIGKILL if sig == signal.SIGKILL else 130)
        assert time.monotonic() - t0 < 2.0
        assert wait_until(lambda: not _marked(mark), 5.0), f"left running: {_marked(mark)}"
    finally:
        for pid in [p.pid, *_marked(mark)]:
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGKILL)
