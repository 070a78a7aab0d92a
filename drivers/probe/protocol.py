"""Seed-probe frame codecs: pure bytes <-> `Frame`, no I/O, no clock.

The probe's real wire format is not public (reference/probe-usb.md §1.1), so the format is a pluggable
codec chosen by the device URL (`codec=`), and the default below is an *assumption*, documented in
docs/probe-protocol.md. Every codec turns one frame into bytes and back, and finds frames in a byte
stream (USB transfers or a serial port), so the same codec serves `probe+usb://`, `probe+serial://` and
the emulator.

Default codec "sp16", one 16-byte little-endian frame per reading:

    offset size  field
    0      2     magic b"SP"
    2      1     format version, 1
    3      1     status bits (STATUS_*)
    4      2     u16 sequence number, +1 per reading, wraps at 65536
    6      4     u32 device time in microseconds, wraps after ~71.6 min
    10     2     u16 distance in 0.01 mm (0 .. 655.34 mm); 0xFFFF = no reading (with STATUS_NO_READING)
    12     2     reserved, sent as 0, ignored
    14     2     CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF) of bytes 0..13

Alternative codec "ascii", one line per reading, for probes that print text over CDC-ACM:
`$SP,<seq>,<device_us>,<d_mm with 2 decimals | ->,<status hex>*<XOR of the bytes between $ and * as 2 hex>`
then CR LF.
"""

from __future__ import annotations

import binascii
import math
import re
import struct
from dataclasses import dataclass
from typing import ClassVar, Protocol

from seedloc.drivers.base import DeviceConfigError, ProtocolError
from seedloc.drivers.clock import CounterUnwrapper

# Status bits (one byte). Bits 5..7 are reserved and passed through in DistanceSample.status_bits.
STATUS_NO_READING = 0x01  # seed beyond range (~50 mm): no distance, never 0 or 50
STATUS_NEAR_FIELD = 0x02  # closer than the dipole model holds (a few mm); distance less certain
STATUS_OVERRUN = 0x04  # the device dropped readings before this one (its FIFO overflowed)
STATUS_SENSOR_FAULT = 0x08  # the probe reports a sensor problem; distance may be None
STATUS_LOW_BATTERY = 0x10

# The assumed USB identity: placeholders (the pid.codes test VID:PID) until the manufacturer publishes
# the research interface's IDs; the driver, the emulator and systemd/60-seedloc-probe.rules use them.
DEFAULT_VID = 0x1209
DEFAULT_PID = 0x0001

SEQ_MOD = 1 << 16
DEVICE_US_MOD = 1 << 32


class FrameError(ProtocolError):
    """Bytes that are not a valid frame of the selected codec; `raw` keeps the evidence."""

    def __init__(self, message: str, raw: bytes = b"") -> None:
        super().__init__(message)
        self.raw = bytes(raw)


@dataclass(frozen=True, slots=True)
class Frame:
    """One reading as the probe sends it.

    seq: 16-bit sequence number; device_us: 32-bit device clock in µs; d_mm: tip-to-seed distance in mm,
    None for "no reading"; status: STATUS_* bits.
    """

    seq: int
    device_us: int
    d_mm: float | None
    status: int = 0

    @property
    def no_reading(self) -> bool:
        return self.d_mm is None


class FrameCodec(Protocol):
    """What a wire format provides. Codecs are stateless; `FrameReader` keeps the stream state."""

    name: str
    nominal_size: int  # bytes of a typical frame, to count damaged frames in a run of junk

    def encode(self, frame: Frame) -> bytes:
        """The bytes of one frame. Raises ValueError for a frame the format cannot carry."""
        ...

    def decode(self, raw: bytes) -> Frame:
        """Exactly one frame. Raises FrameError, and nothing else, for any other bytes."""
        ...

    def scan(self, buf: bytes | bytearray, start: int) -> tuple[int, int]:
        """Where the next candidate frame in buf[start:] is: (offset, length).

        length 0 means "no complete candidate yet": keep bytes from offset on and wait for more.
        The reader calls `decode` on the candidate and resynchronises one byte later if it fails.
        """
        ...


