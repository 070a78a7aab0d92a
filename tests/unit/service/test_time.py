"""Time (issue 8): wall-clock jumps, the NDI uint32 frame wrap, and a simulated day without drift.

The pipeline and the drivers run on the monotonic clock only; the wall clock enters once, as the offset
fixed at start. These tests prove it by making time.time jump (and, in the drivers, by making it fail) and
by running far past a realistic uptime.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any, TypeAlias

import numpy as np
import pytest

from seedloc.drivers.base import open_url
from seedloc.drivers.ndi.emulator import Emulator, EmulatorConfig
from seedloc.drivers.ndi.tracker import NdiTracker
from seedloc.drivers.probe.usb import ProbeDevice
from seedloc.drivers.scene import Scene, scenario
from seedloc.estimator import live, quality
from seedloc.estimator.live import LiveConfig, LiveEstimate, LiveFilter
from seedloc.estimator.samples import DistanceSample, PoseSample, PoseStatus
from seedloc.service.config import parse_config
from seedloc.service.pipeline import Calibration, Command, Output, Pipeline

UPTIME_NS = 100 * 86_400 * 10**9  # a host up for 100 days: host_ns ~ 8.6e15, t_s ~ 8.6e6
HOUR_NS = 3600 * 10**9

Sample: TypeAlias = PoseSample | DistanceSample


def stream(scene: Scene, t0_ns: int, seconds: float, in_range: bool = True) -> list[Sample]:
    """The scene's probe poses and readings over `seconds`, merged by host time, from host time t0_ns.

    in_range=False: the probe is in view but 500 mm away from the seed, so no reading comes."""
    kp = np.arange(int(seconds * scene.tracker.rate_hz))
    kd = np.arange(int(seconds * scene.distance.rate_hz))
    tp, q, p, valid = scene.poses(kp)
    td, d = scene.distances(kd)
    if not in_range:
        p = p + np.array([0.0, 0.0, 500.0])
    out: list[tuple[int, int, Sample]] = []
    for i in range(len(kp)):
        status = PoseStatus.OK if valid[i] else PoseStatus.MISSING
        qi, pi = q[i], p[i]
        s = PoseSample(
            t0_ns + round(tp[i] * 1e9),
            int(kp[i]),
            (qi[0], qi[1], qi[2], qi[3]),
            (pi[0], pi[1], pi[2]),
            status,
        )
        out.append((s.host_ns, 0, s))
    for j in range(len(kd)):
        reading = None if (np.isnan(d[j]) or not in_range) else float(d[j])
        out.append(
            (t0_ns + round(td[j] * 1e9), 1, DistanceSample(t0_ns + round(td[j] * 1e9), int(kd[j]), reading))
        )
    out.sort(key=lambda x: (x[0], x[1]))
    return [s for _, _, s in out]


def feed(p: Pipeline, samples: Sequence[Sample]) -> list[Output]:
    out: list[Output] = []
    for s in samples:
        out += p.on_distance("probe", s) if isinstance(s, DistanceSample) else p.on_pose("tracker", s)
    return out


def pipeline(scene: Scene, wall_offset_s: float = 1.7e9) -> Pipeline:
    cfg = parse_config({"node": {"name": "t"}, "recording": {"enabled": False}})
    return Pipeline(cfg, Calibration(scene.tip_in_marker_mm, 0.0, "test"), wall_offset_s, None)


def _caller_module(depth: int = 2) -> str:
    return str(sys._getframe(depth).f_globals.get("__name__", ""))


class JumpingWallClock:
    """Stands in for time.time / time.time_ns: the real wall clock plus `jump_s` (changed at will), and a
    log of the seedloc modules that read it. `forbidden(module)` True makes such a read raise."""

    def __init__(self, forbidden: Callable[[str], bool] = lambda _m: False) -> None:
        self.jump_s = 0.0
        self.reads: list[tuple[str, str]] = []  # (module, thread name)
        self._forbidden = forbidden
        self._real, self._real_ns = time.time, time.time_ns

    def _check(self) -> None:
        module = _caller_module(3)
        if module.startswith("seedloc."):
            self.reads.append((module, threading.current_thread().name))
            if self._forbidden(module):
                raise AssertionError(f"{module} read the wall clock")

    def time(self) -> float:
        self._check()
        return self._real() + self.jump_s

    def time_ns(self) -> int:
        self._check()
        return self._real_ns() + round(self.jump_s * 1e9)

    def install(self, mp: pytest.MonkeyPatch) -> None:
        mp.setattr(time, "time", self.time)
        mp.setattr(time, "time_ns", self.time_ns)


def _payloads(outs: list[Output]) -> list[str]:
    return [json.dumps([o.key, o.payload, o.record], sort_keys=True) for o in outs]


def _estimates(lf: LiveFilter, samples: Sequence[Sample], t0_ns: int) -> list[LiveEstimate]:
    out: list[LiveEstimate] = []
    for s in samples:
        t = (s.host_ns - t0_ns) * 1e-9
        if isinstance(s, DistanceSample):
            out += lf.add_distance(t, s.d_mm)
        else:
            out += lf.add_pose(t, s.q_wxyz, s.p_mm, s.valid)
    return out


def _rows(lf: LiveFilter) -> tuple[int, int]:
    return len(lf._raw.pose_t), len(lf._raw.distance_t)


# ----- wall-clock jumps ----------------------------------------------------------------------------
@pytest.mark.parametrize("jump_s", [3600.0, -3600.0], ids=["forward", "backward"])
def test_a_wall_clock_jump_changes_no_output_of_the_pipeline(
    monkeypatch: pytest.MonkeyPatch, jump_s: float
) -> None:
    """The same samples and commands give the same messages, byte for byte (t_unix_s included: it is the
    monotonic time plus the offset fixed at start), whether or not the wall clock jumps mid-stream."""
    scene = scenario("S1", 4)
    first = stream(scene, UPTIME_NS, 3.0)
    second = stream(scene, UPTIME_NS + 10 * 10**9, 5.0)
    t_cmd = UPTIME_NS + 8 * 10**9

    def session(jump: Callable[[], None]) -> tuple[list[Output], list[dict[str, Any]]]:
        p = pipeline(scene)
        outs = feed(p, first)
        replies = [p.on_command(Command("stop", {}, t_cmd))[0]]
        jump()  # between the two sessions, as NTP or a technician would
        replies.append(p.on_command(Command("start", {"mode": "localize"}, t_cmd + 1))[0])
        outs += feed(p, second[: len(second) // 2])
        jump()
        outs += feed(p, second[len(second) // 2 :])
        replies.append(p.status())
        return outs, replies

    plain_outs, plain_replies = session(lambda: None)
    clock = JumpingWallClock()
    clock.install(monkeypatch)

    def step() -> None:
        clock.jump_s += jump_s

    jumped_outs, jumped_replies = session(step)
    monkeypatch.undo()
    assert clock.jump_s == 2 * jump_s
    assert clock.reads == []  # nothing in the pipeline reads the wall clock
    assert _payloads(jumped_outs) == _payloads(plain_outs)
    assert json.dumps(jumped_replies, sort_keys=True) == json.dumps(plain_replies, sort_keys=True)
    seeds = [o.payload for o in plain_outs if o.key == "seed"]
    assert len({s["state"] for s in seeds}) >= 2  # the filter went through its states
    assert np.linalg.norm(np.asarray(seeds[-1]["position_mm"]) - scene.seed_mm) < 1.0
    for s in seeds:
        assert s["t_unix_s"] == pytest.approx(s["t_mono_s"] + 1.7e9, abs=1e-6)


def _driver_code(module: str) -> bool:
    """The drivers' reading code (the emulators stand in for devices, whose own clocks may be wall time)."""
    return module.startswith("seedloc.drivers.") and not module.endswith(".emulator")


