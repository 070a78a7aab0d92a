"""Codecs against the reference examples, and fuzzing: parsers raise only the driver's errors."""

from __future__ import annotations

import contextlib
import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from seedloc.drivers.base import DeviceReplyError, ProtocolError
from seedloc.drivers.ndi import protocol as p

# Verified CRCs from reference/ndi-combined-api.md §1.3.
CRC_EXAMPLES = {
    "INIT:": 0xE3A5,
    "OKAY": 0xA896,
    "RESET": 0xBE6F,
    "VER:0": 0x65EE,
    "TSTART:": 0x5423,
    "TSTART:80": 0x1B0B,
    "TSTOP:": 0x2C14,
    "PHSR:01": 0xE03E,
    "PHSR:02": 0xE17E,
    "PHSR:00": 0x20FF,
    "PINIT:01": 0x31EA,
    "PENA:01D": 0x6D3B,
    "PENA:02D": 0x9D3B,
    "PHRQ:*********1****": 0xA4C1,
    "TX:0801": 0xC19B,
    "BX:0801": 0x00EC,
    "BX:1801": 0xFCED,
    "COMM:50000": 0x0048,
    "COMM:70001": 0x00F0,
    "GETINFO:Features.Firmware.Version": 0x0492,
    "SET:Param.Tracking.Illuminator Rate=2": 0x237A,
}


@pytest.mark.parametrize(("text", "crc"), CRC_EXAMPLES.items())
def test_crc_examples(text: str, crc: int) -> None:
    assert p.crc16(text.encode()) == crc


def test_crc_check_value_and_self_check() -> None:
    assert p.crc16(b"123456789") == 0xBB3D
    data = b"\xc4\xa5\x2d\x00"
    # CRC-16/ARC of data + its CRC (little-endian) is 0; ndicapi relies on it.
    assert p.crc16(data + struct.pack("<H", p.crc16(data))) == 0


def test_commands_as_captured_from_ndi_software() -> None:
    assert p.encode_command("INIT") == b"INIT:E3A5\r"
    assert p.encode_command("PINIT", "01") == b"PINIT:0131EA\r"
    assert p.encode_command("PENA", "02D") == b"PENA:02D9D3B\r"
    assert p.encode_command("BX", "1803") == b"BX:18033D6C\r"
    assert p.encode_command("SET", "Param.Tracking.Illuminator Rate=2").endswith(b"=2237A\r")
    assert p.encode_command("TSTART", "", crc=False) == b"TSTART \r"
    assert p.encode_command("COMM", p.comm_params(115200)) == b"COMM:500000048\r"


@pytest.mark.parametrize(
    ("raw", "kind", "code"),
    [(b"OKAYA896\r", "OKAY", None), (b"RESETBE6F\r", "RESET", None), (b"ERROR016BC2\r", "ERROR", 1)],
)
def test_generic_replies(raw: bytes, kind: str, code: int | None) -> None:
    g = p.parse_generic(p.unframe_text(raw))
    assert g == p.Generic(kind, code)


def test_error_reply_raises_device_reply_error_with_code() -> None:
    payload = p.unframe_text(b"ERROR0C4E42\r")
    with pytest.raises(DeviceReplyError) as info:
        p.expect_okay("TX", payload)
    assert info.value.code == 0x0C
    p.expect_okay("PENA", p.unframe_text(p.frame_text("WARNING02")))  # a warning is not an error


def test_bad_reply_crc_is_a_protocol_error() -> None:
    with pytest.raises(ProtocolError):
        p.unframe_text(b"OKAYA897\r")
    with pytest.raises(ProtocolError):
        p.unframe_text(b"OKAY\r")


def test_decode_command_forms() -> None:
    assert p.decode_command(b"INIT:E3A5\r") == p.Command("INIT", "", True)
    assert p.decode_command(b"TSTART \r") == p.Command("TSTART", "", False)
    assert p.decode_command(b"INIT\r") == p.Command("INIT", "", False)
    assert p.decode_command(b"bx 0801\r") == p.Command("BX", "0801", False)  # ROSILO sends lower case
    lower = b"PENA:0ad" + f"{p.crc16(b'PENA:0ad'):04X}".encode() + b"\r"  # SKS formats handles as :02x
    assert p.decode_command(lower) == p.Command("PENA", "0ad", True)
    with pytest.raises(p.CommandError) as info:
        p.decode_command(b"INIT:E3A6\r")
    assert info.value.code == p.Err.BAD_CRC


ARTI_TX = "0101+07020+02043-03739+05706-018745-038074-170260+041270000003139C9FA54\n0000"


