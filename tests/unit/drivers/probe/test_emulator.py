"""The emulated probe seen through pyusb's public API only, as any pyusb program would see it."""

from __future__ import annotations

import errno
import time

import numpy as np
import pytest
import usb.core
import usb.util

from seedloc.drivers.base import DeviceConfigError
from seedloc.drivers.probe.emulator import (
    EP_BULK_IN,
    EP_INTR_IN,
    EmulatedUsbBackend,
    Fault,
    ProbeFirmware,
    VirtualProbe,
    parse_faults,
)
from seedloc.drivers.probe.protocol import STATUS_OVERRUN, FrameReader, SP16Codec
from seedloc.drivers.scene import SceneClock, scenario


def _backend(serial: str = "EMU0001", **kw: object) -> EmulatedUsbBackend:
    scene = scenario("S1", 0)
    now = time.monotonic_ns()
    fw = ProbeFirmware(scene, SceneClock(now, scene.motion.duration_s), SP16Codec(), boot_ns=now)
    return EmulatedUsbBackend([VirtualProbe(fw, serial=serial, **kw)])  # type: ignore[arg-type]


@pytest.fixture
def backend() -> EmulatedUsbBackend:
    return _backend()


def _find(backend: EmulatedUsbBackend) -> usb.core.Device:
    return usb.core.find(backend=backend, idVendor=0x1209, idProduct=0x0001)


def _read_until_error(dev: usb.core.Device, timeout_ms: int) -> None:
    for _ in range(1000):
        dev.read(EP_BULK_IN, 64, timeout=timeout_ms)
    raise AssertionError("no error in 1000 reads")


def _read_error(dev: usb.core.Device, size: int = 64) -> usb.core.USBError:
    """The USBError that one read raises (the test fails if it raises none)."""
    with pytest.raises(usb.core.USBError) as info:
        dev.read(EP_BULK_IN, size, timeout=200)
    return info.value


def _streaming(backend: EmulatedUsbBackend) -> usb.core.Device:
    """The probe, found and read once: it streams."""
    dev = _find(backend)
    dev.read(EP_BULK_IN, 64, timeout=200)
    return dev


def test_find_and_descriptors(backend: EmulatedUsbBackend) -> None:
    dev = _find(backend)
    assert dev is not None
    assert (dev.bus, dev.address) == (1, 5)
    assert usb.core.find(backend=backend, idVendor=0x1209, idProduct=0x0002) is None
    assert (dev.manufacturer, dev.product, dev.serial_number) == (
        "seedloc emulator",
        "Seed probe (emulated)",
        "EMU0001",
    )
    intf = dev.get_active_configuration()[(0, 0)]
    assert intf.bInterfaceClass == 0xFF
    eps = {ep.bEndpointAddress: usb.util.endpoint_type(ep.bmAttributes) for ep in intf}
    assert eps == {EP_BULK_IN: usb.util.ENDPOINT_TYPE_BULK, EP_INTR_IN: usb.util.ENDPOINT_TYPE_INTR}
    assert "Seed probe" in str(dev)  # pyusb's full descriptor dump walks every descriptor
    usb.util.dispose_resources(dev)


@pytest.mark.parametrize("ep", [EP_BULK_IN, EP_INTR_IN])
def test_reads_stream_frames_at_45_hz(backend: EmulatedUsbBackend, ep: int) -> None:
    dev = _find(backend)
    reader = FrameReader(SP16Codec())
    seqs: list[int] = []
    t0 = time.monotonic()
    while len(seqs) < 20:
        seqs += [f.seq for f in reader.feed(bytes(dev.read(ep, 64, timeout=200)))]
    elapsed = time.monotonic() - t0
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    assert reader.corrupt == 0
    # 20 frames at 45 Hz take ~0.44 s; generous bounds for a loaded 2-core box.
    assert 0.25 < elapsed < 2.0
    usb.util.dispose_resources(dev)


def test_frames_carry_the_scene_distances(backend: EmulatedUsbBackend) -> None:
    dev = _find(backend)
    reader = FrameReader(SP16Codec())
    got = []
    while len(got) < 5:
        got += reader.feed(bytes(dev.read(EP_BULK_IN, 64, timeout=200)))
    scene = backend.probe.firmware.scene
    _, d = scene.distances(np.array([f.seq for f in got]))
    for f, want in zip(got, d, strict=True):
        assert f.d_mm is not None
        assert f.d_mm == pytest.approx(want, abs=0.006)
    usb.util.dispose_resources(dev)


def test_timeout_is_libusb_shaped(backend: EmulatedUsbBackend) -> None:
    dev = _streaming(backend)
    backend.pause(1.0)
    with pytest.raises(usb.core.USBTimeoutError) as info:
        _read_until_error(dev, 50)
    assert info.value.errno == errno.ETIMEDOUT
    usb.util.dispose_resources(dev)


def test_unplug_then_replug_at_a_new_address(backend: EmulatedUsbBackend) -> None:
    dev = _streaming(backend)
    backend.unplug()
    gone = _read_error(dev)
    assert gone.errno == errno.ENODEV and not isinstance(gone, usb.core.USBTimeoutError)
    usb.util.dispose_resources(dev)  # safe on a dead device
    assert _find(backend) is None
    backend.replug()
    dev2 = _find(backend)
    assert dev2.address == 6
    assert len(dev2.read(EP_BULK_IN, 64, timeout=200)) >= 16
    # The old object stays dead: only a fresh find() reaches the device.
    assert _read_error(dev).errno == errno.ENODEV
    usb.util.dispose_resources(dev2)


