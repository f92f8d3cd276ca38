"""The exact optimum of the coverage part of a mission, by constraint programming (CP-SAT).

The problem is the deterministic coverage problem exactly as :class:`sim_bridge.world.model.World`
implements it (users and channel play no part in it): find the fewest slots ``T`` after
which at least ``target_cells(mission)`` cells are captured (launch cell included), i.e.
``C(T) >= rho_c``, with ``T <= mission.slots_per_budget``.

The model is time-indexed: ``x[u, t, c]`` says UAV ``u`` is over cell ``c`` after slot ``t``
(``t = 0`` is the start), ``g[u, t]`` that it is still on the ground in the launch queue.
Per slot each UAV either flies one move or holds; the World's rules are, for UAVs
``i < j`` (``i`` has the higher priority) and every slot:

* R1: ``i`` may not enter the current cell of an airborne ``j`` (``j`` decides after it);
* R2: ``j`` may not enter the cell an airborne ``i`` occupies after its move;
* R3: an airborne UAV may not enter the launch cell while any UAV still waits there;
* a grounded UAV occupies no airspace; it takes off when it moves and never lands again
  (a UAV back over the launch cell is airborne there);
* a hold is the World's answer to an illegal request (:meth:`World._resolve`), so a UAV may
  hold exactly when one of its four requests would be illegal: a move off the grid, into a
  cell that R1, R2 or R3 forbids. In the middle of a free neighbourhood it must move.

These are necessary and sufficient: each UAV's legality depends only on the higher-priority
UAVs' new cells and the lower-priority UAVs' current cells, which the joint plan fixes, so
every plan the model accepts is realisable by one open-loop action sequence, and every
action sequence the World accepts is a plan of the model. :func:`replay` checks the first
half on the World itself; the tests check the second against a brute-force search.

Symmetry breaking: a reflection of the grid that keeps the launch cell maps plans to plans
of the same length (the rules only compare cells), so UAV 0's cell after slot 1 is fixed to
the smallest of its orbit.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np

from sim_bridge.world.mission import Mission
from sim_bridge.world.model import MOVE_NAMES, MOVES, World

INSTALL_HINT = "OR-Tools is not installed: pip install 'hdwdrl-planner[optimum]' (or: pip install 'ortools>=9.12')"


class OptimumUnavailable(RuntimeError):
    """OR-Tools (the optional extra ``optimum``) is missing."""


def _cp_model():
    try:
        from ortools.sat.python import cp_model
    except ImportError:  # pragma: no cover - depends on the installation
        raise OptimumUnavailable(INSTALL_HINT) from None
    return cp_model


def target_cells(mission: Mission) -> int:
    """Fewest captured cells (launch cell included) that the World counts as C >= rho_c."""
    n = mission.area.rows * mission.area.cols
    k = max(0, math.ceil(mission.task.rho_c * n) - 1)
    while k / n < mission.task.rho_c - 1e-12:  # the World's own test, in the same arithmetic
        k += 1
    return k


# --------------------------------------------------------------------------- the model


@dataclass
class _Model:
    model: object
    T: int
    x: list  # [u][t] dict cell -> var
    g: list  # [u][t] var (grounded)
    hd: list  # [u][s] dict cell -> var (hold)
    cov: list  # captured cells other than the launch cell, after T slots


def _symmetries(H: int, W: int, launch: tuple[int, int]) -> list:
    """Maps (r, c) -> (r, c) of the grid's dihedral group that keep the launch cell."""
    maps = []
    for transpose in (False, True) if H == W else (False,):
        for fr in (False, True):
            for fc in (False, True):

                def f(rc, transpose=transpose, fr=fr, fc=fc):
                    r, c = (rc[1], rc[0]) if transpose else rc
                    return (H - 1 - r if fr else r, W - 1 - c if fc else c)

                if f(launch) == launch:
                    maps.append(f)
    return maps


