"""Fuzz targets for every parser that takes outside input, and the hypothesis runner that drives them.

Each Target pairs a hypothesis strategy (random bytes and structure-aware mutations of valid inputs, re-framed
with correct checksums so they reach the deep parsers) with a check that lets only the documented errors out
and asserts the target's properties. benchmarks/fuzz.py runs them with 10^5 inputs each and reports;
tests/unit/test_fuzz.py runs a few hundred each, derandomised. The targets are listed in benchmarks/fuzz.py.
"""

from __future__ import annotations

import binascii
import copy
import csv
import functools
import io
import itertools
import json
import math
import random
import re
import struct
import sys
import tempfile
import time
import traceback
from collections import Counter
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hypothesis import HealthCheck, given, seed, settings
from hypothesis import strategies as st

from seedloc.drivers.base import DeviceReplyError, ProtocolError
from seedloc.drivers.ndi import protocol as ndi
from seedloc.drivers.probe import protocol as probe
from seedloc.service import config as config_mod
from seedloc.service import interchange, pipeline
from seedloc.service.errors import UserError


# ----- bookkeeping -------------------------------------------------------------------------------------
class Broken(AssertionError):
    """A property other than "only documented errors" failed (resynchronisation, state unchanged)."""


@dataclass
class Tally:
    """Outcomes of one target: (function, outcome) -> count; the failures keep their minimal input."""

    inputs: int = 0
    outcomes: Counter[tuple[str, str]] = field(default_factory=Counter)
    failures: dict[str, tuple[str, str]] = field(default_factory=dict)  # exception type -> (input, tb)
    progress: Callable[[int], None] | None = None

    def ok(self, fn: str) -> None:
        self.outcomes[fn, "ok"] += 1

    def error(self, fn: str, exc: BaseException) -> None:
        self.outcomes[fn, type(exc).__name__] += 1

    def by_type(self) -> Counter[str]:
        out: Counter[str] = Counter()
        for (_fn, outcome), n in self.outcomes.items():
            out[outcome] += n
        return out


@dataclass
class Ctx:
    """What a check may use besides its input."""

    tally: Tally
    tmp: Path


def _attempt(ctx: Ctx, fn: str, call: Callable[[], Any], allowed: tuple[type[BaseException], ...]) -> Any:
    """Run one parser call: a documented error is counted and returns None; anything else propagates."""
    try:
        result = call()
    except allowed as exc:
        ctx.tally.error(fn, exc)
        return None
    ctx.tally.ok(fn)
    return result


# ----- mutations ---------------------------------------------------------------------------------------
# Bytes that matter to one of the formats: separators, signs, digits, hex, JSON/TOML brackets, magic.
INTERESTING = b"\x00\x7f\x80\xff\t\r\n :;,.+-_0123456789ABCDEFabcdefeExXnaif$*SP\xc4\xa5\"'[]{}=#\\/"
REPEATS = (2, 3, 16, 300, 1100, 3000)  # long runs reach length limits and nesting depth
# Per format, so that mutations speak the format (brackets nest, digits make long numbers).
JSON_ALPHABET = b'[]{}",:0123456789.eE-+ \n\\tfalsenuN'
TOML_ALPHABET = b"[]{}\"'=.,#\n 0123456789-+:TZ_xtruefalsinf"
CSV_ALPHABET = b',"\r\n 0123456789.eE-+_naifNI\x00\xef\xbb\xbf'


def _byte(alphabet: bytes) -> st.SearchStrategy[int]:
    return st.sampled_from(sorted(set(alphabet))) | st.integers(0, 255)


@st.composite
def mutated(draw: st.DrawFn, base: bytes, alphabet: bytes = INTERESTING, max_ops: int = 4) -> bytes:
    """`base` after 0..max_ops random edits: bit flips, replacements, insertions, deletions, long runs,
    truncation, duplicated slices and slices wrapped in deep brackets."""
    data = bytearray(base)
    for _ in range(draw(st.integers(0, max_ops))):
        op = draw(
            st.sampled_from(("flip", "replace", "insert", "delete", "repeat", "truncate", "dup", "nest"))
        )
        n = len(data)
        i = draw(st.integers(0, n))
        if op == "flip" and i < n:
            data[i] ^= 1 << draw(st.integers(0, 7))
        elif op == "replace" and i < n:
            data[i] = draw(_byte(alphabet))
        elif op == "insert":
            data[i:i] = draw(st.lists(_byte(alphabet), min_size=1, max_size=8).map(bytes))
        elif op == "delete" and i < n:
            del data[i : i + draw(st.integers(1, 16))]
        elif op == "repeat":
            # A run of one of the format's own characters or pairs: `[[[[`, `"a":{"a":{`, `9999`.
            unit = draw(st.lists(st.sampled_from(sorted(set(alphabet))), min_size=1, max_size=2).map(bytes))
            data[i:i] = unit * draw(st.sampled_from(REPEATS))
        elif op == "nest":
            # Wrap a slice in n brackets of a kind the alphabet has: deep but well-formed nesting.
            pairs = [p for p in (b"[]", b"{}", b"()") if p[0] in alphabet] or [b"[]"]
            left, right = draw(st.sampled_from(pairs))
            j = draw(st.integers(i, n))
            k = draw(st.sampled_from(REPEATS))
            data[i:j] = bytes([left]) * k + data[i:j] + bytes([right]) * k
        elif op == "truncate":
            del data[i:]
        elif op == "dup" and i < n:
            j = draw(st.integers(i, n))
            k = draw(st.integers(0, n))
            data[k:k] = data[i:j]
    return bytes(data)


def _maybe_mutated(base: st.SearchStrategy[bytes], alphabet: bytes = INTERESTING) -> st.SearchStrategy[bytes]:
    return base.flatmap(lambda b: mutated(b, alphabet))


