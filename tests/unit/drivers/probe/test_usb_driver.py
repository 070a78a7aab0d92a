"""ProbeDevice over pyusb against the emulated backend: streaming, range, faults and their recovery."""

from __future__ import annotations

import itertools
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from seedloc.drivers.base import (
    DeviceConfigError,
    DeviceDisconnected,
    DeviceError,
    DevicePermissionError,
    DeviceTimeout,
    ProtocolError,
    open_url,
)
from seedloc.drivers.probe.emulator import EmulatedUsbBackend, ProbeFirmware, VirtualProbe
from seedloc.drivers.probe.protocol import (
    STATUS_NO_READING,
    STATUS_OVERRUN,
    AsciiCodec,
    FrameReader,
    SP16Codec,
)
from seedloc.drivers.probe.usb import UDEV_RULE_FILE, USB_GROUP, ProbeDevice, UsbLink, from_url
from seedloc.drivers.scene import DistanceModel, Scene, SceneClock, scenario
from testkit.devices import emulated_backend, read_distances


def _reopen(dev: ProbeDevice, limit_s: float = 3.0) -> int:
    """Re-open as an owner would after a fault, polling while the device is absent; returns attempts."""
    dev.close()
    deadline = time.monotonic() + limit_s
    attempts = 0
    while True:
        attempts += 1
        try:
            dev.open()
            return attempts
        except DeviceDisconnected:
            assert time.monotonic() < deadline, "device not found again"
            time.sleep(0.05)


@pytest.fixture
def emu() -> Iterator[ProbeDevice]:
    dev = from_url("probe+emu://?scene=S1&seed=3")
    dev.open()
    yield dev
    dev.close()


def test_open_url_dispatches_to_the_probe_driver() -> None:
    dev = open_url("probe+emu://?scene=S1")
    assert isinstance(dev, ProbeDevice)
    assert dev.kind == "distance"
    assert not dev.is_open


def test_streams_the_scene_at_45_hz(emu: ProbeDevice) -> None:
    t0 = time.monotonic_ns()
    samples = read_distances(emu, 68)
    elapsed_s = (time.monotonic_ns() - t0) * 1e-9
    counters = [s.counter for s in samples]
    assert counters == list(range(counters[0], counters[0] + len(counters)))
    rate = (len(samples) - 1) / ((samples[-1].host_ns - samples[0].host_ns) * 1e-9)
    assert 40.0 < rate < 50.0
    assert elapsed_s > 1.0  # paced by the device, not produced as fast as possible
    # The readings are the scene's (same noise draw), quantised to 0.01 mm.
    _, d = scenario("S1", 3).distances(np.array(counters))
    got = np.array([np.nan if s.d_mm is None else s.d_mm for s in samples])
    np.testing.assert_allclose(got, d, atol=0.006)
    assert all(b.host_ns > a.host_ns for a, b in itertools.pairwise(samples))
    assert emu.stats.samples == len(samples)
    assert emu.stats.corrupt == 0


def test_samples_arrive_at_their_scene_time() -> None:
    epoch = time.monotonic_ns() - 1_000_000_000  # one second into the scene: sample k is the counter
    dev = from_url(f"probe+emu://?scene=S5&epoch_ns={epoch}")  # S5: 60 ms distance latency
    with dev:
        samples = read_distances(dev, 10)
    scene = scenario("S5", 0)
    for s in samples:
        due_ns = epoch + round(float(scene.distance_time(s.counter)) * 1e9) + 60_000_000
        # Stamped at or after the due time (never early), within scheduler slack.
        assert -1e6 <= s.host_ns - due_ns < 80e6


def test_no_reading_beyond_range() -> None:
    # A probe with a 30 mm range on S1 (ranges 10..50 mm), started just before the path crosses 30 mm.
    scene = Scene(rng_seed=1, distance=DistanceModel(range_mm=30.0))
    r_all = scene.true_range(scene.distance_time(np.arange(scene.n_distances())))
    k_cross = int(np.flatnonzero((r_all[:-1] < 30.0) & (r_all[1:] > 30.0))[0])
    now = time.monotonic_ns()
    epoch = now - round(float(scene.distance_time(max(k_cross - 20, 0))) * 1e9)
    fw = ProbeFirmware(scene, SceneClock(epoch, scene.motion.duration_s), SP16Codec(), boot_ns=now)
    dev = from_url("probe+usb://1209:0001", backend=EmulatedUsbBackend([VirtualProbe(fw)]))
    with dev:
        samples = read_distances(dev, 45)
    r = scene.true_range(scene.distance_time(np.array([s.counter for s in samples])))
    none = np.array([s.d_mm is None for s in samples])
    assert none.any()
    assert not none.all()
    np.testing.assert_array_equal(none, r > 30.0)
    assert all(bool(s.status_bits & STATUS_NO_READING) == (s.d_mm is None) for s in samples)
    assert dev.stats.no_reading == int(none.sum())


