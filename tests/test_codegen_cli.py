"""``pidplus codegen``: writes each target for both demonstrators; mistakes end as one line."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from pidplus.cli import app
from pidplus.codegen._build import compiler

runner = CliRunner()


@pytest.mark.parametrize("demo", ["reeling", "bitumen"])
def test_codegen_c_and_st_for_both_demonstrators(demo, tmp_path):
    for target, ext in (("c", (".c", ".h")), ("st", (".st",))):
        args = ["codegen", demo, "--target", target, "--out", str(tmp_path / target), "--json"]
        res = runner.invoke(app, args)
        assert res.exit_code == 0, res.output
        files = json.loads(res.stdout)["files"]
        assert sorted(f.rsplit(".", 1)[1] for f in files) == sorted(e[1:] for e in ext)
        assert all((tmp_path / target / f"{demo}{e}").exists() for e in ext)


@pytest.mark.parametrize("demo", ["reeling", "bitumen"])
def test_codegen_fixed_point_c_and_verilog(demo, tmp_path):
    res = runner.invoke(app, ["codegen", demo, "-t", "verilog", "-o", str(tmp_path)])
    assert res.exit_code == 0, res.output
    assert "module " + demo in (tmp_path / f"{demo}.v").read_text()
    res = runner.invoke(app, ["codegen", demo, "-t", "c", "-w", "16", "-o", str(tmp_path / "fx")])
    assert res.exit_code == 0, res.output
    assert "int32_t" in (tmp_path / "fx" / f"{demo}.c").read_text()


@pytest.mark.skipif(compiler() is None, reason="no C compiler for the FMU binary")
def test_codegen_fmu(tmp_path):
    res = runner.invoke(app, ["codegen", "reeling", "-t", "fmu", "-o", str(tmp_path), "--name", "reel"])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "reel.fmu").stat().st_size > 1000


def test_codegen_mistakes_are_one_line(tmp_path):
    res = runner.invoke(app, ["codegen", "reeling", "-t", "st", "-w", "16", "-o", str(tmp_path)])
    assert res.exit_code == 2 and "--word-length applies" in res.output
    res = runner.invoke(app, ["codegen", str(tmp_path / "nope.toml"), "-t", "c", "-o", str(tmp_path)])
    assert res.exit_code == 2 and "neither a built-in" in res.output
    res = runner.invoke(app, ["codegen", "reeling", "-t", "c", "-o", str(tmp_path), "--name", "9bad"])
    assert res.exit_code == 1 and "not a valid C/ST identifier" in res.output
    assert not any(tmp_path.iterdir())  # nothing written


def test_codegen_controller_file(tmp_path):
    """A controller file goes through pidplus.runtime.load_controller when it exists; until then
    the command says so in one line (the lead wires the loader at merge)."""
    f = tmp_path / "ctl.toml"
    f.write_text("# placeholder\n")
    res = runner.invoke(app, ["codegen", str(f), "-t", "c", "-o", str(tmp_path / "out")])
    try:
        from pidplus.runtime import load_controller  # noqa: F401
    except ImportError:
        assert res.exit_code == 2 and "load_controller" in res.output
    else:  # the loader exists: a placeholder file is not a controller, one-line error
        assert res.exit_code in (1, 2) and "Traceback" not in res.output
