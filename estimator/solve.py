"""Batch solvers: seed localisation, tip calibration, joint time offset, and the paper's baseline.

Model (design §1): ||s − (R_i t + p_i)|| = d_i + noise, with s the seed (tracker frame), t the tip (marker
frame) and the pose taken at the reading's time minus τ. seedloc fits the *range* residual (not the squared
form), normalised by each pair's noise σ_i (quality.range_variance), with a Cauchy loss whose scale follows
the residuals' MAD, and an errors-in-variables correction of the predicted range for noisy poses.

The optimiser is a damped IRLS Gauss–Newton (an MM scheme for the Cauchy cost): σ_i, the EIV term and the
robust weights are refreshed at each iteration from the current estimate. The covariance is k²(JᵀWJ)⁻¹ with
k = max(1, robust residual scale), so an optimistic noise spec is caught by the data.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import uniform_filter1d
from scipy.optimize import least_squares

from seedloc.estimator import quality
from seedloc.estimator.quality import NoiseSpec
from seedloc.estimator.sync import (
    DEFAULT_MAX_GAP_S,
    DistanceTrack,
    PairingStats,
    Pairs,
    PoseTrack,
    pair_streams,
)

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]

CAUCHY_C = 2.385  # 95 % efficiency at the Gaussian: the loss wherever the residuals are not yet clean...
# ...and the final fit's constants to choose from by the residuals' own tails (_tuning_for); never below the
# default: on heavy-tailed readings the independent-readings criterion asks for less, and costs accuracy.
TUNING_GRID = (CAUCHY_C, 3.0, 4.0, 5.0, 6.5, 8.0)
MAD_TO_SIGMA = 1.4826
SMOOTH_N = 31  # readings (~0.7 s at 45 Hz) over which the per-reading noise level is averaged
BLOCK_MIN_S, BLOCK_MAX_S, MAX_BLOCKS = 0.2, 1.0, 400  # sandwich time blocks (_blocks)
SLOW_PHI_GRID = np.linspace(0.0, 0.98, 50)  # _slow_meat: the slow component's block-to-block correlation
GATE_ROUNDS = 3  # gate gross pose errors, refit, gate again: at most this often (_gate_until_clean)
WITNESS_WEIGHT = 0.25  # _cleared_poses: a reading leaning on a pose by this much can clear it
IN_LINE_CHI2 = quality.CHI2_3_99  # _in_line_poses: a pose this close to its neighbours' motion can be cleared
NOISE_ROUNDS = 2  # learn the noise components, then re-fit, this many times (_final)
TRIM_SD = 3.0  # noise_weights: residuals beyond this many robust sd teach the noise nothing...
TRIM_VAR = 0.9733  # ...and the Gaussian's variance within ±3 sd is this fraction of its own
EIV_REL_SD = 0.5  # the EIV correction's uncertainty, as a fraction of the shift it makes (_final)
MIN_TIP_EXTENT_MM = 2.0  # localize refuses an acquisition whose tip stayed within this (_require_motion)
TAU_IDENTIFIED_FRACTION = 0.5  # τ's posterior sd below this fraction of its prior's: identified


class SolveError(ValueError):
    """The data cannot determine what was asked (too few pairs, degenerate geometry); the message says why."""


@dataclass(frozen=True)
class SolveOptions:
    spec: NoiseSpec = field(default_factory=NoiseSpec)
    robust: bool = True
    eiv: bool = True
    time_offset_s: float | None = 0.0  # None: solve τ jointly (profile, then refine)
    tau_prior_s: float = 0.0  # solving τ: the configured τ, the centre of its prior...
    tau_prior_sd_s: float = 0.1  # ...and its spread; weak, but it holds τ where the motion cannot tell it
    tau_range_s: float = 0.2
    tau_step_s: float = 0.02
    max_gap_s: float = DEFAULT_MAX_GAP_S
    outlier_k: float = 3.0
    min_pairs: int = 20
    max_iter: int = 60
    max_tip_sd_mm: float = 0.5  # tip calibration refuses above this (largest tip std)
    min_tilt_spread_deg: float = 5.0
    # The tip's own uncertainty (marker frame, mm², 3×3 rows; `calibrate-tip`'s tip_covariance_mm2), carried
    # into the seed's covariance: one error shared by every reading, which no amount of data averages out.
    tip_cov_mm2: tuple[tuple[float, float, float], ...] | None = None

    def __post_init__(self) -> None:
        if self.tip_cov_mm2 is not None:
            check_tip_covariance(self.tip_cov_mm2)


def check_tip_covariance(c: object) -> FloatArray:
    """A tip covariance as a 3×3 array, or ValueError naming what is wrong with it."""
    try:
        a = np.asarray(c, dtype=float)
    except (TypeError, ValueError):
        raise ValueError("tip covariance must be a 3×3 matrix of numbers (mm²)") from None
    if a.shape != (3, 3) or not np.all(np.isfinite(a)):
        raise ValueError("tip covariance must be a 3×3 matrix of finite numbers (mm²)")
    if (
        not np.allclose(a, a.T, rtol=1e-6, atol=1e-12)
        or float(np.linalg.eigvalsh(0.5 * (a + a.T))[0]) < -1e-9
    ):
        raise ValueError("tip covariance must be symmetric and positive semi-definite")
    return a


def tip_cov_rows(c: object) -> tuple[tuple[float, float, float], ...]:
    """A tip covariance (any 3×3 array-like) checked and as the rows SolveOptions and LiveConfig hold."""
    a = check_tip_covariance(c)
    return tuple((float(r[0]), float(r[1]), float(r[2])) for r in a)


def with_range_offset(
    tip_cov_mm2: object | None, tip_mm: object, sd_mm: float
) -> tuple[tuple[float, float, float], ...] | None:
    """The tip's covariance (None: an exact tip) with a range-offset budget of sd_mm along the tip's axis.

    An offset of every range that stays nearly constant over the data (a probe's bias left after its
    calibration, a slow drift of its readings) is, with the tip fixed, to first order a seed shift along
    the mean line of sight: the fit takes it up and no residual shows it (docs/benchmarks.md, drift). A tip
    error along the probe axis changes every range by about as much, which is how the budget is carried:
    the seed's covariance then counts it as it counts the tip's uncertainty, and the readings of a tilting
    probe tell part of it from a seed shift. Only a bench measurement can say how large it is.
    """
    if not (np.isfinite(sd_mm) and sd_mm >= 0):
        raise ValueError(f"the range offset's sd must be a finite number of mm >= 0, got {sd_mm!r}")
    if sd_mm == 0:
        return None if tip_cov_mm2 is None else tip_cov_rows(tip_cov_mm2)
    tip = np.asarray(tip_mm, dtype=float)
    axis = tip / max(float(np.linalg.norm(tip)), 1e-9)
    base = np.zeros((3, 3)) if tip_cov_mm2 is None else check_tip_covariance(tip_cov_mm2)
    return tip_cov_rows(base + sd_mm**2 * np.outer(axis, axis))


def _whitener(cov: FloatArray, floor_mm: float = 1e-4) -> FloatArray:
    """W with Wᵀ W = cov⁻¹: a prior's rows. A direction the covariance calls exact is held to floor_mm."""
    w, v = np.linalg.eigh(0.5 * (cov + cov.T))
    return np.asarray((v / np.sqrt(np.maximum(w, floor_mm**2))).T, dtype=float)


@dataclass(frozen=True)
class Fit:
    """Outcome of one IRLS solve: parameters, covariance, residuals and their robust statistics.

    The covariance is computed when first asked for: most solves (fresh starts that lose, the fit
    without EIV that measures the correction, τ steps, the fit before a gate) use only x and the
    residuals, and the sandwich with its slow component was a quarter of an anchor's time."""

    x: FloatArray
    z: FloatArray  # residuals normalised by σ_i
    resid_mm: FloatArray  # residuals in mm (predicted − measured)
    weights: FloatArray
    scale: float  # robust scale k (>= 1: residuals are at least as large as the spec says)
    tuning: float | None  # the Cauchy constant in units of k (None: least squares)
    cost: float
    iterations: int
    converged: bool
    u: FloatArray
    ranges_mm: FloatArray
    cov_of: Callable[[], FloatArray] = field(repr=False, compare=False)

    @cached_property
    def cov(self) -> FloatArray:
        return self.cov_of()

    @property
    def c_z(self) -> float | None:
        """The Cauchy constant in units of z, tuning × scale (None: least squares)."""
        return None if self.tuning is None else self.tuning * self.scale


@dataclass(frozen=True)
class Diagnostics:
    """What a person judges a solve by (the cart's calibration page): each paired reading's range residual
    at the solution, whether the fit used or rejected it, and τ's profile when τ was solved.

    Computed alongside the solve from values it already has; it changes none of its results.
    """

    t_s: FloatArray  # each reading's own time (the distance stream's clock), whatever τ came out
    d_mm: FloatArray  # the measured range
    resid_mm: FloatArray  # predicted − measured, at the solution
    inlier: BoolArray  # False: rejected as an outlier (|z| > outlier_k · robust scale)
    tau_grid_s: FloatArray  # the candidate τ of the profile; empty when τ was given
    tau_cost: FloatArray  # what the profile minimised at each τ: robust cost plus τ prior's penalty
    tau_rms_mm: FloatArray  # the inliers' range-residual RMS at each τ (mm)


def _no_profile() -> tuple[FloatArray, FloatArray, FloatArray]:
    return np.zeros(0), np.zeros(0), np.zeros(0)


def _profile_rms(f: Fit, opts: SolveOptions) -> float:
    """The inliers' range-residual RMS of one profile fit (NaN when it has none)."""
    inl = np.abs(f.z) <= opts.outlier_k * f.scale
    return float(np.sqrt(np.mean(f.resid_mm[inl] ** 2))) if inl.any() else float("nan")


