"""The package's import graph, read from the source with :mod:`ast` (nothing is imported).

Every ``import``/``from ... import`` of ``torchrl_test`` anywhere in a module (top level, inside
functions, under ``if TYPE_CHECKING:``) is an edge; relative imports are resolved. The graph
must have no cycle, and imports must point backwards along the package's flow::

    base (torchrl_test/__init__.py, skills.py, _atomic.py) <- envs <- data <- transforms
        <- modules <- objectives <- trainers <- methods <- evaluation <- viz <- recipes

A module's layer is that of its first subpackage; base modules may be imported by anyone and
import only base modules. Also: no file outside ``tests/`` is named like a test module
(``test_*.py``, ``*_test.py``), and ``recipes/`` imports nothing from ``tests/``.
"""

from __future__ import annotations

import ast
import fnmatch
import os
import pathlib
import subprocess
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

REPO = pathlib.Path(__file__).resolve().parents[1]
PACKAGE = "torchrl_test"

#: Layer of each first subpackage; a module may import modules of its own layer or lower ones.
LAYERS = {"envs": 0, "data": 1, "transforms": 2, "modules": 3, "objectives": 4, "trainers": 5,
          "methods": 6, "evaluation": 7, "viz": 8}
#: Top-level modules anyone may import (they import only each other).
BASE_MODULES = {PACKAGE, f"{PACKAGE}.skills", f"{PACKAGE}._atomic"}
BASE_LAYER = -1
RECIPES_LAYER = 9
LAYER_NAMES = {BASE_LAYER: "base", **{v: k for k, v in LAYERS.items()}, RECIPES_LAYER: "recipes"}

TEST_FILE_PATTERNS = ("test_*.py", "*_test.py")
SKIP_DIRS = {".git", ".venv", "venv", "build", "dist", "node_modules", "__pycache__", "_build", ".eggs",
             ".pytest_cache", ".ruff_cache", ".hypothesis"}


@dataclass(frozen=True)
class Edge:
    importer: str
    target: str
    path: str  # relative to the repository
    line: int

    def where(self) -> str:
        return f"{self.path}:{self.line}"


# -- reading the graph ---------------------------------------------------------------------------
def module_name(path: pathlib.Path, root: pathlib.Path) -> str:
    """Dotted name of the module at ``path`` under ``root`` (the directory holding the package)."""
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def package_modules(root: pathlib.Path = REPO, package: str = PACKAGE) -> dict[str, pathlib.Path]:
    """Dotted name -> file of every module of ``package`` under ``root``."""
    modules = {}
    for path in sorted((root / package).rglob("*.py")):
        if not SKIP_DIRS.isdisjoint(path.relative_to(root).parts):
            continue
        modules[module_name(path, root)] = path
    return modules


