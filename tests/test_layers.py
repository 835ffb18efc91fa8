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


def _layer(module: str) -> int | None:
    parts = module.split(".")
    if parts[0] != "pidplus":
        return None
    if len(parts) == 1:
        return LAYERS.index("cli")  # the package root re-exports everything: only the CLI may use it
    head = parts[1]
    return LAYERS.index(head) if head in LAYERS else None


def _modules() -> list[tuple[str, Path]]:
    out = []
    for path in sorted(SRC.rglob("*.py")):
        rel = path.relative_to(SRC.parent).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out.append((".".join(parts), path))
    return out


def _imports(module: str, path: Path) -> list[tuple[str, int]]:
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
            if target in ("pidplus",):  # `from pidplus import x`: x is a subpackage
                found += [(f"pidplus.{a.name}", node.lineno) for a in node.names]
    return found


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
    graph: dict[str, set[str]] = {}
    names = {m for m, _ in _modules()}
    for module, path in _modules():
        deps = set()
        for target, _ in _imports(module, path):
            while target and target not in names:
                target = target.rpartition(".")[0]
            if target and target != module and not module.startswith(target + "."):
                # a package's __init__ re-exporting its own modules is not a cycle
                deps.add(target)
        graph[module] = deps
    # packages depend on what they re-export; a module importing its own package's __init__ is the
    # usual re-export pattern, so only module -> module edges outside a package's own tree count
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n: str) -> None:
        state[n] = 1
        stack.append(n)
        for d in graph.get(n, ()):
            if n.startswith(d + ".") or d.startswith(n + "."):
                continue
            if state.get(d) == 1:
                cycle = stack[stack.index(d):] + [d]
                raise AssertionError(f"import cycle: {' -> '.join(cycle)}")
            if d not in state:
                visit(d)
        stack.pop()
        state[n] = 2

    for n in sorted(graph):
        if n not in state:
            visit(n)