def _diagnostics(
    model: _Model, fit: Fit, inl: BoolArray, profile: list[tuple[float, float, float]]
) -> Diagnostics:
    grid, cost, rms = (
        (np.asarray(c, dtype=float) for c in zip(*profile, strict=True)) if profile else _no_profile()
    )
    return Diagnostics(
        t_s=np.asarray(model.dist.t_s[model.pairs.index], dtype=float),
        d_mm=np.asarray(model.pairs.d_mm, dtype=float),
        resid_mm=np.asarray(fit.resid_mm, dtype=float),
        inlier=np.asarray(inl, dtype=bool),
        tau_grid_s=grid,
        tau_cost=cost,
        tau_rms_mm=rms,
    )


@dataclass(frozen=True, kw_only=True)
class FitReport:
    """What every solve reports of its fit beside its estimate: τ, the residuals, what became of every
    reading (used, rejected as outlier, no distance, no pose at its time)."""

    time_offset_s: float
    time_offset_sd_s: float | None
    residual_rms_mm: float
    robust_scale: float
    cauchy_c: float | None  # the loss's constant in robust sd (_tuning_for; None: least squares)
    n_used: int
    n_rejected: int
    pairing: PairingStats
    iterations: int
    diagnostics: Diagnostics | None = field(default=None, repr=False, compare=False)

    def fit_dict(self) -> dict[str, object]:
        return {
            "time_offset_s": self.time_offset_s,
            "time_offset_sd_s": self.time_offset_sd_s,
            "residual_rms_mm": self.residual_rms_mm,
            "robust_scale": self.robust_scale,
            "cauchy_c": self.cauchy_c,
            "n_used": self.n_used,
            "n_rejected": self.n_rejected,
            "n_distances": self.pairing.n_distances,
            "n_no_reading": self.pairing.n_no_reading,
            "n_no_pose": self.pairing.n_no_pose,
        }


def _fit_report(
    model: _Model,
    fit: Fit,
    inl: BoolArray,
    tau: float,
    tau_sd: float | None,
    profile: list[tuple[float, float, float]],
) -> dict[str, Any]:
    """FitReport's fields of a final fit whose inliers are `inl`, for either solution's constructor."""
    return {
        "time_offset_s": tau,
        "time_offset_sd_s": tau_sd,
        "residual_rms_mm": float(np.sqrt(np.mean(fit.resid_mm[inl] ** 2))) if inl.any() else float("nan"),
        "robust_scale": fit.scale,
        "cauchy_c": fit.tuning,
        "n_used": int(inl.sum()),
        "n_rejected": int((~inl).sum()),
        "pairing": model.stats,
        "iterations": fit.iterations,
        "diagnostics": _diagnostics(model, fit, inl, profile),
    }


@dataclass(frozen=True, kw_only=True)
class SeedSolution(FitReport):
    seed_mm: FloatArray
    covariance_mm2: FloatArray
    r95_mm: float
    weak_axis: FloatArray
    gdop: float
    condition: float
    cells: NDArray[np.int64]
    inliers: BoolArray
    noise: NoiseSpec  # the noise components in use: learned from the residuals, the configured as prior
    time_offset_identified: bool | None = None  # None: τ was given, not solved
    n_gated_poses: int = 0  # valid poses left out as gross pose errors (by the stream and by the gate)
    # The tip (marker frame) as the readings refined it from its calibration (SolveOptions.tip_cov_mm2)
    # and its covariance after them; None where the tip was taken as exact.
    tip_mm: FloatArray | None = None
    tip_covariance_mm2: FloatArray | None = None

    def as_dict(self) -> dict[str, object]:
        tip = (
            {}
            if self.tip_mm is None or self.tip_covariance_mm2 is None
            else {
                "tip_mm": self.tip_mm.tolist(),
                "tip_covariance_mm2": self.tip_covariance_mm2.tolist(),
            }
        )
        return {
            "seed_mm": self.seed_mm.tolist(),
            "covariance_mm2": self.covariance_mm2.tolist(),
            "r95_mm": self.r95_mm,
            "weak_axis": self.weak_axis.tolist(),
            **self.fit_dict(),
            "time_offset_identified": self.time_offset_identified,
            "n_gated_poses": self.n_gated_poses,
            "noise": self.noise.as_dict(),
            "gdop": self.gdop,
            "cond": self.condition,
            "coverage_cells": int(quality.covered(self.cells)),
            **tip,
        }


@dataclass(frozen=True, kw_only=True)
class TipSolution(FitReport):
    tip_mm: FloatArray
    tip_covariance_mm2: FloatArray
    seed_mm: FloatArray
    seed_covariance_mm2: FloatArray
    tilt_spread_deg: float

    def as_dict(self) -> dict[str, object]:
        return {
            "tip_mm": self.tip_mm.tolist(),
            "tip_covariance_mm2": self.tip_covariance_mm2.tolist(),
            "seed_mm": self.seed_mm.tolist(),
            "seed_covariance_mm2": self.seed_covariance_mm2.tolist(),
            **self.fit_dict(),
            "tilt_spread_deg": self.tilt_spread_deg,
        }


# ----- the residual model ----------------------------------------------------------------------------------
class _RangeFit:
    """What both residual models (_Model, PairModel) share: the range model at the current seed, kept as
    last evaluated for _irls (the EIV score bias, the lines of sight of the covariance)."""

    opts: SolveOptions
    m: FloatArray  # readings per shared pose (quality.shared_pose_counts)
    last_ranges: Ranges
    last_score_bias: FloatArray

    def _ranges(
        self, v: FloatArray, sig_tip: FloatArray, tr_sig: FloatArray, pairs: Pairs
    ) -> tuple[Ranges, FloatArray, FloatArray]:
        """The range model from v = seed − tip (N, 3), the residuals (mm) and their inverse sd."""
        rm = range_model(v, sig_tip, tr_sig, self.opts.spec.sigma_d_mm, pairs.d_gain, self.m, self.opts.eiv)
        if rm.score_bias is not None:
            self.last_score_bias = rm.score_bias
        self.last_ranges = rm
        return rm, rm.pred - pairs.d_mm, 1.0 / np.sqrt(rm.var)