ASCII = st.characters(min_codepoint=0, max_codepoint=127)
PRINTABLE = st.characters(min_codepoint=32, max_codepoint=126)


# ----- NDI text replies --------------------------------------------------------------------------------
def _q(finite: bool) -> st.SearchStrategy[float]:
    return st.floats(-1.5, 1.5) if finite else st.floats(allow_nan=True, allow_infinity=True, width=32)


@st.composite
def tool_transforms(draw: st.DrawFn, finite: bool) -> ndi.ToolTransform:
    state = draw(st.sampled_from(list(ndi.ToolState)))
    t_range = st.floats(-99999.0, 99999.0) if finite else _q(False)
    return ndi.ToolTransform(
        handle=draw(st.integers(0, 255)),
        state=state,
        q_wxyz=(draw(_q(finite)), draw(_q(finite)), draw(_q(finite)), draw(_q(finite))),
        t_mm=(draw(t_range), draw(t_range), draw(t_range)),
        error_mm=draw(st.floats(0, 99.0) if finite else _q(False)),
        port_status=draw(st.integers(0, 2**32 - 1)),
        frame=draw(st.integers(0, 2**32 - 1)),
    )


def tracking_replies(finite: bool) -> st.SearchStrategy[ndi.TrackingReply]:
    return st.builds(
        ndi.TrackingReply,
        tools=st.lists(tool_transforms(finite), max_size=4).map(tuple),
        system_status=st.integers(0, 0xFFFF),
        timestamp_ns=st.none() | st.integers(0, 2**40),
        frame=st.none() | st.integers(0, 2**32 - 1),
    )


_field = st.text(PRINTABLE, max_size=12)
VALID_TEXT_PAYLOADS: st.SearchStrategy[str] = st.one_of(
    tracking_replies(finite=True).map(ndi.build_tx),
    st.lists(st.tuples(st.integers(0, 255), st.integers(0, 0xFFF)), max_size=5).map(ndi.build_phsr),
    st.integers(0, 255).map(ndi.build_phrq),
    st.builds(ndi.PortInfo, _field, _field, _field, _field, st.integers(0, 255)).map(ndi.build_phinf),
    st.builds(ndi.build_ver, _field, st.dictionaries(_field, _field, max_size=4)),
    st.builds(
        lambda f, a, b: f"{f}.{a:03d}.{b:03d}",
        st.sampled_from("GHU"),
        st.integers(0, 999),
        st.integers(0, 999),
    ),
    st.dictionaries(_field.filter(lambda s: "=" not in s and "\n" not in s), _field, max_size=4).map(
        ndi.build_get
    ),
    st.sampled_from(["OKAY", "RESET", "ERROR0D", "ERROR01", "WARNING03", "UNOCCUPIED"]),
    st.builds(lambda c: f"ERROR{c:02X}", st.integers(0, 255)),
)


def ndi_text_frames() -> st.SearchStrategy[bytes]:
    payload = VALID_TEXT_PAYLOADS.map(lambda s: s.encode("ascii"))
    return st.one_of(
        st.binary(max_size=200),  # pure noise: mostly stops at the framing
        _maybe_mutated(payload).map(ndi.frame_text),  # correct CRC: reaches the parsers
        _maybe_mutated(payload.map(ndi.frame_text)),  # damaged frame, CRC usually wrong
    )


TEXT_PARSERS: dict[str, Callable[[str], object]] = {
    "parse_generic": ndi.parse_generic,
    "check_error": lambda p: ndi.check_error("TX", p),
    "expect_okay": lambda p: ndi.expect_okay("INIT", p),
    "parse_tx": ndi.parse_tx,
    "parse_phsr": ndi.parse_phsr,
    "parse_phrq": ndi.parse_phrq,
    "parse_phinf": ndi.parse_phinf,
    "parse_ver": ndi.parse_ver,
    "parse_apirev": ndi.parse_apirev,
    "parse_get": ndi.parse_get,
}
NDI_ERRORS = (ProtocolError, DeviceReplyError)


def _check_reply_size(ctx: Ctx, raw: bytes) -> None:
    for binary_ok in (False, True):
        size = _attempt(
            ctx, f"reply_size[{binary_ok}]", functools.partial(ndi.reply_size, raw, binary_ok), NDI_ERRORS
        )
        if size is not None and not 0 < size <= len(raw):
            raise Broken(f"reply_size({raw!r}, {binary_ok}) = {size}, outside the buffer")


def check_ndi_text(raw: bytes, ctx: Ctx) -> None:
    _check_reply_size(ctx, raw)
    payload = _attempt(ctx, "unframe_text", lambda: ndi.unframe_text(raw), NDI_ERRORS)
    if payload is None:
        return
    for name, parser in TEXT_PARSERS.items():
        _attempt(ctx, name, functools.partial(parser, payload), NDI_ERRORS)


# ----- NDI binary replies ------------------------------------------------------------------------------
def _reframed_body(frame: bytes) -> st.SearchStrategy[bytes]:
    """A binary reply whose body is mutated and then framed again with correct CRCs."""
    return mutated(frame[ndi.BINARY_HEADER_LEN : -2]).map(ndi.frame_binary)


def ndi_binary_frames() -> st.SearchStrategy[bytes]:
    valid = st.one_of(
        tracking_replies(finite=False).map(ndi.build_bx), tracking_replies(False).map(ndi.build_bx2)
    )
    return st.one_of(
        st.binary(max_size=200),
        st.binary(max_size=200).map(lambda b: ndi.BINARY_START + b),
        st.binary(max_size=200).map(ndi.frame_binary),
        valid.flatmap(_reframed_body),
        _maybe_mutated(valid),
        ndi_text_frames(),
    )