def build_model(mission: Mission, T: int, symmetry: bool = True, need: int | None = None) -> _Model:
    """The feasibility model "at least ``need`` cells (default: C >= rho_c) after T slots";
    ``need=0`` leaves the count free (e.g. to maximise it)."""
    cp_model = _cp_model()
    H, W, M = mission.area.rows, mission.area.cols, mission.uav.count
    L = tuple(mission.uav.initial_cell)
    cells = [(r, c) for r in range(H) for c in range(W)]
    dist = {c: abs(c[0] - L[0]) + abs(c[1] - L[1]) for c in cells}
    nbr = {c: [(d, (c[0] + int(MOVES[d][0]), c[1] + int(MOVES[d][1]))) for d in range(len(MOVES))] for c in cells}
    edge = {c: any(not (0 <= n[0] < H and 0 <= n[1] < W) for _, n in nbr[c]) for c in cells}
    m = cp_model.CpModel()

    x = [[{c: m.NewBoolVar(f"x{u}_{t}_{c}") for c in cells if dist[c] <= t} for t in range(T + 1)] for u in range(M)]
    g = [[m.NewBoolVar(f"g{u}_{t}") for t in range(T + 1)] for u in range(M)]
    air_l = [[m.NewBoolVar(f"aL{u}_{t}") for t in range(T + 1)] for u in range(M)]
    wait = [m.NewBoolVar(f"wait{t}") for t in range(T + 1)]
    mv = [[{} for _ in range(T)] for _ in range(M)]  # [u][s] (cell, d) -> var
    into = [[{} for _ in range(T)] for _ in range(M)]  # [u][s] cell -> [vars]
    hd = [[{} for _ in range(T)] for _ in range(M)]
    for u in range(M):
        m.Add(x[u][0][L] == 1)
        m.Add(g[u][0] == 1)
        for t in range(T + 1):
            m.AddExactlyOne(x[u][t].values())
            m.AddImplication(g[u][t], x[u][t][L])
            m.Add(air_l[u][t] + g[u][t] == x[u][t][L])
        for s in range(T):
            for c, xv in x[u][s].items():
                outs = []
                for d, n in nbr[c]:
                    if n in x[u][s + 1]:
                        v = m.NewBoolVar(f"m{u}_{s}_{c}_{d}")
                        mv[u][s][(c, d)] = v
                        into[u][s].setdefault(n, []).append(v)
                        outs.append(v)
                h = m.NewBoolVar(f"h{u}_{s}_{c}")
                hd[u][s][c] = h
                m.Add(sum(outs) + h == xv)
            for n, xv in x[u][s + 1].items():
                m.Add(sum(into[u][s].get(n, [])) + hd[u][s].get(n, 0) == xv)
            # grounded after the slot <=> grounded before it and held
            hl = hd[u][s][L]
            m.AddImplication(g[u][s + 1], g[u][s])
            m.AddImplication(g[u][s + 1], hl)
            m.AddBoolOr([g[u][s + 1], g[u][s].Not(), hl.Not()])
    for t in range(T + 1):
        m.AddMaxEquality(wait[t], [g[u][t] for u in range(M)])
    # Redundant (implied by one airborne UAV per cell): UAVs taking off in one slot land on
    # distinct neighbours of the launch cell. It lets the LP relaxation see the launch queue.
    exits = sum(1 for _, n in nbr[L] if 0 <= n[0] < H and 0 <= n[1] < W)
    for s in range(T):
        m.Add(sum(g[u][s] - g[u][s + 1] for u in range(M)) <= exits)

    def occ(u: int, t: int, c):
        """Airborne occupancy literal of cell c by UAV u after slot t (None: impossible)."""
        if c == L:
            return air_l[u][t]
        return x[u][t].get(c)

    for t in range(T + 1):
        for c in cells:
            lits = [v for u in range(M) if (v := occ(u, t, c)) is not None]
            if len(lits) > 1:
                m.AddAtMostOne(lits)
    for s in range(T):
        for i in range(M):
            for j in range(i + 1, M):
                for c in cells:
                    # R1: i may not enter the current cell of an airborne j
                    o = occ(j, s, c)
                    if o is not None and into[i][s].get(c):
                        m.AddAtMostOne([*into[i][s][c], o])
                    # R2: j may not enter the new cell of an airborne i
                    o = occ(i, s + 1, c)
                    if o is not None and into[j][s].get(c):
                        m.AddAtMostOne([*into[j][s][c], o])
        for u in range(M):
            # R3: the launch cell is closed to arrivals while UAVs wait on it
            if into[u][s].get(L):
                m.AddAtMostOne([*into[u][s][L], wait[s]])
            # a hold needs an illegal request
            for c, h in hd[u][s].items():
                if edge[c]:
                    continue
                lits = []
                for _, n in nbr[c]:
                    lits += [v for j in range(u + 1, M) if (v := occ(j, s, n)) is not None]
                    lits += [v for i in range(u) if (v := occ(i, s + 1, n)) is not None]
                    if n == L:
                        lits.append(wait[s])
                if lits:
                    m.AddBoolOr(lits).OnlyEnforceIf(h)
                else:
                    m.Add(h == 0)

    # coverage: a cell other than the launch cell is captured iff some UAV has been over it
    cov = []
    for c in cells:
        if c == L or dist[c] > T:
            continue
        seen = [x[u][t][c] for u in range(M) for t in range(1, T + 1) if c in x[u][t]]
        v = m.NewBoolVar(f"cov{c}")
        m.Add(v <= sum(seen))
        cov.append(v)
    need = target_cells(mission) if need is None else need
    if need > 1:
        m.Add(sum(cov) >= need - 1)

    if symmetry and T >= 1:
        maps = _symmetries(H, W, L)
        for _, n in nbr[L]:
            if n in x[0][1] and min(f(n) for f in maps) != n:
                m.Add(x[0][1][n] == 0)
    return _Model(model=m, T=T, x=x, g=g, hd=hd, cov=cov)


