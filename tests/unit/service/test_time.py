"""Time (issue 8): wall-clock jumps, the NDI uint32 frame wrap, and a simulated day without drift.

The pipeline and the drivers run on the monotonic clock only; the wall clock enters once, as the offset
fixed at start. These tests prove it by making time.time jump (and, in the drivers, by making it fail) and
by running far past a realistic uptime.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from seedloc.drivers.scene import Scene, scenario
from seedloc.estimator import live, quality
from seedloc.estimator.live import LiveConfig, LiveEstimate, LiveFilter
from seedloc.estimator.samples import DistanceSample, PoseSample, PoseStatus
from seedloc.service.config import parse_config
from seedloc.service.pipeline import Calibration, Output, Pipeline

UPTIME_NS = 100 * 86_400 * 10**9  # a host up for 100 days: host_ns ~ 8.6e15, t_s ~ 8.6e6
HOUR_NS = 3600 * 10**9

Sample = PoseSample | DistanceSample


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
    return [s for _, _, s in out]  # fmt: skip


def feed(p: Pipeline, samples: list[Sample]) -> list[Output]:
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


def _estimates(lf: LiveFilter, samples: list[Sample], t0_ns: int) -> list[LiveEstimate]:
    out: list[LiveEstimate] = []
    for s in samples:
        t = (s.host_ns - t0_ns) * 1e-9
        if isinstance(s, DistanceSample):
            out += lf.add_distance(t, s.d_mm)
        else:
            out += lf.add_pose(t, s.q_wxyz, s.p_mm, s.valid)
    return out


def _rows(lf: LiveFilter) -> tuple[int, int]:
    return lf._pt.n, lf._dt.n


# ----- pairing at pose times before any reading (regression) --------------------------------------
def test_pairing_at_pose_times_waits_for_the_first_reading() -> None:
    """A camera (poses slower than readings: pairing at pose times) with the probe out of range from the
    start: pair_at_poses used to index the last of no readings (IndexError on every sample, an internal
    error each in the daemon). Now nothing pairs until a reading comes, then the session converges."""
    scene = scenario("S2", 1)
    lf = LiveFilter(LiveConfig(tip_mm=scene.tip_in_marker_mm, spec=quality.CAMERA_SPEC))
    assert _estimates(lf, stream(scene, 0, 3.0, in_range=False), 0) == []
    assert lf._at_poses is True
    est = _estimates(lf, stream(scene, 4 * 10**9, 10.0), 0)
    assert est and np.linalg.norm(np.asarray(est[-1].position_mm) - scene.seed_mm) < 3.0


# ----- a filter left localizing while nothing pairs (regression) -----------------------------------
@pytest.mark.parametrize(("name", "tol_mm"), [("S1", 0.5), ("S2", 3.0)], ids=["reading-time", "pose-time"])
def test_a_filter_left_localizing_without_pairs_stays_bounded_and_unchanged(
    monkeypatch: pytest.MonkeyPatch, name: str, tol_mm: float
) -> None:
    """Probe out of range for minutes, then the tracker alone, then the probe alone, then back at the seed.
    The raw buffers used to keep every sample (1.5 GB a day at 60 Hz); now the stretch that no pair uses
    is dropped, and the estimates are exactly those of a filter that kept it. S1 pairs at reading times,
    S2 (a 15 Hz camera) at pose times."""
    scene = scenario(name, 5)
    rate = scene.tracker.rate_hz
    s = 10**9
    phases = [
        stream(scene, 0, 10.0),
        stream(scene, 12 * s, 100.0, in_range=False),
        [x for x in stream(scene, 115 * s, 60.0) if isinstance(x, PoseSample)],
        [x for x in stream(scene, 180 * s, 60.0) if isinstance(x, DistanceSample)],
        stream(scene, 245 * s, 10.0),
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

    monkeypatch.setattr(live, "_UNPAIRED_DROP_ROWS", 1024)  # a shorter test than the real threshold needs
    # A session's rows, the 10 s kept, a stretch below the threshold, one check interval.
    bound = 10 * 60 + 10 * 60 + 1024 + live._UNPAIRED_CHECK_EVERY + 64
    est, rows = run()
    monkeypatch.setattr(live, "_UNPAIRED_DROP_ROWS", 10**12)
    kept, kept_rows = run()
    # The same pairs and decisions; pairing at pose times sums readings cumulatively, so the positions
    # agree to rounding there (bit for bit at reading times).
    assert [(e.n_pairs, e.n_used, e.state, e.anchored) for e in est] == [
        (e.n_pairs, e.n_used, e.state, e.anchored) for e in kept
    ]
    err = np.abs(np.array([e.position_mm for e in est]) - np.array([e.position_mm for e in kept]))
    assert err.max() <= (0.0 if name == "S1" else 1e-3)
    assert kept_rows[3][0] == (10 + 100 + 60) * rate  # without the drop: every pose kept
    assert rows[1][0] < kept_rows[1][0] and rows[1][1] < kept_rows[1][1]
    assert all(n_p < bound and n_d < bound for n_p, n_d in rows[1:4])
    assert np.linalg.norm(np.asarray(est[-1].position_mm) - scene.seed_mm) < tol_mm
    assert est[-1].state is not live.LiveState.DIVERGED
    first = next(e.n_pairs for e in reversed(est) if e.t_s < 12.0)
    assert est[-1].n_pairs > first  # the session went on with the pairs from before


@pytest.fixture(autouse=True)
def _no_wall_clock_left_patched() -> Iterator[None]:
    real = time.time, time.time_ns
    yield
    assert (time.time, time.time_ns) == real
