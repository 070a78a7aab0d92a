"""Seed-probe driver benchmark: read-to-sample latency and CPU at 45 Hz, and recovery after an unplug.

    .venv/bin/python -m benchmarks.probe_driver [--seconds 20] [--trials 10]

Three paths:
- USB: `probe+emu://` — the real pyusb driver over the in-process emulated backend. The emulator runs in
  the reader's thread (inside bulk_read), so its own CPU is measured separately and subtracted.
- serial: `probe+serial://` over a pty, the emulator in a child process (`service.emulate.run_probe`), so the CPU
  figure is the driver's alone.
- recovery: `fault=unplug@T+D` on the emulated USB probe, the owner re-opening every `--poll-s` like the
  service does: time from unplug to DeviceDisconnected, and from replug to the first new sample.

Latency is `read()` returning minus the instant the emulator made the frame available (its due time on
CLOCK_MONOTONIC): pyusb, the backend call, framing, decoding and the sample objects. Prints a markdown
table. Figures depend on the machine's load; they are not asserted anywhere.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time

import numpy as np

from seedloc.drivers.base import DeviceDisconnected, DeviceError
from seedloc.drivers.probe.emulator import EmulatedUsbBackend, ProbeFirmware
from seedloc.drivers.probe.protocol import Frame, FrameReader, SP16Codec
from seedloc.drivers.probe.usb import ProbeDevice, UsbLink, from_url
from seedloc.drivers.scene import SceneClock, scenario
from testkit.figures import percentiles_text
from testkit.streaming import read_until


def _stream(dev: ProbeDevice, seconds: float, due_ns: object) -> tuple[list[float], float, float, int]:
    """Read for `seconds`; (latencies ms, CPU s, wall s, samples)."""
    lat_ms: list[float] = []
    n = 0
    cpu0, wall0 = time.process_time(), time.monotonic()
    for samples, returned in read_until(dev, wall0 + seconds):
        for s in samples:
            lat_ms.append((returned - due_ns(s.counter)) * 1e-6)  # type: ignore[operator]
        n += len(samples)
    return lat_ms, time.process_time() - cpu0, time.monotonic() - wall0, n


def emulator_cpu_per_frame(frames: int = 2000) -> float:
    """CPU seconds the emulated firmware spends producing one frame (to subtract from the USB run)."""
    scene = scenario("S1", 0)
    fw = ProbeFirmware(scene, SceneClock(0, scene.motion.duration_s), SP16Codec(), boot_ns=0)
    fw.start(0)
    t = time.process_time()
    now = 0
    for _ in range(frames):
        now = fw.next_due_ns()
        fw.take(now, 64)
    return (time.process_time() - t) / frames


def codec_cost_us(frames: int = 20000) -> float:
    codec = SP16Codec()
    data = b"".join(codec.encode(Frame(i % 65536, i * 22222, 20.0 + i % 300 / 10)) for i in range(frames))
    reader = FrameReader(codec)
    t = time.perf_counter()
    for i in range(0, len(data), 64):
        reader.feed(data[i : i + 64])
    return (time.perf_counter() - t) / frames * 1e6


def bench_usb(seconds: float) -> dict[str, str]:
    dev = from_url("probe+emu://?scene=S1")
    assert isinstance(dev.link, UsbLink)
    backend = dev.link.backend
    assert isinstance(backend, EmulatedUsbBackend)
    fw = backend.probe.firmware
    with dev:
        dev.read(0.5)  # warm-up: first transfer, imports
        lat, cpu, wall, n = _stream(dev, seconds, fw.due_ns)
    emu_cpu = emulator_cpu_per_frame() * n
    return {
        "path": "USB (pyusb + emulated backend)",
        "rate_hz": f"{n / wall:.1f}",
        "latency_ms": percentiles_text(lat),
        "cpu_pct": f"{100 * cpu / wall:.2f} total, {100 * (cpu - emu_cpu) / wall:.2f} driver",
        "samples": str(n),
    }


def bench_serial(seconds: float) -> dict[str, str]:
    epoch = time.monotonic_ns()
    code = (
        "import argparse; from seedloc.service.emulate import run_probe; "
        f"run_probe(argparse.Namespace(scene='S1', seed=0, epoch_ns={epoch}, codec='sp16', "
        f"seconds={seconds + 10}))"
    )
    child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout is not None
        url = child.stdout.readline().strip()
        scene = scenario("S1", 0)

        def due_ns(counter: int) -> int:
            return epoch + round(float(scene.distance_time(counter)) * 1e9)

        dev = from_url(url)
        with dev:
            dev.read(0.5)
            lat, cpu, wall, n = _stream(dev, seconds, due_ns)
    finally:
        child.send_signal(signal.SIGINT)
        child.wait(10)
    return {
        "path": "CDC-ACM (pty, emulator in a child process)",
        "rate_hz": f"{n / wall:.1f}",
        "latency_ms": percentiles_text(lat),
        "cpu_pct": f"{100 * cpu / wall:.2f} driver",
        "samples": str(n),
    }


def bench_recovery(trials: int, poll_s: float) -> dict[str, str]:
    detect_ms: list[float] = []
    recover_ms: list[float] = []
    rng = np.random.default_rng(0)
    at_s = 0.4
    for _ in range(trials):
        # A random down time, so the replug does not fall at the same phase of the re-open polling.
        down_s = round(0.3 + rng.uniform(0.0, 0.1), 4)
        dev = from_url(f"probe+emu://?fault=unplug@{at_s}%2B{down_s}")
        assert isinstance(dev.link, UsbLink)
        backend = dev.link.backend
        assert isinstance(backend, EmulatedUsbBackend)
        start = backend.start_ns
        try:
            dev.open()
            while True:
                try:
                    dev.read(0.1)
                except DeviceDisconnected:
                    detect_ms.append((time.monotonic_ns() - start - at_s * 1e9) * 1e-6)
                    break
            dev.close()
            while True:
                try:
                    dev.open()
                    break
                except DeviceError:
                    time.sleep(poll_s)
            while not dev.read(0.1):
                pass
            recover_ms.append((time.monotonic_ns() - start - (at_s + down_s) * 1e9) * 1e-6)
        finally:
            dev.close()
    return {
        "detect_ms": percentiles_text(detect_ms),
        "recover_ms": percentiles_text(recover_ms),
        "trials": str(trials),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--seconds", type=float, default=20.0, help="streaming time per path (default 20)")
    p.add_argument("--trials", type=int, default=10, help="unplug/replug trials (default 10)")
    p.add_argument("--poll-s", type=float, default=0.05, help="re-open interval while absent (default 0.05)")
    args = p.parse_args(argv)

    print(f"# probe driver benchmark ({os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f})\n")
    print(f"codec: sp16 framing + decode {codec_cost_us():.1f} µs/frame (64-byte chunks)\n")
    print(
        "| path | rate (Hz) | read-to-sample latency ms p50 / p95 / p99 / max | CPU % of one core | samples |"
    )
    print("|---|---|---|---|---|")
    for row in (bench_usb(args.seconds), bench_serial(args.seconds)):
        print(
            f"| {row['path']} | {row['rate_hz']} | {row['latency_ms']} | {row['cpu_pct']} | {row['samples']} |"
        )
    rec = bench_recovery(args.trials, args.poll_s)
    print(
        f"\nunplug recovery (re-open every {args.poll_s * 1000:.0f} ms, {rec['trials']} trials), ms p50 / p95 / p99 / max:"
    )
    print(f"- unplug -> DeviceDisconnected: {rec['detect_ms']}")
    print(f"- replug -> first new sample:   {rec['recover_ms']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