def check_ndi_binary(raw: bytes, ctx: Ctx) -> None:
    _check_reply_size(ctx, raw)
    _attempt(ctx, "unframe_binary", lambda: ndi.unframe_binary(raw), NDI_ERRORS)
    _attempt(ctx, "parse_bx", lambda: ndi.parse_bx(raw), NDI_ERRORS)
    _attempt(ctx, "parse_bx2", lambda: ndi.parse_bx2(raw), NDI_ERRORS)


# ----- NDI host commands (the emulator's side) ---------------------------------------------------------
WORDS = (
    "INIT",
    "TSTART",
    "TSTOP",
    "BX",
    "BX2",
    "TX",
    "PHSR",
    "PHRQ",
    "PHINF",
    "PINIT",
    "PENA",
    "COMM",
    "VER",
    "APIREV",
    "GET",
    "SET",
    "BEEP",
    "RESET",
)


@st.composite
def _command_lines(draw: st.DrawFn) -> bytes:
    word = draw(st.sampled_from(WORDS) | st.text(PRINTABLE, max_size=8))
    params = draw(st.text(PRINTABLE, max_size=20))
    line = ndi.encode_command(word, params, crc=draw(st.booleans()))
    if draw(st.booleans()) and b":" in line:
        # Mutate the body, then give it a correct CRC again so the decoder gets past the check.
        body = draw(mutated(line[: line.index(b":") + 1 + len(params)]))
        return body + f"{ndi.crc16(body):04X}".encode("ascii") + draw(st.sampled_from([b"\r", b""]))
    return draw(mutated(line))


def ndi_command_lines() -> st.SearchStrategy[bytes]:
    return st.one_of(st.binary(max_size=80), _command_lines())


def check_ndi_command(raw: bytes, ctx: Ctx) -> None:
    cmd = _attempt(ctx, "decode_command", lambda: ndi.decode_command(raw), (ndi.CommandError,))
    if cmd is not None and cmd.word != cmd.word.upper():
        raise Broken(f"decode_command({raw!r}) gave a word that is not upper case: {cmd!r}")


# ----- probe frames ------------------------------------------------------------------------------------
CODEC_NAMES = sorted(probe.CODECS)


@st.composite
def probe_frames(draw: st.DrawFn) -> probe.Frame:
    reading = draw(st.booleans())
    status = draw(st.integers(0, 255))
    if not reading:
        return probe.Frame(draw(st.integers(0, 65535)), draw(st.integers(0, 2**32 - 1)), None, status)
    d_mm = draw(st.integers(0, 65534)) * 0.01
    status &= ~probe.STATUS_NO_READING
    return probe.Frame(draw(st.integers(0, 65535)), draw(st.integers(0, 2**32 - 1)), d_mm, status)


def _encode(codec: probe.FrameCodec, frame: probe.Frame) -> bytes:
    if frame.d_mm is not None and codec.name == "ascii" and frame.d_mm >= 999.99:
        frame = probe.Frame(frame.seq, frame.device_us, 1.0, frame.status)
    return codec.encode(frame)


def _resum(codec_name: str, raw: bytes) -> bytes:
    """Give mutated frame bytes a correct checksum again, so decode checks the fields behind it."""
    if codec_name == "sp16":
        body = raw[:14]
        return body + struct.pack("<H", binascii.crc_hqx(body, 0xFFFF))
    star = raw.rfind(b"*")
    if not raw.startswith(b"$") or star < 0:
        return raw
    body = raw[1:star]
    return b"$" + body + b"*" + f"{_xor(body):02X}".encode() + b"\r\n"


def _xor(data: bytes) -> int:
    out = 0
    for b in data:
        out ^= b
    return out


@st.composite
def probe_codec_inputs(draw: st.DrawFn) -> tuple[str, bytes, int]:
    name = draw(st.sampled_from(CODEC_NAMES))
    codec = probe.CODECS[name]()
    kind = draw(st.sampled_from(("noise", "mutated", "resummed")))
    if kind == "noise":
        raw = draw(st.binary(max_size=80))
    else:
        raw = draw(mutated(_encode(codec, draw(probe_frames()))))
        if kind == "resummed":
            raw = _resum(name, raw)
    return name, raw, draw(st.integers(0, len(raw) + 2))


def check_probe_codec(x: tuple[str, bytes, int], ctx: Ctx) -> None:
    name, raw, start = x
    codec = probe.CODECS[name]()
    frame = _attempt(ctx, f"{name}.decode", lambda: codec.decode(raw), (probe.FrameError,))
    if frame is not None and codec.decode(codec.encode(frame)) != frame:
        raise Broken(f"{name}: {raw!r} decodes to {frame!r}, which does not round-trip")
    start = min(start, len(raw))
    offset, length = codec.scan(raw, start)  # scan never raises: the reader relies on it
    ctx.tally.ok(f"{name}.scan")
    if not (start <= offset <= len(raw) and length >= 0 and offset + length <= len(raw)):
        raise Broken(f"{name}.scan({raw!r}, {start}) = ({offset}, {length}) is outside the buffer")


@dataclass(frozen=True)
class ReaderCase:
    codec: str
    before: tuple[probe.Frame, ...]
    garbage: bytes
    after: tuple[probe.Frame, ...]
    cuts: tuple[int, ...]  # chunk boundaries in the whole stream