def test_tx_reference_sample() -> None:
    reply = p.parse_tx(ARTI_TX)
    (tool,) = reply.tools
    assert tool.handle == 1
    assert tool.state is p.ToolState.VALID
    assert tool.q_wxyz == pytest.approx((0.7020, 0.2043, -0.3739, 0.5706))
    assert tool.t_mm == pytest.approx((-187.45, -380.74, -1702.60))
    assert tool.error_mm == pytest.approx(0.4127)
    assert tool.port_status == 0x31
    assert tool.frame == 0x39C9FA54
    assert p.build_tx(reply) == ARTI_TX


def test_tx_missing_disabled_and_empty() -> None:
    text = "0201MISSING0000003100000010\n02DISABLED0000000000000000\n0000"
    reply = p.parse_tx(text)
    assert [t.state for t in reply.tools] == [p.ToolState.MISSING, p.ToolState.DISABLED]
    assert reply.tools[0].frame == 0x10
    assert math.isnan(reply.tools[0].t_mm[0])
    assert p.build_tx(reply) == text
    assert p.parse_tx("000000").tools == ()


def _tool(handle: int, frame: int, state: p.ToolState = p.ToolState.VALID) -> p.ToolTransform:
    if state is not p.ToolState.VALID:
        return p.ToolTransform(handle, state, port_status=0x31, frame=frame)
    return p.ToolTransform(handle, state, (0.5, 0.5, -0.5, 0.5), (1.5, -2.25, -1500.0), 0.125, 0x31, frame)


def test_bx_lengths_and_the_128_byte_trap() -> None:
    # BX:0801 body = 1 + 42 per visible tool + 10 per missing tool + 2; 3 tools = 129 bytes, whose
    # low length byte (0x81) is not UTF-8: ndicapy's ndiCommand fails there, our parser must not.
    three = p.TrackingReply(tuple(_tool(h, 0xFFFFFFFF) for h in (1, 2, 3)), 0)
    raw = p.build_bx(three)
    assert raw[:4] == b"\xc4\xa5\x81\x00"
    assert len(raw) == 129 + 8
    assert p.parse_bx(raw) == three
    missing = p.TrackingReply((_tool(1, 7), _tool(2, 7, p.ToolState.MISSING)), 0)
    assert len(p.build_bx(missing)) == 1 + 42 + 10 + 2 + 8
    assert p.parse_bx(p.build_bx(missing)).tools[1].frame == 7


def test_bx_error_arrives_as_text() -> None:
    with pytest.raises(DeviceReplyError) as info:
        p.parse_bx(b"ERROR0C4E42\r")
    assert info.value.code == 0x0C


def test_bx_bad_crc_and_truncation() -> None:
    raw = bytearray(p.build_bx(p.TrackingReply((_tool(1, 5),), 0)))
    raw[10] ^= 1
    with pytest.raises(ProtocolError):
        p.parse_bx(bytes(raw))
    with pytest.raises(ProtocolError):
        p.parse_bx(p.build_bx(p.TrackingReply((_tool(1, 5),), 0))[:-3])


def test_bx2_round_trip_with_frame_and_timestamp() -> None:
    reply = p.TrackingReply(
        (_tool(1, 123), _tool(2, 123, p.ToolState.MISSING)),
        0,
        timestamp_ns=1_700_000_000_123_456_789,
        frame=123,
    )
    back = p.parse_bx2(p.build_bx2(reply))
    assert back.frame == 123
    assert back.timestamp_ns == reply.timestamp_ns
    assert back.tools[0].q_wxyz == reply.tools[0].q_wxyz
    assert back.tools[0].t_mm == reply.tools[0].t_mm
    assert back.tools[1].state is p.ToolState.MISSING


def test_reply_size_frames_text_and_binary() -> None:
    bx = p.build_bx(p.TrackingReply((_tool(1, 0x0D0D0D0D),), 0))  # frame bytes are CRs
    assert p.reply_size(bx[:5], True) is None
    assert p.reply_size(bx + b"OKAY", True) == len(bx)
    assert p.reply_size(b"OKAYA896\rxx", False) == 9
    assert p.reply_size(b"OKAY", False) is None


def test_phsr_phrq_phinf_ver_apirev_get() -> None:
    assert p.parse_phsr("020103102020") == [(1, 0x031), (2, 0x020)]
    assert p.parse_phsr(p.build_phsr([(0x0A, 0x31)])) == [(0x0A, 0x31)]
    assert p.parse_phrq("0A") == 10
    info = p.parse_phinf("02000000UBC         R6 3CB3480300")
    assert info is not None
    assert info.port_status == 0x00
    assert info.tool_type == "02000000"
    assert p.parse_phinf("UNOCCUPIED") is None
    ver = p.parse_ver(
        "Polaris Vicra Control Firmware\nNDI S/N: P6-00000\nFreeze Tag: Polaris Vicra Rev 007.000\n"
    )
    assert ver.freeze_tag == "Polaris Vicra Rev 007.000"
    assert ver.firmware.startswith("Polaris Vicra")
    assert p.parse_apirev("G.003.001").supports_bx2
    assert not p.parse_apirev("G.001.005").supports_bx2
    assert p.parse_get("Param.Tracking.Track Frequency=2\n") == {"Param.Tracking.Track Frequency": "2"}
    with pytest.raises(DeviceReplyError):
        p.parse_get("ERROR34")


