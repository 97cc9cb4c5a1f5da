"""No import circles in physreflect_ros, between modules or between folders (issue 22, item 5).

Every module under physreflect_ros/ is parsed with `ast` (nothing is imported), and every import of a
physreflect_ros module is collected: at module level, inside functions and methods (the lazy imports
that keep `physreflect --help` fast run too, only later), absolute and relative. Imports under
`if TYPE_CHECKING:` are skipped: that block never runs, it only feeds the type checker. An import
of `a.b.c` counts as an import of `a.b.c` alone, not of its parent packages `a` and `a.b` (Python runs
those first, but every package's `__init__` would then "import" its own re-exports in a circle);
`from a.b import x` is an import of `a.b.x` when x is a submodule, else of `a.b` (its `__init__`).

Two graphs are checked:
- the module graph: one node per module (a package is its `__init__`);
- the folder graph: one node per first level under physreflect_ros (`physreflect_ros.core`,
  `physreflect_ros.sim`, ... with everything below them, subpackages included); a top-level module
  such as physreflect_ros/msgconv.py is a node of its own. Imports inside one folder are not edges.

The floors (docs/layout.md has the same table, with what of the paper lives on each): a folder may
import only folders on lower floors, never one on its own floor or above.

    floor 0  physreflect_ros (__init__), state_spec, mlp, levels,      -- import nothing of the package
             rosenv, msgconv, parallel
    floor 1  policies    the proposal policies Phi_phi (built-in, remote VLA servers)
             perception  the camera side of P: camera model, tags, RGB-D object poses and their track
    floor 2  core        the method: E_feas, selection, reflection, Phase I/II training
    floor 3  sim         the MuJoCo arm and five tasks; implements core's CorrectionSim
    floor 4  robot       the real-arm contract, IK, segment planning (reads sim.physics constants)
             graph       the node graph's description, launcher and in-process runner
    floor 5  bag         recording D_mix / D_hq / D_fail to MCAP and reading them back
    floor 6  nodes       the ROS 2 nodes: thin adapters over the floors below
    floor 7  eval        evaluation jobs, runner, statistics, reports, labelled segment sets
             monitor     live monitoring of a running graph
    floor 8  pipeline    `physreflect reproduce`: the stages, their hashes and manifest
    floor 9  cli         the `physreflect` command

FLOORS pins this, so an import that points to the same floor or up fails here with its file:line
before it can close a circle; the circle tests are the requirement itself.
"""

from __future__ import annotations

import ast
import functools
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "physreflect_ros"
PACKAGE_DIR = ROOT / PACKAGE

# folder -> floor; a folder may import folders on strictly lower floors only
FLOORS: dict[str, int] = {
    "physreflect_ros": 0,
    "physreflect_ros.state_spec": 0,
    "physreflect_ros.mlp": 0,
    "physreflect_ros.levels": 0,
    "physreflect_ros.rosenv": 0,
    "physreflect_ros.msgconv": 0,
    "physreflect_ros.parallel": 0,
    "physreflect_ros.shm_guard": 0,
    "physreflect_ros.policies": 1,
    "physreflect_ros.perception": 1,
    "physreflect_ros.core": 2,
    "physreflect_ros.sim": 3,
    "physreflect_ros.robot": 4,
    "physreflect_ros.graph": 4,
    "physreflect_ros.bag": 5,
    "physreflect_ros.nodes": 6,
    "physreflect_ros.eval": 7,
    "physreflect_ros.monitor": 7,
    "physreflect_ros.pipeline": 8,
    "physreflect_ros.cli": 9,
}


@dataclass(frozen=True)
class Import:
    """One import statement of a physreflect_ros module: who imports what, and where."""

    source: str  # importing module, dotted
    target: str  # imported module, dotted
    path: str  # file, relative to the repository root
    line: int
    text: str  # the statement as written

    def where(self) -> str:
        return f"{self.path}:{self.line}: {self.text}"


Graph = dict[str, dict[str, list[Import]]]  # node -> node it imports -> the statements that do it