@st.composite
def reader_cases(draw: st.DrawFn) -> ReaderCase:
    name = draw(st.sampled_from(CODEC_NAMES))
    codec = probe.CODECS[name]()
    before = tuple(draw(st.lists(probe_frames(), max_size=3)))
    after = tuple(draw(st.lists(probe_frames(), min_size=2, max_size=5)))
    pieces = draw(
        st.lists(
            st.one_of(
                st.binary(max_size=40),
                probe_frames().flatmap(lambda f: mutated(_encode(codec, f))),
                st.sampled_from([b"S", b"SP", b"$", b"$SP,", b"\r\n", b"*", b"$SP,1,2,-,01*"]),
            ),
            max_size=5,
        )
    )
    garbage = b"".join(pieces)
    total = sum(len(_encode(codec, f)) for f in before + after) + len(garbage)
    cuts = tuple(sorted(draw(st.lists(st.integers(0, total), max_size=8))))
    return ReaderCase(name, before, garbage, after, cuts)


def check_probe_reader(case: ReaderCase, ctx: Ctx) -> None:
    codec = probe.CODECS[case.codec]()
    before = [codec.decode(_encode(codec, f)) for f in case.before]
    after = [codec.decode(_encode(codec, f)) for f in case.after]
    stream = b"".join(_encode(codec, f) for f in case.before) + case.garbage
    stream += b"".join(_encode(codec, f) for f in case.after)
    reader = probe.FrameReader(codec)
    got: list[probe.Frame] = []
    bounds = [0, *case.cuts, len(stream)]
    for a, b in itertools.pairwise(bounds):
        got += (
            _attempt(ctx, "FrameReader.feed", functools.partial(reader.feed, stream[a:b]), (ProtocolError,))
            or []
        )
    if reader.corrupt:  # FrameErrors the reader caught and counted, as it should
        ctx.tally.outcomes["FrameReader.feed", "FrameError(counted)"] += reader.corrupt
    if got[: len(before)] != before:
        raise Broken(f"frames before the garbage were lost: {got[: len(before)]} != {before}")
    # A false candidate that starts in the garbage may swallow the first frame after it; never more.
    if len(got) < len(before) + len(after) - 1 or got[len(got) - len(after) + 1 :] != after[1:]:
        raise Broken(
            f"no resynchronisation after {case.garbage!r}: got {got}, expected to end with {after[1:]}"
        )
    if case.garbage and got == before + after and reader.corrupt == 0:
        raise Broken(f"{len(case.garbage)} bytes of garbage {case.garbage!r} were not counted as corrupt")


# ----- OpenIGTLink --------------------------------------------------------------------------------------
IGTL_ALPHABET = b"\x00\x01\x02\xff TRANSFORMPOSITIONSTRINGGET_STT_ProbeToTracker"


@st.composite
def igtl_messages(draw: st.DrawFn) -> bytes:
    """A message as pyigtl packs it: TRANSFORM, POSITION (standard layout), STRING or POINT, header
    version 1 or 2, with metadata sometimes (TransformStatus among it)."""
    import numpy as np
    import pyigtl

    name = draw(st.sampled_from(["Probe", "ProbeToTracker", "", "x" * 20]))
    kind = draw(st.sampled_from(("TRANSFORM", "POSITION", "STRING", "POINT")))
    if draw(st.booleans()):  # a rigid pose (a rotation about z, a translation), or any 12 float32s
        a = draw(st.integers(-180, 180)) * math.pi / 180
        c, si = math.cos(a), math.sin(a)
        vals = [c, -si, 0.0, 1.0, si, c, 0.0, 2.0, 0.0, 0.0, 1.0, 3.0]
    else:
        vals = list(struct.unpack(">12f", draw(st.binary(min_size=48, max_size=48))))
    msg: Any
    if kind == "TRANSFORM":
        m = np.eye(4)
        m[:3, :] = np.asarray(vals, dtype=float).reshape(3, 4)
        msg = pyigtl.TransformMessage(m, device_name=name)
    elif kind == "STRING":
        # ASCII only: pyigtl 0.3.4's encode_text catches the wrong exception and raises on anything else.
        msg = pyigtl.StringMessage(draw(st.text(ASCII, max_size=30)), device_name=name)
    elif kind == "POINT":
        msg = pyigtl.PointMessage(positions=vals[:3], names="Seed", device_name=name)
    else:
        n = draw(st.sampled_from((3, 6, 7)))
        h = draw(st.integers(0, 180)) * math.pi / 360  # x y z, then qx qy qz w
        raw = struct.pack(f">{n}f", *(vals[:3] + [0.0, 0.0, math.sin(h), math.cos(h)])[:n])
        msg = pyigtl.MessageBase(device_name=name)
        msg._message_type = "POSITION"
        msg._pack_content = lambda: raw
    msg.header_version = draw(st.sampled_from((1, 2)))
    if msg.header_version == 2 and draw(st.booleans()):
        msg.metadata = {"TransformStatus": draw(st.sampled_from(["OK", "INVALID", ""])), "k": "v"}
    return bytes(msg.pack())


def _igtl_recrc(raw: bytes) -> bytes:
    """A mutated message with its header's body size and CRC made right again, so the body is parsed."""
    from pyigtl.messages import CRC64

    if len(raw) < 58:
        return raw
    head, body = raw[:58], raw[58:]
    return head[:42] + struct.pack(">QQ", len(body), CRC64(body)) + body


@st.composite
def igtl_streams(draw: st.DrawFn) -> tuple[bytes, tuple[int, ...], int]:
    """A stream of messages (some mutated, with or without a fixed CRC) or noise, cut into chunks; and
    how many leading messages are intact."""
    parts: list[bytes] = []
    intact = 0
    for _ in range(draw(st.integers(1, 4))):
        kind = draw(st.sampled_from(("valid", "mutated", "recrc", "noise")))
        raw = draw(igtl_messages()) if kind != "noise" else draw(st.binary(max_size=120))
        if kind == "mutated":
            raw = draw(mutated(raw, IGTL_ALPHABET))
        elif kind == "recrc":
            raw = _igtl_recrc(draw(mutated(raw, IGTL_ALPHABET)))
        if kind == "valid" and intact == len(parts):
            intact += 1
        parts.append(raw)
    stream = b"".join(parts)
    cuts = tuple(sorted(draw(st.lists(st.integers(0, len(stream)), max_size=6))))
    return stream, cuts, intact