def _interruptible_solve(solver, model) -> int:
    """``solver.Solve(model)`` that Ctrl-C stops at once: CP-SAT's own SIGINT catching would end
    only this solve and let the search go on to the next T, and a Python handler cannot run while
    the main thread is inside the solver; so the solve runs on a thread and the main thread,
    waiting, takes the KeyboardInterrupt, stops the search and re-raises it."""
    import threading

    solver.parameters.catch_sigint_signal = False
    out: list[int] = []
    t = threading.Thread(target=lambda: out.append(solver.Solve(model)), name="cp-sat", daemon=True)
    t.start()
    try:
        while t.is_alive():
            t.join(0.1)
    except KeyboardInterrupt:
        solver.StopSearch()
        t.join()
        raise
    return out[0]


def _extract(solver, mm: _Model, M: int) -> list[list[tuple[int, int]]]:
    return [[next(c for c, v in mm.x[u][t].items() if solver.Value(v)) for t in range(mm.T + 1)] for u in range(M)]


# --------------------------------------------------------------------------- routes -> actions


def requested_actions(
    mission: Mission, routes: list[list[tuple[int, int]]]
) -> tuple[list[list[int]], list[list[bool]]]:
    """Open-loop actions that make the World fly ``routes`` (per UAV, T+1 cells), and the holds.

    A move is its direction; a hold is a request the World refuses: off the grid where the
    cell is on an edge, else into a cell that the priority rule or the closed launch cell
    forbids at that slot. Raises ValueError where a hold has no illegal request (the plan
    would not be realisable)."""
    H, W, M = mission.area.rows, mission.area.cols, len(routes)
    L = tuple(mission.uav.initial_cell)
    T = len(routes[0]) - 1
    grounded = [[True] * (T + 1) for _ in range(M)]
    for u in range(M):
        for t in range(1, T + 1):
            grounded[u][t] = grounded[u][t - 1] and routes[u][t] == L
    actions = [[0] * T for _ in range(M)]
    holds = [[False] * T for _ in range(M)]
    for u in range(M):
        for s in range(T):
            a, b = routes[u][s], routes[u][s + 1]
            step = (b[0] - a[0], b[1] - a[1])
            if step != (0, 0):
                actions[u][s] = next(d for d in range(len(MOVES)) if tuple(int(v) for v in MOVES[d]) == step)
                continue
            holds[u][s] = True
            wait = any(grounded[v][s] for v in range(M))
            for d in range(len(MOVES)):
                n = (a[0] + int(MOVES[d][0]), a[1] + int(MOVES[d][1]))
                blocked = (
                    not (0 <= n[0] < H and 0 <= n[1] < W)
                    or any(routes[j][s] == n and not grounded[j][s] for j in range(u + 1, M))
                    or any(routes[i][s + 1] == n and not grounded[i][s + 1] for i in range(u))
                    or (n == L and wait and not grounded[u][s])
                )
                if blocked:
                    actions[u][s] = d
                    break
            else:
                raise ValueError(f"UAV {u} holds at {a} in slot {s + 1} with no illegal request")
    return actions, holds


