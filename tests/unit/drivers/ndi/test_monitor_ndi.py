"""`seedloc monitor` end to end against the NDI emulator, over TCP and a pty."""

from __future__ import annotations

import io
import json
import subprocess

import pytest

from seedloc.drivers.ndi.emulator import Emulator, EmulatorConfig
from seedloc.service.monitor import run_monitor
from testkit.processes import PY


def _monitor(url: str, transport: str) -> list[dict[str, object]]:
    if transport == "cli":
        # The console script in a child process, as a user runs it (the emulator stays in this one).
        proc = subprocess.run(
            [*PY, "monitor", url, "--seconds", "0.6"],
            capture_output=True,
            text=True,
            timeout=60,
            check=False,
        )
        assert proc.returncode == 0, proc.stderr
        text = proc.stdout
    else:
        out = io.StringIO()
        assert run_monitor(url, 0.6, out) == 0
        text = out.getvalue()
    return [json.loads(line) for line in text.splitlines()]


@pytest.mark.parametrize("transport", ["cli", "pty"])
def test_monitor_prints_poses_and_a_summary(transport: str) -> None:
    with Emulator(EmulatorConfig(rate_hz=30.0), pty=transport == "pty") as emu:
        if transport == "pty":
            url = emu.serial_url + "?reset_wait=0.05&tools=probe,reference"
        else:
            url = emu.tcp_url + "?tools=probe,reference"
        lines = _monitor(url, transport)
    poses, summary = lines[:-1], lines[-1]
    assert summary["kind"] == "summary"
    assert summary["faults"] == 0
    assert summary["samples"] == len(poses) >= 10
    assert {p["tool"] for p in poses} == {"probe", "reference"}
    for p in poses:
        assert p["kind"] == "pose"
        assert set(p) >= {"t_s", "q_wxyz", "p_mm", "valid", "quality", "frame"}
        if p["valid"]:
            assert len(p["p_mm"]) == 3  # type: ignore[arg-type]
            assert len(p["q_wxyz"]) == 4  # type: ignore[arg-type]
            assert p["quality"] == pytest.approx(0.12, abs=1e-6)
    probe_frames = [p["frame"] for p in poses if p["tool"] == "probe"]
    assert probe_frames == sorted(set(probe_frames))  # type: ignore[type-var]


def test_monitor_reports_a_fault_and_recovers() -> None:
    with Emulator(EmulatorConfig()) as emu:
        emu.faults.set(corrupt=1)
        out = io.StringIO()
        assert run_monitor(emu.tcp_url + "?timeout=0.3", 1.0, out) == 0
    lines = [json.loads(line) for line in out.getvalue().splitlines()]
    faults = [x for x in lines if x["kind"] == "fault"]
    assert [f["error"] for f in faults] == ["ProtocolError"]
    summary = lines[-1]
    assert summary["faults"] == 1
    assert summary["reconnects"] == 1
    assert summary["corrupt"] == 1
    after = lines.index(faults[0])
    assert any(x["kind"] == "pose" for x in lines[after:])  # tracking again after the reconnect
