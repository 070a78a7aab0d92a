"""Device clocks and counters, written once for every driver.

`CounterUnwrapper` extends a wrapping device counter (the probe's 16-bit sequence number and 32-bit µs
clock, the NDI frame number) past its wraps. `MinOffsetClock` maps a device's time onto the host's
monotonic clock by the one-sided fit both timed drivers use: every observation arrives no earlier than
the device time it carries plus a fixed transport delay, so host − device bounds the offset from above,
and the smallest value over a sliding window is the best estimate (the promptest delivery) that still
follows slow drift between the two clocks.
"""

from __future__ import annotations

import collections


class CounterUnwrapper:
    """A counter that wraps at `modulus`, extended to `value`, which never wraps.

    `update(raw)` returns the forward step from the previous raw value (0 for the same value again, up to
    half the range) and advances `value` by it; it returns None for the first value and for one that
    looks backwards (a device restart, counted in `restarts`), leaving `value` where it was, for the
    caller to place. Steps of more than one are missed values, counted in `lost`.
    """

    def __init__(self, modulus: int) -> None:
        self.modulus = modulus
        self.last: int | None = None
        self.value = 0
        self.lost = 0
        self.restarts = 0

    def update(self, raw: int) -> int | None:
        last, self.last = self.last, raw
        if last is None:
            return None
        step = (raw - last) % self.modulus
        if step >= self.modulus // 2:
            self.restarts += 1
            return None
        self.value += step
        self.lost += max(step - 1, 0)
        return step


class SlidingMin:
    """The smallest value pushed with a key within `window` of the newest key (keys: a count or a time).
    Amortised O(1): a deque of increasing values, oldest first."""

    def __init__(self, window: float) -> None:
        self.window = window
        self._mins: collections.deque[tuple[float, float]] = collections.deque()  # (key, value)

    def push(self, key: float, value: float) -> None:
        mins = self._mins
        while mins and mins[-1][1] >= value:
            mins.pop()
        mins.append((key, value))
        while mins[0][0] < key - self.window:
            mins.popleft()

    @property
    def value(self) -> float:
        """The minimum; at least one push first."""
        return self._mins[0][1]

    def clear(self) -> None:
        self._mins.clear()


class MinOffsetClock:
    """host = device + min(observed host − device) over the observations whose key is within `window`
    of the newest (keys: a count or a time)."""

    def __init__(self, window: float) -> None:
        self.window = window
        self._offsets = SlidingMin(window)

    def observe(self, key: float, device: float, host: float) -> None:
        self._offsets.push(key, host - device)

    def host(self, device: float) -> float:
        """The host time of a device time; at least one observation first."""
        return device + self._offsets.value

    def reset(self) -> None:
        self._offsets.clear()