def replay(mission: Mission, actions: list[list[int]], seed: int = 0) -> dict:
    """Fly ``actions`` (per UAV, one per slot) open loop in a World (B = 1).

    Returns the cells reached per slot, the holds the World counted, and the first slot at
    which C >= rho_c (None if never). Coverage does not depend on the users or the seed."""
    world = World(mission, 1, seed=seed)
    M, T = mission.uav.count, len(actions[0]) if actions else 0
    cells = [[tuple(int(v) for v in world.state.cell[0, u])] for u in range(M)]
    holds = [[] for _ in range(M)]
    first = 0 if world.state.coverage[0] >= mission.task.rho_c - 1e-12 else None
    coverage = [float(world.state.coverage[0])]
    for s in range(T):
        res = world.step(np.array([[actions[u][s] for u in range(M)]]))
        for u in range(M):
            cells[u].append(tuple(int(v) for v in world.state.cell[0, u]))
            holds[u].append(bool(res.hovered[0, u]))
        coverage.append(float(world.state.coverage[0]))
        if first is None and coverage[-1] >= mission.task.rho_c - 1e-12:
            first = s + 1
    return {
        "cells": cells,
        "holds": holds,
        "coverage": coverage,
        "coverage_slot": first,
        "collisions": int(world.collisions[0]),
    }


# --------------------------------------------------------------------------- the solve


@dataclass
class OptimumResult:
    mission: str
    status: str  # "optimal", "feasible" (not proven), "unknown" (nothing found), "infeasible" (not within budget)
    slots: int | None  # best T found
    lower_bound: int  # proven: T >= this
    coverage_bound: int  # policies.planners.bound.coverage_bound
    target_cells: int
    solve_s: float
    attempts: list[dict] = field(default_factory=list)  # per T tried: status, wall time
    routes: list[list[tuple[int, int]]] | None = None  # per UAV, T+1 cells (row, col)
    actions: list[list[int]] | None = None  # per UAV, T requested actions
    holds: list[list[bool]] | None = None  # per UAV, T: the model holds (an illegal request)
    replay: dict | None = None  # the World's replay and the verdict

    @property
    def gap(self) -> int | None:
        return None if self.slots is None else self.slots - self.lower_bound

    def to_json(self) -> dict:
        d = asdict(self)
        d["gap"] = self.gap
        if self.actions is not None:
            d["action_names"] = [[MOVE_NAMES[a] for a in row] for row in self.actions]
        return d


def verify(mission: Mission, routes, actions, holds, slots: int, seed: int = 0) -> dict:
    """Replay in the World and compare with the plan: cells, holds, and the first slot of C >= rho_c."""
    rep = replay(mission, actions, seed=seed)
    want = [[tuple(c) for c in r] for r in routes]
    checks = {
        "cells_match": rep["cells"] == want,
        "holds_match": rep["holds"] == holds,
        "coverage_slot_matches": rep["coverage_slot"] == slots,
        "no_collisions": rep["collisions"] == 0,
    }
    return {
        "ok": all(checks.values()),
        **checks,
        "coverage_slot": rep["coverage_slot"],
        "coverage": rep["coverage"][-1],
        "holds": int(sum(map(sum, rep["holds"]))),
        "seed": seed,
    }


