"""PLCopen TC6 XML v2.01 of the Structured Text target: the function block and its helper functions.

TwinCAT 3, CODESYS and OpenPLC/Beremiz exchange POUs as PLCopen XML (IEC 61131-10 draft, the
``http://www.plcopen.org/xml/tc6_0201`` namespace).  The POUs are those of
:func:`pidplus.codegen._st.generate_st` (the same text, so the same checks apply): each
``FUNCTION``/``FUNCTION_BLOCK`` becomes a ``<pou>`` with its ``<interface>`` (``inputVars``,
``outputVars``, ``localVars``; arrays as ``<array><dimension/>``, initial values as
``simpleValue``/``arrayValue``) and its statements as the ``<ST>`` body.

The declarations are read back from the generator's own fixed layout (one declaration per line,
or the helper functions' one-line ``VAR_INPUT a : T; b : T; END_VAR``), not from arbitrary ST:
anything else raises ``ConfigError`` (a generator bug, never user input).
"""

from __future__ import annotations

import datetime as _dt
import importlib.metadata
import re
import xml.etree.ElementTree as ET

from pidplus.codegen._spec import Spec
from pidplus.errors import ConfigError

__all__ = ["generate_plcopen", "NS"]

NS = "http://www.plcopen.org/xml/tc6_0201"
XHTML = "http://www.w3.org/1999/xhtml"
_SECTIONS = {"VAR_INPUT": "inputVars", "VAR_OUTPUT": "outputVars", "VAR": "localVars"}
_ELEMENTARY = ("LREAL", "REAL", "BOOL", "INT", "DINT")
_DECL = re.compile(r"^(?P<names>\w+(?:\s*,\s*\w+)*)\s*:\s*"
                   r"(?P<type>ARRAY\[0\.\.(?P<hi>\d+)\] OF (?P<base>\w+)|\w+)"
                   r"(?:\s*:=\s*(?P<init>\[[^\]]*\]|[^;]+?))?\s*;\s*(?:\(\*(?P<doc>.*)\*\))?\s*$")


def _q(tag: str) -> str:
    return f"{{{NS}}}{tag}"


def _sub(parent: ET.Element, tag: str, **attrib: str) -> ET.Element:
    return ET.SubElement(parent, _q(tag), attrib)


def _text(parent: ET.Element, tag: str, text: str) -> None:
    """``<tag><xhtml>text</xhtml></tag>`` (PLCopen ``formattedText``)."""
    el = _sub(parent, tag)
    x = ET.SubElement(el, f"{{{XHTML}}}xhtml")
    x.text = text


def _type(parent: ET.Element, m: re.Match[str]) -> None:
    t = _sub(parent, "type")
    if m["hi"] is not None:
        arr = _sub(t, "array")
        _sub(arr, "dimension", lower="0", upper=m["hi"])
        base = _sub(arr, "baseType")
        _elementary(base, m["base"])
    else:
        _elementary(t, m["type"])


def _elementary(parent: ET.Element, name: str) -> None:
    if name not in _ELEMENTARY:
        raise ConfigError(f"PLCopen export: unexpected type {name!r} in the generated ST")
    _sub(parent, name)


def _declare(vl: ET.Element, line: str) -> None:
    m = _DECL.match(line.strip())
    if m is None:
        raise ConfigError(f"PLCopen export: cannot read the declaration {line.strip()!r}")
    for name in re.split(r"\s*,\s*", m["names"]):
        var = _sub(vl, "variable", name=name)
        _type(var, m)
        init = m["init"]
        if init is not None:
            iv = _sub(var, "initialValue")
            if init.startswith("["):
                av = _sub(iv, "arrayValue")
                for item in init[1:-1].split(","):
                    _sub(_sub(av, "value"), "simpleValue", value=item.strip())
            else:
                _sub(iv, "simpleValue", value=init.strip())
        if m["doc"]:
            _text(var, "documentation", m["doc"].strip())


