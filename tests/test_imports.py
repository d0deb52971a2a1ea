"""The import graph of shared/, services/, studies/ and bench/ has no cycles, and its layers point
one way: ``shared`` (the pure core) imports neither ``services`` nor ``studies``; ``studies``
imports no service but the policy-name resolver; of the services only the CLI reaches a study.

The graph is read with ``ast`` from every ``.py`` file, imports inside functions included (a
lazy import that closes a cycle still ties two modules together, and breaks the day it is
hoisted); an import under ``if TYPE_CHECKING:`` never runs and is left out.
"""

from __future__ import annotations

import ast
import importlib
from collections.abc import Iterator
from pathlib import Path

import pytest

from studies import STUDIES

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("shared", "services", "studies", "bench")

# studies -> services: only this. It turns a policy name into a controller factory (a task's
# hand-crafted controller or a checkpoint file) and imports nothing but shared; it lives with the
# evaluator service, which resolves the same names for its matches.
STUDIES_MAY_IMPORT = {"services.evaluator.contenders"}
# services -> studies: only the CLI glue, whose `zenrl figures` / `tune` / `match --trajectories`
# run a study in process; no service on the bus depends on one.
SERVICES_THAT_RUN_STUDIES = {"services.cli_offline"}

Graph = dict[str, set[str]]


def _module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _imports(tree: ast.AST) -> Iterator[ast.Import | ast.ImportFrom]:
    """Every import statement, at any depth, except those only a type checker runs."""
    for node in ast.iter_child_nodes(tree):
        if isinstance(node, ast.Import | ast.ImportFrom):
            yield node
        if isinstance(node, ast.If) and _is_type_checking(node):
            yield from _imports(ast.Module(body=node.orelse, type_ignores=[]))
            continue
        yield from _imports(node)


def build_graph(root: Path = ROOT, packages: tuple[str, ...] = PACKAGES) -> Graph:
    """Module -> the modules of ``packages`` it imports (the deepest module each names)."""
    files = {
        _module_name(path, root): path
        for package in packages
        for path in sorted((root / package).rglob("*.py"))
    }

    def known(name: str) -> str | None:
        while name and name not in files:
            name = name.rpartition(".")[0]
        return name or None

    graph: Graph = {}
    for module, path in files.items():
        package = module if path.name == "__init__.py" else module.rpartition(".")[0]
        edges: set[str] = set()
        for node in _imports(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets = [known(alias.name) for alias in node.names]
            else:
                base = node.module or ""
                if node.level:
                    anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join([*anchor, *([base] if base else [])])
                # `from pkg import name` imports the module pkg.name where there is one, else pkg
                targets = [
                    f"{base}.{alias.name}" if f"{base}.{alias.name}" in files else known(base)
                    for alias in node.names
                ]
            edges.update(t for t in targets if t is not None and t != module)
        graph[module] = edges
    return graph


def cycles(graph: Graph) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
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
            visit(v)
    return sorted(found)


def _in(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


GRAPH = build_graph()


def test_the_graph_sees_every_package_and_function_level_imports():
    assert {m.split(".")[0] for m in GRAPH} == set(PACKAGES)
    # services.cli_offline imports the studies only inside its command functions
    assert any(_in(t, "studies") for t in GRAPH["services.cli_offline"])


def test_the_cycle_finder_finds_cycles(tmp_path: Path):
    (tmp_path / "pkg").mkdir()
    (tmp_path / "pkg" / "__init__.py").write_text("")
    (tmp_path / "pkg" / "a.py").write_text("from pkg.b import x\n")
    (tmp_path / "pkg" / "b.py").write_text("def f():\n    from . import a\n")
    (tmp_path / "pkg" / "c.py").write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import pkg.a\n"
    )
    graph = build_graph(tmp_path, ("pkg",))
    assert graph["pkg.c"] == set()
    assert cycles(graph) == [["pkg.a", "pkg.b"]]


def test_no_import_cycles():
    assert cycles(GRAPH) == []


def test_shared_imports_neither_services_nor_studies():
    bad = sorted(
        (m, t)
        for m, targets in GRAPH.items()
        if _in(m, "shared")
        for t in targets
        if _in(t, "services") or _in(t, "studies") or _in(t, "bench")
    )
    assert bad == []


def test_studies_import_no_service_but_the_policy_resolver():
    bad = sorted(
        (m, t)
        for m, targets in GRAPH.items()
        if _in(m, "studies")
        for t in targets
        if _in(t, "services") and t not in STUDIES_MAY_IMPORT
    )
    assert bad == []
    for allowed in STUDIES_MAY_IMPORT:  # and what they may import stays on the core
        assert all(_in(t, "shared") for t in GRAPH[allowed]), GRAPH[allowed]


def test_only_the_cli_runs_studies():
    runners = {
        m
        for m, targets in GRAPH.items()
        if _in(m, "services") and any(_in(t, "studies") for t in targets)
    }
    assert runners <= SERVICES_THAT_RUN_STUDIES


@pytest.mark.parametrize("task", sorted(STUDIES))
def test_every_study_in_the_figures_table_has_a_main(task: str):
    from shared.tasks import TASKS
    from studies import study_main

    assert task in TASKS
    assert callable(study_main(task))
    assert STUDIES[task] in GRAPH and importlib.import_module(STUDIES[task]).main
