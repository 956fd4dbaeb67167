"""The package's modules import each other without a circle.

Only imports that run when a module is imported count (module level, also inside ``try``/``if`` blocks, but not
under ``if TYPE_CHECKING:`` and not inside functions or classes' methods). A circle among them makes the import
order decide which names exist, so each module must be importable on its own, below the ones it uses.
"""

from __future__ import annotations

import ast
import pkgutil
from pathlib import Path

import lightning_pdiff

PACKAGE = lightning_pdiff.__name__
#: Sub-packages whose source lives outside ``lightning_pdiff/`` (pyproject's ``package-dir``).
MAPPED = {f"{PACKAGE}.callbacks": Path(lightning_pdiff.__file__).resolve().parent.parent / "callbacks"}


def package_modules() -> dict[str, Path]:
    """``{module name: source file}`` of every module of the package; a package's entry is its ``__init__.py``."""
    modules = {PACKAGE: Path(lightning_pdiff.__file__)}
    roots = [(list(lightning_pdiff.__path__), f"{PACKAGE}.")]
    for name, folder in MAPPED.items():
        modules[name] = folder / "__init__.py"
        roots.append(([str(folder)], f"{name}."))
    for path, prefix in roots:
        for info in pkgutil.walk_packages(path, prefix):
            if info.name in MAPPED:
                continue  # found again below its real folder
            folder = Path(info.module_finder.path)  # type: ignore[union-attr]
            leaf = info.name.rsplit(".", 1)[1]
            modules[info.name] = folder / leaf / "__init__.py" if info.ispkg else folder / f"{leaf}.py"
    return modules


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _import_time_statements(body: list[ast.stmt]) -> list[ast.Import | ast.ImportFrom]:
    """The import statements of a module body that run at import time (descending into blocks, not functions)."""
    found: list[ast.Import | ast.ImportFrom] = []
    for node in body:
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            found.append(node)
        elif isinstance(node, ast.If):
            if not _is_type_checking(node.test):
                found += _import_time_statements(node.body)
            found += _import_time_statements(node.orelse)
        elif isinstance(node, ast.Try):
            for block in (node.body, *(h.body for h in node.handlers), node.orelse, node.finalbody):
                found += _import_time_statements(block)
        elif isinstance(node, (ast.With, ast.For, ast.While)):
            found += _import_time_statements(node.body)
    return found


def _absolute(module: str, is_package: bool, node: ast.ImportFrom) -> str:
    if not node.level:
        return node.module or ""
    base = module.split(".") if is_package else module.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _with_parents(name: str, modules: dict[str, Path], importer: str) -> list[str]:
    """Importing ``a.b.c`` imports ``a``, ``a.b`` and ``a.b.c`` (those that are package modules), less the
    importer's own packages: they are already importing when it runs, so reaching them closes no circle."""
    parts = name.split(".")
    own = set(_ancestors(importer))
    chain = [".".join(parts[:i]) for i in range(1, len(parts) + 1)]
    return [m for m in chain if m in modules and (m not in own or m == name)]


def _ancestors(module: str) -> list[str]:
    parts = module.split(".")
    return [".".join(parts[:i]) for i in range(1, len(parts))]


def _every_statement(body: list[ast.stmt]) -> list[ast.Import | ast.ImportFrom]:
    """Every import statement, also those inside functions and under ``if TYPE_CHECKING:``."""
    return [n for stmt in body for n in ast.walk(stmt) if isinstance(n, (ast.Import, ast.ImportFrom))]


def import_graph(modules: dict[str, Path], statements=_import_time_statements) -> dict[str, set[str]]:
    """``{module: the package modules it imports}``, at import time (or as ``statements`` picks them)."""
    graph: dict[str, set[str]] = {}
    for module, path in modules.items():
        is_package = path.name == "__init__.py"
        edges: set[str] = set()
        for node in statements(ast.parse(path.read_text(), str(path)).body):
            if isinstance(node, ast.Import):
                for alias in node.names:
                    edges.update(_with_parents(alias.name, modules, module))
                continue
            target = _absolute(module, is_package, node)
            submodules = {f"{target}.{alias.name}" for alias in node.names} & set(modules)
            edges.update(submodules)  # `from pkg import sub` imports the submodule pkg.sub
            passed = _with_parents(target, modules, module)
            if len(submodules) == len(node.names) and target in _ancestors(module):
                # Only submodules of the importer's own package named: that package is merely passed through.
                passed.remove(target)
            # Otherwise a name is read from `target` (or it is imported first): it must have run, even if it is the
            # importer's own package.
            edges.update(passed)
        edges.discard(module)
        graph[module] = edges
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One circle ``[a, b, ..., a]`` of ``graph``, or ``None``."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            if nxt not in state:
                cycle = visit(nxt)
                if cycle:
                    return cycle
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state:
            cycle = visit(node)
            if cycle:
                return cycle
    return None


def test_finds_every_module():
    modules = package_modules()
    assert {f"{PACKAGE}.models.loading", f"{PACKAGE}.cli.main", f"{PACKAGE}.callbacks.rollout"} <= set(modules)
    assert all(path.is_file() for path in modules.values())


def test_the_walk_sees_a_circle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set(), "c": {"a", "b"}}) is None


def test_resolves_relative_and_submodule_imports(tmp_path):
    tree = ast.parse("from . import rollout\nfrom .rollout import X\nfrom ..models import loading\n"
                     "if TYPE_CHECKING:\n    from lightning_pdiff.cli import main\n")
    statements = _import_time_statements(tree.body)
    assert len(statements) == 3
    assert _absolute("p.sub", True, statements[0]) == "p.sub"
    assert _absolute("p.sub.mod", False, statements[2]) == "p.models"


def test_top_level_imports_have_no_circle():
    cycle = find_cycle(import_graph(package_modules()))
    assert cycle is None, "modules import each other in a circle: " + " -> ".join(cycle or [])


def _below(graph: dict[str, set[str]], module: str) -> set[str]:
    """The modules ``module`` imports at import time, directly or through others."""
    seen: set[str] = set()
    todo = list(graph[module])
    while todo:
        m = todo.pop()
        if m not in seen:
            seen.add(m)
            todo += graph.get(m, ())
    return seen


def test_modules_below_the_loader_never_import_it():
    """A local import that dodges a circle is still one: the LightningModules (and all that the loader builds on)
    take the checkpoint checks from ``models.checkpoints``, never from the loader that builds them."""
    modules = package_modules()
    loader = f"{PACKAGE}.models.loading"
    anywhere = import_graph(modules, _every_statement)
    below = _below(import_graph(modules), loader)
    assert {f"{PACKAGE}.models.vae.lightning_module", f"{PACKAGE}.models.checkpoints"} <= below
    assert sorted(m for m in below if loader in anywhere[m]) == []
