"""The README's 'Using it' block, every line run exactly as written (in a scratch folder that
looks like the repository root: .venv, missions and examples linked in).

Lines marked ``# long`` (training, the comparison, the CP-SAT optimum) are started as written
and must still be running, with nothing on stderr that looks like an error, after a few
seconds, then stop at Ctrl-C with status 130; their complete runs are covered with fewer episodes by test_training.py,
test_compare.py and test_optimum.py. ``evaluate --policy runs/hdwdrl/best.pt`` needs the
training's output: a short training run writes it there first. The export of the demo's
database needs a demo: one flies first, on its own ports.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import time
from pathlib import Path

import pytest
from conftest import ROOT

LONG_RUN_S = 6.0


def readme_block() -> tuple[str, list[str]]:
    """(the variable line, the command lines) of the README's 'Using it' bash block."""
    text = (ROOT / "README.md").read_text()
    block = re.search(r"## Using it.*?```bash\n(.*?)```", text, re.S).group(1)
    lines = [x for x in block.splitlines() if x.strip()]
    assert lines[0].startswith("P=")
    return lines[0], lines[1:]


def _strip_comment(line: str) -> str:
    return re.sub(r"\s+#.*$", "", line).strip()


@pytest.fixture
def repo_like(tmp_path: Path) -> Path:
    for name in (".venv", "missions", "examples"):
        (tmp_path / name).symlink_to(ROOT / name)
    return tmp_path


def _default_sigint() -> None:
    """In the child before bash starts: Ctrl-C as in a terminal. A suite started in the background
    (`make test-loaded &`, nohup) passes SIGINT on as ignored, and Python then keeps it ignored:
    `planner train` (which installs no handler of its own) could not be interrupted, and this
    test failed in three loaded runs until a stack dump showed its main thread waiting normally."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _bash(prefix: str, line: str, cwd: Path, **kw) -> subprocess.Popen:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen(["bash", "-c", f"{prefix}; exec {line}"], cwd=cwd, env=env, text=True,
                            start_new_session=True, preexec_fn=_default_sigint, **kw)  # fmt: skip


def _run(prefix: str, line: str, cwd: Path, timeout: float = 240) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.run(["bash", "-c", f"{prefix}; {line}"], cwd=cwd, env=env, text=True, capture_output=True,
                          timeout=timeout)  # fmt: skip


def _looks_wrong(stderr: str) -> bool:
    return bool(re.search(r"Traceback|error:|Warning", stderr))


def test_every_line_of_using_it_runs_as_written(repo_like: Path) -> None:
    """A new user pasting the README's 'Using it' lines one by one: each one works."""
    prefix, lines = readme_block()
    cwd = repo_like
    # preconditions of two lines: a trained policy at runs/hdwdrl/best.pt, and a demo's database
    pre = _run(prefix, "$P train --mission $M --method hdwdrl --episodes 20 --eval-every 10 --eval-episodes 5 "
               "--out runs/hdwdrl", cwd)  # fmt: skip
    assert pre.returncode == 0 and (cwd / "runs/hdwdrl/best.pt").exists(), pre.stderr[-2000:]
    demo = _run(prefix, "$P demo --base-port 26400 --zenoh tcp/127.0.0.1:28040", cwd)
    assert demo.returncode == 0, demo.stderr[-2000:]
    assert "export-plan --mission" in demo.stdout  # the demo says how to export what it flew
    ran = 0
    sim = None
    try:
        for line in lines:
            cmd = _strip_comment(line)
            if "# long" in line:
                out, err = cwd / "long.out", cwd / "long.err"
                with out.open("w") as o, err.open("w") as e:
                    proc = _bash(prefix, cmd, cwd, stdout=o, stderr=e)
                    try:
                        proc.wait(timeout=LONG_RUN_S)
                        pytest.fail(f"{cmd!r} ended early ({proc.returncode}): {err.read_text()[-1500:]}")
                    except subprocess.TimeoutExpired:
                        pass
                    stderr = err.read_text()
                    os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C
                    try:
                        rc = proc.wait(timeout=30)
                    except subprocess.TimeoutExpired:
                        # A second Ctrl-C, as a user would press.
                        os.killpg(proc.pid, signal.SIGINT)
                        try:
                            rc = proc.wait(timeout=30)
                        except subprocess.TimeoutExpired:
                            os.kill(proc.pid, signal.SIGUSR1)  # its threads' stacks, for the report
                            time.sleep(1.0)
                            os.killpg(proc.pid, signal.SIGKILL)
                            rc = proc.wait()
                assert not _looks_wrong(stderr), (cmd, stderr[-1500:])
                assert rc == 130, (cmd, rc, err.read_text()[-1500:])  # Ctrl-C ends it at once, status 130
                assert not _looks_wrong(err.read_text()), (cmd, err.read_text()[-1500:])  # and quietly
            elif cmd.endswith("&"):  # the simulator, in the background until the service is done
                sim = _bash(prefix, cmd[:-1].strip(), cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
                deadline = time.monotonic() + 60
                while time.monotonic() < deadline and not sim.stdout.readline().startswith("simulating"):
                    assert sim.poll() is None, "the simulator ended early"
            else:
                p = _run(prefix, cmd, cwd)
                assert p.returncode == 0, (cmd, p.stdout[-1500:], p.stderr[-1500:])
                assert "Traceback" not in p.stderr and "Warning" not in p.stderr, (cmd, p.stderr[-1500:])
                if " serve " in f" {cmd} " and sim is not None:
                    # every UAV back on the ground at its home, as the service's summary says
                    assert "landed at home: 6 of 6 vehicles" in p.stdout, (cmd, p.stdout[-1500:])
                    os.killpg(sim.pid, signal.SIGINT)
                    assert sim.wait(timeout=30) == 130
                    sim = None
            ran += 1
    finally:
        if sim is not None and sim.poll() is None:
            os.killpg(sim.pid, signal.SIGKILL)
    assert ran == len(lines) >= 15
    for db in ("paper-default", "paper-default-demo"):  # one folder per database: neither overwrites the other
        assert len(list((cwd / "runs/plans" / db).glob("paper-default-uav*.plan"))) == 6, db


def test_python_example_runs_as_written(repo_like: Path) -> None:
    """The README's PettingZoo snippet runs as written, from the repository root."""
    code = re.search(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), re.S).group(1)
    p = subprocess.run([str(ROOT / ".venv/bin/python"), "-c", code], cwd=repo_like, capture_output=True, text=True,
                       timeout=120)  # fmt: skip
    assert p.returncode == 0, p.stderr[-2000:]
