"""The re-anchor: the live filter's robust batch solve, a pure function of a snapshot.

LiveFilter (live.py) takes a snapshot of what it knows when an anchor is due (`AnchorInput`), hands it to
`solve_anchor` — in its own thread, or on a worker thread in the daemon — and adopts the `AnchorResult`
at the first anchor point after it is ready, so the pairing, the EKF update and the publish never wait
for it.

Nothing here touches the filter. A snapshot's arrays are views of buffers the filter only appends past
while an anchor is out (it trims and drops only between anchors), and everything the solve decides —
the seed and its covariance, τ, the learned noise, the readings re-paired at a new τ, the tracking window —
comes back in the result.
"""

from __future__ import annotations

import dataclasses
import enum
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from seedloc.estimator import quality, solve
from seedloc.estimator.quality import NoiseSpec
from seedloc.estimator.sync import DistanceTrack, Pairs, PoseTrack, pair_streams

if TYPE_CHECKING:
    from seedloc.estimator.live import LiveConfig

FloatArray = NDArray[np.float64]
Prior = tuple[FloatArray, FloatArray | float]

NOISE_MAX_R95_MM = 2.0  # the noise is learned from anchors at most this uncertain (_learn_noise)


class LiveState(enum.Enum):
    INITIALISING = "initialising"
    CONVERGING = "converging"
    CONVERGED = "converged"
    DIVERGED = "diverged"


@dataclass(frozen=True)
class Guidance:
    """Where to move the probe next: seed -> probe direction to visit, the weak axis, uncovered cells."""

    move_toward: tuple[float, float, float]
    weak_axis: tuple[float, float, float]
    uncovered_cells: tuple[int, ...]


@dataclass(frozen=True)
class AnchorView:
    """What the last anchor says, ready to publish."""

    covariance_mm2: tuple[tuple[float, float, float], ...]
    r95_mm: float
    weak_axis: tuple[float, float, float]
    state: LiveState
    stop_ready: bool
    n_used: int
    n_rejected: int
    residual_rms_mm: float
    residual_ratio: float
    gdop: float
    cond: float
    coverage: int
    cells: tuple[int, ...]
    guidance: Guidance | None


@dataclass(frozen=True)
class TauState:
    """τ in use, its sd, whether the data identify it, when it was last stepped, and ∂seed/∂τ (mm/s)."""

    tau: float
    sd: float
    identified: bool
    stepped_t: float
    gain: FloatArray


@dataclass(frozen=True)
class TipState:
    """The tip in use (marker frame, mm), its covariance (None: taken as exact) and when it was last
    stepped: the calibration's, then refined by the readings (_step_tip) with the calibration as prior."""

    tip_mm: FloatArray
    cov_mm2: FloatArray | None
    stepped_t: float


@dataclass(frozen=True)
class Tracking:
    """Tracking mode's window: where it starts, a suspected or detected step, the seed's drift, and the
    anchors the window's prior is drawn from (t, seed, velocity, covariance)."""

    window_start_t: float
    step_suspect: bool
    step_at: float | None
    velocity: FloatArray
    anchor_x: tuple[FloatArray, FloatArray, float] | None
    history: tuple[tuple[float, FloatArray, FloatArray, FloatArray], ...]


@dataclass(frozen=True)
class AnchorInput:
    """What the filter knew when the anchor was due (time t)."""

    cfg: LiveConfig
    tip_state: TipState
    opts: solve.SolveOptions
    t: float
    pairs: Pairs  # every pair so far (trimmed), with their tips and tip covariances
    tips: FloatArray
    sigs: FloatArray
    poses: PoseTrack  # the raw samples, for τ's re-pairing
    dists: DistanceTrack
    x0: FloatArray  # the EKF's seed: the warm start
    prior: Prior | None
    n_pairs: int
    batch_cov: FloatArray | None  # the last anchor's, None before the first
    batch_scale: float
    spec: NoiseSpec
    noise_learned_t: float
    eiv_shift: FloatArray
    tau: TauState
    tracking: Tracking

    @property
    def tip(self) -> FloatArray:
        return self.tip_state.tip_mm


