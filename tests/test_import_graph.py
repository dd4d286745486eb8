"""Every import inside src/lpwm runs one way: the import graph has no cycle.

The graph is built statically from the syntax tree of every module, so imports inside
functions (made at call time) count as much as those at the top. An import of `lpwm.a.b` is an
edge to `lpwm.a.b` and to the packages above it that the importer is not itself inside of
(importing `lpwm.a.b` runs `lpwm/a/__init__.py` first). Imports by a computed name
(`importlib.import_module(name)`, used by the command-line dispatcher and the registries of
generators and readers) are not edges.
"""
from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"


def module_files(root: Path) -> dict[str, tuple[Path, bool]]:
    """Dotted module name -> (file, is a package) for every .py file under `root`."""
    mods = {}
    for path in sorted(root.rglob("*.py")):
        parts = list(path.relative_to(root).with_suffix("").parts)
        is_pkg = parts[-1] == "__init__"
        if is_pkg:
            parts = parts[:-1]
        mods[".".join(parts)] = (path, is_pkg)
    return mods


def _targets(node: ast.AST, module: str, is_pkg: bool, mods: dict) -> list[str]:
    """The modules of `mods` that one import statement names."""
    def known(name: str) -> str | None:  # the innermost module of mods that `name` lies in
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    if isinstance(node, ast.Import):
        return [t for t in (known(a.name) for a in node.names) if t]
    if node.level:  # relative: from .x import y
        base = (module if is_pkg else module.rpartition(".")[0]).split(".")
        base = base[:len(base) - (node.level - 1)]
        full = ".".join(base + ([node.module] if node.module else []))
    else:
        full = node.module or ""
    out = []
    for alias in node.names:
        sub = f"{full}.{alias.name}"
        t = sub if sub in mods else known(full)
        if t:
            out.append(t)
    return out


def import_graph(root: Path, package: str) -> dict[str, dict[str, int]]:
    """module -> {imported module: line of the first such import} for the modules of
    `package` under `root` (module docstring)."""
    mods = {m: v for m, v in module_files(root).items() if m == package or m.startswith(package + ".")}
    graph: dict[str, dict[str, int]] = {}
    for module, (path, is_pkg) in mods.items():
        edges: dict[str, int] = {}
        own = {module.rsplit(".", i)[0] for i in range(module.count(".") + 1)}
        if not is_pkg:
            own.discard(module)
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if not isinstance(node, (ast.Import, ast.ImportFrom)):
                continue
            for target in _targets(node, module, is_pkg, mods):
                parts = target.split(".")
                for i in range(1, len(parts) + 1):  # the target and the packages above it
                    name = ".".join(parts[:i])
                    if name in mods and name not in own and name != module:
                        edges.setdefault(name, node.lineno)
        graph[module] = edges
    return graph


def find_cycles(graph: dict[str, dict[str, int]]) -> list[list[str]]:
    """One cycle (a list of modules, the first repeated at the end) per strongly connected
    component of more than one module or with a self-edge (Tarjan's algorithm)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[set[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, {}):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1 or v in graph.get(v, {}):
                components.append(comp)

    for v in sorted(graph):
        if v not in index:
            visit(v)
    cycles = []
    for comp in components:
        start = min(comp)
        path, seen = [start], {start}
        while True:  # walk inside the component until a module repeats
            nxt = min(w for w in graph[path[-1]] if w in comp)
            if nxt in seen:
                cycles.append(path[path.index(nxt):] + [nxt])
                break
            path.append(nxt)
            seen.add(nxt)
    return cycles


def describe(cycle: list[str], graph: dict[str, dict[str, int]]) -> str:
    return " -> ".join(f"{a} (line {graph[a][b]})" for a, b in zip(cycle, cycle[1:], strict=False)) + f" -> {cycle[-1]}"


def test_lpwm_has_no_import_cycle():
    graph = import_graph(SRC, "lpwm")
    assert len(graph) > 50  # every module was read
    cycles = find_cycles(graph)
    assert not cycles, "import cycles in src/lpwm:\n" + "\n".join(describe(c, graph) for c in cycles)


def test_graph_holds_function_level_and_package_edges():
    graph = import_graph(SRC, "lpwm")
    assert "lpwm.world_model" in graph["lpwm.models"]  # top-level import
    assert "lpwm.models" in graph["lpwm.train.checkpoint"]  # import inside load_model
    # importing lpwm.conditioning.model runs lpwm/conditioning/__init__.py first
    assert "lpwm.conditioning" in graph["lpwm.models"]
    assert "lpwm.conditioning" not in graph["lpwm.conditioning.helpers"]  # its own package


def test_a_call_time_cycle_is_found_and_named(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("from pkg.sub import b\n")
    (pkg / "a.py").write_text("import os\n\n\ndef f():\n    from pkg.sub.b import g\n    return g\n")
    (pkg / "sub" / "b.py").write_text("from .. import a\n")
    (pkg / "c.py").write_text("from pkg import a\n")
    graph = import_graph(tmp_path, "pkg")
    assert graph["pkg.a"] == {"pkg.sub": 5, "pkg.sub.b": 5}
    assert graph["pkg.sub.b"] == {"pkg.a": 1}
    assert graph["pkg.c"] == {"pkg.a": 1}
    cycles = find_cycles(graph)
    assert len(cycles) == 1 and set(cycles[0]) == {"pkg.a", "pkg.sub", "pkg.sub.b"}
    assert cycles[0][0] == cycles[0][-1]
    text = describe(cycles[0], graph)
    assert "pkg.a (line 5)" in text
    (pkg / "sub" / "b.py").write_text("import os\n")
    assert find_cycles(import_graph(tmp_path, "pkg")) == []