def check_igtl(x: tuple[bytes, tuple[int, ...], int], ctx: Ctx) -> None:
    from seedloc.drivers.igtl import codec as igtl

    stream, cuts, intact = x
    reader = igtl.MessageReader()
    got: list[igtl.Message] = []
    bounds = [0, *cuts, len(stream)]
    for a, b in itertools.pairwise(bounds):
        msgs = _attempt(
            ctx, "MessageReader.feed", functools.partial(reader.feed, stream[a:b]), (ProtocolError,)
        )
        if msgs is None:
            break  # the stream is lost after a protocol error; the owner drops the link
        got += msgs
        if reader.error is not None:  # returned with the messages before the bad one
            ctx.tally.error("MessageReader.feed", reader.error)
            break
    if len(got) < intact:
        raise Broken(f"{intact} intact leading messages, only {len(got)} came out")
    for m in got:
        if m.header.type in ("TRANSFORM", "POSITION"):
            pose = _attempt(ctx, "decode_pose", functools.partial(igtl.decode_pose, m), (ProtocolError,))
            if (
                pose is not None
                and pose.valid
                and not all(math.isfinite(v) for v in (*pose.q_wxyz, *pose.p_mm))
            ):
                raise Broken(f"a valid pose with non-finite values: {pose}")


# ----- interchange files -------------------------------------------------------------------------------
finite = st.floats(-1e4, 1e4, allow_nan=False)
# Integer edges: word sizes, float precision, beyond the float range (JSON and tomllib keep them exact).
BOUNDARY_INTS = st.sampled_from(
    [-1, 2**31, 2**32, 2**53 + 1, 2**63 - 1, 2**63, 2**64, 10**309, -(10**309)]
) | st.integers(-(10**400), 10**400)


@st.composite
def pose_csv(draw: st.DrawFn) -> bytes:
    n = draw(st.integers(1, 4))
    with_valid = draw(st.booleans())
    out = io.StringIO()
    w = csv.writer(out)
    w.writerow(interchange.POSE_COLUMNS + (["valid"] if with_valid else []))
    t = 0.0
    for _ in range(n):
        t += draw(st.floats(0, 1))
        q = [draw(st.floats(-1, 1)) for _ in range(4)]
        norm = math.sqrt(sum(v * v for v in q)) or 1.0
        q = [v / norm for v in q] if any(q) else [1.0, 0.0, 0.0, 0.0]
        row = [f"{t:.6f}", *(f"{v:.9f}" for v in q), *(f"{draw(finite):.5f}" for _ in range(3))]
        w.writerow(row + ([draw(st.sampled_from(["0", "1", ""]))] if with_valid else []))
    return out.getvalue().encode()


@st.composite
def distance_csv(draw: st.DrawFn) -> bytes:
    out = io.StringIO()
    w = csv.writer(out)
    w.writerow(interchange.DISTANCE_COLUMNS)
    t = 0.0
    for _ in range(draw(st.integers(1, 5))):
        t += draw(st.floats(0, 1))
        w.writerow([f"{t:.6f}", draw(st.sampled_from(["", "12.5", "0", "49.99"]) | finite.map(str))])
    return out.getvalue().encode()


JSON_SCALARS = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(),
    BOUNDARY_INTS,
    st.floats(),
    st.text(max_size=10),
)
JSON_VALUES = st.recursive(
    JSON_SCALARS,
    lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=6), c, max_size=4),
    max_leaves=8,
)


def _json_bytes(obj: object) -> bytes:
    return json.dumps(obj).encode()


@st.composite
def tip_json(draw: st.DrawFn) -> bytes:
    element = finite | st.sampled_from([True, None, "1", 10**400, -(10**309), 1e308, 0])
    odd = st.integers(0, 3).map(lambda i: i == 0)  # a quarter of the fields get an odd value
    obj: dict[str, Any] = {"tip_mm": [draw(element if draw(odd) else finite) for _ in range(3)]}
    if draw(st.booleans()):
        obj["time_offset_s"] = draw(element if draw(odd) else st.floats(-1, 1))
    for _ in range(draw(st.integers(0, 2)) if draw(odd) else 0):
        obj[draw(st.sampled_from(["tip_mm", "time_offset_s", "x"]))] = draw(JSON_SCALARS | JSON_VALUES)
    return _json_bytes(obj)


INTERCHANGE_READERS: dict[str, Callable[[Path], object]] = {
    "poses": interchange.read_poses,
    "distances": interchange.read_distances,
    "tip": interchange.read_tip,
}


def interchange_inputs() -> st.SearchStrategy[tuple[str, bytes]]:
    valid = {"poses": pose_csv(), "distances": distance_csv(), "tip": tip_json()}
    return st.sampled_from(sorted(valid)).flatmap(
        lambda kind: st.tuples(
            st.just(kind),
            st.one_of(
                st.binary(max_size=200),
                st.text(max_size=200).map(str.encode),
                JSON_VALUES.map(_json_bytes),
                _maybe_mutated(valid[kind], JSON_ALPHABET if kind == "tip" else CSV_ALPHABET),
                _maybe_mutated(st.sampled_from(list(valid.values())).flatmap(lambda s: s)),
            ),
        )
    )


