"""`seedloc monitor probe+emu://…` end to end: JSON lines, a fault recovered, the probe's counters."""

from __future__ import annotations

import io
import json
import subprocess

from seedloc.service.monitor import run_monitor
from testkit.processes import PY


def test_monitor_prints_distances_faults_and_a_summary() -> None:
    out = io.StringIO()
    url = "probe+emu://?scene=S1&seed=0&fault=unplug@0.6%2B0.3,corrupt@1.6"
    assert run_monitor(url, seconds=2.5, out=out) == 0
    lines = [json.loads(line) for line in out.getvalue().splitlines()]
    distances = [x for x in lines if x["kind"] == "distance"]
    faults = [x for x in lines if x["kind"] == "fault"]
    summary = lines[-1]
    assert summary["kind"] == "summary"
    assert len(distances) > 60
    assert all(x["d_mm"] is None or 0 <= x["d_mm"] < 60 for x in distances)
    seqs = [x["seq"] for x in distances]
    assert seqs == sorted(seqs)
    assert faults[0]["error"] == "DeviceDisconnected"
    assert summary["samples"] == len(distances)
    assert summary["reconnects"] >= 1
    assert summary["reenumerations"] == 1
    assert summary["corrupt"] == 1
    assert summary["no_reading"] == sum(x["d_mm"] is None for x in distances)
    assert summary["lost"] >= 10  # readings missed while unplugged
    assert 25 < summary["rate_hz"] < 50


def _seedloc(*args: str) -> subprocess.CompletedProcess[str]:
    # The console script itself, in a child process: the real end-to-end path.
    return subprocess.run(
        [*PY, *args],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )


def test_cli_monitor() -> None:
    proc = _seedloc("monitor", "probe+emu://?scene=S3", "--seconds", "0.6")
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    summary = json.loads(lines[-1])
    assert summary["kind"] == "summary"
    assert summary["samples"] >= 15
    assert summary["faults"] == 0
    first = json.loads(lines[0])
    assert first["kind"] == "distance"
    assert set(first) >= {"t_s", "d_mm", "seq"}


def test_cli_monitor_permission_error() -> None:
    # The monitor keeps retrying a device fault; the message says how to fix it.
    proc = _seedloc("monitor", "probe+emu://?fault=eacces", "--seconds", "0.3")
    assert proc.returncode == 1
    fault = json.loads(proc.stdout.splitlines()[0])
    assert fault["error"] == "DevicePermissionError"
    assert "60-seedloc-probe.rules" in fault["message"]
    assert "plugdev" in fault["message"]