@dataclass(frozen=True)
class Repaired:
    """Every reading of the snapshot (AnchorInput.poses/dists) re-paired at τ: what `repair` returns."""

    tau: float
    pairs: Pairs
    tips: FloatArray
    sigs: FloatArray
    n_no_pose: int
    next_dist: int  # the first reading not paired (it waits for a pose past it)


@dataclass(frozen=True)
class Solved:
    """A finished anchor: the seed to reset the EKF to, its covariance (marginal over τ and the EIV
    correction: published, and the gate's), the covariance the EKF carries on from (the fit's alone), the
    robust scale for the gate, and what to publish."""

    x_mm: FloatArray
    cov_mm2: FloatArray
    ekf_cov_mm2: FloatArray
    scale: float
    n_batch: int
    view: AnchorView


@dataclass(frozen=True)
class AnchorResult:
    input: AnchorInput
    tracking: Tracking
    ran: bool  # a solve ran (counted), even if it then gave up
    spec: NoiseSpec  # the noise in use from now on...
    noise_learned_t: float
    learned_sigs: FloatArray | None  # ...and, if learned here, the snapshot's tip covariances with it
    eiv_shift: FloatArray
    tau: TauState
    tip: TipState  # the tip from now on: when it moved, `repaired` pairs every reading with it
    repaired: Repaired | None
    solved: Solved | None


@dataclass(frozen=True)
class _Batch:
    """The pairs an anchor solves over, with their tips and tip covariances, the prior on the seed, and
    (tracking) the time the seed's velocity is referred to."""

    pairs: Pairs
    tips: FloatArray
    sigs: FloatArray
    prior: Prior | None
    t_ref: float | None = None

    def model(self, a: AnchorInput, opts: solve.SolveOptions | None = None) -> solve.PairModel:
        return solve.PairModel(
            self.pairs,
            a.tip,
            a.opts if opts is None else opts,
            prior=self.prior,
            velocity_t_ref=self.t_ref,
            velocity_sd_mm_s=a.cfg.velocity_sd_mm_s,
            tips_mm=self.tips,
            sig_tip=self.sigs,
        )

    def subset(self, keep: NDArray[np.bool_]) -> _Batch:
        return _Batch(self.pairs.subset(keep), self.tips[keep], self.sigs[keep], self.prior, self.t_ref)


def solve_anchor(a: AnchorInput) -> AnchorResult:
    """The warm-started robust batch over the snapshot's pairs (see live.py's module docstring)."""
    tracking, batch = _window(a)
    nothing = AnchorResult(
        a, tracking, False, a.spec, a.noise_learned_t, None, a.eiv_shift, a.tau, a.tip_state, None, None
    )
    if len(batch.pairs) < a.cfg.min_pairs:
        return nothing
    # Warm start: the robust scale of the last anchor is held for the solve and re-estimated after.
    warm = a.batch_cov is not None and a.n_pairs >= a.cfg.young_pairs
    fit = _fit(a, batch, tracking, warm)
    nothing = dataclasses.replace(nothing, ran=True)
    gated = None if fit is None else _without_bad_poses(a, batch, fit, warm)
    if gated is None:
        return nothing
    batch, fit, bad, n_gated_out = gated
    opts, spec, learned_t, learned_sigs, eiv_shift = _noise(a, batch, fit)
    x_tip, tip = _step_tip(a, opts, batch, fit)
    x_anchor, tau, repaired = _step_time_offset(a, opts, spec, learned_t, fit, bad, x_tip, tip)
    # Marginal over τ (the seed moves by ∂s/∂τ for every second τ is off) and over the EIV correction.
    cov = (
        fit.cov[:3, :3]
        + np.outer(tau.gain, tau.gain) * tau.sd**2
        + solve.EIV_REL_SD**2 * np.outer(eiv_shift, eiv_shift)
    )
    if tip.cov_mm2 is not None:  # and over the tip's own uncertainty (solve.tip_term; _step_tip)
        cov = cov + solve.tip_term(batch.model(a), fit, tip.cov_mm2)[:3, :3]
    cov = 0.5 * (cov + cov.T)
    if batch.t_ref is not None:
        velocity = fit.x[3:6].copy()
        tracking = dataclasses.replace(
            tracking,
            velocity=velocity,
            anchor_x=(fit.x[:3].copy(), velocity.copy(), a.t),
            history=(*tracking.history, (a.t, fit.x[:3].copy(), velocity.copy(), cov.copy())),
        )
    scale = solve._robust_scale(fit.z) if warm else fit.scale
    view = _view(a.cfg, fit, batch.pairs, cov, n_gated_out, tau.identified)
    # The EKF weighs each new reading against what the batch's readings say, not against the marginal over
    # τ and the EIV correction: new readings do not resolve those, and an EKF that took them as resolvable
    # moved the seed along them between anchors (S2, 12 seeds: error at 120 s 0.39 → 0.29 mm).
    ekf_cov = 0.5 * (fit.cov[:3, :3] + fit.cov[:3, :3].T)
    solved = Solved(np.asarray(x_anchor, dtype=float), cov, ekf_cov, scale, len(batch.pairs), view)
    return AnchorResult(
        a, tracking, True, spec, learned_t, learned_sigs, eiv_shift, tau, tip, repaired, solved
    )


