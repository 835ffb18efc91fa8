"""Controller files and run configurations are bounded like model files (issue #20 item 6).

The model-file bounds (tests/test_expr_bounds.py: MAX_FILE_BYTES, UTF-8, MAX_TOML_DEPTH) extended to
the two other TOML files a user hands ``pidplus run``: one reader (``pidplus.model._model.read_toml``)
for all three. Issue #20's cases -- 200 000 nested ``[`` (RecursionError after 25 s), a controller
``file = "../../../../dev/zero"`` (2.7 GB), a 0xFF byte (UnicodeDecodeError), absolute paths
dropped, ``time_scale = 1e-300``, ``timeout = 1e300``, ``log.path = "x.txt"`` (tracebacks) -- end
as one line, in a subprocess under a 1 GB address-space limit and a time limit; hypothesis mutates
valid files (bytes, truncation, values) and only a ConfigError may come out, in one line.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pidplus.errors import ConfigError
from pidplus.model._model import MAX_FILE_BYTES, MAX_TOML_DEPTH
from pidplus.runtime import load_config, load_controller, run, save_controller
from pidplus.sim import plants

SRC = Path(__file__).resolve().parents[1] / "src"
ENV = {**os.environ, "PYTHONPATH": str(SRC) + os.pathsep + os.environ.get("PYTHONPATH", "")}

RUN = """[controller]
file = "ctrl.toml"
[loop]
dt = 0.5
time_scale = 1e9
samples = 5
safe_output = 0.0
setpoint = 600.0
status = false
[io]
backend = "sim"
plant = "plant.toml"
[safety]
y_range = [-100.0, 1500.0]
reaction = "hold"
[log]
path = "out.csv"
"""

MODBUS = """[controller]
builtin = "reeling"
[loop]
dt = 0.5
safe_output = 0.0
setpoint = 600.0
[io]
backend = "modbus"
host = "127.0.0.1"
port = 5020
timeout = 1.0
[io.tags]
y = { table = "holding", address = 0 }
u = { table = "holding", address = 2 }
[safety]
y_range = [-100.0, 1500.0]
reaction = "hold"
[log]
path = "run.parquet"
"""


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("cfg")
    r = plants.reeling_machine()
    save_controller(r.controller(), d / "ctrl.toml")
    r.plant.save(d / "plant.toml")
    (d / "run.toml").write_text(RUN)
    return d


# ------------------------------------------------------------------ the cases, one line each
PROBE = r"""
import json, resource, sys, time
resource.setrlimit(resource.RLIMIT_AS, (1 << 30, 1 << 30))  # 1 GB: /dev/zero must not be read whole
from pidplus.errors import PidplusError
from pidplus.runtime import load_config, load_controller
out = []
for kind, path in json.loads(sys.argv[1]):
    t = time.perf_counter()
    try:
        (load_config if kind == "run" else load_controller)(path)
        out.append([path, "loaded", None, time.perf_counter() - t])
    except PidplusError as exc:
        out.append([path, type(exc).__name__, str(exc), time.perf_counter() - t])
