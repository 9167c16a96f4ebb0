"""The package's import layers (docs/design.md): every import points down, and no module takes part in a cycle.

Layers, lowest first:

0. ``sb3_mattar.common``: layout, task contract, batched core base, TeamEnv, TeamVecEnv, task facts;
1. ``sb3_mattar.envs``: the task families and their registry;
2. ``sb3_mattar.mattar``: the algorithm;
3. the package facade ``sb3_mattar`` (its ``__init__``), then ``sb3_mattar.benchmark`` and ``sb3_mattar.zoo``
   on top, which nothing below imports.

Every import counts, also one inside a function. Left out: imports under ``if TYPE_CHECKING:`` (type
hints, never run).
"""

from __future__ import annotations

import ast
import pathlib

import sb3_mattar

PACKAGE = pathlib.Path(sb3_mattar.__file__).parent
LAYERS = {"sb3_mattar.common": 0, "sb3_mattar.envs": 1, "sb3_mattar.mattar": 2, "sb3_mattar": 3}
TOP = {"sb3_mattar.benchmark": 4, "sb3_mattar.zoo": 4}


def layer_of(module: str) -> int:
    for prefix, layer in TOP.items():
        if module == prefix or module.startswith(prefix + "."):
            return layer
    for prefix, layer in LAYERS.items():
        if prefix != "sb3_mattar" and (module == prefix or module.startswith(prefix + ".")):
            return layer
    return LAYERS["sb3_mattar"]


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _imports(tree: ast.AST, package: str) -> set[str]:
    """The sb3_mattar modules a module's code imports (relative imports resolved against ``package``)."""
    found: set[str] = set()

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node):
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(parts + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            found.add(base)
            # `from sb3_mattar import envs` imports the module sb3_mattar.envs
            found.update(f"{base}.{alias.name}" for alias in node.names)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(tree)
    return found


def module_graph(root: pathlib.Path = PACKAGE, extra_sources: dict[str, str] | None = None) -> dict[str, set[str]]:
    """Module -> the package's modules it imports. ``extra_sources`` (module -> code) replaces or adds modules."""
    sources = {}
    for path in sorted(root.rglob("*.py")):
        parts = ("sb3_mattar", *path.relative_to(root).with_suffix("").parts)
        is_package = parts[-1] == "__init__"
        module = ".".join(parts[:-1] if is_package else parts)
        sources[module] = (path.read_text(), is_package)
    for module, code in (extra_sources or {}).items():
        sources[module] = (code, sources.get(module, ("", False))[1])
    graph = {}
    for module, (code, is_package) in sources.items():
        package = module if is_package else module.rsplit(".", 1)[0]
        graph[module] = {name for name in _imports(ast.parse(code), package) if name in sources and name != module}
    return graph


def upward_edges(graph: dict[str, set[str]]) -> list[tuple[str, str]]:
    """Imports from a module to a module of a higher layer (the facade ``sb3_mattar`` counts as layer 3)."""
    return sorted((a, b) for a, targets in graph.items() for b in targets if layer_of(b) > layer_of(a))


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan's algorithm)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def strongconnect(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                strongconnect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            strongconnect(v)
    return found


def _without_package_inits(graph: dict[str, set[str]]) -> dict[str, set[str]]:
    # `import sb3_mattar.mattar.buffers` runs sb3_mattar/mattar/__init__.py first, which imports the
    # algorithm module: a subpackage's __init__ re-exporting its own modules is not a cycle of code
    return {a: {b for b in targets if not _is_init_of(b, a)} for a, targets in graph.items()}


def _is_init_of(package: str, module: str) -> bool:
    return module.startswith(package + ".")


def test_every_import_points_down() -> None:
    graph = module_graph()
    assert "sb3_mattar.common.vec_env" in graph and "sb3_mattar.mattar.mattar" in graph
    assert upward_edges(graph) == []


def test_no_module_takes_part_in_an_import_cycle() -> None:
    assert cycles(_without_package_inits(module_graph())) == []


def test_the_checks_fail_on_an_upward_import_and_on_a_cycle() -> None:
    # the ground layer importing the algorithm: an upward edge the real check must reject
    layout = (PACKAGE / "common" / "layout.py").read_text()
    upward = module_graph(extra_sources={"sb3_mattar.common.layout": layout + "\nfrom sb3_mattar.mattar import mattar\n"})
    assert ("sb3_mattar.common.layout", "sb3_mattar.mattar.mattar") in upward_edges(upward)
    # also when the import hides inside a function
    local = layout + "\ndef f():\n    from sb3_mattar.envs import grid\n"
    assert ("sb3_mattar.common.layout", "sb3_mattar.envs.grid") in upward_edges(
        module_graph(extra_sources={"sb3_mattar.common.layout": local})
    )
    # a type-only import is no edge
    typed = layout + "\nfrom typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from sb3_mattar.mattar import mattar\n"
    assert upward_edges(module_graph(extra_sources={"sb3_mattar.common.layout": typed})) == []
    # two modules of one layer importing each other
    policies = (PACKAGE / "mattar" / "policies.py").read_text()
    cyclic = module_graph(extra_sources={"sb3_mattar.mattar.policies": policies + "\nfrom sb3_mattar.mattar import buffers\n"})
    buffers = (PACKAGE / "mattar" / "buffers.py").read_text()
    cyclic.update(module_graph(extra_sources={"sb3_mattar.mattar.buffers": buffers + "\nimport sb3_mattar.mattar.policies\n"}))
    cyclic["sb3_mattar.mattar.policies"].add("sb3_mattar.mattar.buffers")
    assert ["sb3_mattar.mattar.buffers", "sb3_mattar.mattar.policies"] in cycles(_without_package_inits(cyclic))


def test_the_top_layer_is_imported_by_nothing_below() -> None:
    graph = module_graph()
    for module, targets in graph.items():
        if layer_of(module) < 4:
            assert not [t for t in targets if layer_of(t) == 4], module
