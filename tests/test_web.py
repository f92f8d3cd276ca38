"""The live view of a served mission (planner serve / demo --web PORT) and the report of a stored
one (planner report), in a real browser: headless Chromium loads the page, runs plotly.js and its
script, and the tests read the DOM it built.

Without Chromium the browser tests skip, except where ``HDWDRL_REQUIRE_BROWSER`` is set (CI's
``.ci/run`` installs Debian's chromium and sets it): there a missing browser is a failure. With
``HDWDRL_SCREENSHOTS=DIR`` the demo's screenshots (take-off, mid-mission, landed) are kept there
(docs/results/live-*.png were made so).

Ports: 28110-28119 (web, zenoh, tiles), 41730-41731 (the demo's vehicles; their other links by
port_layout, 41180-42431).
"""

from __future__ import annotations

import html
import json
import math
import os
import re
import shutil
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest
from conftest import MISSIONS, ROOT

from planner.demo import stop_process
from planner.web import PHASES, LiveView, axis_ticks, nice_step, tile_layer
from sim_bridge.world.geo import LocalFrame

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.fixture(scope="module")
def browser() -> str:
    if CHROMIUM is None:
        if os.environ.get("HDWDRL_REQUIRE_BROWSER"):
            pytest.fail("HDWDRL_REQUIRE_BROWSER is set but there is no chromium (Debian: apt install chromium)")
        pytest.skip("no chromium (Debian: apt install chromium)")
    return CHROMIUM


def _chromium(browser: str, url: str, *, screenshot: Path | None = None) -> str:
    """The DOM of ``url`` once the page has loaded and drawn (or a screenshot of it). A virtual
    time budget waits for every fetch and script however busy the machine is, so only pages
    that end their fetches can be looked at so: the live page with ``?still`` (no event stream)
    and the report."""
    shot = [f"--screenshot={screenshot}", "--window-size=1250,960", "--hide-scrollbars"]
    what = shot if screenshot else ["--dump-dom"]
    p = subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                        "--virtual-time-budget=5000", *what, url], capture_output=True, text=True,
                       timeout=120)  # fmt: skip
    return p.stdout


def _get(url: str, timeout: float = 5.0) -> bytes:
    with urllib.request.urlopen(url, timeout=timeout) as r:
        return r.read()


def _snap(slot: int, c: float) -> dict:
    return {"mission": "m", "slot": slot, "grid": [2, 2], "cell_m": 100.0, "captured": "1000", "coverage": c,
            "communication": 0.5, "rho_c": 0.8, "rho_r": 0.98, "uavs": [], "users": [], "decision_ms": 0.4}  # fmt: skip


def _texts(dom: str, cls: str) -> list[str]:
    """The texts plotly drew for elements of class ``cls`` (axis ticks, legend entries): the
    ``data-unformatted`` of the element, or of the first <text> inside it."""
    found = re.finditer(rf'class="{cls}"[^>]*?>?(?:<text)?[^>]*?data-unformatted="([^"]*)"', dom)
    return [html.unescape(m.group(1)) for m in found]


def test_live_view_serves_the_latest_slot_and_streams_each_new_one() -> None:
    """/state has the latest slot and the C/R history; /events pushes one event per slot; / is the
    page, and /plotly.min.js the bundled plotly.js (no internet needed)."""
    with LiveView(28110) as view:
        assert json.loads(_get(view.url + "state")) == {"slot": None, "phase": None}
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
        assert 'id="slot"' in page and "EventSource" in page and '<script src="/plotly.min.js">' in page
        js = _get(view.url + "plotly.min.js")
        assert len(js) > 1_000_000 and b"plotly.js" in js[:2000]


def test_the_map_axes_are_metres_with_their_latitude_and_longitude() -> None:
    """Ticks every round number of metres (1, 2 or 5 times a power of ten), each with the
    longitude (x) or latitude (y) of that distance from the grid's corner, to the label's five
    decimals: 100 m east at 47.4 N is 0.00133 degrees of longitude on WGS84 (prime vertical radius
    6,389.7 km), 100 m north 0.00090 of latitude (111.18 km a degree there)."""
    assert [nice_step(s) for s in (500, 900, 2000, 7, 0.3)] == [100, 200, 500, 2, 0.1]
    frame = LocalFrame(47.4, 8.5)
    ticks = axis_ticks(frame, 500.0, 300.0)
    assert ticks["x"][0] == [0, 100, 200, 300, 400, 500] and ticks["y"][0] == [0, 100, 200, 300]
    lon100 = float(ticks["x"][1][1].split("<br>")[1].rstrip("°E"))
    n = 6_378_137 / math.sqrt(1 - 0.00669438 * math.sin(math.radians(47.4)) ** 2)  # WGS84 prime vertical
    assert lon100 - 8.5 == pytest.approx(math.degrees(100 / (n * math.cos(math.radians(47.4)))), abs=1e-5)
    lat100 = float(ticks["y"][1][1].split("<br>")[1].rstrip("°N"))
    assert lat100 - 47.4 == pytest.approx(100 / 111_180, abs=1e-5)  # a degree of latitude there: 111.18 km
    west = axis_ticks(LocalFrame(-33.9, -70.6), 500.0, 300.0)
    assert west["x"][1][0].endswith("°W") and west["y"][1][0].endswith("°S")