print(json.dumps(out))
"""


def test_pathological_files_are_one_line_errors_bounded_in_time_and_memory(files, tmp_path):
    ctrl = (files / "ctrl.toml").read_text()
    cases: list[tuple[str, str, str]] = []  # (kind, file name, expected text in the error)

    def add(kind: str, name: str, data: bytes | str, expect: str) -> None:
        p = tmp_path / name
        p.write_bytes(data.encode() if isinstance(data, str) else data)
        cases.append((kind, str(p), expect))

    for kind, base in (("run", RUN), ("controller", ctrl)):
        add(
            kind,
            f"{kind}-nested.toml",
            base + "x = " + "[" * 200_000 + "]" * 200_000 + "\n",
            f"MAX_TOML_DEPTH = {MAX_TOML_DEPTH}",
        )
        add(kind, f"{kind}-big.toml", base + "#" * (MAX_FILE_BYTES + 1) + "\n", "MAX_FILE_BYTES")
        add(kind, f"{kind}-ff.toml", base.encode() + b"# \xff\n", "not UTF-8 text (byte 0xff")
        add(kind, f"{kind}-bad.toml", base + "[[x\n", "not a valid TOML file")
    zero = tmp_path / "zero.toml"
    zero.symlink_to("/dev/zero")
    cases.append(("controller", str(zero), "not a regular file"))
    cases.append(("run", str(zero), "not a regular file"))
    # the run configuration naming /dev/zero as its controller file (relative: ../../ ... /dev/zero)
    up = "../" * len(tmp_path.parts) + "dev/zero"
    add("run", "run-devzero.toml", RUN.replace('"ctrl.toml"', f'"{up}"'), "a controller file is a .toml file")
    for key, bad, expect in (
        ("time_scale = 1e9", "time_scale = 1e-300", "loop.time_scale"),
        ('path = "out.csv"', 'path = "x.txt"', "use a .parquet"),
        ("samples = 5", "samples = 5.5", "loop.samples"),
        ('reaction = "hold"', 'reaction = "panic"', "safety.reaction"),
    ):
        add("run", f"run-{bad.split()[0]}.toml", RUN.replace(key, bad), expect)
    for key, bad, expect in (
        ("timeout = 1.0", "timeout = 1e300", "io.modbus.timeout"),
        ("timeout = 1.0", "timeout = 1.0\nreconnect_min = 5.0\nreconnect_max = 1.0", "reconnect_min = 5"),
        ("address = 2 }", "address = 65535 }", "65536"),
        ("port = 5020", "port = 70000", "io.modbus.port"),
    ):
        add("run", f"modbus-{bad.split()[0]}-{len(cases)}.toml", MODBUS.replace(key, bad), expect)
    probe = subprocess.run(
        [sys.executable, "-c", PROBE, json.dumps([(k, p) for k, p, _ in cases])],
        env=ENV,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert probe.returncode == 0, probe.stderr
    results = json.loads(probe.stdout)
    for (_kind, path, expect), (_, outcome, message, seconds) in zip(cases, results, strict=True):
        assert outcome == "ConfigError", (path, outcome, message)
        assert "\n" not in message and expect in message, (path, message)
        assert seconds < 10.0, (path, seconds)  # issue #20: 25 s to a RecursionError


def test_absolute_paths_are_honoured(files, tmp_path, monkeypatch):
    """Issue #20: ``rel()`` returned None for an absolute path (log.path -> TypeError, log.events
    silently ignored, controller.file -> "unknown built-in plant 'None'")."""
    monkeypatch.chdir(tmp_path)
    text = (
        RUN.replace('"ctrl.toml"', f'"{files / "ctrl.toml"}"')
        .replace('"plant.toml"', f'"{files / "plant.toml"}"')
        .replace(
            'path = "out.csv"', f'path = "{tmp_path / "abs" / "out.csv"}"\nevents = "{tmp_path / "ev.jsonl"}"'
        )
    )
    (tmp_path / "sub").mkdir()
    cfg = tmp_path / "sub" / "run.toml"
    cfg.write_text(text)
    res = run(str(cfg))
    assert res.samples == 5 and res.problem is None
    assert (tmp_path / "abs" / "out.csv").is_file() and (tmp_path / "ev.jsonl").is_file()


# ------------------------------------------------------------------ fuzz: mutated valid files
def one_line_or_loads(loader, path: Path) -> None:
    try:
        loader(path)
    except ConfigError as exc:
        msg = str(exc)
        assert "\n" not in msg and (str(path) in msg or msg.startswith("configuration")), msg
    except FileNotFoundError:
        pass  # a mutated file name pointing nowhere: the CLI's one-line "cannot open" (its own test)


mutation = st.one_of(
    st.tuples(st.just("insert"), st.integers(0, 10_000), st.binary(min_size=1, max_size=20)),
    st.tuples(st.just("cut"), st.integers(0, 10_000), st.just(b"")),
    st.tuples(
        st.just("value"),
        st.integers(0, 10_000),
        st.sampled_from(
            [
                b"nan",
                b"inf",
                b"-inf",
                b"1e300",
                b"-1e300",
                b"1e-300",
                b"0",
                b"-1",
                b'""',
                b"[]",
                b"{}",
                b"true",
                b'"/dev/zero"',
                b'"../../x.toml"',
                b"[[[[[[[[[[[[[[[[[[1]]]]]]]]]]]]]]]]]]",
                b"9" * 400,
            ]
        ),
    ),
)


def mutate(data: bytes, muts) -> bytes:
    for kind, pos, blob in muts:
        pos = pos % (len(data) + 1)
        if kind == "insert":
            data = data[:pos] + blob + data[pos:]
        elif kind == "cut":
            data = data[:pos]
        else:  # replace the value after the next "=" with blob
            eq = data.find(b"=", pos)
            if eq >= 0:
                end = data.find(b"\n", eq)
                data = data[: eq + 1] + b" " + blob + (data[end:] if end >= 0 else b"")
    return data


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(mutation, min_size=1, max_size=4))
def test_mutated_run_configurations_load_or_fail_in_one_line(files, muts):
    path = files / "mutated-run.toml"
    for base in (RUN, MODBUS):
        path.write_bytes(mutate(base.encode(), muts))
        one_line_or_loads(load_config, path)


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(mutation, min_size=1, max_size=4))
def test_mutated_controller_files_load_or_fail_in_one_line(files, muts):
    path = files / "mutated-ctrl.toml"
    path.write_bytes(mutate((files / "ctrl.toml").read_bytes(), muts))
    one_line_or_loads(load_controller, path)