def test_interrupt_endpoint_and_unconfigured_device() -> None:
    dev = from_url("probe+emu://?ep=0x82&configured=0")
    with dev:
        assert len(read_distances(dev, 5)) >= 5
        assert emulated_backend(dev).probe.configuration == 1  # the driver set it


def test_serial_number_picks_the_right_probe() -> None:
    scene = scenario("S1", 0)
    now = time.monotonic_ns()

    def fw() -> ProbeFirmware:
        return ProbeFirmware(scene, SceneClock(now, 120.0), SP16Codec(), boot_ns=now)

    a = VirtualProbe(fw(), serial="A1", address=5)
    b = VirtualProbe(fw(), serial="B2", address=9)
    backend = EmulatedUsbBackend([a, b])
    dev = from_url("probe+usb://1209:0001?serial=B2", backend=backend)
    with dev:
        read_distances(dev, 2)
        assert isinstance(dev.link, UsbLink)
        assert dev.link.bus_address == (1, 9)
        assert b.claimed
        assert not a.claimed
    missing = from_url("probe+usb://1209:0001?serial=C3", backend=backend)
    with pytest.raises(DeviceDisconnected, match="2 with other serial numbers"):
        missing.open()


def test_unplug_raises_disconnected_and_reopen_finds_the_new_address(emu: ProbeDevice) -> None:
    before = read_distances(emu, 5)
    backend = emulated_backend(emu)
    backend.unplug()
    with pytest.raises(DeviceDisconnected, match="gone while reading"):
        emu.read(0.1)
    emu.close()
    with pytest.raises(DeviceDisconnected, match="not found"):
        emu.open()
    backend.replug()
    assert _reopen(emu) == 1
    after = read_distances(emu, 5)
    assert isinstance(emu.link, UsbLink)
    assert emu.link.bus_address == (1, 6)
    assert emu.stats.extra["reenumerations"] == 1
    assert after[0].counter > before[-1].counter  # the counter never goes back
    assert emu.stats.errors >= 1


def test_unplug_from_the_url_recovers() -> None:
    dev = from_url("probe+emu://?fault=unplug@0.3%2B0.3")
    with dev:
        with pytest.raises(DeviceDisconnected):
            read_distances(dev, 1000)
        attempts = _reopen(dev)
        assert attempts > 1  # it was absent for a while
        read_distances(dev, 3)
        assert isinstance(dev.link, UsbLink)
        assert dev.link.bus_address == (1, 6)


def test_a_schedule_from_the_epoch_survives_the_hosts_reopen() -> None:
    # The daemon builds a new device (and so a new backend) for every re-open: with epoch_ns the faults
    # are a function of time, so an unplug that is over is not replayed, and one under way still holds.
    epoch = time.monotonic_ns() - 2_000_000_000
    url = f"probe+emu://?epoch_ns={epoch}&fault=unplug@1%2B0.5,unplug@2.4%2B0.4,truncate@3.0"

    def scene_s() -> float:
        return (time.monotonic_ns() - epoch) * 1e-9

    first = from_url(url)
    with first:  # at 2.0 s: the first unplug is over and not replayed
        assert read_distances(first, 3)
        with pytest.raises(DeviceDisconnected):
            read_distances(first, 1000)
        assert 2.3 < scene_s() < 2.8
    with pytest.raises(DeviceDisconnected):
        from_url(url).open()  # a new backend inside the window: still unplugged
    while scene_s() < 2.85:
        time.sleep(0.02)
    with from_url(url) as again:
        got = read_distances(again, 20)  # through the truncated frame at 3.0 s
        assert again.stats.corrupt >= 1
    assert all(b.counter > a.counter for a, b in itertools.pairwise(got))


