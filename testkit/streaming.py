"""A driver read in a loop for a while, as the daemon's device thread reads it, for the driver benchmarks."""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any


def read_until(dev: Any, end_mono_s: float, timeout_s: float = 0.1) -> Iterator[tuple[list[Any], int]]:
    """dev.read(timeout_s) until time.monotonic() reaches end_mono_s: each batch of samples, with the
    monotonic ns at which that read returned (the instant the daemon would have them)."""
    while time.monotonic() < end_mono_s:
        samples = dev.read(timeout_s)
        yield samples, time.monotonic_ns()
