"""Emulated devices belong to their URL, not to one connection: a re-open meets the same emulated device,
so a fault schedule is not replayed and counters go on where they were."""

from __future__ import annotations

import itertools
import threading
import time

from seedloc.drivers import base
from seedloc.drivers.base import open_url
from seedloc.drivers.camera.source import CameraDevice
from seedloc.drivers.probe.usb import ProbeDevice, UsbLink
from seedloc.estimator.samples import DistanceSample
from seedloc.service.devices import DeviceEvent, DeviceRunner


def test_devices_built_from_one_url_share_one_emulated_probe_while_they_live() -> None:
    url = "probe+emu://?scene=S1&seed=0&emu_serial=REG0001"
    a, b = open_url(url), open_url(url)
    assert isinstance(a, ProbeDevice) and isinstance(b, ProbeDevice)
    assert isinstance(a.link, UsbLink) and isinstance(b.link, UsbLink)
    assert a.link.backend is b.link.backend
    other = open_url(url.replace("seed=0", "seed=1"))
    assert isinstance(other, ProbeDevice) and isinstance(other.link, UsbLink)
    assert other.link.backend is not a.link.backend  # another URL, another device
    del a, b, other
    assert url not in base._EMULATORS  # gone with the last device built from it: nothing carries over


def test_a_synthetic_camera_is_one_per_url() -> None:
    url = "camera+synthetic://?scene=S2&width=320&height=240&fps=10"
    a, b = open_url(url), open_url(url)
    assert isinstance(a, CameraDevice) and isinstance(b, CameraDevice)
    assert a.source is b.source


def _run(url: str, settle_s: float) -> tuple[DeviceRunner, list[object]]:
    """A daemon reader on url until it reconnected once and then `settle_s` more; everything it handed on."""
    got: list[object] = []
    lock = threading.Lock()

    def sink(_name: str, s: object) -> None:
        with lock:
            got.append(s)

    runner = DeviceRunner("dev", url, sink)
    runner.start()
    try:
        deadline = time.monotonic() + 20.0
        while runner.reconnects < 1 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert runner.reconnects == 1, runner.health("n")
        time.sleep(settle_s)
    finally:
        assert runner.stop()
    return runner, got


def test_the_probe_fault_schedule_is_not_replayed_after_the_reopen_and_counters_go_on() -> None:
    # No epoch_ns: the schedule counts from the emulator's start, once.
    runner, got = _run("probe+emu://?scene=S1&seed=0&fault=unplug@0.3%2B0.3", settle_s=1.0)
    assert runner.reconnects == 1  # 1 s after the re-open: the unplug at 0.3 s did not come again
    faults = [e for e in got if isinstance(e, DeviceEvent) and e.kind == "device-fault"]
    assert faults and all(not e.detail["opening"] for e in faults[:1])
    counters = [s.counter for s in got if isinstance(s, DistanceSample)]
    assert all(b > a for a, b in itertools.pairwise(counters))  # one unwrapper, the probe's own sequence
    extra = runner.device.stats.extra
    assert extra["seq_restarts"] == 0 and extra["lost"] > 0  # the readings missed while unplugged


def test_a_lost_synthetic_camera_is_lost_once_not_after_every_reopen() -> None:
    url = "camera+synthetic://?scene=S2&width=320&height=240&fps=10&fault=lost@0.3%2B0.3"
    runner, got = _run(url, settle_s=1.0)
    assert runner.reconnects == 1
    assert sum(isinstance(e, DeviceEvent) and e.kind == "device-fault" for e in got) == 1
