"""The OpenIGTLink server against pyigtl's own client, standing in for 3D Slicer.

The adapter subscribes to seed and probe/tip on a real zenoh session (multicast scouting off, loopback
endpoint); the test publishes the daemon's messages on it, as the pipeline would, and reads them back
with pyigtl.OpenIGTLinkClient. A stalled client, garbage, an absurd body size and a bad CRC must cost
only the peer that sent them.
"""

from __future__ import annotations

import json
import logging
import re
import socket
import struct
import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pyigtl
import pytest
import zenoh

from seedloc.service.bus import zenoh_config
from seedloc.service.config import ConfigError, OpenIGTLinkSettings, ZenohSettings, parse_config
from seedloc.service.openigtlink import CHI2_3_95, IgtlAdapter, ellipsoid_axes_mm, seed_messages, tip_messages
from tests.hil.support import free_port

NODE = "igtltest"
COV = [[0.30, 0.05, 0.0], [0.05, 0.20, 0.02], [0.0, 0.02, 0.90]]


def seed_msg(seq: int, pos: tuple[float, float, float] = (10.0, -20.0, -150.0)) -> dict[str, Any]:
    return {
        "schema": "seedloc.seed/1",
        "node": NODE,
        "seq": seq,
        "t_unix_s": 1.8e9 + seq,
        "frame": "tracker",
        "position_mm": list(pos),
        "covariance_mm2": COV,
        "r95_mm": float(np.sqrt(CHI2_3_95 * 0.9006)),
        "weak_axis": [0.0, 0.0, 1.0],
        "state": "converging",
        "stop_ready": False,
        "n_used": 100 + seq,
        "n_rejected": 0,
        "residual_rms_mm": 0.4,
        "gdop": 3.0,
        "coverage": 7,
        "time_offset_s": 0.0,
    }


def tip_msg(k: int) -> dict[str, Any]:
    half = 0.5 * np.deg2rad(30.0)
    return {
        "schema": "seedloc.tip/1",
        "node": NODE,
        "t_unix_s": 1.8e9 + k / 60,
        "frame": "tracker",
        "tip_mm": [1.0, 2.0, 3.0 + k],
        "axis": [0.0, 0.0, 1.0],
        "frame_counter": k,
        "marker_q_wxyz": [float(np.cos(half)), 0.0, 0.0, float(np.sin(half))],
        "marker_p_mm": [5.0, 6.0, 7.0],
    }


# ----- conversions -----------------------------------------------------------------------------------
def test_seed_messages_unpack_in_pyigtl_as_the_design_names_them() -> None:
    msgs = seed_messages(seed_msg(3))
    assert [m.device_name for m in msgs] == ["SeedToTracker", "SeedCovToTracker", "Seed", "SeedStatus"]
    back = {}
    for m in msgs:
        raw = m.pack()
        header = pyigtl.MessageBase.parse_header(raw[:58])
        assert header["header_version"] == 2
        u = pyigtl.MessageBase.create_message(header["message_type"])
        u.unpack(header, raw[58:])
        back[u.device_name] = u
    seed = back["SeedToTracker"].matrix
    np.testing.assert_allclose(seed[:3, 3], [10.0, -20.0, -150.0], atol=1e-4)
    np.testing.assert_allclose(seed[:3, :3], np.eye(3), atol=1e-6)
    cov = back["SeedCovToTracker"].matrix
    a = cov[:3, :3]
    # The columns map the unit sphere onto the 95 % ellipsoid: A Aᵀ = k² Σ, right-handed.
    np.testing.assert_allclose(a @ a.T, CHI2_3_95 * np.asarray(COV), rtol=1e-5, atol=1e-6)
    assert np.linalg.det(a) > 0
    np.testing.assert_allclose(cov[:3, 3], [10.0, -20.0, -150.0], atol=1e-4)
    point = back["Seed"]
    np.testing.assert_allclose(point.positions[0], [10.0, -20.0, -150.0], atol=1e-4)
    assert point.diameters[0] == pytest.approx(2 * seed_msg(3)["r95_mm"], rel=1e-6)
    assert json.loads(back["SeedStatus"].string) == seed_msg(3)
    assert back["SeedStatus"].timestamp == pytest.approx(1.8e9 + 3, abs=1e-6)