def _window(a: AnchorInput) -> tuple[Tracking, _Batch]:
    """Every pair, or in tracking mode the window's (after a step check) with its prior from before it."""
    batch = _Batch(a.pairs, a.tips, a.sigs, a.prior)
    if not a.cfg.tracking:
        return a.tracking, batch
    tracking = _detect_step(a, a.pairs)
    start = max(tracking.window_start_t, a.t - a.cfg.tracking_window_s)
    tracking, prior = _window_prior(a.cfg, tracking, a.prior, start, a.t)
    window = batch.subset(a.pairs.t_s >= start)
    return tracking, dataclasses.replace(window, prior=prior, t_ref=a.t)


def _fit(a: AnchorInput, batch: _Batch, tracking: Tracking, warm: bool) -> solve.Fit | None:
    """One Gauss–Newton step from the EKF's seed when warm; more, and fresh starts, when young."""
    x0 = a.x0 if batch.t_ref is None else np.r_[a.x0, tracking.velocity]
    model = batch.model(a)
    fit = solve.solve_pairs(
        model,
        x0,
        max_iter=1 if warm else 12,
        scale=a.batch_scale if warm else None,
        eiv_steps=1 if warm else 3,
    )
    # While young, every anchor also tries fresh starts (two more solves, on few pairs): skipping some
    # let a wrong early basin through as stop-ready (S1 seed 13: 20 mm off at r95 0.7 mm, 1.8 s in).
    if not warm or not _in_front(a.tip, fit.x[:3], batch.pairs, batch.tips):
        fit = _best_start(a.tip, model, batch.pairs, batch.tips, fit)
    return fit if np.all(np.isfinite(fit.x)) else None


def _without_bad_poses(
    a: AnchorInput, batch: _Batch, fit: solve.Fit, warm: bool
) -> tuple[_Batch, solve.Fit, NDArray[np.int64], int] | None:
    """The batch and fit without the readings of poses with gross errors; None if most are "bad"."""
    bad = _bad_poses(a.cfg, batch.pairs, fit) if batch.t_ref is None else np.zeros(0, dtype=np.int64)
    if not len(bad):
        return batch, fit, bad, 0
    # A gross pose error spoils every reading interpolated from it, some by little enough to pass
    # as inliers and all biased the same way: leave them out, as the batch does (solve._gate_poses).
    uses = batch.pairs.bracket[:, None] + np.arange(-1, 3)  # the poses a tip may be interpolated from
    keep = np.asarray(~np.isin(uses, bad).any(axis=1))
    if keep.sum() < a.cfg.min_tau_pairs:  # most of it "bad": the fit is what is wrong
        return None
    batch = batch.subset(keep)
    fit = solve.solve_pairs(batch.model(a), fit.x, max_iter=2 if warm else 12, scale=fit.scale)
    return (batch, fit, bad, int((~keep).sum())) if np.all(np.isfinite(fit.x)) else None


