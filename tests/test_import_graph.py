"""The package's import graph follows its layers (ARCHITECTURE.md, "Layers").

Every module under ``blurbench/`` is parsed with ``ast`` (nothing is imported) and **every** import statement is
collected — module-level, function-level, under ``TYPE_CHECKING``, relative or absolute. Each import is resolved to
the blurbench module it names and then to its *node*: the top-level module (``blurbench.io``) or subpackage
(``blurbench.slam``) it lies in; the package's own ``__init__`` (``__version__``) is the node ``blurbench``. On that
graph:

- no two nodes import each other, directly or through others (no cycle between subpackages / top-level modules);
- the floor (:data:`FLOOR`: errors, io, geometry, native, ssim, ...) imports nothing above itself;
- ``blurbench.raster`` (the rasteriser the SLAM mapping and the benchmarks stand on) imports only the floor
  (:data:`RASTER_MAY_IMPORT`).

Run ``python tests/test_import_graph.py`` to print the whole graph with the file and line of every edge.
"""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

PACKAGE = "blurbench"
ROOT = Path(__file__).resolve().parents[1] / PACKAGE

FLOOR = frozenset({
    "blurbench",  # the package __init__: __version__ only
    "blurbench.errors",  # error types
    "blurbench.paths",  # the cache folder
    "blurbench.progress",  # logging set-up, progress bars
    "blurbench.io",  # image reading, atomic writes
    "blurbench.config",  # YAML/TOML loading, typed config building
    "blurbench.color",  # sRGB <-> linear
    "blurbench.geometry",  # quaternions, SE(3), interpolation
    "blurbench.camera",  # lens distortion
    "blurbench.trajectory",  # TUM trajectory / file-list readers and writers
    "blurbench.artifacts",  # benchmark artefact writer
    "blurbench.native",  # the C++ kernels' build-and-load helper
    "blurbench.ssim",  # SSIM (evaluation metric and the differentiable mapping-loss term)
    "blurbench.lazy",  # modules imported on first use
    "blurbench.motion",  # the camera motion model: constant velocity, exposure poses, sub-frame instants
    "blurbench.executor",  # run many independent tasks: local, processes, dask
})
"""The floor (ARCHITECTURE.md, Layers): shared modules without domain knowledge. They import only each other, and
they are all that :data:`RASTER_MAY_IMPORT` allows the rasteriser."""

RASTER_MAY_IMPORT = FLOOR
"""What ``blurbench.raster`` may import besides itself (in practice: native, ssim)."""

SYSTEM = frozenset({
    "blurbench.slam",  # the SLAM system
    "blurbench.learn",  # the learned detector trained here (blurbench train detector): synth, metrics, datasets
})
"""Floor 3 (ARCHITECTURE.md, Layers): systems built on the tools; only the commands (:data:`COMMANDS`) and floor 3
itself import them."""
COMMANDS = frozenset({"blurbench.cli", "blurbench.__main__", "blurbench.bench", "blurbench.suite", "blurbench.sweep"})
"""Floor 4: the command layer."""


