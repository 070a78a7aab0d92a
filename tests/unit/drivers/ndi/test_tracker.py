"""Driver <-> emulator over TCP and a pty: the whole connect-track-stop cycle, faults, frames, URLs."""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from seedloc.drivers.base import (
    DeviceConfigError,
    DeviceDisconnected,
    DeviceError,
    DeviceReplyError,
    DeviceTimeout,
    ProtocolError,
    open_url,
)
from seedloc.drivers.ndi.emulator import Emulator, EmulatorConfig
from seedloc.drivers.ndi.roms import make_rom
from seedloc.drivers.ndi.tracker import NdiTracker, parse_url
from seedloc.drivers.scene import scenario
from seedloc.estimator.samples import PoseSample, PoseStatus

FRAME0 = 5_000
TRANSPORTS = ["tcp", "pty"]


def _url(emu: Emulator, transport: str, query: str = "") -> str:
    base = emu.tcp_url if transport == "tcp" else emu.serial_url
    extra = "reset_wait=0.05&setup_timeout=1.0" if transport == "pty" else ""
    parts = "&".join(s for s in (extra, query) if s)
    return f"{base}?{parts}" if parts else base


@pytest.fixture(params=TRANSPORTS)
def transport(request: pytest.FixtureRequest) -> str:
    return str(request.param)


@pytest.fixture
def emu(transport: str) -> Iterator[Emulator]:
    with Emulator(EmulatorConfig(frame0=FRAME0), pty=transport == "pty") as e:
        yield e


def collect(dev: NdiTracker, seconds: float) -> list[PoseSample]:
    out: list[PoseSample] = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        out.extend(s for s in dev.read(0.1) if isinstance(s, PoseSample))
    return out


def scene_pose(tool: str, frame: int, rate_hz: float = 60.0) -> tuple[np.ndarray, np.ndarray, bool]:
    base = scenario("S1", 0)
    scene = replace(base, tracker=replace(base.tracker, rate_hz=rate_hz))
    _, q, p, valid = scene.poses(np.array([(frame - FRAME0) % 2**32]), tool)
    return q[0], p[0], bool(valid[0])


def assert_frame_clock(series: list[PoseSample], rate_hz: float) -> None:
    """Stamps are frame number x period plus an offset that only ever moves earlier (the one-sided fit
    tightening), and rarely: transport jitter does not reach them. (Stamping on arrival would move
    the offset up and down with every reply.)"""
    period_ns = 1e9 / rate_hz
    steps = [(b.counter - a.counter) % 2**32 for a, b in itertools.pairwise(series)]
    offsets = np.array([s.host_ns for s in series]) - np.cumsum([0, *steps]) * period_ns
    moves = np.diff(offsets)
    assert np.all(moves <= 2.0)  # never later (2 ns: rounding)
    assert np.count_nonzero(moves < -2.0) <= len(moves) // 2
    assert offsets.max() - offsets.min() < period_ns + 20e6  # the first poll's phase is arbitrary


def check_against_scene(samples: list[PoseSample]) -> None:
    for s in samples:
        q, p, valid = scene_pose(s.tool, s.counter)
        if not valid:
            assert s.status is PoseStatus.MISSING
            continue
        assert s.status is PoseStatus.OK, s
        assert np.allclose(s.p_mm, p, atol=1e-3)
        assert np.allclose(s.q_wxyz, q, atol=1e-5)
        assert s.quality == pytest.approx(0.12, abs=1e-6)