def check_interchange(x: tuple[str, bytes], ctx: Ctx) -> None:
    kind, data = x
    path = ctx.tmp / f"input-{kind}.csv"
    path.write_bytes(data)
    try:
        INTERCHANGE_READERS[kind](path)
    except UserError as exc:
        ctx.tally.error(kind, exc)
        if not str(exc).startswith(str(path)):
            raise Broken(f"read {kind}: the message does not start with the file name: {exc}") from None
        return
    ctx.tally.ok(kind)


# ----- config ------------------------------------------------------------------------------------------
SECTION_KEYS = {
    "node": ("name",),
    "zenoh": ("mode", "listen", "connect", "config_file"),
    "devices": ("tracker", "probe", "camera"),
    "estimator": (
        "tracker_noise",
        "sigma_d_mm",
        "tip_file",
        "tip_mm",
        "time_offset_s",
        "mode",
        "stop_r95_mm",
        "frame",
    ),
    "latency": ("tracker_s", "probe_s", "camera_s"),
    "recording": ("enabled", "dir"),
}
CONFIG_STRINGS = (
    "",
    "peer",
    "client",
    "router",
    "localize",
    "tracking",
    "optical",
    "camera",
    "tracker",
    "a b",
    "n/1",
    "tcp/127.0.0.1:7447",
    "tcp/",
    "udp/[::1]:7447",
    "ndi:///dev/ttyUSB0",
    "ndi+socket://127.0.0.1:8765",
    "ndi://[",
    "probe+usb://",
    "probe+emu://?scenario=S1",
    "probe+serial://[::1",
    "camera+file:///x.mp4",
    "replay:///r.mcap",
    "http://x",
    "/nonexistent/tip.json",
)
TOML_SCALARS = st.one_of(
    st.text(max_size=12),
    st.sampled_from(CONFIG_STRINGS),
    st.integers(-(2**63), 2**63 - 1),
    BOUNDARY_INTS,  # TOML says 64-bit, but tomllib returns any integer it reads
    st.floats(),
    st.booleans(),
    st.datetimes(),
    st.dates(),
    st.times(),
)
TOML_VALUES = st.recursive(
    TOML_SCALARS,
    lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=6), c, max_size=4),
    max_leaves=6,
)


URL_ALPHABET = b":/[]@?#=&%+.-_0123456789abcdefv6 \x00"


def _near(valid: list[str]) -> st.SearchStrategy[str]:
    """One of `valid`, or one of them after a few byte edits (URLs and endpoints with typos)."""
    edited = st.sampled_from(valid).flatmap(lambda v: mutated(v.encode(), URL_ALPHABET, max_ops=2))
    return st.sampled_from(valid) | edited.map(lambda b: b.decode("utf-8", "replace"))


def _valid_config() -> st.SearchStrategy[dict[str, Any]]:
    num = st.floats(-0.5, 0.5)
    return st.fixed_dictionaries(
        {},
        optional={
            "node": st.fixed_dictionaries({"name": st.sampled_from(["cart1", "or-3"])}),
            "zenoh": st.fixed_dictionaries(
                {"mode": st.sampled_from(["peer", "router"])},
                optional={
                    "listen": st.lists(_near(["tcp/127.0.0.1:7447", "udp/[::1]:7447"]), max_size=2),
                    "connect": st.lists(_near(["tcp/10.0.0.1:7447"]), max_size=2),
                },
            ),
            "devices": st.fixed_dictionaries(
                {},
                optional={
                    "tracker": _near(
                        ["ndi:///dev/ttyUSB0", "ndi+socket://127.0.0.1:8765", "ndi+socket://[::1]:8765"]
                    ),
                    "probe": _near(
                        ["probe+usb://", "probe+emu://?scenario=S1", "probe+serial:///dev/ttyACM0"]
                    ),
                },
            ),
            "estimator": st.fixed_dictionaries(
                {},
                optional={
                    "tip_mm": st.lists(finite, min_size=3, max_size=3),
                    "sigma_d_mm": st.floats(0.01, 20),
                    "mode": st.sampled_from(["localize", "tracking"]),
                    "tracker_noise": st.sampled_from(["optical", "camera"]),
                    "time_offset_s": num,
                    "stop_r95_mm": st.floats(0.01, 50),
                    "frame": st.text(max_size=8),
                },
            ),
            "latency": st.fixed_dictionaries({}, optional=dict.fromkeys(SECTION_KEYS["latency"], num)),
            "recording": st.fixed_dictionaries(
                {}, optional={"enabled": st.booleans(), "dir": st.text(max_size=8)}
            ),
        },
    )


@st.composite
def config_dicts(draw: st.DrawFn) -> dict[str, Any]:
    if draw(st.booleans()):
        return draw(
            st.dictionaries(
                st.sampled_from(sorted(SECTION_KEYS)) | st.text(max_size=6),
                st.dictionaries(st.text(max_size=6), TOML_SCALARS | TOML_VALUES, max_size=4) | TOML_VALUES,
                max_size=6,
            )
        )
    data = copy.deepcopy(draw(_valid_config()))
    for _ in range(draw(st.integers(0, 3))):
        section = draw(st.sampled_from(sorted(SECTION_KEYS)) | st.text(max_size=6))
        op = draw(st.sampled_from(("set", "set", "delete", "replace-table")))
        if op == "replace-table":
            data[section] = draw(TOML_VALUES)
            continue
        table = data.setdefault(section, {})
        if not isinstance(table, dict):
            continue
        key = draw(st.sampled_from(SECTION_KEYS.get(section, ("x",))) | st.text(max_size=6))
        if op == "delete":
            table.pop(key, None)
        else:
            table[key] = draw(TOML_SCALARS | TOML_VALUES)
    return data


def _toml_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    return str(v)  # dates and times: isoformat, close enough to TOML for a fuzzer


