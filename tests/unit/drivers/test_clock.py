"""drivers/clock.py: the one counter unwrapper and the one sliding-minimum clock fit, and the drivers'
clocks built on them."""

from __future__ import annotations

import random

from seedloc.drivers.clock import CounterUnwrapper, MinOffsetClock
from seedloc.drivers.ndi.tracker import _FrameClock
from seedloc.drivers.probe.protocol import SeqUnwrapper
from seedloc.drivers.probe.timing import ArrivalStamper


def test_a_counter_is_extended_across_wraps_gaps_and_restarts() -> None:
    u = CounterUnwrapper(256)
    assert u.update(250) is None  # the first value: the caller places it
    u.value = 250
    assert [u.update(x) for x in (253, 1, 1, 5)] == [3, 4, 0, 4]
    assert (u.value, u.lost) == (261, 2 + 3 + 3)
    assert u.update(200) is None and u.restarts == 1 and u.value == 261  # backwards: a restart


def test_the_probe_sequence_keeps_its_wrap_rule() -> None:
    seq = SeqUnwrapper()
    got = [seq(x) for x in (65534, 65535, 0, 3, 3, 1)]
    assert got == [65534, 65535, 65536, 65539, 131075, 196609]  # the same number again is a restart
    assert (seq.lost, seq.restarts) == (2, 2)
    assert all(c % 65536 == s for c, s in zip(got, (65534, 65535, 0, 3, 3, 1), strict=True))


def _brute_min(obs: list[tuple[float, float]], key: float, window: float) -> float:
    return min(off for k, off in obs if k >= key - window)


def test_the_fit_is_the_minimum_offset_over_the_window() -> None:
    rng = random.Random(4)
    fit = MinOffsetClock(10.0)
    obs: list[tuple[float, float]] = []
    for k in range(200):
        device, host = k * 1.0, k * 1.0 + 5.0 + rng.expovariate(1.0)
        fit.observe(k, device, host)
        obs.append((k, host - device))
        assert fit.host(1000.0) == 1000.0 + _brute_min(obs, k, 10.0)


def test_the_ndi_frame_clock_and_the_probe_stamper_follow_the_fit() -> None:
    rng = random.Random(7)
    clock = _FrameClock(1e9 / 60, window=8)
    sent: list[tuple[int, float]] = []
    for f in range(100):
        s_ns = round(f * 1e9 / 60 + 3e6 + rng.uniform(0, 2e6))
        sent.append((f, s_ns - f * 1e9 / 60))
        assert clock.update(f, s_ns) == round(f * 1e9 / 60 + min(o for g, o in sent if g > f - 8))
    st = ArrivalStamper(window_s=0.5)
    offsets: list[tuple[int, int]] = []
    for k in range(100):
        dev_us = (4_294_000_000 + k * 22_000) % 2**32  # the µs clock wraps on the way
        read_ns = 10**12 + k * 22_000_000 + rng.randrange(0, 3_000_000)
        offsets.append((read_ns, read_ns - (4_294_000_000 + k * 22_000) * 1000))
        best = min(o for r, o in offsets if r >= read_ns - 500_000_000)
        assert st.stamp(dev_us, read_ns) == max((4_294_000_000 + k * 22_000) * 1000 + best, read_ns - 10**9)


def test_a_late_reply_does_not_pull_the_ndi_stamps_early() -> None:
    """A reply the tracker made 110 ms after the poll was sent carries that later frame; taken as a bound
    it stamped the next window of frames 110 ms early. Its long round trip keeps it out of the fit."""
    period = 1e9 / 60

    def run(late_round_trip_ns: int) -> tuple[list[float], int]:
        clock, errors_ms = _FrameClock(period, window=64), []
        for f in range(200):
            sent = f * period + 1e6  # polled 1 ms after frame f, answered at once (0.5 ms)...
            frame, round_trip = f, 500_000
            if f == 50:  # ...but this one: answered 110 ms late, with the frame of then
                frame, round_trip = f + 6, late_round_trip_ns
            errors_ms.append((clock.update(frame, round(sent), round_trip) - frame * period) * 1e-6)
        return errors_ms[51:], clock.late_replies

    errors, late = run(110_500_000)
    assert late == 1 and max(abs(e) for e in errors) < 1.5
    errors, late = run(500_000)  # the same reply with a prompt round trip: what the fit used to see
    assert late == 0 and min(errors) < -99.0