def _noise(
    a: AnchorInput, batch: _Batch, fit: solve.Fit
) -> tuple[solve.SolveOptions, NoiseSpec, float, FloatArray | None, FloatArray]:
    """The options and noise in use after this anchor (learned here every noise_period_s), when they
    were learned, the snapshot's tip covariances if learned here, and the EIV correction's shift."""
    learned = _learn_noise(a, fit, batch.pairs)
    if learned is None:
        return a.opts, a.spec, a.noise_learned_t, None, a.eiv_shift
    spec, sigs = learned
    opts = dataclasses.replace(a.opts, spec=spec)
    eiv_shift = a.eiv_shift
    if opts.eiv:
        # As the batch (solve._final): the EIV correction is known to within EIV_REL_SD of its shift.
        m0 = batch.model(a, dataclasses.replace(opts, eiv=False))
        eiv_shift = fit.x[:3] - solve.solve_pairs(m0, fit.x, max_iter=4, scale=fit.scale).x[:3]
    return opts, spec, a.t, sigs, eiv_shift


def _view(
    cfg: LiveConfig, fit: solve.Fit, pairs: Pairs, cov: FloatArray, n_gated_out: int, tau_identified: bool
) -> AnchorView:
    inl = np.abs(fit.z) <= cfg.gate_k * fit.scale
    u_in = fit.u[inl] if inl.any() else fit.u
    cells = quality.coverage_cells(u_in)
    resid = fit.resid_mm[inl] if inl.any() else fit.resid_mm
    z_in = fit.z[inl] if inl.any() else fit.z
    ratio = float(np.sqrt(np.mean(z_in**2)))
    gdop = quality.gdop(u_in)
    covered = quality.covered(cells)
    r95 = quality.r95(cov)
    cond = quality.condition(u_in)
    # Stop-ready also needs enough data, and τ known from the data: an early basin can look tight,
    # and a τ still at its prior biases the seed by more than r95 says.
    ready = (
        cfg.stop_rule.ready(r95, gdop, covered, ratio, cond)
        and ratio <= 3.0
        and len(pairs) >= cfg.stop_min_pairs
        and (tau_identified or cfg.tracking)
    )
    state = LiveState.DIVERGED if ratio > 3.0 else (LiveState.CONVERGED if ready else LiveState.CONVERGING)
    return AnchorView(
        covariance_mm2=tuple(_vec(r) for r in cov),
        r95_mm=r95,
        weak_axis=_vec(quality.weak_axis(cov)),
        state=state,
        stop_ready=ready,
        n_used=int(inl.sum()),
        n_rejected=int((~inl).sum()) + n_gated_out,
        residual_rms_mm=float(np.sqrt(np.mean(resid**2))),
        residual_ratio=ratio,
        gdop=gdop,
        cond=cond,
        coverage=covered,
        cells=tuple(int(c) for c in cells),
        guidance=guidance_for(cov, cells, u_in),
    )


def _bad_poses(cfg: LiveConfig, pairs: Pairs, fit: solve.Fit) -> NDArray[np.int64]:
    """Poses whose readings' median |z| exceeds gate_k robust sd: gross pose errors."""
    if len(fit.z) < cfg.min_tau_pairs:
        return np.zeros(0, dtype=np.int64)
    keys, med = solve.median_by_key(pairs.nearest, np.abs(fit.z))
    return np.asarray(keys[med > cfg.gate_k * max(fit.scale, 1.0)], dtype=np.int64)


