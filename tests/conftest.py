"""Suite-wide: every test must leave no thread behind."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import pytest
from hypothesis import settings

# Hypothesis' per-example deadline is a wall-clock assert: on a loaded 2-core box a 4-ms example takes
# 250 ms now and then (a slerp property failed so once). Speed belongs in benchmarks/, not in tests.
settings.register_profile("seedloc", deadline=None)
settings.load_profile("seedloc")


@pytest.fixture(autouse=True)
def no_leaked_threads() -> Iterator[None]:
    before = set(threading.enumerate())
    yield
    deadline = time.monotonic() + 2.0
    while True:
        leaked = [t for t in threading.enumerate() if t not in before and t.is_alive()]
        if not leaked or time.monotonic() > deadline:
            break
        time.sleep(0.02)
    assert not leaked, f"test leaked threads: {[t.name for t in leaked]}"
