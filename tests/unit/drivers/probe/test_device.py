"""ProbeDevice's own policy over a scripted byte link: framing across reads, corrupt runs, staleness."""

from __future__ import annotations

import collections

import pytest

from seedloc.drivers.base import DeviceTimeout, ProtocolError
from seedloc.drivers.probe.protocol import Frame, SP16Codec
from seedloc.drivers.probe.usb import ProbeDevice


class ScriptedLink:
    """A Link that returns the given chunks, then nothing."""

    description = "scripted"

    def __init__(self, chunks: list[bytes]) -> None:
        self.chunks = collections.deque(chunks)
        self.counters: dict[str, int] = {"opens": 0}

    def open(self) -> None:
        self.counters["opens"] += 1

    def read_chunk(self, timeout_s: float) -> bytes:
        return self.chunks.popleft() if self.chunks else b""

    def close(self) -> None:
        pass


CODEC = SP16Codec()


def _frame(seq: int, d_mm: float | None = 20.0) -> bytes:
    return CODEC.encode(Frame(seq, seq * 22222, d_mm))


def _bad(seq: int) -> bytes:
    raw = bytearray(_frame(seq))
    raw[8] ^= 0x40
    return bytes(raw)


def test_a_frame_split_across_reads() -> None:
    raw = _frame(7) + _frame(8)
    dev = ProbeDevice("scripted://", ScriptedLink([raw[:5], raw[5:20], raw[20:]]), CODEC)
    with dev:
        got = dev.read(0.01) + dev.read(0.01)
    assert [s.counter for s in got] == [7, 8]
    assert dev.stats.corrupt == 0


def test_good_frames_before_a_damaged_run_are_delivered_then_it_raises() -> None:
    chunks = [_frame(1) + _frame(2) + b"".join(_bad(s) for s in range(3, 8)), _bad(8)]
    dev = ProbeDevice("scripted://", ScriptedLink(chunks), CODEC, max_corrupt=5)
    with dev:
        assert [s.counter for s in dev.read(0.01)] == [1, 2]
        with pytest.raises(ProtocolError, match="corrupt frames in a row"):
            dev.read(0.01)
    assert dev.stats.corrupt == 6
    assert dev.stats.errors == 1


def test_no_reading_is_none_and_counted() -> None:
    dev = ProbeDevice("scripted://", ScriptedLink([_frame(1, None) + _frame(2, 49.99)]), CODEC)
    with dev:
        got = dev.read(0.01)
    assert [s.d_mm for s in got] == [None, pytest.approx(49.99)]
    assert dev.stats.no_reading == 1


def test_silence_becomes_a_timeout_after_stale_s() -> None:
    dev = ProbeDevice("scripted://", ScriptedLink([_frame(1)]), CODEC, stale_s=0.05)
    with dev:
        assert len(dev.read(0.01)) == 1
        assert dev.read(0.01) == []  # quiet, but not yet stale
        with pytest.raises(DeviceTimeout, match="no valid frame"):
            dev.read(0.2)