def test_the_ellipsoid_axes_are_right_handed_for_any_eigenvector_sign() -> None:
    rng = np.random.default_rng(1)
    for _ in range(50):
        b = rng.normal(size=(3, 3))
        cov = b @ b.T + 0.01 * np.eye(3)
        a = ellipsoid_axes_mm(cov)
        np.testing.assert_allclose(a @ a.T, CHI2_3_95 * cov, rtol=1e-8, atol=1e-10)
        assert np.linalg.det(a) > 0


def test_tip_messages_carry_the_marker_pose_and_the_tip() -> None:
    probe, tip = tip_messages(tip_msg(2))
    assert (probe.device_name, tip.device_name) == ("ProbeToTracker", "ProbeTipToTracker")
    c, s = np.cos(np.deg2rad(30)), np.sin(np.deg2rad(30))
    np.testing.assert_allclose(probe.matrix[:3, :3], [[c, -s, 0], [s, c, 0], [0, 0, 1]], atol=1e-6)
    np.testing.assert_allclose(probe.matrix[:3, 3], [5, 6, 7])
    np.testing.assert_allclose(tip.matrix, [[1, 0, 0, 1], [0, 1, 0, 2], [0, 0, 1, 5], [0, 0, 0, 1]])
    # A tip message without the marker pose (an older daemon) still gives the tip.
    old = {k: v for k, v in tip_msg(2).items() if not k.startswith("marker_")}
    assert [m.device_name for m in tip_messages(old)] == ["ProbeTipToTracker"]


def test_a_reference_frame_names_the_devices() -> None:
    msg = {**seed_msg(1), "frame": "reference"}
    assert seed_messages(msg)[0].device_name == "SeedToReference"


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ({"listen": "18944"}, "not host:port"),
        ({"listen": "127.0.0.1:70000"}, "not host:port"),
        ({"listen": "127.0.0.1:18944", "queue": 0}, "openigtlink.queue = 0 is out of range"),
        ({"listen": "127.0.0.1:18944", "send_timeout_s": 0}, "send_timeout_s = 0.0 is out of range"),
        ({"listen": "127.0.0.1:18944", "port": 1}, "unknown key.*openigtlink.port"),
    ],
)
def test_bad_openigtlink_settings_are_config_errors(table: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        parse_config({"openigtlink": table}, "t.toml")


def test_a_frame_too_long_for_a_device_name_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="at most 10 ASCII"):
        parse_config({"openigtlink": {"listen": "127.0.0.1:1"}, "estimator": {"frame": "reference-marker"}})
    assert parse_config({}).openigtlink.listen == ""  # off by default


# ----- the server with real clients ----------------------------------------------------------------------
@pytest.fixture
def session() -> Iterator[zenoh.Session]:
    s = zenoh.open(zenoh_config(ZenohSettings(listen=(f"tcp/127.0.0.1:{free_port()}",))))
    try:
        yield s
    finally:
        s.close()


@pytest.fixture
def adapter(session: zenoh.Session) -> Iterator[IgtlAdapter]:
    a = IgtlAdapter(session, f"seedloc/{NODE}", OpenIGTLinkSettings("127.0.0.1:0", 64, 0.5))
    a.start()
    try:
        yield a
    finally:
        assert a.stop()


class Client:
    """pyigtl's client with its thread joined on close (the suite checks for leaked threads)."""

    def __init__(self, port: int) -> None:
        self.c = pyigtl.OpenIGTLinkClient("127.0.0.1", port)

    def close(self) -> None:
        self.c.stop()
        self.c._client_thread.join(5)


@pytest.fixture
def clients(adapter: IgtlAdapter) -> Iterator[list[Client]]:
    made: list[Client] = []
    yield made
    for c in made:
        c.close()


