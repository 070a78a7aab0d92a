"""The emulator as a Combined API state machine: sequences, misuse errors, frames, tools, CLI."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import termios
from dataclasses import replace

import numpy as np
import pytest
import serial
from hypothesis import given, settings
from hypothesis import strategies as st

from seedloc.drivers.ndi import protocol as p
from seedloc.drivers.ndi.emulator import (
    Emulator,
    EmulatorConfig,
    PolarisDevice,
    config_from_query,
    parse_faults,
)
from seedloc.drivers.ndi.roms import make_rom, rom_tool_name
from seedloc.drivers.scene import scenario
from testkit.processes import PY


class FakeClock:
    def __init__(self) -> None:
        self.t_ns = 10_000_000_000

    def __call__(self) -> int:
        return self.t_ns

    def advance(self, seconds: float) -> None:
        self.t_ns += round(seconds * 1e9)


def send(dev: PolarisDevice, word: str, params: str = "", crc: bool = True) -> str | bytes:
    reply = dev.handle(p.encode_command(word, params, crc=crc))
    if reply.data[:2] == p.BINARY_START:
        return reply.data
    return p.unframe_text(reply.data)


def load(dev: PolarisDevice, tool: str) -> int:
    h = p.parse_phrq(str(send(dev, "PHRQ", p.PHRQ_PASSIVE)))
    rom = make_rom(tool) + bytes(-752 % 64)  # chunks are always 64 bytes
    for addr in range(0, len(rom), 64):
        assert send(dev, "PVWR", f"{h:02X}{addr:04X}{rom[addr : addr + 64].hex()}") == "OKAY"
    assert send(dev, "PINIT", f"{h:02X}") == "OKAY"
    assert send(dev, "PENA", f"{h:02X}D") == "OKAY"
    return h


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def dev(clock: FakeClock) -> PolarisDevice:
    return PolarisDevice(EmulatorConfig(rate_hz=60.0, frame0=0xFFFFFFF0), clock)


def test_misuse_gets_polaris_errors(dev: PolarisDevice) -> None:
    assert send(dev, "PHRQ", p.PHRQ_PASSIVE) == "ERROR10"  # not initialised
    assert send(dev, "INIT") == "OKAY"
    assert send(dev, "BX", "0801") == "ERROR0C"  # not tracking
    assert send(dev, "TSTOP") == "ERROR0C"
    assert send(dev, "NOPE") == "ERROR01"
    assert p.unframe_text(dev.handle(b"INIT:0000\r").data) == "ERROR04"  # bad command CRC
    h = p.parse_phrq(str(send(dev, "PHRQ", p.PHRQ_PASSIVE)))
    assert send(dev, "PINIT", f"{h:02X}") == "ERROR0D"  # no tool definition loaded
    assert send(dev, "PVWR", f"{h:02X}0000" + "00" * 64) == "ERROR40"  # no NDI magic
    assert send(dev, "PINIT", "7F") == "ERROR2B"
    rom = make_rom("probe")
    assert send(dev, "PVWR", f"{h:02X}0000{rom[:64].hex()}") == "OKAY"
    assert send(dev, "PENA", f"{h:02X}D") == "ERROR0E"  # not initialised
    assert send(dev, "PINIT", f"{h:02X}") == "OKAY"
    assert send(dev, "PENA", f"{h:02X}X") == "ERROR09"
    assert send(dev, "PDIS", f"{h:02X}") == "ERROR0F"
    assert send(dev, "PENA", f"{h:02X}D") == "OKAY"
    assert send(dev, "TSTART") == "OKAY"
    assert send(dev, "PHSR", "00") == "ERROR0C"  # setup commands are refused while tracking
    assert send(dev, "PHRQ", p.PHRQ_PASSIVE) == "ERROR0C"
    assert send(dev, "TSTOP") == "OKAY"


def test_phsr_filters_by_state(dev: PolarisDevice) -> None:
    send(dev, "INIT")
    a = load(dev, "probe")
    b = p.parse_phrq(str(send(dev, "PHRQ", p.PHRQ_PASSIVE)))
    rom = make_rom("reference")
    send(dev, "PVWR", f"{b:02X}0000{rom[:64].hex()}")
    assert p.parse_phsr(str(send(dev, "PHSR", "00"))) == [(a, 0x31), (b, 0x01)]
    assert p.parse_phsr(str(send(dev, "PHSR", "02"))) == [(b, 0x01)]
    assert p.parse_phsr(str(send(dev, "PHSR", "03"))) == []
    assert p.parse_phsr(str(send(dev, "PHSR", "04"))) == [(a, 0x31)]
    assert send(dev, "PHF", f"{b:02X}") == "OKAY"
    assert p.parse_phsr(str(send(dev, "PHSR"))) == [(a, 0x31)]
    info = p.parse_phinf(str(send(dev, "PHINF", f"{a:02X}0001")))
    assert info is not None
    assert info.port_status == 0x31


def test_client_forms_without_crc_and_lower_case(dev: PolarisDevice) -> None:
    assert p.unframe_text(dev.handle(b"INIT\r").data) == "OKAY"  # Plus on the network path
    assert p.unframe_text(dev.handle(b"APIREV \r").data) == "G.001.005"  # CAPIsample
    assert p.unframe_text(dev.handle(b"phsr 00\r").data) == "00"
    assert "Freeze Tag: Polaris Vicra Rev 007.000" in str(send(dev, "VER", "0"))


def test_frames_follow_the_clock_and_wrap(dev: PolarisDevice, clock: FakeClock) -> None:
    send(dev, "INIT")
    load(dev, "probe")
    load(dev, "reference")
    send(dev, "TSTART")
    clock.advance(0.25 / 60)  # inside frame 0
    first = p.parse_bx(bytes(send(dev, "BX", "0801")))  # type: ignore[arg-type]
    again = p.parse_bx(bytes(send(dev, "BX", "0801")))  # type: ignore[arg-type]
    assert [t.frame for t in first.tools] == [0xFFFFFFF0] * 2
    assert again == first  # polling within one frame returns the same frame
    clock.advance(20 / 60)
    later = p.parse_bx(bytes(send(dev, "BX", "0801")))  # type: ignore[arg-type]
    assert later.tools[0].frame == (0xFFFFFFF0 + 20) % 2**32 == 4  # uint32 wrap
    base = scenario("S1", 0)
    scene = replace(base, tracker=replace(base.tracker, rate_hz=60.0))
    _, q, pos, valid = scene.poses(np.array([20]), "probe")
    assert valid[0]
    assert np.allclose(later.tools[0].t_mm, pos[0], atol=1e-3)
    assert np.allclose(later.tools[0].q_wxyz, q[0], atol=1e-6)
    tx = p.parse_tx(str(send(dev, "TX", "0801")))
    assert np.allclose(tx.tools[0].t_mm, pos[0], atol=0.006)


def test_rate_change_keeps_frames_continuous(dev: PolarisDevice, clock: FakeClock) -> None:
    send(dev, "INIT")
    clock.advance(1.0)
    f0 = dev.wire_frame(dev.frame_index())
    assert send(dev, "SET", "Param.Tracking.Illuminator Rate=0") == "OKAY"
    assert p.parse_get(str(send(dev, "GET", "Param.Tracking.Track Frequency"))) == {
        "Param.Tracking.Track Frequency": "0"
    }
    clock.advance(1.0)
    assert (dev.wire_frame(dev.frame_index()) - f0) % 2**32 == 20
    assert send(dev, "SET", "Param.Tracking.Illuminator Rate=7") == "ERROR36"
    assert send(dev, "GET", "Param.Nope") == "ERROR34"


def test_out_of_volume_and_tools_not_in_view(clock: FakeClock) -> None:
    dev = PolarisDevice(EmulatorConfig(tools=1, rate_hz=20.0), clock)
    send(dev, "INIT")
    a = load(dev, "probe")
    b = load(dev, "reference")  # only one tool is in view
    send(dev, "TSTART")
    clock.advance(0.01)
    dev.faults.set(out_of_volume={"probe"})
    plain = p.parse_bx(bytes(send(dev, "BX", "0001"))).by_handle()  # type: ignore[arg-type]
    assert plain[a].state is p.ToolState.MISSING
    assert plain[a].port_status & p.PortStatus.OUT_OF_VOLUME
    assert plain[b].state is p.ToolState.MISSING
    assert not plain[b].port_status & p.PortStatus.OUT_OF_VOLUME
    every = p.parse_bx(bytes(send(dev, "BX", "0801"))).by_handle()  # type: ignore[arg-type]
    assert every[a].state is p.ToolState.VALID
    assert every[a].port_status & p.PortStatus.OUT_OF_VOLUME


def test_bx2_offered_by_vega_apirev(clock: FakeClock) -> None:
    dev = PolarisDevice(EmulatorConfig(apirev="G.003.001"), clock)
    assert p.parse_apirev(str(send(dev, "APIREV"))).supports_bx2
    send(dev, "INIT")
    h = load(dev, "probe")
    send(dev, "TSTART")
    reply = dev.handle(p.encode_command("BX2", p.BX2_OPTIONS))
    parsed = p.parse_bx2(reply.data)
    assert [t.handle for t in parsed.tools] == [h]
    assert parsed.frame == parsed.tools[0].frame
    assert parsed.timestamp_ns is not None
    assert parsed.timestamp_ns > 1_600_000_000 * 10**9


def test_reset_and_comm(dev: PolarisDevice) -> None:
    reply = dev.handle(p.encode_command("COMM", "50000"))
    assert p.unframe_text(reply.data) == "OKAY"
    assert reply.new_baud == 115200
    assert p.unframe_text(dev.handle(p.encode_command("COMM", "90000")).data) == "ERROR06"
    assert dev.handle(p.encode_command("COMM", "60001")).new_baud == 921600  # CAPIsample: handshake on
    assert p.unframe_text(dev.handle(p.encode_command("COMM", "50300")).data) == "ERROR06"
    reset = dev.handle(p.encode_command("RESET", "0"))
    assert reset.data == b"RESETBE6F\r"
    assert reset.new_baud == 9600
    assert send(dev, "PHSR") == "ERROR10"  # INIT again after a reset


def test_roms_and_fault_parsing() -> None:
    assert rom_tool_name(make_rom("reference")) == "reference"
    assert rom_tool_name(b"NDI\x00" + bytes(748)) is None
    f = parse_faults("drop@2,stall@1+1.5,disconnect@10,oov@3+2")
    assert [(x.kind, x.at_s, x.duration_s) for x in f.schedule] == [
        ("drop", 2.0, None),
        ("stall", 1.0, 1.5),
        ("disconnect", 10.0, None),
        ("oov", 3.0, 2.0),
    ]
    with pytest.raises(ValueError, match="bad NDI fault"):
        parse_faults("explode@1")
    with pytest.raises(ValueError, match="rate must be"):
        EmulatorConfig(rate_hz=50.0)


def test_config_from_url_style_options(clock: FakeClock) -> None:
    config = config_from_query(
        {"scene": "S3", "seed": "4", "epoch_ns": str(clock.t_ns), "rate": "30", "tools": "3"}
    )
    assert (config.scene, config.seed, config.rate_hz, config.tools) == ("S3", 4, 30.0, 3)
    dev = PolarisDevice(config, clock)
    clock.advance(1.0)
    assert dev.frame_index() == 30  # epoch_ns puts scene time 0 where other emulators have it
    for bad, match in (
        ({"nope": "1"}, "unknown emulator option"),
        ({"seed": "x"}, "seed"),
        ({"scene": "S9"}, "S9"),
    ):
        with pytest.raises(ValueError, match=match):
            config_from_query(bad)


def test_pty_drops_bytes_at_the_wrong_line_rate() -> None:
    with Emulator(tcp=None, pty=True) as emu:
        assert emu.pty is not None
        with serial.Serial(emu.pty.path, 115200, timeout=0.3) as port:
            port.write(b"INIT:E3A5\r")
            assert port.read(9) == b""  # the device listens at 9600
            assert emu.pty.garbled > 0
            port.baudrate = 9600
            port.write(b"INIT:E3A5\r")
            assert port.read(9) == b"OKAYA896\r"
            port.write(p.encode_command("COMM", "50000"))
            assert port.read(9) == b"OKAYA896\r"
            port.baudrate = 115200
            assert termios.tcgetattr(port.fd)[5] == termios.B115200
            port.write(b"VER:065EE\r")
            assert b"Freeze Tag" in port.read_until(b"\r")


def test_cli_serves_until_sigterm() -> None:
    proc = subprocess.Popen(
        [*PY, "emulate", "ndi", "--listen", "127.0.0.1:0", "--rate", "20"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert line.startswith("ndi emulator listening on ndi+socket://127.0.0.1:"), line
        url = line.split()[-1]
        from seedloc.drivers.base import open_url

        with open_url(url) as dev:
            samples = []
            while not samples:
                samples = dev.read(1.0)
            assert samples[0].tool == "probe"
        os.kill(proc.pid, signal.SIGTERM)
        assert proc.wait(10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
        for stream in (proc.stdout, proc.stderr):
            if stream is not None:
                stream.close()


@settings(max_examples=150, deadline=None)
@given(st.lists(st.binary(max_size=60), max_size=8))
def test_any_bytes_get_exactly_one_framed_reply(lines: list[bytes]) -> None:
    dev = PolarisDevice(EmulatorConfig(), FakeClock())
    for words in (b"INIT:E3A5\r", *(line.replace(b"\r", b"") + b"\r" for line in lines)):
        data = dev.handle(words).data
        if data[:2] == p.BINARY_START:
            p.unframe_binary(data)
        else:
            p.unframe_text(data)  # payload + CRC + CR, never an exception, never silence


@settings(max_examples=100, deadline=None)
@given(
    st.sampled_from(
        ["PHSR", "PHRQ", "PHF", "PVWR", "PINIT", "PENA", "PDIS", "PHINF", "TX", "BX", "BX2", "SET", "GET"]
    ),
    st.text(alphabet="0123456789ABCDEFabcdef*=. SDX", max_size=140),
)
def test_misformed_parameters_get_errors_not_crashes(word: str, params: str) -> None:
    dev = PolarisDevice(EmulatorConfig(), FakeClock())
    send(dev, "INIT")
    load(dev, "probe")
    reply = dev.handle(p.encode_command(word, params))
    assert reply.data.endswith(b"\r") or reply.data[:2] == p.BINARY_START


def _exchange(sock: socket.socket, line: bytes) -> bytes:
    sock.sendall(line)
    buf = b""
    while True:
        size = p.reply_size(buf, True)
        if size is not None:
            assert size == len(buf)  # one reply per command, nothing unsolicited
            return buf
        chunk = sock.recv(4096)
        assert chunk, "emulator hung up"
        buf += chunk


def test_capisample_sequence_over_tcp() -> None:
    """NDI's own sample code talks without CRCs (`WORD params`) and expects ERROR0C for TX before
    TSTART; Plus sends a bare `INIT`; SKS formats handles in lower case (reference §3.1)."""
    with Emulator(EmulatorConfig(apirev="G.003.001")) as emu:
        assert emu.tcp is not None
        with socket.create_connection(emu.tcp.address, timeout=2.0) as sock:

            def text(line: bytes) -> str:
                return p.unframe_text(_exchange(sock, line))

            assert text(b"GET Features.Firmware.Version\r") == "Features.Firmware.Version=007.000.012\n"
            assert p.parse_apirev(text(b"APIREV \r")).supports_bx2
            assert text(b"INIT\r") == "OKAY"
            assert text(b"TX 0001\r") == "ERROR0C"
            assert text(b"SET Param.User.String0=seedloc\r") == "OKAY"
            assert text(b"GET Param.User.String0\r") == "Param.User.String0=seedloc\n"
            h = p.parse_phrq(text(b"PHRQ ********" + b"*1" + b"00**\r"))
            rom = make_rom("probe") + bytes(-752 % 64)
            for addr in range(0, len(rom), 64):
                assert text(f"PVWR {h:02x}{addr:04X}{rom[addr : addr + 64].hex()}\r".encode()) == "OKAY"
            assert p.parse_phsr(text(b"PHSR 02\r")) == [(h, 0x01)]
            assert text(f"PINIT {h:02x}\r".encode()) == "OKAY"
            assert text(p.encode_command("PENA", f"{h:02x}D")) == "OKAY"  # lower case + CRC (SKS)
            assert p.parse_phsr(text(b"PHSR 04\r")) == [(h, 0x31)]
            info = p.parse_phinf(text(f"PHINF {h:02X}0025\r".encode()))
            assert info is not None
            assert info.port_status & 0x31 == 0x31  # Plus requires bit 0x20 (enabled)
            assert text(b"TSTART \r") == "OKAY"
            bx2 = p.parse_bx2(_exchange(sock, b"BX2 --6d=tools --3d=all --sensor=all --1d=buttons\r"))
            assert [t.handle for t in bx2.tools] == [h]
            bx = p.parse_bx(_exchange(sock, b"BX 0801\r"))
            assert bx2.frame is not None
            assert (bx.tools[0].frame - bx2.frame) % 2**32 < 30  # same clock, a little later
            assert p.parse_tx(text(b"tx 0801\r")).tools[0].handle == h  # ROSILO's lower case
            assert text(b"TSTOP \r") == "OKAY"
