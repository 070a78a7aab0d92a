"""Device helpers for the driver tests: read a number of distances from an open probe, reach the emulated
pyusb backend of a `probe+emu://` device (to unplug, stall or pause it by hand), and keep the outage
events a daemon reader (service.devices.DeviceRunner) reports."""

from __future__ import annotations

import threading
import time

from seedloc.drivers.base import Device
from seedloc.drivers.probe.emulator import EmulatedUsbBackend
from seedloc.drivers.probe.usb import ProbeDevice, UsbLink
from seedloc.estimator.samples import DistanceSample, PoseSample
from seedloc.service.devices import DeviceEvent


def read_distances(dev: Device, n: int, limit_s: float = 5.0) -> list[DistanceSample]:
    """At least n distance samples read from the open device; AssertionError after limit_s (monotonic)."""
    out: list[DistanceSample] = []
    deadline = time.monotonic() + limit_s
    while len(out) < n:
        assert time.monotonic() < deadline, f"only {len(out)} samples in {limit_s} s"
        for sample in dev.read(0.1):
            assert isinstance(sample, DistanceSample), sample
            out.append(sample)
    return out


def emulated_backend(dev: Device) -> EmulatedUsbBackend:
    """The emulated backend a probe+emu:// device (or one given a backend) reads through."""
    assert isinstance(dev, ProbeDevice) and isinstance(dev.link, UsbLink), dev
    backend = dev.link.backend
    assert isinstance(backend, EmulatedUsbBackend), backend
    return backend


class DeviceEvents:
    """A DeviceRunner sink that keeps the DeviceEvents it is handed, in order, and drops the samples; the
    reader thread calls it, so read `events` once the runner has stopped (or copy it)."""

    def __init__(self) -> None:
        self.events: list[DeviceEvent] = []
        self._lock = threading.Lock()

    def __call__(self, _name: str, item: DistanceSample | PoseSample | DeviceEvent) -> None:
        if isinstance(item, DeviceEvent):
            with self._lock:
                self.events.append(item)
