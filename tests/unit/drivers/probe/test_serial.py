"""probe+serial:// over a pty pair, with the emulated probe writing frames on the master side."""

from __future__ import annotations

import errno
import os
from collections.abc import Iterator

import numpy as np
import pytest
import serial

from seedloc.drivers.base import DeviceDisconnected, DeviceError, DevicePermissionError
from seedloc.drivers.probe.emulator import SerialProbeEmulator
from seedloc.drivers.probe.protocol import AsciiCodec, FrameCodec, SP16Codec
from seedloc.drivers.probe.usb import (
    SERIAL_GROUP,
    UDEV_RULE_FILE,
    SerialLink,
    from_url,
    serial_error,
)
from seedloc.drivers.scene import scenario
from testkit.devices import read_distances


class PtyProbe:
    def __init__(self, codec: FrameCodec) -> None:
        master, self.slave = os.openpty()
        self.path = os.ttyname(self.slave)
        self.emu = SerialProbeEmulator.from_scene(master, scenario("S1", 2), codec)

    def close(self) -> None:
        self.emu.stop()
        os.close(self.slave)


@pytest.fixture
def pty_probe() -> Iterator[PtyProbe]:
    p = PtyProbe(SP16Codec())
    yield p
    p.close()


def test_streams_over_a_pty(pty_probe: PtyProbe) -> None:
    dev = from_url(f"probe+serial://{pty_probe.path}")
    with dev:
        # Start writing only once the port is open (raw mode), so no line discipline touches the bytes.
        pty_probe.emu.start()
        samples = read_distances(dev, 45)
    counters = [s.counter for s in samples]
    assert counters == list(range(counters[0], counters[0] + len(counters)))
    rate = (len(samples) - 1) / ((samples[-1].host_ns - samples[0].host_ns) * 1e-9)
    assert 40.0 < rate < 50.0
    _, d = scenario("S1", 2).distances(np.array(counters))
    got = np.array([np.nan if s.d_mm is None else s.d_mm for s in samples])
    np.testing.assert_allclose(got, d, atol=0.006)
    assert dev.stats.corrupt == 0


def test_ascii_codec_over_a_pty() -> None:
    p = PtyProbe(AsciiCodec())
    try:
        with from_url(f"probe+serial://{p.path}?codec=ascii") as dev:
            p.emu.start()
            samples = read_distances(dev, 10)
            p.emu.firmware.corrupt_next(1)
            samples += read_distances(dev, 10)
        counters = [s.counter for s in samples]
        assert counters[-1] - counters[0] == len(counters)  # exactly one reading missing
        assert dev.stats.corrupt == 1
    finally:
        p.close()


def test_unplug_is_a_disconnect_and_the_port_is_gone(pty_probe: PtyProbe) -> None:
    dev = from_url(f"probe+serial://{pty_probe.path}")
    dev.open()
    try:
        pty_probe.emu.start()
        read_distances(dev, 3)
        pty_probe.emu.unplug()
        with pytest.raises(DeviceDisconnected, match="gone while reading"):
            read_distances(dev, 1000)
    finally:
        dev.close()
    with pytest.raises(DeviceDisconnected):
        dev.open()


def test_second_open_is_refused(pty_probe: PtyProbe) -> None:
    with from_url(f"probe+serial://{pty_probe.path}"):
        other = from_url(f"probe+serial://{pty_probe.path}")
        with pytest.raises(DeviceError, match="in use"):
            other.open()


def test_missing_port() -> None:
    with pytest.raises(DeviceDisconnected, match="not present"):
        from_url("probe+serial:///dev/seedloc-no-such-port").open()


def test_permission_error_names_the_rule_and_dialout() -> None:
    # The tests run as root, where no tty refuses access; translate the exception pyserial raises.
    exc = serial.SerialException(
        errno.EACCES, "could not open port /dev/ttyACM0: [Errno 13] Permission denied"
    )
    err = serial_error(exc, "serial /dev/ttyACM0")
    assert isinstance(err, DevicePermissionError)
    assert UDEV_RULE_FILE in str(err)
    assert SERIAL_GROUP in str(err)


def test_emulator_in_another_process() -> None:
    # What `seedloc emulate probe` runs: a pty served by a child process, the URL on its first line.
    import signal
    import subprocess
    import sys

    code = (
        "import argparse; from seedloc.service.emulate import run_probe; "
        "run_probe(argparse.Namespace(scene='S1', seed=0, epoch_ns=None, codec='ascii', seconds=20))"
    )
    child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout is not None
        url = child.stdout.readline().strip()
        assert url.startswith("probe+serial:///dev/pts/")
        assert url.endswith("?codec=ascii")
        with from_url(url) as dev:
            samples = read_distances(dev, 10)
        assert dev.stats.corrupt == 0
        assert samples[-1].counter - samples[0].counter == len(samples) - 1
    finally:
        child.send_signal(signal.SIGINT)
        try:
            code = child.wait(10)
        except subprocess.TimeoutExpired:
            child.kill()  # still fails below, without leaving a process and its pipe to the next test
            code = child.wait()
        if child.stdout is not None:
            child.stdout.close()
    assert code == 0


def test_baud_option_is_applied(pty_probe: PtyProbe) -> None:
    with from_url(f"probe+serial://{pty_probe.path}?baud=9600") as dev:
        assert isinstance(dev.link, SerialLink)
        assert dev.link.baud == 9600
        pty_probe.emu.start()
        assert len(read_distances(dev, 3)) >= 3


def test_the_emulator_stops_on_a_signal_the_moment_it_names_its_port() -> None:
    """A stop signal right after the port line lands while the writer thread starts; it must still end
    the process at once (as a KeyboardInterrupt there, it left the thread running and the process hung)."""
    import signal
    import subprocess
    import sys

    code = (
        "import argparse; from seedloc.service.emulate import run_probe; "
        "run_probe(argparse.Namespace(scene='S1', seed=0, epoch_ns=None, codec='ascii', seconds=30))"
    )
    for stop in (signal.SIGINT, signal.SIGTERM):
        child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
        try:
            assert child.stdout is not None
            assert child.stdout.readline().startswith("probe+serial://")
            child.send_signal(stop)
            rc = child.wait(10)
        finally:
            if child.poll() is None:
                child.kill()
                child.wait()
            if child.stdout is not None:
                child.stdout.close()
        assert rc == 0, (stop, rc)


def test_a_quiet_port_is_one_wait_until_the_deadline_not_a_poll() -> None:
    """Between frames the reader sleeps until its data or its deadline: each wake-up costs more CPU than a
    frame's work on a virtual machine (docs/decisions.md). A 20-ms poll made ten reads of 0.2 s of silence."""
    master, slave = os.openpty()
    link = SerialLink(os.ttyname(slave))
    try:
        link.open()
        port = link._serial
        assert port is not None
        reads: list[int] = []
        real_read = port.read

        def counting_read(size: int = 1) -> bytes:
            reads.append(size)
            return bytes(real_read(size))

        port.read = counting_read  # type: ignore[method-assign]
        assert link.read_chunk(0.2) == b""
        assert len(reads) == 1 and link.counters["read_timeouts"] == 1
        os.write(master, b"\x55\xaa")  # and bytes that are there are returned (5 s left on the deadline)
        assert link.read_chunk(5.0) == b"\x55\xaa"
    finally:
        link.close()
        os.close(master)
        os.close(slave)
