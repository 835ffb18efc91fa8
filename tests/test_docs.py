"""The documentation site's sources agree with the README and the package."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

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


def _nav_pages() -> list[str]:
    """Every page named in mkdocs.yml's nav (exact paths, not substrings of the file's text)."""
    import yaml

    def walk(node: object) -> list[str]:
        if isinstance(node, str):
            return [node]
        if isinstance(node, list):
            return [p for item in node for p in walk(item)]
        if isinstance(node, dict):
            return [p for value in node.values() for p in walk(value)]
        return []

    config = yaml.safe_load((ROOT / "mkdocs.yml").read_text())
    return walk(config["nav"])


def test_every_docs_page_is_a_nav_entry():
    # exact entries: "runtime.md" inside "api/runtime.md" does not count (the substring check above
    # passed while the runtime guide was missing from the navigation)
    nav = set(_nav_pages())
    pages = sorted(p.relative_to(ROOT / "docs").as_posix() for p in (ROOT / "docs").rglob("*.md"))
    assert [p for p in pages if p not in nav] == []
    assert [p for p in nav if not (ROOT / "docs" / p).exists()] == []


def test_home_page_follows_the_whole_pipeline():
    text = (ROOT / "docs" / "index.md").read_text()
    for command in ("pidplus identify", "pidplus design", "pidplus tune", "pidplus compare",
                    "pidplus run", "pidplus codegen"):
        assert command in text, command
    # every guide is linked from the home page
    for page in _nav_pages():
        if "/" not in page and page != "index.md":
            assert f"({page})" in text, page


def _hooks():
    import importlib.util

    spec = importlib.util.spec_from_file_location("_hooks", ROOT / "docs" / "_hooks.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_hook_renders_sphinx_roles_as_code():
    strip = _hooks().strip_roles
    assert strip("see :func:<code>lq</code> and :class:<code>~pidplus.SDPModel</code>.") == (
        "see <code>lq</code> and <code>SDPModel</code>.")
    assert strip(":py:meth:<code>SDPModel.frozen</code>") == "<code>SDPModel.frozen</code>"
    assert strip("<code>(a, b) as in :meth:`coefficients`.</code>") == (
        "<code>(a, b) as in coefficients.</code>")
    # text that is not a role stays as it is
    assert strip("ratio 1:<code>x</code> :<code>y</code>") == "ratio 1:<code>x</code> :<code>y</code>"


@pytest.mark.slow
def test_built_api_pages_show_no_raw_roles(tmp_path):
    import shutil
    import subprocess
    import sys

    if shutil.which("mkdocs") is None and subprocess.run(
            [sys.executable, "-c", "import mkdocs"], capture_output=True).returncode:
        pytest.skip("mkdocs is not installed (pip install -e '.[docs]')")
    out = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-q", "-d",
                          str(tmp_path / "site")], cwd=ROOT, capture_output=True, text=True,
                         env={**__import__("os").environ, "NO_MKDOCS_2_WARNING": "1"})
    assert out.returncode == 0, out.stderr[-2000:]
    import re

    raw = {}
    for page in (tmp_path / "site" / "api").rglob("*.html"):
        found = re.findall(r":(?:func|class|meth|mod|data|attr|exc|obj):", page.read_text())
        if found:
            raw[page.name] = len(found)
    assert raw == {}
    assert not (tmp_path / "site" / "_hooks.py").exists()
