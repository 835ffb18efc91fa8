"""Generated IEC 61131-3 Structured Text parses with blark for every supported case.

blark (a lark grammar of IEC 61131-3 / TwinCAT ST) parses each function block; the kinds the ST
generator does not write (per-sample Riccati, pole placement, the Sylvester controllability test)
are refused with a message naming the C target.
"""

from __future__ import annotations

import pytest
from test_codegen_cases import all_cases, demo_cases

from pidplus.codegen import generate
from pidplus.codegen._spec import spec_of
from pidplus.codegen._st import generate_st
from pidplus.errors import ConfigError

blark_parse = pytest.importorskip("blark.parse", reason="blark (PyPI) is needed to parse the ST")

CASES = all_cases() + demo_cases()


def _supported(case) -> bool:
    p = case.ctrl.schedule
    m = p.nb - case.ctrl.model.delay + 1
    return p.kind not in ("riccati", "place") and not (p.check_each and m >= 2)


def _parse_ok(text: str) -> None:
    result = blark_parse.parse_source_code(text)
    items = list(result.items) if hasattr(result, "items") else [result]
    assert items
    errors = [getattr(it, "exception", None) for it in items if getattr(it, "exception", None)]
    assert not errors, errors[0]


def _representatives() -> list:
    """One case per distinct shape of the generated block (gain kind, form, law, per-sample
    check, expression functions) plus both demonstrators: blark's Earley parser takes ~5-15 s
    per block on this machine, so every random case would cost minutes for no new coverage (the
    other cases differ only in sizes and constants; they are all generated in the test below)."""
    seen, out = set(), []
    for c in CASES:
        p = c.ctrl.schedule
        key = (p.kind, c.ctrl.form, c.ctrl.law, p.check_each, c.name.startswith("functions"),
               c.ctrl.structure)
        if _supported(c) and (key not in seen or c.name == "reeling"):
            seen.add(key)
            out.append(c)
    return out


REPS = _representatives()


@pytest.mark.slow  # blark's parser, 5-20 s a case
@pytest.mark.parametrize("case", REPS, ids=lambda c: c.name)
def test_st_parses_with_blark(case):
    real = "float" if case.name == "reeling" else "double"
    text = generate_st(spec_of(case.ctrl, "PIDPLUS_FB"), real)["PIDPLUS_FB.st"]
    assert "FUNCTION_BLOCK PIDPLUS_FB" in text and ("LREAL" in text) == (real == "double")
    _parse_ok(text)


def test_every_supported_case_generates():
    for case in CASES:
        if _supported(case):
            text = generate_st(spec_of(case.ctrl, "FB"), "double")["FB.st"]
            assert text.count("END_FUNCTION_BLOCK") == 1 and "GUARD AND MANUAL" in text


def test_unsupported_kinds_are_refused_with_the_c_target_named(tmp_path):
    refused = [c for c in CASES if not _supported(c)]
    assert {c.ctrl.schedule.kind for c in refused} >= {"riccati", "place"}
    for case in refused:
        with pytest.raises(ConfigError, match="--target c"):
            generate(case.ctrl, "st", tmp_path / case.name)
        assert not (tmp_path / case.name).exists()  # nothing half-written


@pytest.mark.slow  # ~20 s
def test_blark_rejects_broken_st():
    """The parse check can fail: a truncated block does not parse."""
    text = generate_st(spec_of(demo_cases()[0].ctrl, "FB"), "double")["FB.st"]
    with pytest.raises(Exception):  # noqa: B017 - blark raises lark's exception types
        _parse_ok(text.replace("END_FUNCTION_BLOCK", ""))