def _step_time_offset(
    a: AnchorInput,
    opts: solve.SolveOptions,
    spec: NoiseSpec,
    learned_t: float,
    fit: solve.Fit,
    bad: NDArray[np.int64],
    x: FloatArray,
    tip: TipState,
) -> tuple[FloatArray, TauState, Repaired | None]:
    """Every tau_period_s, a step of τ (_tau_step). τ moves, and every reading is re-paired there, when
    the step is more than tau_repair_s and its sd. x and tip: the seed and tip after _step_tip (a tip that
    moved re-pairs every reading too). Returns the seed at the τ now in use, τ's state, and the
    re-pairing."""
    cfg, old = a.cfg, a.tau
    x_out, state = np.asarray(x), old
    repair_at = None if tip is a.tip_state else old.tau  # τ to re-pair every reading at, once, if any
    if not (cfg.tracking or a.n_pairs < cfg.min_tau_pairs or a.t - old.stepped_t < cfg.tau_period_s):
        step = _tau_step(a, opts, fit, bad)
        if step is None:
            state = dataclasses.replace(old, stepped_t=a.t)
        else:
            move, sd, gain = step
            identified = sd < solve.TAU_IDENTIFIED_FRACTION * cfg.time_offset_sd_s
            state = TauState(old.tau, sd, identified, a.t, gain)
            # Re-pair at the same τ all the same: readings paired linearly while they were the newest now
            # have the poses after them, and their tips are interpolated as the batch does (tip_weights).
            repair_at = old.tau
            # The window's fit only measures how τ moves the seed: the anchor (all pairs) stays the estimate.
            if abs(move) > max(cfg.tau_repair_s, sd):
                repair_at = float(np.clip(old.tau + move, -1.0, 1.0))
                x_out, state = np.asarray(x + gain * move), dataclasses.replace(state, tau=repair_at)
    if repair_at is None:
        return x_out, state, None
    learned = learned_t > -np.inf
    return x_out, state, repair(a.poses, a.dists, repair_at, tip.tip_mm, spec, learned, cfg.max_gap_s)


def _step_tip(
    a: AnchorInput, opts: solve.SolveOptions, batch: _Batch, fit: solve.Fit
) -> tuple[FloatArray, TipState]:
    """Every tau_period_s, when the tip's covariance is configured: one Gauss–Newton step in (seed, tip)
    over the anchor's pairs, with the calibrated tip as the tip's prior, as the batch solves them jointly
    (solve._final_with_tip). Returns the seed at the new tip, and the tip's state: the new tip and its
    covariance after the readings. With that covariance, the fixed-tip anchors' solve.tip_term gives the
    joint fit's marginal covariance of the seed (block inversion: H_ss⁻¹ + A Σ_t|data Aᵀ)."""
    cfg, old, x = a.cfg, a.tip_state, fit.x[:3]
    if (
        cfg.tip_cov_mm2 is None
        or cfg.tracking
        or a.n_pairs < cfg.min_tau_pairs
        or a.t - old.stepped_t < cfg.tau_period_s
        or quality.r95(fit.cov[:3, :3]) > NOISE_MAX_R95_MM  # an early basin would drag the tip along
    ):
        return np.asarray(x), old
    model = batch.model(a, opts)
    z, jac, _, _, _ = model.evaluate(fit.x)
    nd = model.n_data
    jt = -np.einsum("nji,nj->ni", batch.pairs.R, jac[:nd, :3])  # ∂z/∂t = −Rᵀ ∂z/∂s (solve.tip_sensitivity)
    whiten = solve._whitener(np.asarray(cfg.tip_cov_mm2, dtype=float))
    p = jac.shape[1]
    full = np.zeros((len(z) + 3, p + 3))
    full[: len(z), :p] = jac
    full[:nd, p:] = jt
    full[len(z) :, p:] = whiten
    zf = np.r_[z, whiten @ (a.tip - np.asarray(cfg.tip_mm, dtype=float))]
    k = max(fit.scale, 1.0)
    w = solve._irls_weights(zf, solve.CAUCHY_C * k, nd)  # Cauchy on the readings, 1 on the prior rows
    h = full.T @ (w[:, None] * full)
    try:
        step = -np.linalg.solve(h, full.T @ (w * zf))
    except np.linalg.LinAlgError:
        return np.asarray(x), dataclasses.replace(old, stepped_t=a.t)
    spread = solve.line_of_sight_spread(model.last_ranges) if opts.eiv else None
    cov = solve._covariance(zf, full, solve.CAUCHY_C * k, nd, batch.pairs.t_s, spread)
    cov_t = 0.5 * (cov[p:, p:] + cov[p:, p:].T)
    if not np.all(np.isfinite(step)) or not np.all(np.isfinite(cov_t)):
        return np.asarray(x), dataclasses.replace(old, stepped_t=a.t)
    return np.asarray(x + step[:3]), TipState(np.asarray(a.tip + step[p:], dtype=float), cov_t, a.t)