def module_name(path: Path, root: Path) -> str:
    """Dotted module name of a file under root's parent (a package's name for its __init__.py)."""
    parts = list(path.relative_to(root.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def discover_modules(package_dir: Path) -> dict[str, Path]:
    return {module_name(p, package_dir): p for p in sorted(package_dir.rglob("*.py"))}


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _import_nodes(tree: ast.AST) -> Iterable[ast.Import | ast.ImportFrom]:
    """Every import statement in the tree, at any depth, except the body of `if TYPE_CHECKING:`."""
    stack: list[ast.AST] = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, ast.Import | ast.ImportFrom):
            yield node
            continue
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            stack.extend(node.orelse)  # the else branch does run
            continue
        stack.extend(ast.iter_child_nodes(node))


def _resolve(name: str, modules: set[str]) -> str | None:
    """The module that `import name` loads: name itself, or its longest prefix that is a module."""
    while name:
        if name in modules:
            return name
        name = name.rpartition(".")[0]
    return None


def collect_imports(modules: dict[str, Path], package: str = PACKAGE) -> list[Import]:
    names = set(modules)
    found: list[Import] = []
    for source, path in modules.items():
        text = path.read_text(encoding="utf-8")
        lines = text.splitlines()
        rel = path.relative_to(ROOT).as_posix() if path.is_relative_to(ROOT) else path.as_posix()
        # a module's own package, against which `from . import x` resolves
        own_package = source if path.name == "__init__.py" else source.rpartition(".")[0]
        for node in _import_nodes(ast.parse(text, filename=str(path))):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            else:
                if node.level:
                    base_parts = own_package.split(".")
                    if node.level > 1:
                        base_parts = base_parts[: -(node.level - 1)]
                    base = ".".join([*base_parts, node.module] if node.module else base_parts)
                else:
                    base = node.module or ""
                # `from pkg import sub` imports the submodule pkg.sub; `from pkg import name`, pkg itself
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in names else base for a in node.names]
            statement = " ".join((ast.get_source_segment(text, node) or lines[node.lineno - 1]).split())
            seen: set[str] = set()  # `from m import a, b` is one import of m
            for raw in targets:
                if raw != package and not raw.startswith(package + "."):
                    continue
                target = _resolve(raw, names)
                if target is None or target == source or target in seen:
                    continue
                seen.add(target)
                found.append(Import(source, target, rel, node.lineno, statement))
    return found


def folder_of(module: str) -> str:
    """First level under the package: physreflect_ros.sim.tasks.base -> physreflect_ros.sim."""
    parts = module.split(".")
    return ".".join(parts[:2])


def build_graph(imports: Iterable[Import], node_of=lambda m: m) -> Graph:
    graph: Graph = {}
    for imp in imports:
        a, b = node_of(imp.source), node_of(imp.target)
        graph.setdefault(a, {})
        graph.setdefault(b, {})
        if a != b:
            graph[a].setdefault(b, []).append(imp)
    return graph


