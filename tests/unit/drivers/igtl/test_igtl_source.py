"""igtl:// pose source against pyigtl's OpenIGTLinkServer, standing in for a PlusServer."""

from __future__ import annotations

import io
import json
import math
import signal
import socket
import struct
import threading
import time
from collections.abc import Iterator

import numpy as np
import pyigtl
import pytest

from seedloc.drivers.base import DeviceDisconnected, ProtocolError, open_url
from seedloc.drivers.igtl.source import IgtlPoseSource
from seedloc.estimator.samples import PoseSample, PoseStatus
from seedloc.service.config import parse_config
from seedloc.service.devices import DeviceRunner
from seedloc.service.monitor import run_monitor
from tests.hil.support import free_port


class Plus:
    """pyigtl's server on loopback with its serving thread only. Its constructor replaces the process's
    SIGTERM/SIGINT handlers: they are put back. (Its host-and-port printing thread sleeps 5 s at a time,
    so it is not started.)"""

    def __init__(self, port: int) -> None:
        saved = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}
        self.server = pyigtl.OpenIGTLinkServer(port=port, local_server=True, start_now=False)
        for sig, handler in saved.items():
            signal.signal(sig, handler)
        self.thread = threading.Thread(target=self.server.serve_forever, name="plus-standin")
        self.thread.start()

    def send(self, msg: pyigtl.MessageBase) -> None:
        self.server.send_message(msg, wait=False)

    def close(self) -> None:
        self.server.stop()
        self.thread.join(5)


@pytest.fixture
def plus() -> Iterator[tuple[Plus, int]]:
    port = free_port()
    p = Plus(port)
    try:
        yield p, port
    finally:
        p.close()


