"""The same checks against a real probe on the bench, skipped unless SEEDLOC_PROBE_URL names one.

    SEEDLOC_PROBE_URL='probe+usb://VID:PID?serial=…' .venv/bin/pytest tests/unit/drivers/probe -k hardware

Also runs against the emulator (`SEEDLOC_PROBE_URL='probe+emu://'`), which is how it is kept working.
"""

from __future__ import annotations

import os
import time

import pytest

from seedloc.drivers.base import open_url
from seedloc.estimator.samples import DistanceSample

URL = os.environ.get("SEEDLOC_PROBE_URL")
pytestmark = pytest.mark.skipif(
    URL is None, reason="set SEEDLOC_PROBE_URL to a probe+usb:// or probe+serial:// URL"
)


def test_hardware_streams_distances_at_about_45_hz() -> None:
    assert URL is not None
    dev = open_url(URL)
    samples: list[DistanceSample] = []
    with dev:
        end = time.monotonic() + 3.0
        while time.monotonic() < end:
            samples += [s for s in dev.read(0.1) if isinstance(s, DistanceSample)]
    assert len(samples) > 60
    rate = (len(samples) - 1) / ((samples[-1].host_ns - samples[0].host_ns) * 1e-9)
    assert 35.0 < rate < 55.0
    counters = [s.counter for s in samples]
    assert counters == sorted(counters)
    assert all(s.d_mm is None or 0.0 <= s.d_mm < 100.0 for s in samples)
    assert dev.stats.corrupt <= len(samples) // 100
