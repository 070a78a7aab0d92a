"""Fidelity: NDI's public client library (ndicapi / ndicapy) accepts the emulator, over TCP and a pty,
and the poses it decodes are the scene's."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from seedloc.drivers.ndi.emulator import Emulator, EmulatorConfig
from seedloc.drivers.ndi.roms import make_rom
from seedloc.drivers.scene import scenario

pytest.importorskip("ndicapy")
CLIENT = Path(__file__).with_name("ndicapy_client.py")
FRAME0 = 1_000


def _run_client(mode: str, target: str, roms: list[Path]) -> list[dict[str, object]]:
    proc = subprocess.run(
        [sys.executable, str(CLIENT), mode, target, *map(str, roms)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert proc.returncode == 0, f"ndicapy client failed:\n{proc.stdout}\n{proc.stderr}"
    return [json.loads(line) for line in proc.stdout.splitlines() if line.strip()]


def _expected(tool: str, frame: int) -> tuple[np.ndarray, np.ndarray, bool]:
    base = scenario("S1", 0)
    scene = replace(base, tracker=replace(base.tracker, rate_hz=60.0))
    _, q, p, valid = scene.poses(np.array([frame - FRAME0]), tool)
    return q[0], p[0], bool(valid[0])


@pytest.fixture
def roms(tmp_path: Path) -> list[Path]:
    return _roms(tmp_path, ("probe", "reference"))


def _roms(tmp_path: Path, tools: tuple[str, ...]) -> list[Path]:
    paths = []
    for tool in tools:
        path = tmp_path / f"{tool}.rom"
        path.write_bytes(make_rom(tool))
        paths.append(path)
    return paths


@pytest.mark.parametrize("mode", ["tcp", "serial"])
def test_ndicapy_tracks_scene_poses(mode: str, roms: list[Path]) -> None:
    config = EmulatorConfig(rate_hz=60.0, frame0=FRAME0)
    with Emulator(config, tcp=("127.0.0.1", 0), pty=mode == "serial") as emu:
        if mode == "tcp":
            assert emu.tcp is not None
            target = "{}:{}".format(*emu.tcp.address)
        else:
            assert emu.pty is not None
            target = emu.pty.path
        out = _run_client(mode, target, roms)
        if mode == "serial":
            assert out[0] == {"step": "probe", "result": 0}  # NDI_OKAY
            assert emu.device.baud == 115200  # COMM switched both ends
            assert emu.pty is not None
            assert emu.pty.garbled == 0
        words = emu.device.commands
    steps = {o["step"]: o for o in out if "reply" in o}
    assert steps["INIT"]["reply"] == "OKAY"
    assert steps["TSTART"]["reply"] == "OKAY"
    assert "Freeze Tag:" in str(steps["VER"]["reply"])
    assert words.count("PVWR") == 32  # ndicapi always writes 16 zero-padded 64-byte chunks
    tracked = [o for o in out if o["step"] in ("BX", "TX")]
    assert len(tracked) == 12
    handles = sorted({int(str(o["handle"])) for o in tracked})
    tool_of = dict(zip(handles, ("probe", "reference"), strict=True))
    for o in tracked:
        transform = o["transform"]
        frame = int(str(o["frame"]))
        q, p, valid = _expected(tool_of[int(str(o["handle"]))], frame)
        if not valid:  # the scene drops ~0.5 % of frames as "marker not seen"
            assert transform == "MISSING", o
            continue
        assert isinstance(transform, list), o
        # BX carries float32; TX has 4 decimals for q and 2 for positions.
        q_tol, p_tol = (1e-6, 1e-3) if o["step"] == "BX" else (6e-5, 6e-3)
        assert np.allclose(transform[0:4], q, atol=q_tol), (o, q)
        assert np.allclose(transform[4:7], p, atol=p_tol), (o, p)
        assert transform[7] == pytest.approx(config.error_mm, abs=1e-4)


def test_three_tools_hit_ndicapys_bx_length_trap(tmp_path: Path) -> None:
    # Real BX lengths: 3 visible tools make a 129-byte body (length byte 0x81), which ndicapy cannot
    # return as a str; TX still works. The emulator reproduces it, so the driver is tested against it.
    config = EmulatorConfig(tools=3, rate_hz=60.0, frame0=FRAME0)
    with Emulator(config) as emu:
        assert emu.tcp is not None
        out = _run_client(
            "tcp", "{}:{}".format(*emu.tcp.address), _roms(tmp_path, ("probe", "reference", "tool3"))
        )
    bx = [o for o in out if o["step"] == "BX"]
    tx = [o for o in out if o["step"] == "TX"]
    assert any(o["decode_error"] for o in bx)
    assert not any(o["decode_error"] for o in tx)
    tool_of = {1: "probe", 2: "reference"}  # handles in loading order; tool3 is a static extra
    for o in bx:
        tool = tool_of.get(int(str(o["handle"])))
        if tool is None:
            continue
        _q, p, valid = _expected(tool, int(str(o["frame"])))
        if valid:  # ndicapi's C side decoded the reply even though ndicapy could not return it
            assert np.allclose(o["transform"][4:7], p, atol=1e-3)  # type: ignore[index]