def rot_z(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def transform(
    name: str, deg: float, p: tuple[float, float, float], version: int = 1
) -> pyigtl.TransformMessage:
    m = np.eye(4)
    m[:3, :3] = rot_z(deg)
    m[:3, 3] = p
    msg = pyigtl.TransformMessage(m, device_name=name)
    msg.header_version = version
    return msg


class StandardPosition(pyigtl.MessageBase):
    """POSITION as the OpenIGTLink standard lays it out (x y z, then qx qy qz w: 28 bytes). pyigtl's own
    PositionMessage packs a different, point-like layout, so only its header code is used here."""

    def __init__(self, name: str, p: tuple[float, ...], q_xyzw: tuple[float, ...]) -> None:
        super().__init__(device_name=name)
        self._message_type = "POSITION"
        self._valid_message = True
        self.values = (*p, *q_xyzw)

    def _pack_content(self) -> bytes:
        return struct.pack(">7f", *self.values)


def read_until(dev: IgtlPoseSource, n: int, timeout_s: float = 10.0) -> list[PoseSample]:
    out: list[PoseSample] = []
    deadline = time.monotonic() + timeout_s
    while len(out) < n:
        assert time.monotonic() < deadline, f"only {len(out)} samples"
        out += [s for s in dev.read(0.1) if isinstance(s, PoseSample)]
    return out


def test_transforms_of_the_named_tool_become_poses_others_are_skipped(plus: tuple[Plus, int]) -> None:
    server, port = plus
    dev = open_url(f"igtl://127.0.0.1:{port}?tool=ProbeToReference")
    assert isinstance(dev, IgtlPoseSource)
    with dev:
        server.send(pyigtl.StringMessage("hello", device_name="Status"))
        server.send(transform("StylusToReference", 10, (9, 9, 9)))
        server.send(transform("ProbeToReference", 30, (1.5, -2.0, 300.0)))
        server.send(transform("ProbeToReference", 45, (2.5, -3.0, 301.0), version=2))
        a, b = read_until(dev, 2)
    assert a.valid and b.valid and (a.tool, a.counter, b.counter) == ("probe", 1, 2)
    h = math.radians(30) / 2
    np.testing.assert_allclose(a.q_wxyz, (math.cos(h), 0, 0, math.sin(h)), atol=1e-6)
    np.testing.assert_allclose(a.p_mm, (1.5, -2.0, 300.0), atol=1e-4)
    h = math.radians(45) / 2
    np.testing.assert_allclose(b.q_wxyz, (math.cos(h), 0, 0, math.sin(h)), atol=1e-6)
    assert dev.stats.extra["other_messages"] == 2 and dev.stats.samples == 2


def test_a_standard_position_message_becomes_a_pose(plus: tuple[Plus, int]) -> None:
    server, port = plus
    h = math.radians(60) / 2
    with IgtlPoseSource(f"igtl://127.0.0.1:{port}?tool=Probe") as dev:
        server.send(StandardPosition("Probe", (1, 2, 3), (0, math.sin(h), 0, math.cos(h))))
        (s,) = read_until(dev, 1)
    assert s.valid
    np.testing.assert_allclose(s.q_wxyz, (math.cos(h), 0, math.sin(h), 0), atol=1e-6)
    np.testing.assert_allclose(s.p_mm, (1, 2, 3))


def test_a_transform_marked_invalid_and_a_silent_tool_are_missing_poses(plus: tuple[Plus, int]) -> None:
    server, port = plus
    with IgtlPoseSource(f"igtl://127.0.0.1:{port}?tool=ProbeToReference&missing=0.2") as dev:
        invalid = transform("ProbeToReference", 0, (1, 2, 3), version=2)
        invalid.metadata = {"TransformStatus": "INVALID"}  # what PLUS sends for a tool out of view
        server.send(invalid)
        (s,) = read_until(dev, 1)
        assert s.status is PoseStatus.MISSING and all(math.isnan(v) for v in s.p_mm)
        # Then only other tools: after `missing` s the source says the tool is missing, again and again.
        t0 = time.monotonic()
        while time.monotonic() - t0 < 0.7:
            server.send(transform("StylusToReference", 0, (0, 0, 0)))
            time.sleep(0.05)
        later = [x for x in dev.read(0.5) if isinstance(x, PoseSample)]
        later += [x for x in dev.read(0.5) if isinstance(x, PoseSample)]
    assert later and all(x.status is PoseStatus.MISSING for x in later)
    assert [x.counter for x in later] == list(range(2, 2 + len(later)))
    assert dev.stats.no_reading == 1 + len(later)


def read_many(dev: IgtlPoseSource, n: int) -> None:
    for _ in range(n):
        dev.read(0.1)


class RawServer:
    """A server that sends fixed bytes to the first client and then closes or keeps the link."""

    def __init__(self, payload: bytes, close: bool = True) -> None:
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.payload, self.close_after = payload, close
        self.thread = threading.Thread(target=self._serve, name="raw-igtl-server")
        self.thread.start()

    def _serve(self) -> None:
        conn, _ = self.sock.accept()
        with conn:
            conn.sendall(self.payload)
            if not self.close_after:
                conn.recv(1)  # until the client goes

    def stop(self) -> None:
        self.thread.join(5)
        self.sock.close()


def _header(mtype: bytes, device: bytes, size: int, crc: int) -> bytes:
    return struct.pack(">H12s20sIIQQ", 1, mtype, device, 0, 0, size, crc)


def _bad_crc() -> bytes:
    raw = bytearray(transform("Probe", 0, (1, 2, 3)).pack())
    raw[-1] ^= 1
    return bytes(raw)


@pytest.mark.parametrize(
    ("payload", "error", "match"),
    [
        (b"\x00\x01" + b"\xff" * 100, ProtocolError, "not printable ASCII"),
        (_header(b"TRANSFORM", b"Probe", 2**60, 0), ProtocolError, "exceeds the"),
        (_bad_crc(), ProtocolError, "bad CRC"),
        (_header(b"WHATEVER", b"Probe", 0, 0), ProtocolError, "not an OpenIGTLink type"),
        (transform("Probe", 0, (1, 2, 3)).pack()[:70], DeviceDisconnected, "in the middle of a message"),
        (_header(b"TRANSFORM", b"Probe", 0, 0), ProtocolError, "TRANSFORM content is 0 bytes"),
    ],
    # Named, not shown: some payloads carry a timestamp, and xdist's workers must collect the same ids.
    ids=["not-ascii", "too-long", "bad-crc", "unknown-type", "cut-short", "empty-transform"],
)
def test_a_bad_server_is_a_device_fault(payload: bytes, error: type[Exception], match: str) -> None:
    srv = RawServer(payload, close=error is DeviceDisconnected)
    try:
        dev = IgtlPoseSource(f"igtl://127.0.0.1:{srv.port}?tool=Probe")
        with dev, pytest.raises(error, match=match):
            read_many(dev, 50)
    finally:
        srv.stop()
    assert error is DeviceDisconnected or dev.stats.corrupt == 1


def test_the_config_accepts_an_igtl_tracker() -> None:
    cfg = parse_config({"devices": {"tracker": "igtl://127.0.0.1:18944?tool=ProbeToReference"}})
    assert cfg.devices.tracker.startswith("igtl://")


def test_a_refused_connection_is_a_disconnect() -> None:
    with pytest.raises(DeviceDisconnected, match="cannot connect"):
        IgtlPoseSource(f"igtl://127.0.0.1:{free_port()}?tool=P").open()


def test_the_runner_reconnects_when_plus_restarts_and_reports_health() -> None:
    port = free_port()
    got: list[object] = []
    runner = DeviceRunner(
        "tracker", f"igtl://127.0.0.1:{port}?tool=ProbeToReference", lambda _n, s: got.append(s)
    )
    plus = Plus(port)
    runner.start()
    try:

        def stream(p: Plus, n: int) -> None:
            for k in range(n):
                p.send(transform("ProbeToReference", k, (k, 0, 0)))
                time.sleep(1 / 60)

        deadline = time.monotonic() + 10
        while sum(isinstance(s, PoseSample) and s.valid for s in got) < 10:
            assert time.monotonic() < deadline
            stream(plus, 5)
        health = runner.health("n")
        assert health["connected"] and health["rate_hz"] > 0
        plus.close()
        n_before = len(got)
        plus = Plus(port)
        deadline = time.monotonic() + 15
        while (
            runner.reconnects == 0 or sum(isinstance(s, PoseSample) and s.valid for s in got[n_before:]) < 5
        ):
            assert time.monotonic() < deadline, runner.health("n")
            stream(plus, 5)
        assert runner.errors >= 1 and "DeviceDisconnected" in runner.last_error
    finally:
        assert runner.stop()
        plus.close()
    kinds = [getattr(s, "kind", None) for s in got]
    assert "device-fault" in kinds and kinds.count("device-connected") >= 2


def test_monitor_prints_igtl_poses_and_a_summary(plus: tuple[Plus, int]) -> None:
    server, port = plus

    def stream() -> None:
        for k in range(40):
            server.send(transform("ProbeToReference", k, (k, 0, 0)))
            time.sleep(1 / 60)

    th = threading.Thread(target=stream, name="plus-stream")
    th.start()
    out = io.StringIO()
    try:
        code = run_monitor(f"igtl://127.0.0.1:{port}?tool=ProbeToReference", 1.0, out)
    finally:
        th.join()
    lines = [json.loads(x) for x in out.getvalue().splitlines()]
    poses = [x for x in lines if x.get("kind") == "pose" and x["valid"]]
    assert code == 0 and poses and poses[0]["tool"] == "probe"
    assert lines[-1]["kind"] == "summary"
