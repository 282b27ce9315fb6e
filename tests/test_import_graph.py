"""Layering: no import cycle anywhere in the two packages, and core knows nothing of the viz stack.

Every ``import`` statement counts, also those inside functions and under ``TYPE_CHECKING``: a lazy
import still ties two modules together, and a cycle through one is a layering error all the same.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("acrossvam_core", "acrossvam_viz")
VIZ_LIBRARIES = ("rerun", "viser", "mcap", "mcap_protobuf", "foxglove_schemas_protobuf")


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path, name: str, known: set[str]) -> set[str]:
    """The project modules that ``path`` imports (``from pkg import mod`` resolves to the module)."""
    is_pkg = path.name == "__init__.py"
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".")[: len(name.split(".")) - node.level + (1 if is_pkg else 0)]
                mod = ".".join([*base, node.module] if node.module else base)
            else:
                mod = node.module or ""
            out.add(mod)
            out.update(f"{mod}.{a.name}" for a in node.names)
    resolved = set()
    for mod in out:
        while mod and mod not in known:
            mod = mod.rpartition(".")[0]
        if mod and mod != name:
            resolved.add(mod)
    return resolved


def import_graph() -> dict[str, set[str]]:
    files = {_module_name(p): p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")}
    known = set(files)
    return {name: _imports(path, name, known) for name, path in files.items()}


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
            # A package's __init__ importing its own submodules is how re-exports work, not a cycle.
            if v.startswith(w + ".") or w.startswith(v + "."):
                continue
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return cycles


def test_finder_sees_a_cycle() -> None:
    assert find_cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert find_cycles({"a": {"b"}, "b": set()}) == []


def package_graph(graph: dict[str, set[str]]) -> dict[str, set[str]]:
    """Modules folded into their layer (``acrossvam_core.train``, ``acrossvam_viz.sinks``, …)."""
    layer = lambda m: ".".join(m.split(".")[:2])  # noqa: E731
    out: dict[str, set[str]] = {}
    for mod, deps in graph.items():
        out.setdefault(layer(mod), set()).update(layer(d) for d in deps if layer(d) != layer(mod))
    return out


def test_no_import_cycle() -> None:
    cycles = find_cycles(import_graph())
    assert not cycles, "module import cycles: " + "; ".join(" ↔ ".join(c) for c in cycles)


def test_no_cycle_between_layers() -> None:
    cycles = find_cycles(package_graph(import_graph()))
    assert not cycles, "layer import cycles: " + "; ".join(" ↔ ".join(c) for c in cycles)


def test_core_does_not_import_the_viz_stack() -> None:
    graph = import_graph()
    for name in (n for n in graph if n.startswith("acrossvam_core")):
        assert not any(dep.startswith("acrossvam_viz") for dep in graph[name]), name
    for p in (ROOT / "acrossvam_core").rglob("*.py"):
        tree = ast.parse(p.read_text())
        mods = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        mods |= {n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and not n.level}
        assert not {m.split(".")[0] for m in mods} & set(VIZ_LIBRARIES), p