def to_toml(data: dict[str, Any]) -> str:
    """A small TOML writer for the fuzzer's configs (tomllib only reads)."""
    lines = []
    for section, table in data.items():
        if isinstance(table, dict):
            lines.append(f"[{json.dumps(section)}]")
            lines += [f"{json.dumps(k)} = {_toml_value(v)}" for k, v in table.items()]
        else:
            lines.insert(0, f"{json.dumps(section)} = {_toml_value(table)}")
    return "\n".join(lines) + "\n"


@st.composite
def toml_texts(draw: st.DrawFn) -> bytes:
    """A config as TOML text; sometimes with one value nested 2..3000 deep (byte edits rarely land a
    bracket run exactly on a value, and a recursive parser has a depth limit)."""
    text = to_toml(draw(config_dicts()))
    if draw(st.booleans()):
        n = draw(st.sampled_from(REPEATS))
        left, right = draw(st.sampled_from([("[", "]"), ("{a = ", "}")]))
        value = left * n + "1" + right * n
        text = f"{draw(st.sampled_from(['deep', 'node']))} = {value}\n" + text
    return text.encode()


def config_inputs() -> st.SearchStrategy[tuple[str, Any]]:
    return st.one_of(
        st.tuples(st.just("parse_config"), config_dicts()),
        st.tuples(
            st.just("load_config"),
            st.one_of(
                st.binary(max_size=200),
                st.text(max_size=200).map(str.encode),
                _maybe_mutated(toml_texts(), TOML_ALPHABET),
            ),
        ),
    )


def check_config(x: tuple[str, Any], ctx: Ctx) -> None:
    kind, data = x
    if kind == "parse_config":
        _attempt(ctx, kind, lambda: config_mod.parse_config(data, "fuzz.toml"), (config_mod.ConfigError,))
        return
    path = ctx.tmp / "seedloc.toml"
    path.write_bytes(data)
    _attempt(ctx, kind, lambda: config_mod.load_config(path), (config_mod.ConfigError,))


# ----- zenoh commands ----------------------------------------------------------------------------------
PIPELINE_STATES = (
    "idle-uncalibrated",
    "localizing",
    "tracking",
    "tip-calibration",
    "time-calibration",
    "idle",
)


def _feed(p: pipeline.Pipeline, seconds: float, scenario_name: str = "S1") -> None:
    """Both streams of an emulated scene, merged by time (as in tests/unit/service/test_pipeline.py)."""
    from seedloc.drivers.scene import scenario

    scene = scenario(scenario_name, 0)
    items = [(scene.pose_sample(k).host_ns, 0, k) for k in range(int(seconds * scene.tracker.rate_hz))]
    items += [(scene.distance_sample(k).host_ns, 1, k) for k in range(int(seconds * scene.distance.rate_hz))]
    for _, kind, k in sorted(items):
        if kind == 0:
            p.on_pose("tracker", scene.pose_sample(k))
        else:
            p.on_distance("probe", scene.distance_sample(k))


@functools.cache
def pipelines() -> dict[str, pipeline.Pipeline]:
    """One pipeline per state, each fed real samples so it has something to lose."""
    from seedloc.drivers.scene import scenario

    tip = scenario("S1", 0).tip_in_marker_mm
    cfg = config_mod.parse_config({"node": {"name": "fuzz"}, "recording": {"enabled": False}})

    def make(calibrated: bool) -> pipeline.Pipeline:
        cal = pipeline.Calibration(tip, 0.0, "fuzz") if calibrated else None
        return pipeline.Pipeline(cfg, cal, wall_offset_s=1.7e9, state_dir=None)

    out = {"idle-uncalibrated": make(False)}
    _feed(out["idle-uncalibrated"], 0.5)
    for state, mode, seconds in (
        ("localizing", "localize", 2.0),
        ("tracking", "tracking", 1.5),
        ("tip-calibration", "tip-calibration", 0.5),
        ("time-calibration", "time-calibration", 0.5),
    ):
        p = make(True)
        p.on_command(pipeline.Command("start", {"mode": mode}, 0))
        _feed(p, seconds)
        out[state] = p
    idle = copy.deepcopy(out["localizing"])
    idle.on_command(pipeline.Command("stop", {}, 0))
    out["idle"] = idle
    return out


def pipeline_snapshot(p: pipeline.Pipeline) -> str:
    """Everything a client or the next sample can observe, as canonical JSON."""
    live = p.live
    return json.dumps(
        {
            "status": p.status(),
            "state": p.state,
            "message": p.message,
            "seq": p.seq,
            "latest": p.latest,
            "calibration": None if p.calibration is None else p.calibration.as_dict(),
            "buffered": [len(p._poses), len(p._dists)],
            "live": None
            if live is None
            else [id(live), live._n_pairs, len(live._raw.distance_t), len(live._raw.pose_t), live._next_dist],
            "last_t": [p._last_pose_t, p._last_distance_t],
        },
        sort_keys=True,
        default=repr,
    )


VALID_PAYLOADS = [b"", b"{}", *(json.dumps({"mode": m}).encode() for m in pipeline.START_MODES)]


def command_inputs() -> st.SearchStrategy[tuple[str, str, Any, dict[str, str] | None]]:
    json_obj = st.dictionaries(
        st.sampled_from(["mode"]) | st.text(max_size=6), JSON_SCALARS | JSON_VALUES, max_size=3
    )
    payload = st.one_of(
        st.none(),
        st.binary(max_size=100),
        JSON_VALUES.map(_json_bytes),
        json_obj.map(_json_bytes),
        st.text(max_size=40),
        _maybe_mutated(st.sampled_from(VALID_PAYLOADS), JSON_ALPHABET),
        _maybe_mutated(json_obj.map(_json_bytes), JSON_ALPHABET),
    )
    params = st.none() | st.dictionaries(
        st.sampled_from(["mode", "x"]) | st.text(max_size=6),
        st.sampled_from(list(pipeline.START_MODES)) | st.text(max_size=12),
        max_size=3,
    )
    verb = st.sampled_from(pipeline.VERBS) | st.text(max_size=16)
    return st.tuples(st.sampled_from(PIPELINE_STATES), verb, payload, params)