class SP16Codec:
    """The assumed default binary format (module docstring)."""

    name: str = "sp16"
    nominal_size: int = 16
    MAGIC: ClassVar[bytes] = b"SP"
    VERSION: ClassVar[int] = 1
    SIZE: ClassVar[int] = 16
    NO_DISTANCE: ClassVar[int] = 0xFFFF
    LSB_MM: ClassVar[float] = 0.01
    _BODY = struct.Struct("<2sBBHIHH")

    def encode(self, frame: Frame) -> bytes:
        if frame.d_mm is None:
            raw_d = self.NO_DISTANCE
            status = frame.status | STATUS_NO_READING
        else:
            if not math.isfinite(frame.d_mm) or frame.d_mm < 0:
                raise ValueError(f"distance {frame.d_mm!r} mm is not a non-negative number")
            raw_d = round(frame.d_mm / self.LSB_MM)
            if raw_d >= self.NO_DISTANCE:
                raise ValueError(f"distance {frame.d_mm} mm exceeds the sp16 range (655.34 mm)")
            status = frame.status & ~STATUS_NO_READING
        body = self._BODY.pack(
            self.MAGIC,
            self.VERSION,
            status & 0xFF,
            frame.seq % SEQ_MOD,
            frame.device_us % DEVICE_US_MOD,
            raw_d,
            0,
        )
        return body + struct.pack("<H", binascii.crc_hqx(body, 0xFFFF))

    def decode(self, raw: bytes) -> Frame:
        raw = bytes(raw)
        if len(raw) != self.SIZE:
            raise FrameError(f"sp16 frame is {self.SIZE} bytes, got {len(raw)}", raw)
        magic, version, status, seq, device_us, raw_d, _reserved = self._BODY.unpack_from(raw)
        if magic != self.MAGIC:
            raise FrameError(f"bad magic {magic.hex()}", raw)
        (crc,) = struct.unpack_from("<H", raw, 14)
        if crc != binascii.crc_hqx(raw[:14], 0xFFFF):
            raise FrameError("CRC mismatch", raw)
        if version != self.VERSION:
            raise FrameError(f"unsupported sp16 version {version}", raw)
        # The flag and the sentinel must agree: a disagreement means a firmware or decoding mismatch,
        # and a made-up distance is worse than a dropped frame.
        if (raw_d == self.NO_DISTANCE) != bool(status & STATUS_NO_READING):
            raise FrameError("no-reading flag and distance sentinel disagree", raw)
        d_mm = None if raw_d == self.NO_DISTANCE else raw_d * self.LSB_MM
        return Frame(seq=seq, device_us=device_us, d_mm=d_mm, status=status)

    def scan(self, buf: bytes | bytearray, start: int) -> tuple[int, int]:
        i = buf.find(self.MAGIC, start)
        if i < 0:
            # A trailing b"S" may be the first half of the next magic.
            keep = len(buf) - 1 if buf.endswith(self.MAGIC[:1]) else len(buf)
            return max(keep, start), 0
        if len(buf) - i < self.SIZE:
            return i, 0
        return i, self.SIZE


class AsciiCodec:
    """A line format, for a probe that prints readings as text (module docstring)."""

    name: str = "ascii"
    nominal_size: int = 36
    MAX_LINE: ClassVar[int] = 64
    _LINE = re.compile(
        rb"\$(SP,(\d{1,5}),(\d{1,10}),(-|\d{1,3}\.\d{2}),([0-9A-Fa-f]{2}))\*([0-9A-Fa-f]{2})\r\n"
    )

    def encode(self, frame: Frame) -> bytes:
        if frame.d_mm is None:
            d = "-"
            status = frame.status | STATUS_NO_READING
        else:
            if not math.isfinite(frame.d_mm) or not 0 <= frame.d_mm < 999.995:
                raise ValueError(f"distance {frame.d_mm!r} mm is outside the ascii range 0..999.99")
            d = f"{frame.d_mm:.2f}"
            status = frame.status & ~STATUS_NO_READING
        body = f"SP,{frame.seq % SEQ_MOD},{frame.device_us % DEVICE_US_MOD},{d},{status & 0xFF:02X}".encode()
        return b"$" + body + b"*" + f"{_xor(body):02X}".encode() + b"\r\n"

    def decode(self, raw: bytes) -> Frame:
        raw = bytes(raw)
        m = self._LINE.fullmatch(raw)
        if m is None:
            raise FrameError("not an ascii probe line", raw)
        body, seq_s, us_s, d_s, status_s, sum_s = m.groups()
        if _xor(body) != int(sum_s, 16):
            raise FrameError("checksum mismatch", raw)
        seq, device_us, status = int(seq_s), int(us_s), int(status_s, 16)
        if seq >= SEQ_MOD or device_us >= DEVICE_US_MOD:
            raise FrameError("sequence or device time out of range", raw)
        if (d_s == b"-") != bool(status & STATUS_NO_READING):
            raise FrameError("no-reading flag and distance disagree", raw)
        d_mm = None if d_s == b"-" else float(d_s)
        return Frame(seq=seq, device_us=device_us, d_mm=d_mm, status=status)

    def scan(self, buf: bytes | bytearray, start: int) -> tuple[int, int]:
        i = buf.find(b"$", start)
        if i < 0:
            return len(buf), 0
        end = buf.find(b"\n", i, i + self.MAX_LINE)
        if end < 0:
            if len(buf) - i >= self.MAX_LINE:
                return i, self.MAX_LINE  # too long to be a line: let decode reject it, then resync
            return i, 0
        return i, end + 1 - i