def solve(mission: Mission, time_limit_s: float = 60.0, workers: int = 2, symmetry: bool = True,
          progress: Callable[[str], None] | None = None) -> OptimumResult:  # fmt: skip
    """Feasibility for T = bound, bound + 1, ... up to the energy budget; the first feasible T
    is the optimum when all smaller T were proven infeasible. ``progress`` hears a line as each
    attempt starts and ends: the T tried, its outcome, the best plan found and the proven bound
    so far (a search of many minutes says where it stands).

    Each attempt of the upward search gets at most half of the time left, so that an attempt
    that times out (the lower bound stays there) still leaves time to find a plan at a larger
    T. Once a plan is found, the time left goes to the smallest unproven T: proven infeasible,
    the lower bound rises; feasible, it is the new best plan."""
    from policies.planners.bound import coverage_bound

    cp_model = _cp_model()
    start = time.perf_counter()
    M = mission.uav.count
    lb = coverage_bound(mission, mission.task.rho_c)
    res = OptimumResult(
        mission=mission.mission.name,
        status="unknown",
        slots=None,
        lower_bound=lb,
        coverage_bound=lb,
        target_cells=target_cells(mission),
        solve_s=0.0,
    )

    def left() -> float:
        return time_limit_s - (time.perf_counter() - start)

    def attempt(slots: int, limit: float) -> str:
        t0 = time.perf_counter()
        if progress is not None:
            progress(f"T = {slots}: searching (up to {limit:.0f} s)")
        mm = build_model(mission, slots, symmetry=symmetry)
        solver = cp_model.CpSolver()
        solver.parameters.max_time_in_seconds = max(limit - (time.perf_counter() - t0), 0.01)
        solver.parameters.num_workers = workers
        solver.parameters.linearization_level = 2  # the LP with all constraints: refutes T = 15 on paper-default
        st = _interruptible_solve(solver, mm.model)
        res.attempts.append(
            {"slots": slots, "status": solver.StatusName(st), "wall_s": round(time.perf_counter() - t0, 3)}
        )
        if st in (cp_model.OPTIMAL, cp_model.FEASIBLE):
            res.slots, res.routes = slots, _extract(solver, mm, M)
            out = "feasible"
        else:
            out = "infeasible" if st == cp_model.INFEASIBLE else "unknown (time limit)"
        if progress is not None:
            # the bound as proven once this attempt is counted (the loops below raise it)
            bound = res.lower_bound + (out == "infeasible" and slots == res.lower_bound)
            best = f"T = {res.slots}" if res.slots is not None else "none yet"
            progress(f"T = {slots}: {out} in {time.perf_counter() - t0:.0f} s; best plan {best}, proven T >= {bound}")
        return out.split(" ")[0]

    proven = True  # every T below the current one is infeasible
    slots = lb
    while slots <= mission.slots_per_budget and left() > 0:
        out = attempt(slots, left() / 2 if left() > 1 else left())
        if out == "feasible":
            break
        if out == "infeasible" and proven:
            res.lower_bound = slots + 1
        proven = proven and out == "infeasible"
        slots += 1
    else:
        if proven and res.slots is None and left() > 0:
            res.status = "infeasible"
    # the smallest unproven T, with all the time left
    while res.slots is not None and res.lower_bound < res.slots and left() > 0:
        out = attempt(res.lower_bound, left())
        if out == "infeasible":
            res.lower_bound += 1
        elif out == "unknown":
            break
    if res.slots is not None:
        res.status = "optimal" if res.lower_bound == res.slots else "feasible"
    res.solve_s = round(time.perf_counter() - start, 3)
    if res.routes is not None:
        res.actions, res.holds = requested_actions(mission, res.routes)
        res.replay = verify(mission, res.routes, res.actions, res.holds, res.slots)
    return res


def format_result(res: OptimumResult, out: str | None = None) -> str:
    """Human-readable summary of :func:`solve`."""
    tries = ", ".join(f"T={a['slots']} {a['status']} {a['wall_s']:.1f} s" for a in res.attempts)
    lines = []
    if res.slots is None:
        what = "no plan within the energy budget" if res.status == "infeasible" else "no plan found in the time limit"
        lines.append(f"mission {res.mission}: coverage optimum: {what} (proven T >= {res.lower_bound})")
    else:
        proof = "optimal" if res.status == "optimal" else f"best found, not proven: gap {res.gap}"
        lines.append(f"mission {res.mission}: coverage optimum T = {res.slots} slots ({proof}), C >= rho_c = "
                     f"{res.target_cells} cells")  # fmt: skip
    lines.append(f"  lower bounds: policies.planners.bound {res.coverage_bound}, proven here {res.lower_bound}")
    lines.append(f"  solve {res.solve_s:.1f} s ({tries})")
    if res.replay is not None:
        r = res.replay
        verdict = "OK" if r["ok"] else "MISMATCH"
        lines.append(
            f"  replay in the World (seed {r['seed']}): C >= rho_c first at slot {r['coverage_slot']}, "
            f"cells {'match' if r['cells_match'] else 'DIFFER'}, holds {r['holds']} "
            f"({'as planned' if r['holds_match'] else 'NOT as planned'}), collisions "
            f"{'none' if r['no_collisions'] else 'SOME'}: {verdict}"
        )
    if out:
        lines.append(f"  routes written to {out}")
    return "\n".join(lines)
