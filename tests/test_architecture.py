"""The core's shape: imports run one way (no cycle, the geometric base imports no capability),
modules stay small, the worker's script is only an entry point.

The import graph is read from the source with ``ast``, function-level (lazy) imports included:
a lazy import still ties two modules together, it only hides the cycle until a call.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CORE = ROOT / "mpar_addon"
# the geometric base
BASE = ("errors", "fileio", "frames", "geometry", "rig", "projector_calibration", "wall", "tags", "surfaces")
MAX_MODULE_LINES = 1000
MAX_ENTRY_POINT_LINES = 250


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def core_modules() -> dict[str, Path]:
    return {module_name(p): p for p in sorted(CORE.rglob("*.py"))}


def imports_of(name: str, path: Path, known: set[str]) -> set[str]:
    """The core modules ``name`` imports anywhere in its file (``from . import x`` resolved)."""
    is_pkg = path.name == "__init__.py"
    package = name if is_pkg else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            targets = [mod] + [f"{mod}.{a.name}" for a in node.names]  # `from pkg import module`
        else:
            continue
        for t in targets:
            # the deepest core module the target names (`a.b.c` -> `a.b` when c is a function)
            while t and t not in known:
                t = t.rpartition(".")[0]
            if t and t != name:
                found.add(t)
    return found


def import_graph() -> dict[str, set[str]]:
    mods = core_modules()
    known = set(mods)
    graph = {name: imports_of(name, path, known) for name, path in mods.items()}
    # A package's __init__ runs before any of its modules: importing `a.b.c` imports `a` and `a.b`
    # too, but those edges only matter if an __init__ imports back down, which the graph keeps.
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of the graph (as the list of modules around it), or ``None``."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    stack: list[str] = []

    def visit(n: str) -> list[str] | None:
        state[n] = 1
        stack.append(n)
        for m in sorted(graph.get(n, ())):
            if state.get(m) == 1:
                return stack[stack.index(m) :] + [m]
            if m not in state:
                found = visit(m)
                if found:
                    return found
        stack.pop()
        state[n] = 2
        return None

    for n in sorted(graph):
        if n not in state:
            found = visit(n)
            if found:
                return found
    return None


def test_the_graph_reader_sees_lazy_and_relative_imports(tmp_path: Path) -> None:
    # a small package with a cycle hidden in a function: the reader must see it
    pkg = tmp_path / "mpar_addon"
    (pkg / "io").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "io" / "__init__.py").write_text("")
    (pkg / "io" / "a.py").write_text("def f():\n    from .b import g\n")
    (pkg / "io" / "b.py").write_text("from . import a\n")
    mods = {module_name_in(tmp_path, p): p for p in pkg.rglob("*.py")}
    graph = {n: imports_of(n, p, set(mods)) for n, p in mods.items()}
    assert graph["mpar_addon.io.a"] == {"mpar_addon.io.b"}
    assert graph["mpar_addon.io.b"] == {"mpar_addon.io", "mpar_addon.io.a"}
    assert find_cycle(graph) in (
        ["mpar_addon.io.a", "mpar_addon.io.b", "mpar_addon.io.a"],
        ["mpar_addon.io.b", "mpar_addon.io.a", "mpar_addon.io.b"],
    )


def module_name_in(root: Path, path: Path) -> str:
    rel = path.relative_to(root).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def test_no_import_cycle_in_the_core() -> None:
    graph = import_graph()
    assert "mpar_addon.io.sinks" in graph and "mpar_addon.io.sink_base" in graph["mpar_addon.io.http"]
    cycle = find_cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


def test_the_geometric_base_imports_no_capability() -> None:
    graph = import_graph()
    base = {f"mpar_addon.{b}" for b in BASE}
    for name in sorted(base):
        above = {m for m in graph[name] if m not in base and m != "mpar_addon"}
        assert not above, f"{name} imports {sorted(above)}"


def test_the_sink_base_and_options_import_no_sink() -> None:
    graph = import_graph()
    assert not {m for m in graph["mpar_addon.io.sink_base"] if m.startswith("mpar_addon.io.")}
    assert graph["mpar_addon.io.options"] == set()  # light: the command line reads it first


def _line_count(path: Path) -> int:
    return len(path.read_text(encoding="utf-8").splitlines())


def test_no_module_over_1000_lines() -> None:
    files = sorted([*CORE.rglob("*.py"), *(ROOT / "operators").rglob("*.py")])
    over = {str(p.relative_to(ROOT)): n for p in files if (n := _line_count(p)) > MAX_MODULE_LINES}
    assert not over, over


def test_the_entry_point_is_small() -> None:
    assert _line_count(ROOT / "run_projection.py") <= MAX_ENTRY_POINT_LINES


#: The core's rooms from the bottom up (docs/CONTRACTS.md): a module imports only from its own
#: room or the rooms below it.
ROOMS = ("base", "motion", "sim", "loop", "io", "bim", "rf", "worker")
LOOP = ("registration", "tag_detect", "projector_markers", "overlay", "session", "session_config", "scene", "evaluate",
        "calibrate", "schema", "tag_sheet", "selfcal", "calibrated", "surface_session")  # fmt: skip


def room_of(module: str) -> str:
    parts = module.split(".")
    if len(parts) >= 3 or (len(parts) == 2 and parts[1] in ROOMS):
        return parts[1]
    if len(parts) == 2 and parts[1] in LOOP:
        return "loop"
    return "base"


def test_the_rooms_import_downwards_only() -> None:
    graph = import_graph()
    rank = {r: i for i, r in enumerate(ROOMS)}
    upward = sorted(
        f"{m} -> {d}" for m, deps in graph.items() for d in deps if rank[room_of(d)] > rank[room_of(m)]
    )
    assert not upward, upward
