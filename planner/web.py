"""A live view of a served mission in the browser: ``planner serve --web PORT`` (and ``demo``),
and the same page written once for a stored mission (``planner report``).

The HTTP side is the standard library (``http.server``, server-sent events); the drawing is
plotly.js, which the ``plotly`` wheel bundles, served from this process (``/plotly.min.js``) or
inlined into a report: nothing is fetched from the internet, so the page works on a field laptop
with no network. Routes, on loopback unless told otherwise:

* ``/``: the page (``/?still``: the moment it was opened, never updated, for screenshots). A
  map in the mission's local metric frame (x east, y north from the grid's corner) with a scale
  bar and latitude/longitude on the axes; the cells as the service counts them (photographed by
  the camera rule: filled; not yet: white with a border); the users coloured by the data they
  still hold; each UAV in its own colour with its height, its track flown, its commanded target
  and its home; the mission's launch cell. C(t) and R(t) against slots with the thresholds; the
  phase (pre-flight, take-off, mission, homecoming, landed); a row per vehicle with its true
  flight mode, height, battery, link and weights. With a tile URL (``--web-tiles``) the map
  lies over the operator's own tiles.
* ``/events``: a server-sent event stream, one ``snapshot`` event per change (the page's input);
* ``/state``: the latest snapshot as JSON (for scripts and tests);
* ``/plotly.min.js``: the bundled plotly.js.

The service publishes from its own loop (a snapshot per slot, and a few a second between slots
and before the first, so take-off and the homecoming are drawn as they happen); the HTTP threads
only read the latest snapshot, so a slow or stuck browser never delays a decision.
"""

from __future__ import annotations

import contextlib
import json
import math
import threading
import urllib.error
import urllib.request
from functools import cache
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

#: How long an event stream waits for a new snapshot before it sends a keep-alive comment.
KEEPALIVE_S = 5.0
#: The phases of a served mission, in order (``PlannerService.phase``).
PHASES = ("pre-flight", "take-off", "mission", "homecoming", "landed")
#: A UAV's drawn track keeps at most this many points (a new one when it moved this far, m).
TRACK_POINTS, TRACK_STEP_M = 4000, 2.0


class WebError(RuntimeError):
    """A live view or report that cannot be made (a tile URL that does not answer); one line."""


@cache
def plotly_js() -> str:
    """plotly.js as the ``plotly`` wheel ships it (read once)."""
    from plotly.offline import get_plotlyjs

    return get_plotlyjs()


def nice_step(span: float, ticks: int = 5) -> float:
    """A round tick step (1, 2 or 5 times a power of ten) giving about ``ticks`` ticks over ``span``."""
    raw = max(span, 1e-9) / ticks
    p = 10.0 ** math.floor(math.log10(raw))
    return next(k * p for k in (1.0, 2.0, 5.0, 10.0) if k * p >= raw)


