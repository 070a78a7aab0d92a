"""The live filter: an EKF over the seed, re-anchored by a robust batch solve over everything so far.

A range-only EKF on its own is biased and overconfident, and a χ² gate on its own covariance locks out
good data (reference/estimation.md §2). So the EKF (filterpy, 3 states, tip fixed) only carries the
estimate between re-anchors: every `reanchor_every` pairs or `reanchor_period_s`, a warm-started robust
MAP batch over all pairs (prior: the first reading's guess) resets its state and covariance. Gating uses
that batch covariance and the batch's robust scale, and a long run of rejections forces a re-anchor, so
good data is never locked out. What is published (position from the filter, covariance from the last
anchor) is what the batch can defend.

Tracking mode follows a seed that moves with tissue: random-walk process noise in the EKF, and the batch
runs over a sliding window with a constant-velocity seed; a step (tissue pushed) is detected from the
recent residuals and restarts the window.

The filter is pure: no clock, no threads. It consumes samples in arrival order (`add_pose`,
`add_distance`) and returns the estimates those samples produced, so a replay of the same samples gives
the same estimates.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from numpy.typing import NDArray

from seedloc.estimator import quality, solve
from seedloc.estimator.geometry import quat_to_matrix_one
from seedloc.estimator.quality import NoiseSpec, StopRule
from seedloc.estimator.sync import DistanceTrack, Pairs, PoseTrack, pair_streams

FloatArray = NDArray[np.float64]


class LiveState(enum.Enum):
    INITIALISING = "initialising"
    CONVERGING = "converging"
    CONVERGED = "converged"
    DIVERGED = "diverged"


@dataclass(frozen=True)
class LiveConfig:
    tip_mm: tuple[float, float, float]
    spec: NoiseSpec = field(default_factory=NoiseSpec)
    time_offset_s: float = 0.0
    tracking: bool = False
    reanchor_every: int = 10
    reanchor_period_s: float = 0.25
    init_sd_mm: float = 15.0
    gate_k: float = 3.0
    max_consecutive_rejects: int = 30
    max_gap_s: float = 0.1
    stop_rule: StopRule = field(default_factory=StopRule)
    process_noise_mm_per_sqrt_s: float = 0.5  # tracking: random walk of the seed
    tracking_window_s: float = 15.0
    step_window_s: float = 0.5  # tracking: residuals over this span reveal a step...
    step_sd_mm: float = 8.0  # prior widening across a detected step
    step_rms: float = 2.0  # ...when their normalised RMS exceeds this twice running (χ²₂₂ > 88: not noise)
    time_offset_sd_s: float = 0.1  # τ's prior around time_offset_s
    tau_period_s: float = 2.0  # τ is re-estimated at an anchor this often...
    tau_window_s: float = 30.0  # ...over the readings of this last span (bounded cost, conservative σ_τ)...
    tau_step_s: float = 0.01  # ...moving at most 3× this at a time...
    tau_repair_s: float = (
        0.002  # ...and moved (every reading re-paired) when off by more than this and its sd
    )
    min_tau_pairs: int = 100  # τ and the noise are learned once this many pairs exist
    noise_period_s: float = 2.0  # the noise components are re-learned from the anchor this often
    min_pairs: int = 10
    max_pairs: int = 20_000  # the batch keeps the newest this many (7 min at 45 Hz): bounded cost and memory
    young_pairs: int = 300  # below this many pairs every anchor also tries fresh starts
    stop_min_pairs: int = 150  # stop-ready also needs this much data (~3 s): early basins can look tight
    velocity_sd_mm_s: float = 1.0  # tracking: prior on the seed's drift speed

    def __post_init__(self) -> None:
        if len(self.tip_mm) != 3 or not all(np.isfinite(self.tip_mm)):
            raise ValueError("tip_mm must be three finite numbers")
        if self.reanchor_every < 1 or self.reanchor_period_s <= 0:
            raise ValueError("reanchor_every must be >= 1 and reanchor_period_s > 0")
        if abs(self.time_offset_s) > 1.0:
            raise ValueError("time_offset_s must be within ±1 s")
        if not self.time_offset_sd_s > 0:
            raise ValueError("time_offset_sd_s must be > 0")


@dataclass(frozen=True)
class Guidance:
    """Where to move the probe next: seed -> probe direction to visit, the weak axis, uncovered cells."""

    move_toward: tuple[float, float, float]
    weak_axis: tuple[float, float, float]
    uncovered_cells: tuple[int, ...]


@dataclass(frozen=True)
class LiveEstimate:
    t_s: float
    position_mm: tuple[float, float, float]
    covariance_mm2: tuple[tuple[float, float, float], ...]
    r95_mm: float
    weak_axis: tuple[float, float, float]
    state: LiveState
    stop_ready: bool
    n_pairs: int
    n_used: int
    n_rejected: int
    n_gated: int
    residual_rms_mm: float
    residual_ratio: float
    gdop: float
    cond: float
    coverage: int
    cells: tuple[int, ...]
    time_offset_s: float
    anchored: bool
    guidance: Guidance | None
    time_offset_sd_s: float = float("nan")
    time_offset_identified: bool = False

    def as_dict(self) -> dict[str, object]:
        """JSON-ready; a figure that is not defined yet (NaN, infinite) is None."""
        return {k: _finite_or_none(v) for k, v in self._raw_dict().items()}

    def _raw_dict(self) -> dict[str, object]:
        return {
            "t_s": self.t_s,
            "position_mm": list(self.position_mm),
            "covariance_mm2": [list(r) for r in self.covariance_mm2],
            "r95_mm": self.r95_mm,
            "weak_axis": list(self.weak_axis),
            "state": self.state.value,
            "stop_ready": self.stop_ready,
            "n_pairs": self.n_pairs,
            "n_used": self.n_used,
            "n_rejected": self.n_rejected,
            "n_gated": self.n_gated,
            "residual_rms_mm": self.residual_rms_mm,
            "residual_ratio": self.residual_ratio,
            "gdop": self.gdop,
            "cond": self.cond,
            "coverage": self.coverage,
            "time_offset_s": self.time_offset_s,
            "time_offset_sd_s": self.time_offset_sd_s,
            "time_offset_identified": self.time_offset_identified,
        }


def _finite_or_none(v: object) -> object:
    if isinstance(v, float) and not np.isfinite(v):
        return None
    return v


class _Grow:
    """A growable float array (amortised O(1) append, views without copies)."""

    def __init__(self, width: tuple[int, ...]) -> None:
        self._a = np.empty((64, *width))
        self.n = 0

    def append(self, row: FloatArray | float) -> None:
        if self.n == len(self._a):
            self._a = np.concatenate([self._a, np.empty_like(self._a)])
        self._a[self.n] = row
        self.n += 1

    def extend(self, rows: FloatArray) -> None:
        need = self.n + len(rows)
        if need > len(self._a):
            grown = np.empty((max(need, 2 * len(self._a)), *self._a.shape[1:]))
            grown[: self.n] = self._a[: self.n]
            self._a = grown
        self._a[self.n : need] = rows
        self.n = need

    @property
    def view(self) -> FloatArray:
        return self._a[: self.n]

    def drop_first(self, k: int) -> None:
        """Forget the oldest k rows (bounded memory for an always-on filter)."""
        if k <= 0:
            return
        keep = self._a[k : self.n].copy()
        self._a = np.empty((max(64, 2 * len(keep)), *self._a.shape[1:]))
        self._a[: len(keep)] = keep
        self.n = len(keep)

    def drop_range(self, a: int, b: int) -> None:
        """Forget rows a..b-1, keeping the order of the rest."""
        if b <= a:
            return
        self._a[a : self.n - (b - a)] = self._a[b : self.n].copy()
        self.n -= b - a


# Raw samples older than this (newest sample's time minus it) that no pair uses can never pair: one stream
# would have stalled for longer than τ (≤ 1 s) plus the pairing gap. Checked every so many samples and
# dropped in stretches of at least _UNPAIRED_DROP_ROWS (a copy of the buffers is the cost).
_UNPAIRED_KEEP_S = 10.0
_UNPAIRED_CHECK_EVERY = 512
_UNPAIRED_DROP_ROWS = 4096


NOISE_MAX_R95_MM = 2.0  # the noise is learned from anchors at most this uncertain (LiveFilter._learn_noise)


def _moved(i: int, a: int, b: int) -> int:
    """Where row index i is once rows a..b-1 are gone."""
    return i if i < a else (a if i < b else i - (b - a))


def _vec(a: FloatArray) -> tuple[float, float, float]:
    return (float(a[0]), float(a[1]), float(a[2]))


def guidance_for(cov: FloatArray, cells: NDArray[np.int64], u: FloatArray) -> Guidance:
    """Suggest visiting the uncovered cell whose direction best crosses the weak axis."""
    weak = quality.weak_axis(cov)
    d = -u
    m = np.abs(d).mean(axis=0) * np.sign(d.sum(axis=0) + 1e-12)
    up = m / max(float(np.linalg.norm(m)), 1e-12)
    uncovered = [i for i in range(quality.N_CELLS) if cells[i] < 5]
    ref = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(up, ref)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    best, best_score = up, -1.0
    for i in uncovered or range(quality.N_CELLS):
        ring, sector = divmod(i, 5)
        c = 1.0 - (ring + 0.5) / 4.0
        az = (sector + 0.5) / 5.0 * 2 * np.pi
        s = np.sqrt(max(1.0 - c * c, 0.0))
        direction = c * up + s * (np.cos(az) * e1 + np.sin(az) * e2)
        score = abs(float(direction @ weak))
        if score > best_score:
            best, best_score = direction, score
    return Guidance(_vec(best), _vec(weak), tuple(uncovered))


class LiveFilter:
    """See the module docstring. Not thread-safe: one pipeline thread owns it."""

    def __init__(self, config: LiveConfig) -> None:
        self.cfg = config
        self.tip = np.asarray(config.tip_mm, dtype=float)
        self.opts = solve.SolveOptions(
            spec=config.spec, time_offset_s=config.time_offset_s, max_gap_s=config.max_gap_s
        )
        self.reset()

    # ----- public ------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget everything (new acquisition), keep the configuration."""
        self.tau = self.cfg.time_offset_s
        self._pt, self._pq, self._pp, self._pR = _Grow(()), _Grow((4,)), _Grow((3,)), _Grow((3, 3))
        self._pcp, self._pcr = _Grow((3, 3)), _Grow((3, 3))
        self._dt, self._dd = _Grow(()), _Grow(())
        self._next_dist = 0  # first distance not yet paired (distance-time pairing)
        self._since_unpaired_check = 0
        self._pairs: list[Pairs] = []
        self._tips, self._sigs = _Grow((3,)), _Grow((3, 3))
        self._n_pairs = 0
        self._n_no_pose = 0
        self._ekf: ExtendedKalmanFilter | None = None
        self._prior: tuple[FloatArray, FloatArray | float] | None = None
        self._batch_cov: FloatArray | None = None
        self._batch_scale = 1.0
        self._since_anchor = 0
        self._anchors = 0
        self._last_anchor_t = -np.inf
        self.spec = self.cfg.spec  # the noise in use: configured, then learned from the anchors
        self._noise_learned_t = -np.inf
        self.tau_sd = self.cfg.time_offset_sd_s
        self._tau_identified = False
        self._tau_stepped_t = -np.inf
        self._tau_gain = np.zeros(3)  # ∂seed/∂τ (mm/s) from the last τ step
        self._eiv_shift = np.zeros(3)  # how far the EIV correction moved the seed at the last learning
        self._window_start_t = -np.inf
        self._step_suspect = False
        self._anchor_x: tuple[FloatArray, FloatArray, float] | None = None
        self._history: list[tuple[float, FloatArray, FloatArray, FloatArray]] = []
        self._step_at: float | None = None
        self._velocity = np.zeros(3)
        self._consecutive_rejects = 0
        self._n_gated = 0
        self._last_t = -np.inf
        self._last: LiveEstimate | None = None
        self._anchor_view: _AnchorView | None = None

    @property
    def estimate(self) -> LiveEstimate | None:
        return self._last

    def add_pose(
        self,
        t_s: float,
        q_wxyz: FloatArray | tuple[float, ...],
        p_mm: FloatArray | tuple[float, ...],
        valid: bool = True,
        cov_p_mm2: FloatArray | Sequence[Sequence[float]] | None = None,
        cov_r_rad2: FloatArray | Sequence[Sequence[float]] | None = None,
    ) -> list[LiveEstimate]:
        """A pose of the probe marker at its (latency-corrected) time; returns the estimates it completed.

        cov_p_mm2 / cov_r_rad2: the pose's own covariance (a camera measures it per frame); None means the
        configured tracker spec.
        """
        if self._pt.n and t_s < self._pt.view[-1]:
            raise ValueError(f"pose time {t_s} is earlier than the previous pose {self._pt.view[-1]}")
        q = np.asarray(q_wxyz, dtype=float)
        if not (valid and float(np.linalg.norm(q)) > 1e-9):
            # Not kept: a reading pairs across a dropped frame, between the valid poses either side within
            # max_gap_s, as the batch does (PoseTrack.valid_only).
            return []
        self._pt.append(t_s)
        qn = q / np.linalg.norm(q)
        self._pq.append(qn)
        self._pR.append(quat_to_matrix_one(qn))
        self._pp.append(np.asarray(p_mm, dtype=float))
        self._pcp.append(self.cfg.spec.cov_p_mm2 if cov_p_mm2 is None else np.asarray(cov_p_mm2, dtype=float))
        self._pcr.append(
            self.cfg.spec.cov_r_rad2 if cov_r_rad2 is None else np.asarray(cov_r_rad2, dtype=float)
        )
        self._check_unpaired()
        return self._advance()

    def add_distance(self, t_s: float, d_mm: float | None) -> list[LiveEstimate]:
        """A probe reading at its host time (None: no reading); returns the estimates it completed."""
        if self._dt.n and t_s < self._dt.view[-1]:
            raise ValueError(f"distance time {t_s} is earlier than the previous reading {self._dt.view[-1]}")
        if d_mm is not None and not (np.isfinite(d_mm) and d_mm >= 0):
            raise ValueError(f"distance must be finite and >= 0, got {d_mm}")
        self._dt.append(t_s)
        self._dd.append(np.nan if d_mm is None else float(d_mm))
        self._check_unpaired()
        return self._advance()

    def _check_unpaired(self) -> None:
        self._since_unpaired_check += 1
        if self._since_unpaired_check >= _UNPAIRED_CHECK_EVERY:
            self._since_unpaired_check = 0
            self._drop_unpaired()

    def _drop_unpaired(self) -> None:
        """Forget the raw samples between the newest pair and the last _UNPAIRED_KEEP_S.

        _trim bounds the buffers by the pairs kept, but only runs when pairs arrive: a filter left
        localizing with the probe out of range or out of view (or one device unplugged) would otherwise
        keep every pose and reading, ~1.5 GB a day at 60 Hz. Pairs index the raw rows before the
        dropped stretch only, so no index moves but the next-to-pair cursors.
        """
        n_p, n_d = self._pt.n, self._dt.n
        newest = max(self._pt.view[-1] if n_p else -np.inf, self._dt.view[-1] if n_d else -np.inf)
        cut = newest - _UNPAIRED_KEEP_S
        a_p = a_d = 0
        last = next((p for p in reversed(self._pairs) if len(p)), None)
        if last is not None:
            a_p = int(max(last.bracket.max() + 2, last.nearest.max() + 1))
            a_d = int(last.index.max()) + 1
            # A τ step re-pairs at up to τ ± 3 steps: keep the samples just past the newest pair it may use.
            reach = 3 * self.cfg.tau_step_s + self.cfg.max_gap_s
            a_p = max(a_p, int(np.searchsorted(self._pt.view, self._pt.view[a_p - 1] + reach, side="right")))
            a_d = max(a_d, int(np.searchsorted(self._dt.view, self._dt.view[a_d - 1] + reach, side="right")))
        b_p = min(int(np.searchsorted(self._pt.view, cut, side="left")), n_p - 32)
        b_d = min(int(np.searchsorted(self._dt.view, cut, side="left")), n_d - 32)
        if b_p - a_p < _UNPAIRED_DROP_ROWS and b_d - a_d < _UNPAIRED_DROP_ROWS:
            return
        if b_p > a_p:
            for g in (self._pt, self._pq, self._pp, self._pR, self._pcp, self._pcr):
                g.drop_range(a_p, b_p)
        if b_d > a_d:
            self._dt.drop_range(a_d, b_d)
            self._dd.drop_range(a_d, b_d)
            self._next_dist = _moved(self._next_dist, a_d, b_d)

    # ----- pairing -----------------------------------------------------------------------------------
    def _tracks(self) -> tuple[PoseTrack, DistanceTrack]:
        # Times were checked on arrival, so the tracks are built without re-validating them.
        poses = object.__new__(PoseTrack)
        for name, value in (
            ("t_s", self._pt.view), ("q_wxyz", self._pq.view), ("p_mm", self._pp.view),
            ("valid", np.ones(self._pt.n, dtype=bool)), ("cov_p_mm2", self._pcp.view), ("cov_r_rad2", self._pcr.view),
            ("_R_cache", self._pR.view),  # rotations are kept as they arrive
        ):  # fmt: skip
            object.__setattr__(poses, name, value)
        return poses, DistanceTrack(self._dt.view, self._dd.view)

    def _advance(self) -> list[LiveEstimate]:
        if self._pt.n < 2 or self._dt.n < 2:
            return []
        if self._next_dist >= self._dt.n or self._dt.view[self._next_dist] > self._pt.view[-1] + self.tau:
            return []  # nothing new can be paired yet: skip building the tracks
        poses, dists = self._tracks()
        new = self._pairs_ready(poses, dists)
        if len(new) == 0:
            return []
        tips = new.tips(self.tip)
        learned = self._noise_learned_t > -np.inf  # learned noise replaces the per-pose covariances
        cov_p = None if learned else new.cov_p_mm2
        cov_r = None if learned else new.cov_r_rad2
        if len(new) == 1:  # the same Σ = Σp + [Rt]× Σr [Rt]×ᵀ as quality.tip_covariance, on 3×3 arrays
            lx, ly, lz = new.R[0] @ self.tip
            k = np.array([[0.0, -lz, ly], [lz, 0.0, -lx], [-ly, lx, 0.0]])
            cp = self.spec.cov_p_mm2 if cov_p is None else cov_p[0]
            cr = self.spec.cov_r_rad2 if cov_r is None else cov_r[0]
            sigs = ((cp + k @ cr @ k.T) * new.noise_gain[0])[None]
        else:
            sigs = quality.tip_covariance(new.R, self.tip, self.spec, cov_p, cov_r)
            sigs = sigs * new.noise_gain[:, None, None]
        out = []
        for i in range(len(new)):
            self._tips.append(tips[i])
            self._sigs.append(sigs[i])
            est = self._update(new.subset(np.array([i])), tips[i], sigs[i])
            if est is not None:
                out.append(est)
        return out

    def _pairs_ready(self, poses: PoseTrack, dists: DistanceTrack) -> Pairs:
        """Every reading pairs with the pose interpolated at its time, as in the batch (solve._Model): a
        reading is final once a pose at or after its corrected time exists."""
        horizon = poses.t_s[-1] + self.tau
        last = int(np.searchsorted(dists.t_s, horizon, side="right"))
        if last <= self._next_dist:
            return _empty_pairs()
        if last == self._next_dist + 1:  # the usual case: one reading at a time, without array set-up
            pair = self._pair_one(poses, dists, self._next_dist)
            self._next_dist = last
            return pair
        sub = DistanceTrack(dists.t_s[self._next_dist : last], dists.d_mm[self._next_dist : last])
        pairs, stats = pair_streams(poses, sub, self.tau, self.cfg.max_gap_s)
        pairs = Pairs(
            pairs.t_s, pairs.d_mm, pairs.R, pairs.p_mm, pairs.index + self._next_dist, pairs.bracket,
            pairs.nearest, pairs.cov_p_mm2, pairs.cov_r_rad2, pairs.noise_gain, pairs.d_gain, pairs.d_slope,
        )  # fmt: skip
        self._n_no_pose += stats.n_no_pose
        self._next_dist = last
        return pairs

    def _pair_one(self, poses: PoseTrack, dists: DistanceTrack, k: int) -> Pairs:
        """sync.pair_streams for the single reading k (same rule: slerp-free tip blend, gap, validity)."""
        d = float(dists.d_mm[k])
        if math.isnan(d):  # no reading
            return _empty_pairs()
        tq = float(dists.t_s[k]) - self.tau
        t = poses.t_s
        i0 = min(max(int(np.searchsorted(t, tq, side="right")) - 1, 0), len(t) - 2)
        dt = float(t[i0 + 1] - t[i0])
        w = (tq - float(t[i0])) / dt if dt > 0 else 0.0
        if not (0.0 <= w <= 1.0 and dt <= self.cfg.max_gap_s and poses.valid[i0] and poses.valid[i0 + 1]):
            self._n_no_pose += 1
            return _empty_pairs()
        if i0 >= 1 and i0 + 2 < len(t):  # the poses a cubic needs have come (after a re-pairing, mostly)
            r, p, gain = poses.blend(np.array([i0]), np.array([w]))
        else:  # the usual case, the newest reading: linear, as PoseTrack.tip_weights does at the track's end
            r = ((1.0 - w) * poses.R[i0] + w * poses.R[i0 + 1])[None]
            p = ((1.0 - w) * poses.p_mm[i0] + w * poses.p_mm[i0 + 1])[None]
            gain = np.array([(1.0 - w) ** 2 + w * w])
        near = i0 if w < 0.5 else i0 + 1
        one = np.ones(1)
        idx = np.array([k], dtype=np.int64)
        cp = None if poses.cov_p_mm2 is None else poses.cov_p_mm2[near][None]
        cr = None if poses.cov_r_rad2 is None else poses.cov_r_rad2[near][None]
        return Pairs(np.array([tq]), np.array([d]), r, p, idx, np.array([i0], dtype=np.int64),
                     np.array([near], dtype=np.int64), cp, cr, gain, one, 0.0 * one)  # fmt: skip

    # ----- filtering ---------------------------------------------------------------------------------
    def _range_model(
        self, x: FloatArray, pair: Pairs, q: FloatArray, sig: FloatArray
    ) -> tuple[float, FloatArray, float]:
        """The newest reading's predicted range, line of sight and variance (solve.range_model, as it comes)."""
        rm = solve.range_model(
            (x - q)[None, :], sig[None], np.array([np.trace(sig)]), self.spec.sigma_d_mm, pair.d_gain[:1],
            1.0, self.opts.eiv, smooth_n=1,
        )  # fmt: skip
        return float(rm.pred[0]), rm.u[0], float(rm.var[0])

    def _update(self, pair: Pairs, q: FloatArray, sig: FloatArray) -> LiveEstimate | None:
        t = float(pair.t_s[0])
        self._pairs.append(pair)
        self._n_pairs += 1
        d = float(pair.d_mm[0])
        if self._ekf is None:
            axis = pair.R[0] @ (self.tip / np.linalg.norm(self.tip))
            s0 = q + d * axis
            self._prior = (s0, self.cfg.init_sd_mm)
            ekf = ExtendedKalmanFilter(dim_x=3, dim_z=1)
            ekf.x = s0.reshape(3, 1)
            ekf.P = np.eye(3) * self.cfg.init_sd_mm**2
            ekf.F = np.eye(3)
            ekf.Q = np.zeros((3, 3))
            self._ekf = ekf
            self._last_t = t
            return self._publish(t, anchored=False)
        ekf = self._ekf
        if self.cfg.tracking:
            dt = max(t - self._last_t, 0.0)
            ekf.x = ekf.x + (self._velocity * dt).reshape(3, 1)
            ekf.Q = np.eye(3) * self.cfg.process_noise_mm_per_sqrt_s**2 * dt
            ekf.predict()
        self._last_t = t
        x = ekf.x[:, 0]
        h, u, var = self._range_model(x, pair, q, sig)
        y = d - h
        gated = False
        if self._batch_cov is not None:
            s_batch = float(u @ self._batch_cov @ u) + var * self._batch_scale**2
            gated = y * y > (self.cfg.gate_k**2) * s_batch
        if gated:
            self._n_gated += 1
            self._consecutive_rejects += 1
        else:
            self._consecutive_rejects = 0
            hj = u.reshape(1, 3)
            ekf.update(np.array([[d]]), lambda _x: hj, lambda _x: np.array([[h]]), R=var)
        self._since_anchor += 1
        due = (
            self._since_anchor >= self.cfg.reanchor_every
            or t - self._last_anchor_t >= self.cfg.reanchor_period_s
            or self._consecutive_rejects >= self.cfg.max_consecutive_rejects
        )
        if due and self._n_pairs >= self.cfg.min_pairs:
            self._reanchor(t)
            return self._publish(t, anchored=True)
        return self._publish(t, anchored=False)

    def _all_pairs(self) -> Pairs:
        if len(self._pairs) > 1:
            merged = _concat(self._pairs)
            self._pairs = [merged]
        return self._pairs[0]

    def _trim(self) -> None:
        """Keep the newest ~max_pairs pairs and the raw samples they (and the pending readings) need.

        An always-on daemon would otherwise re-solve an ever-growing batch. A static seed is known to far
        better than the systematic floor long before max_pairs; in tracking mode the window is shorter.
        """
        pairs = self._all_pairs()
        if len(pairs) <= self.cfg.max_pairs:
            return
        drop = len(pairs) - int(0.9 * self.cfg.max_pairs)
        pairs = pairs.subset(np.arange(drop, len(pairs)))
        k = int(pairs.bracket.min())  # the oldest pose a kept pair (or a later reading) uses
        t_from = self._pt.view[k] + self.tau - 1.0
        j = int(np.searchsorted(self._dt.view, t_from, side="left"))
        j = min(j, self._next_dist, int(pairs.index.min()))
        pairs = dataclasses.replace(
            pairs,
            index=pairs.index - j,
            bracket=pairs.bracket - k,
            nearest=pairs.nearest - k,
        )
        for g in (self._pt, self._pq, self._pp, self._pR, self._pcp, self._pcr):
            g.drop_first(k)
        self._dt.drop_first(j)
        self._dd.drop_first(j)
        self._tips.drop_first(drop)
        self._sigs.drop_first(drop)
        self._next_dist -= j
        self._pairs = [pairs]

    def _reanchor(self, t: float) -> None:
        assert self._ekf is not None
        assert self._prior is not None
        self._trim()
        pairs = self._all_pairs()
        tips, sigs = self._tips.view, self._sigs.view
        prior: tuple[FloatArray, FloatArray | float] | None = self._prior
        t_ref = None
        if self.cfg.tracking:
            self._detect_step(pairs, t)
            start = max(self._window_start_t, t - self.cfg.tracking_window_s)
            keep = pairs.t_s >= start
            pairs, tips, sigs = pairs.subset(keep), tips[keep], sigs[keep]
            t_ref = t
            prior = self._window_prior(start, t)
        model = solve.PairModel(
            pairs, self.tip, self.opts, prior=prior, velocity_t_ref=t_ref,
            velocity_sd_mm_s=self.cfg.velocity_sd_mm_s, tips_mm=tips, sig_tip=sigs,
        )  # fmt: skip
        x0 = self._ekf.x[:, 0]
        if t_ref is not None:
            x0 = np.r_[x0, self._velocity]
        if len(pairs) < self.cfg.min_pairs:
            return
        # Warm start: the robust scale of the last anchor is held for the solve and re-estimated after.
        warm = self._batch_cov is not None and self._n_pairs >= self.cfg.young_pairs
        fit = solve.solve_pairs(model, x0, max_iter=1 if warm else 12, scale=self._batch_scale if warm else None,
                                eiv_steps=1 if warm else 3)  # fmt: skip
        self._anchors += 1
        # While young, every anchor also tries fresh starts (two more solves, on few pairs): skipping some
        # let a wrong early basin through as stop-ready (S1 seed 13: 20 mm off at r95 0.7 mm, 1.8 s in).
        if not warm or not self._in_front(fit.x[:3], pairs, tips):
            fit = self._best_start(model, pairs, tips, fit, t_ref)
        if not np.all(np.isfinite(fit.x)):
            return
        bad = self._bad_poses(pairs, fit) if t_ref is None else np.zeros(0, dtype=np.int64)
        n_gated_out = 0
        if len(bad):
            # A gross pose error spoils every reading interpolated from it, some by little enough to pass
            # as inliers and all biased the same way: leave them out, as the batch does (solve._gate_poses).
            uses = pairs.bracket[:, None] + np.arange(-1, 3)  # the poses a tip may be interpolated from
            keep = np.asarray(~np.isin(uses, bad).any(axis=1))
            if keep.sum() < self.cfg.min_tau_pairs:  # most of it "bad": the fit is what is wrong
                return
            n_gated_out = int((~keep).sum())
            pairs, tips, sigs = pairs.subset(keep), tips[keep], sigs[keep]
            model = solve.PairModel(pairs, self.tip, self.opts, prior=prior, tips_mm=tips, sig_tip=sigs)
            fit = solve.solve_pairs(model, fit.x, max_iter=2 if warm else 12, scale=fit.scale)
            if not np.all(np.isfinite(fit.x)):
                return
        if self._learn_noise(t, fit, pairs) and self.opts.eiv:
            # As the batch (solve._final): the EIV correction is known to within EIV_REL_SD of its shift.
            m0 = solve.PairModel(pairs, self.tip, dataclasses.replace(self.opts, eiv=False), prior=prior,
                                 tips_mm=tips, sig_tip=sigs)  # fmt: skip
            self._eiv_shift = fit.x[:3] - solve.solve_pairs(m0, fit.x, max_iter=4, scale=fit.scale).x[:3]
        x_anchor = self._step_time_offset(t, fit, bad)
        self._ekf.x = x_anchor.reshape(3, 1).copy()
        # Marginal over τ (the seed moves by ∂s/∂τ for every second τ is off) and over the EIV correction.
        cov = (
            fit.cov[:3, :3]
            + np.outer(self._tau_gain, self._tau_gain) * self.tau_sd**2
            + solve.EIV_REL_SD**2 * np.outer(self._eiv_shift, self._eiv_shift)
        )
        cov = 0.5 * (cov + cov.T)
        self._ekf.P = cov.copy()
        self._batch_cov = cov
        self._batch_r95 = quality.r95(cov)
        self._batch_weak = _vec(quality.weak_axis(cov))
        self._batch_scale = solve._robust_scale(fit.z) if warm else fit.scale
        if t_ref is not None:
            self._velocity = fit.x[3:6].copy()
            self._anchor_x = (fit.x[:3].copy(), self._velocity.copy(), t)
            self._history.append((t, fit.x[:3].copy(), self._velocity.copy(), cov.copy()))
        self._since_anchor = 0
        self._last_anchor_t = t
        self._consecutive_rejects = 0
        inl = np.abs(fit.z) <= self.cfg.gate_k * fit.scale
        u_in = fit.u[inl] if inl.any() else fit.u
        cells = quality.coverage_cells(u_in)
        resid = fit.resid_mm[inl] if inl.any() else fit.resid_mm
        z_in = fit.z[inl] if inl.any() else fit.z
        ratio = float(np.sqrt(np.mean(z_in**2)))
        gdop = quality.gdop(u_in)
        covered = quality.covered(cells)
        r95 = self._batch_r95
        cond = quality.condition(u_in)
        # Stop-ready also needs enough data, and τ known from the data: an early basin can look tight,
        # and a τ still at its prior biases the seed by more than r95 says.
        ready = (
            self.cfg.stop_rule.ready(r95, gdop, covered, ratio, cond)
            and ratio <= 3.0
            and len(pairs) >= self.cfg.stop_min_pairs
            and (self._tau_identified or self.cfg.tracking)
        )
        state = (
            LiveState.DIVERGED if ratio > 3.0 else (LiveState.CONVERGED if ready else LiveState.CONVERGING)
        )
        self._anchor_view = _AnchorView(
            covariance=tuple(_vec(r) for r in cov), r95=r95, weak=self._batch_weak, state=state, ready=ready,
            n_used=int(inl.sum()), n_rejected=int((~inl).sum()) + n_gated_out, residual_rms=float(np.sqrt(np.mean(resid**2))),
            ratio=ratio, gdop=gdop, cond=cond, coverage=covered,
            cells=tuple(int(c) for c in cells), guidance=guidance_for(cov, cells, u_in),
        )  # fmt: skip

    def _bad_poses(self, pairs: Pairs, fit: solve.Fit) -> NDArray[np.int64]:
        """Poses whose readings' median |z| exceeds gate_k robust sd: gross pose errors."""
        if len(fit.z) < self.cfg.min_tau_pairs:
            return np.zeros(0, dtype=np.int64)
        keys, med = solve.median_by_key(pairs.nearest, np.abs(fit.z))
        return np.asarray(keys[med > self.cfg.gate_k * max(fit.scale, 1.0)], dtype=np.int64)

    def _step_time_offset(self, t: float, fit: solve.Fit, bad: NDArray[np.int64]) -> FloatArray:
        """Every tau_period_s, τ from the readings of the last tau_window_s, every one re-paired at τ so the
        residuals are exact: one Gauss–Newton step in (seed, τ) with τ's prior, its covariance the batch's
        sandwich over time blocks (solve._covariance), and ∂s/∂τ from the same normal equations.

        τ's sensitivity u·q̇ uses the motion's velocity (PoseTrack.rates). A profile of the cost at τ ± a
        step instead moves each reading between noisy poses: the change in their noise adds curvature
        (on 2-mm, 30-Hz poses one 30-s run ended 35 ms off at an sd of 3.4 ms) and pulls τ off.
        τ moves (and every reading is re-paired there) when the step is more than tau_repair_s and its sd.
        Returns the seed at the τ now in use."""
        x = fit.x[:3]
        if (
            self.cfg.tracking
            or self._n_pairs < self.cfg.min_tau_pairs
            or t - self._tau_stepped_t < self.cfg.tau_period_s
        ):
            return np.asarray(x)
        self._tau_stepped_t = t
        poses, dists = self._tracks()
        if len(bad):
            valid = poses.valid.copy()
            valid[bad] = False
            object.__setattr__(poses, "valid", valid)
        k = max(self._batch_scale, fit.scale, 1.0)
        recent = dists.t_s >= dists.t_s[-1] - self.cfg.tau_window_s
        dists = DistanceTrack(dists.t_s[recent], dists.d_mm[recent])
        # Only the poses the window's readings can use (with a second to spare): the smoothed velocity costs
        # 50 ms over a 7-minute session's 25 000 poses, on the pipeline thread.
        poses = poses.since(max(int(np.searchsorted(poses.t_s, dists.t_s[0] - self.tau - 1.0)) - 2, 0))
        pr, _ = pair_streams(
            poses, self._ready_distances(dists, poses, self.tau), self.tau, self.cfg.max_gap_s
        )
        if len(pr) < self.cfg.min_tau_pairs:
            return np.asarray(x)
        model = solve.PairModel(pr, self.tip, self.opts)
        f = solve.solve_pairs(model, x, max_iter=4, scale=k, eiv_steps=1)
        if not np.all(np.isfinite(f.x)):
            return np.asarray(x)
        vel = poses.tip_velocity(pr.bracket, pr.t_s, self.tip)
        sd_prior = self.cfg.time_offset_sd_s
        z = np.r_[f.z, (self.tau - self.cfg.time_offset_s) / sd_prior]
        jac = np.zeros((len(z), 4))
        jac[:-1, :3] = f.u * model.last_inv_sd[:, None]
        jac[:-1, 3] = np.einsum("ni,ni->n", f.u, vel) * model.last_inv_sd  # ∂r/∂τ = u·q̇
        jac[-1, 3] = 1.0 / sd_prior
        c = solve.CAUCHY_C * k
        w = np.r_[1.0 / (1.0 + (f.z / c) ** 2), 1.0]
        h = jac.T @ (w[:, None] * jac)
        try:
            step = -np.linalg.solve(h, jac.T @ (w * z))
            gain = -np.linalg.solve(h[:3, :3], h[:3, 3])
        except np.linalg.LinAlgError:
            return np.asarray(x)
        spread = solve.line_of_sight_spread(model.last_ranges) if self.opts.eiv else None
        cov = solve._covariance(z, jac, k, len(f.z), True, pr.t_s, spread)
        if not cov[3, 3] > 0:
            return np.asarray(x)
        move = float(np.clip(step[3], -3 * self.cfg.tau_step_s, 3 * self.cfg.tau_step_s))
        self.tau_sd = float(np.sqrt(cov[3, 3]))
        self._tau_identified = self.tau_sd < solve.TAU_IDENTIFIED_FRACTION * self.cfg.time_offset_sd_s
        self._tau_gain = gain
        # The window's fit only measures how τ moves the seed: the anchor (all pairs) stays the estimate.
        if abs(move) > max(self.cfg.tau_repair_s, self.tau_sd):
            self._repair(float(np.clip(self.tau + move, -1.0, 1.0)))
            return np.asarray(x + self._tau_gain * move)
        # Re-pair at the same τ all the same: readings paired linearly while they were the newest now have
        # the poses after them, and their tips are interpolated as the batch does (PoseTrack.tip_weights).
        self._repair(self.tau)
        return np.asarray(x)

    def _learn_noise(self, t: float, fit: solve.Fit, pairs: Pairs) -> bool:
        """Every noise_period_s, the variance components from the anchor's residuals over `pairs` (as the
        batch does), and every pair's tip covariance with them."""
        if self._n_pairs < self.cfg.young_pairs or t - self._noise_learned_t < self.cfg.noise_period_s:
            return False
        # Residuals teach the noise only about a seed that is already known well: an early basin's
        # residuals would teach a huge Σ, and the EIV corrections built on it would push the seed further.
        if self.cfg.tracking or quality.r95(fit.cov[:3, :3]) > NOISE_MAX_R95_MM:
            return False
        w = solve.noise_weights(fit.z, max(fit.scale, 1.0))
        self.spec = quality.learn_noise(
            fit.resid_mm, fit.u, pairs.R, self.tip, pairs.d_gain, pairs.noise_gain, w, self.cfg.spec,
            pairs.cov_p_mm2, pairs.cov_r_rad2, solve.TRIM_VAR,
        )  # fmt: skip
        self.opts = dataclasses.replace(self.opts, spec=self.spec)
        self._noise_learned_t = t
        every = self._all_pairs()
        sigs = (
            quality.tip_covariance(every.R, self.tip, self.spec, None, None) * every.noise_gain[:, None, None]
        )
        self._sigs = _Grow((3, 3))
        for sg in sigs:
            self._sigs.append(sg)
        return True

    def _window_prior(self, start: float, t: float) -> tuple[FloatArray, FloatArray | float] | None:
        """Tracking: what the readings before the window said, as a prior on the seed now.

        The newest anchor solved before the window opened used none of the window's readings, so its
        estimate, moved by its velocity and widened by the random walk, summarises the past without
        counting any reading twice. Across a detected step, the prior is widened by the step's size (a false
        alarm then costs little, a real step is not held back).
        """
        hist = self._history
        while len(hist) > 1 and hist[1][0] <= start:
            hist.pop(0)
        if not hist or hist[0][0] > start:
            return self._prior
        t_a, s_a, v_a, cov_a = hist[0]
        dt = t - t_a
        cov = cov_a + np.eye(3) * self.cfg.process_noise_mm_per_sqrt_s**2 * dt
        if self._step_at is not None and t_a < self._step_at:
            cov = cov + np.eye(3) * self.cfg.step_sd_mm**2
        return s_a + v_a * dt, cov

    def _in_front(self, x: FloatArray, pairs: Pairs, tips: FloatArray) -> bool:
        """The probe points at the seed: most lines of sight must lie ahead of the probe axis."""
        axis = pairs.R @ (self.tip / np.linalg.norm(self.tip))
        ahead = np.einsum("ni,ni->n", axis, x - tips) > 0
        return bool(np.mean(ahead) > 0.5)

    def _best_start(
        self, model: solve.PairModel, pairs: Pairs, tips: FloatArray, fit: solve.Fit, t_ref: float | None
    ) -> solve.Fit:
        """Young or implausible solutions: also try the closest reading pushed along the probe axis and the
        closed-form start, and keep the lowest-cost solution that has the seed in front of the probe (a
        narrow early patch of readings also fits the seed's mirror image behind the tips)."""
        extra = np.zeros(model.n_params - 3)  # velocity (tracking) and Δτ start at zero
        fits = [fit]
        for s0 in (solve.init_seed_closest(pairs, self.tip), solve.init_seed_linear(tips, pairs.d_mm)):
            if np.all(np.isfinite(s0)):
                f = solve.solve_pairs(model, np.r_[s0, extra], max_iter=12)
                if np.all(np.isfinite(f.x)):
                    fits.append(f)
        fits.sort(key=lambda f: f.cost)
        best = fits[0]
        # The mirror image fits about as well: among near-equal costs, prefer the seed in front of the probe.
        for f in fits:
            if f.cost <= 1.05 * best.cost + 5.0 and self._in_front(f.x[:3], pairs, tips):
                return f
        return best

    def _detect_step(self, pairs: Pairs, t: float) -> None:
        """Tracking: if the recent readings disagree with the estimate, the seed has jumped."""
        if self._batch_cov is None or len(pairs) < 2 * self.cfg.min_pairs:
            return
        recent = pairs.t_s >= t - self.cfg.step_window_s
        if recent.sum() < self.cfg.min_pairs:
            return
        if self._anchor_x is None:
            return
        # Judge against the last anchor (the EKF already leans towards the new readings).
        s_then, v_then, t_then = self._anchor_x
        model = solve.PairModel(pairs.subset(recent), self.tip, self.opts, velocity_t_ref=t_then)
        z, *_ = model.evaluate(np.r_[s_then, v_then])
        z = z[: model.n_data]
        bad = float(np.sqrt(np.mean(np.clip(z, -20, 20) ** 2))) > self.cfg.step_rms * max(
            self._batch_scale, 1.0
        )
        if bad and self._step_suspect:
            self._window_start_t = t - 2 * self.cfg.step_window_s
            self._velocity = np.zeros(3)
            self._step_at = t
            self._step_suspect = False
        else:
            self._step_suspect = bad

    def _repair(self, tau: float) -> None:
        """Re-pair every reading at a new τ, with the tip covariances and velocities that go with it."""
        poses, dists = self._tracks()
        self.tau = tau
        ready = self._ready_distances(dists, poses, tau)
        pairs, st = pair_streams(poses, ready, tau, self.cfg.max_gap_s)
        learned = self._noise_learned_t > -np.inf
        cov_p, cov_r = (None, None) if learned else (pairs.cov_p_mm2, pairs.cov_r_rad2)
        sigs = (
            quality.tip_covariance(pairs.R, self.tip, self.spec, cov_p, cov_r)
            * pairs.noise_gain[:, None, None]
        )
        self._pairs = [pairs]
        self._tips, self._sigs = _Grow((3,)), _Grow((3, 3))
        self._tips.extend(pairs.tips(self.tip))
        self._sigs.extend(sigs)
        self._n_pairs = len(pairs)
        self._n_no_pose = st.n_no_pose
        self._next_dist = len(ready)  # readings past the newest pose wait for it, as before

    @staticmethod
    def _ready_distances(dists: DistanceTrack, poses: PoseTrack, tau: float) -> DistanceTrack:
        """The readings whose corrected time a pose has already passed."""
        last = int(np.searchsorted(dists.t_s, poses.t_s[-1] + tau, side="right"))
        return DistanceTrack(dists.t_s[:last], dists.d_mm[:last])

    # ----- output ------------------------------------------------------------------------------------
    def _publish(self, t: float, anchored: bool) -> LiveEstimate:
        """The estimate now: the filter's position with everything else from the last anchor, which
        changes only at anchors (so this costs a tuple, not an eigen-decomposition)."""
        assert self._ekf is not None
        x = self._ekf.x[:, 0]
        a = self._anchor_view
        if a is None:
            cov = np.asarray(self._ekf.P)
            a = _AnchorView(
                covariance=tuple(_vec(r) for r in cov), r95=quality.r95(cov), weak=_vec(quality.weak_axis(cov)),
                state=LiveState.INITIALISING, ready=False, n_used=self._n_pairs, n_rejected=0,
                residual_rms=float("nan"), ratio=float("nan"), gdop=float("inf"), cond=float("inf"),
                coverage=0, cells=(0,) * quality.N_CELLS, guidance=None,
            )  # fmt: skip
        finite = bool(np.all(np.isfinite(x)))
        est = LiveEstimate(
            t_s=t, position_mm=_vec(x), covariance_mm2=a.covariance, r95_mm=a.r95, weak_axis=a.weak,
            state=a.state if finite else LiveState.DIVERGED, stop_ready=a.ready and finite, n_pairs=self._n_pairs,
            n_used=a.n_used, n_rejected=a.n_rejected, n_gated=self._n_gated, residual_rms_mm=a.residual_rms,
            residual_ratio=a.ratio, gdop=a.gdop, cond=a.cond, coverage=a.coverage, cells=a.cells,
            time_offset_s=self.tau, anchored=anchored, guidance=a.guidance, time_offset_sd_s=self.tau_sd,
            time_offset_identified=self._tau_identified,
        )  # fmt: skip
        self._last = est
        return est


