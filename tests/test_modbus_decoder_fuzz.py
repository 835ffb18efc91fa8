"""The hand-built Modbus TCP reply decoder of ModbusBackend fuzzed against pymodbus (issue #20).

The runtime keeps its own framing for speed (bench/README.md, Runtime); these properties check its
decoder (:func:`pidplus.runtime._io.parse_reply` + :func:`decode_values`, exactly what
``ModbusBackend._exchange``/``read`` run) against pymodbus's encoder and decoder (FramerSocket +
DecodePDU), the independent route: every valid reply pymodbus builds decodes to pymodbus's
values; every truncated or extended one, and every random frame, is either refused with
NoAnswer (nothing else is raised) or is a reply pymodbus decodes to the same values.
"""

from __future__ import annotations

import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pidplus.runtime._io import NoAnswer, decode_values, parse_reply

pytest.importorskip("pymodbus")
from pymodbus.framer import FramerSocket
from pymodbus.pdu import DecodePDU
from pymodbus.pdu.bit_message import ReadCoilsResponse, ReadDiscreteInputsResponse
from pymodbus.pdu.register_message import (
    ReadHoldingRegistersResponse,
    ReadInputRegistersResponse,
    WriteMultipleRegistersResponse,
)

RESP = {
    1: ReadCoilsResponse,
    2: ReadDiscreteInputsResponse,
    3: ReadHoldingRegistersResponse,
    4: ReadInputRegistersResponse,
}


def framer() -> FramerSocket:
    return FramerSocket(DecodePDU(False))  # False: the client side (decodes responses)


def request(fc: int, address: int, count: int) -> bytes:
    return struct.pack(">BHH", fc, address, count)


def decoders(fc: int, count: int) -> list:
    """One uint16 decoder per register (or one per bit) of the response."""
    if fc <= 2:
        return [(f"b{i}", i, None, False, 1.0, 0.0, False) for i in range(count)]
    return [(f"r{i}", i, ">H", False, 1.0, 0.0, False) for i in range(count)]


def pymodbus_values(frame: bytes, fc: int, count: int) -> dict[str, float] | None:
    """pymodbus's reading of ``frame``: the values, or None when it refuses or finds no frame."""
    try:
        used, pdu = framer().handleFrame(frame, 0, 0)
    except Exception:  # ModbusIOException and whatever else pymodbus raises on garbage
        return None
    if pdu is None or used != len(frame) or pdu.function_code != fc:
        return None
    if fc <= 2:
        return {f"b{i}": float(b) for i, b in enumerate(pdu.bits[:count])}
    return {f"r{i}": float(r) for i, r in enumerate(pdu.registers[:count])}


reads = st.integers(1, 4).flatmap(
    lambda fc: st.tuples(
        st.just(fc),
        st.integers(1, 65535),  # transaction id
        st.integers(0, 255),  # device id
        st.integers(1, 125 if fc >= 3 else 2000).flatmap(
            lambda n: st.lists(st.integers(0, 65535 if fc >= 3 else 1), min_size=n, max_size=n)
        ),
    )
)


def build(fc: int, tid: int, unit: int, values: list[int]) -> bytes:
    if fc <= 2:
        pdu = RESP[fc](bits=[bool(v) for v in values], dev_id=unit, transaction_id=tid)
    else:
        pdu = RESP[fc](registers=values, dev_id=unit, transaction_id=tid)
    return framer().buildFrame(pdu)


@settings(max_examples=100, deadline=None)
@given(reads)
def test_valid_replies_decode_as_pymodbus_decodes_them(case):
    fc, tid, unit, values = case
    frame = build(fc, tid, unit, values)
    req = request(fc, 0, len(values))
    ours = decode_values(parse_reply(frame, tid, unit, req), decoders(fc, len(values)), {})
    assert (
        ours
        == pymodbus_values(frame, fc, len(values))
        == {f"{'b' if fc <= 2 else 'r'}{i}": float(v) for i, v in enumerate(values)}
    )


@settings(max_examples=100, deadline=None)
@given(reads, st.data())
def test_truncated_extended_or_foreign_replies_are_no_answer(case, data):
    fc, tid, unit, values = case
    frame = build(fc, tid, unit, values)
    req = request(fc, 0, len(values))
    cut = data.draw(st.integers(0, len(frame) - 1))
    extra = data.draw(st.binary(min_size=1, max_size=8))
    other = data.draw(st.integers(1, 65535).filter(lambda t: t != tid))
    more = data.draw(st.integers(1, 8)) * (8 if fc <= 2 else 1)  # one more byte of bits or registers
    fewer = request(fc, 0, len(values) + more)  # the reply is short for it
    for bad, rq, t in (
        (frame[:cut], req, tid),
        (frame + extra, req, tid),
        (frame, req, other),
        (frame, fewer, tid),
    ):
        with pytest.raises(NoAnswer):
            parse_reply(bad, t, unit, rq)


@settings(max_examples=500, deadline=None)
@given(
    st.integers(1, 4),
    st.integers(1, 40),
    st.one_of(
        st.binary(min_size=0, max_size=100),  # anything
        st.tuples(st.integers(0, 300), st.binary(max_size=90)).map(  # a plausible header, random PDU
            lambda a: struct.pack(">HHHB", 1, 0, a[0], 1) + a[1]
        ),
    ),
)
def test_random_frames_are_refused_or_read_exactly_as_pymodbus_reads_them(fc, count, frame):
    req = request(fc, 0, count)
    try:
        body = parse_reply(frame, 1, 1, req)
    except NoAnswer:
        return  # refused: the loop's "no answer" (nothing else may escape)
    ours = decode_values(body, decoders(fc, count), {})
    assert ours == pymodbus_values(frame, fc, count)


def test_issue_20_malformed_reply_and_write_echo():
    req = request(3, 0, 2)
    with pytest.raises(NoAnswer, match="malformed") as err:
        parse_reply(bytes.fromhex("00 01 00 00 00 02 01 03"), 1, 1, req)
    assert err.value.in_sync  # a complete frame: the connection can carry the next request
    with pytest.raises(NoAnswer) as err:
        parse_reply(bytes.fromhex("00 01 00 00 01 00 01 03"), 1, 1, req)  # length 256: oversized
    assert not err.value.in_sync
    w = request(16, 2, 3)
    resp = WriteMultipleRegistersResponse(address=2, count=3, dev_id=1, transaction_id=9)
    frame = framer().buildFrame(resp)
    assert parse_reply(frame, 9, 1, w + b"\x06" + bytes(6)) == frame[7:]
    with pytest.raises(NoAnswer, match="echo"):
        parse_reply(frame, 9, 1, request(16, 2, 4) + b"\x08" + bytes(8))
