"""Probe frame codecs: round trips, the documented byte layout, rejection of damage, stream framing."""

from __future__ import annotations

import binascii
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from seedloc.drivers.base import DeviceConfigError, ProtocolError
from seedloc.drivers.probe.protocol import (
    CODECS,
    STATUS_NO_READING,
    STATUS_OVERRUN,
    AsciiCodec,
    Frame,
    FrameError,
    FrameReader,
    SeqUnwrapper,
    SP16Codec,
    codec_by_name,
)

distances = st.one_of(st.none(), st.floats(min_value=0.0, max_value=655.34, allow_nan=False))
frames = st.builds(
    Frame,
    seq=st.integers(0, 0xFFFF),
    device_us=st.integers(0, 0xFFFFFFFF),
    d_mm=distances,
    status=st.integers(0, 0xFF),
)
ascii_frames = st.builds(
    Frame,
    seq=st.integers(0, 0xFFFF),
    device_us=st.integers(0, 0xFFFFFFFF),
    d_mm=st.one_of(st.none(), st.floats(min_value=0.0, max_value=999.99, allow_nan=False)),
    status=st.integers(0, 0xFF),
)


def _expected(frame: Frame, lsb: float) -> Frame:
    """What a frame decodes to: distance quantised, the no-reading bit set exactly when d is None."""
    if frame.d_mm is None:
        return Frame(frame.seq, frame.device_us, None, frame.status | STATUS_NO_READING)
    return Frame(frame.seq, frame.device_us, frame.d_mm, frame.status & ~STATUS_NO_READING)


@given(frames)
def test_sp16_round_trip(frame: Frame) -> None:
    codec = SP16Codec()
    raw = codec.encode(frame)
    assert len(raw) == 16
    got = codec.decode(raw)
    want = _expected(frame, 0.01)
    assert (got.seq, got.device_us, got.status) == (want.seq, want.device_us, want.status)
    if frame.d_mm is None:
        assert got.d_mm is None
    else:
        assert got.d_mm is not None
        assert abs(got.d_mm - frame.d_mm) <= 0.005 + 1e-9
    assert codec.encode(got) == raw  # decoded frames re-encode to the same bytes


@given(ascii_frames)
def test_ascii_round_trip(frame: Frame) -> None:
    codec = AsciiCodec()
    raw = codec.encode(frame)
    assert raw.startswith(b"$SP,")
    assert raw.endswith(b"\r\n")
    got = codec.decode(raw)
    assert (got.seq, got.device_us) == (frame.seq, frame.device_us)
    assert bool(got.status & STATUS_NO_READING) == (frame.d_mm is None)
    if frame.d_mm is None:
        assert got.d_mm is None
    else:
        assert got.d_mm is not None
        assert abs(got.d_mm - frame.d_mm) <= 0.005 + 1e-9


def test_sp16_layout_is_the_documented_one() -> None:
    raw = SP16Codec().encode(Frame(seq=0x1234, device_us=0x89ABCDEF, d_mm=23.45, status=STATUS_OVERRUN))
    body = b"SP" + bytes([1, STATUS_OVERRUN]) + struct.pack("<HIHH", 0x1234, 0x89ABCDEF, 2345, 0)
    assert raw == body + struct.pack("<H", binascii.crc_hqx(body, 0xFFFF))
    # CRC-16/CCITT-FALSE check value, so another implementation can verify it agrees.
    assert binascii.crc_hqx(b"123456789", 0xFFFF) == 0x29B1


def test_sp16_no_reading_uses_flag_and_sentinel() -> None:
    raw = SP16Codec().encode(Frame(seq=1, device_us=2, d_mm=None))
    assert raw[3] & STATUS_NO_READING
    assert raw[10:12] == b"\xff\xff"
    assert SP16Codec().decode(raw).d_mm is None


def _with_crc(body: bytes) -> bytes:
    return body + struct.pack("<H", binascii.crc_hqx(body, 0xFFFF))


@pytest.mark.parametrize(
    ("raw", "message"),
    [
        (b"SP" + bytes(14), "CRC"),
        (_with_crc(b"XP" + bytes(12)), "magic"),
        (_with_crc(b"SP" + bytes([2, 0]) + bytes(10)), "version"),
        (_with_crc(b"SP" + bytes([1, STATUS_NO_READING]) + bytes(10)), "disagree"),
        (_with_crc(b"SP" + bytes([1, 0]) + bytes(6) + b"\xff\xff" + bytes(2)), "disagree"),
        (b"SP", "16 bytes"),
    ],
)
def test_sp16_rejects(raw: bytes, message: str) -> None:
    with pytest.raises(FrameError, match=message) as info:
        SP16Codec().decode(raw)
    assert info.value.raw == raw
    assert isinstance(info.value, ProtocolError)


