"""The daemon's fast path alone: CPU per sample on the pipeline thread, without devices or real time.

    .venv/bin/python -m benchmarks.fastpath --seconds 60             # scene S1: NDI 60 Hz + probe 45 Hz
    .venv/bin/python -m benchmarks.fastpath --seconds 60 --profile   # ... and where the time goes
    .venv/bin/python -m benchmarks.fastpath --seconds 60 --paced     # ... through the pipeline thread
    .venv/bin/python -m benchmarks.fastpath --seconds 60 --worker    # ... anchors on the worker thread

What the pipeline thread of `seedloc run` does per sample (Daemon._handle_sample: the counter check, the
recording of the sample, the live filter, the publishes on zenoh, the seed's recording and Foxglove's 3-D
view), run on samples of scene S1 (drivers/scene.py, 60-Hz probe poses, 45-Hz distances) fed one after
another as fast as they go, by the real Daemon with its real zenoh session (loopback, a viewer
subscribed from a process of its own) and its real MCAP recorder. Neither device threads nor the pipeline
thread are started: this thread plays the pipeline thread, and its CPU time (time.thread_time) is the
fast path's cost. The live filter's anchors, which the daemon solves on its worker thread, are solved
here in place and adopted at the next anchor point (where the daemon adopts them when its worker keeps
up, as on a quiet box in real time), and their CPU is counted apart: so the run is the same each time, and no anchor competes with the fast path for the interpreter.

So the figure is the fast path's, free of the drivers, the emulators, GIL hand-offs and the box's other
load: what a change to the per-sample code saves shows here, where the daemon benchmark
(benchmarks/daemon.py) spreads by ±2 % of a core between runs. As a share of a core it is the cost per
sample times the 105 samples a second of the real rates.

`--worker` leaves the anchors on the daemon's worker thread, as `seedloc run` has them, and feeds the
samples as fast as they go: each sample's wall time beside each anchor solve's shows that no sample waits
for an anchor (one still being solved is adopted at a later anchor point).

`--paced` puts the same samples on the daemon's queue at their real pace instead, for its own pipeline
thread to handle (the run then takes --seconds): the fast path with its thread's wake-ups, as in the daemon.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import pstats
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Executor, Future
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.daemon import machine
from seedloc.drivers.scene import scenario
from seedloc.estimator.samples import DistanceSample, PoseSample
from seedloc.service.config import load_config
from seedloc.service.daemon import Daemon
from seedloc.service.demo import free_port
from testkit.config import TIP_IN_MARKER_MM, write_daemon_config
from testkit.procstat import thread_cpu_s

SCENE, SCENE_SEED = "S1", 0


class _InlineTimed(Executor):
    """Runs each task at once, in the caller's thread, and adds its thread CPU time to `cpu_s`."""

    def __init__(self) -> None:
        self.cpu_s = 0.0

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future[Any]:
        f: Future[Any] = Future()
        t0 = time.thread_time()
        f.set_result(fn(*args, **kwargs))
        self.cpu_s += time.thread_time() - t0
        return f


class _TimedOn(Executor):
    """Runs each task on `inner` (the daemon's worker thread) and notes how long each took (wall, s)."""

    def __init__(self, inner: Executor) -> None:
        self.inner = inner
        self.wall_s: list[float] = []

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future[Any]:
        def timed() -> Any:
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.wall_s.append(time.perf_counter() - t0)

        return self.inner.submit(timed)


def samples(seconds: float) -> list[tuple[str, PoseSample | DistanceSample]]:
    """Scene S1's probe poses and distances over `seconds`, in time order, as the drivers hand them over."""
    scene = scenario(SCENE, SCENE_SEED)
    t0_ns = time.monotonic_ns()
    n_pose = min(scene.n_poses(), int(seconds * scene.tracker.rate_hz))
    n_dist = min(scene.n_distances(), int(seconds * scene.distance.rate_hz))
    out: list[tuple[int, str, PoseSample | DistanceSample]] = []
    for k in range(n_pose):
        s = scene.pose_sample(k, t0_ns=t0_ns)
        out.append((s.host_ns, "tracker", s))
    for j in range(n_dist):
        d = scene.distance_sample(j, t0_ns=t0_ns)
        out.append((d.host_ns, "probe", d))
    out.sort(key=lambda x: x[0])
    return [(dev, s) for _, dev, s in out]