def test_the_ndi_driver_never_reads_the_wall_clock(monkeypatch: pytest.MonkeyPatch) -> None:
    clock = JumpingWallClock(forbidden=_driver_code)
    clock.install(monkeypatch)
    with Emulator(EmulatorConfig(rate_hz=60.0)) as emu, open_url(emu.tcp_url) as dev:
        assert isinstance(dev, NdiTracker)
        samples = _collect(dev, 20)
        clock.jump_s = -3600.0
        samples += _collect(dev, 20)
        clock.jump_s = 3600.0
        samples += _collect(dev, 20)
    monkeypatch.undo()
    assert not [r for r in clock.reads if _driver_code(r[0])]
    probe = [s for s in samples if isinstance(s, PoseSample) and s.tool == "probe"]
    assert len(probe) >= 60
    assert all(b.host_ns > a.host_ns for a, b in itertools.pairwise(probe))
    assert all((b.counter - a.counter) % 2**32 >= 1 for a, b in itertools.pairwise(probe))


def test_the_probe_driver_never_reads_the_wall_clock(monkeypatch: pytest.MonkeyPatch) -> None:
    clock = JumpingWallClock(forbidden=_driver_code)
    clock.install(monkeypatch)
    with open_url("probe+emu://?scene=S1&seed=2") as dev:
        assert isinstance(dev, ProbeDevice)
        samples = _collect(dev, 15)
        clock.jump_s = 3600.0
        samples += _collect(dev, 15)
        clock.jump_s = -3600.0
        samples += _collect(dev, 15)
    monkeypatch.undo()
    assert not [r for r in clock.reads if _driver_code(r[0])]
    assert [s.counter for s in samples] == list(range(samples[0].counter, samples[0].counter + len(samples)))
    assert all(b.host_ns > a.host_ns for a, b in itertools.pairwise(samples))


