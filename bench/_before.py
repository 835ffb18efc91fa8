"""Import a module of an earlier tree beside today's (for the *_before.py benches).

``load_module(rev, path, name, folder)`` takes ``path`` (e.g. ``src/pidplus/ident/_sdp.py``) at the
git revision ``rev`` with ``git show``, writes it into ``folder`` and imports it as ``name``.  The
earlier module's own imports resolve to today's package.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path
from types import ModuleType

ROOT = Path(__file__).resolve().parents[1]


def load_module(rev: str, path: str, name: str, folder: str) -> ModuleType:
    src = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:{path}"],
                         capture_output=True, text=True, check=True).stdout
    file = Path(folder) / f"{name}.py"
    file.write_text(src)
    spec = importlib.util.spec_from_file_location(name, file)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # dataclasses look the module up
    spec.loader.exec_module(mod)
    return mod
