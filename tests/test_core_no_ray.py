"""The import structure: the numerical core never imports Ray, and no module imports in a cycle.

Layout and import direction (README): ``roilqr_dist`` (numerics) <- ``workers``
(Ray actors, pool) <- ``driver`` (API, CLI).  The cycle check reads every
module's imports from its source (``ast``), so it sees lazy imports inside
functions and ``if TYPE_CHECKING:`` imports too, which a runtime walk of
``sys.modules`` would miss.
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("roilqr_dist", "workers", "driver")

# Import every core module in a fresh interpreter; report which modules it loaded.
PROBE = r"""
import importlib, json, pkgutil, sys
import roilqr_dist
names = ["roilqr_dist"]
for info in pkgutil.walk_packages(roilqr_dist.__path__, prefix="roilqr_dist."):
    importlib.import_module(info.name)
    names.append(info.name)
for extra in sys.argv[1:]:
    importlib.import_module(extra)
print(json.dumps({"modules": names, "ray": sorted(m for m in sys.modules if m == "ray" or m.startswith("ray."))}))
"""


def _probe(*extra: str) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", PROBE, *extra], capture_output=True, text=True, timeout=120, check=True, cwd=ROOT
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_importing_every_core_module_does_not_import_ray():
    data = _probe()
    # the walk really covered the core (a silent empty walk would pass trivially)
    for name in (
        "roilqr_dist.solver",
        "roilqr_dist.backend",
        "roilqr_dist.rollouts",
        "roilqr_dist.lbfgs",
        "roilqr_dist.problems.phase_field",
    ):
        assert name in data["modules"]
    assert data["ray"] == []


def test_the_same_probe_sees_ray_when_a_module_imports_it():
    """The probe above, run with one extra module that does import Ray, reports it: the check can fail."""
    data = _probe("workers.actor")
    assert "ray" in data["ray"]


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def _imports(path: Path, name: str, packages: tuple[str, ...] = PACKAGES) -> set[str]:
    """Project modules that ``path`` imports: at top level, inside functions, and under ``if TYPE_CHECKING:``.

    An import only a type checker follows still ties the two modules together
    (one cannot be read, moved or tested without the other), so it counts.
    """
    tree = ast.parse(path.read_text(), str(path))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            found.add(module)
            found.update(f"{module}.{alias.name}" for alias in node.names)  # `from pkg import module`
    return {m for m in found if m.split(".")[0] in packages}


def _ancestors(name: str) -> set[str]:
    parts = name.split(".")
    return {".".join(parts[:i]) for i in range(1, len(parts))}


def _graph() -> dict[str, set[str]]:
    """Module -> the project modules it imports, less its own ancestor packages.

    ``pkg.mod`` importing ``pkg`` (``from . import sibling``) needs nothing
    new: Python initialises ``pkg`` before ``pkg.mod`` anyway.  A package's
    ``__init__`` importing its submodules does run them, so that edge stays.
    """
    files = {_module_name(p): p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")}
    graph = {}
    for name, path in files.items():
        graph[name] = {m for m in _imports(path, name) if m in files and m != name and m not in _ancestors(name)}
    return graph


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """A cycle of module imports (the first found), or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt) :] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


def test_no_import_cycle_and_imports_only_go_downwards():
    graph = _graph()
    assert {"roilqr_dist.solver", "workers.pool", "driver.api", "driver.formats"} <= set(graph)
    assert _cycle(graph) is None, f"import cycle: {' -> '.join(_cycle(graph))}"
    for name, deps in graph.items():
        if name.startswith("roilqr_dist"):
            assert not any(d.startswith(("workers", "driver")) for d in deps), f"{name} imports upwards: {deps}"
        if name.startswith("workers"):
            assert not any(d.startswith("driver") for d in deps), f"{name} imports upwards: {deps}"
    for path in (ROOT / "roilqr_dist").rglob("*.py"):  # the core never imports Ray, not even lazily
        tree = ast.parse(path.read_text())
        names = [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
        names += [n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
        assert not any(m == "ray" or m.startswith("ray.") for m in names), f"{path} imports ray"


def test_the_cycle_check_finds_a_cycle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None
    # a package whose __init__ imports a submodule that imports back into the package's other modules
    assert _cycle({"pkg": {"pkg.a"}, "pkg.a": {"pkg.b"}, "pkg.b": {"pkg"}}) == ["pkg", "pkg.a", "pkg.b", "pkg"]


def test_the_graph_sees_type_checking_and_lazy_imports_and_drops_only_ancestor_packages(tmp_path):
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("from .a import A\n")
    (pkg / "a.py").write_text(
        "from typing import TYPE_CHECKING\nfrom . import b\nif TYPE_CHECKING:\n    from .c import C\nA = 1\n"
    )
    (pkg / "b.py").write_text("def f():\n    from pkg.c import C\n")
    (pkg / "c.py").write_text("")
    imports = {name: _imports(pkg / f"{name}.py", f"pkg.{name}", ("pkg",)) for name in ("a", "b")}
    assert {"pkg", "pkg.b", "pkg.c"} <= imports["a"]  # pkg itself is an ancestor: _graph drops that edge
    assert "pkg.c" in imports["b"]
    assert _ancestors("pkg.sub.mod") == {"pkg", "pkg.sub"}


MAX_LINES = 400  # one job per module (DEVELOPERS.md); a module past it wants splitting, not a higher limit


def test_every_python_module_of_the_repository_is_at_most_400_lines():
    tracked = subprocess.run(["git", "ls-files", "*.py"], cwd=ROOT, capture_output=True, text=True, check=False)
    files = tracked.stdout.split() if tracked.returncode == 0 else []  # outside a git checkout: the tree
    paths = [ROOT / f for f in files] or [p for p in ROOT.rglob("*.py") if ".venv" not in p.parts]
    assert len(paths) > 100, "too few modules found: the walk is wrong"
    long = {
        str(p.relative_to(ROOT)): n for p in paths if p.exists() and (n := len(p.read_text().splitlines())) > MAX_LINES
    }
    assert not long, f"modules over {MAX_LINES} lines: {long}"
