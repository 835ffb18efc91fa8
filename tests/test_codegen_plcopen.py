"""PLCopen TC6 XML v2.01 of the Structured Text target (issue 21 item 4): valid against the official
schema, and carrying every POU, declaration and statement of the ST text."""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest

from pidplus.codegen import generate
from pidplus.sim.plants import bitumen_tank, reeling_machine

lxml_etree = pytest.importorskip("lxml.etree", reason="lxml (test extra) validates the PLCopen XML")

XSD = Path(os.environ.get("PIDPLUS_TC6_XSD", Path(__file__).parent / "plcopen" / "tc6_xml_v201.xsd"))
NS = {"p": "http://www.plcopen.org/xml/tc6_0201", "x": "http://www.w3.org/1999/xhtml"}
DEMOS = {"reeling": reeling_machine, "bitumen": bitumen_tank}
CASES = [(d, r) for d in DEMOS for r in ("double", "float")]


def _files(tmp_path, demo, real):
    ctrl = DEMOS[demo]().controller()
    xml = generate(ctrl, "plcopen", tmp_path / "x", name=demo, real=real)[0]
    st = generate(ctrl, "st", tmp_path / "s", name=demo, real=real)[0]
    return xml, st.read_text()


@pytest.mark.skipif(not XSD.exists(), reason=f"the PLCopen schema is not at {XSD} (tests/plcopen/README.md)")
@pytest.mark.parametrize(("demo", "real"), CASES)
def test_plcopen_xml_validates_against_the_tc6_schema(demo, real, tmp_path):
    schema = lxml_etree.XMLSchema(lxml_etree.parse(str(XSD)))
    xml, _ = _files(tmp_path, demo, real)
    doc = lxml_etree.parse(str(xml))
    assert schema.validate(doc), str(schema.error_log)
    # a broken document is refused (the validation is not vacuous)
    pou = doc.find(".//p:pou", NS)
    del pou.attrib["pouType"]
    assert not schema.validate(doc)


@pytest.mark.parametrize(("demo", "real"), CASES)
def test_plcopen_xml_carries_the_st_text(demo, real, tmp_path):
    xml, st = _files(tmp_path, demo, real)
    doc = lxml_etree.parse(str(xml))
    pous = doc.findall(".//p:pou", NS)
    names = re.findall(r"^(?:FUNCTION_BLOCK|FUNCTION) (\w+)", st, flags=re.M)
    assert [p.get("name") for p in pous] == names
    T = "LREAL" if real == "double" else "REAL"
    fb = pous[-1]
    assert fb.get("pouType") == "functionBlock"
    decl = {v.get("name"): v for v in fb.iterfind(".//p:variable", NS)}
    # every name declared in the ST block (one declaration per line) is there with its type
    block = st[st.index(f"FUNCTION_BLOCK {demo}"):]
    head = block[:block.index("END_VAR\n\n") if "END_VAR\n\n" in block else len(block)]
    for line in head.splitlines():
        m = re.match(r"^\s+(\w+(?:, \w+)*) : (ARRAY\[0\.\.(\d+)\] OF )?(\w+)", line)
        if not m:
            continue
        for name in m.group(1).split(", "):
            v = decl.pop(name)
            if m.group(2):
                assert v.find(".//p:dimension", NS).get("upper") == m.group(3)
            assert v.find(f".//p:{m.group(4)}", NS) is not None, name
    assert not decl  # nothing invented
    assert fb.find("p:interface/p:inputVars/p:variable[@name='y']", NS).find(f".//p:{T}", NS) is not None
    # the statements are the ST body, verbatim
    body = fb.find("p:body/p:ST/x:xhtml", NS).text
    assert body.strip().splitlines()[0].startswith("(* ---- reset")
    assert body.strip() in st and "END_FUNCTION_BLOCK" not in body
