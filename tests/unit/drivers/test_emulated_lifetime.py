"""An emulated device lives as long as the Device built from its URL, not one connection: a re-open meets
the same emulated probe or camera, so a fault schedule is not replayed and counters go on where they
were; and no emulator state is shared between Devices, so nothing carries over from one to the next."""

from __future__ import annotations

import itertools
import threading
import time

import pytest

from seedloc.drivers.base import DevicePermissionError, open_url
from seedloc.drivers.camera.source import CameraDevice
from seedloc.drivers.probe.usb import ProbeDevice, UsbLink
from seedloc.estimator.samples import DistanceSample
from seedloc.service.devices import DeviceEvent, DeviceRunner


def _backend(dev: object) -> object:
    assert isinstance(dev, ProbeDevice) and isinstance(dev.link, UsbLink)
    return dev.link.backend


def test_a_device_keeps_its_emulated_probe_across_reopens_and_shares_it_with_no_other() -> None:
    url = "probe+emu://?scene=S1&seed=0&fault=eacces"
    dev = open_url(url)
    backend = _backend(dev)
    with pytest.raises(DevicePermissionError):
        dev.open()
    backend.probe.deny_access = False  # type: ignore[attr-defined]  # the udev rule is fixed
    for _ in range(2):
        with dev:
            assert dev.read(0.5) or dev.read(0.5)
        assert _backend(dev) is backend
    other = open_url(url)  # built from the same URL: its own probe, still refusing access
    assert _backend(other) is not backend
    with pytest.raises(DevicePermissionError):
        other.open()


def test_a_synthetic_camera_keeps_its_scene_clock_across_reopens() -> None:
    dev = open_url("camera+synthetic://?scene=S2&width=320&height=240&fps=10")
    assert isinstance(dev, CameraDevice)
    with dev:
        epoch = dev.source.epoch_ns  # type: ignore[attr-defined]
    with dev:
        assert dev.source.epoch_ns == epoch is not None  # type: ignore[attr-defined]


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