class _Model(_RangeFit):
    """Normalised range residuals and their Jacobian for parameters [s] + [t] (fit_tip) + [τ] (fit_tau).

    With fit_tau, the pairs are re-interpolated at each τ from a fixed set of readings, so the residual
    vector keeps its length while τ moves.
    """

    def __init__(
        self,
        poses: PoseTrack,
        dist: DistanceTrack,
        tau0: float,
        opts: SolveOptions,
        fit_tip: bool,
        fit_tau: bool,
        tip_mm: FloatArray | None,
        tip_cov_mm2: FloatArray | None = None,
    ) -> None:
        self.poses, self.dist, self.opts = poses, dist, opts
        self.fit_tip, self.fit_tau = fit_tip, fit_tau
        self.tip_fixed = None if tip_mm is None else np.asarray(tip_mm, dtype=float)
        # With fit_tip, tip_cov_mm2 makes tip_mm a prior (three pseudo-measurement rows): the tip is
        # refined by the readings as far as they tell it, and held by its calibration where they do not.
        self.tip_whiten = None if tip_cov_mm2 is None else _whitener(tip_cov_mm2)
        # Every reading is paired with the pose interpolated at its time, also when poses come slower:
        # interpolation halves a slow camera's noise between frames, and the sandwich covariance counts
        # the readings that share a frame's error (pairing at the poses instead cost 0.3 mm on
        # camera-grade data, benchmarks/honesty.py).
        self.pairs, self.stats = pair_streams(poses, dist, tau0, opts.max_gap_s)
        self.tau0 = tau0
        if fit_tau:
            # Keep the readings usable over a small window of τ, so the set does not change under us.
            keep = np.ones(len(self.pairs), dtype=bool)
            for dtau in (-0.03, 0.03):
                _, _, ok = poses.brackets(self.pairs.t_s - dtau, opts.max_gap_s)
                keep &= ok
            self.pairs = self.pairs.subset(keep)
            self.t_dist = dist.t_s[self.pairs.index]
        self.m = quality.shared_pose_counts(self.pairs.nearest)
        # What learn_noise takes as its prior every round: the tracker's own per-pose covariances, else
        # the pose stream's jitter (quality.pose_jitter) or the configured noise; never a previous round's
        # estimate (that would count the data twice). The jitter is computed when first needed.
        self.noise_prior: tuple[NoiseSpec, FloatArray | None, FloatArray | None, bool] | None = None
        self.n_params = 3 + (3 if fit_tip else 0) + (1 if fit_tau else 0)
        self.n_data = len(self.pairs)
        self._sig: FloatArray = np.zeros((0, 3, 3))
        self._tr_sig: FloatArray = np.zeros(0)
        self._sig_key: tuple[bytes, NoiseSpec] | None = None

    def split(self, x: FloatArray) -> tuple[FloatArray, FloatArray, float]:
        s = x[:3]
        t = x[3:6] if self.fit_tip else self.tip_fixed
        assert t is not None
        tau = float(x[self.n_params - 1]) if self.fit_tau else self.tau0
        return s, t, tau

    def _pairs_at(self, tau: float) -> Pairs:
        """The pairs at τ (re-interpolated from the fixed set of readings when τ is a parameter)."""
        if not self.fit_tau:
            return self.pairs
        tq = self.t_dist - tau
        i0, w, _ = self.poses.brackets(tq, np.inf)
        R, p, gain = self.poses.blend(i0, w)
        pr = replace(self.pairs, t_s=tq, R=R, p_mm=p, bracket=i0, noise_gain=gain)
        return pr

    def _tip_covariance(self, t: FloatArray, pr: Pairs) -> tuple[FloatArray, FloatArray]:
        """Σ_i of every pair's measured tip and its trace, cached while the tip and the noise model stay the same.

        With τ a parameter the rotations at the fixed τ0 are used: a noise model need not follow the
        few milliseconds τ moves, and the cost (one 3×3 product per pair) is most of an evaluation.
        """
        key = (t.tobytes(), self.opts.spec)
        if self._sig_key != key:
            base = self.pairs if self.fit_tau else pr
            sig = quality.tip_covariance(base.R, t, self.opts.spec, base.cov_p_mm2, base.cov_r_rad2)
            self._sig, self._sig_key = sig * base.noise_gain[:, None, None], key
            self._tr_sig = np.trace(self._sig, axis1=-2, axis2=-1)
        if self.fit_tau and self.pairs is not pr:
            ratio = pr.noise_gain / self.pairs.noise_gain
            return np.asarray(self._sig * ratio[:, None, None]), self._tr_sig * ratio
        return self._sig, self._tr_sig

    def learn_noise(self, x: FloatArray, scale: float | None) -> None:
        """Re-estimate the noise components from the residuals at x (quality.learn_noise), and use them
        from now on in place of the configured spec and any per-pose covariances."""
        _, t, tau = self.split(x)
        pr = self._pairs_at(tau)
        z, _, resid, u, _ = self.evaluate(x)
        z = z[: self.n_data]
        w = noise_weights(z, _robust_scale(z) if scale is None else scale)
        spec, cov_p, cov_r, measured = self._noise_prior()
        learned = quality.learn_noise(
            resid,
            u,
            pr.R,
            t,
            pr.d_gain,
            pr.noise_gain,
            w,
            spec,
            cov_p,
            cov_r,
            TRIM_VAR,
            pose_measured=measured,
        )
        self.opts = replace(self.opts, spec=learned)
        self.pairs = replace(self.pairs, cov_p_mm2=None, cov_r_rad2=None)

    def _noise_prior(self) -> tuple[NoiseSpec, FloatArray | None, FloatArray | None, bool]:
        if self.noise_prior is None:
            cp, cr = self.pairs.cov_p_mm2, self.pairs.cov_r_rad2
            spec, measured = (
                (self.opts.spec, False)
                if cp is not None
                else quality.prior_from_poses(self.opts.spec, self.poses)
            )
            self.noise_prior = (spec, cp, cr, measured)
        return self.noise_prior

    def evaluate(self, x: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
        """z (N,), J (N, P), resid_mm (N,), u (N, 3), ranges (N,)."""
        s, t, tau = self.split(x)
        pr = self._pairs_at(tau)
        sig_tip, tr_sig = self._tip_covariance(t, pr)
        rm, resid, inv_sd = self._ranges(s - (pr.R @ t + pr.p_mm), sig_tip, tr_sig, pr)
        r, u = rm.r, rm.u
        z = resid * inv_sd
        cols = [u]
        if self.fit_tip:
            cols.append(-(np.swapaxes(pr.R, 1, 2) @ u[:, :, None])[:, :, 0])  # ∂r/∂t = −uᵀR
        if self.fit_tau:
            vel = self.poses.tip_velocity(pr.bracket, pr.t_s, t)  # the motion's, not the noise's (rates)
            cols.append((u * vel).sum(axis=1)[:, None])  # q(t − τ): ∂r/∂τ = u·q̇
        jac = np.concatenate(cols, axis=1) * inv_sd[:, None]
        if self.fit_tau:  # τ's prior, one pseudo-measurement row after the data
            row = np.zeros((1, jac.shape[1]))
            row[0, -1] = 1.0 / self.opts.tau_prior_sd_s
            z = np.r_[z, (tau - self.opts.tau_prior_s) / self.opts.tau_prior_sd_s]
            jac = np.vstack([jac, row])
        if self.fit_tip and self.tip_whiten is not None and self.tip_fixed is not None:
            rows = np.zeros((3, jac.shape[1]))
            rows[:, 3:6] = self.tip_whiten
            z = np.r_[z, self.tip_whiten @ (t - self.tip_fixed)]
            jac = np.vstack([jac, rows])
        return z, jac, resid, u, r


def noise_weights(z: FloatArray, scale: float) -> FloatArray:
    """Weights for learning the noise from squared residuals: the readings within 3 robust sd count, the
    rest not at all. A squared residual weighs an outlier's pull twice over (8 % gross pose errors inflated
    Σ, and so the EIV corrections, 2–3×); a soft robust weight instead would bias every variance low."""
    return np.asarray(np.abs(z) <= TRIM_SD * scale, dtype=float)


class Ranges(NamedTuple):
    """The range model at the current seed: what every solver and the live update share."""

    r: FloatArray  # geometric range from the measured tip (mm)
    u: FloatArray  # unit line of sight tip → seed
    pred: FloatArray  # the range the probe should read (EIV-corrected when asked)
    var: FloatArray  # the reading's variance about pred (mm²)
    score_bias: FloatArray | None  # the second EIV term per reading (None without EIV)
    sig_tip: FloatArray  # the tips' covariances it was computed with (N, 3, 3)


def range_model(
    v: FloatArray,
    sig_tip: FloatArray,
    tr_sig: FloatArray,
    sigma_d_mm: float,
    d_gain: FloatArray,
    shared: FloatArray | float,
    eiv: bool,
    smooth_n: int = SMOOTH_N,
) -> Ranges:
    """Range, its variance and the EIV corrections from v = seed − tip (N, 3) and the tips' covariances.

    The variance is σ_d² (times the reading's gain) plus the tip noise along the line of sight, uᵀΣu, once
    per reading that shares the pose (`shared`). uᵀΣu depends on the probe's tilt against the line of
    sight, and the measured tilt carries the same pose error as the residual: weighting by it biases the
    fit (by ~0.2 mm at 1° rotation noise). Its average over `smooth_n` neighbouring readings is nearly
    free of that error and keeps the geometry's slow variation (1: a single reading, as it comes).
    With `eiv`, the cross-track tip noise's lengthening of the range is undone (_eiv_range), and the
    second term, the noisy line of sight ũ correlated with the range error (−u·e), which biases the normal
    equations by P⊥Σu/r per reading, is returned for the final Gauss–Newton steps: for anisotropic noise
    (a camera's depth axis) the largest bias of all, 0.5 mm at 1/1/3 mm.
    """
    r = np.linalg.norm(v, axis=1)
    u = v / np.maximum(r, 1e-9)[:, None]
    su = (sig_tip @ u[:, :, None])[:, :, 0]  # Σu, one batched matmul (einsum is 5× slower here)
    along_raw = (u * su).sum(axis=1)
    along = (
        uniform_filter1d(along_raw, size=min(smooth_n, len(u)), mode="nearest")
        if smooth_n > 1 and len(u) > 1
        else along_raw
    )
    var = sigma_d_mm**2 * d_gain + shared * along
    if not eiv:
        return Ranges(r, u, r, var, None, sig_tip)
    pred, var = _eiv_range(r, np.maximum(tr_sig - along, 0.0), var)
    score_bias = (su - u * along_raw[:, None]) / (np.maximum(r, 1.0) * var)[:, None]
    return Ranges(r, u, pred, var, score_bias, sig_tip)


def line_of_sight_spread(rm: Ranges) -> FloatArray:
    """What the tip noise adds to each reading's apparent information, P⊥ΣP⊥/(r² var) (N, 3, 3).

    The line of sight from a noisy tip scatters by δu ≈ −P⊥e/r: uuᵀ/var, the information a reading seems
    to give, is E[ũũᵀ] = uuᵀ + P⊥ΣP⊥/r², more spread, and so more lateral information, than the seed's
    true lines of sight give. P⊥ΣP⊥ = Σ − u(Σu)ᵀ − (Σu)uᵀ + (uᵀΣu) uuᵀ. Computed for the covariance only:
    it costs a third as much again as range_model.
    """
    u, sig_tip = rm.u, rm.sig_tip
    su = (sig_tip @ u[:, :, None])[:, :, 0]
    usu = u[:, :, None] * su[:, None, :]
    along = (u * su).sum(axis=1)
    perp = sig_tip - usu - np.swapaxes(usu, 1, 2) + along[:, None, None] * (u[:, :, None] * u[:, None, :])
    rr = np.maximum(rm.r, 1.0)
    return np.asarray(perp / (rr * rr * rm.var)[:, None, None])


def _eiv_range(r: FloatArray, perp: FloatArray, var: FloatArray) -> tuple[FloatArray, FloatArray]:
    """The EIV-corrected predicted range and its variance, from the cross-track tip variance perp.

    Tip noise across the line of sight inflates the range seen from the noisy tip: E||s − q̃||² ≈ r² +
    tr(P⊥Σ); undo it, bounded where noise rivals the range. The squared cross-track error is itself noisy:
    it adds perp²/4r² to the range variance, which counts at short range.
    """
    pred = np.sqrt(np.maximum(r * r - perp, 0.25 * r * r))
    return pred, var + perp * perp / (4.0 * np.maximum(r * r, 1.0))


class PairModel(_RangeFit):
    """Residuals over a fixed set of pairs with the tip known: what the live filter re-solves.

    Per-pair constants (tips, tip covariances) are computed once. Optional extras:
    - a Gaussian prior on the seed (the first reading's guess), as three pseudo-measurement rows;
    - a constant seed velocity (tracking mode): s(t_i) = s + v (t_i − t_ref), parameters [s, v].
    """

    fit_tau = False

    def __init__(
        self,
        pairs: Pairs,
        tip_mm: FloatArray,
        opts: SolveOptions,
        prior: tuple[FloatArray, FloatArray | float] | None = None,
        velocity_t_ref: float | None = None,
        velocity_sd_mm_s: float = 1.0,
        tips_mm: FloatArray | None = None,
        sig_tip: FloatArray | None = None,
    ) -> None:
        self.pairs, self.opts = pairs, opts
        self.tip = np.asarray(tip_mm, dtype=float)
        self.q = pairs.tips(self.tip) if tips_mm is None else tips_mm
        if sig_tip is None:
            sig = quality.tip_covariance(pairs.R, self.tip, opts.spec, pairs.cov_p_mm2, pairs.cov_r_rad2)
            sig_tip = sig * pairs.noise_gain[:, None, None]
        self.sig_tip = sig_tip
        self.tr_sig = np.trace(self.sig_tip, axis1=-2, axis2=-1)
        self.m = quality.shared_pose_counts(pairs.nearest)
        self.prior = prior
        if prior is not None:
            # A scalar is a standard deviation (mm); a matrix is a covariance (mm²).
            c = (
                np.eye(3) * float(prior[1]) ** 2
                if np.ndim(prior[1]) == 0
                else np.asarray(prior[1], dtype=float)
            )
            self._prior_sqrt_info = np.linalg.cholesky(np.linalg.inv(c)).T
        self.t_ref = velocity_t_ref
        self.velocity_sd = velocity_sd_mm_s
        self.n_data = len(pairs)
        self.n_params = 3 if velocity_t_ref is None else 6

    def seed_at_pairs(self, x: FloatArray) -> FloatArray:
        if self.t_ref is None:
            return np.broadcast_to(x[:3], self.q.shape)
        return np.asarray(x[:3] + (self.pairs.t_s - self.t_ref)[:, None] * x[3:6])

    def evaluate(self, x: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
        rm, resid, inv_sd = self._ranges(
            self.seed_at_pairs(x) - self.q, self.sig_tip, self.tr_sig, self.pairs
        )
        r, u = rm.r, rm.u
        self.last_inv_sd = inv_sd
        z = resid * inv_sd
        cols = [u] if self.t_ref is None else [u, u * (self.pairs.t_s - self.t_ref)[:, None]]
        jac = np.concatenate(cols, axis=1) * inv_sd[:, None]
        if self.prior is not None:
            jp = np.zeros((3, self.n_params))
            jp[:, :3] = self._prior_sqrt_info
            z = np.r_[z, self._prior_sqrt_info @ (x[:3] - self.prior[0])]
            jac = np.vstack([jac, jp])
        if self.t_ref is not None:  # tissue drifts slowly: a prior keeps a short window well posed
            jv = np.zeros((3, self.n_params))
            jv[:, 3:6] = np.eye(3) / self.velocity_sd
            z = np.r_[z, x[3:6] / self.velocity_sd]
            jac = np.vstack([jac, jv])
        return z, jac, resid, u, r


def solve_pairs(
    model: PairModel, x0: FloatArray, max_iter: int = 8, scale: float | None = None, eiv_steps: int = 3
) -> Fit:
    """Warm-started robust solve over a PairModel (the live filter's re-anchor).

    With `scale` given, the robust scale is held (the caller re-estimates it from the returned residuals).
    """
    return _irls(model, x0, model.opts.robust, max_iter, scale, eiv_steps)


def _psi(z: FloatArray, c: float | None) -> tuple[FloatArray, FloatArray]:
    """Cauchy ψ(z) and ψ'(z) ≥ 0 (an outlier, ψ' ≈ 0, informs nothing); z and 1 for least squares (c None)."""
    if c is None:
        return z, np.ones_like(z)
    a = 1.0 + (z / c) ** 2
    return z / a, np.clip((1.0 - (z / c) ** 2) / (a * a), 0.0, None)


def _blocks(t_s: FloatArray) -> tuple[NDArray[np.int64], int]:
    """Time blocks for the sandwich: ~50 or more, each BLOCK_MIN_S..BLOCK_MAX_S long, at most MAX_BLOCKS.

    Readings within a block may share an error (one pose's error, a τ misfit over one stroke, a drift);
    blocks long enough to hold such errors and numerous enough that their sum is a stable estimate.
    """
    if len(t_s) == 0:
        return np.zeros(0, dtype=np.int64), 0
    t0, span = float(np.min(t_s)), float(np.ptp(t_s))
    # At most MAX_BLOCKS: the slow component's kernel is blocks × blocks (an hour-long file at 1 s would
    # need 100 MB for it).
    width = max(min(max(span / 50.0, BLOCK_MIN_S), BLOCK_MAX_S), span / MAX_BLOCKS)
    raw = np.floor((np.asarray(t_s) - t0) / width).astype(np.int64)
    keys, ids = np.unique(raw, return_inverse=True)
    return ids.astype(np.int64), len(keys)


def _covariance(
    z: FloatArray,
    jac: FloatArray,
    c: float | None,
    nd: int,
    t_s: FloatArray | None = None,
    sight_spread: FloatArray | None = None,
) -> FloatArray:
    """Covariance of the estimate: the sandwich H⁻¹ B H⁻¹ of the (Cauchy) M-estimator.

    H = Jᵀ diag(ψ') J is the robust information. The meat B is measured from the data, not assumed:
    - within time blocks, the outer products of each block's summed scores Σψ_i J_i (a cluster sandwich).
      Readings that share one pose error, a misconfigured noise level, anisotropic or heavy-tailed noise
      are all counted as they really scatter;
    - across blocks, a slow component of the residuals (a drifting range offset, a tip error seen through
      slowly changing geometry) from the autocovariance of the blocks' mean residuals, propagated through
      each block's sensitivity Σψ'_i J_i.
    The measured meat (both parts) never lies below the model-based one (Huber's E[ψ²]/E[ψ'] · H) in any
    direction (_floor_meat): a sum over ~60 blocks is noisy (its smallest eigenvalue ~40 % low by chance,
    Marchenko–Pastur), and a narrowing the data only seem to show is the one error a surgeon cannot see.
    With `sight_spread` (line_of_sight_spread, per reading), the bread loses what the tip noise's scatter of
    the measured lines of sight adds to it (_less_noise_spread): 2-mm tip noise at 20 mm looks like lateral
    information the readings do not have.
    Prior rows (beyond nd) add their information as it is.
    Without times (t_s None) it is Huber's asymptotic form, as for independent readings. c is the Cauchy
    constant in units of z (None: least squares).
    """
    zd, jd = z[:nd], jac[:nd]
    psi, dpsi = _psi(zd, c)
    h = jd.T @ (dpsi[:, None] * jd)
    factor = float(np.mean(psi**2) / max(float(np.mean(dpsi)), 1e-12)) if nd else 1.0
    model_meat = factor * h
    meat = model_meat
    if t_s is not None and nd:
        ids, g = _blocks(t_s[:nd])
        if g >= 4:
            scores = np.zeros((g, jd.shape[1]))
            np.add.at(scores, ids, psi[:, None] * jd)
            cluster = scores.T @ scores * (g / (g - 1.0))
            meat = _floor_meat(cluster + _slow_meat(ids, g, psi, dpsi, jd), model_meat)
    h = _bread(h, dpsi, jac, nd, sight_spread)
    if len(z) > nd:
        meat = meat + jac[nd:].T @ jac[nd:]
    hinv = np.linalg.pinv(h)
    cov = hinv @ meat @ hinv
    return np.asarray(0.5 * (cov + cov.T), dtype=float)


def _bread(
    h: FloatArray, dpsi: FloatArray, jac: FloatArray, nd: int, sight_spread: FloatArray | None
) -> FloatArray:
    """The sandwich's bread from the data's robust information h = Jᵀ diag(ψ') J: without the lines of
    sight's noise spread (EIV), plus the prior rows' information (beyond nd)."""
    if sight_spread is not None and nd:
        h = _less_noise_spread(h, np.einsum("n,nij->ij", dpsi, sight_spread[:nd]))
    if len(jac) > nd:
        h = h + jac[nd:].T @ jac[nd:]
    return h


def tip_sensitivity(model: _Model | PairModel, fit: Fit) -> FloatArray:
    """∂x/∂t (P×3): how the parameters move per mm the (fixed) tip is off, at the fit.

    From the estimating equations Σ ψ(z_i) ∂z_i/∂x = 0 (implicit function theorem) with the covariance's
    own bread. The tip enters only through the measured tip q_i = R_i t + p_i, so ∂z_i/∂t = −R_iᵀ ∂z_i/∂s.
    """
    z, jac, _, _, _ = model.evaluate(fit.x)
    nd = model.n_data
    _, dpsi = _psi(z[:nd], fit.c_z)
    jd = jac[:nd]
    spread = line_of_sight_spread(model.last_ranges) if model.opts.eiv else None
    h = _bread(jd.T @ (dpsi[:, None] * jd), dpsi, jac, nd, spread)
    jt = -np.einsum("nji,nj->ni", model.pairs.R, jd[:, :3])
    return np.asarray(-np.linalg.pinv(h) @ (jd.T @ (dpsi[:, None] * jt)), dtype=float)


def tip_term(model: _Model | PairModel, fit: Fit, tip_cov_mm2: object) -> FloatArray:
    """The parameters' covariance (P×P) from the tip's uncertainty: A Σ_t Aᵀ, A = tip_sensitivity."""
    a = tip_sensitivity(model, fit)
    out = a @ np.asarray(tip_cov_mm2, dtype=float) @ a.T
    return np.asarray(0.5 * (out + out.T), dtype=float)


def _less_noise_spread(h: FloatArray, spread: FloatArray) -> FloatArray:
    """The bread without what the tip noise's scatter of the lines of sight adds to the seed's block (EIV).

    The corrected estimating equations (_irls) have this derivative: the EIV score correction moves with the
    seed as P⊥ΣP⊥/r² per reading. Bounded so it takes at most half the information in any direction, where
    the first-order picture (noise well below the range) no longer holds.
    """
    hs = h[:3, :3]
    w, v = np.linalg.eigh(hs)
    if not (len(w) and float(w.min()) > 0):
        return h
    inv_root = v / np.sqrt(w)
    m = inv_root.T @ spread @ inv_root
    lam, q = np.linalg.eigh(0.5 * (m + m.T))
    root = v * np.sqrt(w)
    out = h.copy()
    out[:3, :3] = hs - root @ ((q * np.clip(lam, 0.0, 0.5)) @ q.T) @ root.T
    return out


def _floor_meat(measured: FloatArray, model_meat: FloatArray) -> FloatArray:
    """The measured meat with every eigenvalue relative to the model meat raised to at least 1.

    In the model meat's whitened frame the measured meat is M = V Λ Vᵀ; Λ is clipped below at 1, so the
    covariance widens where the blocks scatter more than the model says and never narrows below it.
    """
    w, v = np.linalg.eigh(model_meat)
    keep = w > 1e-12 * max(float(w.max(initial=0.0)), 1e-300)
    root, inv_root = v[:, keep] * np.sqrt(w[keep]), v[:, keep] / np.sqrt(w[keep])
    m = inv_root.T @ measured @ inv_root
    lam, q = np.linalg.eigh(0.5 * (m + m.T))
    return np.asarray(root @ ((q * np.maximum(lam, 1.0)) @ q.T) @ root.T, dtype=float)


def _slow_meat(
    ids: NDArray[np.int64], g: int, psi: FloatArray, dpsi: FloatArray, jd: FloatArray
) -> FloatArray:
    """Score covariance between different blocks from a slow residual component (zero when none is seen).

    The blocks' robust mean residuals μ_b show a slow component as autocovariance at lags ≥ 1 (white
    noise has none there). It is used whenever the fit below finds one, however faint: a gate at 2 sd of
    the lag-1 value missed drift often enough to cover 0.88 of the honesty drift family's runs (0.92
    without it), while white-noise families only widen a little (optical mean Mahalanobis² 3.08 → 2.81,
    `python -m benchmarks.honesty_probes batch --family optical --runs 50`; docs/decisions.md).
    The fit has absorbed the component's mean over the acquisition (a constant range offset is, to first
    order, a seed shift along the mean line of sight), so every lag of μ's autocovariance is short by the
    variance v̄ of that mean: c(ℓ) = c_s φ^ℓ is fitted to acov(ℓ) ≈ c_s (φ^ℓ − v̄(φ)), ℓ = 1..L. Fitted
    without v̄, a drift with an 8 s correlation over 30 s of data was seen at half its size, and the
    absorbed part, the one that moves the seed, not at all. The meat gains Σ_{b≠b'} s_b s_b'ᵀ c(|b−b'|),
    with s_b the block's sensitivity Σψ'_i J_i.
    """
    zero = np.zeros((jd.shape[1], jd.shape[1]))
    if g < 8:
        return zero
    sens = np.zeros((g, jd.shape[1]))
    np.add.at(sens, ids, dpsi[:, None] * jd)
    num = np.bincount(ids, weights=psi, minlength=g)
    den = np.bincount(ids, weights=dpsi, minlength=g)
    mu = np.where(den > 1e-9, num / np.maximum(den, 1e-9), 0.0)
    lags = min(g // 4, 30)
    acov = np.array([float(np.mean(mu[: g - ell] * mu[ell:])) for ell in range(lags + 1)])
    if lags < 2:
        return zero
    all_lags, fit_lags = np.arange(1, g), np.arange(1, lags + 1)
    best: tuple[float, float, float] | None = None
    for phi in SLOW_PHI_GRID:
        vbar = (g + 2.0 * float(np.sum((g - all_lags) * phi**all_lags))) / (g * g)
        basis = phi**fit_lags - vbar
        bb = float(basis @ basis)
        if bb <= 1e-12:
            continue
        # The slow part of μ's own variance, c_s (1 − v̄), cannot exceed all of it.
        c_s = min(float(basis @ acov[1:]) / bb, acov[0] / max(1.0 - vbar, 1e-3))
        if c_s <= 0:
            continue
        sse = float(np.sum((acov[1:] - c_s * basis) ** 2))
        if best is None or sse < best[0]:
            best = (sse, c_s, float(phi))
    if best is None:
        return zero
    _, c_s, phi = best
    by_lag = c_s * phi ** np.arange(g)  # one power per lag, looked up: a g×g of powers cost 2 ms a call
    by_lag[0] = 0.0
    kernel = by_lag[np.abs(np.arange(g)[:, None] - np.arange(g)[None, :])]
    return np.asarray(sens.T @ kernel @ sens)


def _cauchy_cost(z: FloatArray, c: float) -> float:
    return float(0.5 * c * c * np.sum(np.log1p((z / c) ** 2)))


def _robust_scale(z: FloatArray) -> float:
    mad = float(np.median(np.abs(z - np.median(z))))
    return max(1.0, MAD_TO_SIGMA * mad)


class _Point(NamedTuple):
    """A parameter vector and the model's evaluation there (what _Model/PairModel.evaluate return)."""

    x: FloatArray
    z: FloatArray
    jac: FloatArray
    resid: FloatArray
    u: FloatArray
    r: FloatArray


def _evaluate_at(model: _Model | PairModel, x: FloatArray) -> _Point:
    return _Point(x, *model.evaluate(x))


def _tuning_for(z: FloatArray, k: float) -> float:
    """The Cauchy constant (units of k) of TUNING_GRID with the least asymptotic variance on these residuals,
    E[ψ²]/E[ψ']² (independent readings): Gaussian tails ask for the largest (nearly least squares, 3 %
    less RMS error on optical-grade data than the default's 95 % efficiency), outliers and heavy tails for the
    default (docs/decisions.md)."""
    u = z / k

    def variance(c: float) -> float:
        a = 1.0 + (u / c) ** 2
        return float(np.mean((u / a) ** 2) / max(float(np.mean((1.0 - (u / c) ** 2) / (a * a))), 1e-12) ** 2)

    return min(TUNING_GRID, key=variance) if len(u) else CAUCHY_C


# Prior rows (beyond nd) are Gaussian, never robust: a prior that the data contradict must still pull.
# c is the Cauchy constant in units of z (None: least squares).
def _irls_cost(z: FloatArray, c: float | None, nd: int) -> float:
    tail = 0.5 * float(z[nd:] @ z[nd:])
    return (0.5 * float(z[:nd] @ z[:nd]) if c is None else _cauchy_cost(z[:nd], c)) + tail


def _irls_weights(z: FloatArray, c: float | None, nd: int) -> FloatArray:
    w = np.ones_like(z) if c is None else 1.0 / (1.0 + (z / c) ** 2)
    w[nd:] = 1.0
    return w


class _Step(NamedTuple):
    point: _Point
    cost: float
    lam: float
    improved: bool  # a damping was found that lowers the cost
    small: bool  # ...and the step it took was negligible


def _damped_step(
    model: _Model | PairModel, pt: _Point, cost: float, c: float | None, lam: float, nd: int
) -> _Step:
    """One Levenberg–Marquardt step: the damping raised until the cost does not rise (at most 10 tries)."""
    w = _irls_weights(pt.z, c, nd)
    h = pt.jac.T @ (w[:, None] * pt.jac)
    g = pt.jac.T @ (w * pt.z)
    for _ in range(10):
        try:
            step = -np.linalg.solve(h + lam * np.diag(np.diag(h) + 1e-12), g)
        except np.linalg.LinAlgError:
            lam *= 10
            continue
        trial = _evaluate_at(model, pt.x + step)
        cn = _irls_cost(trial.z, c, nd)
        if cn <= cost:
            tau_at = model.n_params - 1
            small = np.linalg.norm(step[:6]) < 1e-6 and (not model.fit_tau or abs(step[tau_at]) < 1e-8)
            return _Step(trial, cn, max(lam / 3, 1e-9), True, bool(small))
        lam *= 4
    return _Step(pt, cost, lam, False, False)


def _eiv_refine(model: _Model | PairModel, pt: _Point, c: float | None, nd: int, eiv_steps: int) -> _Point:
    """Solve the bias-corrected estimating equations: a few plain Gauss–Newton steps from the robust
    optimum (the correction is small, so no line search is needed)."""
    for _ in range(eiv_steps):
        w = _irls_weights(pt.z, c, nd)
        h = pt.jac.T @ (w[:, None] * pt.jac)
        g = pt.jac.T @ (w * pt.z)
        corr = np.zeros_like(g)
        corr[:3] = (w[:nd, None] * model.last_score_bias).sum(axis=0)
        step = -np.linalg.solve(h + 1e-9 * np.eye(len(h)), g - corr)
        pt = _evaluate_at(model, pt.x + step)
    return pt


def _irls(
    model: _Model | PairModel,
    x0: FloatArray,
    robust: bool,
    max_iter: int,
    scale: float | None = None,
    eiv_steps: int = 3,
    tuning: float = CAUCHY_C,
) -> Fit:
    """Damped Gauss–Newton on the Cauchy (constant `tuning` robust sd) or squared cost; the robust scale is
    re-estimated as it goes."""
    pt = _evaluate_at(model, np.asarray(x0, dtype=float).copy())
    nd = getattr(model, "n_data", len(pt.z))
    k = _robust_scale(pt.z[:nd]) if (robust and scale is None) else (scale or 1.0)
    t = tuning if robust else None

    def c_of(k: float) -> float | None:
        return None if t is None else t * k

    lam = 1e-3
    converged = False
    it = 0
    cost = _irls_cost(pt.z, c_of(k), nd)
    for it in range(1, max_iter + 1):  # noqa: B007 (iterations are reported)
        st = _damped_step(model, pt, cost, c_of(k), lam, nd)
        pt, cost, lam = st.point, st.cost, st.lam
        if robust and scale is None:
            k_new = _robust_scale(pt.z[:nd])
            if abs(k_new - k) > 1e-3 * k:
                k = k_new
                cost = _irls_cost(pt.z, c_of(k), nd)
                continue
        if st.small or not st.improved:
            # No descent possible at any damping means a stationary point: converged either way.
            converged = True
            break
    if model.opts.eiv:
        pt = _eiv_refine(model, pt, c_of(k), nd, eiv_steps)
    w = _irls_weights(pt.z, c_of(k), nd)
    # What the covariance needs, as it is now: the model's last ranges move on with its next evaluation.
    ranges, t_s = (model.last_ranges if model.opts.eiv else None), model.pairs.t_s

    def cov_of() -> FloatArray:
        spread = None if ranges is None else line_of_sight_spread(ranges)
        return _covariance(pt.z, pt.jac, c_of(k), nd, t_s, spread)

    return Fit(pt.x, pt.z[:nd], pt.resid, w[:nd], k, t, cost, it, converged, pt.u, pt.r, cov_of)


def _summarise_seed(
    model: _Model,
    fit: Fit,
    opts: SolveOptions,
    tau: float,
    tau_sd: float | None,
    profile: list[tuple[float, float, float]] | None = None,
    n_gated_poses: int = 0,
) -> SeedSolution:
    # τ counts as identified when the data, not its prior, carry most of what is known of it.
    identified = None if tau_sd is None else bool(tau_sd < TAU_IDENTIFIED_FRACTION * opts.tau_prior_sd_s)
    cov = fit.cov[:3, :3]
    inl = np.abs(fit.z) <= opts.outlier_k * fit.scale
    u_in = fit.u[inl] if inl.any() else fit.u
    return SeedSolution(
        seed_mm=fit.x[:3].copy(),
        covariance_mm2=0.5 * (cov + cov.T),
        r95_mm=quality.r95(cov),
        weak_axis=quality.weak_axis(cov),
        gdop=quality.gdop(u_in),
        condition=quality.condition(u_in),
        cells=quality.coverage_cells(u_in),
        inliers=inl,
        noise=model.opts.spec,
        time_offset_identified=identified,
        n_gated_poses=n_gated_poses,
        **_fit_report(model, fit, inl, tau, tau_sd, profile or []),
        tip_mm=fit.x[3:6].copy() if model.fit_tip else None,
        tip_covariance_mm2=0.5 * (fit.cov[3:6, 3:6] + fit.cov[3:6, 3:6].T) if model.fit_tip else None,
    )


# ----- initialisation --------------------------------------------------------------------------------------
def init_seed_closest(pairs: Pairs, tip_mm: FloatArray) -> FloatArray:
    """The reading with the smallest distance, pushed along the probe axis (tip direction) by d."""
    k = int(np.argmin(pairs.d_mm))
    axis = pairs.R[k] @ (tip_mm / max(float(np.linalg.norm(tip_mm)), 1e-9))
    return np.asarray(pairs.R[k] @ tip_mm + pairs.p_mm[k] + pairs.d_mm[k] * axis)


def init_seed_linear(tips: FloatArray, d: FloatArray) -> FloatArray:
    """Closed form from ||s − q||² = d²: linear in (s, |s|²) after subtracting the mean equation."""
    qm, b = tips.mean(axis=0), (tips * tips).sum(axis=1) - d * d
    a = 2.0 * (tips - qm)
    rhs = b - b.mean()
    s, *_ = np.linalg.lstsq(a, rhs, rcond=None)
    return np.asarray(s)


# ----- seed localisation -----------------------------------------------------------------------------------
def localize(
    poses: PoseTrack,
    distances: DistanceTrack,
    tip_mm: FloatArray,
    opts: SolveOptions | None = None,
    x0: FloatArray | None = None,
) -> SeedSolution:
    """Seed position with the tip known; τ fixed (opts.time_offset_s) or solved jointly (None)."""
    opts = opts or SolveOptions()
    tip = np.asarray(tip_mm, dtype=float)
    n_valid = int(np.count_nonzero(poses.valid))
    poses = _without_stream_outliers(poses.valid_only(), tip)
    tau_fixed = opts.time_offset_s
    tau_start = 0.0 if tau_fixed is None else tau_fixed
    base = _Model(poses, distances, tau_start, opts, fit_tip=False, fit_tau=False, tip_mm=tip)
    _require_pairs(base, opts)
    _require_motion(base.pairs.tips(tip))
    if x0 is None:
        tips = base.pairs.tips(tip)
        cands = [init_seed_closest(base.pairs, tip), init_seed_linear(tips, base.pairs.d_mm)]
        fits = [_irls(base, c, opts.robust, 15) for c in cands]
        x0 = min(fits, key=lambda f: f.cost / max(f.scale, 1.0) ** 2 + 1e6 * (not np.all(np.isfinite(f.x)))).x
    if tau_fixed is not None:
        fit = _prefer_in_front(base, _irls(base, x0, opts.robust, opts.max_iter), tip, opts)
        gated, base, fit = _gate_until_clean(poses, distances, tau_fixed, opts, tip, base, fit)
        base, fit = _final_with_tip(base, fit.x, opts)
        return _summarise_seed(base, fit, opts, tau_fixed, None, n_gated_poses=n_valid - len(gated))
    # Joint τ: profile over a grid (the cost is not convex in τ), then refine (s, τ) together.
    best_tau, best_s, profile = _tau_profile(poses, distances, opts, base, x0, tip, 10)
    m = _Model(poses, distances, best_tau, opts, False, False, tip)
    f = _prefer_in_front(m, _irls(m, best_s, opts.robust, 20), tip, opts)
    gated, m, f = _gate_until_clean(poses, distances, best_tau, opts, tip, m, f)
    best_s = f.x
    model = _Model(gated, distances, best_tau, opts, False, True, tip)
    _require_pairs(model, opts)
    model, fit = _final_with_tip(model, np.r_[best_s, best_tau], opts)
    tau = float(fit.x[-1])
    tau_sd = float(np.sqrt(max(fit.cov[-1, -1], 0.0)))
    return _summarise_seed(model, fit, opts, tau, tau_sd, profile, n_gated_poses=n_valid - len(gated))


def _final(model: _Model, x0: FloatArray, opts: SolveOptions) -> Fit:
    """The last solve from a good start, with the noise components learned from its residuals.

    The configured noise is only the prior (quality.learn_noise): fit, learn, fit again, NOISE_ROUNDS times;
    then the loss's constant from the residuals' tails (_tuning_for), and fit again with it.
    """
    fit = _irls(model, x0, opts.robust, opts.max_iter)
    for _ in range(NOISE_ROUNDS):
        model.learn_noise(fit.x, fit.scale if opts.robust else None)
        fit = _irls(model, fit.x, opts.robust, opts.max_iter)
    # With the gross errors gone and the noise learned, the residuals' own tails choose the loss.
    tuning = _tuning_for(fit.z, fit.scale) if opts.robust else CAUCHY_C
    if tuning != CAUCHY_C:
        fit = _irls(model, fit.x, opts.robust, opts.max_iter, tuning=tuning)
    if not opts.eiv:
        return fit
    # The EIV correction rests on learned noise components that are themselves uncertain (σ_r above
    # all): count it as known to within EIV_REL_SD of its own size, along the direction it moved the seed.
    learned = model.opts
    model.opts = replace(learned, eiv=False)
    plain = _irls(model, fit.x, opts.robust, 8, scale=fit.scale, tuning=tuning)
    model.opts = learned
    shift = fit.x - plain.x
    learned_fit = fit
    return replace(fit, cov_of=lambda: learned_fit.cov + EIV_REL_SD**2 * np.outer(shift, shift))


def _final_with_tip(model: _Model, x0: FloatArray, opts: SolveOptions) -> tuple[_Model, Fit]:
    """_final, with the tip a parameter when its covariance is given (SolveOptions.tip_cov_mm2): the
    calibrated tip is then the tip's prior, the readings refine it as far as they tell it (a tilted probe
    shows a tip error across its axis; along it the error is a range offset and stays the prior's), and
    the seed's covariance is marginal over the tip. Returns the model solved and its fit ([s, t, τ])."""
    if opts.tip_cov_mm2 is None or model.fit_tip or model.tip_fixed is None:
        return model, _final(model, x0, opts)
    tip = model.tip_fixed
    cov_t = np.asarray(opts.tip_cov_mm2, dtype=float)
    joint = _Model(model.poses, model.dist, model.tau0, opts, True, model.fit_tau, tip, cov_t)
    return joint, _final(joint, np.r_[x0[:3], tip, x0[3:]], opts)


def seed_in_front(seed_mm: FloatArray, pairs: Pairs, tip_mm: FloatArray) -> float:
    """Fraction of readings whose seed lies ahead of the probe (the probe is pointed at the seed)."""
    axis = pairs.R @ (tip_mm / max(float(np.linalg.norm(tip_mm)), 1e-9))
    return float(np.mean(np.einsum("ni,ni->n", axis, seed_mm - pairs.tips(tip_mm)) > 0))


def _prefer_in_front(model: _Model, fit: Fit, tip: FloatArray, opts: SolveOptions) -> Fit:
    """Ranges alone cannot tell the seed from its mirror image through the surface the tip moved on (a
    skin plane: the published baseline lands there in half the S6 runs). When the solution lies behind
    the probe, solve from its reflection and keep that if it fits about as well and lies in front."""
    pairs = model.pairs
    if seed_in_front(fit.x[:3], pairs, tip) >= 0.5:
        return fit
    tips = pairs.tips(tip)
    centre = tips.mean(axis=0)
    normal = np.linalg.svd(tips - centre, full_matrices=False)[2][-1]
    mirror = fit.x[:3] - 2.0 * float((fit.x[:3] - centre) @ normal) * normal
    alt = _irls(model, mirror, opts.robust, opts.max_iter)
    if seed_in_front(alt.x[:3], pairs, tip) >= 0.5 and alt.cost <= 1.05 * fit.cost + 5.0:
        return alt
    return fit


def _without_stream_outliers(poses: PoseTrack, tip_mm: FloatArray) -> PoseTrack:
    """The track without the poses the pose stream alone shows to be gross errors (quality.stream_outliers).

    Removed before any reading is paired: the readings' own gate (_gate_poses) flags a pose by the readings
    nearest it, and at 60 Hz poses and 45 Hz readings a quarter of the poses are no reading's nearest. A
    gross error there was never flagged; its clean neighbour was instead, and gated, because the in-line
    test of that neighbour leaned on the gross pose. That left the outlier family 2.8 % behind a plain
    solver (docs/benchmarks.md)."""
    return poses.without(quality.stream_outliers(poses.t_s, poses.p_mm + poses.R @ tip_mm))


def _gate_until_clean(
    poses: PoseTrack,
    distances: DistanceTrack,
    tau: float,
    opts: SolveOptions,
    tip: FloatArray,
    model: _Model,
    fit: Fit,
) -> tuple[PoseTrack, _Model, Fit]:
    """Gate poses (_gate_poses), refit on the rest at τ, and gate again, up to GATE_ROUNDS times: with a gross
    pose gone its neighbours' readings pair cleanly, and an outlier its error hid stands out. One round left
    the outlier family 7 % behind a plain solver that gates until nothing more goes."""
    for _ in range(GATE_ROUNDS):
        gated = _gate_poses(poses, model, fit, opts)
        if gated is None:
            break
        poses = gated
        model = _Model(poses, distances, tau, opts, fit_tip=False, fit_tau=False, tip_mm=tip)
        _require_pairs(model, opts)
        fit = _irls(model, fit.x, opts.robust, 20)
    return poses, model, fit


def median_by_key(keys: NDArray[np.int64], values: FloatArray) -> tuple[NDArray[np.int64], FloatArray]:
    """The distinct keys (sorted) and the median of the values of each, in one sort.

    What np.median per group gives (the mean of the two middle values for an even count), without a Python
    loop over groups: per pose, that loop was half of the live filter's time.
    """
    order = np.lexsort((values, keys))
    k, v = keys[order], values[order]
    starts = np.flatnonzero(np.r_[True, k[1:] != k[:-1]]) if len(k) else np.zeros(0, dtype=np.int64)
    counts = np.diff(np.r_[starts, len(k)])
    lo, hi = starts + (counts - 1) // 2, starts + counts // 2
    return np.asarray(k[starts], dtype=np.int64), np.asarray((v[lo] + v[hi]) / 2.0, dtype=float)


def _gate_poses(poses: PoseTrack, model: _Model, fit: Fit, opts: SolveOptions) -> PoseTrack | None:
    """The track without the poses whose own readings are outliers (median |z| > k·scale), unless the
    readings beside them (_cleared_poses) or the pose stream itself (_in_line_poses) clear them.

    A camera pose that is off by centimetres also spoils the readings interpolated between it and its
    good neighbours, with errors small enough to pass as inliers and a range bias that does not average
    out (the perpendicular part of a tip error always lengthens the range). Without the pose, those
    readings pair between its good neighbours instead. Returns None when no pose is flagged.
    """
    if not opts.robust or len(fit.z) == 0:
        return None
    threshold = opts.outlier_k * fit.scale
    keys, med = median_by_key(model.pairs.nearest, np.abs(fit.z))
    flagged = keys[med > threshold]
    cleared = _cleared_poses(poses, model.pairs, fit.z, flagged, threshold)
    if model.tip_fixed is not None:
        cleared |= _in_line_poses(poses, model.pairs, fit, flagged, model.tip_fixed)
    bad = flagged[~cleared]
    if len(bad) == 0:
        return None
    return poses.without(bad)


def _own_readings(
    poses: PoseTrack, pairs: Pairs, flagged: IntArray
) -> tuple[FloatArray, IntArray, FloatArray, BoolArray]:
    """Every pair's tip weights on its support poses (N, 4) and those poses, its weight on its nearest
    pose, and whether it is a flagged pose's own reading that leans on it enough to speak for it."""
    i0, w, _ = poses.brackets(pairs.t_s, np.inf)  # the pairs' own brackets, with the weights
    c, idx = poses.tip_weights(i0, w)
    c_near = np.sum(np.where(idx == pairs.nearest[:, None], c, 0.0), axis=1)
    own = np.isin(pairs.nearest, flagged) & (np.abs(c_near) > 1e-3)
    return c, idx, c_near, own


def _in_line_poses(
    poses: PoseTrack, pairs: Pairs, fit: Fit, flagged: IntArray, tip_mm: FloatArray
) -> BoolArray:
    """For each flagged pose, whether the pose stream itself says its tip is where it should be.

    The pose error along the line of sight that would explain the pose's own readings (the median of
    −resid / weight: a tip moved by e shortens the predicted range by uᵀe) must also show in the pose
    stream, as the tip's offset from the motion through its neighbours (quality.in_line_residuals). The
    pose is cleared when that offset is within the stream's own jitter (Mahalanobis² ≤ IN_LINE_CHI2)
    and, along the line of sight, nearer zero than the error the readings ask for: then a heavy-tailed
    reading explains them, not the pose. One reading per pose cannot tell the two apart, and at 60 Hz
    poses no other reading leans on a pose enough to witness it (_cleared_poses); the stream can.
    """
    cleared = np.zeros(len(flagged), dtype=bool)
    n = len(pairs)
    if len(flagged) == 0 or n == 0 or IN_LINE_CHI2 <= 0:
        return cleared
    tips = poses.p_mm + poses.R @ np.asarray(tip_mm, dtype=float)
    got = quality.in_line_residuals(poses.t_s, tips, flagged)
    if got is None:
        return cleared
    offset_mm, m2, usable = got
    _, _, c_near, own = _own_readings(poses, pairs, flagged)
    keys, along_mm = median_by_key(pairs.nearest[own], -fit.resid_mm[:n][own] / c_near[own])
    if len(keys) == 0:
        return cleared
    at = np.minimum(np.searchsorted(keys, flagged), len(keys) - 1)
    present = keys[at] == flagged
    # The flagged poses' mean line of sight over their own readings.
    u = np.stack([np.bincount(pairs.nearest[own], fit.u[:n][own, i], len(poses)) for i in range(3)], axis=1)
    u = u[flagged] / np.maximum(np.linalg.norm(u[flagged], axis=1, keepdims=True), 1e-12)
    shown = np.einsum("mi,mi->m", u, offset_mm)
    asked = along_mm[at]
    return np.asarray(usable & present & (m2 <= IN_LINE_CHI2) & (shown**2 < (shown - asked) ** 2), dtype=bool)


def _cleared_poses(
    poses: PoseTrack, pairs: Pairs, z: FloatArray, flagged: IntArray, threshold: float
) -> BoolArray:
    """For each flagged pose, whether its witnesses say the error is in its readings, not in the pose.

    A flagged pose's own readings cannot tell a gross pose error from a heavy-tailed distance: either
    explains them. A pose error also shows in every other reading interpolated through the pose, in
    proportion to its weight there; a reading that leans on the pose by at least WITNESS_WEIGHT is a
    witness. Take the pose error along the line of sight that explains the pose's own readings (the
    median of z / weight) and the readings it predicts at the witnesses: the pose is cleared when every
    witness is an inlier and, together, they sit nearer zero than that prediction (a Gaussian likelihood
    ratio in z). A pose with no witness stays gated. Without this, a heavy-tailed reading gated its pose,
    still missed once re-paired across the gap, and gated the next pose in the next round: the gap grew
    for nothing. (At 60 Hz poses and 45 Hz readings a first round has no witnesses: no other reading is
    close enough to the pose; once a gate has widened a gap, the readings beside it are.)
    """
    cleared = np.zeros(len(flagged), dtype=bool)
    n = len(pairs)
    if len(flagged) == 0 or len(poses) < 2 or n == 0:
        return cleared
    z = np.asarray(z[:n], dtype=float)
    c, idx, c_near, own = _own_readings(poses, pairs, flagged)
    # Each flagged pose's error, in z per unit weight, from its own readings.
    keys, a = median_by_key(pairs.nearest[own], z[own] / c_near[own])
    a_of = np.full(len(poses), np.nan)
    a_of[keys] = a
    # Witness entries: (reading, support slot) on a flagged pose that is not the reading's own.
    j, m = np.nonzero(np.isin(idx, flagged) & (idx != pairs.nearest[:, None]) & (np.abs(c) >= WITNESS_WEIGHT))
    pose, zj = idx[j, m], z[j]
    pz = c[j, m] * a_of[pose]
    ok = np.isfinite(pz)
    pose, zj, pz = pose[ok], zj[ok], pz[ok]
    size = len(poses)
    n_witness = np.bincount(pose, minlength=size)[flagged]
    n_outlying = np.bincount(pose, weights=np.abs(zj) > threshold, minlength=size)[flagged]
    llr = np.bincount(pose, weights=zj**2 - (zj - pz) ** 2, minlength=size)[flagged]
    return np.asarray((n_witness > 0) & (n_outlying == 0) & (llr < 0), dtype=bool)


def _tau_profile(
    poses: PoseTrack,
    distances: DistanceTrack,
    opts: SolveOptions,
    base: _Model,
    x0: FloatArray,
    tip: FloatArray | None,
    max_iter: int,
) -> tuple[float, FloatArray, list[tuple[float, float, float]]]:
    """τ's profile over its grid at one robust scale (the cost is not convex in τ): the best τ, the
    parameters there, and (τ, score, inlier RMS) per grid point for Diagnostics.

    Each τ is solved warm from the previous one's answer; with `tip` None the tip is a parameter too (tip
    calibration). Grid points with fewer than opts.min_pairs pairs are skipped.
    """
    best_tau, best_x, best_score = opts.tau_prior_s, x0, np.inf
    x_prev = x0
    k0 = _irls(base, x0, opts.robust, 5).scale
    profile: list[tuple[float, float, float]] = []
    for tau in _tau_grid(opts):
        m = _Model(poses, distances, float(tau), opts, tip is None, False, tip)
        if len(m.pairs) < opts.min_pairs:
            continue
        f = _irls(m, x_prev, opts.robust, max_iter, scale=k0)
        x_prev = f.x
        score = _profile_score(f, len(base.pairs), k0, opts) + _tau_penalty(float(tau), opts)
        profile.append((float(tau), score, _profile_rms(f, opts)))
        if score < best_score:
            best_tau, best_x, best_score = float(tau), f.x, score
    return best_tau, best_x, profile


def _tau_grid(opts: SolveOptions) -> FloatArray:
    n = round(opts.tau_range_s / opts.tau_step_s)
    return np.asarray(opts.tau_prior_s + np.arange(-n, n + 1) * opts.tau_step_s, dtype=float)


def _profile_score(f: Fit, n_ref: int, k: float, opts: SolveOptions) -> float:
    """The robust cost at one τ on a common scale k, per reading times n_ref: comparable across τ although
    the pairs differ slightly, and in the units of τ's prior penalty."""
    if not opts.robust:
        return float(0.5 * np.mean(f.z**2) * n_ref)
    return _cauchy_cost(f.z, CAUCHY_C * k) / len(f.z) * n_ref


def _tau_penalty(tau: float, opts: SolveOptions) -> float:
    return 0.5 * ((tau - opts.tau_prior_s) / opts.tau_prior_sd_s) ** 2


def _require_motion(tips_mm: FloatArray) -> None:
    """Ranges from (nearly) one point lie on one sphere: no seed to find, and a solver would still return
    one, far out along an unconstrained direction."""
    extent = float(np.ptp(tips_mm, axis=0).max()) if len(tips_mm) else 0.0
    if extent < MIN_TIP_EXTENT_MM:
        raise SolveError(
            f"the probe tip moved {extent:.2f} mm over the acquisition (need {MIN_TIP_EXTENT_MM:g} mm): ranges "
            "from one point cannot locate a seed; sweep the probe over the skin above it"
        )


def _require_pairs(model: _Model, opts: SolveOptions) -> None:
    n = len(model.pairs)
    if n < opts.min_pairs:
        st = model.stats
        raise SolveError(
            f"only {n} usable distance–pose pairs (need {opts.min_pairs}): {st.n_distances} readings, "
            f"{st.n_no_reading} without a distance, {st.n_no_pose} without a pose within {opts.max_gap_s} s; "
            "check that both files cover the same time span on one clock"
        )


# ----- tip calibration -------------------------------------------------------------------------------------
def init_seed_tip_linear(pairs: Pairs) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Seed, tip and probe-axis guesses assuming the probe points at the seed.

    s − R_i b − d_i R_i a = p_i is linear in (s, b, a): b the tip and a the axis, both marker frame.
    """
    n = len(pairs)
    a_mat = np.zeros((3 * n, 9))
    a_mat[:, 0:3] = np.tile(np.eye(3), (n, 1))
    a_mat[:, 3:6] = -pairs.R.reshape(3 * n, 3)
    a_mat[:, 6:9] = -(pairs.d_mm[:, None, None] * pairs.R).reshape(3 * n, 3)
    sol, *_ = np.linalg.lstsq(a_mat, pairs.p_mm.reshape(-1), rcond=None)
    axis = np.asarray(sol[6:9] / max(float(np.linalg.norm(sol[6:9])), 1e-9), dtype=float)
    return np.asarray(sol[0:3], dtype=float), np.asarray(sol[3:6], dtype=float), axis


def calibrate_tip(
    poses: PoseTrack, distances: DistanceTrack, opts: SolveOptions | None = None
) -> TipSolution:
    """Seed and tip (and τ when opts.time_offset_s is None) from a Protocol 2 acquisition.

    Raises SolveError when the acquisition cannot determine the tip (too little tilt around the line of
    sight), naming the measured tilt spread and the tip's uncertainty.
    """
    opts = opts or SolveOptions()
    poses = poses.valid_only()
    tau_fixed = opts.time_offset_s
    tau_start = 0.0 if tau_fixed is None else tau_fixed
    base = _Model(poses, distances, tau_start, opts, fit_tip=True, fit_tau=False, tip_mm=None)
    _require_pairs(base, opts)
    x0 = _seed_tip_start(base, opts)
    profile: list[tuple[float, float, float]] = []  # (τ, score, inlier RMS) for Diagnostics
    if tau_fixed is None:
        best_tau, best_x, profile = _tau_profile(poses, distances, opts, base, x0, None, 12)
        model = _Model(poses, distances, best_tau, opts, True, True, None)
        fit = _final(model, np.r_[best_x, best_tau], opts)
        tau, tau_sd = float(fit.x[-1]), float(np.sqrt(max(fit.cov[-1, -1], 0.0)))
    else:
        model = base
        fit = _final(model, x0, opts)
        tau, tau_sd = tau_fixed, None
    return _summarise_tip(model, fit, opts, tau, tau_sd, profile)


def _seed_tip_start(base: _Model, opts: SolveOptions) -> FloatArray:
    """[seed, tip]: the best of short solves from the linear guess and from tips of 60–260 mm along its axis.

    Multi-start over the tip length along the fitted axis: tracker coordinates ~1.5 m from the origin make a
    bad start land in a wrong basin.
    """
    s_lin, b_lin, axis = init_seed_tip_linear(base.pairs)
    starts = [np.r_[s_lin, b_lin]]
    for length in (60.0, 100.0, 140.0, 180.0, 220.0, 260.0):
        tip0 = length * axis
        s0 = _seed_given_tip(base.pairs, tip0)
        starts.append(np.r_[s0, tip0])
    fits = [_irls(base, x, opts.robust, 12) for x in starts]
    return min(fits, key=lambda f: f.cost if np.all(np.isfinite(f.x)) else np.inf).x


def _summarise_tip(
    model: _Model,
    fit: Fit,
    opts: SolveOptions,
    tau: float,
    tau_sd: float | None,
    profile: list[tuple[float, float, float]],
) -> TipSolution:
    """The tip calibration's result; SolveError when the tilt or the tip's sd says the tip is not known."""
    inl = np.abs(fit.z) <= opts.outlier_k * fit.scale
    pr = model._pairs_at(tau)
    spread = tilt_spread_deg(pr.R[inl], fit.u[inl])
    tip_cov = fit.cov[3:6, 3:6]
    tip_sd = float(np.sqrt(max(np.linalg.eigvalsh(tip_cov)[-1], 0.0)))
    if spread < opts.min_tilt_spread_deg or not tip_sd <= opts.max_tip_sd_mm:
        raise SolveError(
            f"this acquisition cannot determine the tip: the line of sight varies by only {spread:.1f}° in the "
            f"probe's frame (need ≥ {opts.min_tilt_spread_deg:.0f}°) and the tip's largest standard deviation is "
            f"{tip_sd:.2f} mm (limit {opts.max_tip_sd_mm} mm); tilt the probe by 15–20° around the line of sight "
            "while circling the seed, above and below"
        )
    return TipSolution(
        tip_mm=fit.x[3:6].copy(),
        tip_covariance_mm2=0.5 * (tip_cov + tip_cov.T),
        seed_mm=fit.x[:3].copy(),
        seed_covariance_mm2=fit.cov[:3, :3].copy(),
        tilt_spread_deg=spread,
        **_fit_report(model, fit, inl, tau, tau_sd, profile),
    )


def _seed_given_tip(pairs: Pairs, tip: FloatArray) -> FloatArray:
    return init_seed_linear(pairs.tips(tip), pairs.d_mm)


def tilt_spread_deg(R: FloatArray, u: FloatArray) -> float:
    """RMS angle of the line of sight, seen in the marker frame, about its mean direction."""
    if len(u) == 0:
        return 0.0
    um = np.einsum("nji,nj->ni", R, u)
    mean = um.mean(axis=0)
    mean /= max(np.linalg.norm(mean), 1e-12)
    ang = np.arccos(np.clip(um @ mean, -1.0, 1.0))
    return float(np.degrees(np.sqrt(np.mean(ang**2))))


# ----- the paper's baseline --------------------------------------------------------------------------------
@dataclass(frozen=True)
class BaselineSolution:
    seed_mm: FloatArray
    tip_mm: FloatArray | None
    n_used: int


def baseline_pairs(
    poses: PoseTrack, distances: DistanceTrack, window_s: float = 0.025
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """As published: each valid pose with the distance interpolated at its time from readings ≤ 25 ms away."""
    has = np.isfinite(distances.d_mm)
    td, dd = distances.t_s[has], distances.d_mm[has]
    tp = poses.t_s
    j = np.searchsorted(td, tp)
    ok = (j > 0) & (j < len(td)) & poses.valid
    j = np.clip(j, 1, max(len(td) - 1, 1))
    t0, t1 = td[j - 1], td[j]
    ok &= (tp - t0 <= window_s) & (t1 - tp <= window_s)
    w = np.where(t1 > t0, (tp - t0) / np.where(t1 > t0, t1 - t0, 1.0), 0.0)
    d = (1 - w) * dd[j - 1] + w * dd[j]
    from seedloc.estimator.geometry import quat_to_matrix

    R = quat_to_matrix(poses.q_wxyz[ok])
    return R, poses.p_mm[ok], d[ok]


def baseline_localize(poses: PoseTrack, distances: DistanceTrack, tip_mm: FloatArray) -> BaselineSolution:
    """The reference code: squared-distance residual, plain least squares (LM), start at the closest tip."""
    R, p, d = baseline_pairs(poses, distances)
    if len(d) < 4:
        raise SolveError("baseline: fewer than 4 poses with a distance within 25 ms")
    tips = R @ np.asarray(tip_mm) + p
    s0 = tips[int(np.argmin(d))]

    def f(s: FloatArray) -> FloatArray:
        return np.asarray(np.sum((s - tips) ** 2, axis=1) - d * d)

    res = least_squares(f, s0, method="lm")
    return BaselineSolution(np.asarray(res.x), None, len(d))


def baseline_calibrate_tip(
    poses: PoseTrack, distances: DistanceTrack, tip0_mm: FloatArray
) -> BaselineSolution:
    """The same published residual with the tip as 3 more unknowns, from a nominal tip `tip0_mm`."""
    R, p, d = baseline_pairs(poses, distances)
    if len(d) < 7:
        raise SolveError("baseline: fewer than 7 poses with a distance within 25 ms")
    tip0 = np.asarray(tip0_mm, dtype=float)
    s0 = (R @ tip0 + p)[int(np.argmin(d))]

    def f(x: FloatArray) -> FloatArray:
        tips = R @ x[3:] + p
        return np.asarray(np.sum((x[:3] - tips) ** 2, axis=1) - d * d)

    res = least_squares(f, np.r_[s0, tip0], method="lm")
    return BaselineSolution(np.asarray(res.x[:3]), np.asarray(res.x[3:]), len(d))