def test_connect_track_stop(emu: Emulator, transport: str) -> None:
    dev = open_url(_url(emu, transport, "tools=probe,reference"))
    assert isinstance(dev, NdiTracker)
    assert dev.kind == "pose"
    with dev:
        samples = collect(dev, 0.4)
        assert emu.device.tracking
    assert not emu.device.tracking  # TSTOP on close
    words = emu.device.commands
    if transport == "pty":
        assert words[:3] == ["RESET", "INIT", "COMM"]
        # Put back to 9600 on a clean close. The emulator switches its rate just after sending the reply,
        # as the device does, so under load the switch can land a moment after close() returns.
        deadline = time.monotonic() + 2.0
        while emu.device.baud != 9600 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert emu.device.baud == 9600
    else:
        assert words[0] == "INIT"
        assert "COMM" not in words
    assert words[-2:] == ["TSTOP", "COMM"] if transport == "pty" else words[-1] == "TSTOP"
    by_tool = {t: [s for s in samples if s.tool == t] for t in ("probe", "reference")}
    assert all(len(v) >= 12 for v in by_tool.values()), {k: len(v) for k, v in by_tool.items()}
    for series in by_tool.values():
        frames = [s.counter for s in series]
        assert frames == sorted(set(frames))  # never the same frame twice
        stamps = [s.host_ns for s in series]
        assert all(b > a for a, b in itertools.pairwise(stamps))
        assert_frame_clock(series, 60.0)
    check_against_scene(samples)
    assert dev.stats.samples == len(samples)


def test_reopen_after_clean_close(emu: Emulator, transport: str) -> None:
    url = _url(emu, transport)
    for _ in range(2):
        with open_url(url) as dev:
            assert collect(dev, 0.1)


def test_reference_frame(emu: Emulator, transport: str) -> None:
    with open_url(_url(emu, transport, "tools=probe,reference&frame=reference")) as dev:
        samples = collect(dev, 0.25)
    probes = [s for s in samples if s.tool == "probe" and s.valid]
    assert probes
    for s in probes:
        q_p, p_p, _ = scene_pose("probe", s.counter)
        q_r, p_r, valid_r = scene_pose("reference", s.counter)
        assert valid_r
        from scipy.spatial.transform import Rotation

        r_ref = Rotation.from_quat(q_r, scalar_first=True)
        r_rel = r_ref.inv() * Rotation.from_quat(q_p, scalar_first=True)
        assert np.allclose(s.p_mm, r_ref.inv().apply(p_p - p_r), atol=2e-3)
        assert abs(abs(np.dot(s.q_wxyz, r_rel.as_quat(scalar_first=True))) - 1) < 1e-9
        assert s.quality == pytest.approx(math.hypot(0.12, 0.12), abs=1e-6)


def test_untagged_rom_files_are_tracked_in_loading_order(tmp_path: Path) -> None:
    # A real .rom carries no emulator tag: the emulator gives handles its tools in loading order.
    rom = tmp_path / "8700339.rom"
    rom.write_bytes(b"NDI\x00" + bytes(range(256)) * 2 + bytes(236))
    with Emulator(EmulatorConfig(frame0=FRAME0)) as emu, open_url(f"{emu.tcp_url}?tools=probe={rom}") as dev:
        samples = collect(dev, 0.1)
    assert samples
    check_against_scene(samples)


def test_three_tools_past_the_bx_length_trap() -> None:
    # A 129-byte BX body (length byte 0x81) is what breaks ndicapy; the driver never decodes as text.
    with (
        Emulator(EmulatorConfig(tools=3, frame0=FRAME0)) as emu,
        open_url(emu.tcp_url + "?tools=probe,reference,tool3") as dev,
    ):
        samples = collect(dev, 0.2)
    assert {s.tool for s in samples if s.valid} == {"probe", "reference", "tool3"}
    check_against_scene([s for s in samples if s.tool != "tool3"])


def test_bx2_when_the_device_offers_it() -> None:
    with Emulator(EmulatorConfig(apirev="G.003.001", frame0=FRAME0)) as emu:
        with open_url(emu.tcp_url + "?tools=probe,reference") as dev:
            samples = collect(dev, 0.2)
        assert "BX2" in emu.device.commands
        assert "BX" not in emu.device.commands
        check_against_scene(samples)
        with open_url(emu.tcp_url + "?bx2=0") as dev:
            assert collect(dev, 0.1)
        assert "BX" in emu.device.commands