def axis_ticks(frame, width_m: float, height_m: float) -> dict[str, list]:
    """Ticks of the map's axes: metres from the grid's corner, each with its longitude (x) or
    latitude (y) in the mission's WGS84 frame, so an operator can find the area on any map."""
    out: dict[str, list] = {}
    for axis, span in (("x", width_m), ("y", height_m)):
        step = nice_step(span)
        vals = [round(k * step, 6) for k in range(int(span // step) + 1)]
        labels = []
        for v in vals:
            lat, lon, _ = frame.to_wgs84(v, 0.0, 0.0) if axis == "x" else frame.to_wgs84(0.0, v, 0.0)
            deg = float(lon) if axis == "x" else float(lat)
            hemi = ("E" if deg >= 0 else "W") if axis == "x" else ("N" if deg >= 0 else "S")
            labels.append(f"{v:g} m<br>{abs(deg):.5f}°{hemi}")
        out[axis] = [vals, labels]
    return out


def _tile_xy(lat: float, lon: float, z: int) -> tuple[float, float]:
    """Web Mercator (slippy map) tile coordinates of a point, fractional."""
    n = 2.0**z
    lat_r = math.radians(max(min(lat, 85.0511), -85.0511))
    return (lon + 180.0) / 360.0 * n, (1.0 - math.asinh(math.tan(lat_r)) / math.pi) / 2.0 * n


def _tile_latlon(x: float, y: float, z: int) -> tuple[float, float]:
    n = 2.0**z
    return math.degrees(math.atan(math.sinh(math.pi * (1 - 2 * y / n)))), x / n * 360.0 - 180.0


def tile_layer(url: str, frame, width_m: float, height_m: float, across: int = 4) -> list[dict[str, Any]]:
    """The map tiles (``url`` with ``{z}``, ``{x}``, ``{y}``) that cover the area, at the zoom
    where about ``across`` tiles span its width, each placed in the local frame (metres): the
    page draws them under the cells. At a few kilometres the tangent frame and Web Mercator
    differ by well under a pixel."""
    (s_lat, w_lon, _), (n_lat, e_lon, _) = frame.to_wgs84(0.0, 0.0, 0.0), frame.to_wgs84(width_m, height_m, 0.0)
    s_lat, w_lon, n_lat, e_lon = float(s_lat), float(w_lon), float(n_lat), float(e_lon)
    span = max(e_lon - w_lon, 1e-9)
    z = max(0, min(19, math.floor(math.log2(360.0 * across / span))))
    x0, y0 = _tile_xy(n_lat, w_lon, z)
    x1, y1 = _tile_xy(s_lat, e_lon, z)
    tiles = []
    for tx in range(int(x0), int(x1) + 1):
        for ty in range(int(y0), int(y1) + 1):
            (lat_n, lon_w), (lat_s, lon_e) = _tile_latlon(tx, ty, z), _tile_latlon(tx + 1, ty + 1, z)
            (xw, yn, _), (xe, ys, _) = frame.to_local(lat_n, lon_w), frame.to_local(lat_s, lon_e)
            tiles.append({"source": url.format(z=z, x=tx, y=ty), "x": round(float(xw), 2), "y": round(float(yn), 2),
                          "sizex": round(float(xe - xw), 2), "sizey": round(float(yn - ys), 2)})  # fmt: skip
    return tiles


def check_tiles(url: str, frame, width_m: float, height_m: float, timeout_s: float = 5.0) -> list[dict[str, Any]]:
    """The tile layer, after fetching one of its tiles: a URL that does not answer with an image
    is refused here, in one line, before anything flies."""
    if not all(f"{{{k}}}" in url for k in "zxy"):
        raise WebError(f"--web-tiles {url}: a tile URL needs {{z}}, {{x}} and {{y}}")
    try:
        tiles = tile_layer(url, frame, width_m, height_m)
    except (KeyError, IndexError, ValueError) as exc:
        raise WebError(f"--web-tiles {url}: not a tile URL template ({exc})") from None
    probe = tiles[0]["source"]
    try:
        with urllib.request.urlopen(probe, timeout=timeout_s) as r:
            kind = r.headers.get("Content-Type", "")
            if r.status != 200 or not kind.startswith("image/"):
                raise WebError(f"--web-tiles: {probe} answered {r.status} {kind or 'without a type'}, not an image")
    except (urllib.error.URLError, OSError, ValueError) as exc:
        why = getattr(exc, "reason", None) or exc
        raise WebError(f"--web-tiles: cannot fetch {probe} ({why})") from None
    return tiles


def snapshot(service, slot: int | None, decision) -> dict[str, Any]:
    """What the page shows now: plain JSON types, from the service's own state (its loop's thread)."""
    st, m = service.state, service.mission
    H, W = m.area.rows, m.area.cols
    data0 = m.users.initial_data_mbit * 1e6

    def num(v: float) -> float | None:
        return None if not math.isfinite(v) else round(float(v), 2)

    uavs = []
    for k, s in enumerate(st.sysids):
        u = st.uavs[s]
        link = "lost" if u.lost else "lost for now" if u.link_lost else ("ok" if u.alive else "waiting")
        cell = None if decision is None else [int(decision.cells[k, 0]), int(decision.cells[k, 1])]
        point = service.points.get(s)
        weights = None if decision is None else [round(float(w), 3) for w in decision.weights[k]]
        home = service.home_xy.get(s)
        state = "flown by its pilot" if u.released else "going home" if s in service.rtl else ""
        uavs.append({
            "sysid": s, "index": k, "x": num(u.x), "y": num(u.y), "alt": num(u.rel_alt),
            "mode": service._vehicle_mode(s), "battery": round(u.battery_pct, 1), "link": link,
            "airborne": bool(u.airborne), "landed": u.landed,
            "state": state, "cell": cell, "weights": weights,
            "target": None if point is None or not all(map(math.isfinite, point)) else [num(point[0]), num(point[1])],
            "home": None if home is None else [num(home[0]), num(home[1])],
        })  # fmt: skip
    r0, c0 = m.uav.initial_cell
    return {
        "mission": m.mission.name,
        "phase": getattr(service, "phase", "mission"),
        "slot": None if slot is None or slot < 0 else int(slot),
        "grid": [H, W],
        "cell_m": m.area.cell_m,
        "launch": [(c0 + 0.5) * m.area.cell_m, (r0 + 0.5) * m.area.cell_m],
        "ticks": axis_ticks(st.grid.frame, W * m.area.cell_m, H * m.area.cell_m),
        "captured": "".join("1" if c else "0" for c in st.captured.ravel()),
        "coverage": round(float(st.coverage), 4),
        "communication": round(float(min(max(st.comm_ratio, 0.0), 1.0)), 4),
        "rho_c": m.task.rho_c,
        "rho_r": m.task.rho_r,
        "uavs": uavs,
        "users": [
            [round(float(x), 1), round(float(y), 1), round(float(d / data0), 3), bool(p)]
            for (x, y), d, p in zip(st.gu_pos, st.gu_data, st.gu_present, strict=True)
        ],
        "decision_ms": None if decision is None else round(decision.latency_s * 1e3, 2),
        # C(t), R(t) by the service's count, one point per slot closed (the model's curves)
        "history": [[int(k), round(float(c), 4), round(float(r), 4)] for k, c, r in service.history],
    }


class LiveView:
    """The HTTP server of the live view; ``with LiveView(port) as view: view.publish(snap)``.

    It keeps what a snapshot alone cannot give: the C/R history (one point per slot) and each
    UAV's track, so a page opened mid-mission draws the whole flight so far."""

    def __init__(self, port: int, host: str = "127.0.0.1", tiles: list[dict[str, Any]] | None = None) -> None:
        self._latest: dict[str, Any] | None = None
        self._history: list[tuple[int, float, float]] = []  # (slot, C, R): the page's curves
        self._tracks: dict[int, list[list[float]]] = {}  # sysid -> [[x, y, alt], ...]
        self.tiles = tiles or []
        self._cond = threading.Condition()
        self._version = 0
        self._closed = False
        view = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args) -> None:  # the service's log is for the mission, not for HTTP
                pass

            def do_GET(self) -> None:  # the http.server API names it
                path = self.path.split("?")[0]
                if path == "/":
                    self._send(200, "text/html; charset=utf-8", page().encode())
                elif path == "/state":
                    self._send(200, "application/json", json.dumps(view.state()).encode())
                elif path == "/events":
                    view._stream(self)
                elif path == "/plotly.min.js":
                    self._send(200, "text/javascript; charset=utf-8", plotly_js().encode(), cache=True)
                else:
                    self._send(404, "text/plain", b"not found\n")

            def _send(self, code: int, kind: str, body: bytes, cache: bool = False) -> None:
                self.send_response(code)
                self.send_header("Content-Type", kind)
                self.send_header("Content-Length", str(len(body)))
                self.send_header("Cache-Control", "max-age=3600" if cache else "no-store")
                self.end_headers()
                with contextlib.suppress(BrokenPipeError, ConnectionResetError):  # the browser went away
                    self.wfile.write(body)

        self.server = ThreadingHTTPServer((host, port), Handler)  # OSError when the port is taken
        self.server.daemon_threads = True
        self.address = self.server.server_address
        self._thread = threading.Thread(target=self.server.serve_forever, name="live view", daemon=True)

    @property
    def url(self) -> str:
        return f"http://{self.address[0]}:{self.address[1]}/"

    def __enter__(self) -> LiveView:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self.server.shutdown()
        self.server.server_close()

    def publish(self, snap: dict[str, Any]) -> None:
        """The service's latest picture, for every open page (never blocks on a browser)."""
        with self._cond:
            slot = snap.get("slot")
            if "history" in snap:  # the service's own, per slot closed
                self._history = [tuple(h) for h in snap["history"]]
            elif slot is not None and (not self._history or self._history[-1][0] != slot):
                self._history.append((slot, snap["coverage"], snap["communication"]))
            for u in snap.get("uavs", ()):
                if u.get("x") is None or u.get("y") is None:
                    continue
                track = self._tracks.setdefault(u["sysid"], [])
                if not track or math.dist(track[-1][:2], (u["x"], u["y"])) >= TRACK_STEP_M:
                    track.append([u["x"], u["y"], u.get("alt")])
                    del track[:-TRACK_POINTS]
            self._latest = snap
            self._version += 1
            self._cond.notify_all()

    def state(self) -> dict[str, Any]:
        with self._cond:
            if self._latest is None:
                return {"slot": None, "phase": None}
            tracks = {str(s): list(t) for s, t in self._tracks.items()}
            return {**self._latest, "history": list(self._history), "tracks": tracks, "tiles": self.tiles}

    def _stream(self, handler: BaseHTTPRequestHandler) -> None:
        handler.send_response(200)
        handler.send_header("Content-Type", "text/event-stream")
        handler.send_header("Cache-Control", "no-store")
        handler.end_headers()
        seen = -1
        try:
            while True:
                with self._cond:
                    if self._version == seen and not self._closed:
                        self._cond.wait(KEEPALIVE_S)
                    if self._closed:
                        return
                    fresh, seen = self._version != seen, self._version
                    body = json.dumps(self.state()) if fresh and self._latest is not None else None
                handler.wfile.write(f"event: snapshot\ndata: {body}\n\n".encode() if body else b": keep-alive\n\n")
                handler.wfile.flush()
        except (BrokenPipeError, ConnectionResetError):  # the page was closed
            return


def page(report: list[dict[str, Any]] | None = None) -> str:
    """The page: live (plotly.js from this server, snapshots from /events) or, given the
    snapshots of a stored mission, a self-contained report (plotly.js and the data inlined, a
    slider over the slots)."""
    if report is None:
        return PAGE.replace("/*PLOTLY*/", "").replace("/*REPORT*/null", "null")
    data = json.dumps(report, separators=(",", ":")).replace("</", "<\\/")
    html = PAGE.replace('<script src="/plotly.min.js"></script>', "<script>/*PLOTLY*/</script>")
    return html.replace("/*REPORT*/null", data).replace("/*PLOTLY*/", plotly_js().replace("</script", "<\\/script"))


PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>HDWDRL mission</title>
<style>
 body { font: 14px system-ui, sans-serif; margin: 12px 16px; color: #222; }
 h1 { font-size: 18px; margin: 0 0 6px; }
 #wrap { display: flex; gap: 16px; flex-wrap: wrap; align-items: flex-start; }
 table { border-collapse: collapse; margin-top: 6px; width: 100%; }
 td, th { padding: 2px 7px; border-bottom: 1px solid #ddd; text-align: right; }
 th { font-weight: 600; } .lost { color: #c00; font-weight: bold; } .muted { color: #666; }
 #phases span { display: inline-block; padding: 2px 10px; margin-right: 4px; border-radius: 10px;
   background: #eee; color: #777; } #phases span.done { background: #d8e8d8; color: #355; }
 #phases span.now { background: #1f6feb; color: #fff; font-weight: 600; }
 .sw { display: inline-block; width: 10px; height: 10px; border-radius: 5px; margin-right: 5px; }
 #scrub { width: 460px; }
</style>
<script src="/plotly.min.js"></script></head>
<body>
<h1>Mission <span id="mission">-</span>: <span id="slot">waiting for the first vehicle</span></h1>
<div id="phases"></div>
<div id="summary" class="muted">C(t) - / R(t) -</div>
<div id="note"></div>
<div id="report" style="display:none">slot <input id="scrub" type="range" min="0" max="0" value="0">
 <span id="scrubbed"></span></div>
<div id="wrap">
 <div id="map" style="width:640px;height:620px"></div>
 <div style="width:540px"><div id="curves" style="width:520px;height:300px"></div>
  <table id="vehicles"><thead><tr><th>UAV</th><th>mode</th><th>height m</th><th>battery %</th><th>link</th>
  <th>target</th><th>w_cov</th><th>w_comm</th></tr></thead><tbody></tbody></table>
  <div class="muted" style="max-width:520px;margin-top:8px">Map: the mission's local frame, metres east and
  north of the grid's corner (latitude/longitude under each tick). Blue cells: photographed by the camera
  rule; white: not yet. Dots: users, by the data they still hold (red: all, green: served).
  Circles: UAVs (number, height), their tracks, dashed to the commanded target; triangles: homes;
  star: the mission's launch cell.</div></div>
</div>
<script>
const REPORT = /*REPORT*/null;
const COLOURS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f",
                 "#bcbd22", "#17becf"];
const PHASES = ["pre-flight", "take-off", "mission", "homecoming", "landed"];
const $ = (id) => document.getElementById(id);
const colour = (k) => COLOURS[k % COLOURS.length];
const fmt = (v, d) => (v === null || v === undefined) ? "-" : Number(v).toFixed(d);

function scaleBar(Wm, Hm) {
  const raw = Wm / 5, p = Math.pow(10, Math.floor(Math.log10(raw)));
  const len = [1, 2, 5, 10].map((k) => k * p).filter((v) => v <= raw).pop() || p;
  const x0 = Wm * 0.04, y0 = Hm * 0.03;
  return {shapes: [{type: "line", x0: x0, x1: x0 + len, y0: y0, y1: y0, line: {color: "#000", width: 4}}],
          annotations: [{x: x0 + len / 2, y: y0, yshift: 10, text: len + " m", showarrow: false,
                         font: {size: 12}, bgcolor: "rgba(255,255,255,0.7)"}]};
}

function drawMap(s) {
  const [H, W] = s.grid, L = s.cell_m, Wm = W * L, Hm = H * L;
  const xs = [...Array(W).keys()].map((c) => (c + 0.5) * L), ys = [...Array(H).keys()].map((r) => (r + 0.5) * L);
  const z = ys.map((_, r) => xs.map((_, c) => s.captured[r * W + c] === "1" ? 1 : 0));
  const tiled = (s.tiles || []).length > 0;
  const traces = [{type: "heatmap", x: xs, y: ys, z: z, zmin: 0, zmax: 1, showscale: false, xgap: 1, ygap: 1,
    colorscale: [[0, "#ffffff"], [1, "#8fb8de"]], opacity: tiled ? 0.45 : 1, name: "cells",
    hovertemplate: "cell %{x:.0f}, %{y:.0f} m<extra></extra>"}];
  const users = s.users.filter((u) => u[3]);
  traces.push({type: "scatter", mode: "markers", name: "users", x: users.map((u) => u[0]),
    y: users.map((u) => u[1]), marker: {size: 6, color: users.map((u) => u[2]), cmin: 0, cmax: 1,
      colorscale: [[0, "#2ca02c"], [0.5, "#f0b400"], [1, "#d62728"]], line: {color: "#333", width: 0.5},
      colorbar: {title: {text: "data left"}, len: 0.45, y: 0.25, thickness: 12}},
    hovertemplate: "user: %{marker.color:.0%} of its data left<extra></extra>"});
  traces.push({type: "scatter", mode: "markers", name: "launch cell", x: [s.launch[0]], y: [s.launch[1]],
    marker: {symbol: "star", size: 14, color: "#000", line: {color: "#fff", width: 1}}});
  let homeShown = false, targetShown = false;
  for (const u of s.uavs) {
    const c = colour(u.index), tr = (s.tracks || {})[String(u.sysid)] || [];
    if (tr.length) traces.push({type: "scatter", mode: "lines", x: tr.map((p) => p[0]), y: tr.map((p) => p[1]),
      line: {color: c, width: 1.5}, opacity: 0.8, showlegend: false, hoverinfo: "skip"});
    if (u.home) traces.push({type: "scatter", mode: "markers", x: [u.home[0]], y: [u.home[1]], name: "homes",
      legendgroup: "homes", showlegend: !homeShown, hovertemplate: `home of UAV ${u.sysid}<extra></extra>`,
      marker: {symbol: "triangle-up", size: 11, color: c, line: {color: "#000", width: 1}}});
    homeShown = homeShown || !!u.home;
    if (u.x === null || u.y === null) continue;
    const aiming = u.target && u.airborne;
    if (aiming) traces.push({type: "scatter", mode: "lines+markers", name: "commanded target",
      legendgroup: "targets", showlegend: !targetShown, x: [u.x, u.target[0]], y: [u.y, u.target[1]],
      line: {color: c, dash: "dash", width: 1.5}, marker: {symbol: ["circle", "x"], size: [1, 9], color: c},
      hoverinfo: "skip"});
    targetShown = targetShown || aiming;
    traces.push({type: "scatter", mode: "markers+text", name: `UAV ${u.sysid}`, x: [u.x], y: [u.y],
      text: [`${u.sysid} · ${fmt(u.alt, 0)} m`], textposition: "top center", textfont: {color: c, size: 12},
      marker: {size: 14, color: u.link.startsWith("lost") ? "#c00" : c, line: {color: "#000", width: 1},
               symbol: u.link.startsWith("lost") ? "x" : "circle"},
      hovertemplate: `UAV ${u.sysid}: ${u.mode}, ${fmt(u.alt, 1)} m, battery ${fmt(u.battery, 0)} %, link ${u.link}`
        + "<extra></extra>"});
  }
  const bar = scaleBar(Wm, Hm);
  const layout = {margin: {l: 90, r: 10, t: 10, b: 70}, plot_bgcolor: "#9a9a9a", showlegend: true,
    legend: {orientation: "h", y: -0.14}, shapes: bar.shapes, annotations: bar.annotations, uirevision: "map",
    xaxis: {range: [0, Wm], tickvals: s.ticks.x[0], ticktext: s.ticks.x[1], title: {text: "east (m) / longitude"},
            constrain: "domain", showgrid: false, zeroline: false},
    yaxis: {range: [0, Hm], tickvals: s.ticks.y[0], ticktext: s.ticks.y[1], title: {text: "north (m) / latitude"},
            scaleanchor: "x", constrain: "domain", showgrid: false, zeroline: false},
    images: (s.tiles || []).map((t) => ({source: t.source, xref: "x", yref: "y", x: t.x, y: t.y, sizex: t.sizex,
            sizey: t.sizey, sizing: "stretch", layer: "below"}))};
  Plotly.react("map", traces, layout, {displaylogo: false, responsive: true});
}

function drawCurves(s) {
  const h = s.history || [], n = Math.max(h.length ? h[h.length - 1][0] : 0, 10);
  const last = h.length ? h[h.length - 1] : null;
  const traces = [
    {x: h.map((p) => p[0]), y: h.map((p) => p[1]), name: `C(t) ${last ? last[1].toFixed(3) : "-"}`,
     mode: "lines+markers", line: {color: "#1f77b4"}},
    {x: h.map((p) => p[0]), y: h.map((p) => p[2]), name: `R(t) ${last ? last[2].toFixed(3) : "-"}`,
     mode: "lines+markers", line: {color: "#d95f02"}}];
  const thr = (v, col, name) => ({type: "line", xref: "paper", x0: 0, x1: 1, y0: v, y1: v,
    line: {color: col, dash: "dash", width: 1}, label: {text: `${name} ${v}`, textposition: "end", yanchor: "top",
    font: {size: 11, color: col}}});
  const layout = {margin: {l: 50, r: 10, t: 10, b: 40}, legend: {x: 0.02, y: 0.98},
    xaxis: {title: {text: "slot"}, range: [0, n + 0.5], dtick: n > 20 ? 5 : 1},
    yaxis: {title: {text: "ratio"}, range: [0, 1.05]},
    shapes: [thr(s.rho_c, "#1f77b4", "rho_c"), thr(s.rho_r, "#d95f02", "rho_r")]};
  Plotly.react("curves", traces, layout, {displaylogo: false, responsive: true, displayModeBar: false});
}

function draw(s) {
  document.body.dataset.phase = s.phase || "";
  $("note").textContent = s.note || "";
  $("mission").textContent = s.mission;
  $("slot").textContent = s.slot === null ? s.phase : "slot " + s.slot;
  const at = PHASES.indexOf(s.phase);
  $("phases").innerHTML = PHASES.map((p, i) =>
    `<span class="${i < at ? "done" : i === at ? "now" : ""}">${p}</span>`).join("");
  $("summary").textContent = `C(t) ${s.coverage.toFixed(3)} (needs ${s.rho_c}) / R(t) ${s.communication.toFixed(3)}`
    + ` (needs ${s.rho_r})` + (s.decision_ms === null ? "" : `; decision ${s.decision_ms} ms`);
  const rows = s.uavs.map((u) => {
    const w = u.weights || ["-", "-"], lost = u.link.startsWith("lost") ? "lost" : "";
    const target = u.cell ? `(${u.cell[0]}, ${u.cell[1]})` : "-";
    return `<tr data-sysid="${u.sysid}"><td><span class="sw" style="background:${colour(u.index)}"></span>`
      + `${u.sysid}</td><td>${u.mode}${u.state ? " (" + u.state + ")" : ""}</td><td>${fmt(u.alt, 1)}</td>`
      + `<td>${fmt(u.battery, 0)}</td><td class="${lost}">${u.link}</td><td>${target}</td><td>${w[0]}</td>`
      + `<td>${w[1]}</td></tr>`;
  });
  document.querySelector("#vehicles tbody").innerHTML = rows.join("");
  drawMap(s);
  drawCurves(s);
}

if (REPORT) {
  $("report").style.display = "";
  const scrub = $("scrub");
  scrub.max = String(REPORT.length - 1);
  scrub.value = scrub.max;
  const show = () => { const s = REPORT[Number(scrub.value)]; $("scrubbed").textContent = s.phase
    + (s.slot === null ? "" : ", slot " + s.slot); draw(s); };
  scrub.addEventListener("input", show);
  show();
} else {
  fetch("/state").then((r) => r.json()).then((s) => { if (s.phase !== null) draw(s); });
  if (!new URLSearchParams(location.search).has("still")) {  // ?still: the moment the page was opened
    const events = new EventSource("/events");
    events.addEventListener("snapshot", (e) => draw(JSON.parse(e.data)));
  }
}
</script>
</body></html>
"""
