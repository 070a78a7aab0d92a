"""Pairing the distance stream with the pose stream.

A distance stamped t goes with the pose at t − τ (τ > 0: distances are stamped late). The probe tip there
is interpolated through the poses around it (PoseTrack.blend); a pair is not formed when the two bracketing
poses are more than `max_gap_s` apart, when either is invalid (tool missing), or when the distance is
"no reading" (NaN). Nothing is invented: a dropped pair is counted.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import Any, TypeVar

import numpy as np
from numpy.typing import NDArray

from seedloc.estimator.geometry import normalize_quat, quat_to_matrix
from seedloc.estimator.samples import DistanceSample, PoseSample

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]

DEFAULT_MAX_GAP_S = 0.1
CUBIC_MAX_SPAN = 3.5  # the four poses of a cubic span at most this many times the bracket's interval
RATE_HALF_WINDOW_S = 0.15  # PoseTrack.rates: the tip's velocity is the slope over the poses within ± this


def cubic_weights(t4: FloatArray, tq: FloatArray) -> FloatArray:
    """Lagrange weights (M, 4) at times tq (M,) of the cubic through the four times t4 (M, 4)."""
    c = np.ones((len(tq), 4))
    for k in range(4):
        for j in range(4):
            if j != k:
                c[:, k] *= (tq - t4[:, j]) / (t4[:, k] - t4[:, j])
    return c


@dataclass(frozen=True)
class PoseTrack:
    """Marker -> tracker poses in time order. cov_p_mm2 / cov_r_rad2: per-pose (N, 3, 3) or None (spec)."""

    t_s: FloatArray
    q_wxyz: FloatArray
    p_mm: FloatArray
    valid: BoolArray
    cov_p_mm2: FloatArray | None = None
    cov_r_rad2: FloatArray | None = None

    def __post_init__(self) -> None:
        n = len(self.t_s)
        if self.q_wxyz.shape != (n, 4) or self.p_mm.shape != (n, 3) or self.valid.shape != (n,):
            raise ValueError("PoseTrack arrays disagree in length")
        if n > 1 and np.any(np.diff(self.t_s) < 0):
            raise ValueError("pose times are not in order")

    def __len__(self) -> int:
        return len(self.t_s)

    @classmethod
    def from_arrays(
        cls,
        t_s: Sequence[float] | FloatArray,
        q_wxyz: FloatArray,
        p_mm: FloatArray,
        valid: BoolArray | None = None,
        cov_p_mm2: FloatArray | None = None,
        cov_r_rad2: FloatArray | None = None,
    ) -> PoseTrack:
        t = np.asarray(t_s, dtype=float)
        v = np.ones(len(t), dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
        q = np.asarray(q_wxyz, dtype=float)
        qn = np.linalg.norm(q, axis=1)
        v = v & (qn > 1e-9)
        q = np.where(v[:, None], q, np.array([1.0, 0.0, 0.0, 0.0]))
        return cls(t, normalize_quat(q), np.asarray(p_mm, dtype=float), v, cov_p_mm2, cov_r_rad2)

    @classmethod
    def from_samples(cls, samples: Sequence[PoseSample], latency_s: float = 0.0) -> PoseTrack:
        """Samples of one tool in arrival order; `latency_s` is subtracted from every host time."""
        n = len(samples)
        t = np.array([s.host_ns for s in samples], dtype=float) * 1e-9 - latency_s
        q = np.array([s.q_wxyz for s in samples], dtype=float).reshape(n, 4)
        p = np.array([s.p_mm for s in samples], dtype=float).reshape(n, 3)
        v = np.array([s.valid for s in samples], dtype=bool)
        cp = cr = None
        if n and all(s.cov_p_mm2 is not None for s in samples):
            cp = np.array([s.cov_p_mm2 for s in samples], dtype=float)
        if n and all(s.cov_r_rad2 is not None for s in samples):
            cr = np.array([s.cov_r_rad2 for s in samples], dtype=float)
        return cls.from_arrays(t, q, p, v, cp, cr)

    def brackets(self, t_query: FloatArray, max_gap_s: float) -> tuple[IntArray, FloatArray, BoolArray]:
        """For each query time: index of the earlier bracketing pose, weight of the later one, usable?"""
        t = self.t_s
        tq = np.asarray(t_query, dtype=float)
        n = len(t)
        if n < 2:
            z = np.zeros(len(tq), dtype=np.int64)
            return z, np.zeros(len(tq)), np.zeros(len(tq), dtype=bool)
        i0 = np.searchsorted(t, tq, side="right") - 1
        i0 = np.clip(i0, 0, n - 2)
        dt = t[i0 + 1] - t[i0]
        w = np.where(dt > 0, (tq - t[i0]) / np.where(dt > 0, dt, 1.0), 0.0)
        ok = (w >= 0.0) & (w <= 1.0) & (dt <= max_gap_s) & self.valid[i0] & self.valid[i0 + 1]
        return i0.astype(np.int64), np.clip(w, 0.0, 1.0), ok

    def valid_only(self) -> PoseTrack:
        """The track without its invalid poses (tool missing, gated out): a reading then pairs across a
        dropped frame, between the valid poses either side, as long as they are within max_gap_s. Pairing on
        the full track instead loses every reading next to a dropped frame (19 % of them at 10 % dropped)."""
        if bool(np.all(self.valid)):
            return self
        return _take_rows(self, self.valid)

    def without(self, poses: IntArray) -> PoseTrack:
        """The valid poses but those indexed (gated out as gross errors)."""
        if len(poses) == 0:
            return self.valid_only()
        valid = self.valid.copy()
        valid[poses] = False
        return _take_rows(self, valid)

    def since(self, k: int) -> PoseTrack:
        """The poses from index k on, rotations kept: work on a recent window then costs the window."""
        out = _take_rows(self, slice(k, None))
        if "_R_cache" in self.__dict__:
            object.__setattr__(out, "_R_cache", self.__dict__["_R_cache"][k:])
        return out

    @property
    def R(self) -> FloatArray:
        if not hasattr(self, "_R_cache"):
            object.__setattr__(self, "_R_cache", quat_to_matrix(self.q_wxyz))
        return np.asarray(self.__dict__["_R_cache"])

    def rates(self) -> tuple[FloatArray, FloatArray]:
        """(Ṙ (N, 3, 3), ṗ (N, 3)) per pose: least-squares slopes over the poses within ±RATE_HALF_WINDOW_S,
        so Ṙ t + ṗ is the tip's velocity.

        τ's sensitivity ∂r/∂τ = u·q̇ needs the motion, not the noise: a difference of the two bracketing
        poses carries their noise (at 30 Hz and 2 mm, 85 mm/s against a hand's 40 mm/s), which both
        overstates τ's information (its sd came out 10× too small) and, correlated with the residual's own
        pose error, biases τ's estimating equation (by −9 ms at 30 Hz). The slope's weights are odd about
        the pose, so the pose itself and its bracket neighbour barely count.
        """
        if "_rates_cache" not in self.__dict__:
            t, n = self.t_s, len(self.t_s)
            rdot, pdot = np.zeros((n, 3, 3)), np.zeros((n, 3))
            if n >= 2:
                dt_med = float(np.median(np.diff(t)))
                k = max(1, round(RATE_HALF_WINDOW_S / dt_med)) if dt_med > 0 else 1
                x = np.concatenate([self.R.reshape(n, 9), self.p_mm], axis=1)
                idx = np.arange(n)[:, None] + np.arange(-k, k + 1)[None, :]
                ok = (idx >= 0) & (idx < n)
                idx = np.clip(idx, 0, n - 1)
                ok &= self.valid[idx]  # a gated-out pose (a gross error) spoils no neighbour's slope
                dt = np.where(ok, t[idx] - t[:, None], 0.0)
                m = ok.sum(axis=1)
                m = np.maximum(m, 1)  # a pose whose whole window is gated out gets a zero slope
                dt_c = np.where(ok, dt - (dt.sum(axis=1) / m)[:, None], 0.0)
                sxx = (dt_c * dt_c).sum(axis=1)
                slope = np.einsum("nj,nji->ni", dt_c, x[idx]) / np.maximum(sxx, 1e-12)[:, None]
                rdot, pdot = slope[:, :9].reshape(n, 3, 3), slope[:, 9:]
            object.__setattr__(self, "_rates_cache", (rdot, pdot))
        rdot, pdot = self.__dict__["_rates_cache"]
        return np.asarray(rdot), np.asarray(pdot)

    def tip_velocity(self, i0: IntArray, t_query: FloatArray, tip_in_marker_mm: FloatArray) -> FloatArray:
        """The tip's velocity (M, 3) in mm/s at times t_query between the poses i0 and i0 + 1 (rates)."""
        rdot, pdot = self.rates()
        t0, t1 = self.t_s[i0], self.t_s[i0 + 1]
        w1 = np.clip((np.asarray(t_query) - t0) / np.maximum(t1 - t0, 1e-9), 0.0, 1.0)[:, None]
        tip = np.asarray(tip_in_marker_mm, dtype=float)
        return np.asarray((1.0 - w1) * (rdot[i0] @ tip + pdot[i0]) + w1 * (rdot[i0 + 1] @ tip + pdot[i0 + 1]))

    def blend(self, i0: IntArray, w: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(A, b, gain): A t + b is the tip t (marker frame) interpolated at the brackets (i0, w), and gain
        Σ weights² the factor by which interpolation scales independent pose noise.

        The estimator interpolates the *tip*, not the marker origin: near the seed the probe swings fast
        (angular rate ≈ speed / range), and slerp + linear on the marker origin then puts the tip off its
        path by L·θ²/8 — about 1 mm along the probe axis at 15 Hz, 0.06 mm at 60 Hz. The tip moves slowly
        and smoothly; it is interpolated with the weights of `tip_weights`. A is a blend of rotations, not
        a rotation.
        """
        c, idx = self.tip_weights(i0, w)
        a = np.einsum("nk,nkij->nij", c, self.R[idx])
        b = np.einsum("nk,nki->ni", c, self.p_mm[idx])
        return np.asarray(a), np.asarray(b), np.asarray(np.sum(c * c, axis=1))

    def tip_weights(self, i0: IntArray, w: FloatArray) -> tuple[FloatArray, IntArray]:
        """Weights (M, 4) on the poses idx (M, 4) = i0 − 1 … i0 + 2 that interpolate the tip at (i0, w).

        A cubic through the four poses around the query (Lagrange, at their real times) where all four are
        valid and evenly enough spaced; linear between the brackets elsewhere (the ends of the track, next
        to a missing pose). At 15 Hz a hand's turns put the linearly interpolated tip 0.07 mm RMS off in
        range and 0.014 mm short on average, a bias that does not average out; the cubic halves the
        first and removes the second. Its noise gain Σ weights² is 0.78 on average against the line's 0.67:
        each reading sees a little more pose noise, but a pose's error still spreads over the same readings.
        """
        n = len(self.t_s)
        idx = np.clip(np.asarray(i0)[:, None] + np.arange(-1, 3)[None, :], 0, max(n - 1, 0))
        c = np.zeros((len(i0), 4))
        c[:, 1], c[:, 2] = 1.0 - w, w
        if n < 4:
            return c, idx
        t = self.t_s[idx]
        inner = t[:, 2] - t[:, 1]
        cubic = (i0 >= 1) & (i0 + 2 <= n - 1) & self.valid[idx[:, 0]] & self.valid[idx[:, 3]]
        cubic &= (t[:, 3] - t[:, 0]) <= CUBIC_MAX_SPAN * np.maximum(inner, 1e-9)
        if np.any(cubic):
            c[cubic] = cubic_weights(t[cubic], t[cubic, 1] + w[cubic] * inner[cubic])
        return c, idx

    def cov_at(self, i0: IntArray, w: FloatArray) -> tuple[FloatArray | None, FloatArray | None]:
        """Per-pair pose covariances: the nearer bracket's (interpolation does not reduce correlated noise)."""
        near = np.where(w < 0.5, i0, i0 + 1)
        cp = None if self.cov_p_mm2 is None else self.cov_p_mm2[near]
        cr = None if self.cov_r_rad2 is None else self.cov_r_rad2[near]
        return cp, cr


@dataclass(frozen=True)
class DistanceTrack:
    """Distances in time order; d_mm NaN means "no reading" (kept, counted, never paired)."""

    t_s: FloatArray
    d_mm: FloatArray

    def __post_init__(self) -> None:
        if self.t_s.shape != self.d_mm.shape:
            raise ValueError("DistanceTrack arrays disagree in length")

    def __len__(self) -> int:
        return len(self.t_s)

    @classmethod
    def from_samples(cls, samples: Sequence[DistanceSample], latency_s: float = 0.0) -> DistanceTrack:
        t = np.array([s.host_ns for s in samples], dtype=float) * 1e-9 - latency_s
        d = np.array([np.nan if s.d_mm is None else s.d_mm for s in samples], dtype=float)
        return cls(t, d)

    @property
    def n_no_reading(self) -> int:
        return int(np.count_nonzero(~np.isfinite(self.d_mm)))


@dataclass(frozen=True)
class Pairs:
    """Struct of arrays: distance d_mm at corrected time t_s, with the interpolated pose (R, p).

    R is a blend of the rotations around the pair (PoseTrack.blend), so R t + p is the interpolated tip.

    index: position of each pair's distance in the DistanceTrack; bracket: earlier bracketing pose;
    nearest: the nearer bracketing pose (pairs that share it share its noise).
    """

    t_s: FloatArray
    d_mm: FloatArray
    R: FloatArray
    p_mm: FloatArray
    index: IntArray
    bracket: IntArray
    nearest: IntArray
    cov_p_mm2: FloatArray | None
    cov_r_rad2: FloatArray | None
    noise_gain: FloatArray  # Σ weights² (PoseTrack.tip_weights): an interpolated tip averages poses' noise
    d_gain: FloatArray  # variance of d_mm in units of σ_d² (1 for a raw reading, < 1 for a local fit)
    d_slope: FloatArray  # ∂d/∂t at the pair (mm/s), for pose-time pairs; 0 otherwise

    def __len__(self) -> int:
        return len(self.t_s)

    def tips(self, tip_in_marker_mm: FloatArray) -> FloatArray:
        return np.asarray(self.R @ np.asarray(tip_in_marker_mm) + self.p_mm)

    def subset(self, mask: BoolArray | IntArray) -> Pairs:
        return _take_rows(self, mask)

    @staticmethod
    def empty() -> Pairs:
        z3, z0, zi = np.zeros((0, 3)), np.zeros(0), np.zeros(0, dtype=np.int64)
        return Pairs(z0, z0, np.zeros((0, 3, 3)), z3, zi, zi, zi, None, None, z0, z0, z0)

    @staticmethod
    def concat(parts: Sequence[Pairs]) -> Pairs:
        """The pairs of every part in order (per-pose covariances only if every part has them)."""

        def cat(name: str) -> Any:
            return np.concatenate([getattr(p, name) for p in parts])

        def opt(name: str) -> Any:
            return None if any(getattr(p, name) is None for p in parts) else cat(name)

        return Pairs(
            cat("t_s"),
            cat("d_mm"),
            cat("R"),
            cat("p_mm"),
            cat("index"),
            cat("bracket"),
            cat("nearest"),
            opt("cov_p_mm2"),
            opt("cov_r_rad2"),
            cat("noise_gain"),
            cat("d_gain"),
            cat("d_slope"),
        )


_Rows = TypeVar("_Rows", PoseTrack, Pairs)
_ROW_FIELDS: dict[type[Any], tuple[str, ...]] = {
    c: tuple(f.name for f in fields(c)) for c in (PoseTrack, Pairs)
}


def _take_rows(rows: _Rows, index: BoolArray | IntArray | slice) -> _Rows:
    """`rows` with every per-row array indexed alike; an absent per-pose covariance (None) stays absent."""
    taken: list[Any] = [
        None if (c := getattr(rows, n)) is None else c[index] for n in _ROW_FIELDS[type(rows)]
    ]
    return type(rows)(*taken)


@dataclass(frozen=True)
class PairingStats:
    n_distances: int
    n_no_reading: int
    n_no_pose: int  # a reading with no usable pose at its time (gap, tool missing, outside the track)
    n_pairs: int


def pair_streams(
    poses: PoseTrack,
    distances: DistanceTrack,
    time_offset_s: float = 0.0,
    max_gap_s: float = DEFAULT_MAX_GAP_S,
) -> tuple[Pairs, PairingStats]:
    """Pair every reading with the pose interpolated at t − τ."""
    has = np.isfinite(distances.d_mm)
    tq = distances.t_s - time_offset_s
    i0, w, ok = poses.brackets(tq, max_gap_s)
    use = has & ok
    idx = np.nonzero(use)[0].astype(np.int64)
    R, p, gain = poses.blend(i0[use], w[use])
    cp, cr = poses.cov_at(i0[use], w[use])
    wu = w[use]
    nearest = np.where(wu < 0.5, i0[use], i0[use] + 1)
    ones = np.ones(len(idx))
    pairs = Pairs(tq[use], distances.d_mm[use], R, p, idx, i0[use], nearest, cp, cr, gain, ones, 0.0 * ones)
    stats = PairingStats(len(distances), int((~has).sum()), int((has & ~ok).sum()), len(idx))
    return pairs, stats


def pair_at_poses(
    poses: PoseTrack,
    distances: DistanceTrack,
    time_offset_s: float = 0.0,
    max_gap_s: float = DEFAULT_MAX_GAP_S,
    pose_subset: IntArray | None = None,
) -> tuple[Pairs, PairingStats]:
    """Pair every valid pose with the distance fitted (local line) to the readings around t + τ.

    Used when poses are slower than readings: a pose then meets exactly one pair, so pairs carry
    independent pose noise (interpolating a slow, noisy pose stream at every reading would give several
    readings one shared pose error, and weights and covariance would be wrong). The readings within half
    a pose period either side are all used, so no distance information is thrown away.
    """
    has = np.isfinite(distances.d_mm)
    td, dd = distances.t_s[has], distances.d_mm[has]
    period = float(np.median(np.diff(poses.t_s))) if len(poses) > 1 else max_gap_s
    half = 0.5 * period
    ks = np.nonzero(poses.valid)[0] if pose_subset is None else pose_subset
    if len(td) == 0:  # no reading yet (probe out of range): nothing to pair, and no td[-1] to look at
        ks = ks[:0]
    tc = poses.t_s[ks] + time_offset_s  # the pose's instant on the distance clock
    lo = np.searchsorted(td, tc - half, side="left")
    hi = np.searchsorted(td, tc + half, side="right")
    n = hi - lo
    ok = n >= 2
    # Local linear regression d(t) ≈ a + b (t − tc), vectorised through cumulative sums.
    c1 = np.r_[0.0, np.cumsum(td)]
    c2 = np.r_[0.0, np.cumsum(td * td)]
    cd = np.r_[0.0, np.cumsum(dd)]
    ctd = np.r_[0.0, np.cumsum(td * dd)]
    nn = np.maximum(n, 1).astype(float)
    st = (c1[hi] - c1[lo]) - nn * tc
    stt = (c2[hi] - c2[lo]) - 2 * tc * (c1[hi] - c1[lo]) + nn * tc * tc
    sd = cd[hi] - cd[lo]
    std = (ctd[hi] - ctd[lo]) - tc * sd
    den = nn * stt - st * st
    good = ok & (den > 1e-12 * np.maximum(nn * stt, 1e-30))
    safe = np.where(good, den, 1.0)
    b = np.where(good, (nn * std - st * sd) / safe, 0.0)
    a = np.where(good, (sd - b * st) / nn, np.where(n >= 1, sd / nn, np.nan))
    gain = np.where(good, stt / safe, 1.0 / nn)  # var(a)/σ² of a least-squares intercept
    use = (n >= 1) & np.isfinite(a)
    use &= (n >= 2) | (np.abs(tc - np.where(n >= 1, td[np.minimum(lo, len(td) - 1)], np.inf)) <= half)
    k = ks[use].astype(np.int64)
    R = poses.R[k]
    ones = np.ones(len(k))
    cp = None if poses.cov_p_mm2 is None else poses.cov_p_mm2[k]
    cr = None if poses.cov_r_rad2 is None else poses.cov_r_rad2[k]
    pairs = Pairs(poses.t_s[k], a[use], R, poses.p_mm[k], k, k, k, cp, cr, ones, gain[use], b[use])
    n_no_pose = int(np.count_nonzero(has)) - int(n[use].sum())
    stats = PairingStats(len(distances), int((~has).sum()), max(n_no_pose, 0), len(k))
    return pairs, stats


def pair_one(
    poses: PoseTrack, dists: DistanceTrack, k: int, tau: float, max_gap_s: float
) -> tuple[Pairs, int]:
    """pair_streams for the single reading k (the same rule: tip blend, gap, validity), without its array
    set-up: the live filter's usual case, one new reading. Returns its pair (none for no reading) and 1
    if it had no usable pose, else 0."""
    d = float(dists.d_mm[k])
    if math.isnan(d):  # no reading
        return Pairs.empty(), 0
    tq = float(dists.t_s[k]) - tau
    t = poses.t_s
    i0 = min(max(int(np.searchsorted(t, tq, side="right")) - 1, 0), len(t) - 2)
    dt = float(t[i0 + 1] - t[i0])
    w = (tq - float(t[i0])) / dt if dt > 0 else 0.0
    if not (0.0 <= w <= 1.0 and dt <= max_gap_s and poses.valid[i0] and poses.valid[i0 + 1]):
        return Pairs.empty(), 1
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
    i0s, nears = np.array([i0], dtype=np.int64), np.array([near], dtype=np.int64)
    return Pairs(np.array([tq]), np.array([d]), r, p, idx, i0s, nears, cp, cr, gain, one, 0.0 * one), 0