def test_rate_from_the_device_and_frame_wrap() -> None:
    wrap0 = 2**32 - 6
    with Emulator(EmulatorConfig(rate_hz=20.0, frame0=wrap0)) as emu:
        with open_url(emu.tcp_url) as dev:
            assert isinstance(dev, NdiTracker)
            samples = collect(dev, 0.6)
            assert dev.rate_hz == 20.0
        with open_url(emu.tcp_url + "?rate=30") as dev:
            assert isinstance(dev, NdiTracker)
            assert dev.rate_hz == 30.0  # SET on the device, read back with GET
    frames = [s.counter for s in samples]
    assert len(frames) >= 8
    assert min(frames) < 50 < 2**32 - 10 < max(frames)  # crossed the uint32 wrap
    steps = [(b - a) % 2**32 for a, b in itertools.pairwise(frames)]
    assert all(step >= 1 for step in steps)
    assert_frame_clock(samples, 20.0)


def test_out_of_volume_is_a_status(emu: Emulator, transport: str) -> None:
    with open_url(_url(emu, transport, "tools=probe,reference")) as dev:
        assert collect(dev, 0.1)
        emu.faults.set(out_of_volume={"probe"})
        gone = collect(dev, 0.15)
        emu.faults.set(out_of_volume=set())
        back = collect(dev, 0.15)
    probe = [s for s in gone if s.tool == "probe"]
    assert probe
    assert all(s.status is PoseStatus.OUT_OF_VOLUME for s in probe)
    assert all(math.isnan(v) for s in probe for v in s.p_mm)
    assert any(s.valid for s in gone if s.tool == "reference")
    assert any(s.valid for s in back if s.tool == "probe")
    assert dev.stats.no_reading >= len(probe)


@pytest.mark.parametrize(
    ("fault", "error"),
    [
        ({"drop": 1}, DeviceTimeout),
        ({"corrupt": 1}, ProtocolError),
        ({"bad_crc": 1}, ProtocolError),
        ({"truncate": 1}, (DeviceTimeout, ProtocolError)),  # half a reply: the rest never comes
        ({"stall_s": 0.5}, DeviceTimeout),
        ({"disconnect_after": 3, "unplug_s": 0.2}, (DeviceDisconnected, DeviceTimeout)),
    ],
    ids=["drop", "corrupt", "bad_crc", "truncate", "stall", "disconnect"],
)
def test_faults_are_reported_and_the_next_connect_works(
    emu: Emulator, transport: str, fault: dict[str, object], error: type[DeviceError] | tuple[type, ...]
) -> None:
    url = _url(emu, transport, "timeout=0.2")
    dev = open_url(url)
    dev.open()
    try:
        assert collect(dev, 0.1)
        emu.faults.set(**fault)
        with pytest.raises(error):
            collect(dev, 2.0)
    finally:
        dev.close()
    if "corrupt" in fault or "bad_crc" in fault:
        assert dev.stats.corrupt >= 1
    with open_url(url) as again:
        assert collect(again, 0.2)


def test_disconnect_over_tcp_is_a_disconnect() -> None:
    with Emulator(EmulatorConfig()) as emu, open_url(emu.tcp_url + "?timeout=0.3") as dev:
        assert collect(dev, 0.05)
        emu.faults.set(disconnect_after=0)
        with pytest.raises(DeviceDisconnected, match=r"reset|closed"):
            collect(dev, 1.0)


def test_a_tracking_fault_dumps_the_last_exchanges(caplog: pytest.LogCaptureFixture) -> None:
    with Emulator(EmulatorConfig()) as emu, open_url(emu.tcp_url) as dev:
        assert collect(dev, 0.05)
        emu.faults.set(bad_crc=1)
        with caplog.at_level("ERROR", logger="seedloc.drivers.ndi.tracker"), pytest.raises(ProtocolError):
            collect(dev, 1.0)
    (record,) = [r for r in caplog.records if "exchanges" in r.getMessage()]
    text = record.getMessage()
    assert b"BX:0801".hex(" ") in text  # the command
    assert "c4 a5" in text  # and the reply that failed