def _collect(dev: Any, n: int, limit_s: float = 10.0) -> list[Sample]:
    out: list[Sample] = []
    deadline = time.monotonic() + limit_s
    while len(out) < n:
        assert time.monotonic() < deadline, f"only {len(out)} samples in {limit_s} s"
        out += dev.read(0.1)
    return out


# ----- the NDI frame counter wrap, end to end ------------------------------------------------------
SETTLE_FRAMES = 10  # 0.5 s at 20 Hz: the frame clock has seen the connect's late replies out


def test_the_ndi_frame_counter_wraps_without_a_duplicate_a_jump_or_a_step_back() -> None:
    """Driver against the emulator with the device's uint32 frame counter 3 s before the wrap: one sample
    per new frame per tool through the wrap, stamps one period per frame apart, lost frames counted only
    where frames were really skipped, and the pipeline sees nothing late."""
    rate_hz = 20.0
    with (
        Emulator(EmulatorConfig(rate_hz=rate_hz, frame0=2**32 - 60)) as emu,
        open_url(emu.tcp_url + "?tools=probe,reference") as dev,
    ):
        assert isinstance(dev, NdiTracker)
        samples: list[PoseSample] = []
        deadline = time.monotonic() + 8.0
        while time.monotonic() < deadline:
            samples += [s for s in dev.read(0.1) if isinstance(s, PoseSample)]
            frames = [s.counter for s in samples if s.tool == "probe"]
            if frames and frames[-1] < 2**31 and frames[-1] >= 15:
                break
        lost = dev.stats.extra.get("lost_frames", 0)
    scene = scenario("S1", 0)
    p = pipeline(scene)
    feed(p, list(samples))
    period_ms = 1e3 / rate_hz
    gaps = 0
    for tool in ("probe", "reference"):
        series = [s for s in samples if s.tool == tool]
        frames = [s.counter for s in series]
        assert max(frames) > 2**32 - 10 and min(frames) < 10, "did not cross the wrap"
        steps = np.array([(b - a) % 2**32 for a, b in itertools.pairwise(frames)])
        assert np.all(steps >= 1), "a frame reported twice"
        # The stamps step by the frame count times the period, across the wrap too: a wrapped counter
        # neither restarts the frame clock nor looks like a jump. (A frame lost because this shared box
        # stalled the reader for a period shows in both, and in lost_frames; on a quiet box there is none.)
        # The frame clock's offset is the smallest poll-to-frame delay seen so far, so its first stamps
        # after the connect move earlier as faster replies come (steps of 34-44 ms against 50 on a loaded
        # box, all ahead of the wrap): the steps are checked once SETTLE_FRAMES frames are in, and the wrap
        # lies well after that.
        steps_ms = np.diff([s.host_ns for s in series]) * 1e-6
        assert np.all(steps_ms > 0), "a stamp stepped back"
        wrap = int(np.argmax(np.diff(frames) < 0))
        assert wrap >= SETTLE_FRAMES + 5, (
            f"the wrap came {wrap} frames in: too early to check the stamps there"
        )
        np.testing.assert_allclose(
            steps_ms[SETTLE_FRAMES:], steps[SETTLE_FRAMES:] * period_ms, atol=0.25 * period_ms
        )
        gaps += int(np.sum(steps - 1))
    assert lost == gaps
    assert p.n_out_of_order == 0