@dataclass(frozen=True)
class _AnchorView:
    """What the last anchor says, ready to publish."""

    covariance: tuple[tuple[float, float, float], ...]
    r95: float
    weak: tuple[float, float, float]
    state: LiveState
    ready: bool
    n_used: int
    n_rejected: int
    residual_rms: float
    ratio: float
    gdop: float
    cond: float
    coverage: int
    cells: tuple[int, ...]
    guidance: Guidance | None


def _empty_pairs() -> Pairs:
    z3 = np.zeros((0, 3))
    z0 = np.zeros(0)
    zi = np.zeros(0, dtype=np.int64)
    return Pairs(z0, z0, np.zeros((0, 3, 3)), z3, zi, zi, zi, None, None, z0, z0, z0)


def _concat(parts: list[Pairs]) -> Pairs:
    def cat(name: str) -> FloatArray | None:
        vals = [getattr(p, name) for p in parts]
        if any(v is None for v in vals):
            return None
        return np.concatenate(vals)

    return Pairs(
        np.concatenate([p.t_s for p in parts]),
        np.concatenate([p.d_mm for p in parts]),
        np.concatenate([p.R for p in parts]),
        np.concatenate([p.p_mm for p in parts]),
        np.concatenate([p.index for p in parts]),
        np.concatenate([p.bracket for p in parts]),
        np.concatenate([p.nearest for p in parts]),
        cat("cov_p_mm2"),
        cat("cov_r_rad2"),
        np.concatenate([p.noise_gain for p in parts]),
        np.concatenate([p.d_gain for p in parts]),
        np.concatenate([p.d_slope for p in parts]),
    )
