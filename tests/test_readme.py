"""The README's example runs as written (in a separate interpreter)."""

import re
import subprocess
import sys
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_example_runs(tmp_path):
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    assert blocks, "the README has a Python example"
    script = tmp_path / "example.py"
    script.write_text(blocks[0])
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "('z', 'e', 'de', 'u[k-1]', 'u[k-2]')" in out.stdout


def test_readme_has_the_two_setup_commands():
    text = README.read_text()
    assert 'pip install -e ".[all]" && pidplus demo reeling' in text  # the demo needs the cli + plot extras
    ci = (README.parent / ".ci" / "run").read_text()
    cmd = 'pip install -e ".[test]" -c requirements/constraints-dev.txt && python -m pytest -q -n 2'
    assert cmd in text and cmd in ci
    assert text.count("pip install -e \".[test]\"") == 1  # one test set-up command
    assert (README.parent / "requirements" / "constraints-dev.txt").is_file()
    assert "-m slow" in ci  # CI runs the slow tests the default run skips