def imports_of(source: str, name: str, *, is_package: bool, known: Iterable[str] = (),
               prefix: str = PACKAGE) -> list[tuple[str, int]]:
    """``(target module, line)`` of every import of ``prefix`` in ``source`` (module ``name``).

    Relative imports are resolved against ``name``; ``from X import y`` targets ``X.y`` when that
    is a module in ``known``, else ``X``. Imports anywhere in the tree count (functions included).
    """
    known = set(known)
    package = name if is_package else name.rpartition(".")[0]
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(alias.name, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = package.split(".") if package else []
                if node.level - 1 > len(parts):
                    raise ValueError(f"{name}:{node.lineno}: relative import beyond the top-level package")
                parts = parts[:len(parts) - (node.level - 1)]
                base = ".".join(parts + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                found.append((sub if sub in known else base, node.lineno))
    return [(t, line) for t, line in found if t == prefix or t.startswith(prefix + ".")]


def import_graph(root: pathlib.Path = REPO, package: str = PACKAGE) -> tuple[dict[str, pathlib.Path], list[Edge]]:
    """The modules of ``package`` and every import edge between them (or to missing modules)."""
    modules = package_modules(root, package)
    edges = []
    for name, path in modules.items():
        for target, line in imports_of(path.read_text(encoding="utf-8"), name,
                                       is_package=path.name == "__init__.py", known=modules, prefix=package):
            edges.append(Edge(name, target, str(path.relative_to(root)), line))
    return modules, edges


# -- cycles ----------------------------------------------------------------------------------------
def find_cycles(graph: Mapping[str, Iterable[str]]) -> list[list[str]]:
    """One cycle (``[a, b, ..., a]``) per strongly connected component that has one, sorted.

    Tarjan's algorithm, iterative; a self-import is a cycle of one module.
    """
    succ = {v: sorted(set(ws)) for v, ws in graph.items()}
    for ws in list(succ.values()):
        for w in ws:
            succ.setdefault(w, [])
    index, low, on_stack, stack, sccs = {}, {}, set(), [], []
    counter = 0
    for start in sorted(succ):
        if start in index:
            continue
        work = [(start, iter(succ[start]))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            v, it = work[-1]
            for w in it:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(succ[w])))
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    scc = []
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        scc.append(w)
                        if w == v:
                            break
                    if len(scc) > 1 or v in succ[v]:
                        sccs.append(set(scc))
    return sorted(_cycle_in(scc, succ) for scc in sccs)


def _cycle_in(scc: set[str], succ: Mapping[str, list[str]]) -> list[str]:
    """A shortest cycle through the smallest node of ``scc`` (breadth-first within the component)."""
    start = min(scc)
    parent = {start: None}
    queue = [start]
    for v in queue:
        for w in succ[v]:
            if w == start:
                path = [v]
                while parent[path[-1]] is not None:
                    path.append(parent[path[-1]])
                return [*reversed(path), start]
            if w in scc and w not in parent:
                parent[w] = v
                queue.append(w)
    raise AssertionError(f"no cycle through {start} in its component {sorted(scc)}")


# -- layers ----------------------------------------------------------------------------------------
def layer_of(module: str, package: str = PACKAGE) -> int | None:
    """The layer of ``module`` (:data:`LAYERS`, :data:`BASE_LAYER`), ``None`` if it has none."""
    if module in BASE_MODULES or module == package:
        return BASE_LAYER
    parts = module.split(".")
    if parts[0] != package or len(parts) < 2:
        return None
    return LAYERS.get(parts[1])


def layer_violations(edges: Iterable[Edge]) -> list[str]:
    """The imports that point forward along the flow (an importer below the module it imports)."""
    out = []
    for e in edges:
        mine, theirs = layer_of(e.importer), layer_of(e.target)
        if mine is None or theirs is None:
            continue  # reported by test_every_module_has_a_layer
        if theirs > mine:
            out.append(f"{e.where()}: {e.importer} ({LAYER_NAMES[mine]}) imports {e.target} "
                       f"({LAYER_NAMES[theirs]})")
    return sorted(set(out))


def _graph(edges: Iterable[Edge]) -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {}
    for e in edges:
        graph.setdefault(e.importer, set()).add(e.target)
    return graph


def _where(edges: Iterable[Edge], cycle: list[str]) -> str:
    """``a -> b (file:line), b -> c (file:line), ...`` for one cycle."""
    steps = []
    for a, b in zip(cycle, cycle[1:], strict=False):
        lines = sorted({e.where() for e in edges if e.importer == a and e.target == b})
        steps.append(f"{a} -> {b} ({', '.join(lines)})")
    return "; ".join(steps)


# -- files -----------------------------------------------------------------------------------------
def repository_files(root: pathlib.Path = REPO) -> list[str]:
    """The repository's files (tracked and untracked-but-not-ignored), relative to ``root``."""
    try:
        out = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard", "-z"], cwd=root,
                             capture_output=True, check=True, text=True).stdout
        return sorted({f for f in out.split("\0") if f and (root / f).is_file()})
    except (OSError, subprocess.CalledProcessError):
        files = []
        for dirpath, dirnames, filenames in os.walk(root):
            dirnames[:] = [d for d in dirnames if d not in SKIP_DIRS and not d.endswith(".egg-info")]
            files += [str((pathlib.Path(dirpath) / f).relative_to(root)) for f in filenames]
        return sorted(files)


def misnamed_test_files(files: Iterable[str]) -> list[str]:
    """The files outside ``tests/`` whose name is a test module's."""
    return sorted(f for f in files if pathlib.PurePosixPath(f).parts[0] != "tests"
                  and any(fnmatch.fnmatch(pathlib.PurePosixPath(f).name, p) for p in TEST_FILE_PATTERNS))


# -- self-checks: the checks can fail ------------------------------------------------------------
def test_cycle_detector_finds_a_known_cycle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a", "d"}, "d": set(), "e": {"e"}, "f": {"a"}}
    assert find_cycles(graph) == [["a", "b", "c", "a"], ["e", "e"]]
    assert find_cycles({"a": {"b"}, "b": {"c"}, "c": set()}) == []


def test_import_reader_resolves_relative_and_function_level_imports():
    source = (
        "import torchrl_test.envs.task as t\n"
        "from . import collect\n"
        "from .. import skills\n"
        "from ..envs import FurnitureEnv\n"
        "import numpy\n"
        "def f():\n"
        "    from torchrl_test.evaluation.policy import make_eval_env\n"
    )
    known = {"torchrl_test.data.collect", "torchrl_test.skills", "torchrl_test.envs", "torchrl_test.envs.task",
             "torchrl_test.evaluation.policy"}
    found = imports_of(source, "torchrl_test.data.dataset", is_package=False, known=known)
    assert found == [("torchrl_test.envs.task", 1), ("torchrl_test.data.collect", 2), ("torchrl_test.skills", 3),
                     ("torchrl_test.envs", 4), ("torchrl_test.evaluation.policy", 7)]
    # In a package's __init__, "." is the package itself.
    assert imports_of("from .cell import X\n", "torchrl_test.envs", is_package=True) == [("torchrl_test.envs.cell", 1)]


