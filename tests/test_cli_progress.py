"""Long steps show progress on a terminal (a pseudo-terminal here) and nothing extra with --json."""

from __future__ import annotations

import fcntl
import json
import os
import pty
import select
import struct
import subprocess
import sys
import termios
import time

import numpy as np
import pytest

pytestmark = pytest.mark.slow  # each runs a real command in a pseudo-terminal (10-60 s)


_MAIN = "import sys\nfrom pidplus.cli import app\nsys.argv[0] = 'pidplus'\napp()\n"


def _in_a_terminal(argv: list[str], cwd, timeout: float = 300.0) -> tuple[int, str, str]:
    """Run ``pidplus argv`` with stderr on a pseudo-terminal; (exit code, stdout, terminal text)."""
    master, slave = pty.openpty()
    # a terminal of 120 x 40 (a new pseudo-terminal has 0 columns: tqdm would draw an empty bar)
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 120, 0, 0))
    proc = subprocess.Popen([sys.executable, "-c", _MAIN, *argv], cwd=cwd, stdout=subprocess.PIPE,
                            stderr=slave, stdin=subprocess.DEVNULL, env={**os.environ, "COLUMNS": "120"})
    os.close(slave)
    chunks: list[bytes] = []
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        ready, _, _ = select.select([master], [], [], 0.2)
        if ready:
            try:
                data = os.read(master, 65536)
            except OSError:  # the child closed the terminal
                break
            if not data:
                break
            chunks.append(data)
        elif proc.poll() is not None:
            break
    os.close(master)
    out = proc.communicate(timeout=max(1.0, end - time.monotonic()))[0].decode()
    return proc.returncode, out, b"".join(chunks).decode(errors="replace")


def test_robustness_shows_progress_on_a_terminal_and_not_with_json(tmp_path):
    code, _, term = _in_a_terminal(["robustness", "reeling", "--draws", "200", "--workers", "1"], tmp_path)
    assert code == 0, term[-2000:]
    assert "starting the workers" in term and "Monte Carlo" in term and "200/200" in term
    code, out, term = _in_a_terminal(["robustness", "reeling", "--draws", "200", "--workers", "1", "--json"],
                                     tmp_path)
    assert code == 0 and json.loads(out)["draws"] == 200
    assert "Monte Carlo" not in term and "starting the workers" not in term


def test_tune_shows_progress_on_a_terminal_and_not_with_json(tmp_path):
    argv = ["tune", "reeling", "--max-iter", "2", "--popsize", "4"]
    code, _, term = _in_a_terminal(argv, tmp_path)
    assert code == 0, term[-2000:]
    assert "gen" in term.lower() or "generation" in term.lower(), term[-2000:]
    code, out, term = _in_a_terminal([*argv, "--json"], tmp_path)
    assert code == 0 and json.loads(out)
    assert term.strip() == ""


def test_identify_sdp_shows_its_stages_on_a_terminal(tmp_path):
    rng = np.random.default_rng(3)
    u = np.repeat(rng.uniform(0, 2, 60), 10)
    y = np.zeros(u.size)
    for k in range(1, u.size):
        y[k] = 0.7 * y[k - 1] + (0.4 + 0.2 * y[k - 1]) * u[k - 1]
    y += 0.01 * rng.standard_normal(u.size)
    (tmp_path / "d.csv").write_text("u,y\n" + "\n".join(f"{a},{b}" for a, b in zip(u, y, strict=True)) + "\n")
    argv = ["identify", "d.csv", "--u", "u", "--y", "y", "--sdp", "a1=const,b1=y[k-1]", "--out", "m.toml"]
    code, _, term = _in_a_terminal(argv, tmp_path)
    assert code == 0, term[-2000:]
    assert "SDP estimation" in term
    code, out, term = _in_a_terminal([*argv, "--json"], tmp_path)
    assert code == 0 and json.loads(out)
    assert "SDP estimation" not in term