def test_pause_raises_timeout_after_stale_s_and_recovers() -> None:
    dev = from_url("probe+emu://?fault=timeout@0.2%2B0.8&stale_s=0.5")
    with dev:
        t0 = time.monotonic()
        with pytest.raises(DeviceTimeout, match="no valid frame"):
            read_distances(dev, 1000)
        assert time.monotonic() - t0 >= 0.65  # 0.2 s of data, then 0.5 s of silence
        assert dev.stats.extra["read_timeouts"] >= 1
        _reopen(dev)
        # Readings resume after the pause (same device, same address); the gap shows as lost readings.
        samples = read_distances(dev, 5, limit_s=3.0)
        assert samples
        assert dev.stats.extra["lost"] >= 20
        assert isinstance(dev.link, UsbLink)
        assert dev.link.bus_address == (1, 5)


def test_stall_is_cleared_in_place(emu: ProbeDevice) -> None:
    read_distances(emu, 3)
    emulated_backend(emu).stall()
    time.sleep(0.3)  # ~13 frames queue behind the halted endpoint: 4 transfers of up to 4 frames
    samples = read_distances(emu, 12)
    assert emu.stats.extra["stalls"] == 1
    counters = [s.counter for s in samples]
    assert counters == list(range(counters[0], counters[0] + len(counters)))
    # Frames that waited in the device FIFO keep their device-clock spacing, across transfers too,
    # instead of sharing the stamp of the read that drained them.
    gaps = np.diff([s.host_ns for s in samples]) * 1e-9
    assert np.all(gaps > 0)
    assert np.all((gaps[:8] > 0.015) & (gaps[:8] < 0.030))


def test_a_wedged_endpoint_times_out_and_recovers_after_reopen() -> None:
    dev = from_url("probe+emu://?fault=stall@0.1%2B0.6&stale_s=0.3")
    with dev:
        with pytest.raises(DeviceTimeout):
            read_distances(dev, 1000)
        assert dev.stats.extra["stalls"] > 3  # cleared again and again, in vain
        time.sleep(0.4)  # the wedge lasts 0.6 s
        _reopen(dev)
        assert len(read_distances(dev, 3)) >= 3


def test_a_corrupt_frame_is_dropped_and_counted(emu: ProbeDevice) -> None:
    first = read_distances(emu, 3)
    emulated_backend(emu).corrupt(1)
    rest = read_distances(emu, 5)
    assert emu.stats.corrupt == 1
    counters = [s.counter for s in first + rest]
    assert len(set(np.diff(counters))) == 2  # one step of 2 where the damaged frame was
    assert emu.stats.extra["lost"] == 1


def test_sustained_corruption_is_a_protocol_error_and_recovers(caplog: pytest.LogCaptureFixture) -> None:
    # 0.15 s of damage: 6-7 frames, enough for max_corrupt=5 but not for a second error after re-open.
    dev = from_url("probe+emu://?fault=corrupt@0.1%2B0.15&max_corrupt=5")
    with dev:
        with pytest.raises(ProtocolError, match=r"5 corrupt frames in a row.*codec=sp16"):
            read_distances(dev, 1000)
        assert dev.stats.corrupt >= 5
        # The raw evidence is logged once, at ERROR, on the wire logger.
        wire = [r for r in caplog.records if r.name == "seedloc.drivers.probe.wire"]
        assert len(wire) == 1
        assert "53 50 01" in wire[0].getMessage()
        _reopen(dev)
        samples = read_distances(dev, 5)  # good frames again once the damage stops
        assert all(s.d_mm is not None for s in samples)
        assert dev.stats.corrupt >= 5


def test_wrong_codec_is_a_protocol_error_naming_the_codec() -> None:
    # The device speaks ascii; the driver is told sp16.
    scene = scenario("S1", 0)
    now = time.monotonic_ns()
    fw = ProbeFirmware(scene, SceneClock(now, 120.0), AsciiCodec(), boot_ns=now)
    dev = from_url(
        "probe+usb://1209:0001?max_corrupt=3&stale_s=5", backend=EmulatedUsbBackend([VirtualProbe(fw)])
    )
    with dev, pytest.raises(ProtocolError, match="codec=sp16"):
        read_distances(dev, 1000)


def test_overrun_when_the_host_does_not_read(emu: ProbeDevice) -> None:
    read_distances(emu, 1)
    time.sleep(1.0)  # 45 readings; the FIFO holds 32
    samples = read_distances(emu, 5)
    assert emu.stats.extra["overruns"] == 1
    assert samples[0].status_bits & STATUS_OVERRUN
    assert emu.stats.extra["lost"] >= 10


