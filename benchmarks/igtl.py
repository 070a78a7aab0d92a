"""OpenIGTLink benchmark (issue 14): estimate published → OpenIGTLink client, with and without a stalled client.

    .venv/bin/python -m benchmarks.igtl --seconds 20
    .venv/bin/python -m benchmarks.igtl --source --seconds 60

The daemon's side as it runs: a zenoh session with the IgtlAdapter subscribed to it, and seedloc's Bus
publishing `seed` at 45 Hz and `probe/tip` at 60 Hz on that session (a same-session publication reaches the
adapter on the publishing thread, as in the daemon). The client is a socket on loopback read by a thread
with seedloc's OpenIGTLink codec; latency runs from just before `Bus.publish` of an estimate to the
arrival of its `SeedStatus` message (CLOCK_MONOTONIC, one process). pyigtl's client is not the timer:
it polls its inbox every 10 ms. Two runs: one client, then the same client with a second one that
connected and never reads (its queue fills and drops its oldest; the send timeout is raised for this run
so it stays connected throughout). Targets: p50 ≤ 2 ms, p99 ≤ 5 ms; with the stalled client, the live
client's p99 within 10 % of the first run.

`--source`: the `igtl://` pose source reading 60 Hz TRANSFORMs from pyigtl's OpenIGTLinkServer (as PLUS
stands in) in a child process; frames lost (the sender numbers them in the translation) and the reader's
CPU (its thread's CPU time over the run, as % of one core). Targets: no frame lost, CPU ≤ 3 %.
"""

from __future__ import annotations

import argparse
import itertools
import json
import socket
import struct
import sys
import threading
import time
from typing import Any

import numpy as np

from seedloc.drivers.igtl.codec import MessageReader
from seedloc.service.bus import Bus, zenoh_config
from seedloc.service.config import OpenIGTLinkSettings, ZenohSettings
from seedloc.service.demo import free_port
from seedloc.service.openigtlink import IgtlAdapter
from testkit.messages import seed_message

NODE = "igtlbench"


# A converged, stop-ready estimate of a localisation: what the adapter turns into SeedStatus.
CONVERGED = {
    "mode": "localize",
    "weak_axis": [0.0, 0.0, 1.0],
    "state": "converged",
    "stop_ready": True,
    "n_pairs": 900,
    "n_used": 880,
    "n_rejected": 20,
    "residual_rms_mm": 0.45,
    "residual_ratio": 0.9,
    "gdop": 2.1,
    "coverage": 12,
    "time_offset_s": 0.0004,
}


def seed_payload(seq: int) -> dict[str, Any]:
    cov = [[0.004, 0.001, 0.0], [0.001, 0.003, 0.0005], [0.0, 0.0005, 0.009]]
    now = time.monotonic()
    return seed_message(
        NODE, seq, [60.0, -110.0, -1450.0], cov, 0.27, **CONVERGED, t_mono_s=now, read_mono_s=now
    )


def tip_payload(k: int) -> dict[str, Any]:
    return {
        "schema": "seedloc.tip/1",
        "node": NODE,
        "t_unix_s": time.time(),
        "frame": "tracker",
        "tip_mm": [60.0, -110.0 + 0.01 * k, -1420.0],
        "axis": [0.0, 0.0, -1.0],
        "frame_counter": k,
        "marker_q_wxyz": [1.0, 0.0, 0.0, 0.0],
        "marker_p_mm": [55.0, -102.0, -1570.0],
    }


class TimingClient:
    """Reads the stream and stamps the arrival of each SeedStatus by its seq."""

    def __init__(self, port: int) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port))
        self.sock.settimeout(0.2)
        self.arrivals: dict[int, int] = {}
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="igtl-bench-client")
        self.thread.start()

    def _run(self) -> None:
        reader = MessageReader()
        while not self._stop.is_set():
            try:
                data = self.sock.recv(1 << 16)
            except TimeoutError:
                continue
            if not data:
                return
            now = time.monotonic_ns()
            for m in reader.feed(data):
                if m.header.device == "SeedStatus":
                    (n,) = struct.unpack_from(">H", m.content, 2)
                    self.arrivals[json.loads(m.content[4 : 4 + n])["seq"]] = now

    def close(self) -> None:
        self._stop.set()
        self.thread.join(5)
        self.sock.close()