def test_layer_check_flags_a_forward_import():
    edges = [Edge("torchrl_test.data.x", "torchrl_test.evaluation.y", "x.py", 3),
             Edge("torchrl_test.evaluation.y", "torchrl_test.data.x", "y.py", 1),
             Edge("torchrl_test.skills", "torchrl_test.envs.task", "skills.py", 9),
             Edge("torchrl_test.envs.task", "torchrl_test.skills", "task.py", 2),
             Edge("torchrl_test.evaluation.y", "torchrl_test.viz.recording", "y.py", 5),
             Edge("torchrl_test.viz.recording", "torchrl_test.evaluation.y", "recording.py", 4)]
    assert layer_violations(edges) == [
        "skills.py:9: torchrl_test.skills (base) imports torchrl_test.envs.task (envs)",
        "x.py:3: torchrl_test.data.x (data) imports torchrl_test.evaluation.y (evaluation)",
        "y.py:5: torchrl_test.evaluation.y (evaluation) imports torchrl_test.viz.recording (viz)",
    ]


def test_misnamed_test_files_are_found():
    files = ["tests/test_a.py", "tests/sub/b_test.py", "pkg/test_loss.py", "recipes/train_test.py", "pkg/latest.py",
             "pkg/testing.py"]
    assert misnamed_test_files(files) == ["pkg/test_loss.py", "recipes/train_test.py"]


# -- the checks ------------------------------------------------------------------------------------
def test_no_import_cycles():
    _, edges = import_graph()
    cycles = find_cycles(_graph(edges))
    assert not cycles, "import cycles:\n" + "\n".join(_where(edges, c) for c in cycles)


def test_imports_point_backwards_along_the_flow():
    _, edges = import_graph()
    violations = layer_violations(edges)
    assert not violations, "imports against the flow (base <- envs <- data <- transforms <- modules <- " \
                           "objectives <- trainers <- methods <- evaluation <- viz):\n" + "\n".join(violations)


def test_every_module_has_a_layer():
    modules, _ = import_graph()
    unassigned = sorted(m for m in modules if layer_of(m) is None)
    assert not unassigned, f"modules outside the known layers {sorted(LAYERS)} and {sorted(BASE_MODULES)}: " \
                           f"{unassigned}"


def test_every_package_import_names_an_existing_module():
    modules, edges = import_graph()
    missing = sorted({f"{e.where()}: {e.importer} imports {e.target}" for e in edges if e.target not in modules})
    assert not missing, "imports of modules that do not exist:\n" + "\n".join(missing)


def test_no_test_named_files_outside_tests():
    misnamed = misnamed_test_files(repository_files())
    assert not misnamed, f"files outside tests/ named like test modules ({', '.join(TEST_FILE_PATTERNS)}): " \
                         f"{misnamed}"


def test_recipes_import_nothing_from_tests():
    bad = []
    for path in sorted((REPO / "recipes").rglob("*.py")):
        name = module_name(path, REPO)
        for target, line in imports_of(path.read_text(encoding="utf-8"), name,
                                       is_package=path.name == "__init__.py", prefix="tests"):
            bad.append(f"{path.relative_to(REPO)}:{line}: {name} imports {target}")
    assert not bad, "recipes import from tests/:\n" + "\n".join(bad)


def function_level_imports(source: str, prefix: str = PACKAGE) -> list[int]:
    """Lines of the imports of ``prefix`` (absolute or relative) inside a function body of ``source``."""
    lines = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            for inner in ast.walk(node):
                if isinstance(inner, ast.Import) and any(a.name.split(".")[0] == prefix for a in inner.names):
                    lines.append(inner.lineno)
                elif isinstance(inner, ast.ImportFrom) and (inner.level or (inner.module or "").split(".")[0] == prefix):
                    lines.append(inner.lineno)
    return sorted(set(lines))


def test_function_level_import_reader_finds_one():
    source = "import os\nfrom torchrl_test import skills\ndef f():\n    from torchrl_test.envs import x\n    import os\n"
    assert function_level_imports(source) == [4]


def test_package_imports_sit_at_the_top_of_their_files():
    # Package-internal imports belong at the top (an optional third-party dependency may be
    # imported where it is needed, behind its guard; the package's own modules never need that).
    found = []
    for root in (REPO / PACKAGE, REPO / "recipes"):
        for path in sorted(root.rglob("*.py")):
            for prefix in (PACKAGE, "recipes"):
                found += [f"{path.relative_to(REPO)}:{line}" for line in function_level_imports(path.read_text(), prefix)]
    assert not found, "package imports inside functions: " + ", ".join(found)