def _tau_step(
    a: AnchorInput, opts: solve.SolveOptions, fit: solve.Fit, bad: NDArray[np.int64]
) -> tuple[float, float, FloatArray] | None:
    """τ from the readings of the last tau_window_s, every one re-paired at τ so the residuals are exact:
    one Gauss–Newton step in (seed, τ) with τ's prior, its covariance the batch's sandwich over time blocks
    (solve._covariance), and ∂s/∂τ from the same normal equations. Returns τ's move (at most three
    tau_step_s), its sd and ∂s/∂τ (mm/s); None when the window cannot say.

    τ's sensitivity u·q̇ uses the motion's velocity (PoseTrack.rates). A profile of the cost at τ ± a
    step instead moves each reading between noisy poses: the change in their noise adds curvature
    (on 2-mm, 30-Hz poses one 30-s run ended 35 ms off at an sd of 3.4 ms) and pulls τ off."""
    cfg, tau = a.cfg, a.tau.tau
    poses, dists = a.poses, a.dists
    if len(bad):
        valid = poses.valid.copy()
        valid[bad] = False
        poses = _with_valid(poses, valid)
    k = max(a.batch_scale, fit.scale, 1.0)
    recent = dists.t_s >= dists.t_s[-1] - cfg.tau_window_s
    window = DistanceTrack(dists.t_s[recent], dists.d_mm[recent])
    # Only the poses the window's readings can use (with a second to spare): the smoothed velocity costs
    # 50 ms over a 7-minute session's 25 000 poses.
    poses = poses.since(max(int(np.searchsorted(poses.t_s, window.t_s[0] - tau - 1.0)) - 2, 0))
    pr, _ = pair_streams(poses, ready_distances(window, poses, tau), tau, cfg.max_gap_s)
    if len(pr) < cfg.min_tau_pairs:
        return None
    model = solve.PairModel(pr, a.tip, opts)
    f = solve.solve_pairs(model, fit.x[:3], max_iter=4, scale=k, eiv_steps=1)
    if not np.all(np.isfinite(f.x)):
        return None
    vel = poses.tip_velocity(pr.bracket, pr.t_s, a.tip)
    sd_prior = cfg.time_offset_sd_s
    z = np.r_[f.z, (tau - cfg.time_offset_s) / sd_prior]
    jac = np.zeros((len(z), 4))
    jac[:-1, :3] = f.u * model.last_inv_sd[:, None]
    jac[:-1, 3] = np.einsum("ni,ni->n", f.u, vel) * model.last_inv_sd  # ∂r/∂τ = u·q̇
    jac[-1, 3] = 1.0 / sd_prior
    w = np.r_[1.0 / (1.0 + (f.z / (solve.CAUCHY_C * k)) ** 2), 1.0]
    h = jac.T @ (w[:, None] * jac)
    try:
        step = -np.linalg.solve(h, jac.T @ (w * z))
        gain = -np.linalg.solve(h[:3, :3], h[:3, 3])
    except np.linalg.LinAlgError:
        return None
    spread = solve.line_of_sight_spread(model.last_ranges) if opts.eiv else None
    cov = solve._covariance(z, jac, solve.CAUCHY_C * k, len(f.z), pr.t_s, spread)
    if not cov[3, 3] > 0:
        return None
    move = float(np.clip(step[3], -3 * cfg.tau_step_s, 3 * cfg.tau_step_s))
    return move, float(np.sqrt(cov[3, 3])), gain