def _xor(data: bytes) -> int:
    out = 0
    for b in data:
        out ^= b
    return out


CODECS: dict[str, type[SP16Codec | AsciiCodec]] = {"sp16": SP16Codec, "ascii": AsciiCodec}


def codec_by_name(name: str) -> FrameCodec:
    """The codec a URL's `codec=` option names; DeviceConfigError lists the known ones."""
    try:
        return CODECS[name]()
    except KeyError:
        raise DeviceConfigError(f"unknown probe codec {name!r}; known: {', '.join(CODECS)}") from None


class FrameReader:
    """Finds frames in a byte stream fed in arbitrary chunks; rejects and counts corrupt ones.

    `corrupt` estimates damaged frames: a run of rejected bytes between two good frames counts as its
    length in frames of `codec.nominal_size` bytes, rounded up. So one damaged frame counts once, however
    many positions the resynchronisation tried, and a stretch of garbage counts about as many frames as it
    replaced. `consecutive_corrupt` is the same count since the last good frame (a long run means the
    wrong codec or a broken link). `last_error` keeps the latest FrameError (with its bytes) for the log.
    """

    def __init__(self, codec: FrameCodec, max_buffer: int = 4096) -> None:
        self.codec = codec
        self.corrupt = 0
        self.consecutive_corrupt = 0
        self.last_error: FrameError | None = None
        self._buf = bytearray()
        self._max_buffer = max_buffer
        self._run_bytes = 0  # rejected bytes since the last good frame

    def reset(self) -> None:
        """Forget buffered bytes (a new connection); the counters stay."""
        self._buf.clear()
        self._run_bytes = 0
        self.consecutive_corrupt = 0

    def feed(self, data: bytes) -> list[Frame]:
        buf = self._buf
        buf += data
        frames: list[Frame] = []
        pos = 0
        while True:
            offset, length = self.codec.scan(buf, pos)
            if offset > pos:
                self._junk(offset - pos, FrameError("bytes outside any frame", bytes(buf[pos:offset])))
            pos = offset
            if length == 0:
                break
            raw = bytes(buf[pos : pos + length])
            try:
                frames.append(self.codec.decode(raw))
            except FrameError as exc:
                self._junk(1, exc)
                pos += 1
                continue
            pos += length
            self._run_bytes = 0
            self.consecutive_corrupt = 0
        del buf[:pos]
        if len(buf) > self._max_buffer:
            # Cannot happen with a sane codec; bound memory anyway.
            self._junk(len(buf), FrameError("frame buffer overflow", bytes(buf[:64])))
            buf.clear()
        return frames

    def _junk(self, nbytes: int, exc: FrameError) -> None:
        self.last_error = exc
        size = self.codec.nominal_size
        before = -(-self._run_bytes // size)
        self._run_bytes += nbytes
        added = -(-self._run_bytes // size) - before
        self.corrupt += added
        self.consecutive_corrupt += added


class SeqUnwrapper:
    """Extends the 16-bit sequence number to a counter that keeps increasing across wraps.

    A jump forward of less than half the range is a gap (readings lost, e.g. while unplugged); anything
    else looks backwards and is taken as a device restart: counting goes on from the new value in the
    next epoch of 2^16, so the counter never decreases and `counter % 65536 == seq` always holds. Keep
    one unwrapper across re-opens of the same device.
    """

    def __init__(self) -> None:
        self._u = CounterUnwrapper(SEQ_MOD)
        self.restarts = 0

    @property
    def counter(self) -> int:
        return self._u.value if self._u.last is not None else -1

    @property
    def lost(self) -> int:
        return self._u.lost

    def __call__(self, seq: int) -> int:
        u = self._u
        first = u.last is None
        step = u.update(seq)
        if first:
            u.value = seq
        elif not step:  # backwards, or the same number again: the device started over
            self.restarts += 1
            u.value = (u.value // SEQ_MOD + 1) * SEQ_MOD + seq
        return u.value
