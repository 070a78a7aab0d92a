"""Daemon benchmark (issue 7 §7): sample read → estimate published latency, CPU and RSS over a run.

    .venv/bin/python -m benchmarks.daemon --seconds 60                 # optical: NDI 60 Hz + probe 45 Hz
    .venv/bin/python -m benchmarks.daemon --seconds 60 --camera        # camera 1280×720 @ 30 fps + probe

The daemon runs as `seedloc run` in its own process against the emulators (the NDI emulator in another
process; the probe and the synthetic camera are in-process backends, so their emulation cost is counted
in the daemon's CPU — the figure is an upper bound for the daemon alone). Latency, two ways: inside the
daemon, from the instant the driver handed over the sample that completed an estimate to the publish call
(status.latency_ms); and at a zenoh subscriber on the same box, from that sample's own timestamp
(`read_mono_s`: the NDI frame clock, the probe's arrival stamp) to receipt, which adds the driver's
polling and the zenoh hop (CLOCK_MONOTONIC is shared by processes); and that subscriber p99 again from 10 s
into the measured window on, past the young filter's fresh starts.
CPU is utime+stime of the daemon process over the measured window, as % of one core; RSS at the end.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import zenoh

from seedloc.service.demo import free_port
from seedloc.service.watch import client_config
from testkit.config import TIP_IN_MARKER_MM, write_daemon_config
from testkit.procstat import cpu_s, rss_mb

PY = [sys.executable, "-m", "seedloc.service.cli"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--camera", action="store_true", help="camera configuration instead of the NDI tracker")
    args = ap.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="seedloc-bench-"))
    zport, ndi_port = free_port(), free_port()
    epoch = time.monotonic_ns() + 2_000_000_000
    scene = "S2" if args.camera else "S1"
    if args.camera:
        pose = {
            "camera": f"camera+synthetic://?scene={scene}&seed=0&epoch_ns={epoch}&width=1280&height=720&fps=30"
        }
        noise = "camera"
    else:
        pose = {"tracker": f"ndi+socket://127.0.0.1:{ndi_port}"}
        noise = "optical"
    cfg = write_daemon_config(
        work / "bench.toml",
        node="bench",
        zenoh={"listen": [f"tcp/127.0.0.1:{zport}"]},
        devices={**pose, "probe": f"probe+emu://?scene={scene}&seed=0&epoch_ns={epoch}"},
        estimator={"tip_mm": TIP_IN_MARKER_MM, "tracker_noise": noise},
        recording={"dir": work},
    )
    procs = []
    try:
        if not args.camera:
            procs.append(subprocess.Popen([*PY, "emulate", "ndi", "--listen", f"127.0.0.1:{ndi_port}", "--scene", scene,
                                           "--epoch-ns", str(epoch)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))  # fmt: skip
            time.sleep(1.0)
        with open(work / "daemon.log", "wb") as log:
            d = subprocess.Popen(
                [*PY, "run", "--config", str(cfg), "--state-dir", str(work)],
                stdout=subprocess.PIPE,
                stderr=log,
            )
        procs.append(d)
        assert d.stdout is not None
        d.stdout.readline()
        print(f"daemon pid {d.pid}", file=sys.stderr, flush=True)
        with zenoh.open(client_config([f"tcp/127.0.0.1:{zport}"])) as s:
            sub = s.declare_subscriber("seedloc/bench/seed", zenoh.handlers.FifoChannel(100_000))
            time.sleep(5.0)  # warm-up: connect, first anchors
            while sub.try_recv() is not None:
                pass
            c0, t0 = cpu_s(d.pid), time.monotonic()
            lat, steady = [], []
            while time.monotonic() - t0 < args.seconds:
                x = sub.recv()
                now = time.monotonic()
                lat.append(now - json.loads(x.payload.to_string())["read_mono_s"])
                if now - t0 > 10.0:  # past the first anchors' fresh starts (the first ~300 pairs)
                    steady.append(lat[-1])
            c1, t1 = cpu_s(d.pid), time.monotonic()
            st = json.loads(next(iter(s.get("seedloc/bench/cmd/status", timeout=5))).ok.payload.to_string())
            rss = rss_mb(d.pid)
    finally:
        for p in reversed(procs):
            p.send_signal(signal.SIGTERM)
        for p in procs:
            p.wait(15)
            if p.stdout is not None:
                p.stdout.close()
    lat_ms = np.asarray(lat) * 1e3
    # The pipeline alone: replay the session's recording (the same Pipeline, no devices, no zenoh).
    from seedloc.service.replay import replay_file

    rec = next((work / "recordings").glob("*.mcap"))
    r0 = time.perf_counter()
    replay_file(rec)
    print(f"pipeline alone (replay of {rec.name}, reading the file included): {time.perf_counter() - r0:.2f} s "
          f"for a session of about {args.seconds + 5:.0f} s", file=sys.stderr)  # fmt: skip
    print(f"| {'camera 1280×720 @ 30 fps' if args.camera else 'optical (NDI 60 Hz)'} + probe 45 Hz | {args.seconds:.0f} s | "
          f"{st['latency_ms']['p50']:.2f} / {st['latency_ms']['p99']:.2f} | {np.percentile(lat_ms, 50):.2f} / "
          f"{np.percentile(lat_ms, 99):.2f} | {np.percentile(np.asarray(steady) * 1e3, 99):.2f} | {len(lat) / (t1 - t0):.1f} | {100 * (c1 - c0) / (t1 - t0):.1f} % | {rss:.0f} MB | "
          f"{st['dropped_samples']} |")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