def test_encode_refuses_what_the_format_cannot_carry() -> None:
    with pytest.raises(ValueError, match="range"):
        SP16Codec().encode(Frame(0, 0, 700.0))
    with pytest.raises(ValueError, match="non-negative"):
        SP16Codec().encode(Frame(0, 0, float("nan")))
    with pytest.raises(ValueError, match="range"):
        AsciiCodec().encode(Frame(0, 0, -1.0))


@pytest.mark.parametrize("name", sorted(CODECS))
@settings(max_examples=300)
@given(data=st.binary(max_size=80))
def test_decode_arbitrary_bytes_raises_only_frame_error(name: str, data: bytes) -> None:
    codec = codec_by_name(name)
    try:
        frame = codec.decode(data)
    except FrameError:
        return
    assert 0 <= frame.seq <= 0xFFFF
    assert frame.d_mm is None or frame.d_mm >= 0


@pytest.mark.parametrize("name", sorted(CODECS))
@settings(max_examples=200)
@given(junk=st.lists(st.binary(max_size=40), max_size=8))
def test_reader_never_raises_on_arbitrary_chunks(name: str, junk: list[bytes]) -> None:
    reader = FrameReader(codec_by_name(name))
    for chunk in junk:
        for f in reader.feed(chunk):
            assert 0 <= f.seq <= 0xFFFF


@pytest.mark.parametrize("name", sorted(CODECS))
@settings(max_examples=150)
@given(
    seqs=st.lists(st.integers(0, 0xFFFF), min_size=1, max_size=12),
    cuts=st.lists(st.integers(0, 400), max_size=10),
)
def test_reader_is_independent_of_chunking(name: str, seqs: list[int], cuts: list[int]) -> None:
    codec = codec_by_name(name)
    stream = b"".join(codec.encode(Frame(s, s * 1000, (s % 500) / 10 if s % 7 else None)) for s in seqs)
    reader = FrameReader(codec)
    got: list[Frame] = []
    prev = 0
    for cut in sorted({min(c, len(stream)) for c in cuts} | {len(stream)}):
        got += reader.feed(stream[prev:cut])
        prev = cut
    assert [f.seq for f in got] == seqs
    assert reader.corrupt == 0


@pytest.mark.parametrize("name", sorted(CODECS))
@given(junk=st.binary(min_size=1, max_size=60))
def test_reader_resynchronises_after_junk(name: str, junk: bytes) -> None:
    codec = codec_by_name(name)
    good = [codec.encode(Frame(s, s, 12.5)) for s in range(3)]
    reader = FrameReader(codec)
    got = reader.feed(good[0] + junk + good[1] + good[2])
    seqs = [f.seq for f in got if f.device_us == f.seq and f.d_mm == 12.5]
    # All three good frames are found whatever the junk; the junk counts as at most its length in frames.
    assert seqs == [0, 1, 2]
    assert reader.corrupt <= -(-len(junk) // codec.nominal_size)


def test_one_damaged_frame_counts_once_and_the_next_is_found() -> None:
    codec = SP16Codec()
    raws = [bytearray(codec.encode(Frame(s, s * 22222, 20.0 + s))) for s in range(5)]
    raws[2][5] ^= 0xFF
    reader = FrameReader(codec)
    got = reader.feed(b"".join(raws))
    assert [f.seq for f in got] == [0, 1, 3, 4]
    assert reader.corrupt == 1
    assert reader.consecutive_corrupt == 0
    assert isinstance(reader.last_error, FrameError)


def test_consecutive_corrupt_counts_damaged_frames_since_the_last_good_one() -> None:
    codec = SP16Codec()
    reader = FrameReader(codec)
    good = codec.encode(Frame(1, 1, 1.0))
    bad = bytearray(good)
    bad[14] ^= 1
    reader.feed(bytes(bad) + good + bytes(bad) + bytes(bad) + good + bytes(bad))
    assert reader.corrupt == 4
    assert reader.consecutive_corrupt == 1
    reader.feed(bytes(bad) * 3)
    assert reader.consecutive_corrupt == 4  # damaged frames back to back each count


def test_unknown_codec_is_a_config_error() -> None:
    with pytest.raises(DeviceConfigError, match="sp16"):
        codec_by_name("nope")


def test_seq_unwrapper_wraps_counts_gaps_and_restarts() -> None:
    u = SeqUnwrapper()
    assert [u(s) for s in (65533, 65534, 65535, 0, 1)] == [65533, 65534, 65535, 65536, 65537]
    assert u(4) == 65540
    assert u.lost == 2
    assert u(3) == 2 * 65536 + 3  # backwards: a device restart, the counter still increases
    assert u.restarts == 1
    assert all(c % 65536 == s for c, s in [(u(10), 10), (u(11), 11)])
