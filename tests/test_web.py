"""The live view of a served mission (planner serve / demo --web PORT), in a real browser."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.request

import pytest
from conftest import MISSIONS, ROOT

from planner.demo import stop_process
from planner.web import LiveView

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def _snap(slot: int, c: float) -> dict:
    return {"mission": "m", "slot": slot, "grid": [2, 2], "cell_m": 100.0, "captured": "1000", "coverage": c,
            "communication": 0.5, "rho_c": 0.8, "rho_r": 0.98, "uavs": [], "users": [], "decision_ms": 0.4}  # fmt: skip


def _get(url: str, timeout: float = 5.0) -> bytes:
    with urllib.request.urlopen(url, timeout=timeout) as r:
        return r.read()


def test_live_view_serves_the_latest_slot_and_streams_each_new_one() -> None:
    """/state has the latest slot and the C/R history; /events pushes one event per slot; / is the page."""
    with LiveView(28110) as view:
        assert json.loads(_get(view.url + "state")) == {"slot": None}
        view.publish(_snap(1, 0.1))
        stream = urllib.request.urlopen(view.url + "events", timeout=10)
        first = [stream.readline().decode() for _ in range(2)]
        assert first[0] == "event: snapshot\n" and json.loads(first[1][len("data: ") :])["slot"] == 1
        stream.readline()  # the blank line that ends an event
        view.publish(_snap(2, 0.3))
        second = [stream.readline().decode() for _ in range(2)]
        assert json.loads(second[1][len("data: ") :])["slot"] == 2
        stream.close()
        state = json.loads(_get(view.url + "state"))
        assert state["slot"] == 2 and state["history"] == [[1, 0.1, 0.5], [2, 0.3, 0.5]]
        page = _get(view.url).decode()
        assert 'id="slot"' in page and "EventSource" in page


def test_a_taken_web_port_is_one_line() -> None:
    """`planner demo --web PORT` on a port in use: one line naming it, exit 2, before anything flies."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 28111))
        s.listen()
        p = subprocess.run([sys.executable, "-m", "planner.cli", "demo", "--mission", "small", "--web", "28111"],
                           cwd=ROOT, capture_output=True, text=True, timeout=60)  # fmt: skip
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and "28111" in p.stderr


@pytest.mark.skipif(CHROMIUM is None, reason="no chromium (Debian: apt install chromium)")
def test_the_page_shows_the_current_slot_in_a_headless_browser(tmp_path) -> None:
    """During a demo, headless Chromium loads the page, runs its script and shows the slot the
    service is at: the DOM's #slot reads 'slot N' with N no older than /state when we asked."""
    port = 28112
    cmd = [sys.executable, "-m", "planner.cli", "demo", "--mission", str(MISSIONS / "small.toml"), "--web",
           str(port), "--base-port", "26960", "--zenoh", "tcp/127.0.0.1:28113", "--out", str(tmp_path),
           "--speedup", "20"]  # fmt: skip
    demo = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))  # fmt: skip
    url = f"http://127.0.0.1:{port}/"
    try:
        slot, end = None, time.monotonic() + 120
        while time.monotonic() < end and (slot is None or slot < 2):
            with contextlib.suppress(OSError):  # not serving yet
                slot = json.loads(_get(url + "state", 2.0))["slot"]
            time.sleep(0.2)
        assert slot is not None and slot >= 2
        dom = subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--virtual-time-budget=3000",
                              "--dump-dom", url], capture_output=True, text=True, timeout=60).stdout  # fmt: skip
        shown = dom.split('id="slot">', 1)[1].split("<", 1)[0]
        assert shown.startswith("slot ") and int(shown.split()[1]) >= slot, shown
        assert "<tr><td>1</td>" in dom and "<tr><td>2</td>" in dom  # a status row per vehicle
    finally:
        stop_process(demo)
