"""NDI driver benchmark: CPU and per-frame overhead at 60 Hz, latency, and frame loss over a long run.

    .venv/bin/python -m benchmarks.ndi_driver [--seconds 60] [--transport tcp,pty] [--rate 60]

The emulator runs in a child process (`seedloc emulate ndi`), so the CPU figures are the driver's
alone: pyserial, framing, CRC, BX decoding, the frame clock and the PoseSample objects, plus the
polling (one BX per frame, and the repeats the phase lock costs). Two tools (probe + reference).

- CPU: process CPU time / wall time of this process while streaming (percent of one core).
- per frame: process CPU time / frames delivered (µs), and the pure codec part (parse_bx of a
  2-tool reply, timed in a loop) for comparison.
- latency: read() returning minus the instant the emulator made the frame available (its epoch on
  CLOCK_MONOTONIC + frame / rate), p50 / p95 / p99 / max in ms.
- loss: frames missing between the first and the last frame seen, per tool; duplicates must be 0.

Prints a markdown table. Figures depend on the machine and its load; they are not asserted anywhere.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
import timeit

import numpy as np

from seedloc.drivers.ndi import protocol as p
from seedloc.drivers.ndi.emulator import EmulatorConfig
from seedloc.drivers.ndi.tracker import NdiTracker
from seedloc.estimator.samples import PoseSample
from testkit.figures import percentiles_text
from testkit.streaming import read_until

EMULATOR_FRAME0 = EmulatorConfig().frame0  # wire frame number at the epoch


def _start_emulator(
    transport: str, rate: float, epoch_ns: int, pty_link: str
) -> tuple[subprocess.Popen[str], str]:
    cmd = [sys.executable, "-m", "seedloc.service.cli", "emulate", "ndi", "--rate", str(int(rate))]
    cmd += ["--epoch-ns", str(epoch_ns), "--tools", "2"]
    cmd += ["--listen", "127.0.0.1:0"] if transport == "tcp" else ["--pty", pty_link]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if transport == "tcp":
        url = line.split()[-1] + "?tools=probe,reference"
    else:
        url = f"ndi://{pty_link}?tools=probe,reference&reset_wait=0.1"
    return proc, url


def run(transport: str, seconds: float, rate: float) -> dict[str, str]:
    epoch_ns = time.monotonic_ns()
    with tempfile.TemporaryDirectory() as tmp:
        proc, url = _start_emulator(transport, rate, epoch_ns, os.path.join(tmp, "ndi-pty"))
        try:
            dev = NdiTracker(url + f"&frame=tracker&setup_timeout=6&timeout=0.5&rate={int(rate)}")
            dev.open()
            try:
                for _ in range(int(rate)):  # settle the frame clock for ~1 s
                    dev.read(0.1)
                frames: dict[str, list[int]] = {"probe": [], "reference": []}
                lat_ms: list[float] = []
                repeats0 = dev.stats.extra.get("repeat_polls", 0)
                cpu0, wall0 = time.process_time(), time.monotonic()
                for samples, returned in read_until(dev, wall0 + seconds):
                    for s in samples:
                        assert isinstance(s, PoseSample)
                        frames[s.tool].append(s.counter)
                        if s.tool == "probe":
                            j = (s.counter - EMULATOR_FRAME0) % p.UINT32
                            available = epoch_ns + round(j * 1e9 / rate)
                            lat_ms.append((returned - available) * 1e-6)
                cpu, wall = time.process_time() - cpu0, time.monotonic() - wall0
                repeats = dev.stats.extra.get("repeat_polls", 0) - repeats0
            finally:
                dev.close()
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.wait(10)
            if proc.stdout is not None:
                proc.stdout.close()
    n_frames = len(frames["probe"])
    lost = dup = 0
    for series in frames.values():
        steps = np.diff(np.asarray(series, dtype=np.int64)) % p.UINT32
        lost += int(np.sum(steps[steps > 1] - 1))
        dup += int(np.sum(steps == 0))
    expected = sum((s[-1] - s[0]) % p.UINT32 + 1 for s in frames.values() if s)
    return {
        "transport": transport,
        "rate": f"{rate:g} Hz",
        "seconds": f"{wall:.1f}",
        "frames (probe)": str(n_frames),
        "lost / expected": f"{lost} / {expected} ({100 * lost / max(expected, 1):.3f} %)",
        "duplicates": str(dup),
        "polls per frame": f"{1 + repeats / max(n_frames, 1):.2f}",
        "CPU (% of one core)": f"{100 * cpu / wall:.2f}",
        "CPU per frame (µs)": f"{1e6 * cpu / max(n_frames, 1):.0f}",
        "latency p50/p95/p99/max (ms)": percentiles_text(lat_ms),
    }


def codec_us() -> float:
    tools = tuple(
        p.ToolTransform(h, p.ToolState.VALID, (1.0, 0.0, 0.0, 0.0), (1.0, 2.0, -1500.0), 0.1, 0x31, 7)
        for h in (1, 2)
    )
    raw = p.build_bx(p.TrackingReply(tools, 0))
    n = 20000
    return 1e6 * timeit.timeit(lambda: p.parse_bx(raw), number=n) / n


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--transport", default="tcp,pty", help="comma list of tcp, pty")
    ap.add_argument("--rate", type=float, default=60.0, choices=(20.0, 30.0, 60.0))
    args = ap.parse_args(argv)
    rows = [run(t, args.seconds, args.rate) for t in args.transport.split(",") if t]
    keys = list(rows[0])
    print("| " + " | ".join(keys) + " |")
    print("|" + "---|" * len(keys))
    for r in rows:
        print("| " + " | ".join(r[k] for k in keys) + " |")
    print(f"\nparse_bx (2 tools, codec only): {codec_us():.1f} µs per reply")
    return 0


if __name__ == "__main__":
    sys.exit(main())
