"""CLI-wide conventions (issue 8 item 4): one-line errors on stderr, exit codes, JSON errors,
square brackets shown verbatim, tables that degrade instead of truncating, --version, extras."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from typer.testing import CliRunner

import pidplus
from pidplus.cli import _app, app, demo, evaluate
from pidplus.errors import EXTRAS, MissingDependencyError, require

runner = CliRunner()


def _one_line_error(res, code):
    assert res.exit_code == code, (res.stdout, res.stderr)
    assert res.stdout == ""  # results only on stdout: nothing when the command failed
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    return lines[0]


def test_version_is_the_package_version():
    res = runner.invoke(app, ["--version"])
    assert res.exit_code == 0
    assert res.stdout.strip() == f"pidplus {pidplus.__version__}"


@pytest.mark.parametrize("cmd", ["compare", "robustness"])
def test_unknown_target_is_a_usage_error_on_stderr(cmd):
    line = _one_line_error(runner.invoke(app, [cmd, "nowhere.toml"]), 2)
    assert line.startswith("error: 'nowhere.toml' is neither a demonstrator") and "pidplus identify" in line
    err = json.loads(_one_line_error(runner.invoke(app, [cmd, "nowhere.toml", "--json"]), 2))
    assert err["kind"] == "UsageError" and err["exit_code"] == 2 and "reeling" in err["error"]


@pytest.mark.parametrize("argv", [["demo", "reeling", "--reading", "sideways"],
                                  ["robustness", "reeling", "--draws", "0"],
                                  ["compare", "reeling", "--no-such-option"]])
def test_option_parsing_errors_are_json_with_json(argv):
    err = json.loads(_one_line_error(runner.invoke(app, [*argv, "--json"]), 2))
    assert err["exit_code"] == 2 and err["error"]
    plain = runner.invoke(app, argv)  # typer's own usage text, still on stderr
    assert plain.exit_code == 2 and plain.stdout == "" and "Usage:" in plain.stderr


def test_help_and_success_exit_zero_through_the_json_path(tmp_path):
    res = runner.invoke(app, ["demo", "--help", "--json"])
    assert res.exit_code == 0 and "Usage:" in res.stdout
    res = runner.invoke(app, ["demo", "reeling", "--json", "--out", str(tmp_path / "d.png")])
    assert res.exit_code == 0 and json.loads(res.stdout)["demo"] == "reeling" and res.stderr == ""


def test_directory_target_and_outputs_are_usage_errors(tmp_path):
    assert "is a directory" in _one_line_error(runner.invoke(app, ["compare", str(tmp_path)]), 2)
    line = _one_line_error(runner.invoke(app, ["compare", "reeling", "--png", str(tmp_path)]), 2)
    assert "--png" in line and "is a directory" in line
    assert "--out" in _one_line_error(runner.invoke(app, ["demo", "reeling", "--out", str(tmp_path)]), 2)


def test_robustness_option_mistakes_fail_before_any_work():
    line = _one_line_error(runner.invoke(app, ["robustness", "reeling", "--scheduler", "gpu"]), 2)
    assert "'gpu'" in line and "serial, processes, dask" in line
    err = json.loads(_one_line_error(
        runner.invoke(app, ["robustness", "reeling", "--draws", "10", "--ranges", "b3=oops", "--json"]), 2))
    assert err["kind"] == "UsageError" and err["error"].startswith("--ranges: ")


def test_demo_negative_noise_is_a_usage_error():
    err = json.loads(_one_line_error(runner.invoke(app, ["demo", "reeling", "--noise", "-1", "--json"]), 2))
    assert "--noise" in err["error"] and ">= 0" in err["error"]


def test_missing_extra_names_the_extra(monkeypatch, tmp_path):
    for name in ("matplotlib", "matplotlib.pyplot"):  # import matplotlib -> ModuleNotFoundError
        monkeypatch.setitem(sys.modules, name, None)
    line = _one_line_error(runner.invoke(app, ["demo", "reeling", "--out", str(tmp_path / "d.png")]), 1)
    assert line == "error: pidplus demo needs matplotlib, which is not installed: pip install 'pidplus[plot]'"
    assert not (tmp_path / "d.png").exists()
    with pytest.raises(MissingDependencyError, match=r"pip install 'pidplus\[plot\]'"):
        require("matplotlib.pyplot", "plot")


def test_a_module_not_found_inside_a_command_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "pandas", None)
    monkeypatch.delitem(sys.modules, "pidplus.evaluation._comparison", raising=False)
    res = runner.invoke(app, ["compare", "reeling", "--json"])
    err = json.loads(_one_line_error(res, 1))
    assert err["kind"] == "MissingDependencyError" and "pidplus[ident]" in err["error"]


def test_debug_shows_the_traceback():
    res = runner.invoke(app, ["--debug", "compare", "nowhere.toml"])
    assert res.exit_code != 0 and isinstance(res.exception, pidplus.PidplusError)


def test_reading_enum_is_defined_once():
    assert demo.Reading is evaluate.Reading is _app.Reading
    assert [r.value for r in _app.Reading] == ["corrected", "as-printed"]


def test_square_brackets_are_printed_verbatim(capsys):
    _app.console.print("a1 = 0.0675*u[k-3] - 0.0564*u[k-2] [bold]x[/bold]")
    _app.print_table("params [k]", ["name", "value"], [["y[k-1]", "1.5"]])
    out = capsys.readouterr().out
    assert "u[k-3]" in out and "u[k-2]" in out and "[bold]x[/bold]" in out
    assert "y[k-1]" in out and "params [k]" in out


def test_help_shows_square_brackets():
    @_app.app.command("_bracket_probe", hidden=True)
    def _probe(x: str = "y[k-1]") -> None:
        """Fit y[k-1] and u[k-2]; e.g. --sdp "a1=y[k-1],b3=const"."""

    try:
        res = runner.invoke(app, ["_bracket_probe", "--help"])
        assert res.exit_code == 0
        assert 'Fit y[k-1] and u[k-2]; e.g. --sdp "a1=y[k-1],b3=const".' in " ".join(res.stdout.split())
        res = runner.invoke(app, ["identify", "--help"])
        assert "y[k-3]" in res.stdout
    finally:
        cmds = _app.app.registered_commands
        cmds[:] = [c for c in cmds if c.name != "_bracket_probe"]


def test_wide_table_degrades_to_plain_lines(monkeypatch, capsys):
    cols = ["controller", "IAE", "ISE", "overshoot (%)", "settling (s)", "status"]
    rows = [["SDP-PID+", "2,120.123", "770,836.456", "0.4942", "5.500", "ok"],
            ["ZN step", "56,110.789", "34,582,276.1", "205.1", "n/a", "oscillates"]]
    monkeypatch.setattr(_app.console, "width", 40)
    _app.print_table("narrow", cols, rows, text=(0, 5))
    narrow = capsys.readouterr().out
    assert "…" not in narrow and "┃" not in narrow
    for row in rows:
        assert f"  {row[0]}: IAE={row[1]}  ISE={row[2]}" in narrow and f"status={row[5]}" in narrow
    monkeypatch.setattr(_app.console, "width", 200)
    _app.print_table("wide", cols, rows, text=(0, 5))
    wide = capsys.readouterr().out
    assert "┃" in wide and "34,582,276.1" in wide and "…" not in wide


def test_jsonable_is_strict_json():
    import numpy as np

    out = _app.jsonable({"a": np.float64("nan"), "b": [np.int64(3), float("inf")], 1: (2.5,)})
    assert out == {"a": None, "b": [3, None], "1": [2.5]}
    json.dumps(out, allow_nan=False)


def test_import_pidplus_and_the_cli_stay_light():
    """`import pidplus` loads no numerical library; the CLI loads none of the optional ones."""
    heavy = ["numpy", "scipy", "pandas", "numba", "matplotlib", "dask", "control"]
    probe = "import sys; {imp}; print(','.join(m for m in {heavy!r} if m in sys.modules))"
    root = subprocess.run([sys.executable, "-c", probe.format(imp="import pidplus", heavy=heavy)],
                          capture_output=True, text=True, check=True).stdout.strip()
    assert root == ""
    cli = subprocess.run([sys.executable, "-c", probe.format(imp="from pidplus.cli import app", heavy=heavy)],
                         capture_output=True, text=True, check=True).stdout.strip()
    assert set(filter(None, cli.split(","))) <= {"numpy"}  # numpy: cli/identify imports it at the top


def test_root_names_resolve_lazily():
    assert set(pidplus.__all__) <= set(dir(pidplus))
    for name in pidplus.__all__:
        assert getattr(pidplus, name) is not None
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        pidplus.nope  # noqa: B018


def test_every_optional_import_is_an_extra():
    """Each third-party package imported in src/pidplus is a core dependency or in errors.EXTRAS,
    and EXTRAS points at the pyproject extra that lists it."""
    import ast
    import tomllib
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    project = tomllib.loads((root / "pyproject.toml").read_text())["project"]
    core = {"numpy", "scipy", "tomli_w", "pydantic"}
    assert {d.split(">")[0].replace("-", "_") for d in project["dependencies"]} == core
    extras = project["optional-dependencies"]
    found = set()
    for path in (root / "src" / "pidplus").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                found |= {a.name.partition(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
                found.add(node.module.partition(".")[0])
    third = {m for m in found if m not in sys.stdlib_module_names and m != "pidplus"}
    assert third - core <= set(EXTRAS), third - core - set(EXTRAS)
    dist = {"distributed": "dask"}
    for module, extra in EXTRAS.items():
        names = [r.split(">")[0].split("[")[0] for r in extras[extra]]
        assert dist.get(module, module) in names, (module, extra, names)
    for extra in EXTRAS.values():
        assert extra in extras["all"][0], extra
    assert "pidplus[all,docs]" in extras["test"]


@pytest.mark.parametrize(("var", "value"), [("PIDPLUS_KERNEL", "fast"), ("PIDPLUS_THREADS", "two")])
def test_environment_variable_mistakes_are_usage_errors(var, value, monkeypatch):
    # the kernel reads them when a batch runs: a wrong setting exits 2 like a wrong option
    monkeypatch.setenv(var, value)
    line = _one_line_error(runner.invoke(app, ["robustness", "reeling", "--draws", "20"]), 2)
    assert f"{var}={value!r}" in line
