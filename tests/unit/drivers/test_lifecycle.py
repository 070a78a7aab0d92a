"""One device lifecycle: built once from its URL, re-opened by `Reconnecting` after a fault, one set of
counters (DeviceStats) for the daemon's reader and for `seedloc monitor`."""

from __future__ import annotations

import io
import json
import time

import pytest

from seedloc.drivers.base import (
    Device,
    DeviceConfigError,
    DeviceDisconnected,
    DeviceEnded,
    DeviceError,
    ReaderListener,
    Reconnecting,
    Sample,
    open_url,
)
from seedloc.estimator.samples import DistanceSample
from seedloc.service.devices import DeviceRunner
from seedloc.service.monitor import run_monitor
from testkit.devices import DeviceEvents, emulated_backend
from tests.hil.support import wait_for


class Scripted(Device):
    """A device that plays a script: each step is "ok" (one sample per read), "open-fails", "read-fails",
    "config" or "end" (raised from the next read)."""

    kind = "distance"

    def __init__(self, script: list[str]) -> None:
        super().__init__("scripted://")
        self.script = script
        self.opens = 0

    def _open(self) -> None:
        self.opens += 1
        if self.script and self.script[0] == "open-fails":
            self.script.pop(0)
            raise DeviceDisconnected("not there")

    def _close(self) -> None:
        pass

    def _read(self, timeout_s: float) -> list[Sample]:
        step = self.script.pop(0) if self.script else "ok"
        if step == "read-fails":
            raise DeviceDisconnected("gone")
        if step == "config":
            raise DeviceConfigError("bad option")
        if step == "end":
            raise DeviceEnded("file ended")
        return [DistanceSample(time.monotonic_ns(), self.stats.samples, 50.0, 0)]


class Log(ReaderListener):
    def __init__(self) -> None:
        self.calls: list[str] = []

    def on_sample(self, sample: Sample) -> None:
        self.calls.append("sample")

    def on_open(self) -> None:
        self.calls.append("open")

    def on_fault(self, exc: DeviceError, opening: bool) -> None:
        self.calls.append("open-fault" if opening else "read-fault")

    def on_close(self) -> None:
        self.calls.append("close")


def _fast(dev: Device) -> Reconnecting:
    return Reconnecting(dev, read_timeout_s=0.001, backoff_start_s=0.001, backoff_max_s=0.002)


def test_the_same_device_is_reopened_and_its_stats_count_both_kinds_of_fault() -> None:
    dev = Scripted(["open-fails", "ok", "read-fails", "open-fails", "ok", "end"])
    log = Log()
    final = _fast(dev).run(log)
    assert isinstance(final, DeviceEnded)
    assert log.calls == [
        "open-fault",
        "open",
        "sample",
        "read-fault",
        "close",
        "open-fault",
        "open",
        "sample",
        "close",
    ]
    assert dev.opens == 4  # one object, opened again after each fault
    assert (dev.stats.errors, dev.stats.reconnects, dev.stats.samples) == (3, 1, 2)  # the end is no error
    assert not dev.is_open


def test_a_configuration_error_ends_the_run_and_counts_once() -> None:
    dev = Scripted(["ok", "config"])
    reader = _fast(dev)
    final = reader.run(Log())
    assert isinstance(final, DeviceConfigError) and not reader.opening
    assert dev.stats.errors == 1 and dev.opens == 1
    assert reader.last_error == "DeviceConfigError: bad option"


def test_the_run_ends_at_its_deadline_and_at_the_stop_event() -> None:
    dev = Scripted([])
    reader = _fast(dev)
    assert reader.run(Log(), until_ns=time.monotonic_ns() + 20_000_000) is None
    assert dev.stats.samples > 0 and not dev.is_open
    reader.stop.set()
    log = Log()
    assert reader.run(log) is None and log.calls == []


def test_a_bad_url_fails_when_the_reader_is_built_not_later() -> None:
    with pytest.raises(DeviceConfigError, match="bogus"):
        DeviceRunner("probe", "probe+emu://?scene=S1&bogus=1", lambda _n, _s: None)


def test_the_daemon_reader_builds_its_device_once_and_reports_its_reconnects() -> None:
    built: list[Device] = []

    def factory(url: str) -> Device:
        built.append(open_url(url))
        return built[-1]

    sink = DeviceEvents()
    # Unplugged, then plugged back only once a re-open has failed: a fault, failed re-opens, a reconnection,
    # in that order however late the reader thread runs (a scheduled unplug of 0.4 s could end before a
    # loaded reader's first re-open, and then none failed).
    runner = DeviceRunner("probe", "probe+emu://?scene=S1&seed=0", sink, factory=factory)
    backend = emulated_backend(built[0])
    runner.start()
    try:
        wait_for(lambda: runner.connected, 20.0, "the first open")
        backend.unplug()
        wait_for(lambda: runner.errors >= 2, 20.0, "the fault and a failed re-open")
        backend.replug()
        wait_for(lambda: runner.reconnects >= 1, 20.0, "the reconnection")
    finally:
        assert runner.stop()
    assert len(built) == 1
    health = runner.health("n")
    driver = health["driver"]
    assert isinstance(driver, dict)
    assert health["reconnects"] == driver["reconnects"] == 1  # one set of counters
    assert health["errors"] == driver["errors"] >= 2  # gone, then not found at least once
    kinds = [e.kind for e in sink.events]
    assert kinds[0] == "device-connected" and "device-fault" in kinds and kinds[-1] == "device-connected"
    assert sink.events[-1].detail["reconnects"] == 1


def test_monitor_reconnects_come_from_the_device_counters() -> None:
    out = io.StringIO()
    # Unplugged for 1 s: the re-opens 0.2 s apart fail however late the reader runs, short of a 0.8 s stall
    # (a 0.4 s unplug allowed 0.2 s); the monitor builds its own device, so the test cannot time the replug.
    assert run_monitor("probe+emu://?scene=S1&seed=0&fault=unplug@0.3%2B1.0", seconds=2.5, out=out) == 0
    summary = json.loads(out.getvalue().splitlines()[-1])
    # One reconnection (failed re-opens are faults, not reconnections), as the daemon counts them.
    assert summary["reconnects"] == 1 and summary["errors"] == summary["faults"] >= 2
