"""The house as built (docs/ARCHITECTURE.md): three floors, no import circles, rooms of bounded size.

Read from the source with ``ast`` (nothing is imported), so the test sees every import, the
ones inside functions included: a circle hidden in a function body is still a circle a reader
has to untangle. Imports under ``if TYPE_CHECKING:`` are not counted (they never run).
"""

from __future__ import annotations

import ast
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: The floors, bottom first: a module may import its own floor and those below, never above.
FLOORS = ("sim_bridge", "policies", "planner")
#: Inside a floor, its packages bottom first (a module outside them, e.g. sim_bridge.simulator,
#: sits on top of its floor).
LAYERS = {
    "sim_bridge": ("bus", "world", "vehicles"),
    "policies": ("planners", "learner", "experiments"),
}
MAX_LINES = 1000
EXPLAIN_FROM = 800


def _modules() -> dict[str, Path]:
    mods = {}
    for floor in FLOORS:
        for path in sorted((ROOT / floor).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods[".".join(parts)] = path
    return mods


MODULES = _modules()


def _resolve(name: str) -> str | None:
    """The project module an import of ``name`` loads (a name imported from a module: that module)."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _type_checking_nodes(tree: ast.AST) -> set[int]:
    skip: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            skip.update(id(sub) for sub in ast.walk(node))
    return skip


def imports_of(module: str) -> set[str]:
    """The project modules ``module`` imports, anywhere in its body."""
    path = MODULES[module]
    tree = ast.parse(path.read_text())
    skip = _type_checking_nodes(tree)
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            found.update(r for a in node.names if (r := _resolve(a.name)))
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join([*up, base] if base else up)
            found.update(r for a in node.names if (r := _resolve(f"{base}.{a.name}")))
    found.discard(module)
    return found


GRAPH = {m: imports_of(m) for m in MODULES}


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan's algorithm, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            v, children = work[-1]
            w = next(children, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    found.append(sorted(comp))
    return found


def test_the_circle_finder_finds_a_circle() -> None:
    """The finder itself: a planted circle a -> b -> c -> a is found, a chain is not."""
    assert circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert circles({"a": {"b"}, "b": {"c"}, "c": set()}) == []


def test_no_module_imports_itself_back_through_others() -> None:
    """No import circle anywhere: what two modules both need lives in a module both import."""
    assert circles(GRAPH) == []


def test_no_floor_imports_the_one_above() -> None:
    """planner may import policies and sim_bridge, policies may import sim_bridge, never upwards."""
    upward = [
        f"{m} -> {w}"
        for m, ws in GRAPH.items()
        for w in ws
        if FLOORS.index(w.split(".")[0]) > FLOORS.index(m.split(".")[0])
    ]
    assert upward == []


def _layer(module: str) -> int:
    floor, *rest = module.split(".")
    layers = LAYERS.get(floor, ())
    return layers.index(rest[0]) if rest and rest[0] in layers else len(layers)


def test_packages_of_a_floor_import_only_downwards() -> None:
    """Inside sim_bridge: bus <- world <- vehicles <- the simulator; inside policies: planners <-
    learner <- experiments (and the registry). A package imports its own layer and those below."""
    wrong = [
        f"{m} -> {w}"
        for m, ws in GRAPH.items()
        for w in ws
        if m.split(".")[0] == w.split(".")[0] and _layer(w) > _layer(m)
    ]
    assert wrong == []


def test_every_package_says_what_lives_there() -> None:
    """Each package's __init__ has a docstring (what lives there, what it may import)."""
    bare = [
        m for m, p in MODULES.items() if p.name == "__init__.py" and not ast.get_docstring(ast.parse(p.read_text()))
    ]
    assert bare == []


@pytest.mark.parametrize("module", sorted(MODULES))
def test_no_room_is_too_big(module: str) -> None:
    """No module over 1,000 lines; one over 800 says in its docstring why it is one file."""
    path = MODULES[module]
    lines = len(path.read_text().splitlines())
    assert lines <= MAX_LINES, f"{path.relative_to(ROOT)}: {lines} lines"
    if lines > EXPLAIN_FROM:
        doc = ast.get_docstring(ast.parse(path.read_text())) or ""
        assert "on purpose" in doc, f"{path.relative_to(ROOT)}: {lines} lines and no word on why it is one file"


def test_a_planner_written_against_the_old_path_still_imports_and_is_told_where_it_moved() -> None:
    """docs/PLANNERS.md said ``from policies.planning import Planner`` for a long time: such a
    planner still loads, and the warning names the new home."""
    code = (
        "import warnings; warnings.simplefilter('error', DeprecationWarning)\n"
        "try:\n    import policies.planning\nexcept DeprecationWarning as w:\n    print(w)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert "policies.planners.protocol" in out.stdout, out.stderr
    from policies.planners.protocol import Planner

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        import policies.planning as old

    assert old.Planner is Planner