def test_sequence_wrap_keeps_the_counter_increasing() -> None:
    # Start the scene clock so the device's 16-bit sequence number wraps within a second.
    period_ns = 1e9 / 45
    epoch = time.monotonic_ns() - round((65536 - 20 + 0.37) * period_ns)
    with from_url(f"probe+emu://?epoch_ns={epoch}") as dev:
        samples = read_distances(dev, 40)
    counters = [s.counter for s in samples]
    assert counters == list(range(counters[0], counters[0] + len(counters)))
    assert counters[0] < 65536 < counters[-1]


def test_permission_error_names_the_udev_rule_and_group() -> None:
    dev = from_url("probe+emu://?fault=eacces")
    with pytest.raises(DevicePermissionError) as info:
        dev.open()
    message = str(info.value)
    assert UDEV_RULE_FILE in message
    assert f"/etc/udev/rules.d/{UDEV_RULE_FILE}" in message
    assert USB_GROUP in message
    assert "/dev/bus/usb/001/005" in message  # where to look with ls -l
    assert isinstance(info.value, PermissionError)
    assert not dev.is_open
    # Once the rule is installed, the same device object opens.
    emulated_backend(dev).probe.deny_access = False
    with dev:
        read_distances(dev, 1)


def test_permission_error_while_matching_serial() -> None:
    dev = from_url("probe+emu://?fault=eacces&serial=EMU0001")
    with pytest.raises(DevicePermissionError, match=UDEV_RULE_FILE):
        dev.open()


def test_busy_interface_is_reported() -> None:
    dev = from_url("probe+emu://?fault=busy%400%2B0.3")
    with pytest.raises(DeviceError, match="busy"):
        dev.open()
    time.sleep(0.35)
    with dev:
        read_distances(dev, 1)


def test_real_usb_without_a_device() -> None:
    # On a box without libusb this is a config error naming it; with libusb, simply not found.
    dev = from_url("probe+usb://1209:0001?serial=nothing-here")
    with pytest.raises((DeviceConfigError, DeviceDisconnected)) as info:
        dev.open()
    assert "libusb" in str(info.value) or "not found" in str(info.value)


def test_read_on_a_closed_device() -> None:
    dev = from_url("probe+emu://")
    with pytest.raises(DeviceDisconnected):
        dev.read(0.1)


def test_dump_captures_every_byte_whatever_the_codec(tmp_path: Path) -> None:
    good = tmp_path / "good.bin"
    with from_url(f"probe+emu://?dump={good}") as dev:
        samples = read_distances(dev, 5)
    frames = FrameReader(SP16Codec()).feed(good.read_bytes())
    assert [f.seq for f in frames] == [s.counter % 65536 for s in samples]
    # Told the wrong codec, the driver decodes nothing, but the capture has the real stream.
    wrong = tmp_path / "wrong.bin"
    scene = scenario("S1", 0)
    now = time.monotonic_ns()
    fw = ProbeFirmware(scene, SceneClock(now, 120.0), SP16Codec(), boot_ns=now)  # the device: sp16
    backend = EmulatedUsbBackend([VirtualProbe(fw)])
    with from_url(f"probe+usb://1209:0001?codec=ascii&max_corrupt=1000&dump={wrong}", backend=backend) as dev:
        assert dev.read(0.3) == []
        assert dev.stats.corrupt >= 3
    assert len(FrameReader(SP16Codec()).feed(wrong.read_bytes())) >= 5


def test_dump_to_a_bad_path_is_a_config_error(tmp_path: Path) -> None:
    dev = from_url(f"probe+emu://?dump={tmp_path}/no/such/dir/x.bin")
    with pytest.raises(DeviceConfigError, match="dump="):
        dev.open()
    assert not dev.is_open
    assert not emulated_backend(dev).probe.claimed  # the link was released again


def test_emulator_identity_options() -> None:
    with from_url("probe+emu://1209:0002?address=42&emu_serial=SN-7&serial=SN-7") as dev:
        read_distances(dev, 1)
        assert isinstance(dev.link, UsbLink)
        assert dev.link.bus_address == (1, 42)
        assert (dev.link.vid, dev.link.pid) == (0x1209, 0x0002)
    with pytest.raises(DeviceConfigError, match="address"):
        from_url("probe+emu://?address=200")


def test_missing_interface_is_a_config_error() -> None:
    dev = from_url("probe+emu://?interface=1")
    with pytest.raises(DeviceConfigError, match="no interface 1"):
        dev.open()
    assert not emulated_backend(dev).probe.claimed