def test_dead_link_is_a_disconnect(transport: str) -> None:
    emu = Emulator(EmulatorConfig(), pty=transport == "pty")
    try:
        dev = open_url(_url(emu, transport, "timeout=0.3"))
        dev.open()
        assert collect(dev, 0.05)
    finally:
        emu.close()  # the tracker goes away under an open driver
    try:
        with pytest.raises((DeviceDisconnected, DeviceTimeout)):
            collect(dev, 1.0)
        assert dev.stats.errors == 1
    finally:
        dev.close()  # must not raise or hang on a dead link
    assert not dev.is_open


def test_device_error_becomes_reply_error() -> None:
    tools = ",".join(f"t{i}" for i in range(13))  # the emulator has 12 port handles
    with Emulator(EmulatorConfig()) as emu:
        dev = open_url(f"{emu.tcp_url}?tools={tools}")
        with pytest.raises(DeviceReplyError) as info:
            dev.open()
        assert info.value.code == 0x2D
        assert not dev.is_open
        with open_url(emu.tcp_url) as ok:
            assert collect(ok, 0.05)


def test_nothing_listening_is_a_disconnect() -> None:
    with Emulator(EmulatorConfig()) as emu:
        url = emu.tcp_url
    with pytest.raises(DeviceDisconnected):
        open_url(url).open()
    with pytest.raises(DeviceDisconnected):
        open_url("ndi:///dev/nonexistent-ndi-port").open()


def test_device_left_fast_by_a_dead_session_is_reset() -> None:
    with Emulator(EmulatorConfig(), tcp=None, pty=True) as emu:
        assert emu.pty is not None
        emu.device.baud = 115200  # a previous client switched it, then died without COMM 00000
        with open_url(emu.serial_url + "?reset_wait=0.05&setup_timeout=0.3") as dev:
            assert collect(dev, 0.1)
        assert emu.pty.garbled > 0  # the RESET sent at 9600 was lost
        assert emu.device.commands[:3] == ["RESET", "INIT", "COMM"]


def test_silent_serial_port_times_out() -> None:
    with Emulator(EmulatorConfig(), tcp=None, pty=True) as emu:
        emu.device.baud = 57600  # neither 9600 nor the configured rate: nothing gets through
        dev = open_url(emu.serial_url + "?reset_wait=0.05&setup_timeout=0.2")
        with pytest.raises(DeviceTimeout):
            dev.open()


def test_url_options(tmp_path: Path) -> None:
    rom = tmp_path / "probe.rom"
    rom.write_bytes(make_rom("probe"))
    o = parse_url(f"ndi:///dev/ttyUSB0?baud=921600&tools=probe={rom},reference&frame=reference&timeout=1")
    assert o.serial
    assert o.link_url == "/dev/ttyUSB0"
    assert o.baud == 921600
    assert [t.name for t in o.tools] == ["probe", "reference"]
    assert o.tools[0].rom == make_rom("probe")
    assert o.timeout_s == 1.0
    v = parse_url("ndi+socket://10.0.0.7:8765")
    assert not v.serial
    assert v.link_url == "socket://10.0.0.7:8765"
    bad = tmp_path / "bad.rom"
    bad.write_bytes(b"nope" * 100)
    for url in (
        "ndi:///dev/ttyUSB0?speed=1",
        "ndi:///dev/ttyUSB0?baud=12345",
        "ndi:///dev/ttyUSB0?frame=reference",
        "ndi:///dev/ttyUSB0?tools=probe,probe",
        "ndi:///dev/ttyUSB0?tools=9x",
        f"ndi:///dev/ttyUSB0?tools=probe={tmp_path / 'missing.rom'}",
        f"ndi:///dev/ttyUSB0?tools=probe={bad}",
        "ndi:///dev/ttyUSB0?timeout=-1",
        "ndi:///dev/ttyUSB0?rate=50",
        "ndi+socket://10.0.0.7",
        "ndi://host/dev/ttyUSB0",
    ):
        with pytest.raises(DeviceConfigError):
            parse_url(url)
