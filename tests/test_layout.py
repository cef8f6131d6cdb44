"""The package's layout: no import cycles, the core importing no algorithm and no env, and small modules.

Imports are read from the source with ``ast`` (every ``import`` and ``from ... import`` of the project's own
packages, at module level, inside functions and under ``TYPE_CHECKING`` alike), so the graph is the code's as
written, not what happens to be imported at run time.
"""

from __future__ import annotations

import ast
import os

import networkx as nx
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKAGES = ("sb3_deco", "sb3_deco_envs")
MAX_LINES = 500


def module_files() -> dict[str, str]:
    """:return: module name -> file, for every module of the project's packages"""
    out = {}
    for package in PACKAGES:
        for folder, _, files in os.walk(os.path.join(ROOT, package)):
            for name in files:
                if name.endswith(".py"):
                    path = os.path.join(folder, name)
                    module = os.path.relpath(path, ROOT)[:-3].replace(os.sep, ".")
                    out[module.removesuffix(".__init__")] = path
    return out


def imported_modules(path: str, module: str, known: set[str]) -> set[str]:
    """:return: the project's modules that ``module`` (file ``path``) imports"""
    tree = ast.parse(open(path).read())
    package = module if path.endswith("__init__.py") else module.rpartition(".")[0]
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[: len(parts) - node.level + 1] + ([base] if base else []))
            # `from pkg import mod` imports the module pkg.mod where there is one, else names of pkg.
            names = [f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names]
        else:
            continue
        for name in names:
            while name and name not in known:
                name = name.rpartition(".")[0]
            if name and name != module:
                found.add(name)
    return found


def import_graph() -> nx.DiGraph:
    files = module_files()
    graph = nx.DiGraph()
    graph.add_nodes_from(files)
    for module, path in files.items():
        graph.add_edges_from((module, target) for target in imported_modules(path, module, set(files)))
    return graph


def test_the_import_graph_has_no_cycle():
    graph = import_graph()
    inits = {m for m, p in module_files().items() if p.endswith("__init__.py")}
    cycles = list(nx.simple_cycles(graph.subgraph(set(graph) - inits)))
    assert not cycles, f"import cycles: {cycles}"


def test_the_core_imports_no_algorithm_and_no_env():
    graph = import_graph()
    core = [m for m in graph if m.startswith("sb3_deco.common")]
    outside = ("sb3_deco.qdeco", "sb3_deco.vdeco", "sb3_deco.baselines", "sb3_deco.contrib", "sb3_deco_envs")
    wrong = sorted((m, t) for m in core for t in graph.successors(m) if t.startswith(outside) or t == "sb3_deco")
    assert not wrong, f"sb3_deco.common imports algorithms, envs or the package itself: {wrong}"


def test_the_envs_import_no_algorithm():
    graph = import_graph()
    algorithms = ("sb3_deco.qdeco", "sb3_deco.vdeco", "sb3_deco.baselines", "sb3_deco.contrib")
    algorithms += ("sb3_deco.common.agent.base_algorithm", "sb3_deco.common.team.team")
    wrong = sorted(
        (m, t) for m in graph if m.startswith("sb3_deco_envs") for t in graph.successors(m) if t.startswith(algorithms)
    )
    assert not wrong, f"the test beds import the algorithms: {wrong}"


@pytest.mark.parametrize("module", sorted(module_files()))
def test_no_module_is_over_500_lines(module):
    with open(module_files()[module]) as f:
        lines = sum(1 for _ in f)
    assert lines <= MAX_LINES, f"{module} has {lines} lines"


def test_the_reader_sees_the_edges_it_should():
    """The graph is not vacuous: it holds imports known to exist, of every kind the reader handles."""
    graph = import_graph()
    assert graph.has_edge("sb3_deco.common.team.team", "sb3_deco.common.team.loop")  # from x.y import Name
    assert graph.has_edge("sb3_deco_envs.spread_vec", "sb3_deco_envs.spread")
    assert graph.has_edge("sb3_deco.baselines.central", "sb3_deco.qdeco.qdeco")
    assert graph.number_of_edges() > 80


#: The folders of ``sb3_deco.common``, each importing only from those after it (and the shared modules directly in
#: ``sb3_deco.common``, which import no folder): the order the architecture page draws.
LAYERS = ("team", "agent", "estimation", "consensus", "vec_env")


def _layer(module: str) -> str | None:
    """:return: the folder of ``sb3_deco.common`` that ``module`` is in, ``"shared"`` for a module directly in it"""
    parts = module.split(".")
    if parts[:2] != ["sb3_deco", "common"] or len(parts) < 3:
        return None
    return parts[2] if parts[2] in LAYERS else "shared"


def test_the_core_folders_import_only_downwards():
    graph = import_graph()
    inits = {m for m, p in module_files().items() if p.endswith("__init__.py")}
    rank = {name: k for k, name in enumerate(LAYERS)} | {"shared": len(LAYERS)}
    folders = {_layer(m) for m in graph} - {None}
    assert folders == set(rank), f"sb3_deco.common's folders changed: {sorted(folders)}"
    wrong = sorted(
        (a, b)
        for a, b in graph.edges
        if a not in inits and _layer(a) and _layer(b) and _layer(a) != _layer(b) and rank[_layer(b)] < rank[_layer(a)]
    )
    assert not wrong, f"imports against the folders' order {LAYERS}: {wrong}"
