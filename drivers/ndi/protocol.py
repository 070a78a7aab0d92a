"""NDI Combined API (CAPI) codecs: command encoding, reply framing, and the tracking reply layouts.

Pure functions and small value types; no I/O, no clock. The driver (`tracker.py`) and the emulator
(`emulator.py`) both use this module, so every layout is written once and tested both ways.

Wire facts (docs/ndi.md, reference/ndi-combined-api.md):

- A command is `WORD:params` + CRC (4 upper-case hex) + CR, or `WORD params` + CR without a CRC, or a
  bare `WORD` + CR. Parameters are fixed-width fields concatenated without delimiters.
- Every text reply is payload + CRC + CR; the payload may contain LF. Binary replies (BX, BX2) start
  with `C4 A5`, a uint16 body length and a header CRC, then the body and a body CRC (little-endian).
- CRC-16/ARC (poly 0x8005 reflected, init 0, no final XOR) everywhere.
- Frame numbers are uint32 and wrap; positions are mm in the tracker frame; quaternions are
  scalar-first (q0 qx qy qz) and rotate marker -> tracker.

Every parser raises only `ProtocolError` (malformed bytes) or, for an `ERRORxx` reply where a result
was expected, `DeviceReplyError` (the device refused the command).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from enum import IntEnum

from seedloc.drivers.base import DeviceReplyError, ProtocolError

CR = b"\r"
LF = b"\n"
BINARY_START = b"\xc4\xa5"  # 0xA5C4 little-endian
BINARY_HEADER_LEN = 6
UINT32 = 1 << 32


# ----- CRC ---------------------------------------------------------------------------------------------
def _crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
        table.append(crc)
    return tuple(table)


_CRC_TABLE = _crc_table()


def crc16(data: bytes) -> int:
    """CRC-16/ARC of `data` (the NDI command and reply CRC); crc16(b"123456789") == 0xBB3D."""
    crc = 0
    table = _CRC_TABLE
    for b in data:
        crc = (crc >> 8) ^ table[(crc ^ b) & 0xFF]
    return crc


# ----- errors ------------------------------------------------------------------------------------------
ERROR_TEXT = {
    0x01: "invalid command",
    0x02: "command too long",
    0x03: "command too short",
    0x04: "invalid CRC calculated for command",
    0x05: "time-out on command execution",
    0x06: "unable to set up new communication parameters",
    0x07: "incorrect number of command parameters",
    0x08: "invalid port handle selected",
    0x09: "invalid tracking priority selected (must be S, D or B)",
    0x0C: "command is invalid while in the current mode",
    0x0D: "no tool assigned to the selected port handle",
    0x0E: "selected port handle not initialised",
    0x0F: "selected port handle not enabled",
    0x10: "system not initialised",
    0x11: "unable to stop tracking",
    0x12: "unable to start tracking",
    0x13: "unable to initialise Tool-in-Port",
    0x23: "command parameter out of range",
    0x28: "too many tools",
    0x2B: "port handle not allocated",
    0x2C: "port handle unoccupied",
    0x2D: "all port handles allocated",
    0x34: "user parameter does not exist",
    0x35: "invalid value type",
    0x36: "value out of range",
    0x39: "permission denied",
    0x40: "invalid tool definition",
    0x41: "tool characteristics not supported",
    0x42: "device not present",
}


class Err(IntEnum):
    """Device error codes the emulator sends (the driver accepts any code)."""

    INVALID_COMMAND = 0x01
    TOO_LONG = 0x02
    TOO_SHORT = 0x03
    BAD_CRC = 0x04
    BAD_COMM = 0x06
    BAD_PARAMS = 0x07
    BAD_HANDLE = 0x08
    BAD_PRIORITY = 0x09
    BAD_MODE = 0x0C
    NO_TOOL = 0x0D
    NOT_INITIALISED = 0x0E
    NOT_ENABLED = 0x0F
    SYSTEM_NOT_INITIALISED = 0x10
    OUT_OF_RANGE = 0x23
    NOT_ALLOCATED = 0x2B
    ALL_ALLOCATED = 0x2D
    NO_PARAMETER = 0x34
    BAD_VALUE = 0x36
    BAD_TOOL_DEFINITION = 0x40


def reply_error(word: str, code: int) -> DeviceReplyError:
    text = ERROR_TEXT.get(code, "unknown error")
    return DeviceReplyError(f"NDI {word} refused: {text}", code)


# ----- commands ----------------------------------------------------------------------------------------
def encode_command(word: str, params: str = "", *, crc: bool = True) -> bytes:
    """Bytes for one command: `WORD:params` + CRC + CR, or `WORD params` + CR when crc is False."""
    if crc:
        body = f"{word}:{params}".encode("ascii")
        return body + f"{crc16(body):04X}".encode("ascii") + CR
    return f"{word} {params}".encode("ascii") + CR


@dataclass(frozen=True)
class Command:
    """A decoded command as the device sees it (word upper-cased; params as sent)."""

    word: str
    params: str
    had_crc: bool


class CommandError(Exception):
    """A command the device cannot accept at all; `code` is the ERRORxx it answers with."""

    def __init__(self, code: int) -> None:
        super().__init__(ERROR_TEXT.get(code, "error"))
        self.code = code


def decode_command(raw: bytes) -> Command:
    """Decode one command line (with or without its CR). Raises CommandError (bad CRC, not ASCII, empty).

    Accepts the three forms real clients send: `WORD:params` + CRC, `WORD params` and a bare `WORD`.
    Command words and hex are case-insensitive; the CRC is computed over the bytes exactly as received.
    """
    line = raw[:-1] if raw.endswith(CR) else raw
    try:
        text = line.decode("ascii")
    except UnicodeDecodeError:
        raise CommandError(Err.INVALID_COMMAND) from None
    if not text.strip():
        raise CommandError(Err.INVALID_COMMAND)
    colon, space = text.find(":"), text.find(" ")
    if colon >= 0 and (space < 0 or colon < space):
        if len(text) < colon + 5:
            raise CommandError(Err.BAD_CRC)
        body, crc_text = line[:-4], text[-4:]
        try:
            crc_value = int(crc_text, 16)
        except ValueError:
            raise CommandError(Err.BAD_CRC) from None
        if crc16(body) != crc_value:
            raise CommandError(Err.BAD_CRC)
        return Command(text[:colon].upper(), text[colon + 1 : -4], True)
    if space >= 0:
        return Command(text[:space].upper(), text[space + 1 :], False)
    return Command(text.upper(), "", False)


# ----- reply framing -----------------------------------------------------------------------------------
def frame_text(payload: str | bytes) -> bytes:
    """A text reply on the wire: payload + upper-case CRC + CR."""
    data = payload.encode("ascii") if isinstance(payload, str) else payload
    return data + f"{crc16(data):04X}".encode("ascii") + CR


def frame_binary(body: bytes) -> bytes:
    """A binary reply (BX, BX2): start sequence, length, header CRC, body, body CRC."""
    header = BINARY_START + struct.pack("<H", len(body))
    return header + struct.pack("<H", crc16(header)) + body + struct.pack("<H", crc16(body))


def reply_size(buf: bytes, binary_ok: bool) -> int | None:
    """How many bytes of `buf` make the first complete reply, or None if more bytes are needed.

    A binary reply is recognised only when the command can produce one (`binary_ok`), since a text
    payload never starts with C4 A5 but a corrupted one might. Raises ProtocolError on a bad binary
    header (so a reader does not wait for a length that was never sent).
    """
    if binary_ok and len(buf) >= 2 and buf[:2] == BINARY_START:
        if len(buf) < BINARY_HEADER_LEN:
            return None
        (length, header_crc) = struct.unpack_from("<HH", buf, 2)
        if crc16(buf[:4]) != header_crc:
            raise ProtocolError(f"bad binary header CRC in {buf[:6].hex(' ')}")
        total = BINARY_HEADER_LEN + length + 2
        return total if len(buf) >= total else None
    end = buf.find(CR)
    return None if end < 0 else end + 1


def unframe_text(raw: bytes) -> str:
    """The payload of one text reply (CRC checked, CR removed). Raises ProtocolError."""
    if len(raw) < 5 or not raw.endswith(CR):
        raise ProtocolError(f"truncated reply {raw[:40]!r}")
    payload, crc_text = raw[:-5], raw[-5:-1]
    try:
        crc_value = int(crc_text.decode("ascii"), 16)
    except (UnicodeDecodeError, ValueError):
        raise ProtocolError(f"reply without a CRC: {raw[:40]!r}") from None
    if crc16(payload) != crc_value:
        raise ProtocolError(f"bad reply CRC in {raw[:40]!r}")
    try:
        return payload.decode("ascii")
    except UnicodeDecodeError:
        raise ProtocolError(f"non-ASCII reply {raw[:40]!r}") from None


def unframe_binary(raw: bytes) -> bytes:
    """The body of one binary reply (both CRCs and the length checked). Raises ProtocolError."""
    if len(raw) < BINARY_HEADER_LEN + 2 or raw[:2] != BINARY_START:
        raise ProtocolError(f"not a binary reply: {raw[:16].hex(' ')}")
    length, header_crc = struct.unpack_from("<HH", raw, 2)
    if crc16(raw[:4]) != header_crc:
        raise ProtocolError("bad binary header CRC")
    if len(raw) != BINARY_HEADER_LEN + length + 2:
        raise ProtocolError(f"binary reply is {len(raw)} bytes, header says {length + 8}")
    body = raw[BINARY_HEADER_LEN:-2]
    (body_crc,) = struct.unpack_from("<H", raw, len(raw) - 2)
    if crc16(body) != body_crc:
        raise ProtocolError("bad binary body CRC")
    return body


@dataclass(frozen=True)
class Generic:
    """A generic reply: kind is OKAY, ERROR, WARNING or RESET; code for ERROR/WARNING."""

    kind: str
    code: int | None = None


def parse_generic(payload: str) -> Generic | None:
    """OKAY / ERRORxx / WARNINGxx / RESET, or None if the payload is a data reply."""
    if payload == "OKAY":
        return Generic("OKAY")
    if payload == "RESET":
        return Generic("RESET")
    for kind, n in (("ERROR", 5), ("WARNING", 7)):
        if payload.startswith(kind) and len(payload) == n + 2:
            try:
                return Generic(kind, int(payload[n:], 16))
            except ValueError:
                raise ProtocolError(f"bad {kind} code in {payload!r}") from None
    return None


def check_error(word: str, payload: str) -> str:
    """Raise DeviceReplyError if the payload is ERRORxx; otherwise return it unchanged."""
    g = parse_generic(payload)
    if g is not None and g.kind == "ERROR" and g.code is not None:
        raise reply_error(word, g.code)
    return payload


def expect_okay(word: str, payload: str) -> None:
    """Accept OKAY (or a WARNING, which is not an error); raise on ERROR or anything else."""
    g = parse_generic(check_error(word, payload))
    if g is None or g.kind not in ("OKAY", "WARNING"):
        raise ProtocolError(f"{word}: expected OKAY, got {payload[:40]!r}")


# ----- fixed-width helpers -----------------------------------------------------------------------------
def _hex(text: str, start: int, n: int, what: str) -> int:
    field_text = text[start : start + n]
    if len(field_text) != n:
        raise ProtocolError(f"truncated {what} in {text[:60]!r}")
    try:
        return int(field_text, 16)
    except ValueError:
        raise ProtocolError(f"bad hex {what} {field_text!r}") from None


def _signed(text: str, start: int, n: int, scale: float, what: str) -> float:
    """A sign + (n-1) digit field with implied decimals (value = int / scale)."""
    field_text = text[start : start + n]
    if len(field_text) != n or field_text[0] not in "+-" or not field_text[1:].isdigit():
        raise ProtocolError(f"bad {what} field {field_text!r}")
    return int(field_text) / scale


def _fmt_signed(value: float, digits: int, scale: float) -> str:
    limit = 10**digits - 1
    v = max(-limit, min(limit, round(value * scale)))
    return f"{'-' if v < 0 else '+'}{abs(v):0{digits}d}"


# ----- PHSR / PHRQ / PHINF -----------------------------------------------------------------------------
class PortStatus:
    """Port status bits (PHSR, TX, BX)."""

    OCCUPIED = 0x01
    INITIALISED = 0x10
    ENABLED = 0x20
    OUT_OF_VOLUME = 0x40
    PARTIALLY_IN_VOLUME = 0x80


PHSR_ALL, PHSR_TO_FREE, PHSR_NOT_INIT, PHSR_NOT_ENABLED, PHSR_ENABLED = 0, 1, 2, 3, 4

# Passive (wireless) tool, any port: the request every passive-tool client sends.
PHRQ_PASSIVE = "*********1****"


def parse_phsr(payload: str) -> list[tuple[int, int]]:
    """PHSR reply -> [(handle, status bits)]."""
    check_error("PHSR", payload)
    n = _hex(payload, 0, 2, "handle count")
    if len(payload) < 2 + 5 * n:
        raise ProtocolError(f"PHSR reply of {len(payload)} chars for {n} handles")
    return [(_hex(payload, 2 + 5 * i, 2, "handle"), _hex(payload, 4 + 5 * i, 3, "status")) for i in range(n)]


def build_phsr(entries: list[tuple[int, int]]) -> str:
    return f"{len(entries):02X}" + "".join(f"{h:02X}{s:03X}" for h, s in entries)


def parse_phrq(payload: str) -> int:
    """PHRQ reply -> the new port handle."""
    check_error("PHRQ", payload)
    if len(payload) != 2:
        raise ProtocolError(f"PHRQ reply {payload[:20]!r} is not a 2-digit handle")
    return _hex(payload, 0, 2, "handle")


def build_phrq(handle: int) -> str:
    return f"{handle:02X}"


@dataclass(frozen=True)
class PortInfo:
    """PHINF basic information (option 0001)."""

    tool_type: str
    manufacturer: str
    revision: str
    serial: str
    port_status: int


def parse_phinf(payload: str) -> PortInfo | None:
    """PHINF reply with option 0001 -> PortInfo, or None for UNOCCUPIED."""
    check_error("PHINF", payload)
    if payload.startswith("UNOCCUPIED"):
        return None
    if len(payload) < 33:
        raise ProtocolError(f"PHINF reply too short: {payload!r}")
    return PortInfo(
        payload[0:8], payload[8:20], payload[20:23], payload[23:31], _hex(payload, 31, 2, "port status")
    )


def build_phinf(info: PortInfo) -> str:
    return (
        f"{info.tool_type:<8.8}{info.manufacturer:<12.12}{info.revision:<3.3}{info.serial:<8.8}"
        f"{info.port_status & 0xFF:02X}"
    )


# ----- tracking replies (TX, BX, BX2) ------------------------------------------------------------------
class ToolState(IntEnum):
    """Per-handle state in a tracking reply (BX handle status values)."""

    VALID = 0x01
    MISSING = 0x02
    DISABLED = 0x04


class ReplyOption:
    TRANSFORMS = 0x0001
    ALL_TRANSFORMS = 0x0800  # report transforms also when out of volume


@dataclass(frozen=True)
class ToolTransform:
    """One handle in a tracking reply. q_wxyz rotates marker -> tracker; t_mm is in the tracker frame."""

    handle: int
    state: ToolState
    q_wxyz: tuple[float, float, float, float] = (math.nan,) * 4
    t_mm: tuple[float, float, float] = (math.nan,) * 3
    error_mm: float = math.nan
    port_status: int = 0
    frame: int = 0


@dataclass(frozen=True)
class TrackingReply:
    """A decoded TX/BX/BX2 reply. `timestamp_ns` is the device time (BX2 only), else None."""

    tools: tuple[ToolTransform, ...]
    system_status: int = 0
    timestamp_ns: int | None = None
    frame: int | None = None  # BX2 frame number (per frame, not per tool)

    def by_handle(self) -> dict[int, ToolTransform]:
        return {t.handle: t for t in self.tools}


def parse_tx(payload: str) -> TrackingReply:
    """TX reply (option 0001 / 0801) -> TrackingReply. Raises ProtocolError / DeviceReplyError."""
    check_error("TX", payload)
    n = _hex(payload, 0, 2, "handle count")
    pos = 2
    tools = []
    nan4: tuple[float, float, float, float] = (math.nan,) * 4
    nan3: tuple[float, float, float] = (math.nan,) * 3
    for _ in range(n):
        handle = _hex(payload, pos, 2, "handle")
        pos += 2
        q, t, err = nan4, nan3, math.nan
        if payload.startswith("MISSING", pos):
            state = ToolState.MISSING
            pos += 7
        elif payload.startswith("DISABLED", pos):
            state = ToolState.DISABLED
            pos += 8
        else:
            state = ToolState.VALID
            q = (
                _signed(payload, pos, 6, 1e4, "q0"),
                _signed(payload, pos + 6, 6, 1e4, "qx"),
                _signed(payload, pos + 12, 6, 1e4, "qy"),
                _signed(payload, pos + 18, 6, 1e4, "qz"),
            )
            t = (
                _signed(payload, pos + 24, 7, 1e2, "tx"),
                _signed(payload, pos + 31, 7, 1e2, "ty"),
                _signed(payload, pos + 38, 7, 1e2, "tz"),
            )
            err = _signed(payload, pos + 45, 6, 1e4, "error")
            pos += 51
        port_status = _hex(payload, pos, 8, "port status")
        frame = _hex(payload, pos + 8, 8, "frame")
        pos += 16
        if payload[pos : pos + 1] != "\n":
            raise ProtocolError(f"TX row for handle {handle:02X} does not end in LF")
        pos += 1
        tools.append(ToolTransform(handle, state, q, t, err, port_status, frame))
    if len(payload) != pos + 4:
        raise ProtocolError(f"TX reply has {len(payload) - pos} chars after its rows, not a 4-digit status")
    return TrackingReply(tuple(tools), _hex(payload, pos, 4, "system status"))


def build_tx(reply: TrackingReply) -> str:
    parts = [f"{len(reply.tools):02X}"]
    for tool in reply.tools:
        parts.append(f"{tool.handle:02X}")
        if tool.state is ToolState.VALID:
            parts.append("".join(_fmt_signed(v, 5, 1e4) for v in tool.q_wxyz))
            parts.append("".join(_fmt_signed(v, 6, 1e2) for v in tool.t_mm))
            parts.append(_fmt_signed(tool.error_mm, 5, 1e4))
        elif tool.state is ToolState.MISSING:
            parts.append("MISSING")
        else:
            parts.append("DISABLED")
        parts.append(f"{tool.port_status & 0xFFFFFFFF:08X}{tool.frame % UINT32:08X}\n")
    parts.append(f"{reply.system_status & 0xFFFF:04X}")
    return "".join(parts)


_BX_TRANSFORM = struct.Struct("<8f")
_BX_STATUS = struct.Struct("<II")


def parse_bx(raw: bytes) -> TrackingReply:
    """A whole BX reply (option 0001 / 0801, binary frame) -> TrackingReply.

    A text reply here is an error (`ERRORxx` arrives as text, not binary): DeviceReplyError.
    """
    if raw[:2] != BINARY_START:
        check_error("BX", unframe_text(raw))
        raise ProtocolError(f"BX reply is neither binary nor an error: {raw[:20]!r}")
    body = unframe_binary(raw)
    try:
        n = body[0]
        pos = 1
        tools = []
        for _ in range(n):
            handle, status = body[pos], body[pos + 1]
            pos += 2
            try:
                state = ToolState(status)
            except ValueError:
                raise ProtocolError(f"BX handle {handle:02X} has unknown status {status:#04x}") from None
            if state is ToolState.DISABLED:
                tools.append(ToolTransform(handle, state))
                continue
            q: tuple[float, float, float, float] = (math.nan,) * 4
            t: tuple[float, float, float] = (math.nan,) * 3
            err = math.nan
            if state is ToolState.VALID:
                v = _BX_TRANSFORM.unpack_from(body, pos)
                pos += _BX_TRANSFORM.size
                q, t, err = (v[0], v[1], v[2], v[3]), (v[4], v[5], v[6]), v[7]
            port_status, frame = _BX_STATUS.unpack_from(body, pos)
            pos += _BX_STATUS.size
            tools.append(ToolTransform(handle, state, q, t, err, port_status, frame))
        (system_status,) = struct.unpack_from("<H", body, pos)
        pos += 2
    except (IndexError, struct.error):
        raise ProtocolError(f"truncated BX body ({len(body)} bytes)") from None
    if pos != len(body):
        raise ProtocolError(f"BX body has {len(body) - pos} unexpected trailing bytes")
    return TrackingReply(tuple(tools), system_status)


def build_bx(reply: TrackingReply) -> bytes:
    """The BX reply frame for option 0001/0801 (what a Polaris sends)."""
    out = bytearray([len(reply.tools)])
    for tool in reply.tools:
        out += bytes([tool.handle, int(tool.state)])
        if tool.state is ToolState.DISABLED:
            continue
        if tool.state is ToolState.VALID:
            out += _BX_TRANSFORM.pack(*tool.q_wxyz, *tool.t_mm, tool.error_mm)
        out += _BX_STATUS.pack(tool.port_status & 0xFFFFFFFF, tool.frame % UINT32)
    out += struct.pack("<H", reply.system_status & 0xFFFF)
    return frame_binary(bytes(out))


# BX2 / GBF: container (version, component count), components (type, size incl. header, option, count).
BX2_OPTIONS = "--6d=tools --3d=none --sensor=none --1d=none"
_GBF_CONTAINER = struct.Struct("<HH")
_GBF_COMPONENT = struct.Struct("<HIHI")
_GBF_FRAME = struct.Struct("<BBHIII")
_GBF_6D = struct.Struct("<HH")
GBF_FRAME, GBF_6D = 1, 2
GBF_6D_MISSING = 0x0100
GBF_6D_OUT_OF_VOLUME = 9
GBF_FRAME_PASSIVE = 2


def _gbf_component(ctype: int, option: int, items: list[bytes]) -> bytes:
    data = b"".join(items)
    return _GBF_COMPONENT.pack(ctype, _GBF_COMPONENT.size + len(data), option, len(items)) + data


def build_bx2(reply: TrackingReply) -> bytes:
    """A BX2 reply with one passive Frame component holding one 6D component (GBF version 1)."""
    items = []
    for tool in reply.tools:
        if tool.state is ToolState.VALID:
            code = GBF_6D_OUT_OF_VOLUME if tool.port_status & PortStatus.OUT_OF_VOLUME else 0
            items.append(
                _GBF_6D.pack(tool.handle, code) + _BX_TRANSFORM.pack(*tool.q_wxyz, *tool.t_mm, tool.error_mm)
            )
        else:
            items.append(_GBF_6D.pack(tool.handle, GBF_6D_MISSING | 31))
    six_d = _gbf_component(GBF_6D, 0, items)
    inner = _GBF_CONTAINER.pack(1, 1) + six_d
    ts = reply.timestamp_ns or 0
    frame = reply.frame if reply.frame is not None else (reply.tools[0].frame if reply.tools else 0)
    frame_item = (
        _GBF_FRAME.pack(GBF_FRAME_PASSIVE, 0, 0, frame % UINT32, ts // 1_000_000_000, ts % 1_000_000_000)
        + inner
    )
    body = _GBF_CONTAINER.pack(1, 1) + _gbf_component(GBF_FRAME, 0, [frame_item])
    return frame_binary(body)


def parse_bx2(raw: bytes) -> TrackingReply:
    """A BX2 reply -> TrackingReply of the 6D items of its first Frame component.

    Per-tool port status is synthesised from the 6D status (enabled + initialised + occupied, plus
    out-of-volume for error code 9); the frame number and device timestamp come from the Frame item.
    Unknown component types are skipped.
    """
    if raw[:2] != BINARY_START:
        check_error("BX2", unframe_text(raw))
        raise ProtocolError(f"BX2 reply is neither binary nor an error: {raw[:20]!r}")
    body = unframe_binary(raw)
    try:
        version, count = _GBF_CONTAINER.unpack_from(body, 0)
        if version != 1:
            raise ProtocolError(f"unknown GBF version {version}")
        pos = _GBF_CONTAINER.size
        for _ in range(count):
            ctype, size, _option, n_items = _GBF_COMPONENT.unpack_from(body, pos)
            if size < _GBF_COMPONENT.size or pos + size > len(body):
                raise ProtocolError(f"GBF component of bad size {size}")
            if ctype == GBF_FRAME and n_items >= 1:
                return _parse_gbf_frame(body[pos + _GBF_COMPONENT.size : pos + size])
            pos += size
    except struct.error:
        raise ProtocolError(f"truncated BX2 body ({len(body)} bytes)") from None
    return TrackingReply((), 0, None, None)


def _parse_gbf_frame(data: bytes) -> TrackingReply:
    _ftype, _seq, _fstatus, frame, sec, nsec = _GBF_FRAME.unpack_from(data, 0)
    pos = _GBF_FRAME.size
    _version, count = _GBF_CONTAINER.unpack_from(data, pos)
    pos += _GBF_CONTAINER.size
    tools: list[ToolTransform] = []
    base = PortStatus.OCCUPIED | PortStatus.INITIALISED | PortStatus.ENABLED
    for _ in range(count):
        ctype, size, _option, n_items = _GBF_COMPONENT.unpack_from(data, pos)
        if size < _GBF_COMPONENT.size or pos + size > len(data):
            raise ProtocolError(f"GBF component of bad size {size}")
        if ctype == GBF_6D:
            ip = pos + _GBF_COMPONENT.size
            for _ in range(n_items):
                handle, status = _GBF_6D.unpack_from(data, ip)
                ip += _GBF_6D.size
                if status & GBF_6D_MISSING:
                    tools.append(ToolTransform(handle, ToolState.MISSING, port_status=base, frame=frame))
                    continue
                v = _BX_TRANSFORM.unpack_from(data, ip)
                ip += _BX_TRANSFORM.size
                oov = PortStatus.OUT_OF_VOLUME if (status & 0xFF) == GBF_6D_OUT_OF_VOLUME else 0
                q = (v[0], v[1], v[2], v[3])
                tools.append(
                    ToolTransform(handle, ToolState.VALID, q, (v[4], v[5], v[6]), v[7], base | oov, frame)
                )
            if ip > pos + size:
                raise ProtocolError("GBF 6D items overrun their component")
        pos += size
    return TrackingReply(tuple(tools), 0, sec * 1_000_000_000 + nsec, frame)


# ----- VER / APIREV / GET ------------------------------------------------------------------------------
@dataclass(frozen=True)
class Version:
    """VER 0 reply: the first line (firmware type) and the `Key: value` lines."""

    firmware: str
    fields: dict[str, str] = field(default_factory=dict)

    @property
    def freeze_tag(self) -> str | None:
        return self.fields.get("Freeze Tag")


def parse_ver(payload: str) -> Version:
    check_error("VER", payload)
    lines = [ln for ln in payload.split("\n") if ln.strip()]
    if not lines:
        raise ProtocolError("empty VER reply")
    fields = {}
    for ln in lines[1:]:
        key, sep, value = ln.partition(":")
        if sep:
            fields[key.strip()] = value.strip()
    return Version(lines[0].strip(), fields)


def build_ver(firmware: str, fields: dict[str, str]) -> str:
    return firmware + "\n" + "".join(f"{k}: {v}\n" for k, v in fields.items())


@dataclass(frozen=True)
class ApiRevision:
    """APIREV reply, e.g. `G.003.001`: family letter, major and minor."""

    family: str
    major: int
    minor: int

    @property
    def supports_bx2(self) -> bool:
        # NDI's sample code: "Vega is a Polaris device with API major version 003".
        return self.family == "G" and self.major >= 3

    def __str__(self) -> str:
        return f"{self.family}.{self.major:03d}.{self.minor:03d}"


def parse_apirev(payload: str) -> ApiRevision:
    check_error("APIREV", payload)
    parts = payload.strip().split(".")
    if len(parts) != 3 or len(parts[0]) != 1 or not parts[1].isdigit() or not parts[2].isdigit():
        raise ProtocolError(f"bad APIREV reply {payload[:20]!r}")
    try:
        return ApiRevision(parts[0], int(parts[1]), int(parts[2]))
    except ValueError:  # over 4300 digits, or non-ASCII digits that isdigit() accepts
        raise ProtocolError(f"bad APIREV reply {payload[:20]!r}") from None


def parse_get(payload: str) -> dict[str, str]:
    """GET reply (`name=value` lines) -> {name: value}."""
    check_error("GET", payload)
    out = {}
    for ln in payload.split("\n"):
        if not ln:
            continue
        name, sep, value = ln.partition("=")
        if not sep:
            raise ProtocolError(f"GET line without '=': {ln[:60]!r}")
        out[name] = value
    return out


def build_get(values: dict[str, str]) -> str:
    return "".join(f"{k}={v}\n" for k, v in values.items())


# ----- COMM --------------------------------------------------------------------------------------------
# COMM baud digit <-> line rate. '7' (1,228,739) is the Spectra USB converter's rate; the host opens its
# port at 19200, which the FTDI driver aliases to it.
COMM_BAUD = {
    "0": 9600,
    "1": 14400,
    "2": 19200,
    "3": 38400,
    "4": 57600,
    "5": 115200,
    "6": 921600,
    "7": 1228739,
    "A": 230400,
}
BAUD_COMM = {v: k for k, v in COMM_BAUD.items()}
HOST_ALIAS = {1228739: 19200}


def comm_params(baud: int, handshake: bool = False) -> str:
    """COMM parameters for `baud`, 8 data bits, no parity, 1 stop bit."""
    try:
        digit = BAUD_COMM[baud]
    except KeyError:
        raise ValueError(f"baud {baud} is not a Combined API rate; use one of {sorted(BAUD_COMM)}") from None
    return f"{digit}000{1 if handshake else 0}"