# A viewer in a process of its own, as a headset is: it counts what it receives until its stdin closes.
_VIEWER = """
import sys, zenoh
from seedloc.service.watch import client_config
n = [0]
with zenoh.open(client_config([sys.argv[1]])) as s:
    sub = s.declare_subscriber("seedloc/bench/**", lambda _x: n.__setitem__(0, n[0] + 1))
    print("ready", flush=True)
    sys.stdin.read()
print(n[0])
"""


@contextmanager
def _viewer(zport: int) -> Iterator[list[int]]:
    """The viewer subscribed to the daemon's keys; after the block, the list holds what it received."""
    p = subprocess.Popen(
        [sys.executable, "-c", _VIEWER, f"tcp/127.0.0.1:{zport}"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert p.stdin is not None and p.stdout is not None
    received: list[int] = []
    try:
        if p.stdout.readline().strip() != "ready":
            raise RuntimeError("the viewer process did not start")
        time.sleep(0.5)  # its interest reaches the daemon's session
        yield received
    finally:
        p.stdin.close()
        try:
            received.append(int(p.stdout.read() or -1))
            p.wait(10)
        finally:
            if p.poll() is None:
                p.kill()
                p.wait()
            p.stdout.close()


def _daemon(work: Path, zport: int) -> Daemon:
    cfg = write_daemon_config(
        work / "fastpath.toml",
        node="bench",
        zenoh={"listen": [f"tcp/127.0.0.1:{zport}"]},
        estimator={"tip_mm": TIP_IN_MARKER_MM, "tracker_noise": "optical"},
        recording={"dir": work},
    )
    return Daemon(load_config(cfg), state_dir=work)


def _feed_paced(d: Daemon, feed: list[tuple[str, PoseSample | DistanceSample]]) -> float:
    """The samples put on the daemon's queue at their own pace, as its device threads put them, and
    handled by its own pipeline thread; returns that thread's CPU time (s)."""
    d._pipeline_thread.start()
    native_id = d._pipeline_thread.native_id
    assert native_id is not None
    cpu0 = thread_cpu_s(native_id)
    start_ns, first_ns = time.monotonic_ns(), feed[0][1].host_ns
    for device, s in feed:
        wait_ns = (s.host_ns - first_ns) - (time.monotonic_ns() - start_ns)
        if wait_ns > 0:
            time.sleep(wait_ns * 1e-9)
        d._sink(device, s)
    while d.queue.qsize():
        time.sleep(0.01)
    time.sleep(0.1)  # the last sample handled
    cpu = thread_cpu_s(native_id) - cpu0
    d.stop_event.set()
    d._pipeline_thread.join(5.0)
    return cpu


def _feed_timed(d: Daemon, feed: list[tuple[str, PoseSample | DistanceSample]]) -> list[float]:
    """The samples through _handle_sample one after another; each one's wall time (s)."""
    took = []
    for device, s in feed:
        t0 = time.perf_counter()
        d._handle_sample(device, s, time.monotonic_ns())
        if d.recorder is not None:
            d.recorder.flush_if_due()
        took.append(time.perf_counter() - t0)
    return took


def _percentiles_ms(x: list[float]) -> dict[str, float]:
    a = 1e3 * np.asarray(x)
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def run(seconds: float, profile: bool, paced: bool = False, worker: bool = False) -> dict[str, Any]:
    """Feed `seconds` of S1 through a Daemon's _handle_sample on this thread (or, paced, through its queue
    to its pipeline thread in real time); CPU figures (s, µs). worker: the anchors on the daemon's own
    worker thread, as `seedloc run` solves them, with each sample's wall time and each solve's."""
    feed = samples(seconds)
    work = Path(tempfile.mkdtemp(prefix="seedloc-fastpath-"))
    zport = free_port()
    d = _daemon(work, zport)
    anchors = _InlineTimed()
    on_worker = _TimedOn(d.anchor_worker)
    assert d.pipeline.live is not None
    # The daemon's worker thread, replaced (see the module's doc) or timed.
    d.pipeline.live._executor = on_worker if worker else anchors
    prof = cProfile.Profile() if profile else None
    took: list[float] = []
    try:
        with _viewer(zport) as received:
            thr0, wall0 = time.thread_time(), time.perf_counter()
            if paced:
                thr = _feed_paced(d, feed) - anchors.cpu_s
            else:  # with --worker, anchors.cpu_s stays 0: the worker thread spends it
                if prof is not None:
                    prof.enable()
                took = _feed_timed(d, feed)
                if prof is not None:
                    prof.disable()
                thr = time.thread_time() - thr0 - anchors.cpu_s
            wall = time.perf_counter() - wall0
            time.sleep(0.3)
    finally:  # what Daemon.stop does for the parts this run uses (its threads never started)
        d.anchor_worker.shutdown(wait=True, cancel_futures=True)
        if d.recorder is not None:
            d.recorder.close()
        d.bus.close()
        shutil.rmtree(work, ignore_errors=True)
    if prof is not None:
        pstats.Stats(prof, stream=sys.stderr).sort_stats("tottime").print_stats(30)
    n = len(feed)
    timings = {}
    if worker:
        timings = {
            "sample_wall_ms": _percentiles_ms(took),
            "anchor_solve_wall_ms": _percentiles_ms(on_worker.wall_s),
            "anchors_solved": len(on_worker.wall_s),
        }
    return {
        **timings,
        "samples": n,
        "published_received": received[0],
        "estimates": d.pipeline.seq,
        "fast_path_cpu_s": thr,
        "wall_s": wall,
        "us_per_sample": 1e6 * thr / n,
        "percent_of_a_core_at_105_hz": 100 * thr / n * 105.0,
        "anchors_cpu_s": None if worker else anchors.cpu_s,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=60.0, help="scene time fed (S1 lasts 120 s)")
    ap.add_argument("--profile", action="store_true", help="cProfile the fast path, top 30 by own time")
    ap.add_argument(
        "--paced",
        action="store_true",
        help="put the samples on the daemon's queue in real time and let its own pipeline thread handle "
        "them (the run then takes --seconds): the fast path with its thread hand-offs and idle polling",
    )
    ap.add_argument(
        "--worker",
        action="store_true",
        help="solve the anchors on the daemon's worker thread, as `seedloc run` does, with the samples fed "
        "as fast as they go: each sample's wall time against each anchor solve's (the fast path never "
        "waits for one); the anchors then share the interpreter with the fast path",
    )
    args = ap.parse_args(argv)
    if args.paced and args.profile:
        ap.error("--profile profiles this thread; it goes without --paced")
    if args.worker and (args.paced or args.profile):
        ap.error("--worker goes without --paced and --profile")
    print(f"machine: {machine()}", file=sys.stderr)
    r = run(args.seconds, args.profile, args.paced, args.worker)
    print(json.dumps(r, indent=1))
    if args.worker:  # the anchors' CPU is the worker thread's, not counted here
        w, a = r["sample_wall_ms"], r["anchor_solve_wall_ms"]
        print(
            f"| fast path, anchors on the worker, S1 {args.seconds:.0f} s | {w['p50']:.1f} / {w['p99']:.1f} / "
            f"{w['max']:.1f} ms | {r['anchors_solved']} | {a['p50']:.0f} / {a['max']:.0f} ms | "
            f"{r['us_per_sample']:.0f} µs |"
        )
        return 0
    print(
        f"| fast path{', paced' if args.paced else ''}, S1 {args.seconds:.0f} s | {r['samples']} | {r['us_per_sample']:.0f} µs | "
        f"{r['percent_of_a_core_at_105_hz']:.2f} % | {r['anchors_cpu_s']:.2f} s |"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
