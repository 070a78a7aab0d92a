"""When a probe frame arrived: the device clock mapped onto the host's monotonic clock. Pure, no clock.

A frame that waited in the device's FIFO (a stall, a slow host) is read late, and several come in one
transfer; stamping them all with the read's time would put them at one instant. The device stamps every
reading with its own µs clock, so `host = device + offset`, where the offset is the smallest
`read_ns - device_ns` seen over a sliding window: the promptest delivery, i.e. the transport's fixed
delay with no queueing. The window (2 s) is short enough that crystal drift (±50 ppm → 0.1 ms) does not
matter and long enough to always contain a promptly read frame. The result is never later than the read
itself, never more than `max_backdate_s` before it, and never before the previous stamp.
"""

from __future__ import annotations

from seedloc.drivers.clock import CounterUnwrapper, MinOffsetClock
from seedloc.drivers.probe.protocol import DEVICE_US_MOD


class ArrivalStamper:
    """Stamps frames with host monotonic time from their 32-bit µs device time (see module docstring)."""

    def __init__(self, window_s: float = 2.0, max_backdate_s: float = 1.0) -> None:
        self._fit = MinOffsetClock(round(window_s * 1e9))  # keyed by read_ns
        self._max_backdate_ns = round(max_backdate_s * 1e9)
        self._device_us = CounterUnwrapper(DEVICE_US_MOD)
        self._prev_ns: int | None = None

    @property
    def restarts(self) -> int:
        return self._device_us.restarts

    def reset(self) -> None:
        """Forget the clock mapping (a new connection: the device may have restarted its clock)."""
        self._fit.reset()
        self._device_us.last = None
        self._prev_ns = None

    def stamp(self, device_us: int, read_ns: int) -> int:
        return self.stamp_batch([device_us], read_ns)[0]

    def stamp_batch(self, device_us: list[int], read_ns: int) -> list[int]:
        """Stamps for the frames of one read, oldest first (the newest had the least queueing)."""
        device_ns = [self._unwrap(us) * 1000 for us in device_us]
        if not device_ns:
            return []
        self._fit.observe(read_ns, device_ns[-1], read_ns)
        out = []
        for d_ns in device_ns:
            host_ns = max(int(self._fit.host(d_ns)), read_ns - self._max_backdate_ns)
            if self._prev_ns is not None and host_ns <= self._prev_ns:
                host_ns = min(self._prev_ns + 1, read_ns)
            self._prev_ns = host_ns
            out.append(host_ns)
        return out

    def _unwrap(self, device_us: int) -> int:
        u = self._device_us
        first = u.last is None
        if u.update(device_us) is None:
            if first:
                u.value = device_us
            else:  # backwards: the device clock restarted; its time goes on from where it was
                self._fit.reset()
        return u.value