# ----- pairing at pose times before any reading (regression) --------------------------------------
def test_pairing_at_pose_times_waits_for_the_first_reading() -> None:
    """A camera (poses slower than readings) with the probe out of range from the start: pairing at pose
    times used to index the last of no readings (IndexError on every sample, an internal error each in
    the daemon). Readings now pair at their own times; nothing pairs until a reading comes, then the
    session converges."""
    scene = scenario("S2", 1)
    lf = LiveFilter(LiveConfig(tip_mm=scene.tip_in_marker_mm, spec=quality.CAMERA_SPEC))
    assert _estimates(lf, stream(scene, 0, 3.0, in_range=False), 0) == []
    est = _estimates(lf, stream(scene, 4 * 10**9, 10.0), 0)
    assert est and np.linalg.norm(np.asarray(est[-1].position_mm) - scene.seed_mm) < 3.0


# ----- a filter left localizing while nothing pairs (regression) -----------------------------------
@pytest.mark.parametrize(("name", "tol_mm"), [("S1", 0.5), ("S2", 3.0)], ids=["reading-time", "pose-time"])
def test_a_filter_left_localizing_without_pairs_stays_bounded_and_unchanged(
    monkeypatch: pytest.MonkeyPatch, name: str, tol_mm: float
) -> None:
    """Probe out of range for minutes, then the tracker alone, then the probe alone, then back at the seed.
    The raw buffers used to keep every sample (1.5 GB a day at 60 Hz); now the stretch that no pair uses
    is dropped, and the estimates are exactly those of a filter that kept it (S1 optical, S2 a 15 Hz
    camera)."""
    scene = scenario(name, 5)
    rate = scene.tracker.rate_hz
    s = 10**9
    phases: list[Sequence[Sample]] = [
        stream(scene, 0, 6.0),
        stream(scene, 12 * s, 45.0, in_range=False),
        [x for x in stream(scene, 60 * s, 30.0) if isinstance(x, PoseSample)],
        [x for x in stream(scene, 95 * s, 30.0) if isinstance(x, DistanceSample)],
        stream(scene, 130 * s, 6.0),
    ]

    def run() -> tuple[list[LiveEstimate], list[tuple[int, int]]]:
        spec = quality.CAMERA_SPEC if name == "S2" else quality.OPTICAL_SPEC
        lf = LiveFilter(LiveConfig(tip_mm=scene.tip_in_marker_mm, spec=spec))
        est: list[LiveEstimate] = []
        rows = []
        for ph in phases:
            est += _estimates(lf, ph, 0)
            rows.append(_rows(lf))
        return est, rows

    monkeypatch.setattr(live, "_UNPAIRED_DROP_ROWS", 256)  # a shorter test than the real threshold needs
    # A session's rows, the 10 s kept, a stretch below the threshold, one check interval.
    bound = 10 * 60 + 10 * 60 + 256 + live._UNPAIRED_CHECK_EVERY + 64
    est, rows = run()
    monkeypatch.setattr(live, "_UNPAIRED_DROP_ROWS", 10**12)
    kept, kept_rows = run()
    # The same pairs and decisions, and the same positions (S2's to rounding).
    assert [(e.n_pairs, e.n_used, e.state, e.anchored) for e in est] == [
        (e.n_pairs, e.n_used, e.state, e.anchored) for e in kept
    ]
    err = np.abs(np.array([e.position_mm for e in est]) - np.array([e.position_mm for e in kept]))
    assert err.max() <= (0.0 if name == "S1" else 1e-3)
    # Without the drop every valid pose is kept (invalid ones never are: readings pair across them).
    assert kept_rows[3][0] == sum(isinstance(x, PoseSample) and x.valid for ph in phases[:4] for x in ph)
    assert kept_rows[3][0] > 0.95 * (6 + 45 + 30) * rate
    assert rows[1][0] < kept_rows[1][0] and rows[1][1] < kept_rows[1][1]
    assert all(n_p < bound and n_d < bound for n_p, n_d in rows[1:4])
    assert np.linalg.norm(np.asarray(est[-1].position_mm) - scene.seed_mm) < tol_mm
    assert est[-1].state is not live.LiveState.DIVERGED
    first = next(e.n_pairs for e in reversed(est) if e.t_s < 12.0)
    assert est[-1].n_pairs > first  # the session went on with the pairs from before


