"""The layers of hocbf/: no import cycle (module- and function-level imports), the core below the fast path."""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / "hocbf"
#: the facade re-exports everything (the fast path too), so it may import anything
FACADE = "hocbf"
#: the generated-code layer: above the core, which reaches it only through hocbf.accelerator
FAST_PATH = "hocbf.fastpath"


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def imports_of(path: Path, modules: set[str]) -> set[str]:
    """The hocbf modules ``path`` imports, anywhere in it (``if TYPE_CHECKING:`` blocks never run, so skipped)."""
    name = module_name(path)
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    found: set[str] = set()

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and _type_checking(node):
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")
                anchor = anchor[:len(anchor) - (node.level - 1)]
                base = ".".join(anchor + ([base] if base else []))
            names = {f"{base}.{alias.name}" for alias in node.names}
            found.update(names & modules)  # `from . import x`: the module x
            if not names <= modules:  # a name defined in base itself
                found.add(base)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(ast.parse(path.read_text(), str(path)))
    # a module imports its packages too, but only their own imports matter for cycles: keep the modules named
    return {m for m in found if m in modules and m != name}


def import_graph() -> dict[str, set[str]]:
    files = sorted(ROOT.rglob("*.py"))
    modules = {module_name(p) for p in files}
    return {module_name(p): imports_of(p, modules) for p in files}


def cycles(graph: dict[str, set[str]]) -> list[frozenset[str]]:
    """The strongly connected components with more than one module (Tarjan), the facade left out."""
    graph = {k: {v for v in vs if v != FACADE} for k, vs in graph.items() if k != FACADE}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[frozenset[str]] = []

    def strong(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v), on_stack.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.add(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(frozenset(component))

    for v in sorted(graph):
        if v not in index:
            strong(v)
    return out


def test_the_walker_sees_function_level_imports(tmp_path) -> None:
    graph = import_graph()
    assert "hocbf.fastpath.plan" in graph["hocbf.fastpath.filter"]
    assert "hocbf.registry" in graph["hocbf.solver_choice"]  # imported inside choose_solver
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [frozenset("abc")]


def test_no_import_cycle_in_hocbf() -> None:
    found = set(cycles(import_graph()))
    assert not found, "import cycles in hocbf/: " + "; ".join(" <-> ".join(sorted(c)) for c in found)


def test_the_core_never_imports_the_fast_path() -> None:
    graph = import_graph()
    core = [m for m in graph if m != FACADE and not (m == FAST_PATH or m.startswith(FAST_PATH + "."))]
    bad = {m: sorted(d for d in graph[m] if d == FAST_PATH or d.startswith(FAST_PATH + ".")) for m in core}
    assert not {m: d for m, d in bad.items() if d}, bad
    assert FAST_PATH in graph[FACADE]  # the facade re-exports it


def test_the_fast_path_is_the_registrys_accelerator() -> None:
    from hocbf.accelerator import DEFAULT_ACCELERATOR
    from hocbf.fastpath import accelerate
    from hocbf.registry import lookup

    assert lookup("accelerators", DEFAULT_ACCELERATOR) is accelerate
