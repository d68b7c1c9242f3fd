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
    "io": {"schemas", "errors", "progress", "stats", "dtdata"},
    "learn": {"schemas", "errors", "io"},
    "quality": {"schemas", "errors", "io", "learn"},
    "sim": {"schemas", "errors", "rewards", "stats", "learn", "io", "dtdata"},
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


#: modules heavy enough to import only where used (each costs tens of milliseconds to seconds): the only ones a
#: function may import; "rich.progress" and the standard library's process pools (15 ms) because the CLI's own
#: import must stay at typer and rich's core
HEAVY = {"av", "h5py", "matplotlib", "mujoco", "numpy", "PIL", "polars", "pyarrow", "ray", "rerun", "rich.progress",
         "robosuite", "scipy", "torch", "multiprocessing", "concurrent.futures"}


def _heavy_name(name: str) -> str | None:
    return next((h for h in HEAVY if name == h or name.startswith(h + ".")), None)


def _split_imports(module: str) -> tuple[list[ast.stmt], list[ast.stmt]]:
    """(module-level imports, imports inside functions) of `module`; `if TYPE_CHECKING:` imports are neither."""
    path = MODULES[module]
    tree = ast.parse(path.read_text(), str(path))
    top: list[ast.stmt] = []
    todo: list[ast.stmt] = list(tree.body)
    while todo:  # module level, through top-level try / if blocks
        node = todo.pop()
        if isinstance(node, ast.Import | ast.ImportFrom):
            top.append(node)
        elif isinstance(node, ast.If) and "TYPE_CHECKING" not in ast.unparse(node.test):
            todo += node.body + node.orelse
        elif isinstance(node, ast.Try):
            todo += node.body + node.orelse + node.finalbody + [s for h in node.handlers for s in h.body]
    seen = {id(n) for n in top} | {id(n) for n in ast.walk(tree) if isinstance(n, ast.If)
                                   and "TYPE_CHECKING" in ast.unparse(n.test) for n in ast.walk(n)}
    inner = [n for n in ast.walk(tree) if isinstance(n, ast.Import | ast.ImportFrom) and id(n) not in seen]
    return top, inner


def _targets(module: str, node: ast.stmt) -> list[str]:
    """The modules an import statement loads: ours by module name, third-party by dotted name."""
    if isinstance(node, ast.Import):
        return [_owner(a.name) if a.name.split(".")[0] == "dtdata" else a.name for a in node.names]
    assert isinstance(node, ast.ImportFrom)
    base = node.module or ""
    if node.level:
        here = module.split(".") if MODULES[module].name == "__init__.py" else module.split(".")[:-1]
        base = ".".join(here[: len(here) - node.level + 1] + ([node.module] if node.module else []))
    if base.split(".")[0] != "dtdata":
        return [base]
    return [f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else _owner(base) for a in node.names]


SPLIT = {m: _split_imports(m) for m in MODULES}


def _loads_at_import(module: str, memo: dict[str, frozenset[str]] = {}) -> frozenset[str]:  # noqa: B006
    """The heavy third-party modules that importing `module` loads (through its own module-level imports)."""
    if module not in memo:
        memo[module] = frozenset()  # a cycle adds nothing
        out: set[str] = set()
        parts = module.split(".")
        deps = {".".join(parts[:i]) for i in range(1, len(parts))} & set(MODULES)  # its parents run first
        for node in SPLIT[module][0]:
            for t in _targets(module, node):
                if t in MODULES:
                    deps.add(t)
                elif (h := _heavy_name(t)) is not None:
                    out.add(h)
        for d in deps - {module}:
            out |= _loads_at_import(d)
        memo[module] = frozenset(out)
    return memo[module]


def test_the_heavy_scan_sees_the_heavy_modules():
    assert "torch" in _loads_at_import("dtdata.learn.model")
    assert "pyarrow" in _loads_at_import("dtdata.io.store")
    assert _loads_at_import("dtdata.cli") == frozenset()  # `dtdata --help` starts without any of them
    assert _loads_at_import("dtdata.engines") == frozenset()  # the CLI reads ENGINE_HELP from it
    assert "multiprocessing" in _loads_at_import("dtdata.engines.local")


def test_imports_inside_functions_only_defer_heavy_modules():
    """A function imports only a heavy third-party module, or one of ours that loads at import a heavy module
    its importer does not: everything else, light or already loaded, is imported at the top."""
    wrong = []
    for m in MODULES:
        for node in SPLIT[m][1]:
            for t in _targets(m, node):
                if t in MODULES:
                    if not _loads_at_import(t) - _loads_at_import(m):
                        wrong.append(f"{MODULES[m].relative_to(PACKAGE.parent)}:{node.lineno} imports {t} in a "
                                     f"function, deferring nothing (it loads {sorted(_loads_at_import(t))})")
                elif t.split(".")[0] != "dtdata" and _heavy_name(t) is None:
                    wrong.append(f"{MODULES[m].relative_to(PACKAGE.parent)}:{node.lineno} imports {t} in a "
                                 f"function: not a heavy module")
    assert wrong == []
