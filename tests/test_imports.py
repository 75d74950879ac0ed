"""The package's import graph: no cycle among its modules and no import of another module's ``_private``
names (issue 39). Read with ``ast`` (nothing is imported): every ``import`` / ``from ... import``
anywhere in a module counts, inside functions too, relative or absolute, and so does a module named
by a string in a module that calls ``importlib.import_module`` (the CLI's lazy command modules)."""

from __future__ import annotations

import ast
import importlib.util
from pathlib import Path

PACKAGES = ("fastunc", "fastunc.kernels")


def package_modules(packages=PACKAGES, roots: dict[str, Path] | None = None) -> dict[str, Path]:
    """Module name -> source file of every module of ``packages`` (a package itself is its ``__init__``).
    ``roots``: package -> folder (default: where Python finds it; ``fastunc.kernels`` lives in kernels/)."""
    mods: dict[str, Path] = {}
    for pkg in packages:
        root = Path(roots[pkg]) if roots else Path(importlib.util.find_spec(pkg).submodule_search_locations[0])
        for f in sorted(root.glob("*.py")):
            mods[pkg if f.stem == "__init__" else f"{pkg}.{f.stem}"] = f
    return mods


def _imports(name: str, path: Path, mods: dict[str, Path]):
    """``(imported module, imported names)`` pairs of one module: each imported name is a name taken
    from that module (``from m import a``), not a submodule."""
    tree = ast.parse(path.read_text(), str(path))
    pkg = name if path.stem == "__init__" else name.rpartition(".")[0]
    dynamic = any(isinstance(n, ast.Attribute) and n.attr == "import_module" for n in ast.walk(tree))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name in mods:
                    yield a.name, ()
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")
                base = base[:len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            names = []
            for a in node.names:
                if f"{target}.{a.name}" in mods:
                    yield f"{target}.{a.name}", ()  # from . import submodule
                else:
                    names.append(a.name)
            if names and target in mods:
                yield target, tuple(names)
        elif dynamic and isinstance(node, ast.Constant) and isinstance(node.value, str) and node.value in mods:
            yield node.value, ()


def import_graph(mods: dict[str, Path]) -> tuple[dict[str, set[str]], list[str]]:
    """The graph (module -> package modules it imports) and the private imports found, as
    ``"importer: from target import _name"`` lines."""
    graph: dict[str, set[str]] = {m: set() for m in mods}
    private = []
    for name, path in mods.items():
        for target, names in _imports(name, path, mods):
            if target != name:
                graph[name].add(target)
            private += [f"{name}: from {target} import {n}" for n in names
                        if n.startswith("_") and not n.startswith("__") and target != name]
    return graph, private


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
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

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_package_has_no_import_cycle_and_no_private_import():
    mods = package_modules()
    assert {"fastunc.cli", "fastunc.pipeline", "fastunc.kernels", "fastunc.kernels.runtime"} <= set(mods)
    graph, private = import_graph(mods)
    assert "fastunc.threads" in graph["fastunc.kernels.runtime"]  # relative imports across the two packages
    assert "fastunc.viewer" in graph["fastunc.cli"]  # the CLI's lazy command modules count
    assert cycles(graph) == []
    assert private == []


def test_the_checker_finds_cycles_inside_functions_and_private_imports(tmp_path):
    """The checks above can fail: a cycle made by an import inside a function, through a
    subpackage, and a private name imported across modules are all reported."""
    pkg, sub = tmp_path / "pkg", tmp_path / "pkg" / "sub"
    sub.mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from .b import f\n")
    (pkg / "b.py").write_text("def f():\n    from .sub.c import g\n    return g\n")
    (pkg / "d.py").write_text("from . import a\nfrom .a import _hidden\n")
    (pkg / "e.py").write_text("import importlib\nimportlib.import_module('pkg.d')\n")
    (sub / "__init__.py").write_text("")
    (sub / "c.py").write_text("from .. import a\n\ndef g():\n    pass\n")
    mods = package_modules(("pkg", "pkg.sub"), {"pkg": pkg, "pkg.sub": sub})
    graph, private = import_graph(mods)
    assert cycles(graph) == [["pkg.a", "pkg.b", "pkg.sub.c"]]
    assert graph["pkg.d"] == {"pkg.a"} and graph["pkg.e"] == {"pkg.d"}
    assert private == ["pkg.d: from pkg.a import _hidden"]