def strongly_connected(graph: dict[str, Iterable[str]]) -> list[list[str]]:
    """Tarjan's components with more than one node, each sorted, the list sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    out: list[list[str]] = []
    counter = 0

    def visit(root: str) -> None:  # iterative, so deep graphs cannot hit the recursion limit
        nonlocal counter
        work = [(root, iter(sorted(graph.get(root, ()))))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            for child in children:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph.get(child, ())))))
                    break
                if child in on_stack:
                    low[node] = min(low[node], index[child])
            else:
                work.pop()
                if work:
                    parent = work[-1][0]
                    low[parent] = min(low[parent], low[node])
                if low[node] == index[node]:
                    component = []
                    while True:
                        member = stack.pop()
                        on_stack.discard(member)
                        component.append(member)
                        if member == node:
                            break
                    if len(component) > 1:
                        out.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return sorted(out)


def _shortest_path(graph: dict[str, Iterable[str]], src: str, dst: str, members: set[str]) -> list[str]:
    """A shortest path src -> ... -> dst inside members (breadth first, neighbours in sorted order)."""
    parent: dict[str, str] = {src: src}
    queue = [src]
    for node in queue:  # the list grows while it is walked: a FIFO queue
        if node == dst:
            path = [dst]
            while path[-1] != src:
                path.append(parent[path[-1]])
            return path[::-1]
        for nxt in sorted(n for n in graph.get(node, ()) if n in members):
            if nxt not in parent:
                parent[nxt] = node
                queue.append(nxt)
    msg = f"{dst} is not reachable from {src} inside its component"
    raise AssertionError(msg)


def find_cycles(graph: dict[str, Iterable[str]]) -> list[list[str]]:
    """For every edge u -> v on a circle, a shortest circle through it (u -> v -> ... -> u), deduplicated,
    each written from its smallest node. Every edge inside a strongly connected component lies on a
    circle, so each import that takes part in one is shown, and the work stays polynomial however
    tangled the graph (listing every elementary circle would not)."""
    cycles: list[list[str]] = []
    seen: set[tuple[str, ...]] = set()
    for component in strongly_connected(graph):
        members = set(component)
        for u in component:
            for v in sorted(n for n in graph.get(u, ()) if n in members):
                cycle = [u, *_shortest_path(graph, v, u, members)[:-1]]
                i = cycle.index(min(cycle))
                canonical = tuple(cycle[i:] + cycle[:i])
                if canonical not in seen:
                    seen.add(canonical)
                    cycles.append(list(canonical))
    return cycles


def describe_cycles(graph: Graph, cycles: list[list[str]]) -> str:
    blocks = []
    for cycle in cycles:
        hops = list(zip(cycle, [*cycle[1:], cycle[0]], strict=True))
        lines = [" -> ".join([*cycle, cycle[0]])]
        for a, b in hops:
            lines.append(f"  {a} -> {b}:")
            lines.extend(f"    {imp.where()}" for imp in graph[a][b])
        blocks.append("\n".join(lines))
    return f"{len(cycles)} import circle(s):\n" + "\n".join(blocks)


@functools.cache
def package_graphs() -> tuple[Graph, Graph]:
    """The module graph and the folder graph of physreflect_ros as it is on disk."""
    imports = collect_imports(discover_modules(PACKAGE_DIR))
    return build_graph(imports), build_graph(imports, folder_of)


# --- the checker itself, on synthetic input: it must be able to fail -------------------------------------


def test_cycle_finder_reports_a_synthetic_circle() -> None:
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a", "d"}, "d": set(), "e": {"f"}, "f": {"e"}}
    assert strongly_connected(graph) == [["a", "b", "c"], ["e", "f"]]
    assert find_cycles(graph) == [["a", "b", "c"], ["e", "f"]]
    assert find_cycles({"a": {"b"}, "b": {"c"}, "c": set()}) == []


def test_cycle_finder_lists_every_circle_of_a_component() -> None:
    graph = {"a": {"b", "c"}, "b": {"a"}, "c": {"a"}}
    assert find_cycles(graph) == [["a", "b"], ["a", "c"]]


def test_imports_inside_functions_and_relative_ones_count(tmp_path: Path) -> None:
    pkg = tmp_path / PACKAGE
    (pkg / "low").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "low" / "__init__.py").write_text("")
    (pkg / "low" / "base.py").write_text("def f():\n    from physreflect_ros.high import top\n")
    (pkg / "low" / "peer.py").write_text("from . import base\nfrom .base import f\n")
    (pkg / "high.py").write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from physreflect_ros.low import peer\n"
        "from physreflect_ros.low import base\n"
    )
    imports = collect_imports(discover_modules(pkg))
    edges = {(i.source, i.target, i.line) for i in imports}
    assert edges == {
        ("physreflect_ros.low.base", "physreflect_ros.high", 2),
        ("physreflect_ros.low.peer", "physreflect_ros.low.base", 1),
        ("physreflect_ros.low.peer", "physreflect_ros.low.base", 2),
        ("physreflect_ros.high", "physreflect_ros.low.base", 4),
    }
    modules, folders = build_graph(imports), build_graph(imports, folder_of)
    assert find_cycles(modules) == [["physreflect_ros.high", "physreflect_ros.low.base"]]
    assert find_cycles(folders) == [["physreflect_ros.high", "physreflect_ros.low"]]
    message = describe_cycles(folders, find_cycles(folders))
    assert "low/base.py:2: from physreflect_ros.high import top" in message


# --- the real package -----------------------------------------------------------------------------------


def test_the_package_has_no_module_circle() -> None:
    modules, _ = package_graphs()
    cycles = find_cycles(modules)
    assert not cycles, describe_cycles(modules, cycles)


def test_the_package_has_no_folder_circle() -> None:
    _, folders = package_graphs()
    cycles = find_cycles(folders)
    assert not cycles, describe_cycles(folders, cycles)


def test_every_folder_has_a_floor() -> None:
    folders = {folder_of(m) for m in discover_modules(PACKAGE_DIR)}
    missing = sorted(folders - set(FLOORS))
    assert not missing, f"folders and top-level modules without a floor in FLOORS (and docs/layout.md): {missing}"


@pytest.mark.parametrize("folder", sorted(FLOORS))
def test_folders_import_only_the_floors_below(folder: str) -> None:
    _, folders = package_graphs()
    up = {t: imps for t, imps in folders.get(folder, {}).items() if FLOORS.get(t, len(FLOORS)) >= FLOORS[folder]}
    lines = [f"{folder} (floor {FLOORS[folder]}) -> {t} (floor {FLOORS.get(t, '?')}):\n" + "\n".join(
        f"    {i.where()}" for i in imps) for t, imps in sorted(up.items())]
    assert not up, "imports that point to the same floor or up:\n" + "\n".join(lines)
