"""The package layering, checked on the source: imports run one way, and the heavy or protocol libraries stay in
the one package that owns them.

    core  <-  planner  <-  logs  <-  app
    core  <-  mav  <-  sim                 (app may import every package)

- ``core`` (errors, units, angles, the airfield, the state types, the kinematic model) imports nothing else of ours;
- ``planner`` imports only ``core``: never the simulators, MAVLink, the logs or the app;
- ``mav`` is the only importer of pymavlink, ``logs`` of mcap, ``planner.learned`` / ``planner.train`` of torch;
- no import cycle between packages, nor between modules.

Every import counts, also one inside a function or under ``TYPE_CHECKING``: each is a dependency. The checks run on
a directory, so the last test plants forbidden imports in a copy of the tree and sees each one reported.
"""

from __future__ import annotations

import ast
import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("core", "mav", "planner", "sim", "logs", "app")
#: Which of our packages each package may import (besides itself).
ALLOWED = {
    "core": set(),
    "mav": {"core"},
    "planner": {"core"},
    "sim": {"core", "mav"},
    "logs": {"core", "planner"},
    "app": {"core", "mav", "planner", "sim", "logs"},
}
#: Third-party libraries and the only modules (or packages) that may import them.
OWNERS = {
    "pymavlink": ("mav",),
    "torch": ("planner.learned", "planner.train"),
    "mcap": ("logs",),
    "mcap_protobuf": ("logs",),
    "jsbsim": ("sim.jsbsim_backend",),
}


def module_files(root: Path) -> dict[str, Path]:
    """Dotted module name -> file, for every module of the product packages under ``root``."""
    out: dict[str, Path] = {}
    for package in PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


def imports_of(path: Path, modules: dict[str, Path]) -> Iterator[tuple[str, int]]:
    """(imported module, line) for every import in ``path``; ``from a import b`` names a.b when that is one of
    our modules, else a."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, node.lineno
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            for alias in node.names:
                full = f"{node.module}.{alias.name}"
                yield (full if full in modules else node.module), node.lineno


def import_graph(root: Path) -> tuple[dict[str, set[str]], list[tuple[str, int, str]]]:
    """Our modules' imports of our modules (module -> modules), and every import as (importer, line, imported)."""
    modules = module_files(root)
    graph: dict[str, set[str]] = {m: set() for m in modules}
    every: list[tuple[str, int, str]] = []
    for name, path in modules.items():
        for imported, line in imports_of(path, modules):
            every.append((name, line, imported))
            target = imported
            while target and target not in modules:  # `import a.b.c` of a name inside a module
                target = target.rpartition(".")[0]
            if target and target != name:
                graph[name].add(target)
    return graph, every


def _package(module: str) -> str:
    return module.split(".")[0]


def _owned_by(module: str, owners: tuple[str, ...]) -> bool:
    return any(module == o or module.startswith(o + ".") for o in owners)


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one member (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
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
                out.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def violations(root: Path) -> list[str]:
    """Every breach of the layering under ``root``, one sentence each (empty when the tree is clean)."""
    graph, every = import_graph(root)
    out: list[str] = []
    for importer, line, imported in every:
        where = f"{importer} (line {line}) imports {imported}"
        src, dst = _package(importer), _package(imported)
        if dst in ALLOWED and dst != src and dst not in ALLOWED[src]:
            out.append(f"{where}: {src} may import only {', '.join(sorted(ALLOWED[src])) or 'nothing of ours'}")
        for library, owners in OWNERS.items():
            if _package(imported) == library and not _owned_by(importer, owners):
                out.append(f"{where}: only {', '.join(owners)} may import {library}")
    packages = {p: {_package(m) for ms in (graph[x] for x in graph if _package(x) == p) for m in ms} - {p}
                for p in PACKAGES}
    out += [f"package cycle: {' <-> '.join(c)}" for c in cycles(packages)]
    out += [f"module cycle: {' <-> '.join(c)}" for c in cycles(graph)]
    return out


def test_the_tree_keeps_its_layering() -> None:
    assert violations(ROOT) == []


def test_the_checks_see_the_whole_tree() -> None:
    graph, every = import_graph(ROOT)
    assert {_package(m) for m in graph} == set(PACKAGES)
    assert "mav.link" in graph["app.loop"] and "core.kinematic" in graph["planner.search"]
    assert any(imported.startswith("pymavlink") for importer, _, imported in every if importer == "mav.plane")
    assert any(imported == "torch" for importer, _, imported in every if importer == "planner.learned")


@pytest.mark.parametrize(("module", "line", "expected"), [
    ("planner/search.py", "import pymavlink", "only mav may import pymavlink"),
    ("planner/search.py", "from sim.vehicle import Vehicle", "planner may import only core"),
    ("planner/rules.py", "from logs.topics import TOPICS", "planner may import only core"),
    ("core/airfield.py", "from planner.primitives import DURATION_S", "core may import only nothing of ours"),
    ("sim/vehicle.py", "from planner.decision import Planner", "sim may import only core, mav"),
    ("app/loop.py", "import torch", "only planner.learned, planner.train may import torch"),
    ("planner/policy.py", "from mcap.writer import Writer", "only logs may import mcap"),
    ("mav/link.py", "from sim.vehicle import Vehicle", "mav may import only core"),
    ("logs/reader.py", "def _late():\n    from app.output import EXIT_OK", "logs may import only core, planner"),
    ("planner/flight.py", "if False:\n    from planner.episode import fly_episode", "module cycle"),
])
def test_a_forbidden_import_is_reported(tmp_path: Path, module: str, line: str, expected: str) -> None:
    """A copy of the real tree with one forbidden import planted (at the end of a module, even inside a function
    or a block that never runs) is reported, naming the module."""
    for package in PACKAGES:
        shutil.copytree(ROOT / package, tmp_path / package, ignore=shutil.ignore_patterns("__pycache__", "*.pt"))
    path = tmp_path / module
    path.write_text(path.read_text(encoding="utf-8") + "\n\n" + line + "\n", encoding="utf-8")
    found = violations(tmp_path)
    name = module.removesuffix(".py").replace("/", ".")
    assert any(expected in v and name in v for v in found), found