# ----- a simulated day -----------------------------------------------------------------------------
def test_a_simulated_day_of_sessions_at_100_days_of_uptime() -> None:
    """A session every three hours of a day (start, a short scan, stop, idle streaming) from 100 days of
    uptime: every session's estimate is right, the buffers are the same size each time, and wall time is
    monotonic time plus the offset fixed at start. (benchmarks/day.py runs the full-length day.)"""
    p = pipeline(scenario("S1", 0))
    sizes = []
    seq = 0
    for hour in range(0, 24, 3):
        scene = scenario("S1", hour)
        t0 = UPTIME_NS + hour * HOUR_NS
        p.on_command(Command("start", {"mode": "localize"}, t0))
        session = stream(scene, t0 + 10**9, 5.0)
        outs = feed(p, session)
        seeds = [o.payload for o in outs if o.key == "seed"]
        assert seeds and seeds[0]["seq"] == seq + 1
        seq = seeds[-1]["seq"]
        rows = live_rows(p)
        assert rows is not None
        # This session's valid poses and readings, nothing of an earlier one
        assert rows[0] == sum(isinstance(s, PoseSample) and s.valid for s in session)
        sizes.append(rows[1])
        reply, _ = p.on_command(Command("stop", {}, t0 + 7 * 10**9))
        est = reply["estimate"]
        assert np.linalg.norm(np.asarray(est["position_mm"]) - scene.seed_mm) < 1.0, hour
        assert est["t_mono_s"] == pytest.approx((t0 + 6 * 10**9) * 1e-9, abs=0.1)
        assert est["t_unix_s"] - est["t_mono_s"] == pytest.approx(1.7e9, abs=1e-5)
        assert p.state == "idle"
        # Idle: the tracker keeps streaming with the probe out of view; nothing is kept.
        idle = [
            dataclasses.replace(s, status=PoseStatus.MISSING)
            for s in stream(scene, t0 + 10 * 10**9, 3.0)
            if isinstance(s, PoseSample)
        ]
        feed(p, idle)
        assert p.status()["buffered"] == {"poses": 0, "distances": 0}
        assert p.n_out_of_order == 0
    assert len(set(sizes)) == 1  # the same readings every session: nothing carried over


def live_rows(p: Pipeline) -> tuple[int, int] | None:
    return None if p.live is None else _rows(p.live)


@pytest.fixture(autouse=True)
def _no_wall_clock_left_patched() -> Iterator[None]:
    real = time.time, time.time_ns
    yield
    assert (time.time, time.time_ns) == real
