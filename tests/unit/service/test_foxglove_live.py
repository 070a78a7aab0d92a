"""The live Foxglove WebSocket server, read by an independent WebSocket client (the `websockets` library)
speaking Foxglove's protocol as the Foxglove app does: advertise, subscribe, binary message data."""

from __future__ import annotations

import json
import socket
import struct
import time
from collections.abc import Iterator
from typing import Any

import pytest
import zenoh
from websockets.sync.client import connect

from seedloc.service.bus import zenoh_config
from seedloc.service.config import ConfigError, ZenohSettings, parse_config
from seedloc.service.foxglove_live import FoxgloveLive
from tests.unit.service.test_foxglove import THEIRS
from tests.unit.service.test_openigtlink import NODE, free_port, publish, seed_msg, tip_msg


@pytest.fixture
def live() -> Iterator[tuple[zenoh.Session, FoxgloveLive]]:
    session = zenoh.open(zenoh_config(ZenohSettings(listen=(f"tcp/127.0.0.1:{free_port()}",))))
    fox = FoxgloveLive(session, f"seedloc/{NODE}", "127.0.0.1:0")
    fox.start()
    try:
        yield session, fox
    finally:
        fox.stop()
        session.close()


def test_foxglove_sees_the_scene_and_the_estimate_live(live: tuple[zenoh.Session, FoxgloveLive]) -> None:
    session, fox = live
    port = int(fox.address.rsplit(":", 1)[1])
    with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], open_timeout=10) as ws:
        channels: dict[str, Any] = {}
        while len(channels) < 3:
            msg = json.loads(ws.recv(timeout=10))
            if msg["op"] == "advertise":
                channels.update({c["topic"]: c for c in msg["channels"]})
        assert channels["/foxglove/scene"]["schemaName"] == "foxglove.SceneUpdate"
        assert channels["/foxglove/tf"]["schemaEncoding"] == "jsonschema"
        topics = {1: "/foxglove/tf", 2: "/foxglove/scene", 3: "/seedloc/estimate"}
        ws.send(
            json.dumps(
                {
                    "op": "subscribe",
                    "subscriptions": [
                        {"id": sid, "channelId": channels[t]["id"]} for sid, t in topics.items()
                    ],
                }
            )
        )
        got: dict[str, list[dict[str, Any]]] = {t: [] for t in topics.values()}
        deadline = time.monotonic() + 20
        k = 0
        while not all(got.values()):
            assert time.monotonic() < deadline, {t: len(v) for t, v in got.items()}
            k += 1
            publish(session, "probe/tip", tip_msg(k))
            publish(session, "seed", seed_msg(k))
            try:
                frame = ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            while isinstance(frame, bytes):
                assert frame[0] == 1  # message data: subscription id, log time, payload
                sid, _log_ns = struct.unpack_from("<IQ", frame, 1)
                got[topics[sid]].append(json.loads(frame[13:]))
                try:
                    frame = ws.recv(timeout=0.05)
                except TimeoutError:
                    break
    for m in got["/foxglove/tf"]:
        THEIRS["foxglove/tf"].validate(m)
    for m in got["/foxglove/scene"]:
        THEIRS["foxglove/scene"].validate(m)
    assert got["/seedloc/estimate"][0]["schema"] == "seedloc.seed/1"
    assert fox.stats()["errors"] == 0


def test_port_8765_is_refused_it_is_the_vegas() -> None:
    with pytest.raises(ConfigError, match="Vega"):
        parse_config({"foxglove": {"listen": "127.0.0.1:8765"}})
    assert parse_config({}).foxglove.listen == ""


def test_an_address_in_use_raises_at_construction() -> None:
    session = zenoh.open(zenoh_config(ZenohSettings(listen=(f"tcp/127.0.0.1:{free_port()}",))))
    try:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            s.listen()
            with pytest.raises(OSError, match="Foxglove WebSocket server"):
                FoxgloveLive(session, "seedloc/x", f"127.0.0.1:{s.getsockname()[1]}")
    finally:
        session.close()
