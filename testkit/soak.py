"""The fault campaign (issue 8 §1): daemons at full rates against the emulators while faults are injected.

The campaign itself: `campaign()` runs both daemons (optical: NDI over TCP and the probe on emulated USB;
camera: the synthetic camera and the probe over a serial pty) with faults on every transport, a stalled
and a healthy zenoh viewer each, and returns the figures per daemon. `python -m benchmarks.soak` runs it
for the 19 minutes behind docs/benchmarks.md (its --help says what is measured and how);
tests/hil/test_faults.py runs it at a faster pace.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import threading
import time
import tty
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from seedloc.drivers.ndi.emulator import Emulator, EmulatorConfig
from seedloc.drivers.probe.emulator import SerialProbeEmulator
from seedloc.drivers.scene import scenario
from seedloc.service.demo import free_port
from seedloc.service.recording import read_recording
from seedloc.service.watch import client_config
from testkit.config import TIP_IN_MARKER_MM, unit_allocator_env, write_daemon_config
from testkit.procstat import rss_mb

PY = [sys.executable, "-m", "seedloc.service.cli"]
SCENES = {"optical": "S1", "camera": "S2"}


@dataclass
class Fault:
    node: str
    device: str  # the daemon's device name, or "zenoh"
    kind: str
    start_ns: int
    end_ns: int  # when the cause is over (the device is back); start_ns for one-shot damage


@dataclass
class Node:
    """One daemon under test and what was observed of it."""

    name: str
    folder: Path
    zport: int
    proc: subprocess.Popen[bytes] | None = None
    rss_mb: list[tuple[float, float]] = field(default_factory=list)  # (seconds into the run, MB)
    seed_times: list[float] = field(default_factory=list)  # healthy subscriber: arrival, monotonic s
    stalled_received: int = 0
    exited: int | None = None


def _schedule(
    rng: random.Random, t0_s: float, t1_s: float, period_s: float, kinds: list[tuple[str, float, float]]
) -> list[tuple[float, str, float]]:
    """(start s, kind, duration s) every period_s ± 30 %, cycling through kinds (name, min, max duration)."""
    out: list[tuple[float, str, float]] = []
    t, i = t0_s, 0
    while True:
        t += period_s * rng.uniform(0.7, 1.3)
        if t >= t1_s:  # also the end of an infinite period (--control)
            return out
        kind, lo, hi = kinds[i % len(kinds)]
        dur = rng.uniform(lo, hi) if hi > 0 else 0.0
        if t + dur >= t1_s:
            return out
        out.append((t, kind, dur))
        i += 1


class Campaign:
    def __init__(
        self,
        seconds: float,
        quiet_s: float,
        nodes: list[str],
        work: Path,
        pace: float = 1.0,
        warmup_s: float = 0.0,
        rng_seed: int = 1,
    ) -> None:
        self.seconds, self.quiet_s, self.work = seconds, quiet_s, work
        # Fault-free first: the live filter's window (20 000 pairs, 7.4 min at 45 Hz) fills, so the RSS
        # measured over the faults is the steady state's, not the window growing to its bound.
        self.warmup_s = warmup_s
        self.total_s = warmup_s + seconds
        self.pace = pace  # < 1: faults come this much more often (the short version in the tests)
        self.rng = random.Random(rng_seed)
        self.epoch_ns = time.monotonic_ns() + 3_000_000_000  # scene time 0, shared by every emulator
        self.faults: list[Fault] = []
        self.nodes = {n: Node(n, work / n, free_port()) for n in nodes}
        for n in self.nodes.values():
            n.folder.mkdir(parents=True, exist_ok=True)
        self._sessions: list[zenoh.Session] = []
        self._stalls: dict[str, list[tuple[int, int]]] = {n: [] for n in nodes}
        self._viewers: list[subprocess.Popen[bytes]] = []
        self.ndi: Emulator | None = None
        self.serial: SerialProbeEmulator | None = None
        self._slave_fd: int | None = None
        t_faults0, t_faults1 = warmup_s + 8.0, warmup_s + seconds - quiet_s  # seconds after the epoch
        self._runtime: list[tuple[float, Callable[[], Fault]]] = []
        if "optical" in nodes:
            self._plan_optical(t_faults0, t_faults1)
        if "camera" in nodes:
            self._plan_camera(t_faults0, t_faults1)
        for node in nodes:
            stalls = [("stall", 10.0 * self.pace, 20.0 * self.pace)]
            for t, _kind, dur in _schedule(self.rng, t_faults0, t_faults1, 45.0 * self.pace, stalls):
                self._runtime.append((t, self._zenoh_stall(node, dur)))
                self._stalls[node].append((self._at(t), self._at(t + dur)))
        self._runtime.sort(key=lambda x: x[0])

    # ----- the plan --------------------------------------------------------------------------------
    def _at(self, t_s: float) -> int:
        return self.epoch_ns + round(t_s * 1e9)

    def _plan_optical(self, t0: float, t1: float) -> None:
        kinds = [
            ("reset", 0, 0),
            ("stall", 0.3, 1.5),
            ("corrupt", 0, 0),
            ("truncate", 0, 0),
            ("bad_crc", 0, 0),
            ("drop", 0, 0),
        ]
        for t, kind, dur in _schedule(self.rng, t0, t1, 10.0 * self.pace, kinds):
            self._runtime.append((t, self._ndi_fault(kind, dur)))
        usb = _schedule(
            self.rng,
            t0 + 3.0,
            t1,
            15.0 * self.pace,
            [
                ("unplug", 0.3, 2.0),
                ("stall", 0.2, 1.0),
                ("timeout", 0.3, 1.5),
                ("corrupt", 0, 0),
                ("truncate", 0, 0),
            ],
        )
        spec = []
        for t, kind, dur in usb:
            spec.append(f"{kind}@{t:.3f}" + (f"%2B{dur:.3f}" if dur > 0 else ""))
            self.faults.append(Fault("optical", "probe", f"usb-{kind}", self._at(t), self._at(t + dur)))
        self._usb_faults = ",".join(spec)

    def _plan_camera(self, t0: float, t1: float) -> None:
        lost = _schedule(self.rng, t0 + 5.0 * self.pace, t1, 20.0 * self.pace, [("lost", 0.5, 2.0)])
        self._camera_faults = ",".join(f"lost@{t:.3f}%2B{dur:.3f}" for t, _k, dur in lost)
        for t, _k, dur in lost:
            self.faults.append(Fault("camera", "camera", "camera-lost", self._at(t), self._at(t + dur)))
        kinds = [("stall", 0.3, 1.5), ("corrupt", 0, 0), ("truncate", 0, 0)]
        for t, kind, dur in _schedule(self.rng, t0 + 1.0, t1, 12.0 * self.pace, kinds):
            self._runtime.append((t, self._serial_fault(kind, dur)))

    def _ndi_fault(self, kind: str, dur: float) -> Callable[[], Fault]:
        def inject() -> Fault:
            assert self.ndi is not None
            now = time.monotonic_ns()
            if kind == "reset":
                self.ndi.faults.set(disconnect_after=0)
            elif kind == "stall":
                self.ndi.faults.set(stall_s=dur)
            else:
                self.ndi.faults.set(**{kind: 1})
            return Fault("optical", "tracker", f"ndi-{kind}", now, now + round(dur * 1e9))

        return inject

    def _serial_fault(self, kind: str, dur: float) -> Callable[[], Fault]:
        def inject() -> Fault:
            assert self.serial is not None
            now = time.monotonic_ns()
            fw = self.serial.firmware
            if kind == "stall":
                fw.pause(now, now + round(dur * 1e9))
            elif kind == "corrupt":
                fw.corrupt_next(1)
            else:
                fw.truncate_next(1)
            return Fault("camera", "probe", f"serial-{kind}", now, now + round(dur * 1e9))

        return inject

    def _zenoh_stall(self, node: str, dur: float) -> Callable[[], Fault]:
        def inject() -> Fault:  # the viewer process stalls on its own schedule; this only logs the fault
            now = time.monotonic_ns()
            return Fault(node, "zenoh", "subscriber-stall", now, now + round(dur * 1e9))

        return inject

    # ----- running ---------------------------------------------------------------------------------
    def _config(self, node: str) -> Path:
        n = self.nodes[node]
        scene = SCENES[node]
        if node == "optical":
            assert self.ndi is not None
            probe = f"probe+emu://?scene={scene}&seed=0&epoch_ns={self.epoch_ns}&fault={self._usb_faults}"
            devices = {"tracker": self.ndi.tcp_url, "probe": probe}
            noise = "optical"
        else:
            assert self.serial is not None and self._slave_fd is not None
            camera = (
                f"camera+synthetic://?scene={scene}&seed=0&epoch_ns={self.epoch_ns}&width=640&height=480"
                f"&fps=30&fault={self._camera_faults}"
            )
            devices = {"camera": camera, "probe": f"probe+serial://{os.ttyname(self._slave_fd)}"}
            noise = "camera"
        return write_daemon_config(
            n.folder / "seedloc.toml",
            node=node,
            zenoh={"listen": [f"tcp/127.0.0.1:{n.zport}"]},
            devices=devices,
            estimator={"tip_mm": TIP_IN_MARKER_MM, "tracker_noise": noise},
            recording={"dir": n.folder},
        )

    def start(self) -> None:
        if "optical" in self.nodes:
            self.ndi = Emulator(EmulatorConfig(scene=SCENES["optical"], epoch_ns=self.epoch_ns))
        if "camera" in self.nodes:
            master, self._slave_fd = os.openpty()
            tty.setraw(self._slave_fd)  # raw before the daemon opens it: no line discipline on the frames
            self.serial = SerialProbeEmulator.from_scene(
                master, scenario(SCENES["camera"], 0), epoch_ns=self.epoch_ns
            )
            self.serial.start()
        for node, n in self.nodes.items():
            cfg = self._config(node)
            with open(n.folder / "daemon.log", "wb") as log:
                n.proc = subprocess.Popen(
                    [*PY, "run", "--config", str(cfg), "--state-dir", str(n.folder)],
                    stdout=subprocess.PIPE,
                    stderr=log,
                    env={**os.environ, **unit_allocator_env()},  # the allocator settings of the shipped unit
                )
            assert n.proc.stdout is not None
            if not n.proc.stdout.readline():
                raise RuntimeError(
                    f"daemon {node} did not start: {(n.folder / 'daemon.log').read_text()[-2000:]}"
                )
            self._subscribe(n)

    def _subscribe(self, n: Node) -> None:
        endpoint = f"tcp/127.0.0.1:{n.zport}"
        healthy = zenoh.open(client_config([endpoint]))
        self._sessions.append(healthy)

        def on_seed(_s: zenoh.Sample) -> None:
            n.seed_times.append(time.monotonic())

        healthy.declare_subscriber(f"seedloc/{n.name}/seed", on_seed)
        # The stalled viewer is its own process: zenoh runs one process's callbacks on shared threads, so a
        # callback that sleeps here would also silence the healthy subscriber above.
        windows = ",".join(f"{a}:{b}" for a, b in self._stalls[n.name])
        self._viewers.append(
            subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "testkit.soak",
                    "--as-stalled-viewer",
                    endpoint,
                    f"seedloc/{n.name}/**",
                    windows,
                ],
                stdout=subprocess.PIPE,
                stderr=subprocess.DEVNULL,
            )
        )

    def run(self, progress: Callable[[str], None] = lambda _m: None) -> None:
        t_end = self.epoch_ns * 1e-9 + self.total_s
        pending = list(self._runtime)
        next_report = time.monotonic()
        while time.monotonic() < t_end:
            now = time.monotonic()
            t_scene = now - self.epoch_ns * 1e-9
            while pending and pending[0][0] <= t_scene:
                self.faults.append(pending.pop(0)[1]())
            for n in self.nodes.values():
                assert n.proc is not None
                if n.proc.poll() is not None and n.exited is None:
                    n.exited = n.proc.returncode
                    progress(f"daemon {n.name} EXITED with {n.exited}")
                elif n.exited is None and now >= next_report - 0.01:
                    n.rss_mb.append((t_scene, rss_mb(n.proc.pid)))
            if now >= next_report:
                done = sum(1 for f in self.faults if f.start_ns <= time.monotonic_ns())
                progress(
                    f"{t_scene:6.0f} s of {self.total_s:.0f}: {done} faults so far; RSS "
                    + ", ".join(f"{n.name} {n.rss_mb[-1][1]:.1f} MB" for n in self.nodes.values() if n.rss_mb)
                )
                next_report = now + 5.0
            time.sleep(0.02)

    def final_estimates(self) -> dict[str, dict[str, Any] | None]:
        out: dict[str, dict[str, Any] | None] = {}
        with zenoh.open(client_config([f"tcp/127.0.0.1:{n.zport}" for n in self.nodes.values()])) as s:
            for name in self.nodes:
                replies = list(s.get(f"seedloc/{name}/seed", timeout=5.0))
                ok = [r.ok for r in replies if r.ok is not None]
                out[name] = json.loads(ok[0].payload.to_string()) if ok else None
        return out

    def stop(self) -> dict[str, int | None]:
        codes: dict[str, int | None] = {}
        for n in self.nodes.values():
            if n.proc is None:
                continue
            if n.proc.poll() is None:
                n.proc.send_signal(signal.SIGTERM)
            try:
                codes[n.name] = n.proc.wait(20)
            except subprocess.TimeoutExpired:
                n.proc.kill()
                codes[n.name] = n.proc.wait(5)
            if n.proc.stdout is not None:
                n.proc.stdout.close()
        for v, n in zip(self._viewers, self.nodes.values(), strict=True):
            v.send_signal(signal.SIGTERM)
            out, _ = v.communicate(timeout=20)
            n.stalled_received = int(out.decode().strip() or -1)
        for s in self._sessions:
            s.close()
        if self.ndi is not None:
            self.ndi.close()
        if self.serial is not None:
            self.serial.stop()
        if self._slave_fd is not None:
            os.close(self._slave_fd)
            self._slave_fd = None
        return codes


# ----- the recording's accounting ----------------------------------------------------------------------
@dataclass
class Accounting:
    samples: dict[str, int] = field(default_factory=dict)
    repeats: int = 0  # a stream's counter not advancing within one connection
    jumps: int = 0
    jumps_with_event: int = 0
    missed: int = 0  # samples inside counter jumps
    outages: int = 0
    outages_with_fault_event: int = 0
    duplicate_events: int = 0
    overflow_events: int = 0
    complete: bool = False
    estimate_ns: list[int] = field(default_factory=list)  # when each published estimate was recorded
    estimates: list[tuple[list[float], float]] = field(default_factory=list)  # (position_mm, r95_mm)
    # per device: sorted host_ns of its samples and of its fault events, for the recovery times
    sample_ns: dict[str, list[int]] = field(default_factory=dict)
    fault_event_ns: dict[str, list[int]] = field(default_factory=dict)


def account(recording: Path) -> Accounting:
    """Walk the recording in write order, as the pipeline thread saw it, and check every stream."""
    msgs, report = read_recording(recording)
    acc = Accounting(complete=report.complete)
    offset_ns = 0
    last: dict[tuple[str, str], int] = {}
    gap_events: set[tuple[str, str, int]] = set()
    fault_seen: dict[str, bool] = {}
    pending_jumps: list[tuple[str, str, int]] = []
    for m in msgs:
        p = m.payload
        if m.channel == "config":
            offset_ns = round(p["wall_offset_s"] * 1e9)
        elif m.channel == "event":
            kind, dev = p.get("kind"), str(p.get("device"))
            t_ns = m.log_time_ns - offset_ns
            if kind == "gap":
                gap_events.add((dev, p["stream"], p["after"]))
            elif kind == "device-fault":
                fault_seen[dev] = True
                acc.fault_event_ns.setdefault(dev, []).append(t_ns)
            elif kind == "device-connected":
                if any(k[0] == dev for k in last):  # samples came before: this ends an outage
                    acc.outages += 1
                    acc.outages_with_fault_event += int(fault_seen.get(dev, False))
                fault_seen[dev] = False
                for k in [k for k in last if k[0] == dev]:
                    del last[k]
            elif kind == "duplicate":
                acc.duplicate_events += 1
            elif kind == "queue-overflow":
                acc.overflow_events += 1
        elif m.channel == "estimate":
            acc.estimate_ns.append(m.log_time_ns - offset_ns)
            acc.estimates.append((p["position_mm"], p["r95_mm"]))
        elif m.channel in ("pose", "distance"):
            dev = p["device"]
            key = (dev, p.get("tool", "distance"))
            acc.samples[dev] = acc.samples.get(dev, 0) + 1
            acc.sample_ns.setdefault(dev, []).append(p["host_ns"])
            prev = last.get(key)
            if prev is not None:
                if p["counter"] <= prev:
                    acc.repeats += 1
                elif p["counter"] > prev + 1:
                    acc.jumps += 1
                    acc.missed += p["counter"] - prev - 1
                    pending_jumps.append((dev, key[1], prev))
            last[key] = p["counter"]
    # A gap event is recorded just before the sample after the gap; match after the walk.
    acc.jumps_with_event = sum(1 for j in pending_jumps if j in gap_events)
    for v in acc.sample_ns.values():
        v.sort()
    return acc


def recovery_s(f: Fault, acc: Accounting) -> float | None:
    """Seconds from the fault being over (or the device's fault event, if later) to the next sample."""
    events = [
        t
        for t in acc.fault_event_ns.get(f.device, [])
        if f.start_ns - 50_000_000 <= t <= f.end_ns + 3_000_000_000
    ]
    t_from = max([f.end_ns, *events[:1]])
    stamps = acc.sample_ns.get(f.device, [])
    i = int(np.searchsorted(stamps, t_from, side="right"))
    return None if i >= len(stamps) else (stamps[i] - t_from) * 1e-9


def truth_mm(node: str) -> np.ndarray:
    return np.asarray(scenario(SCENES[node], 0).seed_mm)


def _recovery(faults: list[Fault], acc: Accounting) -> dict[str, Any]:
    """How the devices' faults recovered: how many, the unrecovered, p50/p95/max (s) and the worst's kind."""
    device_faults = [f for f in faults if f.device != "zenoh"]
    rec_s = [recovery_s(f, acc) for f in device_faults]
    measured = [r for r in rec_s if r is not None]
    worst = max(
        zip(rec_s, device_faults, strict=True), key=lambda x: -1 if x[0] is None else x[0], default=None
    )
    return {
        "n": len(measured),
        "unrecovered": len(rec_s) - len(measured),
        "p50": _pct(measured, 50),
        "p95": _pct(measured, 95),
        "max": max(measured, default=None),
        "worst": None if worst is None else worst[1].kind,
    }


def _rss(c: Campaign, n: Node) -> dict[str, Any]:
    """RSS: median of the first minute of the faults' window against the median of the last minute
    (a batch re-anchor's temporaries come and go by several MB from one sample to the next)."""
    t_from = max(30.0, c.warmup_s)
    first = [mb for t, mb in n.rss_mb if t_from <= t < t_from + 60.0]
    last = [mb for t, mb in n.rss_mb if t >= c.total_s - 60.0]
    return {
        "from_s": t_from,
        "first_minute": _median(first),
        "last_minute": _median(last),
        "growth": float(np.median(last) - np.median(first)) if first and last else None,
        "max": max((mb for _t, mb in n.rss_mb), default=None),
    }


def _healthy_subscriber(n: Node, acc: Accounting) -> dict[str, Any]:
    """The healthy viewer's longest silence, against what the daemon published while it listened: the
    daemon's own pauses (no pairs while the probe is out of range) are the floor for that silence."""
    seeds = np.asarray(n.seed_times)
    silence = float(np.max(np.diff(seeds))) if len(seeds) > 1 else float("nan")
    est = np.asarray(acc.estimate_ns) * 1e-9
    est = est[(est >= seeds[0]) & (est <= seeds[-1])] if len(seeds) > 1 else est[:0]
    published_gap = float(np.max(np.diff(est))) if len(est) > 1 else float("nan")
    return {
        "estimates": len(seeds),
        "published_meanwhile": len(est),
        "longest_silence_s": silence,
        "longest_publish_gap_s": published_gap,
    }


def _error_each_minute(c: Campaign, acc: Accounting, name: str) -> list[list[float]]:
    """[minute, error mm, r95 mm] of the last estimate before each minute's end: with --control (no faults,
    the same counter-based scene noise) this is a paired comparison, minute by minute."""
    track = []
    for minute in range(1, int(c.total_s // 60) + 1):
        i = int(np.searchsorted(acc.estimate_ns, c.epoch_ns + minute * 60_000_000_000)) - 1
        if i >= 0:
            pos, r = acc.estimates[i]
            track.append(
                [minute, round(float(np.linalg.norm(np.asarray(pos) - truth_mm(name))), 4), round(r, 4)]
            )
    return track


def summarise(
    c: Campaign, codes: dict[str, int | None], finals: dict[str, dict[str, Any] | None]
) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, n in c.nodes.items():
        rec = sorted((n.folder / "recordings").glob("*.mcap"))
        acc = account(rec[-1])
        faults = [f for f in c.faults if f.node == name and f.start_ns <= time.monotonic_ns()]
        final = finals.get(name)
        err = r95 = None
        if final is not None:
            err = float(np.linalg.norm(np.asarray(final["position_mm"]) - truth_mm(name)))
            r95 = final.get("r95_mm")
        out[name] = {
            "exited_during_run": n.exited,
            "exit_code_at_sigterm": codes.get(name),
            "faults": len(faults),
            "by_kind": dict(Counter(f.kind for f in faults)),
            "recovery_s": _recovery(faults, acc),
            "recording_complete": acc.complete,
            "samples": acc.samples,
            "repeats": acc.repeats,
            "counter_jumps": acc.jumps,
            "jumps_with_gap_event": acc.jumps_with_event,
            "samples_in_jumps": acc.missed,
            "outages": acc.outages,
            "outages_with_fault_event": acc.outages_with_fault_event,
            "duplicate_events": acc.duplicate_events,
            "queue_overflow_events": acc.overflow_events,
            "rss_mb": _rss(c, n),
            "healthy_subscriber": _healthy_subscriber(n, acc),
            "stalled_subscriber_received": n.stalled_received,
            "final_error_mm": err,
            "final_r95_mm": r95,
            "error_each_minute_mm": _error_each_minute(c, acc, name),
        }
    return out


def _median(v: list[float]) -> float | None:
    return float(np.median(v)) if v else None


def _pct(v: list[float], q: float) -> float | None:
    return float(np.percentile(v, q)) if v else None


def campaign(
    seconds: float,
    quiet_s: float,
    nodes: list[str],
    work: Path,
    progress: Callable[[str], None],
    pace: float = 1.0,
    warmup_s: float = 0.0,
) -> dict[str, Any]:
    """Run the campaign and return the figures per daemon (see the module docstring)."""
    c = Campaign(seconds, quiet_s, nodes, work, pace, warmup_s)
    try:
        c.start()
        c.run(progress)
        finals = c.final_estimates()
    finally:
        codes = c.stop()
    return summarise(c, codes, finals)


def stalled_viewer(endpoint: str, key: str, windows: str) -> int:
    """A viewer whose callback hangs during the given monotonic-ns windows; prints what it received."""
    spans = [tuple(int(x) for x in w.split(":")) for w in windows.split(",") if w]
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    received = [0]

    def on_any(_s: zenoh.Sample) -> None:
        received[0] += 1
        now = time.monotonic_ns()
        for a, b in spans:
            while a <= now < b and not stop.is_set():  # a render loop that hangs: zenoh's queue to it fills
                time.sleep(0.05)
                now = time.monotonic_ns()

    with zenoh.open(client_config([endpoint])) as s:
        s.declare_subscriber(key, on_any)
        stop.wait()
    print(received[0], flush=True)
    return 0


if __name__ == "__main__":  # the stalled viewer, started by Campaign as a process of its own
    if len(sys.argv) != 5 or sys.argv[1] != "--as-stalled-viewer":
        sys.exit("usage: python -m testkit.soak --as-stalled-viewer ENDPOINT KEY WINDOWS")
    sys.exit(stalled_viewer(*sys.argv[2:]))