def run(seconds: float, stalled: bool) -> dict[str, Any]:
    bus = Bus(NODE, zenoh_config(ZenohSettings(listen=(f"tcp/127.0.0.1:{free_port()}",))))
    settings = OpenIGTLinkSettings("127.0.0.1:0", 256, 600.0 if stalled else 5.0)
    adapter = IgtlAdapter(bus.session, bus.prefix, settings)
    adapter.start()
    port = adapter.server.address[1]
    stall: socket.socket | None = None
    if stalled:
        stall = socket.socket()
        stall.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        stall.connect(("127.0.0.1", port))
    client = TimingClient(port)
    while len(adapter.stats()["clients"]) < (2 if stalled else 1):
        time.sleep(0.01)
    sent: dict[int, int] = {}
    t_end = time.monotonic() + seconds
    next_seed = next_tip = time.monotonic()
    seq = k = 0
    try:
        while time.monotonic() < t_end:
            now = time.monotonic()
            if now >= next_tip:
                k += 1
                bus.publish("probe/tip", tip_payload(k))
                next_tip += 1 / 60
            if now >= next_seed:
                seq += 1
                payload = seed_payload(seq)
                sent[seq] = time.monotonic_ns()
                bus.publish("seed", payload)
                next_seed += 1 / 45
            time.sleep(max(0.0, min(next_seed, next_tip) - time.monotonic()))
        time.sleep(0.3)
        stats = adapter.stats()
    finally:
        client.close()
        if stall is not None:
            stall.close()
        adapter.stop()
        bus.close()
    lat_ms = np.array([(client.arrivals[s] - t) * 1e-6 for s, t in sent.items() if s in client.arrivals])
    stalled_stats = [c for c in stats["clients"] if c["sent"] != max(x["sent"] for x in stats["clients"])]
    return {
        "stalled_client": stalled,
        "estimates": len(sent),
        "received": len(lat_ms),
        "p50_ms": float(np.percentile(lat_ms, 50)),
        "p99_ms": float(np.percentile(lat_ms, 99)),
        "max_ms": float(lat_ms.max()),
        "stalled_dropped": stalled_stats[0]["dropped"] if stalled and stalled_stats else None,
    }


_PLUS_CHILD = """
import signal, sys, time
import numpy as np, pyigtl
port, seconds = int(sys.argv[1]), float(sys.argv[2])
server = pyigtl.OpenIGTLinkServer(port=port, local_server=True, start_now=False)
signal.signal(signal.SIGTERM, signal.SIG_DFL)
import threading
threading.Thread(target=server.serve_forever, daemon=True).start()
while not server.is_connected():
    time.sleep(0.01)
t0 = time.monotonic()
k = 0
while time.monotonic() - t0 < seconds:
    m = np.eye(4)
    m[0, 3] = k
    server.send_message(pyigtl.TransformMessage(m, device_name="ProbeToReference"), wait=False)
    k += 1
    time.sleep(max(0.0, t0 + k / 60 - time.monotonic()))
time.sleep(0.5)
print(k, flush=True)
"""


def run_source(seconds: float) -> dict[str, Any]:
    import subprocess

    from seedloc.drivers.base import DeviceError, open_url
    from seedloc.estimator.samples import PoseSample

    port = free_port()
    child = subprocess.Popen(
        [sys.executable, "-c", _PLUS_CHILD, str(port), str(seconds)], stdout=subprocess.PIPE
    )
    dev = open_url(f"igtl://127.0.0.1:{port}?tool=ProbeToReference")
    deadline = time.monotonic() + 20
    while not dev.is_open:
        try:
            dev.open()
        except DeviceError:  # refused until the child listens
            if time.monotonic() > deadline:
                raise
            time.sleep(0.05)
    frames: list[int] = []
    missing = 0
    cpu0, t0 = time.thread_time(), time.monotonic()
    try:
        while child.poll() is None:
            for s in dev.read(0.1):
                assert isinstance(s, PoseSample)
                if s.valid:
                    frames.append(round(s.p_mm[0]))
                else:
                    missing += 1
    except DeviceError as exc:  # the child closing the link ends the run (it exits just after)
        try:
            child.wait(5)
        except subprocess.TimeoutExpired:
            raise exc from None
    cpu, wall = time.thread_time() - cpu0, time.monotonic() - t0
    dev.close()
    assert child.stdout is not None
    sent = int(child.stdout.read().strip() or 0)
    child.wait(10)
    got = sorted(set(frames))
    return {
        "sent": sent,
        "received": len(frames),
        "distinct": len(got),
        "lost": sent - len(got),
        "out_of_order": sum(1 for a, b in itertools.pairwise(frames) if b <= a),
        "missing_samples": missing,
        "cpu_percent": 100 * cpu / wall,
        "seconds": wall,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=20.0, help="per run (two runs)")
    ap.add_argument("--source", action="store_true", help="benchmark the igtl:// pose source instead")
    args = ap.parse_args(argv)
    if args.source:
        r = run_source(args.seconds)
        print(json.dumps(r))
        return 0 if r["lost"] == 0 and r["cpu_percent"] <= 3.0 else 1
    results = [run(args.seconds, stalled=False), run(args.seconds, stalled=True)]
    print("| run | estimates | received | p50 | p99 | max | stalled client's dropped messages |")
    print("|---|---|---|---|---|---|---|")
    for r in results:
        print(
            f"| {'one client + a stalled one' if r['stalled_client'] else 'one client'} | {r['estimates']} | "
            f"{r['received']} | {r['p50_ms']:.3f} ms | {r['p99_ms']:.3f} ms | {r['max_ms']:.3f} ms | "
            f"{r['stalled_dropped'] if r['stalled_dropped'] is not None else '-'} |"
        )
    a, b = results
    ratio = b["p99_ms"] / a["p99_ms"]
    print(f"\nlive client's p99 with a stalled client: {ratio:.2f} × without")
    print(json.dumps(results))
    ok = a["p50_ms"] <= 2 and a["p99_ms"] <= 5 and a["received"] == a["estimates"] == b["received"]
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