def wait_clients(adapter: IgtlAdapter, n: int) -> None:
    deadline = time.monotonic() + 10
    while len(adapter.stats()["clients"]) != n:
        assert time.monotonic() < deadline, f"expected {n} clients, have {adapter.stats()['clients']}"
        time.sleep(0.02)


def publish(session: zenoh.Session, key: str, payload: dict[str, Any]) -> None:
    session.put(f"seedloc/{NODE}/{key}", json.dumps(payload), encoding=zenoh.Encoding.APPLICATION_JSON)


def wait_seed(client: Client, seq: int, timeout_s: float = 10.0) -> dict[str, Any]:
    """The SeedStatus message with this seq (earlier ones are skipped: pyigtl keeps one per device)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        m = client.c.wait_for_message("SeedStatus", timeout=0.2)
        if m is not None:
            got: dict[str, Any] = json.loads(m.string)
            if got["seq"] >= seq:
                return got
    raise AssertionError(f"no SeedStatus with seq >= {seq}")


def test_two_clients_receive_every_message_kind(
    session: zenoh.Session, adapter: IgtlAdapter, clients: list[Client]
) -> None:
    port = adapter.server.address[1]
    clients += [Client(port), Client(port)]
    wait_clients(adapter, 2)
    publish(session, "probe/tip", tip_msg(1))
    publish(session, "seed", seed_msg(1))
    for c in clients:
        assert wait_seed(c, 1)["seq"] == 1
        names = {}
        for name in ("ProbeToTracker", "ProbeTipToTracker", "SeedToTracker", "SeedCovToTracker", "Seed"):
            names[name] = c.c.wait_for_message(name, timeout=5)
            assert names[name] is not None, name
        np.testing.assert_allclose(names["ProbeTipToTracker"].matrix[:3, 3], [1, 2, 4], atol=1e-5)
        np.testing.assert_allclose(names["SeedToTracker"].matrix[:3, 3], [10, -20, -150], atol=1e-4)
    assert adapter.stats()["errors"] == 0


def test_a_stalled_client_loses_its_own_messages_and_is_dropped_the_other_keeps_up(
    session: zenoh.Session, adapter: IgtlAdapter, clients: list[Client], caplog: pytest.LogCaptureFixture
) -> None:
    port = adapter.server.address[1]
    # A Slicer that stops reading: its own receive thread blocks (on pyigtl's incoming-message lock), so
    # nothing drains its socket; a small receive buffer makes its kernel buffers fill quickly.
    stalled = Client(port)
    clients.append(stalled)
    wait_clients(adapter, 1)
    stalled.c.lock_incoming_messages.acquire()
    live = Client(port)
    clients.append(live)
    wait_clients(adapter, 2)
    payload = {**seed_msg(0), "padding": "x" * 20_000}  # a big message fills the stalled link sooner
    try:
        with caplog.at_level(logging.WARNING, logger="seedloc.service.openigtlink"):
            seq = 0
            deadline = time.monotonic() + 30
            while adapter.stats()["dropped_clients"].get("stalled", 0) == 0:
                assert time.monotonic() < deadline, adapter.stats()
                seq += 1
                publish(session, "seed", {**payload, "seq": seq})
                assert (
                    wait_seed(live, seq)["seq"] == seq
                )  # the live client gets each one while the other stalls
            # After the drop the live client still gets everything.
            for k in range(seq + 1, seq + 6):
                publish(session, "seed", seed_msg(k))
                assert wait_seed(live, k)["seq"] == k
        assert any("stalled or half-open" in r.getMessage() for r in caplog.records)
        st = adapter.stats()
        assert len(st["clients"]) == 1 and st["clients"][0]["dropped"] == 0
    finally:
        stalled.c.lock_incoming_messages.release()


def _header(mtype: bytes, device: bytes, size: int, crc: int, version: int = 1) -> bytes:
    return struct.pack(">H12s20sIIQQ", version, mtype, device, 0, 0, size, crc)


def _bad_crc() -> bytes:
    raw = bytearray(pyigtl.StringMessage("hello", device_name="Status").pack())
    raw[-1] ^= 0xFF
    return bytes(raw)


@pytest.mark.parametrize(
    ("garbage", "reason"),
    [
        (
            b"GET / HTTP/1.1\r\nHost: x\r\n\r\n" + b"\0" * 40,
            "not printable ASCII|not an OpenIGTLink type|version",
        ),
        (_header(b"STRING", b"x", 2**62, 0), "exceeds the"),
        (_bad_crc(), "bad CRC"),
        (_header(b"FOO", b"x", 0, 0), "not an OpenIGTLink type"),
    ],
    # Named, not shown: some payloads carry a timestamp, and xdist's workers must collect the same ids.
    ids=["http", "too-long", "bad-crc", "unknown-type"],
)
def test_a_peer_sending_garbage_is_dropped_and_logged_others_keep_receiving(
    session: zenoh.Session,
    adapter: IgtlAdapter,
    clients: list[Client],
    caplog: pytest.LogCaptureFixture,
    garbage: bytes,
    reason: str,
) -> None:
    port = adapter.server.address[1]
    clients.append(Client(port))
    with caplog.at_level(logging.WARNING, logger="seedloc.service.openigtlink"):
        with socket.create_connection(("127.0.0.1", port), timeout=5) as bad:
            wait_clients(adapter, 2)
            bad.sendall(garbage)
            deadline = time.monotonic() + 10
            while adapter.stats()["dropped_clients"].get("bad-message", 0) == 0:
                assert time.monotonic() < deadline, adapter.stats()
                time.sleep(0.02)
        publish(session, "seed", seed_msg(7))
        assert wait_seed(clients[0], 7)["seq"] == 7
    assert any(r.levelno == logging.WARNING and re.search(reason, r.getMessage()) for r in caplog.records)
    assert adapter.server.alive


def test_a_valid_message_from_a_client_is_accepted_and_it_stays(
    session: zenoh.Session, adapter: IgtlAdapter, clients: list[Client]
) -> None:
    port = adapter.server.address[1]
    c = Client(port)
    clients.append(c)
    wait_clients(adapter, 1)
    c.c.send_message(pyigtl.StringMessage("hello", device_name="Query"), wait=True)
    deadline = time.monotonic() + 10
    while adapter.stats()["clients"][0]["received"] == 0:
        assert time.monotonic() < deadline
        time.sleep(0.02)
    publish(session, "seed", seed_msg(2))
    assert wait_seed(c, 2)["seq"] == 2
    assert adapter.stats()["dropped_clients"] == {}


def test_a_bad_zenoh_message_is_counted_not_sent(session: zenoh.Session, adapter: IgtlAdapter) -> None:
    publish(session, "seed", {"schema": "seedloc.seed/1"})
    deadline = time.monotonic() + 10
    while adapter.stats()["errors"] == 0:
        assert time.monotonic() < deadline
        time.sleep(0.02)
    assert "KeyError" in adapter.stats()["last_error"]


def test_an_address_in_use_raises_at_construction(session: zenoh.Session) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(OSError, match="in use"):
            IgtlAdapter(session, "seedloc/x", OpenIGTLinkSettings(f"127.0.0.1:{port}"))
    assert not [t for t in threading.enumerate() if t.name == "seedloc-openigtlink"]


def test_each_client_socket_has_keepalive_a_user_timeout_and_a_small_send_buffer(
    adapter: IgtlAdapter,
) -> None:
    # Half-open detection on an idle link rests on these; a stalled one on the send timeout tested above.
    server = adapter.server
    with socket.create_connection(server.address, timeout=5):
        wait_clients(adapter, 1)
        with server._lock:
            (c,) = server._clients.values()
            sock = c.sock
        assert sock.getsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE) == 1
        assert sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_KEEPIDLE) == 5
        assert sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_USER_TIMEOUT) == 500  # send_timeout_s 0.5
        assert sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) == 1
        assert sock.getsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF) <= 4 * 64 * 1024