def test_stall_until_clear_halt(backend: EmulatedUsbBackend) -> None:
    dev = _streaming(backend)
    backend.stall()
    assert _read_error(dev).errno == errno.EPIPE
    dev.clear_halt(EP_BULK_IN)
    assert len(dev.read(EP_BULK_IN, 64, timeout=200)) >= 16
    usb.util.dispose_resources(dev)


def test_small_buffer_overflows(backend: EmulatedUsbBackend) -> None:
    dev = _find(backend)
    assert _read_error(dev, 8).errno == errno.EOVERFLOW
    usb.util.dispose_resources(dev)


def test_access_denied_and_busy(backend: EmulatedUsbBackend) -> None:
    backend.probe.deny_access = True
    dev = _find(backend)  # enumeration works without permission, as with libusb
    assert _read_error(dev).errno == errno.EACCES
    usb.util.dispose_resources(dev)
    backend.probe.deny_access = False
    backend.probe.busy = True
    dev = _find(backend)
    assert _read_error(dev).errno == errno.EBUSY
    usb.util.dispose_resources(dev)


def test_unconfigured_device_needs_set_configuration() -> None:
    backend = _backend(configured=False)
    dev = _find(backend)
    with pytest.raises(usb.core.USBError, match="Configuration not set"):
        dev.read(EP_BULK_IN, 64, timeout=200)
    dev.set_configuration()
    assert len(dev.read(EP_BULK_IN, 64, timeout=200)) >= 16
    usb.util.dispose_resources(dev)


def test_corrupt_damages_the_next_frames(backend: EmulatedUsbBackend) -> None:
    dev = _find(backend)
    reader = FrameReader(SP16Codec())
    reader.feed(bytes(dev.read(EP_BULK_IN, 64, timeout=200)))
    backend.corrupt(1)
    good = []
    while len(good) < 3:
        good += reader.feed(bytes(dev.read(EP_BULK_IN, 64, timeout=200)))
    assert reader.corrupt == 1
    assert good[1].seq == good[0].seq + 1  # the damaged one was before these
    usb.util.dispose_resources(dev)


def test_parse_faults() -> None:
    # "+" arrives as a space once a URL query is decoded; both are accepted.
    assert parse_faults("unplug@2.0+0.5, stall@3,corrupt@1 0.2,eacces") == [
        Fault("unplug", 2.0, 0.5),
        Fault("stall", 3.0, None),
        Fault("corrupt", 1.0, 0.2),
        Fault("eacces", 0.0, None),
    ]
    for bad in ("melt@1", "unplug@x", "unplug@1+"):
        with pytest.raises(DeviceConfigError, match="KIND@START"):
            parse_faults(bad)


def test_scheduled_unplug_fires_on_time() -> None:
    scene = scenario("S1", 0)
    now = time.monotonic_ns()
    fw = ProbeFirmware(scene, SceneClock(now, scene.motion.duration_s), SP16Codec(), boot_ns=now)
    backend = EmulatedUsbBackend([VirtualProbe(fw)], [Fault("unplug", 0.2, 0.2)], start_ns=now)
    dev = _find(backend)
    with pytest.raises(usb.core.USBError) as info:
        _read_until_error(dev, 100)
    assert info.value.errno == errno.ENODEV
    assert time.monotonic_ns() - now >= 0.2e9
    usb.util.dispose_resources(dev)
    while _find(backend) is None:
        time.sleep(0.02)
    assert time.monotonic_ns() - now >= 0.4e9
    assert _find(backend).address == 6


def _firmware(fifo_frames: int = 32) -> ProbeFirmware:
    scene = scenario("S1", 0)
    fw = ProbeFirmware(scene, SceneClock(0, scene.motion.duration_s), SP16Codec(), 0, fifo_frames)
    fw.start(0)
    return fw


def test_firmware_delivers_each_reading_at_its_due_time() -> None:
    fw = _firmware()
    reader = FrameReader(SP16Codec())
    assert fw.take(fw.due_ns(0) - 1, 64) == b""
    assert [f.seq for f in reader.feed(fw.take(fw.due_ns(0), 64))] == [0]
    # Three due at once: whole frames only, as many as fit.
    now = fw.due_ns(3)
    assert [f.seq for f in reader.feed(fw.take(now, 40))] == [1, 2]
    assert [f.seq for f in reader.feed(fw.take(now, 40))] == [3]
    with pytest.raises(OverflowError):
        fw.take(fw.due_ns(4), 8)
    # A frame that did not fit keeps its damage: exactly one frame is corrupted, once.
    fw.corrupt_next(1)
    with pytest.raises(OverflowError):
        fw.take(fw.due_ns(4), 8)
    reader.feed(fw.take(fw.due_ns(5), 64))
    assert reader.corrupt == 1
    assert fw.pending(fw.due_ns(5)) == 0


def test_firmware_fifo_overrun_and_pause() -> None:
    fw = _firmware(fifo_frames=4)
    reader = FrameReader(SP16Codec())
    frames = reader.feed(fw.take(fw.due_ns(9), 64))
    assert [f.seq for f in frames] == [6, 7, 8, 9]  # the oldest six were dropped
    assert frames[0].status & STATUS_OVERRUN
    assert not frames[1].status & STATUS_OVERRUN
    fw.pause(fw.due_ns(10), fw.due_ns(13))
    frames = reader.feed(fw.take(fw.due_ns(14), 64))
    assert [f.seq for f in frames] == [13, 14]
    # Device time follows the scene's sampling instants, in µs since the device booted.
    assert frames[1].device_us - frames[0].device_us == pytest.approx(1e6 / 45, abs=1)