# ----- fuzzing ---------------------------------------------------------------------------------------
DRIVER_ERRORS = (ProtocolError, DeviceReplyError)


@settings(max_examples=150, deadline=None)
@given(st.binary(max_size=300))
def test_binary_parsers_raise_only_driver_errors(raw: bytes) -> None:
    for parse in (p.parse_bx, p.parse_bx2, p.unframe_text, p.unframe_binary):
        with contextlib.suppress(DRIVER_ERRORS):
            parse(raw)
    with contextlib.suppress(ProtocolError):
        p.reply_size(raw, True)


@settings(max_examples=150, deadline=None)
@given(st.text(max_size=200))
def test_text_parsers_raise_only_driver_errors(text: str) -> None:
    for parse in (
        p.parse_tx,
        p.parse_phsr,
        p.parse_phrq,
        p.parse_phinf,
        p.parse_ver,
        p.parse_apirev,
        p.parse_get,
    ):
        with contextlib.suppress(DRIVER_ERRORS):
            parse(text)  # type: ignore[operator]


@settings(max_examples=100, deadline=None)
@given(st.binary(min_size=6, max_size=200), st.integers(0, 199))
def test_corrupted_bx_is_rejected(body_seed: bytes, flip: int) -> None:
    raw = bytearray(p.build_bx(p.TrackingReply((_tool(1, 9), _tool(2, 9)), 0)))
    i = flip % len(raw)
    raw[i] ^= body_seed[0] | 1
    try:
        p.parse_bx(bytes(raw))
    except DRIVER_ERRORS:
        return
    raise AssertionError(f"a corrupted byte {i} went through")


finite = st.floats(-1.0, 1.0, allow_nan=False, width=32)
pos = st.floats(-9999.0, 9999.0, allow_nan=False, width=32)
tool_st = st.builds(
    lambda h, valid, q, t, e, status, frame: (
        p.ToolTransform(h, p.ToolState.VALID, q, t, e, status, frame)
        if valid
        else p.ToolTransform(h, p.ToolState.MISSING, port_status=status, frame=frame)
    ),
    st.integers(1, 0x7F),
    st.booleans(),
    st.tuples(finite, finite, finite, finite),
    st.tuples(pos, pos, pos),
    st.floats(0, 9.0, width=32),
    st.integers(0, 0xFFFF),
    st.integers(0, p.UINT32 - 1),
)


def _same(a: p.ToolTransform, b: p.ToolTransform, q_tol: float, t_tol: float) -> bool:
    if (a.handle, a.state, a.port_status, a.frame) != (b.handle, b.state, b.port_status, b.frame):
        return False
    if a.state is not p.ToolState.VALID:
        return True
    return (
        all(abs(x - y) <= q_tol for x, y in zip(a.q_wxyz, b.q_wxyz, strict=True))
        and all(abs(x - y) <= t_tol for x, y in zip(a.t_mm, b.t_mm, strict=True))
        and abs(a.error_mm - b.error_mm) <= q_tol
    )


@settings(max_examples=100, deadline=None)
@given(st.lists(tool_st, max_size=6), st.integers(0, 0xFFFF))
def test_builders_and_parsers_round_trip(tools: list[p.ToolTransform], system_status: int) -> None:
    reply = p.TrackingReply(tuple(tools), system_status)
    assert p.parse_bx(p.build_bx(reply)) == reply
    back = p.parse_tx(p.build_tx(reply))
    assert back.system_status == system_status
    assert all(_same(a, b, 0.5e-4 + 1e-9, 0.5e-2 + 1e-6) for a, b in zip(tools, back.tools, strict=True))
    b2 = p.parse_bx2(p.build_bx2(p.TrackingReply(tuple(tools), 0, 0, 5)))
    assert [t.handle for t in b2.tools] == [t.handle for t in tools]
    assert [t.state for t in b2.tools] == [t.state for t in tools]


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 255), st.integers(0, 0xFFF)), max_size=20))
def test_phsr_round_trip(rows: list[tuple[int, int]]) -> None:
    assert p.parse_phsr(p.build_phsr(rows)) == rows


@settings(max_examples=100, deadline=None)
@given(
    st.text(alphabet=st.characters(min_codepoint=33, max_codepoint=126), min_size=1, max_size=10),
    st.text(alphabet=st.characters(min_codepoint=32, max_codepoint=126), max_size=40),
)
def test_command_round_trip(word: str, params: str) -> None:
    word = word.replace(":", "").replace(" ", "") or "X"
    cmd = p.decode_command(p.encode_command(word, params))
    assert cmd == p.Command(word.upper(), params, True)
