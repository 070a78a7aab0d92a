"""ArrivalStamper: frames read late are dated by the device clock; stamps never lead the read."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from seedloc.drivers.probe.timing import ArrivalStamper

PERIOD_US = 22_222
DELAY_NS = 300_000  # fixed transport delay of a prompt read


def test_prompt_reads_are_stamped_at_the_read() -> None:
    st_ = ArrivalStamper()
    for k in range(50):
        read_ns = 10**12 + k * PERIOD_US * 1000 + DELAY_NS
        assert st_.stamp(5_000_000 + k * PERIOD_US, read_ns) == read_ns


def test_frames_drained_late_keep_device_spacing() -> None:
    st_ = ArrivalStamper()
    t0 = 10**12
    stamps = [st_.stamp(k * PERIOD_US, t0 + k * PERIOD_US * 1000 + DELAY_NS) for k in range(10)]
    # Frames 10..21 queue during a 0.27 s stall, then come four per transfer, 0.5 ms apart.
    drain_start = t0 + 22 * PERIOD_US * 1000
    for i, k in enumerate(range(10, 22)):
        read_ns = drain_start + (i // 4) * 500_000
        stamps.append(st_.stamp(k * PERIOD_US, read_ns))
    expected = [t0 + k * PERIOD_US * 1000 + DELAY_NS for k in range(22)]
    np.testing.assert_array_equal(stamps, expected)


def test_the_first_read_of_a_batch_is_back_dated() -> None:
    # Right after open, the first read brings three queued frames: none of them is stamped in the future
    # or on top of another.
    st_ = ArrivalStamper()
    read_ns = 10**12
    stamps = st_.stamp_batch([0, PERIOD_US, 2 * PERIOD_US], read_ns)
    assert stamps == [read_ns - 2 * PERIOD_US * 1000, read_ns - PERIOD_US * 1000, read_ns]


def test_device_clock_wrap_and_restart() -> None:
    st_ = ArrivalStamper()
    t0 = 10**12
    start_us = 2**32 - 3 * PERIOD_US
    stamps = [
        st_.stamp((start_us + k * PERIOD_US) % 2**32, t0 + k * PERIOD_US * 1000 + DELAY_NS) for k in range(8)
    ]
    assert np.all(np.diff(stamps) == PERIOD_US * 1000)  # the wrap is invisible
    # A restart (clock back to ~0) re-anchors on the next reads instead of stamping in the past.
    read_ns = t0 + 8 * PERIOD_US * 1000 + DELAY_NS
    assert st_.stamp(100, read_ns) == read_ns
    assert st_.restarts == 1


@given(
    delays_ms=st.lists(st.floats(min_value=0.0, max_value=300.0), min_size=1, max_size=60),
    device_us0=st.integers(0, 2**32 - 1),
)
def test_stamps_increase_and_never_lead_the_read(delays_ms: list[float], device_us0: int) -> None:
    st_ = ArrivalStamper()
    t0 = 10**12
    prev_stamp = None
    prev_read = 0
    for k, delay in enumerate(delays_ms):
        read_ns = max(t0 + k * PERIOD_US * 1000 + round(delay * 1e6), prev_read)
        prev_read = read_ns
        stamp = st_.stamp((device_us0 + k * PERIOD_US) % 2**32, read_ns)
        assert read_ns - 1_000_000_000 <= stamp <= read_ns
        if prev_stamp is not None:
            assert stamp >= prev_stamp
        prev_stamp = stamp
