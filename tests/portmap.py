"""Which test modules share loopback ports: the map behind ``make test``'s two workers.

Run as a script (about 15 minutes: the loopback modules one after another)::

    .venv/bin/python tests/portmap.py

It runs every module that opens sockets (all but conftest's ``NO_SOCKETS``) with a
``sitecustomize`` that records each ``bind``, ``connect`` and ``sendto`` of Python sockets, in
the tests and in every process they start, under the test module that was running when the
process started (``PYTEST_CURRENT_TEST`` is inherited). zenoh and MAVSDK open their sockets in
native code, so each module's port literals count as its own too. Two modules conflict when one
owns (binds, or names) a port the other owns or sends to. It prints the conflicts, the groups
they form, and whether conftest's ``OWN_PORTS`` modules are really on ports of their own.
"""

from __future__ import annotations

import collections
import itertools
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from conftest import NO_SOCKETS, OWN_PORTS  # noqa: E402

LOGGER = """
import os, socket
_LOG, _seen = os.environ["PORTMAP_LOG"], set()
def _wrap(name):
    orig = getattr(socket.socket, name)
    def f(self, *a):
        addr = a[-1] if name == "sendto" else a[0]
        if isinstance(addr, tuple) and len(addr) >= 2 and isinstance(addr[1], int) and addr[1]:
            key = (os.environ.get("PYTEST_CURRENT_TEST", "?").split("::")[0], name, addr[1])
            if key not in _seen:
                _seen.add(key)
                with open(_LOG, "a") as out:
                    out.write("%s %s %d\\n" % key)
        return orig(self, *a)
    setattr(socket.socket, name, f)
for _n in ("bind", "connect", "sendto"):
    _wrap(_n)
"""
#: Numbers in the test files that are not ports (MAVLink ids, range ends in comments, limits).
NOT_PORTS = {65535, 65000, 31010, 24500, 24999, 20000, 40000}


def main() -> int:
    modules = sorted(p for p in (ROOT / "tests").glob("test_*.py") if p.stem.removeprefix("test_") not in NO_SOCKETS)
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "sitecustomize.py").write_text(LOGGER)
        log = Path(tmp) / "ports.log"
        env = {**os.environ, "PORTMAP_LOG": str(log), "PYTHONPATH": tmp + os.pathsep + os.environ.get("PYTHONPATH", "")}
        subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *map(str, modules),
                        *sys.argv[1:]], cwd=ROOT, env=env, check=False)  # fmt: skip
        lines = log.read_text().split("\n") if log.exists() else []
    own: dict[str, set[int]] = collections.defaultdict(set)
    sends: dict[str, set[int]] = collections.defaultdict(set)
    for line in filter(None, lines):
        path, kind, port = line.split()
        if path != "?" and int(port) not in (80, 443):
            (own if kind == "bind" else sends)[Path(path).stem.removeprefix("test_")].add(int(port))
    for p in modules:
        literals = {int(x) for x in re.findall(r"\b([1-6]\d{4})\b", p.read_text())}
        own[p.stem.removeprefix("test_")] |= literals - NOT_PORTS
    own["readme"] |= {7447}  # the README's walk-through: zenoh's default endpoint
    names = sorted(own)
    edges: dict[str, set[str]] = collections.defaultdict(set)
    for a, b in itertools.combinations(names, 2):
        shared = (own[a] & (own[b] | sends[b])) | (own[b] & (own[a] | sends[a]))
        if shared:
            edges[a].add(b)
            edges[b].add(a)
            print(f"conflict {a} / {b}: {sorted(shared)[:8]}")
    seen: set[str] = set()
    for name in names:
        if name not in seen:
            group, todo = set(), [name]
            while todo:
                x = todo.pop()
                if x not in group:
                    group.add(x)
                    todo += edges[x]
            seen |= group
            print("group:", " ".join(sorted(group)))
    wrong = sorted(m for m in OWN_PORTS if edges[m])
    print("OWN_PORTS modules that share ports:", wrong or "none")
    return 1 if wrong else 0


if __name__ == "__main__":
    sys.exit(main())