def test_the_tiles_cover_the_whole_area() -> None:
    """The tile layer is the Web Mercator tiles over the area at about four across, placed in the
    local frame: together they cover every corner of it, and each tile is square to 1 %."""
    frame = LocalFrame(47.4, 8.5)
    tiles = tile_layer("http://t/{z}/{x}/{y}.png", frame, 2000.0, 1200.0)
    assert 4 <= len(tiles) <= 30
    for x, y in ((0, 0), (2000, 0), (0, 1200), (2000, 1200), (1000, 600)):
        assert any(t["x"] <= x <= t["x"] + t["sizex"] and t["y"] - t["sizey"] <= y <= t["y"] for t in tiles), (x, y)
    for t in tiles:
        assert t["sizex"] == pytest.approx(t["sizey"], rel=0.01)
        assert re.fullmatch(r"http://t/\d+/\d+/\d+\.png", t["source"])


def test_a_taken_web_port_is_one_line() -> None:
    """`planner demo --web PORT` on a port in use: one line naming it, exit 2, before anything flies."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 28111))
        s.listen()
        p = subprocess.run([sys.executable, "-m", "planner.cli", "demo", "--mission", "small", "--web", "28111"],
                           cwd=ROOT, capture_output=True, text=True, timeout=60)  # fmt: skip
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and "28111" in p.stderr


def test_an_unreachable_tile_url_is_one_line() -> None:
    """`--web-tiles` that does not answer, lacks {z}/{x}/{y}, or comes without --web: one line,
    exit 2, in seconds, nothing flown."""
    with socket.socket() as s:  # a port that refuses: bound, never listening
        s.bind(("127.0.0.1", 0))
        dead = s.getsockname()[1]
        cases = {
            "cannot fetch": ["--web", "28115", "--web-tiles", f"http://127.0.0.1:{dead}/{{z}}/{{x}}/{{y}}.png"],
            "needs {z}": ["--web", "28115", "--web-tiles", "http://127.0.0.1/tiles.png"],
            "give --web": ["--web-tiles", "http://127.0.0.1/{z}/{x}/{y}.png"],
        }
        for why, extra in cases.items():
            t0 = time.monotonic()
            p = subprocess.run([sys.executable, "-m", "planner.cli", "demo", "--mission", "small", *extra],
                               cwd=ROOT, capture_output=True, text=True, timeout=60)  # fmt: skip
            assert p.returncode == 2, (why, p.stderr)
            assert len(p.stderr.strip().splitlines()) == 1 and why in p.stderr, p.stderr
            assert time.monotonic() - t0 < 30


class _Tiles:
    """A tile server on loopback: one small PNG for every path, and the paths asked for."""

    def __init__(self, port: int) -> None:
        import io

        from PIL import Image, ImageDraw

        tile = Image.new("RGB", (256, 256), (236, 240, 228))  # a pale map with each tile's edge drawn
        ImageDraw.Draw(tile).rectangle((0, 0, 255, 255), outline=(150, 160, 140))
        buf = io.BytesIO()
        tile.save(buf, "PNG")
        self.PNG = buf.getvalue()
        self.asked: list[str] = []
        tiles = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args) -> None:
                pass

            def do_GET(self) -> None:
                tiles.asked.append(self.path)
                self.send_response(200)
                self.send_header("Content-Type", "image/png")
                self.send_header("Content-Length", str(len(tiles.PNG)))
                self.end_headers()
                self.wfile.write(tiles.PNG)

        self.server = ThreadingHTTPServer(("127.0.0.1", port), Handler)
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture(scope="module")
def flown(browser, tmp_path_factory):
    """One demo of the small mission with `--web` at 3x (about 20 s of mission: time for a
    browser to start mid-mission beside busy loops), watched from outside:
    /state polled ten times a second (the phases seen, in order), and the page in Chromium at
    take-off, mid-mission and after landing (its DOM; a screenshot too with
    HDWDRL_SCREENSHOTS). Then Ctrl-C."""
    out = tmp_path_factory.mktemp("web")
    port = 28112
    url = f"http://127.0.0.1:{port}/"
    cmd = [sys.executable, "-m", "planner.cli", "demo", "--mission", str(MISSIONS / "small.toml"), "--web", str(port),
           "--base-port", "41730", "--zenoh", "tcp/127.0.0.1:28113", "--out", str(out), "--speedup", "3"]  # fmt: skip
    demo = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))  # fmt: skip
    seen: list[str] = []
    doms: dict[str, str] = {}
    shots: dict[str, Path] = {}
    states: dict[str, dict] = {}

    keep = os.environ.get("HDWDRL_SCREENSHOTS")

    def look(name: str, state: dict) -> None:
        # The DOM (what the assertions read), then, for the docs, the picture: on a busy machine
        # each browser start takes seconds, and the phase must still be the one asked for.
        doms[name] = _chromium(browser, url + "?still")
        states[name] = state
        if keep:
            shots[name] = out / f"live-{name}.png"
            _chromium(browser, url + "?still", screenshot=shots[name])

    try:
        end = time.monotonic() + 240
        while time.monotonic() < end and demo.poll() is None:
            try:
                s = json.loads(_get(url + "state", 2.0))
            except OSError:  # not serving yet
                time.sleep(0.1)
                continue
            phase = s.get("phase")
            if phase and (not seen or seen[-1] != phase):
                seen.append(phase)
            if phase == "take-off" and "take-off" not in doms:
                look("take-off", s)
            elif phase == "mission" and (s.get("slot") or 0) >= 2 and "mission" not in doms:
                look("mission", s)
            elif phase == "landed":
                time.sleep(1.0)
                look("landed", s)
                break
            time.sleep(0.1)
        alive_after_landing = demo.poll() is None
        page_after_landing = _get(url).decode() if alive_after_landing else ""
    finally:
        output = stop_process(demo, timeout=30)
    if keep:
        Path(keep).mkdir(parents=True, exist_ok=True)
        for p in shots.values():
            if p.exists():
                shutil.copy(p, Path(keep) / p.name)
    return {"seen": seen, "doms": doms, "shots": shots, "states": states, "alive": alive_after_landing,
            "page": page_after_landing, "output": output, "code": demo.returncode, "out": out}  # fmt: skip


def test_the_live_view_shows_each_phase_as_it_happens(flown) -> None:
    """An operator with the page open sees pre-flight, take-off, mission, homecoming and landed,
    in that order, each when it happens (the page is never blank while the fleet arms)."""
    assert flown["seen"] == list(PHASES), (flown["seen"], flown["output"][-3000:])
    assert {"take-off", "mission", "landed"} <= set(flown["doms"])
    assert all('id="map"' in dom and "plotly" in dom for dom in flown["doms"].values())  # drawn at each
    for name, shot in flown["shots"].items():  # with HDWDRL_SCREENSHOTS (docs/results/live-*.png)
        assert shot.stat().st_size > 20_000, name  # a picture, not an empty page


def test_mid_mission_the_page_shows_map_vehicles_and_curves(flown) -> None:
    """Mid-mission the page shows: the slot, the phase highlighted, the map with latitude and
    longitude under its metre ticks, a scale bar, one legend entry per UAV, homes, users,
    commanded targets, C(t) and R(t) with their values and
    thresholds, and a row per vehicle with its true flight mode (PX4's guided go-to is Hold)."""
    dom, state = flown["doms"]["mission"], flown["states"]["mission"]
    slot = int(dom.split('id="slot">', 1)[1].split("<", 1)[0].split()[1])
    assert slot >= state["slot"] >= 2
    assert '<span class="now">mission</span>' in dom and '<span class="done">take-off</span>' in dom
    xticks, yticks = _texts(dom, "xtick"), _texts(dom, "ytick")
    assert any("°E" in t for t in xticks) and any("°N" in t for t in yticks), (xticks, yticks)
    legend = _texts(dom, "legendtext")
    for name in ("UAV 1", "UAV 2", "homes", "users", "launch cell"):
        assert name in legend, legend
    assert re.search(r"C\(t\) 0\.\d{3}", dom) and re.search(r"R\(t\) 0?\.?\d", dom)
    assert "rho_c 0.8" in dom and re.search(r">\d+ m<", dom)  # thresholds; the scale bar's label
    rows = re.findall(r'<tr data-sysid="(\d)"><td>.*?</td><td>([^<]*)</td>', dom)
    assert [r[0] for r in rows] == ["1", "2"] and all(r[1].startswith(("hold", "takeoff")) for r in rows), rows
    assert "commanded target" in legend or not any(u["airborne"] for u in state["uavs"])


def test_the_map_lies_over_the_operators_tiles(flown, browser) -> None:
    """With a tile URL (`--web-tiles`), checked by fetching one tile first, the browser draws
    the area's tiles under the cells: the page holds them as map images and the tile server
    sees the browser ask for them."""
    from planner.report import snapshots_from_db
    from planner.web import check_tiles
    from sim_bridge.world.geo import Grid
    from sim_bridge.world.mission import load_mission

    small = load_mission(MISSIONS / "small.toml")
    a, tiles = small.area, _Tiles(28114)
    try:
        layer = check_tiles("http://127.0.0.1:28114/{z}/{x}/{y}.png", Grid.from_mission(small).frame,
                            a.cols * a.cell_m, a.rows * a.cell_m)  # fmt: skip
        probed = len(tiles.asked)
        with LiveView(28117, tiles=layer) as view:
            view.publish(snapshots_from_db(flown["out"] / "small-demo.sqlite", small)[5])
            dom = _chromium(browser, view.url + "?still")
    finally:
        tiles.close()
    assert probed == 1 and len(layer) >= 4
    assert dom.count('href="http://127.0.0.1:28114/') == len(layer)
    assert len(tiles.asked) - probed >= len(layer) - 1, tiles.asked  # the browser fetched them


def test_after_landing_the_finished_mission_stays_on_screen(flown) -> None:
    """After the landing the page still serves the whole mission (phase landed, every cell the
    service counted, the completing slot) until Ctrl-C, which then ends the demo with the
    mission's own exit code (0: success), not 130."""
    dom, state = flown["doms"]["landed"], flown["states"]["landed"]
    assert flown["alive"] and 'id="slot"' in flown["page"]
    assert "live view still at" in flown["output"]
    assert '<span class="now">landed</span>' in dom
    assert state["history"][-1][1] >= 0.8 and state["slot"] == state["history"][-1][0]
    assert all(not u["airborne"] for u in state["uavs"]), state["uavs"]
    assert flown["code"] == 0, flown["output"][-2000:]


def test_a_stored_mission_is_one_page_that_opens_offline(flown, browser, tmp_path) -> None:
    """`planner report --db` writes one HTML file of the demo's database (of the mission the
    database holds, as no --mission is given): plotly.js and the data
    inside, no script or style from anywhere; opened from disk, it shows the last slot, the phase
    'landed', the map with its ticks and the landing line, and a slider over pre-flight, every
    slot and the end."""
    db = flown["out"] / "small-demo.sqlite"
    html = tmp_path / "report.html"
    report = [sys.executable, "-m", "planner.cli", "report", "--db", str(db), "--out", str(html)]  # its own mission
    p = subprocess.run(report, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    text = html.read_text()
    assert not re.search(r"<(script|link)[^>]+(src|href)=", text)  # self-contained
    dom = _chromium(browser, html.as_uri())
    last = flown["states"]["landed"]["history"][-1][0]
    assert dom.split('id="slot">', 1)[1].split("<", 1)[0] == f"slot {last}"
    assert '<span class="now">landed</span>' in dom and "landed at home: 2 of 2" in dom
    frames = int(re.search(r'id="scrub"[^>]*max="(\d+)"', dom).group(1)) + 1
    assert frames == last + 3  # pre-flight, slots 0..T, the end
    assert any("°E" in t for t in _texts(dom, "xtick"))


def test_a_report_of_the_wrong_database_is_one_line(flown, tmp_path) -> None:
    """`planner report` with another mission's database, a missing one, a file that is no
    database, or a folder as --out: one line, exit 2."""
    db = str(flown["out"] / "small-demo.sqlite")
    cases = {
        "holds mission 'small'": ["--mission", "paper-default", "--db", db],
        "no such database": ["--mission", "small", "--db", str(tmp_path / "none.sqlite")],
        "is a folder": ["--mission", "small", "--db", db, "--out", str(tmp_path)],
        "not a planner database": ["--db", __file__],
    }
    for why, args in cases.items():
        p = subprocess.run([sys.executable, "-m", "planner.cli", "report", *args], cwd=ROOT, capture_output=True,
                           text=True, timeout=60)  # fmt: skip
        assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and why in p.stderr, (why, p.stderr)


def test_a_browser_that_stops_reading_never_delays_the_service() -> None:
    """A page that stops reading its event stream (a frozen laptop) while the service publishes
    a slot's snapshot 300 times, 100 kB each: no publish waits on it (the HTTP threads only read
    the latest snapshot), and a new client still gets the newest one."""
    big = {**_snap(1, 0.2), "users": [[1.0, 2.0, 0.5, True]] * 4000}
    with LiveView(28116) as view, socket.create_connection(("127.0.0.1", 28116)) as stuck:
        view.publish(big)
        stuck.sendall(b"GET /events HTTP/1.1\r\nHost: x\r\n\r\n")  # and never reads
        worst = 0.0
        for k in range(2, 302):
            t0 = time.perf_counter()
            view.publish({**big, "slot": k})
            worst = max(worst, time.perf_counter() - t0)
        assert worst < 0.05, worst
        assert json.loads(_get(view.url + "state", 10.0))["slot"] == 301