def _pous(text: str) -> list[dict[str, object]]:
    """Split the generated ST into POUs: name, type, return type, declarations, body lines."""
    pous: list[dict[str, object]] = []
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        ln = lines[i]
        m = re.match(r"^(FUNCTION_BLOCK|FUNCTION) (\w+)(?: : (\w+))?\s*$", ln)
        if m is None:
            i += 1
            continue
        kind, name, ret = m.group(1), m.group(2), m.group(3)
        end = "END_FUNCTION_BLOCK" if kind == "FUNCTION_BLOCK" else "END_FUNCTION"
        decls: list[tuple[str, list[str]]] = []
        body: list[str] = []
        i += 1
        while i < len(lines) and lines[i].strip() != end:
            s = lines[i].strip()
            head = s.split(" ", 1)[0]
            if not body and head in _SECTIONS:
                if s.endswith("END_VAR"):  # one-line section: VAR_INPUT a : T; b : T; END_VAR
                    inner = s[len(head):-len("END_VAR")].strip()
                    decls.append((head, [p.strip() + ";" for p in inner.split(";") if p.strip()]))
                else:
                    items: list[str] = []
                    i += 1
                    while lines[i].strip() != "END_VAR":
                        if lines[i].strip():
                            items.append(lines[i])
                        i += 1
                    decls.append((head, items))
            elif body or s:
                body.append(lines[i])
            i += 1
        if i >= len(lines):
            raise ConfigError(f"PLCopen export: {name} has no {end}")
        while body and not body[-1].strip():
            body.pop()
        pous.append({"kind": kind, "name": name, "ret": ret, "decls": decls, "body": body})
        i += 1
    return pous


def generate_plcopen(sp: Spec, real: str = "double", *, when: _dt.datetime | None = None) -> dict[str, str]:
    """``{"<name>.xml": text}``: a PLCopen TC6 XML v2.01 project holding the ST target's POUs.

    Parameters
    ----------
    sp : Spec
        The controller as numbers (:func:`pidplus.codegen._spec.spec_of`).
    real : {"double", "float"}
        ``LREAL`` or ``REAL`` (as the ST target).
    when : datetime, optional
        The file header's ``creationDateTime`` (default: now, UTC).
    """
    from pidplus.codegen._st import generate_st

    try:  # the installed distribution's version (the package root is above this layer)
        version = importlib.metadata.version("pidplus")
    except importlib.metadata.PackageNotFoundError:  # pragma: no cover - a source tree without install
        version = "unknown"

    st = generate_st(sp, real)[f"{sp.name}.st"]
    ET.register_namespace("", NS)
    ET.register_namespace("xhtml", XHTML)
    stamp = (when or _dt.datetime.now(_dt.UTC)).replace(microsecond=0).isoformat()
    proj = ET.Element(_q("project"))
    _sub(proj, "fileHeader", companyName="pidplus", productName="pidplus.codegen",
         productVersion=version, creationDateTime=stamp,
         contentDescription=f"SDP-PID+ controller {sp.name} (docs/codegen.md)")
    ch = _sub(proj, "contentHeader", name=sp.name, modificationDateTime=stamp)
    ci = _sub(ch, "coordinateInfo")
    for lang in ("fbd", "ld", "sfc"):
        _sub(_sub(ci, lang), "scaling", x="1", y="1")
    types = _sub(proj, "types")
    _sub(types, "dataTypes")
    pous = _sub(types, "pous")
    for p in _pous(st):
        pou = _sub(pous, "pou", name=str(p["name"]),
                   pouType="functionBlock" if p["kind"] == "FUNCTION_BLOCK" else "function")
        itf = _sub(pou, "interface")
        if p["ret"]:
            _elementary(_sub(itf, "returnType"), str(p["ret"]))
        for head, items in p["decls"]:  # type: ignore[attr-defined]
            vl = _sub(itf, _SECTIONS[head])
            for line in items:
                _declare(vl, line)
        body = _sub(pou, "body")
        _text(body, "ST", "\n".join(p["body"]) + "\n")  # type: ignore[arg-type]
    _sub(_sub(proj, "instances"), "configurations")
    ET.indent(proj, space="  ")
    text = '<?xml version="1.0" encoding="utf-8"?>\n' + ET.tostring(proj, encoding="unicode") + "\n"
    return {f"{sp.name}.xml": text}
