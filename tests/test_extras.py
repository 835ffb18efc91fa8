"""The core dependencies suffice for the core layers: the README example runs with every optional
package hidden, and a feature that needs one names the extra to install."""

from __future__ import annotations

import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from pidplus.errors import EXTRAS

ROOT = Path(__file__).resolve().parents[1]

#: hide the optional packages from the import system (as if only `pip install -e .` had run)
BLOCK = textwrap.dedent(f"""
    import sys
    class _Hide:
        def find_spec(self, name, path=None, target=None):
            if name.partition(".")[0] in {sorted(EXTRAS)!r}:
                raise ModuleNotFoundError(f"No module named {{name!r}}", name=name)
            return None
    sys.meta_path.insert(0, _Hide())
""")


def _run(code: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", BLOCK + code], capture_output=True, text=True, timeout=300)


def test_readme_example_needs_only_the_core():
    example = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), re.S)[0]
    res = _run(example + "\nprint(sorted(m for m in __import__('sys').modules if m.partition('.')[0] in "
               f"{sorted(EXTRAS)!r}))\n")
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip().splitlines()[-1] == "[]"


def test_optional_features_name_their_extra():
    res = _run(textwrap.dedent("""
        import pidplus
        from pidplus.errors import MissingDependencyError
        sys_ = pidplus.nmss([-0.5], [0.0, 1.0])
        try:
            sys_.to_control()
        except MissingDependencyError as exc:
            print(exc)
    """))
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == ("NMSS.to_control() needs control, which is not installed: "
                                  "pip install 'pidplus[control]'")


def test_the_command_line_without_the_cli_extra_says_so():
    res = _run("import pidplus.cli\n")
    assert res.returncode == 1
    assert res.stderr.strip().splitlines()[-1] == (
        "pidplus.errors.MissingDependencyError: the pidplus command line needs typer, which is not "
        "installed: pip install 'pidplus[cli]'")


def _readme_extras_table() -> dict[str, set[str]]:
    """The README's "to use | install" table: the row's text -> the extras it names."""
    rows = {}
    for line in (ROOT / "README.md").read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 2 and cells[1].startswith("`.[") or cells[-1] == "`pip install -e .`":
            extras = re.findall(r"\.\[([a-z,]+)\]", cells[1])
            rows[cells[0]] = set(extras[0].split(",")) if extras else set()
    return rows


def test_readme_extras_table_names_real_extras():
    import tomllib

    declared = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"])
    table = _readme_extras_table()
    assert len(table) >= 8
    assert {e for extras in table.values() for e in extras} <= declared


def _run_with_only(extras: set[str], argv: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    """``pidplus argv`` in a process where only the packages of ``extras`` (and the core) import."""
    hidden = sorted(name for name, extra in EXTRAS.items() if extra not in extras)
    block = BLOCK.replace(repr(sorted(EXTRAS)), repr(hidden))
    code = block + f"import sys\nsys.argv = ['pidplus', *{argv!r}]\nfrom pidplus.cli import app\napp()\n"
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600, cwd=cwd)


@pytest.mark.slow
@pytest.mark.parametrize(("row", "argv"), [
    ("`pidplus demo`, `--png` and identification figures", ["demo", "reeling", "--json"]),
    ("`pidplus compare`, `robustness` (`--png`, `--html` add `plot`)", ["compare", "reeling", "--json"]),
    ("`pidplus codegen --target fmu` (the other targets need no extra)",
     ["codegen", "reeling", "--target", "fmu", "--out", "gen"]),
    ("the `pidplus` command", ["codegen", "reeling", "--target", "c", "--out", "gen"]),
])
def test_each_command_runs_with_the_extras_the_readme_names(row, argv, tmp_path):
    extras = _readme_extras_table()[row]
    res = _run_with_only(extras, argv, tmp_path)
    assert res.returncode == 0, res.stderr[-1500:]
    # and it does need them: without the row's last extra it says which one to install
    if len(extras) > 1 or argv[0] != "codegen" or "fmu" in argv:
        need = sorted(extras - {"cli"})[-1] if extras - {"cli"} else None
        if need:
            res = _run_with_only(extras - {need}, argv, tmp_path)
            assert res.returncode != 0 and f"pidplus[{need}]" in res.stderr, res.stderr[-800:]
