"""The core dependencies suffice for the core layers: the README example runs with every optional
package hidden, and a feature that needs one names the extra to install."""

from __future__ import annotations

import re
import subprocess
import sys
import textwrap
from pathlib import Path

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
