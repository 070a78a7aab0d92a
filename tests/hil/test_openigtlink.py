"""The daemon's navigation clients end to end: emulated NDI tracker and probe, pyigtl's client as 3D
Slicer on the OpenIGTLink server, and the recording's Foxglove channels against Foxglove's schemas."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyigtl
import pytest
import zenoh

from seedloc.drivers.scene import scenario
from seedloc.service.recording import read_recording
from seedloc.service.watch import client_config
from testkit.config import TIP_IN_MARKER_MM
from tests.hil.support import SCENE, Emulator, free_port, get, start_daemon, stop, wait_for, write_config

pytestmark = pytest.mark.slow  # daemons in real time

TIP_MM = np.array(TIP_IN_MARKER_MM)  # write_config's tip


@pytest.fixture(scope="module")
def system(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    folder = tmp_path_factory.mktemp("igtl")
    ndi_port, zport, igtl_port, fox_port = free_port(), free_port(), free_port(), free_port()
    epoch_ns = time.monotonic_ns() + 1_000_000_000
    emu = Emulator(ndi_port, epoch_ns, folder / "ndi.log")
    emu.start()
    cfg = write_config(folder, "igtl", {"listen": [f"tcp/127.0.0.1:{zport}"]}, ndi_port, epoch_ns)
    text = cfg.read_text().replace(f':{ndi_port}"', f':{ndi_port}?tools=probe,pointer"')
    pointer_tip = list(scenario(SCENE, 0).pointer_tip_in_marker_mm)
    cfg.write_text(
        text + f'[openigtlink]\nlisten = "127.0.0.1:{igtl_port}"\n'
        f'[navigation]\ntools = ["pointer"]\n[navigation.pointer]\ntip_mm = {pointer_tip}\n'
        f'[foxglove]\nlisten = "127.0.0.1:{fox_port}"\n'
    )
    daemon = start_daemon(cfg, folder, "daemon")
    client = pyigtl.OpenIGTLinkClient("127.0.0.1", igtl_port)
    session = zenoh.open(client_config([f"tcp/127.0.0.1:{zport}"]))
    try:
        yield {
            "client": client,
            "session": session,
            "recording": Path(daemon.ready["recording"]),  # type: ignore[attr-defined]
            "foxglove_port": fox_port,
        }
    finally:
        client.stop()
        client._client_thread.join(5)
        session.close()
        stop(daemon)
        emu.kill()


def test_slicer_sees_the_probe_and_its_tip_consistently(system: dict[str, Any]) -> None:
    c = system["client"]
    probe = wait_for(lambda: c.wait_for_message("ProbeToTracker", timeout=0.5), 30.0, "ProbeToTracker")
    tip = wait_for(lambda: c.wait_for_message("ProbeTipToTracker", timeout=0.5), 10.0, "ProbeTipToTracker")
    assert abs(probe.timestamp - time.time()) < 5.0
    r = probe.matrix[:3, :3]
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-5)
    # The tip is the marker pose applied to the calibrated tip; the two messages may be a frame apart.
    np.testing.assert_allclose(tip.matrix[:3, 3], r @ TIP_MM + probe.matrix[:3, 3], atol=5.0)


def test_slicer_sees_the_seed_its_ellipsoid_and_status(system: dict[str, Any]) -> None:
    c = system["client"]
    truth = scenario(SCENE, 0).seed_mm

    def converged() -> dict[str, Any] | None:
        m = c.wait_for_message("SeedStatus", timeout=0.5)
        seed = None if m is None else json.loads(m.string)
        # r95 below 0.3 mm rather than stop-ready: on a loaded box the NDI frames arrive late and the
        # residual test behind "converged" can hold off for minutes; the geometry below is what matters.
        # Not below 1 mm: an honest estimate with r95 0.9 mm is 0.5 mm off about one time in two; at
        # 0.3 mm the 0.5 mm check below fails only for an estimate that is off by more than it says.
        return seed if seed is not None and seed["r95_mm"] < 0.3 and seed["n_used"] > 300 else None

    seed = wait_for(converged, 90.0, "a SeedStatus with r95 below 0.3 mm")
    assert seed["schema"] == "seedloc.seed/1"
    assert np.linalg.norm(np.asarray(seed["position_mm"]) - truth) < 0.5
    st = wait_for(lambda: c.wait_for_message("SeedToTracker", timeout=0.5), 10.0, "SeedToTracker")
    cov = wait_for(lambda: c.wait_for_message("SeedCovToTracker", timeout=0.5), 10.0, "SeedCovToTracker")
    point = wait_for(lambda: c.wait_for_message("Seed", timeout=0.5), 10.0, "Seed")
    assert np.linalg.norm(st.matrix[:3, 3] - truth) < 0.5
    a = cov.matrix[:3, :3]
    assert np.linalg.det(a) > 0 and 0 < np.linalg.norm(a, axis=0).max() < 1.0  # r95 below 1 mm by now
    assert 0 < point.diameters[0] < 2.0
    status, _ = get(system["session"], "seedloc/igtl/status")
    assert status is not None
    assert len(status["openigtlink"]["clients"]) == 1 and status["openigtlink"]["errors"] == 0


def test_the_recording_carries_foxglove_channels_foxglove_accepts(system: dict[str, Any]) -> None:
    from jsonschema import Draft202012Validator

    data = Path(__file__).resolve().parents[1] / "data" / "foxglove"
    theirs = {
        topic: Draft202012Validator(json.loads((data / f"{name}.json").read_text()))
        for topic, name in (("/foxglove/tf", "FrameTransforms"), ("/foxglove/scene", "SceneUpdate"))
    }

    def foxglove_messages() -> list[Any] | None:
        messages, _ = read_recording(system["recording"])  # flushed every second while the daemon runs
        fox = [m for m in messages if m.channel in theirs]
        ids = {e["id"] for m in fox if m.channel == "/foxglove/scene" for e in m.payload["entities"]}
        return fox if {"seed", "probe", "tip-path", "tool-pointer"} <= ids else None

    fox = wait_for(foxglove_messages, 30.0, "tf and the seed, probe and tip-path entities in the recording")
    for m in fox:
        theirs[m.channel].validate(m.payload)


def test_slicer_sees_the_navigated_pointer_and_its_distance_to_the_seed(system: dict[str, Any]) -> None:
    c = system["client"]
    scene = scenario(SCENE, 0)

    def with_distance() -> dict[str, Any] | None:
        m = c.wait_for_message("PointerToSeed", timeout=0.5)
        tool = None if m is None else json.loads(m.string)
        return tool if tool is not None and tool["distance_mm"] is not None else None

    tool = wait_for(with_distance, 60.0, "a PointerToSeed with a distance")
    assert tool["schema"] == "seedloc.tool/1" and tool["tool"] == "pointer"
    # The scene keeps the pointer 12–90 mm from the seed, 5–11° off its line.
    assert 11.0 < tool["distance_mm"] < 91.0 and tool["distance_sd_mm"] > 0
    tip = wait_for(
        lambda: c.wait_for_message("PointerTipToTracker", timeout=0.5), 10.0, "PointerTipToTracker"
    )
    assert 11.0 < np.linalg.norm(tip.matrix[:3, 3] - scene.seed_mm) < 91.0


def test_foxglove_live_shows_the_navigated_pointer(system: dict[str, Any]) -> None:
    import struct

    from websockets.sync.client import connect

    with connect(
        f"ws://127.0.0.1:{system['foxglove_port']}", subprotocols=["foxglove.sdk.v1"], open_timeout=10
    ) as ws:
        channels: dict[str, Any] = {}
        while "/foxglove/scene" not in channels:
            msg = json.loads(ws.recv(timeout=10))
            if msg["op"] == "advertise":
                channels.update({c["topic"]: c for c in msg["channels"]})
        ws.send(
            json.dumps(
                {
                    "op": "subscribe",
                    "subscriptions": [{"id": 1, "channelId": channels["/foxglove/scene"]["id"]}],
                }
            )
        )

        def pointer_entity() -> dict[str, Any] | None:
            frame = ws.recv(timeout=5)
            if not isinstance(frame, bytes):
                return None
            (sid,) = struct.unpack_from("<I", frame, 1)
            ents = [e for e in json.loads(frame[13:])["entities"] if e["id"] == "tool-pointer" and e["texts"]]
            return ents[0] if sid == 1 and ents else None

        entity = wait_for(pointer_entity, 30.0, "the pointer with its distance on the live /foxglove/scene")
    assert entity["texts"][0]["text"].startswith("pointer ") and entity["lines"]
