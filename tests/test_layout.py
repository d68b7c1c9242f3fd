"""The package's layout (docs/reference/layout.md) as the imports hold it: each room imports only the rooms
below it, no module imports another's private name, and the import graph has no cycle, counting the imports
inside functions too (a lazy import is still a dependency)."""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "dtdata"

#: room -> the rooms it may import, as docs/reference/layout.md's table says ("dtdata" is the package's root:
#: its version)
ALLOWED: dict[str, set[str]] = {
    "dtdata": set(),
    "schemas": set(),
    "errors": set(),
    "progress": set(),
    "stats": set(),
    "rewards": {"schemas", "errors"},
    "returns": {"schemas", "errors"},
    "engines": {"errors"},
    "io": {"schemas", "errors", "progress", "dtdata"},
    "learn": {"schemas", "errors", "io"},
    "quality": {"schemas", "errors", "io", "learn"},
    "sim": {"schemas", "errors", "rewards", "learn", "dtdata"},
    "runner": {"schemas", "errors", "progress", "io", "sim", "engines"},
    "viz": {"schemas", "errors", "progress", "io", "sim"},
    "dataset": {"schemas", "errors", "io", "quality", "learn"},
}
ALLOWED["pipelines"] = set(ALLOWED)  # everything above
ALLOWED["api"] = {"dataset", "pipelines"}
ALLOWED["cli"] = set(ALLOWED) - {"api"}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _room(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "dtdata"


def _owner(name: str) -> str:
    """The module `name` is, or the module it is an attribute of."""
    while name not in MODULES:
        name = name.rsplit(".", 1)[0]
    return name


def _imports(module: str) -> list[tuple[str, str | None, int]]:
    """(imported module, the name taken from it or None, line) for every import of ours in `module`."""
    path = MODULES[module]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(_owner(a.name), None, node.lineno) for a in node.names if a.name.split(".")[0] == "dtdata"]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                here = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
                base = ".".join(here[: len(here) - node.level + 1] + ([node.module] if node.module else []))
            if base.split(".")[0] != "dtdata":
                continue
            for a in node.names:
                full = f"{base}.{a.name}"
                out.append((full, None, node.lineno) if full in MODULES else (_owner(base), a.name, node.lineno))
    return out


GRAPH = {m: _imports(m) for m in MODULES}


def test_the_scan_sees_the_package():
    assert {"dtdata.cli", "dtdata.runner", "dtdata.quality.store", "dtdata.sim.workers"} <= set(MODULES)
    assert ("dtdata.runner", None) in {(t, n) for t, n, _ in GRAPH["dtdata.pipelines.relabel"]}
    assert {_room(m) for m in MODULES} == set(ALLOWED), "a room the layout does not name"


def test_each_room_imports_only_the_rooms_below_it():
    wrong = [f"{MODULES[m].relative_to(PACKAGE.parent)}:{line} imports {target} ({_room(m)} -> {_room(target)})"
             for m, imports in GRAPH.items() for target, _, line in imports
             if _room(target) != _room(m) and _room(target) not in ALLOWED[_room(m)]]
    assert wrong == []


def test_no_module_imports_another_modules_private_name():
    private = [f"{MODULES[m].relative_to(PACKAGE.parent)}:{line} takes {target}.{name}"
               for m, imports in GRAPH.items() for target, name, line in imports
               if name is not None and name.startswith("_") and target != m]
    assert private == []


def test_the_import_graph_has_no_cycle():
    edges: dict[str, set[str]] = defaultdict(set)
    for m, imports in GRAPH.items():
        edges[m] |= {t for t, _, _ in imports if t != m and not m.startswith(t + ".")}  # a package's own parent
    state: dict[str, int] = {}
    cycles: list[list[str]] = []

    def visit(node: str, path: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(edges[node]):
            if state.get(nxt) == 1:
                cycles.append(path[path.index(nxt):] + [nxt] if nxt in path else [node, nxt])
            elif nxt not in state:
                visit(nxt, [*path, nxt])
        state[node] = 2

    for m in sorted(MODULES):
        if m not in state:
            visit(m, [m])
    assert cycles == []
