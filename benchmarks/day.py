"""A simulated day (issue 8): memory, buffers, per-update latency and error, hour by hour, with no drift.

    .venv/bin/python -m benchmarks.day --hours 24                       # the day in docs/time.md
    .venv/bin/python -m benchmarks.day --hours 24 --idle-state localizing --record /tmp/day

The daemon's Pipeline is fed synthetic samples whose host_ns start at a large monotonic value (default:
100 days of uptime, host_ns ~ 8.6e15) and advance over the simulated hours. Every hour is one localisation
session — `start mode=localize`, a scan of `--session-s` of real-rate data from the scene (NDI 60 Hz and
probe 45 Hz, a new scene seed each hour), `stop` — followed by `--idle-s` of idle streaming at the real
rates (the probe lies in its tray: tracker poses with the probe out of view, readings out of range); the
rest of the hour is skipped (no samples generated: an accelerated clock). With `--idle-state localizing`
the session is not stopped before the idle stream, as a daemon left localizing all day would be (the next
hour's `start` then begins a new session).

Per hour: process RSS (/proc/self/statm) at the end of the hour, the filter's raw and pair buffers at the
end of the session and after the idle stream, per-call latency p50/p99 of on_pose/on_distance during the
session on this thread's CPU clock (what a call costs, unaffected by other processes on this shared
2-core box) and the p99 of every call on the wall clock (which includes them), the final estimate's
error against the scene's truth, its r95 and stop-ready. At the end: least-squares slopes of RSS and of
the p99 over hours 2..N (hour 1 carries the imports and first-use caches), which must be ~0.

`--record DIR` also writes what the daemon records (every sample, the estimates and events) to an MCAP file
in DIR through service.recording.Recorder; the table then shows its size, and the summary the size per day
extrapolated to idle streaming around the clock (the daemon records every sample, busy or idle).
The accelerated clock cuts the recorder's chunk count (it flushes once per second of real time), so
`--recorder-chunks N` measures that separately: N flushed chunks of three messages each (86 400 = one
day at the recorder's 1 s flush period) and the RSS they add, since the MCAP writer keeps every chunk's
index in memory until the file is closed.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TypeAlias

import numpy as np

from seedloc.drivers.scene import Scene, scenario
from seedloc.estimator.samples import DistanceSample, PoseSample, PoseStatus
from seedloc.service.config import parse_config
from seedloc.service.pipeline import Calibration, Command, Output, Pipeline, distance_json, pose_json

HOUR_NS = 3600 * 10**9
WALL_OFFSET_S = 1.7e9  # fixed, as the daemon fixes it at start
PAGE = os.sysconf("SC_PAGE_SIZE")

Sample: TypeAlias = PoseSample | DistanceSample


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * PAGE / 2**20


def stream(scene: Scene, t0_ns: int, seconds: float, busy: bool) -> list[Sample]:
    """The scene's probe poses (60 Hz) and readings (45 Hz) over `seconds` from host time t0_ns, merged by
    time. busy=False: the probe out of view (MISSING poses) and no reading."""
    kp = np.arange(int(seconds * scene.tracker.rate_hz))
    kd = np.arange(int(seconds * scene.distance.rate_hz))
    tp, q, p, valid = scene.poses(kp)
    td, d = scene.distances(kd)
    tp_ns = t0_ns + np.round(tp * 1e9).astype(np.int64)
    td_ns = t0_ns + np.round(td * 1e9).astype(np.int64)
    items: list[tuple[int, int, Sample]] = []
    for i in range(len(kp)):
        ok = busy and bool(valid[i])
        qi, pi = q[i], p[i]
        pose = PoseSample(
            int(tp_ns[i]),
            int(kp[i]),
            (float(qi[0]), float(qi[1]), float(qi[2]), float(qi[3])),
            (float(pi[0]), float(pi[1]), float(pi[2])),
            PoseStatus.OK if ok else PoseStatus.MISSING,
        )
        items.append((pose.host_ns, 0, pose))
    for j in range(len(kd)):
        reading = float(d[j]) if busy and np.isfinite(d[j]) else None
        items.append((int(td_ns[j]), 1, DistanceSample(int(td_ns[j]), int(kd[j]), reading)))
    items.sort(key=lambda x: (x[0], x[1]))
    return [s for _, _, s in items]


class Recording:
    """What the daemon records, to an MCAP file (log time on the wall clock, as the daemon's)."""

    def __init__(self, folder: Path | None) -> None:
        self.rec = None
        if folder is not None:
            from seedloc.service.recording import Recorder

            folder.mkdir(parents=True, exist_ok=True)
            self.path = folder / f"day-{os.getpid()}-{time.monotonic_ns()}.mcap"
            self.rec = Recorder(self.path)
        self.wall_ns = round(WALL_OFFSET_S * 1e9)

    def sample(self, s: Sample) -> None:
        if self.rec is not None:
            if isinstance(s, DistanceSample):
                self.rec.write("distance", distance_json("probe", s), s.host_ns + self.wall_ns)
            else:
                self.rec.write("pose", pose_json("tracker", s), s.host_ns + self.wall_ns)

    def outputs(self, outs: list[Output], t_ns: int) -> None:
        if self.rec is not None:
            for o in outs:
                if o.record is not None:
                    self.rec.write(o.record, o.payload, t_ns + self.wall_ns)

    def size_mb(self) -> float:
        if self.rec is None:
            return float("nan")
        self.rec.flush()
        return self.path.stat().st_size / 2**20

    def close(self) -> None:
        if self.rec is not None:
            self.rec.close()


@dataclass
class Hour:
    hour: int
    rss_mb: float
    rows_session: tuple[int, int, int]  # live raw poses, raw readings, pairs at the end of the scan
    rows_idle: tuple[int, int, int]  # the same after the idle stream (0s once stopped)
    buffered: int  # pipeline calibration buffers
    pose_us: tuple[float, float]
    dist_us: tuple[float, float]
    wall_p99_us: float  # p99 of all the session's calls on the wall clock (includes other processes' load)
    idle_us: float  # p99 of the idle stream's calls (CPU)
    err_mm: float
    r95_mm: float
    ready: bool
    rec_mb: float


def live_rows(p: Pipeline) -> tuple[int, int, int]:
    lf = p.live
    if lf is None:
        return (0, 0, 0)
    return (lf._raw.n_poses, lf._raw.n_distances, sum(len(x) for x in lf._pairs))


Latencies = tuple[list[int], list[int], list[int]]  # on_pose CPU, on_distance CPU, every call's wall ns


def feed(p: Pipeline, rec: Recording, samples: list[Sample], lat: Latencies) -> None:
    """Feed the samples, timing each call on this thread's CPU clock (what the call costs, whatever else
    runs on the box) and on the wall clock."""
    for s in samples:
        rec.sample(s)
        w0, c0 = time.perf_counter_ns(), time.thread_time_ns()
        if isinstance(s, DistanceSample):
            outs = p.on_distance("probe", s)
            lat[1].append(time.thread_time_ns() - c0)
        else:
            outs = p.on_pose("tracker", s)
            lat[0].append(time.thread_time_ns() - c0)
        lat[2].append(time.perf_counter_ns() - w0)
        rec.outputs(outs, s.host_ns)


def pct(v: list[int], q: float) -> float:
    return float(np.percentile(v, q)) * 1e-3 if v else float("nan")


def run_day(args: argparse.Namespace) -> tuple[list[Hour], Recording, float]:
    cfg = parse_config({"node": {"name": "day"}, "recording": {"enabled": False}})
    base = scenario(args.scene, 0)
    p = Pipeline(cfg, Calibration(base.tip_in_marker_mm, 0.0, "benchmark"), WALL_OFFSET_S, None)
    p.on_command(Command("stop", {}, args.uptime_ns))
    rec = Recording(args.record)
    hours: list[Hour] = []
    idle_rate = float("nan")
    for h in range(args.hours):
        scene = scenario(args.scene, h)
        t0 = args.uptime_ns + h * HOUR_NS
        _, outs = p.on_command(Command("start", {"mode": "localize"}, t0))
        rec.outputs(outs, t0)
        lat: Latencies = ([], [], [])
        feed(p, rec, stream(scene, t0 + 10**9, args.session_s, busy=True), lat)
        rows_session = live_rows(p)
        t_stop = t0 + round((args.session_s + 2) * 1e9)
        est = p.latest
        if args.idle_state == "idle":
            reply, outs = p.on_command(Command("stop", {}, t_stop))
            rec.outputs(outs, t_stop)
            est = reply.get("estimate")
        size_before = rec.size_mb()
        idle_lat: Latencies = ([], [], [])
        feed(p, rec, stream(scene, t_stop + 10**9, args.idle_s, busy=False), idle_lat)
        if args.idle_s > 0 and rec.rec is not None:
            idle_rate = (rec.size_mb() - size_before) / args.idle_s
        rows_idle = live_rows(p)
        if args.idle_state == "localizing":
            est = p.latest
        err = r95 = float("nan")
        ready = False
        if est is not None:
            err = float(np.linalg.norm(np.asarray(est["position_mm"]) - scene.seed_mm))
            r95 = float(est["r95_mm"]) if est["r95_mm"] is not None else float("nan")
            ready = bool(est["stop_ready"])
        b = p.status()["buffered"]
        hours.append(
            Hour(
                h + 1,
                rss_mb(),
                rows_session,
                rows_idle,
                b["poses"] + b["distances"],
                (pct(lat[0], 50), pct(lat[0], 99)),
                (pct(lat[1], 50), pct(lat[1], 99)),
                pct(lat[2], 99),
                pct(idle_lat[0] + idle_lat[1], 99),
                err,
                r95,
                ready,
                rec.size_mb(),
            )
        )
        print(row(hours[-1]), flush=True)
    return hours, rec, idle_rate


HEADER = (
    f"{'hour':>4} {'RSS MB':>7} {'scan rows p/d/pairs':>20} {'idle rows p/d/pairs':>20} {'buf':>4} "
    f"{'pose p50/p99 µs':>16} {'dist p50/p99 µs':>16} {'wall p99':>8} {'idle p99':>8} {'err mm':>7} {'r95':>5} {'ready':>5} "
    f"{'rec MB':>7}"
)


def row(x: Hour) -> str:
    rs = "/".join(str(v) for v in x.rows_session)
    ri = "/".join(str(v) for v in x.rows_idle)
    return (
        f"{x.hour:>4} {x.rss_mb:>7.1f} {rs:>20} {ri:>20} {x.buffered:>4} "
        f"{x.pose_us[0]:>7.0f}/{x.pose_us[1]:<8.0f} {x.dist_us[0]:>7.0f}/{x.dist_us[1]:<8.0f} {x.wall_p99_us:>8.0f} {x.idle_us:>8.0f} "
        f"{x.err_mm:>7.3f} {x.r95_mm:>5.2f} {'yes' if x.ready else 'no':>5} {x.rec_mb:>7.1f}"
    )


def slope_per_hour(hours: list[Hour], values: list[float], first: int = 2) -> float:
    """Least-squares slope over hours first..N (hour 1 carries imports and first-use caches)."""
    x = np.array([h.hour for h in hours][first - 1 :], dtype=float)
    y = np.array(values[first - 1 :], dtype=float)
    if len(x) < 2:
        return float("nan")
    return float(np.polyfit(x, y, 1)[0])


def recorder_chunks(n: int) -> int:
    """RSS added by n flushed chunks in one open recording (the writer's in-memory chunk index)."""
    from seedloc.service.recording import Recorder

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "chunks.mcap"
        base = rss_mb()
        print(f"{'chunks':>8} {'+RSS MB':>8} {'file MB':>8}")
        with Recorder(path) as rec:
            for c in range(n):
                for k in range(3):
                    s = DistanceSample(10**15 + c * 10**9 + k, 3 * c + k, 20.0)
                    rec.write("distance", distance_json("probe", s), s.host_ns + 1_700_000_000 * 10**9)
                rec.flush()
                if (c + 1) % max(n // 4, 1) == 0:
                    print(
                        f"{c + 1:>8} {rss_mb() - base:>8.1f} {path.stat().st_size / 2**20:>8.1f}", flush=True
                    )
        grown = rss_mb() - base
        print(
            f"# {(grown * 2**20) / max(n, 1):.0f} B of RSS per chunk while the file is open; closed: "
            f"{path.stat().st_size / 2**20:.1f} MB"
        )
    return 0


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m benchmarks.day",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--hours", type=int, default=24, help="simulated hours, one session each (default 24)")
    ap.add_argument("--session-s", type=float, default=90.0, help="scan length per session, s (default 90)")
    ap.add_argument(
        "--idle-s",
        type=float,
        default=60.0,
        help="idle streaming after each session at the real rates, s (default 60); the rest of the hour is skipped",
    )
    ap.add_argument(
        "--idle-state",
        choices=("idle", "localizing"),
        default="idle",
        help="idle: stop after the scan (default); localizing: keep the filter running through the idle stream",
    )
    ap.add_argument("--scene", default="S1", help="scenario (default S1: NDI 60 Hz, probe 45 Hz)")
    ap.add_argument(
        "--uptime-days",
        type=float,
        default=100.0,
        help="host monotonic clock at the start (default 100 days)",
    )
    ap.add_argument(
        "--record",
        type=Path,
        nargs="?",
        const=Path(tempfile.gettempdir()) / "seedloc-day",
        default=None,
        help="also record to an MCAP file in this folder (default folder: $TMPDIR/seedloc-day)",
    )
    ap.add_argument(
        "--recorder-chunks",
        type=int,
        metavar="N",
        help="instead of the day: RSS of N flushed recorder chunks (86400: a day of 1 s flushes)",
    )
    return ap


def _print_summary(hours: list[Hour], rec: Recording, idle_rate: float, args: argparse.Namespace) -> None:
    """The day's trends (RSS and p99 slopes), its errors and, when recording, the size per day."""
    rec_mb = rec.size_mb()
    rec.close()
    rss_slope = slope_per_hour(hours, [h.rss_mb for h in hours])
    half = max(len(hours) // 2, 2)
    rss_late = slope_per_hour(hours, [h.rss_mb for h in hours], half)
    p99_pose = slope_per_hour(hours, [h.pose_us[1] for h in hours])
    p99_dist = slope_per_hour(hours, [h.dist_us[1] for h in hours])
    p99_wall = slope_per_hour(hours, [h.wall_p99_us for h in hours])
    err = np.array([h.err_mm for h in hours])
    print(
        f"# RSS: hour 1 {hours[0].rss_mb:.1f} MB, hour 2 {hours[min(1, len(hours) - 1)].rss_mb:.1f} MB, "
        f"last {hours[-1].rss_mb:.1f} MB; slope over hours 2..N {rss_slope:+.3f} MB/h, "
        f"over hours {half}..N {rss_late:+.3f} MB/h"
    )
    print(
        f"# p99 slope over hours 2..N (CPU): on_pose {p99_pose:+.1f} µs/h, on_distance {p99_dist:+.1f} µs/h; "
        f"wall clock, every call: {p99_wall:+.1f} µs/h"
    )
    print(
        f"# error at stop: median {np.nanmedian(err):.3f} mm, max {np.nanmax(err):.3f} mm; "
        f"stop-ready {sum(h.ready for h in hours)}/{len(hours)} sessions"
    )
    if rec.rec is not None:
        busy_s = args.session_s + args.idle_s
        per_day = (rec_mb / len(hours)) * 24 + idle_rate * (86400 - 24 * busy_s)
        print(
            f"# recording {rec.path}: {rec_mb:.1f} MB for {len(hours)} h as simulated; idle streaming "
            f"{idle_rate * 3600:.0f} MB/h, so ~{per_day / 1024:.2f} GB per day if the devices stream around the clock"
        )


def main(argv: list[str] | None = None) -> int:
    ap = _parser()
    args = ap.parse_args(argv)
    if args.recorder_chunks is not None:
        return recorder_chunks(args.recorder_chunks)
    if args.hours < 1 or args.session_s <= 5 or args.idle_s < 0:
        ap.error("--hours must be >= 1, --session-s > 5 and --idle-s >= 0")
    args.uptime_ns = round(args.uptime_days * 86400e9)
    print(
        f"# {' '.join([sys.executable.rsplit('/', 1)[-1], '-m', 'benchmarks.day', *(argv or sys.argv[1:])])}"
    )
    print(
        f"# start host_ns {args.uptime_ns} ({args.uptime_days:g} days of uptime); scene {args.scene}; "
        f"session {args.session_s:g} s + idle {args.idle_s:g} s per hour ({args.idle_state})"
    )
    print(HEADER)
    t_start = time.perf_counter()
    hours, rec, idle_rate = run_day(args)
    wall = time.perf_counter() - t_start
    _print_summary(hours, rec, idle_rate, args)
    print(f"# {wall:.0f} s on this box ({os.cpu_count()} cores)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