def check_command(x: tuple[str, str, Any, dict[str, str] | None], ctx: Ctx) -> None:
    state, verb, payload, params = x
    p = copy.deepcopy(pipelines()[state])
    before = pipeline_snapshot(p)
    errors = (pipeline.CommandError,)
    cmd = _attempt(ctx, "parse_command", lambda: pipeline.parse_command(verb, payload, params, 5), errors)
    done = cmd is not None and _attempt(ctx, f"on_command[{cmd.verb}]", lambda: p.on_command(cmd), errors)
    if done:
        # Carried out: the state may change, but the reply and every message must be sendable as the bus
        # sends them (service/bus.py: strict JSON, no NaN).
        reply, outs = done
        for obj in (reply, *(o.payload for o in outs)):
            try:
                json.dumps(obj, allow_nan=False)
            except (TypeError, ValueError) as exc:
                raise Broken(f"{verb} in {state}: the reply or a message is not strict JSON: {exc}") from None
        return
    if pipeline_snapshot(p) != before:
        raise Broken(f"refused command {verb!r} {payload!r} {params!r} changed the {state} pipeline")


# ----- targets and the runner --------------------------------------------------------------------------
@dataclass(frozen=True)
class Target:
    name: str
    strategy: Callable[[], st.SearchStrategy[Any]]
    check: Callable[[Any, Ctx], None]
    summary: str


TARGETS: dict[str, Target] = {
    t.name: t
    for t in (
        Target("ndi-text", ndi_text_frames, check_ndi_text, "NDI text replies and their parsers"),
        Target("ndi-binary", ndi_binary_frames, check_ndi_binary, "NDI BX/BX2 binary replies"),
        Target("ndi-command", ndi_command_lines, check_ndi_command, "NDI host commands (emulator decode)"),
        Target("probe-codec", probe_codec_inputs, check_probe_codec, "probe codecs: decode and scan"),
        Target("probe-reader", reader_cases, check_probe_reader, "probe FrameReader resynchronisation"),
        Target("interchange", interchange_inputs, check_interchange, "poses/distances CSV, tip JSON"),
        Target("config", config_inputs, check_config, "parse_config dicts, load_config TOML text"),
        Target("command", command_inputs, check_command, "zenoh command payloads into the pipeline"),
        Target("igtl", igtl_streams, check_igtl, "OpenIGTLink framing, CRC, metadata and pose decoding"),
    )
}


@dataclass
class Result:
    target: str
    inputs: int
    seconds: float
    outcomes: Counter[tuple[str, str]]
    failures: dict[str, tuple[str, str]]
    stopped_at_budget: bool = False

    @property
    def by_type(self) -> Counter[str]:
        out: Counter[str] = Counter()
        for (_fn, outcome), n in self.outcomes.items():
            out[outcome] += n
        return out


def _shorten(text: str) -> str:
    """A failing input for the report: long runs of one character as `c<×n>`, then at most 3000 chars."""
    return re.sub(r"(.)\1{15,}", lambda m: f"{m.group(1)}<×{len(m.group(0))}>", text)[:3000]


@contextmanager
def _context(tally: Tally) -> Iterator[Ctx]:
    with tempfile.TemporaryDirectory(prefix="seedloc-fuzz-") as tmp:
        yield Ctx(tally, Path(tmp))


class _OutOfTime(BaseException):
    """Ends a run at its time budget; a BaseException so that hypothesis does not shrink it as a bug."""


def run_target(
    target: Target,
    examples: int,
    *,
    derandomize: bool = False,
    progress: bool = False,
    seconds: float | None = None,
) -> Result:
    """Run one target; undocumented exceptions and broken properties end up in Result.failures.

    With `seconds`, generation stops at that budget (but never while a failure is being shrunk) and the
    result says how many inputs actually ran."""
    tally = Tally()
    t0 = time.monotonic()
    last = [t0]

    with _context(tally) as ctx:

        @settings(
            max_examples=examples,
            deadline=None,
            database=None,
            derandomize=derandomize,
            suppress_health_check=list(HealthCheck),
            report_multiple_bugs=True,
            print_blob=False,
        )
        @given(target.strategy())
        def fuzz(x: Any) -> None:
            if seconds is not None and not tally.failures and time.monotonic() - t0 > seconds:
                raise _OutOfTime
            tally.inputs += 1
            if progress and time.monotonic() - last[0] > 10:
                last[0] = time.monotonic()
                print(
                    f"  {target.name}: {tally.inputs} inputs, {last[0] - t0:.0f} s",
                    file=sys.stderr,
                    flush=True,
                )
            try:
                target.check(x, ctx)
            except Exception as exc:
                # Hypothesis replays the minimal example last, so this keeps the shrunk input.
                tally.failures[type(exc).__name__] = (_shorten(repr(x)), traceback.format_exc(limit=6))
                raise

        if not derandomize:
            # An explicit random seed: the run stays random, and hypothesis does not print a "reproduce
            # this failure" line when the time budget ends it.
            fuzz = seed(random.getrandbits(64))(fuzz)
        stopped = False
        try:
            fuzz()
        except _OutOfTime:
            stopped = True
        except Exception:  # every failure is already in tally.failures, with its input
            if not tally.failures:
                raise
    return Result(target.name, tally.inputs, time.monotonic() - t0, tally.outcomes, tally.failures, stopped)
