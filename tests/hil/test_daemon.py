"""The whole daemon as a subprocess against emulators over real transports, observed over zenoh.

NDI over TCP (the emulator in its own process, as a Vega on the network), the probe as an emulated USB
device (pyusb backend inside the daemon), zenoh on loopback with scouting off.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from seedloc.drivers.scene import scenario
from seedloc.service.recording import read_recording
from seedloc.service.replay import replay_file
from seedloc.service.watch import client_config
from testkit.config import write_daemon_config
from tests.hil.support import (
    PY,
    SCENE,
    Emulator,
    free_port,
    get,
    start_daemon,
    stop,
    wait_for,
    write_config,
)

pytestmark = pytest.mark.slow  # daemons in real time


@pytest.fixture(scope="module")
def system(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    folder = tmp_path_factory.mktemp("daemon")
    ndi_port, zport = free_port(), free_port()
    epoch_ns = time.monotonic_ns() + 1_000_000_000
    emu = Emulator(ndi_port, epoch_ns, folder / "ndi.log")
    emu.start()
    cfg = write_config(folder, "hil", {"listen": [f"tcp/127.0.0.1:{zport}"]}, ndi_port, epoch_ns)
    daemon = start_daemon(cfg, folder, "daemon")
    session = zenoh.open(client_config([f"tcp/127.0.0.1:{zport}"]))
    try:
        yield {
            "session": session,
            "daemon": daemon,
            "emu": emu,
            "folder": folder,
            "prefix": "seedloc/hil",
            "endpoint": f"tcp/127.0.0.1:{zport}",
        }
    finally:
        session.close()
        stop(daemon)
        emu.kill()


def test_estimate_converges_to_the_truth(system: dict[str, Any]) -> None:
    s, prefix = system["session"], system["prefix"]
    sub = s.declare_subscriber(f"{prefix}/seed", zenoh.handlers.RingChannel(4))
    truth = scenario(SCENE, 0).seed_mm

    def converged() -> dict[str, Any] | None:
        msg = None
        while (x := sub.try_recv()) is not None:
            msg = json.loads(x.payload.to_string())
        if msg is not None and msg["n_used"] > 600 and msg["stop_ready"]:
            return msg
        return None

    msg = wait_for(converged, 60.0, "a stop-ready estimate")
    sub.undeclare()
    assert msg["schema"] == "seedloc.seed/1"
    for key in (
        "node",
        "seq",
        "t_unix_s",
        "frame",
        "position_mm",
        "covariance_mm2",
        "r95_mm",
        "weak_axis",
        "state",
        "stop_ready",
        "n_used",
        "n_rejected",
        "residual_rms_mm",
        "gdop",
        "coverage",
        "time_offset_s",
    ):
        assert key in msg
    err = float(np.linalg.norm(np.asarray(msg["position_mm"]) - truth))
    assert err < 0.5, f"error {err:.3f} mm"
    assert msg["r95_mm"] < 1.0
    assert abs(msg["t_unix_s"] - time.time()) < 5.0
    # A late joiner gets the latest estimate from the queryable on the same key, and cmd/estimate agrees.
    late, _ = get(s, f"{prefix}/seed")
    assert late is not None and late["schema"] == "seedloc.seed/1"
    est, _ = get(s, f"{prefix}/cmd/estimate")
    assert est is not None and est["seq"] >= late["seq"]


def test_the_readme_client_receives_estimates(system: dict[str, Any]) -> None:
    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    start = readme.index("```python\n") + len("```python\n")
    code = readme[start : readme.index("```", start)]
    assert len(code.strip().splitlines()) <= 11
    code = code.replace("tcp/127.0.0.1:7447", system["endpoint"])
    # The client runs until interrupted: read what it prints until its first estimate line, then stop it.
    proc = subprocess.Popen(
        [sys.executable, "-u", "-c", code], stdout=subprocess.PIPE, stderr=subprocess.STDOUT
    )
    assert proc.stdout is not None
    fd = proc.stdout.fileno()
    os.set_blocking(fd, False)
    out = b""

    def estimate_lines() -> list[str]:
        nonlocal out
        with contextlib.suppress(BlockingIOError):
            out += os.read(fd, 1 << 16)
        whole = out[: out.rfind(b"\n") + 1].decode()  # a line still being written is not looked at
        return [line for line in whole.splitlines() if line.startswith("hil ")]

    try:
        wait_for(
            lambda: estimate_lines() or proc.poll() is not None, 20.0, "the README client's first estimate"
        )
        lines = estimate_lines()
    finally:
        stop(proc)
    assert lines, out
    assert "r95" in lines[-1]


def test_commands_and_bad_commands(system: dict[str, Any]) -> None:
    s, prefix = system["session"], system["prefix"]
    st, _ = get(s, f"{prefix}/cmd/status")
    assert st is not None and st["state"] == "localizing"
    assert set(st["devices"]) == {"tracker", "probe"}
    for verb, payload, needle in [
        ("frobnicate", {}, "unknown command"),
        ("start", {"mode": "dance"}, "mode must be one of"),
        ("start", "{not json", "not JSON"),
        ("start", "[1, 2]", "JSON object"),
        ("start", {"mode": "localize", "speed": 3}, "unknown option"),
        ("stop", {"now": True}, "unknown option"),
        ("start", {"mode": "localize", "pad": "x" * 5000}, "limit"),
        ("calibrate-tip", {}, "needs state tip-calibration"),
    ]:
        reply, err = get(s, f"{prefix}/cmd/{verb}", payload)
        assert reply is None and err is not None and needle in err, (verb, payload, err)
    after, _ = get(s, f"{prefix}/status")
    assert after is not None and after["state"] == "localizing"  # nothing changed
    r, _ = get(s, f"{prefix}/cmd/start", {"mode": "tracking"})
    assert r == {"ok": True, "state": "tracking"}
    r, _ = get(s, f"{prefix}/cmd/reset")
    assert r is not None and r["state"] == "tracking"
    r, _ = get(s, f"{prefix}/cmd/start", "", timeout=5)  # no mode
    r, err = get(s, f"{prefix}/cmd/start?mode=localize")
    assert err is None and r is not None and r["state"] == "localizing"
    assert wait_for(lambda: get(s, f"{prefix}/cmd/estimate")[0], 20.0, "a new estimate after start")


def test_a_killed_device_shows_on_health_and_comes_back(system: dict[str, Any]) -> None:
    s, prefix, emu = system["session"], system["prefix"], system["emu"]
    sub = s.declare_subscriber(f"{prefix}/health/tracker", zenoh.handlers.RingChannel(8))

    def latest() -> dict[str, Any] | None:
        msg = None
        while (x := sub.try_recv()) is not None:
            msg = json.loads(x.payload.to_string())
        return msg

    wait_for(lambda: (h := latest()) is not None and h["connected"], 10.0, "tracker connected")
    emu.kill()
    down = wait_for(
        lambda: (h := latest()) is not None and not h["connected"] and h, 15.0, "tracker reported down"
    )
    assert down["errors"] >= 1 and down["last_error"]
    st, _ = get(s, f"{prefix}/status")
    assert st is not None and st["devices"]["tracker"]["connected"] is False
    emu.start()
    up = wait_for(
        lambda: (h := latest()) is not None and h["connected"] and h["rate_hz"] > 30 and h,
        20.0,
        "tracker back",
    )
    assert up["reconnects"] >= 1
    sub.undeclare()
    assert system["daemon"].poll() is None  # the daemon never died


def test_sigterm_finalises_the_recording_and_replay_reproduces_it(system: dict[str, Any]) -> None:
    daemon = system["daemon"]
    recording = Path(daemon.ready["recording"])
    assert stop(daemon) == 0
    messages, report = read_recording(recording)
    assert report.complete, report.detail
    kinds = {m.channel for m in messages}
    assert {"config", "pose", "distance", "estimate", "command", "event"} <= kinds
    res = replay_file(recording)
    assert res["estimates_recorded"] > 100
    assert res["reproduced"], res  # its anchors were solved on the daemon's worker thread, these in place
    assert res["position_difference"]["max_mm"] == 0.0


def test_bad_config_exits_78_naming_the_field(tmp_path: Path) -> None:
    cfg = write_daemon_config(tmp_path / "bad.toml", estimator={"sigma_d_mm": "half a mm"})
    p = subprocess.run(
        [*PY, "run", "--config", str(cfg)], check=False, capture_output=True, text=True, timeout=60
    )
    assert p.returncode == 78
    assert "estimator.sigma_d_mm must be a float" in p.stderr
    assert "Traceback" not in p.stderr


def test_bad_zenoh_config_file_exits_78_naming_it(tmp_path: Path) -> None:
    cfg = write_daemon_config(tmp_path / "ok.toml", zenoh={"listen": ["tcp/127.0.0.1:0"]})
    bad = tmp_path / "zenoh.json5"
    bad.write_text('{ mode: "peer", bogus_key: 3 }')
    for zfile, says in ((bad, "bogus_key"), (tmp_path / "missing.json5", "No such file")):
        p = subprocess.run(
            [*PY, "run", "--config", str(cfg), "--zenoh-config", str(zfile)],
            check=False,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert p.returncode == 78, p.stderr
        assert f"zenoh config {zfile}" in p.stderr and says in p.stderr
        assert "Traceback" not in p.stderr


def test_router_topology_and_two_nodes(tmp_path: Path) -> None:
    """Two daemons (nodes a, b) in client mode on a router (a Python session in router mode stands in for
    zenohd); a client on the router's endpoint sees both estimates on their own keys."""
    from seedloc.service.bus import zenoh_config
    from seedloc.service.config import ZenohSettings

    rport = free_port()
    epoch_ns = time.monotonic_ns() + 1_000_000_000
    router = zenoh.open(zenoh_config(ZenohSettings(mode="router", listen=(f"tcp/127.0.0.1:{rport}",))))
    emus = {node: Emulator(free_port(), epoch_ns, tmp_path / f"ndi-{node}.log") for node in ("a", "b")}
    procs = []
    try:
        for node, emu in emus.items():  # one tracker per cart
            emu.start()
            zenoh_table = {"mode": "client", "listen": [], "connect": [f"tcp/127.0.0.1:{rport}"]}
            cfg = write_config(tmp_path, node, zenoh_table, emu.port, epoch_ns)
            procs.append(start_daemon(cfg, tmp_path, node))
        with zenoh.open(client_config([f"tcp/127.0.0.1:{rport}"], "client")) as client:
            sub = client.declare_subscriber("seedloc/*/seed", zenoh.handlers.FifoChannel(4096))
            seen: dict[str, dict[str, Any]] = {}

            def both() -> bool:
                while (x := sub.try_recv()) is not None:
                    msg = json.loads(x.payload.to_string())
                    assert str(x.key_expr) == f"seedloc/{msg['node']}/seed"
                    seen[msg["node"]] = msg
                return set(seen) == {"a", "b"}

            wait_for(both, 40.0, "estimates from both nodes through the router")
            alive = [
                str(r.ok.key_expr)
                for r in client.liveliness().get("seedloc/*/alive", timeout=3)
                if r.ok is not None
            ]
            assert sorted(alive) == ["seedloc/a/alive", "seedloc/b/alive"]
            sub.undeclare()
    finally:
        codes = [stop(p) for p in procs]
        for emu in emus.values():
            emu.kill()
        router.close()
    assert codes == [0, 0], [(tmp_path / f"{n}.log").read_text()[-1500:] for n in ("a", "b")]