def module_files(root: Path = ROOT) -> dict[str, Path]:
    """``{dotted module name: file}`` of every ``.py`` file under the package (``__init__.py`` is the package)."""
    out = {}
    for p in sorted(root.rglob("*.py")):
        parts = list(p.relative_to(root.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


def imports_of(name: str, path: Path, modules: dict[str, Path]) -> list[tuple[str, int]]:
    """``(imported blurbench module, line)`` for every import statement of one module, at any depth."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    is_pkg = path.name == "__init__.py"
    found: list[tuple[str, int]] = []

    def add(target: str, line: int) -> None:
        # the longest known module prefix of the target (``blurbench.io.read_rgb`` -> ``blurbench.io``)
        parts = target.split(".")
        while parts and ".".join(parts) not in modules:
            parts.pop()
        if parts:
            found.append((".".join(parts), line))

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name == PACKAGE or a.name.startswith(PACKAGE + "."):
                    add(a.name, node.lineno)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_pkg else name.split(".")[:-1]
                base = base[:len(base) - (node.level - 1)] if node.level > 1 else base
                if not base:
                    raise AssertionError(f"{path}:{node.lineno}: relative import beyond the package")
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
                if not (mod == PACKAGE or mod.startswith(PACKAGE + ".")):
                    continue
            for a in node.names:  # ``from pkg import submodule`` imports the submodule
                sub = f"{mod}.{a.name}"
                add(sub if sub in modules else mod, node.lineno)
    return found


def node_of(module: str) -> str:
    """``blurbench.slam.mapping`` -> ``blurbench.slam``; ``blurbench.io`` -> itself; the package -> ``blurbench``."""
    return ".".join(module.split(".")[:2])


def package_graph(root: Path = ROOT) -> dict[tuple[str, str], list[str]]:
    """``{(importer node, imported node): ["file:line", ...]}``, self-edges left out."""
    modules = module_files(root)
    edges: dict[tuple[str, str], list[str]] = defaultdict(list)
    for name, path in modules.items():
        src = node_of(name)
        for target, line in imports_of(name, path, modules):
            dst = node_of(target)
            where = f"{path.relative_to(root.parent)}:{line}"
            if dst != src and where not in edges[(src, dst)]:
                edges[(src, dst)].append(where)
    return dict(edges)


def strongly_connected(nodes: set[str], edges: set[tuple[str, str]]) -> list[list[str]]:
    """Tarjan's strongly connected components with more than one node (each one holds a cycle)."""
    succ: dict[str, list[str]] = defaultdict(list)
    for a, b in sorted(edges):
        succ[a].append(b)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in succ[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(nodes):
        if v not in index:
            visit(v)
    return out


def describe_cycles(graph: dict[tuple[str, str], list[str]]) -> str:
    """Each cycle's nodes and the edges inside it, with the file and line of every import making them."""
    nodes = {n for e in graph for n in e}
    lines = []
    for comp in strongly_connected(nodes, set(graph)):
        lines.append("cycle: " + " <-> ".join(comp))
        for (a, b), where in sorted(graph.items()):
            if a in comp and b in comp:
                lines.append(f"  {a} -> {b}: " + ", ".join(where))
    return "\n".join(lines)


def test_the_parser_sees_function_level_and_relative_imports(tmp_path):
    pkg = tmp_path / PACKAGE
    (pkg / "a").mkdir(parents=True)
    (pkg / "b").mkdir()
    for p in (pkg / "__init__.py", pkg / "a" / "__init__.py", pkg / "b" / "__init__.py", pkg / "b" / "y.py",
              pkg / "low.py"):
        p.write_text("")
    (pkg / "a" / "x.py").write_text("from .. import __version__\n"
                                    "def f():\n    from ..b.y import g\n    import blurbench.low\n"
                                    "    from blurbench import b\n")
    (pkg / "b" / "__init__.py").write_text("from ..a import x\n")
    g = package_graph(pkg)
    assert set(g) == {("blurbench.a", "blurbench"), ("blurbench.a", "blurbench.b"), ("blurbench.a", "blurbench.low"),
                      ("blurbench.b", "blurbench.a")}
    assert g[("blurbench.a", "blurbench.b")] == ["blurbench/a/x.py:3", "blurbench/a/x.py:5"]
    assert "cycle: blurbench.a <-> blurbench.b" in describe_cycles(g)


def test_no_cycle_between_subpackages():
    g = package_graph()
    assert ("blurbench.cli", "blurbench.slam") in g  # the parser sees the function-level imports
    report = describe_cycles(g)
    assert not report, "import cycles between blurbench subpackages / top-level modules:\n" + report


def test_the_floor_imports_only_the_floor():
    bad = {(a, b): w for (a, b), w in package_graph().items() if a in FLOOR and b not in FLOOR}
    assert not bad, ("floor modules import above the floor (" + ", ".join(sorted(FLOOR)) + "):\n" +
                     "\n".join(f"  {a} -> {b}: {', '.join(w)}" for (a, b), w in sorted(bad.items())))


def test_the_rasteriser_stands_on_the_floor_only():
    bad = {(a, b): w for (a, b), w in package_graph().items() if a == "blurbench.raster" and b not in RASTER_MAY_IMPORT}
    assert not bad, ("blurbench.raster imports above its floor (allowed: " + ", ".join(sorted(RASTER_MAY_IMPORT)) +
                     "):\n" + "\n".join(f"  -> {b}: {', '.join(w)}" for (_, b), w in sorted(bad.items())))


def test_the_system_floor_is_imported_only_from_floors_3_and_4():
    bad = {(a, b): w for (a, b), w in package_graph().items() if b in SYSTEM and a not in SYSTEM | COMMANDS}
    assert not bad, ("modules below floor 3 import " + ", ".join(sorted(SYSTEM)) + ":\n" +
                     "\n".join(f"  {a} -> {b}: {', '.join(w)}" for (a, b), w in sorted(bad.items())))


if __name__ == "__main__":
    for (a, b), where in sorted(package_graph().items()):
        print(f"{a} -> {b}  ({len(where)}: {where[0]}{' ...' if len(where) > 1 else ''})")
    print(describe_cycles(package_graph()) or "no cycle")
