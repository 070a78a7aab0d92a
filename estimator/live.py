"""The live filter: an EKF over the seed, re-anchored by a robust batch solve over everything so far.

A range-only EKF on its own is biased and overconfident, and a χ² gate on its own covariance locks out
good data (reference/estimation.md §2). So the EKF (filterpy, 3 states, tip fixed) only carries the
estimate between re-anchors: every `reanchor_every` pairs or `reanchor_period_s` (or, once the batch is
large, every `reanchor_fraction` of it), a warm-started robust MAP batch over all pairs (prior: the first
reading's guess) resets its state and covariance. Gating uses that batch covariance and the batch's robust
scale, and a long run of rejections forces a re-anchor, so good data is never locked out. What is
published (position from the filter, covariance from the last anchor) is what the batch can defend.

An anchor is solved from a snapshot (estimator/anchor.py) taken at one anchor point and adopted at a
later one, then caught up with the pairs that came in between. So the batch may run on another thread
(the daemon's worker) while samples are paired, filtered and published, and no sample ever waits for it:
an anchor still being solved at an anchor point is adopted at the first one after it is done. Where that
was depends on how fast the solve ran, so each estimate says whether it adopted one (`anchored`), and a
replay given those points (`adopt_at`) adopts at the same estimates and reproduces every one of them.
Solved in place (no executor, no `adopt_at`), an anchor is adopted at the next anchor point.

Tracking mode follows a seed that moves with tissue: random-walk process noise in the EKF, and the batch
runs over a sliding window with a constant-velocity seed; a step (tissue pushed) is detected from the
recent residuals and restarts the window.

The filter is pure: no clock, and no threads of its own. It consumes samples in arrival order
(`add_pose`, `add_distance`) and returns the estimates those samples produced, so a replay of the same
samples gives the same estimates.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from concurrent.futures import Executor, Future
from dataclasses import dataclass, field

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from numpy.typing import NDArray

from seedloc.estimator import anchor, quality, solve
from seedloc.estimator.anchor import (
    AnchorResult,
    AnchorView,
    Guidance,
    LiveState,
    TauState,
    TipState,
    Tracking,
)
from seedloc.estimator.buffers import Grow, RawSamples
from seedloc.estimator.quality import NoiseSpec, StopRule
from seedloc.estimator.sync import DistanceTrack, Pairs, PoseTrack, pair_one, pair_streams

__all__ = ["Guidance", "LiveConfig", "LiveEstimate", "LiveFilter", "LiveState"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class LiveConfig:
    tip_mm: tuple[float, float, float]
    spec: NoiseSpec = field(default_factory=NoiseSpec)
    # The tip's own uncertainty (marker frame, mm²; solve.SolveOptions.tip_cov_mm2).
    tip_cov_mm2: tuple[tuple[float, float, float], ...] | None = None
    time_offset_s: float = 0.0
    tracking: bool = False
    reanchor_every: int = 10
    reanchor_period_s: float = 0.25
    # ...or, once the batch is large, every this fraction of its pairs (and its period scaled alike): an
    # anchor costs in proportion to the batch, so its cost per reading stays bounded as the batch grows.
    reanchor_fraction: float = 0.02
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
        if self.reanchor_every < 1 or self.reanchor_period_s <= 0 or not 0 <= self.reanchor_fraction < 1:
            raise ValueError(
                "reanchor_every must be >= 1, reanchor_period_s > 0, reanchor_fraction in [0, 1)"
            )
        if abs(self.time_offset_s) > 1.0:
            raise ValueError("time_offset_s must be within ±1 s")
        if not self.time_offset_sd_s > 0:
            raise ValueError("time_offset_sd_s must be > 0")
        if self.tip_cov_mm2 is not None:
            solve.check_tip_covariance(self.tip_cov_mm2)


@dataclass(frozen=True)
class LiveEstimate(AnchorView):
    """The filter's position now, beside what the last anchor says of it (AnchorView's fields)."""

    t_s: float
    position_mm: tuple[float, float, float]
    n_pairs: int
    n_gated: int
    time_offset_s: float
    anchored: bool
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


# Raw samples older than this (newest sample's time minus it) that no pair uses can never pair: one stream
# would have stalled for longer than τ (≤ 1 s) plus the pairing gap. Checked every so many samples and
# dropped in stretches of at least _UNPAIRED_DROP_ROWS (a copy of the buffers is the cost).
_UNPAIRED_KEEP_S = 10.0
_UNPAIRED_CHECK_EVERY = 512
_UNPAIRED_DROP_ROWS = 4096


def _moved(i: int, a: int, b: int) -> int:
    """Where row index i is once rows a..b-1 are gone."""
    return i if i < a else (a if i < b else i - (b - a))


def _vec(a: FloatArray) -> tuple[float, float, float]:
    return (float(a[0]), float(a[1]), float(a[2]))


class LiveFilter:
    """See the module docstring. Not thread-safe: one pipeline thread owns it."""

    def __init__(
        self, config: LiveConfig, executor: Executor | None = None, adopt_at: frozenset[int] | None = None
    ) -> None:
        """executor: where anchors are solved (the daemon's worker thread); None solves them in place.
        adopt_at: the estimates (0-based, in the order this filter returns them) that adopt an anchor, as a
        recording says they did (replay); None: the first anchor point where the anchor is solved."""
        self.cfg = config
        self._executor = executor
        self._adopt_at = adopt_at
        self.opts = solve.SolveOptions(
            spec=config.spec,
            time_offset_s=config.time_offset_s,
            max_gap_s=config.max_gap_s,
            tip_cov_mm2=config.tip_cov_mm2,
        )
        self.reset()

    # ----- public ------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget everything (new acquisition), keep the configuration."""
        self._raw = RawSamples()
        cov_t = None if self.cfg.tip_cov_mm2 is None else np.asarray(self.cfg.tip_cov_mm2, dtype=float)
        self._tip_state = TipState(np.asarray(self.cfg.tip_mm, dtype=float), cov_t, -np.inf)
        self._next_dist = 0  # first distance not yet paired (distance-time pairing)
        self._since_unpaired_check = 0
        self._pairs: list[Pairs] = []
        self._tips, self._sigs = Grow((3,)), Grow((3, 3))
        self._n_pairs = 0
        self._n_no_pose = 0
        self._ekf: ExtendedKalmanFilter | None = None
        self._prior: tuple[FloatArray, FloatArray | float] | None = None
        self._solved: anchor.Solved | None = None  # the last anchor's seed, covariance, scale and view
        # The anchor being solved (or, solved in place, its result), and the raw rows its snapshot sees
        # (_drop_unpaired leaves them be).
        self._inflight: tuple[Future[AnchorResult] | AnchorResult, int, int] | None = None
        self._since_anchor = 0
        self._anchors = 0
        self._last_anchor_t = -np.inf
        self.spec = self.cfg.spec  # the noise in use: configured, then learned from the anchors
        self._noise_learned_t = -np.inf
        self._tau = TauState(self.cfg.time_offset_s, self.cfg.time_offset_sd_s, False, -np.inf, np.zeros(3))
        self._eiv_shift = np.zeros(3)  # how far the EIV correction moved the seed at the last learning
        self._tracking = Tracking(-np.inf, False, None, np.zeros(3), None, ())
        self._consecutive_rejects = 0
        self._n_gated = 0
        self._last_t = -np.inf
        self._last: LiveEstimate | None = None
        self._n_estimates = 0  # estimates returned so far (the index adopt_at counts in)

    @property
    def tip(self) -> FloatArray:
        """The tip in use (marker frame, mm): the configured one, refined by the anchors when its
        covariance is configured (anchor._step_tip)."""
        return self._tip_state.tip_mm

    @property
    def tau(self) -> float:
        """The time offset in use (s): readings pair with the pose at their time minus this."""
        return self._tau.tau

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
        self._raw.check_pose_time(t_s)
        q = np.asarray(q_wxyz, dtype=float)
        if not (valid and float(np.linalg.norm(q)) > 1e-9):
            # Not kept: a reading pairs across a dropped frame, between the valid poses either side within
            # max_gap_s, as the batch does (PoseTrack.valid_only).
            return []
        self._raw.add_pose(
            t_s,
            q,
            p_mm,
            self.cfg.spec.cov_p_mm2 if cov_p_mm2 is None else cov_p_mm2,
            self.cfg.spec.cov_r_rad2 if cov_r_rad2 is None else cov_r_rad2,
        )
        self._check_unpaired()
        return self._advance()

    def add_distance(self, t_s: float, d_mm: float | None) -> list[LiveEstimate]:
        """A probe reading at its host time (None: no reading); returns the estimates it completed."""
        self._raw.add_distance(t_s, d_mm)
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
        raw = self._raw
        n_p, n_d = len(raw.pose_t), len(raw.distance_t)
        newest = max(raw.pose_t[-1] if n_p else -np.inf, raw.distance_t[-1] if n_d else -np.inf)
        cut = newest - _UNPAIRED_KEEP_S
        a_p = a_d = 0
        last = next((p for p in reversed(self._pairs) if len(p)), None)
        if last is not None:
            a_p = int(max(last.bracket.max() + 2, last.nearest.max() + 1))
            a_d = int(last.index.max()) + 1
            # A τ step re-pairs at up to τ ± 3 steps: keep the samples just past the newest pair it may use.
            reach = 3 * self.cfg.tau_step_s + self.cfg.max_gap_s
            a_p = max(a_p, int(np.searchsorted(raw.pose_t, raw.pose_t[a_p - 1] + reach, side="right")))
            a_d = max(
                a_d, int(np.searchsorted(raw.distance_t, raw.distance_t[a_d - 1] + reach, side="right"))
            )
        if self._inflight is not None:  # rows the anchor being solved sees stay where they are
            a_p, a_d = max(a_p, self._inflight[1]), max(a_d, self._inflight[2])
        b_p = min(int(np.searchsorted(raw.pose_t, cut, side="left")), n_p - 32)
        b_d = min(int(np.searchsorted(raw.distance_t, cut, side="left")), n_d - 32)
        if b_p - a_p < _UNPAIRED_DROP_ROWS and b_d - a_d < _UNPAIRED_DROP_ROWS:
            return
        raw.drop_ranges((a_p, b_p), (a_d, b_d))
        if b_d > a_d:
            self._next_dist = _moved(self._next_dist, a_d, b_d)

    # ----- pairing -----------------------------------------------------------------------------------
    def _tracks(self) -> tuple[PoseTrack, DistanceTrack]:
        return self._raw.tracks()

    def _advance(self) -> list[LiveEstimate]:
        raw = self._raw
        if len(raw.pose_t) < 2 or len(raw.distance_t) < 2:
            return []
        if (
            self._next_dist >= len(raw.distance_t)
            or raw.distance_t[self._next_dist] > raw.pose_t[-1] + self.tau
        ):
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
            sigs = self._tip_sigs(new)
        out = []
        for i in range(len(new)):
            self._tips.append(tips[i])
            self._sigs.append(sigs[i])
            est = self._update(new if len(new) == 1 else new.subset(np.array([i])), tips[i], sigs[i])
            if est is not None:
                out.append(est)
        return out

    def _pairs_ready(self, poses: PoseTrack, dists: DistanceTrack) -> Pairs:
        """Every reading pairs with the pose interpolated at its time, as in the batch (solve._Model): a
        reading is final once a pose at or after its corrected time exists."""
        horizon = poses.t_s[-1] + self.tau
        last = int(np.searchsorted(dists.t_s, horizon, side="right"))
        if last <= self._next_dist:
            return Pairs.empty()
        if last == self._next_dist + 1:  # the usual case: one reading at a time, without array set-up
            pair, no_pose = pair_one(poses, dists, self._next_dist, self.tau, self.cfg.max_gap_s)
            self._n_no_pose += no_pose
            self._next_dist = last
            return pair
        sub = DistanceTrack(dists.t_s[self._next_dist : last], dists.d_mm[self._next_dist : last])
        pairs, stats = pair_streams(poses, sub, self.tau, self.cfg.max_gap_s)
        pairs = Pairs(
            pairs.t_s,
            pairs.d_mm,
            pairs.R,
            pairs.p_mm,
            pairs.index + self._next_dist,
            pairs.bracket,
            pairs.nearest,
            pairs.cov_p_mm2,
            pairs.cov_r_rad2,
            pairs.noise_gain,
            pairs.d_gain,
            pairs.d_slope,
        )
        self._n_no_pose += stats.n_no_pose
        self._next_dist = last
        return pairs

    # ----- filtering ---------------------------------------------------------------------------------
    def _range_model(
        self, x: FloatArray, pair: Pairs, q: FloatArray, sig: FloatArray
    ) -> tuple[float, FloatArray, float]:
        """The newest reading's predicted range, line of sight and variance (solve.range_model, as it comes)."""
        rm = solve.range_model(
            (x - q)[None, :],
            sig[None],
            np.array([np.trace(sig)]),
            self.spec.sigma_d_mm,
            pair.d_gain[:1],
            1.0,
            self.opts.eiv,
            smooth_n=1,
        )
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
            ekf.x = ekf.x + (self._tracking.velocity * dt).reshape(3, 1)
            ekf.Q = np.eye(3) * self.cfg.process_noise_mm_per_sqrt_s**2 * dt
            ekf.predict()
        self._last_t = t
        x = ekf.x[:, 0]
        h, u, var = self._range_model(x, pair, q, sig)
        y = d - h
        gated = False
        if self._solved is not None:
            s_batch = float(u @ self._solved.cov_mm2 @ u) + var * self._solved.scale**2
            gated = y * y > (self.cfg.gate_k**2) * s_batch
        if gated:
            self._n_gated += 1
            self._consecutive_rejects += 1
        else:
            self._consecutive_rejects = 0
            hj = u.reshape(1, 3)
            ekf.update(np.array([[d]]), lambda _x: hj, lambda _x: np.array([[h]]), R=var)
        self._since_anchor += 1
        if not self._due(t):
            return self._publish(t, anchored=False)
        # The anchor in flight is adopted at the first anchor point where it is solved (or where the
        # recording says it was), and the next one starts from there; until then the filter carries on.
        anchored = self._inflight is not None and self._adopt_now(self._inflight[0])
        if anchored:
            assert self._inflight is not None
            res = self._inflight[0]
            self._adopt(res.result() if isinstance(res, Future) else res)
            self._inflight = None
        if self._inflight is None and self._n_pairs >= self.cfg.min_pairs:
            self._dispatch(t)
        return self._publish(t, anchored)

    def _adopt_now(self, res: Future[AnchorResult] | AnchorResult) -> bool:
        if self._adopt_at is not None:
            return self._n_estimates in self._adopt_at  # a replay: waits for the solve if need be
        return not isinstance(res, Future) or res.done()

    def _due(self, t: float) -> bool:
        every = max(self.cfg.reanchor_every, int(self.cfg.reanchor_fraction * self._batch_n()))
        return (
            self._since_anchor >= every
            or t - self._last_anchor_t >= self.cfg.reanchor_period_s * every / self.cfg.reanchor_every
            or self._consecutive_rejects >= self.cfg.max_consecutive_rejects
        )

    def _batch_n(self) -> int:
        return 0 if self._solved is None else self._solved.n_batch

    def _all_pairs(self) -> Pairs:
        if len(self._pairs) > 1:
            merged = Pairs.concat(self._pairs)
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
        t_from = self._raw.pose_t[k] + self.tau - 1.0
        j = int(np.searchsorted(self._raw.distance_t, t_from, side="left"))
        j = min(j, self._next_dist, int(pairs.index.min()))
        pairs = dataclasses.replace(
            pairs,
            index=pairs.index - j,
            bracket=pairs.bracket - k,
            nearest=pairs.nearest - k,
        )
        self._raw.drop_first(k, j)
        self._tips.drop_first(drop)
        self._sigs.drop_first(drop)
        self._next_dist -= j
        self._pairs = [pairs]

    def _dispatch(self, t: float) -> None:
        inp = self._snapshot(t)
        if self._executor is None:
            res: Future[AnchorResult] | AnchorResult = anchor.solve_anchor(inp)
        else:
            res = self._executor.submit(anchor.solve_anchor, inp)
        self._inflight = (res, len(self._raw.pose_t), len(self._raw.distance_t))
        self._since_anchor = 0
        self._last_anchor_t = t

    def _snapshot(self, t: float) -> anchor.AnchorInput:
        """What the anchor due at t solves: views of the buffers (trimmed first), and copies of the state."""
        assert self._ekf is not None
        self._trim()
        x0 = self._ekf.x[:, 0].copy()
        poses, dists = self._tracks()
        s = self._solved
        return anchor.AnchorInput(
            cfg=self.cfg,
            tip_state=self._tip_state,
            opts=self.opts,
            t=t,
            pairs=self._all_pairs(),
            tips=self._tips.view,
            sigs=self._sigs.view,
            poses=poses,
            dists=dists,
            x0=x0,
            prior=self._prior,
            n_pairs=self._n_pairs,
            batch_cov=None if s is None else s.cov_mm2,
            batch_scale=1.0 if s is None else s.scale,
            spec=self.spec,
            noise_learned_t=self._noise_learned_t,
            eiv_shift=self._eiv_shift,
            tau=self._tau,
            tracking=self._tracking,
        )

    def _adopt(self, res: AnchorResult) -> None:
        """Take over what an anchor decided: the noise, τ and the pairs re-paired at it, and the seed,
        caught up with the pairs that came while it was solved."""
        assert self._ekf is not None
        n_snapshot = len(res.input.pairs)
        self._anchors += res.ran
        self._tracking = res.tracking
        self._eiv_shift = res.eiv_shift
        self._tau = res.tau
        self._tip_state = res.tip  # before any re-pairing below: the pairs since the snapshot use it
        if res.learned_sigs is not None:
            self.spec = res.spec
            self.opts = dataclasses.replace(self.opts, spec=res.spec)
            self._noise_learned_t = res.noise_learned_t
            every = self._all_pairs()
            since = every.subset(np.arange(n_snapshot, len(every)))
            self._sigs = Grow((3, 3))
            self._sigs.extend(res.learned_sigs)
            self._sigs.extend(self._tip_sigs(since))
        if res.repaired is not None:
            self._take_repaired(res.repaired)
            n_snapshot = len(res.repaired.pairs)
        solved = res.solved
        if solved is None:
            return
        self._ekf.x = solved.x_mm.reshape(3, 1).copy()
        self._ekf.P = solved.ekf_cov_mm2.copy()
        self._solved = solved
        self._consecutive_rejects = 0
        self._catch_up(n_snapshot, res.input.t)

    def _tip_sigs(self, pairs: Pairs) -> FloatArray:
        return anchor.tip_sigs(pairs, self.tip, self.spec, self._noise_learned_t > -np.inf)

    def _take_repaired(self, rep: anchor.Repaired) -> None:
        """The snapshot's readings re-paired at the anchor's τ, and the readings since paired there too."""
        poses, dists = self._tracks()
        ready = anchor.ready_distances(dists, poses, rep.tau)
        parts, n_no_pose = [rep.pairs], rep.n_no_pose
        if len(ready) > rep.next_dist:
            sub = DistanceTrack(ready.t_s[rep.next_dist :], ready.d_mm[rep.next_dist :])
            since, st = pair_streams(poses, sub, rep.tau, self.cfg.max_gap_s)
            parts.append(dataclasses.replace(since, index=since.index + rep.next_dist))
            n_no_pose += st.n_no_pose
        self._pairs = parts
        self._tips, self._sigs = Grow((3,)), Grow((3, 3))
        self._tips.extend(rep.tips)
        self._sigs.extend(rep.sigs)
        for p in parts[1:]:
            self._tips.extend(p.tips(self.tip))
            self._sigs.extend(self._tip_sigs(p))
        self._n_pairs = sum(len(p) for p in parts)
        self._n_no_pose = n_no_pose
        self._next_dist = len(ready)  # readings past the newest pose wait for it, as before

    def _catch_up(self, first: int, t_anchor: float) -> None:
        """The EKF from the anchor's state through the pairs from `first` on, which came while it was
        solved: one information update, each reading gated as _update gates it."""
        assert self._ekf is not None and self._solved is not None
        every = self._all_pairs()
        if len(every) <= first:
            return
        pairs = every.subset(np.arange(first, len(every)))
        tips, sigs = self._tips.view[first:], self._sigs.view[first:]
        x, p_mm2 = self._ekf.x[:, 0], np.asarray(self._ekf.P)
        if self.cfg.tracking:  # the seed drifts on from the anchor's time, and its random walk with it
            dt = max(self._last_t - t_anchor, 0.0)
            x = x + self._tracking.velocity * dt
            p_mm2 = p_mm2 + np.eye(3) * self.cfg.process_noise_mm_per_sqrt_s**2 * dt
        rm = solve.range_model(
            x[None, :] - tips,
            sigs,
            np.trace(sigs, axis1=1, axis2=2),
            self.spec.sigma_d_mm,
            pairs.d_gain,
            1.0,
            self.opts.eiv,
            smooth_n=1,
        )
        y = pairs.d_mm - rm.pred
        s_batch = np.einsum("ni,ij,nj->n", rm.u, self._solved.cov_mm2, rm.u) + rm.var * self._solved.scale**2
        ok = y * y <= self.cfg.gate_k**2 * s_batch
        u, w = rm.u[ok], 1.0 / rm.var[ok]
        info = np.linalg.inv(p_mm2) + (u * w[:, None]).T @ u
        p_new = np.linalg.inv(info)
        x_new = x + p_new @ (u.T @ (w * y[ok]))
        self._ekf.x = x_new.reshape(3, 1)
        self._ekf.P = 0.5 * (p_new + p_new.T)

    # ----- output ------------------------------------------------------------------------------------
    def _publish(self, t: float, anchored: bool) -> LiveEstimate:
        """The estimate now: the filter's position with everything else from the last anchor, which
        changes only at anchors (so this costs a tuple, not an eigen-decomposition)."""
        assert self._ekf is not None
        x = self._ekf.x[:, 0]
        a = None if self._solved is None else self._solved.view
        if a is None:
            cov = np.asarray(self._ekf.P)
            a = AnchorView(
                covariance_mm2=tuple(_vec(r) for r in cov),
                r95_mm=quality.r95(cov),
                weak_axis=_vec(quality.weak_axis(cov)),
                state=LiveState.INITIALISING,
                stop_ready=False,
                n_used=self._n_pairs,
                n_rejected=0,
                residual_rms_mm=float("nan"),
                residual_ratio=float("nan"),
                gdop=float("inf"),
                cond=float("inf"),
                coverage=0,
                cells=(0,) * quality.N_CELLS,
                guidance=None,
            )
        if not np.all(np.isfinite(x)):
            a = dataclasses.replace(a, state=LiveState.DIVERGED, stop_ready=False)
        est = LiveEstimate(
            **vars(a),
            t_s=t,
            position_mm=_vec(x),
            n_pairs=self._n_pairs,
            n_gated=self._n_gated,
            time_offset_s=self.tau,
            anchored=anchored,
            time_offset_sd_s=self._tau.sd,
            time_offset_identified=self._tau.identified,
        )
        self._last = est
        self._n_estimates += 1
        return est
