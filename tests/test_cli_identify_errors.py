"""``pidplus identify`` on the everyday data and option mistakes of issue 8 ("Why", last bullet).

Each case: one line on stderr naming the file/column/row/option and the fix, exit code 2 for a
usage mistake and 1 for data that cannot be identified, no traceback, and nothing written.
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from signals import random_levels
from typer.testing import CliRunner

from pidplus.cli import app


def _good(tmp_path, T=400, seed=0):
    rng = np.random.default_rng(seed)
    u = random_levels(T, 0.0, 1.0, (5, 20), rng)
    y = np.zeros(T)
    for k in range(2, T):
        y[k] = 0.8 * y[k - 1] + 0.5 * u[k - 2]
    y += 0.01 * rng.standard_normal(T)
    path = tmp_path / "d.csv"
    pd.DataFrame({"u": u, "y": y}).to_csv(path, index=False)
    return path


def _run(tmp_path, args, json_out=False):
    out = tmp_path / "out" / "m.toml"
    argv = ["identify", *args, "--out", str(out)] + (["--json"] if json_out else [])
    res = CliRunner().invoke(app, argv)
    written = list((tmp_path / "out").glob("*")) if (tmp_path / "out").exists() else []
    return res, written


def _assert_error(res, written, code, *fragments):
    assert res.exit_code == code, (res.exit_code, res.stdout, res.stderr)
    err = res.stderr.strip()
    assert len(err.splitlines()) == 1, err  # one line, no traceback
    assert err.startswith("error: ")
    for f in fragments:
        assert f in err, (f, err)
    assert "Traceback" not in res.stdout + res.stderr
    assert written == []  # nothing half-written


def _csv(tmp_path, text, name="bad.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_empty_file(tmp_path):
    p = _csv(tmp_path, "")
    _assert_error(*_run(tmp_path, [str(p), "--u", "u", "--y", "y", "--search", "n=1"]), 1, "bad.csv is empty")


def test_header_only(tmp_path):
    p = _csv(tmp_path, "u,y\n")
    _assert_error(
        *_run(tmp_path, [str(p), "--u", "u", "--y", "y", "--search", "n=1"]), 1, "header but no data rows"
    )


def test_text_cell_names_column_and_line(tmp_path):
    rows = "\n".join(f"{i % 7},{i % 5}" for i in range(50))
    p = _csv(tmp_path, "u,y\n" + rows.replace("3,3", "3,abc", 1) + "\n")
    _assert_error(
        *_run(tmp_path, [str(p), "--u", "u", "--y", "y", "--search", "n=1"]),
        1,
        "column 'y' line 5",
        "'abc' is not a finite number",
    )


def test_blank_cells_name_the_first_line(tmp_path):
    lines = [f"{i % 7},{i % 5}" for i in range(50)]
    lines[10] = "4,"
    p = _csv(tmp_path, "u,y\n" + "\n".join(lines) + "\n")
    _assert_error(
        *_run(tmp_path, [str(p), "--u", "u", "--y", "y", "--search", "n=1"]),
        1,
        "column 'y'",
        "blank cell(s), the first on line 12",
        "--rows",
    )


@pytest.mark.parametrize("bad", ["nan", ""])
def test_the_first_bad_row_is_reported_whichever_column(tmp_path, bad):
    # y bad on line 53, u bad on line 54: the error names line 53 (the row the file shows first)
    lines = [f"{i % 7},{i % 5}" for i in range(80)]
    lines[51] = f"1,{bad}"
    lines[52] = f"{bad},2"
    p = _csv(tmp_path, "u,y\n" + "\n".join(lines) + "\n")
    line = "line 53" if bad else "the first on line 53"
    _assert_error(*_run(tmp_path, [str(p), "--u", "u", "--y", "y", "--search", "n=1"]), 1, "column 'y'", line)


def test_one_row(tmp_path):
    p = _csv(tmp_path, "u,y\n1,2\n")
    _assert_error(
        *_run(tmp_path, [str(p), "--u", "u", "--y", "y", "--search", "n=1"]), 1, "only 1 row(s) selected"
    )


def test_same_column_for_u_and_y(tmp_path):
    p = _good(tmp_path)
    _assert_error(
        *_run(tmp_path, [str(p), "--u", "u", "--y", "u", "--search", "n=1"]),
        2,
        "--u and --y are the same column 'u'",
    )


def test_rows_outside_the_file(tmp_path):
    p = _good(tmp_path)
    _assert_error(
        *_run(tmp_path, [str(p), "--u", "u", "--y", "y", "--search", "n=1", "--rows", "5000:6000"]),
        2,
        "--rows '5000:6000' selects no rows",
        "has 400 data rows",
    )


def test_bad_row_syntax(tmp_path):
    p = _good(tmp_path)
    _assert_error(
        *_run(tmp_path, [str(p), "--u", "u", "--y", "y", "--search", "n=1", "--rows", "1-100"]),
        2,
        "start:stop",
    )


def test_delay_zero_in_a_search_range(tmp_path):
    p = _good(tmp_path)
    _assert_error(
        *_run(tmp_path, [str(p), "--u", "u", "--y", "y", "--search", "n=1:2,delay=0:3"]),
        2,
        "includes delay 0",
        "delay=1:3",
    )


def test_bad_state_spec(tmp_path):
    p = _good(tmp_path)
    _assert_error(
        *_run(tmp_path, [str(p), "--u", "u", "--y", "y", "--sdp", "a1=y[k-1,b2=const"]),
        2,
        "--sdp a1=",
        "write e.g. a1=y[k-1]",
    )
    _assert_error(*_run(tmp_path, [str(p), "--u", "u", "--y", "y", "--sdp", "a1=y[k],b2=const"]), 2, "lag 0")


def test_bad_form_name(tmp_path):
    p = _good(tmp_path)
    _assert_error(
        *_run(
            tmp_path,
            [str(p), "--u", "u", "--y", "y", "--sdp", "a1=y[k-1],b2=const", "--form", "a1=quadratic"],
        ),
        2,
        "--form a1=quadratic: unknown form",
        "poly2",
    )
    _assert_error(
        *_run(
            tmp_path, [str(p), "--u", "u", "--y", "y", "--sdp", "a1=y[k-1],b2=const", "--form", "b2=poly2"]
        ),
        2,
        "--sdp gives b2=const",
    )


def test_unknown_column_file_and_criterion(tmp_path):
    p = _good(tmp_path)
    _assert_error(
        *_run(tmp_path, [str(p), "--u", "q", "--y", "y", "--search", "n=1"]),
        2,
        "has no column 'q'",
        "'u', 'y'",
    )
    _assert_error(
        *_run(tmp_path, [str(tmp_path / "nope.csv"), "--u", "u", "--y", "y", "--search", "n=1"]),
        2,
        "no such file",
    )
    _assert_error(
        *_run(tmp_path, [str(p), "--u", "u", "--y", "y", "--search", "n=1", "--criterion", "foo"]),
        2,
        "--criterion 'foo'",
    )
    _assert_error(*_run(tmp_path, [str(p), "--u", "u", "--y", "y"]), 2, "--search", "--sdp")


def test_constant_input_is_a_data_error(tmp_path):
    p = tmp_path / "c.csv"
    pd.DataFrame({"u": np.ones(300), "y": np.arange(300.0)}).to_csv(p, index=False)
    _assert_error(*_run(tmp_path, [str(p), "--u", "u", "--y", "y", "--search", "n=1"]), 1, "u is constant")


def test_json_errors_go_to_stderr(tmp_path):
    p = _csv(tmp_path, "")
    res, written = _run(tmp_path, [str(p), "--u", "u", "--y", "y", "--search", "n=1"], json_out=True)
    assert res.exit_code == 1 and res.stdout == "" and written == []
    msg = json.loads(res.stderr)
    assert msg["exit_code"] == 1 and msg["kind"] == "DataError" and "empty" in msg["error"]


def test_output_independent_of_the_input_writes_nothing(tmp_path):
    """R_T^2 ~ 0 for every candidate: "no candidate explains the data", exit 1, no model file."""
    rng = np.random.default_rng(3)
    T = 600
    u = random_levels(T, 0.0, 1.0, (5, 20), rng)
    e = rng.standard_normal(T)
    y = np.zeros(T)
    for k in range(1, T):
        y[k] = 0.5 * y[k - 1] + e[k]  # coloured noise, no input
    p = tmp_path / "n.csv"
    pd.DataFrame({"u": u, "y": y}).to_csv(p, index=False)
    res, written = _run(tmp_path, [str(p), "--u", "u", "--y", "y", "--search", "n=1:2,m=1:2,delay=1:3"])
    assert res.exit_code == 1, res.stderr
    err = res.stderr.strip().splitlines()[-1]
    assert "no candidate explains the data" in err or "no acceptable structure" in err
    assert written == []


@pytest.mark.parametrize("bad", ["1e400", "inf", "nan"])
def test_non_finite_cells(tmp_path, bad):
    lines = [f"{i % 7},{i % 5}" for i in range(50)]
    lines[3] = f"{bad},1"
    p = _csv(tmp_path, "u,y\n" + "\n".join(lines) + "\n")
    _assert_error(
        *_run(tmp_path, [str(p), "--u", "u", "--y", "y", "--search", "n=1"]), 1, "column 'u' line 5"
    )


def test_no_acceptable_candidate_exits_1_with_what_to_try(tmp_path):
    """A large DC level and --offset off: every candidate is an integrator; exit 1, the reasons
    counted, the hint to use the offset, nothing written (the README case of issue 8)."""
    rng = np.random.default_rng(2)
    T = 1500
    u = np.repeat(rng.choice([0.0, 1.0], T // 30 + 1), 30)[:T]
    y = np.zeros(T)
    for k in range(1, T):
        y[k] = 0.9 * y[k - 1] + 0.2 * u[k - 1]
    y += 1000.0 + 0.05 * rng.standard_normal(T)
    p = tmp_path / "dc.csv"
    pd.DataFrame({"u": u, "y": y}).to_csv(p, index=False)
    res, written = _run(tmp_path, [str(p), "--u", "u", "--y", "y", "--search", "n=1:2,m=1:2,delay=1:2",
                                   "--offset", "off"])
    _assert_error(res, written, 1, "no acceptable structure among 8 candidates",
                  "pole at z = 1 (integrator) in", "try --offset on")


def test_search_table_labels_remarks_of_accepted_fits(monkeypatch):
    # an accepted fit may carry a remark (roots reflected on the way): the column must not call it
    # the reason the fit is not ok
    import io

    import pandas as pd
    from rich.console import Console

    from pidplus.cli import identify

    out = io.StringIO()
    monkeypatch.setattr(identify, "console", Console(file=out, width=80))
    row = dict(n=1, m=1, delay=1, yic=-9.0, rt2=0.99, aic=-10.0, bic=-9.0, sim=0.1, cv=0.1)
    table = pd.DataFrame([{**row, "ok": True, "message": "roots reflected in 2 iteration(s)"},
                          {**row, "n": 2, "ok": False, "message": "unstable"}])
    identify._print_table(table, "cv")
    header = out.getvalue().splitlines()[1]
    assert "remarks (why not ok, when ok is False)" in header
    assert header.rstrip().endswith("remarks (why not ok, when ok is False)")
