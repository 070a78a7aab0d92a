"""OpenIGTLink framing without I/O: header and body checks, a stream reader, pose decoding.

The wire format (openigtlink.org, protocol v2/v3): a 58-byte big-endian header — header version (uint16),
type (12 bytes), device name (20 bytes), timestamp (uint32 seconds + uint32 fraction of 2^-32 s), body
size (uint64), CRC-64 ECMA-182 of the body (uint64) — then the body. Header version 2 starts the body
with an extended header (its size, the metadata header and body sizes, a message id) and ends it with
the metadata (key/value strings). Everything here raises ProtocolError for input that does not parse, so
a server can drop a bad peer and a pose source can report a device fault; nothing else escapes
(benchmarks/fuzz.py checks that).

Packing is left to pyigtl's message classes; this module shares only their CRC function.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field

from pyigtl.messages import CRC64

from seedloc.drivers.base import ProtocolError
from seedloc.estimator.geometry import matrix_to_quat

HEADER = struct.Struct(">H12s20sIIQQ")
HEADER_SIZE = HEADER.size  # 58
EXTENDED_HEADER = struct.Struct(">HHII")
METADATA_ENTRY = struct.Struct(">HHI")
# A pose source may see video on the same connection (an IMAGE of a few MB); anything near the uint64
# range is a corrupt or hostile header. Servers use a much smaller limit for what clients send them.
MAX_BODY_BYTES = 64 * 1024 * 1024
DEVICE_NAME_BYTES = 20

# The message types of OpenIGTLink v3 (and their query/stream-control forms), so that a header whose
# type field is garbage is told from a type we merely do not use.
BASE_TYPES = frozenset(
    {
        "TRANSFORM",
        "POSITION",
        "QTRANS",
        "IMAGE",
        "IMGMETA",
        "LBMETA",
        "COLORT",
        "STATUS",
        "CAPABILITY",
        "POINT",
        "TRAJ",
        "TDATA",
        "QTDATA",
        "SENSOR",
        "STRING",
        "NDARRAY",
        "POLYDATA",
        "BIND",
        "COMMAND",
        "VIDEO",
        "VIDEOMETA",
        "SENSORDATA",
    }
)
CONTROL_PREFIXES = ("GET_", "STT_", "STP_", "RTS_")


def known_type(name: str) -> bool:
    return name in BASE_TYPES or any(
        name.startswith(p) and name[len(p) :] in BASE_TYPES for p in CONTROL_PREFIXES
    )


@dataclass(frozen=True)
class Header:
    version: int
    type: str
    device: str
    timestamp_s: float  # seconds since 1970 as the sender stamped it (0 when it did not)
    body_size: int
    crc: int


@dataclass(frozen=True)
class Message:
    header: Header
    content: bytes  # the body without extended header and metadata
    metadata: dict[str, str] = field(default_factory=dict)
    message_id: int = 0


def _text(raw: bytes, what: str) -> str:
    text = raw.split(b"\0", 1)[0]
    if not all(32 <= b < 127 for b in text):
        raise ProtocolError(f"OpenIGTLink {what} {raw!r} is not printable ASCII")
    return text.decode("ascii")


def parse_header(raw: bytes, max_body_bytes: int = MAX_BODY_BYTES) -> Header:
    """The 58-byte header; ProtocolError for a wrong length, version, type, name or an absurd body size."""
    if len(raw) != HEADER_SIZE:
        raise ProtocolError(f"OpenIGTLink header is {len(raw)} bytes, expected {HEADER_SIZE}")
    version, mtype, device, sec, frac, size, crc = HEADER.unpack(raw)
    if version not in (1, 2):
        raise ProtocolError(f"OpenIGTLink header version {version} (1 and 2 are defined)")
    type_name = _text(mtype, "type")
    if not known_type(type_name):
        raise ProtocolError(f"OpenIGTLink message type {type_name!r} is not an OpenIGTLink type")
    name = _text(device, "device name")
    if size > max_body_bytes:
        raise ProtocolError(
            f"OpenIGTLink {type_name} body of {size} bytes exceeds the {max_body_bytes}-byte limit"
        )
    return Header(version, type_name, name, sec + frac / 2**32, size, crc)


def parse_body(header: Header, body: bytes) -> Message:
    """Check the CRC and split a version-2 body into content, metadata and message id."""
    if len(body) != header.body_size:
        raise ProtocolError(
            f"OpenIGTLink {header.type} body is {len(body)} bytes, header says {header.body_size}"
        )
    crc = CRC64(body)
    if crc != header.crc:
        raise ProtocolError(
            f"OpenIGTLink {header.type} {header.device!r}: bad CRC {crc:#018x}, header says {header.crc:#018x}"
        )
    if header.version == 1:
        return Message(header, body)
    if len(body) < EXTENDED_HEADER.size:
        raise ProtocolError(
            f"OpenIGTLink {header.type}: a version-2 body of {len(body)} bytes has no extended header"
        )
    ext_size, meta_header_size, meta_size, message_id = EXTENDED_HEADER.unpack_from(body)
    tail = meta_header_size + meta_size
    if ext_size < EXTENDED_HEADER.size or ext_size + tail > len(body):
        raise ProtocolError(
            f"OpenIGTLink {header.type}: extended header ({ext_size} B) and metadata ({tail} B) exceed the body ({len(body)} B)"
        )
    content = body[ext_size : len(body) - tail]
    metadata = _metadata(body[len(body) - tail :], meta_header_size) if tail else {}
    return Message(header, content, metadata, message_id)


def _metadata(raw: bytes, header_size: int) -> dict[str, str]:
    if header_size < 2:
        raise ProtocolError(f"OpenIGTLink metadata header of {header_size} bytes has no entry count")
    (count,) = struct.unpack_from(">H", raw)
    if 2 + count * METADATA_ENTRY.size != header_size:
        raise ProtocolError(f"OpenIGTLink metadata: {count} entries do not fill a {header_size}-byte header")
    out: dict[str, str] = {}
    pos = header_size
    for i in range(count):
        key_size, _encoding, value_size = METADATA_ENTRY.unpack_from(raw, 2 + i * METADATA_ENTRY.size)
        if pos + key_size + value_size > len(raw):
            raise ProtocolError(f"OpenIGTLink metadata entry {i} runs past the end of the body")
        key = raw[pos : pos + key_size].decode("utf-8", "replace")
        pos += key_size
        out[key] = raw[pos : pos + value_size].decode("utf-8", "replace")
        pos += value_size
    return out


class MessageReader:
    """Frames a byte stream into Messages.

    OpenIGTLink has no resynchronisation marker, so a ProtocolError ends the stream: the owner drops the
    connection. The messages that came before the bad one in the same `feed` are still returned, with
    the error kept in `error`; the owner handles them, then raises it. A later `feed` raises it too."""

    def __init__(self, max_body_bytes: int = MAX_BODY_BYTES) -> None:
        self.max_body_bytes = max_body_bytes
        self.error: ProtocolError | None = None
        self._buf = bytearray()
        self._header: Header | None = None

    @property
    def pending(self) -> int:
        """Bytes of an incomplete message held."""
        return len(self._buf)

    def feed(self, data: bytes) -> list[Message]:
        if self.error is not None:
            raise self.error
        self._buf += data
        out: list[Message] = []
        try:
            self._frame(out)
        except ProtocolError as exc:
            self.error = exc
            if not out:
                raise
        return out

    def _frame(self, out: list[Message]) -> None:
        while True:
            if self._header is None:
                if len(self._buf) < HEADER_SIZE:
                    return
                self._header = parse_header(bytes(self._buf[:HEADER_SIZE]), self.max_body_bytes)
                del self._buf[:HEADER_SIZE]
            if len(self._buf) < self._header.body_size:
                return
            size = self._header.body_size
            body = bytes(self._buf[:size])
            del self._buf[:size]
            header, self._header = self._header, None
            out.append(parse_body(header, body))


# ----- poses --------------------------------------------------------------------------------------------
TRANSFORM_CONTENT = struct.Struct(">12f")
POSITION_SIZES = (12, 24, 28)  # position only; with qx qy qz (w implied); with qx qy qz w


@dataclass(frozen=True)
class Pose:
    """A pose as the sender gave it: rotation as a scalar-first unit quaternion, translation in mm."""

    q_wxyz: tuple[float, float, float, float]
    p_mm: tuple[float, float, float]
    valid: bool  # false: non-finite values, or the sender marked it invalid (metadata TransformStatus)


def decode_pose(msg: Message) -> Pose:
    """A TRANSFORM or POSITION message as a pose; ProtocolError for another type or a wrong size."""
    status = msg.metadata.get("TransformStatus", "OK").strip().upper()
    if msg.header.type == "TRANSFORM":
        if len(msg.content) != TRANSFORM_CONTENT.size:
            raise ProtocolError(
                f"TRANSFORM content is {len(msg.content)} bytes, expected {TRANSFORM_CONTENT.size}"
            )
        v = TRANSFORM_CONTENT.unpack(msg.content)
        # Columns of the rotation first (R11 R21 R31, R12 ...), then the translation.
        r = ((v[0], v[3], v[6]), (v[1], v[4], v[7]), (v[2], v[5], v[8]))
        p = (v[9], v[10], v[11])
        finite = all(math.isfinite(x) for x in v)
        ok = finite and _is_rotation(r)
        q = _quat(r) if ok else (math.nan,) * 4
    elif msg.header.type == "POSITION":
        n = len(msg.content)
        if n not in POSITION_SIZES:
            raise ProtocolError(f"POSITION content is {n} bytes, expected one of {POSITION_SIZES}")
        v = struct.unpack(f">{n // 4}f", msg.content)
        p = (v[0], v[1], v[2])
        if n == 12:
            qx, qy, qz, qw = 0.0, 0.0, 0.0, 1.0
        elif n == 24:
            qx, qy, qz = v[3], v[4], v[5]
            qw = math.sqrt(max(0.0, 1.0 - qx * qx - qy * qy - qz * qz))
        else:
            qx, qy, qz, qw = v[3], v[4], v[5], v[6]
        norm = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        finite = all(math.isfinite(x) for x in v) and math.isfinite(norm)
        ok = finite and abs(norm - 1.0) < 1e-3
        q = (qw / norm, qx / norm, qy / norm, qz / norm) if ok else (math.nan,) * 4
    else:
        raise ProtocolError(f"{msg.header.type} is not a pose message (TRANSFORM or POSITION)")
    valid = ok and status == "OK"
    if not valid:
        p = (math.nan, math.nan, math.nan)
        q = (math.nan,) * 4
    return Pose(q, p, valid)


def _is_rotation(r: tuple[tuple[float, float, float], ...]) -> bool:
    """Orthonormal with det +1 to float32 precision (a scaled or sheared matrix is not a pose)."""
    for i in range(3):
        for j in range(3):
            dot = sum(r[k][i] * r[k][j] for k in range(3))
            if abs(dot - (1.0 if i == j else 0.0)) > 1e-3:
                return False
    det = (
        r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1])
        - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
        + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0])
    )
    return det > 0


def _quat(r: tuple[tuple[float, float, float], ...]) -> tuple[float, float, float, float]:
    w, x, y, z = (float(v) for v in matrix_to_quat(r))
    return (w, x, y, z)
