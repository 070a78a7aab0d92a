"""Suite-wide: every test must leave no thread behind; files with slow tests run first."""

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


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Files with a test marked slow go first, each file's own order kept: `make test`'s workers take whole
    files, so the long ones start at once and the short ones fill in at the end."""
    slow = {item.path for item in items if item.get_closest_marker("slow")}
    items.sort(key=lambda item: item.path not in slow)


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
