"""The import rule of docs/architecture.md: every module imports only from its own layer or below.

An AST walk over src/pidplus (module-level and function-level imports alike), so a lazy upward
import is caught too.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "pidplus"

#: the pipeline, lowest first (docs/architecture.md)
LAYERS = ["errors", "model", "ident", "control", "runtime", "sim", "evaluation", "codegen", "cli"]
#: modules of the package root that only give a public module another import path (top layer)
ROOT_ALIASES = {"pidplus.plants"}


def _layer(module: str) -> int | None:
    parts = module.split(".")
    if parts[0] != "pidplus":
        return None
    if len(parts) == 1 or module in ROOT_ALIASES:
        return LAYERS.index("cli")  # the package root re-exports everything: only the CLI may use it
    head = parts[1]
    return LAYERS.index(head) if head in LAYERS else None


def _modules(src: Path = SRC) -> list[tuple[str, Path]]:
    out = []
    for path in sorted(src.rglob("*.py")):
        rel = path.relative_to(src.parent).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out.append((".".join(parts), path))
    return out


def _imports(module: str, path: Path) -> list[tuple[str, int]]:
    """Every import of the module (module level and inside functions alike) as (target, line).

    ``from a.b import c`` yields ``a.b`` and ``a.b.c`` (``c`` may be a module: the graph keeps the
    names that are modules), so ``from pidplus.sim import _kernel`` is an edge to that module.
    """
    tree = ast.parse(path.read_text(), filename=str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            found.append((target, node.lineno))
            found += [(f"{target}.{a.name}", node.lineno) for a in node.names if a.name != "*"]
    return found


def _graph(modules: list[tuple[str, Path]]) -> dict[str, set[str]]:
    """Module -> the modules (and packages) it imports, function-level imports included."""
    names = {m for m, _ in modules}
    graph: dict[str, set[str]] = {}
    for module, path in modules:
        deps = set()
        for target, _ in _imports(module, path):
            while target and target not in names:  # `from pkg import name`: the nearest module
                target = target.rpartition(".")[0]
            if target and target != module:
                deps.add(target)
        graph[module] = deps
    return graph


def _find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """A cycle of the import graph (its modules, the first repeated at the end), or None.

    Edges between a package and its own subtree are skipped: a package's ``__init__`` re-exporting
    its modules, and a module importing its own package, are the usual re-export pattern.
    Iterative depth-first search (white/grey/black).
    """
    state: dict[str, int] = {}
    for root in sorted(graph):
        if root in state:
            continue
        state[root] = 1
        path = [root]
        its = [iter(sorted(graph.get(root, ())))]
        while its:
            n = path[-1]
            for d in its[-1]:
                if n.startswith(d + ".") or d.startswith(n + "."):
                    continue
                if state.get(d) == 1:
                    return path[path.index(d):] + [d]
                if d not in state:
                    state[d] = 1
                    path.append(d)
                    its.append(iter(sorted(graph.get(d, ()))))
                    break
            else:
                state[n] = 2
                path.pop()
                its.pop()
    return None


def test_every_module_has_a_layer():
    missing = [m for m, _ in _modules() if m != "pidplus" and _layer(m) is None]
    assert not missing, f"modules outside the layers of docs/architecture.md: {missing}"


@pytest.mark.parametrize("module,path", _modules(), ids=[m for m, _ in _modules()])
def test_imports_point_down(module, path):
    if module == "pidplus":
        return
    own = _layer(module)
    bad = []
    for target, line in _imports(module, path):
        layer = _layer(target)
        if layer is not None and layer > own:
            bad.append(f"{path.name}:{line} imports {target}")
    assert not bad, f"{module} (layer {LAYERS[own]}) imports upward: {bad}"


def test_no_cycles_between_modules():
    cycle = _find_cycle(_graph(_modules()))
    assert cycle is None, f"import cycle: {' -> '.join(cycle or [])}"


def _package(root: Path, files: dict[str, str]) -> list[tuple[str, Path]]:
    pkg = root / "pidplus"
    for rel, text in files.items():
        f = pkg / rel
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_text(text)
    return _modules(pkg)


@pytest.mark.parametrize("a_imports_b", [
    "from pidplus.sim import _b\n",  # the form of the _kernel <-> _kernel_src cycle
    "def f():\n    from pidplus.sim import _b\n    return _b\n",  # inside a function
    "def f():\n    import pidplus.sim._b\n",
    "from . import _b\n",  # relative
    "from ._b import g\n",
])
def test_the_cycle_check_finds_a_cycle_in_a_package_written_to_tmp_path(tmp_path, a_imports_b):
    mods = _package(tmp_path, {
        "__init__.py": "", "sim/__init__.py": "from pidplus.sim._a import f\n",
        "sim/_a.py": a_imports_b, "sim/_b.py": "from pidplus.sim import _a as K\ng = 1\n",
        "model/__init__.py": "", "model/m.py": "import math\n",
    })
    cycle = _find_cycle(_graph(mods))
    assert cycle is not None and set(cycle) == {"pidplus.sim._a", "pidplus.sim._b"}, cycle


def test_the_cycle_check_passes_an_acyclic_package_with_re_exports(tmp_path):
    mods = _package(tmp_path, {
        "__init__.py": "from pidplus.sim import f\n",
        "sim/__init__.py": "from pidplus.sim._a import f\nfrom pidplus.sim._b import g\n",
        "sim/_a.py": "from pidplus.sim import _ops\ndef f():\n    from pidplus.sim import _b\n",
        "sim/_b.py": "from pidplus.sim._ops import OP\nfrom pidplus.model.m import h\ng = 1\n",
        "sim/_ops.py": "OP = 1\n", "model/__init__.py": "", "model/m.py": "def h():\n    pass\n",
    })
    assert _find_cycle(_graph(mods)) is None
    # and a longer cycle across packages, through a function-level import
    (tmp_path / "pidplus" / "model" / "m.py").write_text("def h():\n    from pidplus.sim import _a\n")
    cycle = _find_cycle(_graph(_modules(tmp_path / "pidplus")))
    assert cycle is not None and "pidplus.model.m" in cycle, cycle
