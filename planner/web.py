"""A live view of a served mission in the browser: ``planner serve --web PORT`` (and ``demo``).

The standard library only (``http.server``, server-sent events): nothing to install, and nothing
that a fleet operator's browser cannot open. Three routes, on loopback unless told otherwise:

* ``/``: one page that draws the map (cells captured, each UAV's position and commanded target,
  users coloured by the data they still hold, lost vehicles marked), C(t) and R(t) against the
  thresholds, the weights w_t per UAV and a status line per vehicle (mode, battery, link);
* ``/events``: a server-sent event stream, one ``snapshot`` event per slot (the page's only input);
* ``/state``: the latest snapshot as JSON (for scripts and tests).

The service calls :meth:`LiveView.publish` once per slot from its own loop; the HTTP threads only
read the latest snapshot, so a slow or stuck browser never delays a decision.
"""

from __future__ import annotations

import json
import math
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

#: How long an event stream waits for a new slot before it sends a keep-alive comment.
KEEPALIVE_S = 5.0


def snapshot(service, slot: int, decision) -> dict[str, Any]:
    """What the page shows after ``slot``: plain JSON types, from the service's own state."""
    st, m = service.state, service.mission
    H, W = m.area.rows, m.area.cols
    data0 = m.users.initial_data_mbit * 1e6

    def num(v: float) -> float | None:
        return None if not math.isfinite(v) else round(float(v), 2)

    uavs = []
    for k, s in enumerate(st.sysids):
        u = st.uavs[s]
        link = "lost" if u.lost else ("ok" if u.alive else "waiting")
        target = None if decision is None else [int(decision.cells[k, 0]), int(decision.cells[k, 1])]
        weights = None if decision is None else [round(float(w), 3) for w in decision.weights[k]]
        uavs.append({
            "sysid": s, "x": num(u.x), "y": num(u.y), "alt": num(u.rel_alt), "mode": u.mode,
            "battery": round(u.battery_pct, 1), "link": link, "airborne": bool(u.airborne),
            "home": s in service.rtl, "target": target, "weights": weights,
        })  # fmt: skip
    return {
        "mission": m.mission.name,
        "slot": int(slot),
        "grid": [H, W],
        "cell_m": m.area.cell_m,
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
    }


class LiveView:
    """The HTTP server of the live view; ``with LiveView(port) as view: view.publish(snap)``."""

    def __init__(self, port: int, host: str = "127.0.0.1") -> None:
        self._latest: dict[str, Any] | None = None
        self._history: list[tuple[int, float, float]] = []  # (slot, C, R): the page's curves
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
                    self._send(200, "text/html; charset=utf-8", PAGE.encode())
                elif path == "/state":
                    self._send(200, "application/json", json.dumps(view.state()).encode())
                elif path == "/events":
                    view._stream(self)
                else:
                    self._send(404, "text/plain", b"not found\n")

            def _send(self, code: int, kind: str, body: bytes) -> None:
                self.send_response(code)
                self.send_header("Content-Type", kind)
                self.send_header("Content-Length", str(len(body)))
                self.send_header("Cache-Control", "no-store")
                self.end_headers()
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
        """The service's slot, for every open page (never blocks on a browser)."""
        with self._cond:
            self._history.append((snap["slot"], snap["coverage"], snap["communication"]))
            self._latest = snap
            self._version += 1
            self._cond.notify_all()

    def state(self) -> dict[str, Any]:
        with self._cond:
            if self._latest is None:
                return {"slot": None}
            return {**self._latest, "history": list(self._history)}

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


PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>HDWDRL mission</title>
<style>
 body { font: 14px system-ui, sans-serif; margin: 16px; color: #222; }
 h1 { font-size: 18px; margin: 0 0 8px; }
 #wrap { display: flex; gap: 24px; flex-wrap: wrap; }
 canvas { border: 1px solid #999; background: #fff; }
 table { border-collapse: collapse; } td, th { padding: 2px 8px; border-bottom: 1px solid #ddd; text-align: right; }
 .lost { color: #c00; font-weight: bold; } .muted { color: #777; }
 .legend { max-width: 520px; } .legend span { display: inline-block; margin-right: 12px; }
</style></head>
<body>
<h1>Mission <span id="mission">-</span>: <span id="slot">waiting for the first slot</span></h1>
<div id="summary" class="muted">C(t) - / R(t) -</div>
<div id="wrap">
 <div><canvas id="map" width="520" height="520"></canvas>
  <div class="legend"><span>&#9632; grey: captured</span><span>&#9679; UAV (number), &#8594; its target</span>
  <span>dots: users, red = much data left, green = served</span><span class="lost">&#10007; lost</span></div></div>
 <div><canvas id="curves" width="420" height="240"></canvas>
  <table id="vehicles"><thead><tr><th>UAV</th><th>mode</th><th>battery %</th><th>link</th><th>w_cov</th>
  <th>w_comm</th></tr></thead><tbody></tbody></table></div>
</div>
<script>
const $ = (id) => document.getElementById(id);
function draw(s) {
  $("mission").textContent = s.mission;
  $("slot").textContent = "slot " + s.slot;
  $("summary").textContent = `C(t) ${s.coverage.toFixed(3)} (needs ${s.rho_c}) / R(t) ${s.communication.toFixed(3)}`
    + ` (needs ${s.rho_r}); decision ${s.decision_ms} ms`;
  const [H, W] = s.grid, L = s.cell_m, map = $("map"), g = map.getContext("2d");
  const k = Math.min(map.width / W, map.height / H);
  const px = (x) => x / L * k, py = (y) => map.height - y / L * k;
  g.clearRect(0, 0, map.width, map.height);
  for (let r = 0; r < H; r++) for (let c = 0; c < W; c++) {
    g.fillStyle = s.captured[r * W + c] === "1" ? "#bbb" : "#fff";
    g.fillRect(c * k, map.height - (r + 1) * k, k - 1, k - 1);
  }
  for (const [x, y, left, present] of s.users) {
    if (!present) continue;
    g.fillStyle = `rgb(${Math.round(220 * left)}, ${Math.round(160 * (1 - left))}, 40)`;
    g.beginPath(); g.arc(px(x), py(y), 3, 0, 2 * Math.PI); g.fill();
  }
  const rows = [];
  for (const u of s.uavs) {
    if (u.x !== null && u.y !== null) {
      if (u.target) {
        g.strokeStyle = "#36c"; g.beginPath(); g.moveTo(px(u.x), py(u.y));
        g.lineTo((u.target[1] + 0.5) * k, map.height - (u.target[0] + 0.5) * k); g.stroke();
      }
      g.fillStyle = u.link === "lost" ? "#c00" : "#036";
      g.beginPath(); g.arc(px(u.x), py(u.y), 7, 0, 2 * Math.PI); g.fill();
      g.fillStyle = "#fff"; g.font = "10px sans-serif"; g.fillText(String(u.sysid), px(u.x) - 3, py(u.y) + 3);
      if (u.link === "lost") {
        g.fillStyle = "#c00"; g.font = "16px sans-serif"; g.fillText("\\u2717", px(u.x) + 8, py(u.y));
      }
    }
    const w = u.weights || ["-", "-"];
    rows.push(`<tr><td>${u.sysid}</td><td>${u.mode}${u.home ? " (home)" : ""}</td><td>${u.battery}</td>`
      + `<td class="${u.link === "lost" ? "lost" : ""}">${u.link}</td><td>${w[0]}</td><td>${w[1]}</td></tr>`);
  }
  document.querySelector("#vehicles tbody").innerHTML = rows.join("");
  const cv = $("curves"), q = cv.getContext("2d"), hist = s.history || [];
  q.clearRect(0, 0, cv.width, cv.height);
  const n = Math.max(hist.length ? hist[hist.length - 1][0] : 1, 10);
  const X = (t) => 30 + t / n * (cv.width - 40), Y = (v) => cv.height - 20 - v * (cv.height - 30);
  q.strokeStyle = "#999"; q.strokeRect(30, 10, cv.width - 40, cv.height - 30);
  for (const [thr, col] of [[s.rho_c, "#36c"], [s.rho_r, "#c60"]]) {
    q.setLineDash([4, 3]); q.strokeStyle = col; q.beginPath();
    q.moveTo(X(0), Y(thr)); q.lineTo(X(n), Y(thr)); q.stroke();
  }
  q.setLineDash([]);
  for (const [i, col, name] of [[1, "#36c", "C(t)"], [2, "#c60", "R(t)"]]) {
    q.strokeStyle = col; q.beginPath();
    hist.forEach((h, j) => j ? q.lineTo(X(h[0]), Y(h[i])) : q.moveTo(X(h[0]), Y(h[i]))); q.stroke();
    q.fillStyle = col; q.fillText(name + " (dashed: threshold)", 40, 20 + 14 * i);
  }
}
fetch("/state").then((r) => r.json()).then((s) => { if (s.slot !== null) draw(s); });
const events = new EventSource("/events");
events.addEventListener("snapshot", (e) => draw(JSON.parse(e.data)));
</script>
</body></html>
"""
