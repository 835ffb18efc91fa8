"""The documentation site's sources agree with the README and the package."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _python_blocks(path: Path) -> list[str]:
    return re.findall(r"```python\n(.*?)```", path.read_text(), re.S)


def test_index_is_the_readme_example():
    assert _python_blocks(ROOT / "docs" / "index.md")[0] == _python_blocks(ROOT / "README.md")[0]


def test_every_guide_and_api_page_is_in_the_nav():
    nav = (ROOT / "mkdocs.yml").read_text()
    pages = sorted(p.relative_to(ROOT / "docs").as_posix() for p in (ROOT / "docs").rglob("*.md"))
    assert pages and [p for p in pages if p not in nav] == []


def test_every_layer_has_an_api_page():
    import ast

    src = (ROOT / "tests" / "test_layers.py").read_text()
    layers = next(ast.literal_eval(n.value) for n in ast.walk(ast.parse(src))
                  if isinstance(n, ast.Assign) and getattr(n.targets[0], "id", "") == "LAYERS")
    existing = [name for name in layers if (ROOT / "src" / "pidplus" / name).exists()
                or (ROOT / "src" / "pidplus" / f"{name}.py").exists()]
    for name in existing:
        page = ROOT / "docs" / "api" / f"{name}.md"
        assert page.exists(), f"no API page for pidplus.{name}"
        assert f"::: pidplus.{name}" in page.read_text()