def _with_valid(poses: PoseTrack, valid: NDArray[np.bool_]) -> PoseTrack:
    """The same track with another validity mask (PoseTrack is frozen; its rotations are kept)."""
    out = object.__new__(PoseTrack)
    for f in dataclasses.fields(PoseTrack):
        object.__setattr__(out, f.name, getattr(poses, f.name))
    object.__setattr__(out, "valid", valid)
    object.__setattr__(out, "_R_cache", poses.R)  # not its rates: they depend on validity
    return out


def repair(
    poses: PoseTrack,
    dists: DistanceTrack,
    tau: float,
    tip: FloatArray,
    spec: NoiseSpec,
    learned: bool,
    max_gap_s: float,
) -> Repaired:
    """Every reading re-paired at τ, with the tips and tip covariances that go with it."""
    ready = ready_distances(dists, poses, tau)
    pairs, st = pair_streams(poses, ready, tau, max_gap_s)
    return Repaired(
        tau, pairs, pairs.tips(tip), tip_sigs(pairs, tip, spec, learned), st.n_no_pose, len(ready)
    )


def tip_sigs(pairs: Pairs, tip: FloatArray, spec: NoiseSpec, learned: bool) -> FloatArray:
    """The pairs' tip covariances, with their interpolation gain (learned noise replaces the per-pose
    covariances)."""
    cov_p, cov_r = (None, None) if learned else (pairs.cov_p_mm2, pairs.cov_r_rad2)
    sigs = quality.tip_covariance(pairs.R, tip, spec, cov_p, cov_r)
    return np.asarray(sigs * pairs.noise_gain[:, None, None])


def ready_distances(dists: DistanceTrack, poses: PoseTrack, tau: float) -> DistanceTrack:
    """The readings whose corrected time a pose has already passed."""
    last = int(np.searchsorted(dists.t_s, poses.t_s[-1] + tau, side="right"))
    return DistanceTrack(dists.t_s[:last], dists.d_mm[:last])


def _learn_noise(a: AnchorInput, fit: solve.Fit, pairs: Pairs) -> tuple[NoiseSpec, FloatArray] | None:
    """Every noise_period_s, the variance components from the anchor's residuals over `pairs` (as the
    batch does), and every pair's tip covariance with them."""
    cfg = a.cfg
    if a.n_pairs < cfg.young_pairs or a.t - a.noise_learned_t < cfg.noise_period_s:
        return None
    # Residuals teach the noise only about a seed that is already known well: an early basin's
    # residuals would teach a huge Σ, and the EIV corrections built on it would push the seed further.
    if cfg.tracking or quality.r95(fit.cov[:3, :3]) > NOISE_MAX_R95_MM:
        return None
    w = solve.noise_weights(fit.z, max(fit.scale, 1.0))
    # The prior as the batch's (solve._Model._noise_prior): the pose stream's own jitter where the poses
    # carry no covariance of their own.
    prior, measured = (
        (cfg.spec, False) if pairs.cov_p_mm2 is not None else quality.prior_from_poses(cfg.spec, a.poses)
    )
    spec = quality.learn_noise(
        fit.resid_mm,
        fit.u,
        pairs.R,
        a.tip,
        pairs.d_gain,
        pairs.noise_gain,
        w,
        prior,
        pairs.cov_p_mm2,
        pairs.cov_r_rad2,
        solve.TRIM_VAR,
        pose_measured=measured,
    )
    return spec, tip_sigs(a.pairs, a.tip, spec, learned=True)


