"""No import cycle between the project's modules.

The graph is built from the source with ``ast``: an edge A → B for every ``import B`` or
``from B import ...`` in A, at module level or inside a function (a function-level import that
closes a cycle only hides it), but not under ``if TYPE_CHECKING:`` (annotations only, never run).
``from P import name`` is an edge to the submodule ``P.name`` when that is a module of the project,
else to the package ``P`` itself (its ``__init__``). tests/hil/test_layers.py holds the rules between
packages; this test holds the modules to a graph without cycles.
"""
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("hil", "drivers", "control", "sim_target", "logs")

# The cycles that remain, each as the modules of its strongly connected component, sorted. This
# list only shrinks: a module that joins a cycle (a new cycle, or a known one grown) fails the
# test, and so does an entry that is no longer a cycle (remove it).
KNOWN_CYCLES: set[tuple[str, ...]] = set()  # none: the last (hil.bench and its sections) ended with hil/bench/


def _module_of(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _project_modules() -> dict[str, Path]:
    out = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            out[_module_of(path)] = path
        for path in sorted((ROOT / package).rglob("*.c")):  # compiled extension modules
            out.setdefault(_module_of(path), path)
    return out


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or \
        (isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _import_nodes(tree: ast.AST):
    """Every import statement, skipping the bodies of ``if TYPE_CHECKING:``."""
    stack = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            stack.extend(node.orelse)
            continue
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        stack.extend(ast.iter_child_nodes(node))


def _package_of(module: str, path: Path) -> str:
    return module if path.name == "__init__.py" else module.rpartition(".")[0]


def import_graph() -> dict[str, set[str]]:
    modules = _project_modules()
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for module, path in modules.items():
        if path.suffix != ".py":
            continue
        for node in _import_nodes(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                base = node.module or ""
                if node.level:
                    pkg = _package_of(module, path).split(".")
                    pkg = pkg[:len(pkg) - (node.level - 1)]
                    base = ".".join(pkg + ([base] if base else []))
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
            graph[module].update(t for t in targets if t in modules and t != module)
    return graph


def components(graph: dict[str, set[str]]) -> list[tuple[str, ...]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:  # (recursion depth: at most the number of modules)
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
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
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(tuple(c) for c in found)


def cycle_through(graph: dict[str, set[str]], comp: tuple[str, ...]) -> tuple[str, ...]:
    """A shortest cycle from the component's first module back to it, for the message."""
    members = set(comp)
    start = comp[0]
    # the shortest way back to start from start, inside the component (breadth first)
    prev: dict[str, str] = {}
    frontier = [start]
    found = None
    while frontier and found is None:
        nxt = []
        for v in frontier:
            for w in sorted(graph[v] & members):
                if w == start:
                    found = v
                    break
                if w not in prev:
                    prev[w] = v
                    nxt.append(w)
            if found is not None:
                break
        frontier = nxt
    path = [found]
    while path[-1] != start:
        path.append(prev[path[-1]])
    return tuple(reversed(path))


def _named(cycle: tuple[str, ...]) -> str:
    return " -> ".join(cycle + cycle[:1])


def test_the_import_graph_knows_the_modules():
    graph = import_graph()
    assert "hil.config" in graph and "hil.config_control" in graph["hil.config"]
    assert "hil.setpoint" in graph["hil.config_control"]
    assert "hil.config_fields" in graph["hil.config"]


def test_no_import_cycle_between_the_project_modules():
    graph = import_graph()
    found = components(graph)
    new = [c for c in found if c not in KNOWN_CYCLES]
    gone = sorted(KNOWN_CYCLES - set(found))
    assert not new, "import cycle(s): " + "; ".join(_named(cycle_through(graph, c)) for c in new)
    assert not gone, ("no longer cycles, remove them from KNOWN_CYCLES: " + "; ".join(map(", ".join, gone)))


def test_the_cycle_finder_names_a_cycle():
    graph = {"a": {"b", "d"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": {"a"}}
    assert components(graph) == [("a", "b", "c", "d")]
    assert cycle_through(graph, ("a", "b", "c", "d")) == ("a", "d")
    assert components({"a": {"b"}, "b": set()}) == []