def _window_prior(
    cfg: LiveConfig, tracking: Tracking, prior: Prior | None, start: float, t: float
) -> tuple[Tracking, Prior | None]:
    """Tracking: what the readings before the window said, as a prior on the seed now.

    The newest anchor solved before the window opened used none of the window's readings, so its
    estimate, moved by its velocity and widened by the random walk, summarises the past without
    counting any reading twice. Across a detected step, the prior is widened by the step's size (a false
    alarm then costs little, a real step is not held back).
    """
    hist = list(tracking.history)
    while len(hist) > 1 and hist[1][0] <= start:
        hist.pop(0)
    tracking = dataclasses.replace(tracking, history=tuple(hist))
    if not hist or hist[0][0] > start:
        return tracking, prior
    t_a, s_a, v_a, cov_a = hist[0]
    dt = t - t_a
    cov = cov_a + np.eye(3) * cfg.process_noise_mm_per_sqrt_s**2 * dt
    if tracking.step_at is not None and t_a < tracking.step_at:
        cov = cov + np.eye(3) * cfg.step_sd_mm**2
    return tracking, (s_a + v_a * dt, cov)


def _in_front(tip: FloatArray, x: FloatArray, pairs: Pairs, tips: FloatArray) -> bool:
    """The probe points at the seed: most lines of sight must lie ahead of the probe axis."""
    axis = pairs.R @ (tip / np.linalg.norm(tip))
    ahead = np.einsum("ni,ni->n", axis, x - tips) > 0
    return bool(np.mean(ahead) > 0.5)


def _best_start(
    tip: FloatArray, model: solve.PairModel, pairs: Pairs, tips: FloatArray, fit: solve.Fit
) -> solve.Fit:
    """Young or implausible solutions: also try the closest reading pushed along the probe axis and the
    closed-form start, and keep the lowest-cost solution that has the seed in front of the probe (a
    narrow early patch of readings also fits the seed's mirror image behind the tips)."""
    extra = np.zeros(model.n_params - 3)  # velocity (tracking) and Δτ start at zero
    fits = [fit]
    for s0 in (solve.init_seed_closest(pairs, tip), solve.init_seed_linear(tips, pairs.d_mm)):
        if np.all(np.isfinite(s0)):
            f = solve.solve_pairs(model, np.r_[s0, extra], max_iter=12)
            if np.all(np.isfinite(f.x)):
                fits.append(f)
    fits.sort(key=lambda f: f.cost)
    best = fits[0]
    # The mirror image fits about as well: among near-equal costs, prefer the seed in front of the probe.
    for f in fits:
        if f.cost <= 1.05 * best.cost + 5.0 and _in_front(tip, f.x[:3], pairs, tips):
            return f
    return best


def _detect_step(a: AnchorInput, pairs: Pairs) -> Tracking:
    """Tracking: if the recent readings disagree with the estimate, the seed has jumped."""
    cfg, tr = a.cfg, a.tracking
    if a.batch_cov is None or len(pairs) < 2 * cfg.min_pairs:
        return tr
    recent = pairs.t_s >= a.t - cfg.step_window_s
    if recent.sum() < cfg.min_pairs:
        return tr
    if tr.anchor_x is None:
        return tr
    # Judge against the last anchor (the EKF already leans towards the new readings).
    s_then, v_then, t_then = tr.anchor_x
    model = solve.PairModel(pairs.subset(recent), a.tip, a.opts, velocity_t_ref=t_then)
    z, *_ = model.evaluate(np.r_[s_then, v_then])
    z = z[: model.n_data]
    bad = float(np.sqrt(np.mean(np.clip(z, -20, 20) ** 2))) > cfg.step_rms * max(a.batch_scale, 1.0)
    if bad and tr.step_suspect:
        return dataclasses.replace(
            tr,
            window_start_t=a.t - 2 * cfg.step_window_s,
            velocity=np.zeros(3),
            step_at=a.t,
            step_suspect=False,
        )
    return dataclasses.replace(tr, step_suspect=bad)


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


def _vec(a: FloatArray) -> tuple[float, float, float]:
    return (float(a[0]), float(a[1]), float(a[2]))
