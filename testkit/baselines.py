"""The references the honesty benchmark measures seedloc against, written without seedloc's estimator.

- `plain_solve`: a plain robust range solver (Cauchy loss, τ profile, per-pose outlier gate), the
  "no worse than simple" reference of issue 12;
- `correlated_bound`: the Gaussian CRLB of the seed under a generated run's TRUE correlated error
  structure (shared and interpolated pose errors, distance drift), τ known and outliers removed.

Used by benchmarks/honesty.py and by the generator's own tests (tests/unit/test_honesty_generator.py).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from seedloc.estimator.sync import DistanceTrack, PoseTrack
from testkit.acquisition import BoolArray, FloatArray, Paired, Run, brackets, mad_sigma, pair_plain, unit

# --------------------------------------------------------------------------------------------------------------
# Plain robust range solver (the "no worse than simple" reference)

CAUCHY_SD = 2.385  # the Cauchy constant in robust sd: 95 % efficiency at the Gaussian


def _fit_seed(pr: Paired, s0: FloatArray, c: float) -> tuple[FloatArray, float, FloatArray]:
    def f(s: FloatArray) -> FloatArray:
        return np.asarray(np.linalg.norm(s - pr.tips, axis=1) - pr.d, dtype=float)

    def jac(s: FloatArray) -> FloatArray:
        return unit(s - pr.tips)

    sol = least_squares(f, s0, jac=jac, loss="cauchy", f_scale=c, method="trf", x_scale=1.0, max_nfev=50)
    r = f(sol.x)
    cost = float(np.mean(np.log1p((r / c) ** 2)))
    return np.asarray(sol.x, dtype=float), cost, r


def _median_by_pose(a: FloatArray, pr: Paired, n_poses: int) -> FloatArray:
    """Per pose, the median of `a` over the readings interpolated from it (0 where there are none)."""
    pose = np.concatenate([pr.i0, pr.i1])
    vals = np.concatenate([a, a])
    order = np.argsort(pose, kind="stable")
    pose, vals = pose[order], vals[order]
    cuts = np.flatnonzero(np.diff(pose)) + 1
    med = np.zeros(n_poses)
    med[pose[np.r_[0, cuts]]] = [float(np.median(g)) for g in np.split(vals, cuts)]
    return med


# Pairs at τ (s) of the poses kept: pair_plain on one acquisition.
Pairer = Callable[[float, BoolArray], Paired]


def _profile(
    pair: Pairer, tau: float, s_start: FloatArray, c: float, kp: BoolArray, mean: bool = False
) -> tuple[float, FloatArray]:
    """The seed fitted at τ, scored by the median |residual| (or the mean Cauchy cost): before the gate,
    readings spoilt by a gross pose error change with τ (their interpolation weights do), which makes a
    mean cost jump by more than τ's own signal."""
    p = pair(tau, kp)
    if len(p.d) < 20:
        return np.inf, s_start
    s_t, cost, r = _fit_seed(p, s_start, c)
    return (cost if mean else float(np.median(np.abs(r)))), s_t


def _best_tau(
    pair: Pairer, s_start: FloatArray, c: float, kp: BoolArray, grid: FloatArray, mean: bool = False
) -> tuple[float, FloatArray]:
    """τ of the lowest profile score over grid (s), refined between grid points; with its seed."""
    costs, seeds = [], []
    s_prev = s_start
    for tau in grid:
        cost, s_prev = _profile(pair, float(tau), s_prev, c, kp, mean)
        costs.append(cost)
        seeds.append(s_prev)
    j = int(np.argmin(costs))
    # Refine: the vertex of a parabola through the grid points around the minimum.
    lo, hi = max(j - 2, 0), min(j + 3, len(grid))
    tau_b = float(grid[j])
    if hi - lo >= 3 and np.all(np.isfinite(costs[lo:hi])):
        a, b, _ = np.polyfit(grid[lo:hi] - grid[j], costs[lo:hi], 2)
        if a > 0:
            step = float(grid[1] - grid[0])
            tau_b = float(grid[j] + np.clip(-b / (2 * a), -step, step))
    return tau_b, _profile(pair, tau_b, seeds[j], c, kp, mean)[1]


def _refit(
    pair: Pairer, tau: float, kp: BoolArray, s: FloatArray, c_sd: float = CAUCHY_SD
) -> tuple[Paired, FloatArray, FloatArray, float]:
    """Two Cauchy fits (constant c_sd·σ̂) at τ on the poses kept, each with the scale of the residuals at
    the fit before: (pairs, seed, residuals, σ̂)."""
    for _ in range(2):
        pr = pair(tau, kp)
        sig = mad_sigma(np.linalg.norm(s - pr.tips, axis=1) - pr.d)
        s, _, r = _fit_seed(pr, s, c_sd * sig)
    return pr, s, r, sig


def _initial_seed(poses: PoseTrack, pr: Paired, tip: FloatArray) -> FloatArray:
    """The closest readings pushed along the probe axis (tip offset direction) by their range."""
    near = np.argsort(pr.d)[:30]
    qx = poses.q_wxyz[:, [1, 2, 3, 0]]
    axis_dir = Rotation.from_quat(qx[pr.nearest[near]]).apply(unit(tip))
    return np.asarray(np.median(pr.tips[near] + pr.d[near, None] * axis_dir, axis=0), dtype=float)


def _gate_poses(
    pair: Pairer,
    n_poses: int,
    tau: float,
    fit: tuple[Paired, FloatArray, FloatArray, float],
    c_sd: float = CAUCHY_SD,
) -> tuple[BoolArray, tuple[Paired, FloatArray, FloatArray, float]]:
    """Per-pose gate: a pose whose readings sit far off the fit is a gross pose error. Every reading counts
    for both poses it is interpolated between (at 60 Hz some poses are nobody's nearest), so a clean
    neighbour shares an outlier's readings: drop only the worst of neighbours, re-pair (the neighbour's
    readings are then interpolated across the gap and clean) and repeat until nothing more goes.
    Returns the poses dropped and the fit (pairs, seed, residuals, σ̂) without them."""
    pr, s, r, sig = fit
    bad = np.zeros(n_poses, dtype=bool)
    for _ in range(6):
        sig = mad_sigma(r)
        med = _median_by_pose(np.abs(r), pr, n_poses)
        left = np.r_[-np.inf, med[:-1]]
        right = np.r_[med[1:], -np.inf]
        new_bad = (med > 3.0 * sig) & (med >= left) & (med >= right) & ~bad
        if not new_bad.any():
            break
        bad |= new_bad
        pr, s, r, sig = _refit(pair, tau, ~bad, s, c_sd)
    return bad, (pr, s, r, sig)


def plain_solve(
    poses: PoseTrack, dists: DistanceTrack, tip: FloatArray, c_sd: float = CAUCHY_SD, gate: bool = True
) -> dict[str, Any]:
    """Cauchy range fit (scale c_sd·σ̂, σ̂ from the MAD), τ profiled over ±0.2 s at 5 ms and refined,
    poses whose readings' median |residual| exceeds 3·σ̂ dropped (unless not `gate`), then fitted again.

    The coarse profile scores τ by the median |residual|; τ is then refined near its estimate, on the poses
    kept, by the Cauchy cost. The benchmark's reference is the default; c_sd and gate are for probing it
    (benchmarks/honesty_probes.py plain)."""
    keep = np.ones(len(poses), dtype=bool)

    def pair(tau: float, kp: BoolArray) -> Paired:
        return pair_plain(poses, dists, tip, tau, kp)

    pr = pair(0.0, keep)
    if len(pr.d) < 20:
        raise ValueError("too few pairs for the plain solver")
    s, _, r = _fit_seed(pr, _initial_seed(poses, pr, tip), 5.0)
    c0 = c_sd * mad_sigma(r)
    tau, s = _best_tau(pair, s, c0, keep, np.arange(-0.2, 0.2 + 1e-9, 0.005))
    fit = _refit(pair, tau, keep, s, c_sd)
    bad, (pr, s, r, sig) = _gate_poses(pair, len(poses), tau, fit, c_sd) if gate else (~keep, fit)
    # τ again on the poses kept, near where it was, by the Cauchy cost: with the gross errors gone it is the
    # sharper criterion.
    tau_grid = tau + np.arange(-0.01, 0.01 + 1e-9, 0.0025)
    tau, s = _best_tau(pair, s, c_sd * sig, ~bad, tau_grid, mean=True)
    pr, s, r, sig = _refit(pair, tau, ~bad, s, c_sd)
    # Its own covariance, white and from the robust scale over the inliers: what a plain solver would publish.
    inl = np.abs(r) < 3.0 * sig
    J = unit(s - pr.tips[inl])
    cov = sig**2 * np.linalg.inv(J.T @ J)
    return {
        "seed_mm": s,
        "tau_s": tau,
        "cov_mm2": cov,
        "gated_poses": bad,
        "n_gated_poses": int(bad.sum()),
        "sigma_mm": sig,
        "n_pairs": len(pr.d),
    }


# --------------------------------------------------------------------------------------------------------------
# The bound of the correlated-error model


def correlated_bound(run: Run) -> dict[str, Any]:
    """sqrt(trace((Uᵀ C⁻¹ U)⁻¹)) at the truth, τ known, outliers and dropped poses removed.

    C over readings = distance variance + the pose errors they share (uᵢᵀ Σ_k uⱼ weighted by the interpolation
    weights of common poses) + the drift kernel."""
    usable = run.pose_valid & ~run.pose_outlier
    tq = run.dist_t_s - run.tau_s
    i0, i1, w1, ok = brackets(run.pose_t_s, usable, tq, np.isfinite(run.dist_d_mm))
    w0 = 1.0 - w1
    u = unit(run.seed_mm - run.dist_tip_true_mm[ok])
    m = len(u)
    C = np.eye(m) * run.sigma_d_mm**2
    # Pose part: Σ_k (w_ik u_i)ᵀ Σ_k (w_jk u_j) over readings touching pose k.
    a = np.concatenate([i0, i1])
    wts = np.concatenate([w0, w1])
    rows = np.concatenate([np.arange(m), np.arange(m)])
    order = np.argsort(a, kind="stable")
    a, wts, rows = a[order], wts[order], rows[order]
    cuts = np.flatnonzero(np.diff(a)) + 1
    for grp_rows, grp_w, pose in zip(
        np.split(rows, cuts), np.split(wts, cuts), a[np.r_[0, cuts]], strict=True
    ):
        v = grp_w[:, None] * u[grp_rows]
        C[np.ix_(grp_rows, grp_rows)] += v @ run.pose_cov_tip_mm2[pose] @ v.T
    if run.tip_cov_mm2 is not None:  # one tip error shared by every reading: ∂r_i/∂t = −u_iᵀ R_i
        b = np.einsum("ni,nij->nj", u, run.pose_R_true[i0])
        C += b @ run.tip_cov_mm2 @ b.T
    if run.drift_sd_mm > 0:
        dt = tq[ok][:, None] - tq[ok][None, :]
        C += run.drift_sd_mm**2 * np.exp(-0.5 * (dt / run.drift_length_s) ** 2)
    L = np.linalg.cholesky(C)
    from scipy.linalg import solve_triangular

    X = solve_triangular(L, u, lower=True)
    J = X.T @ X
    cov = np.linalg.inv(J)
    J_white = (u / np.sqrt(np.diag(C))[:, None]).T @ (u / np.sqrt(np.diag(C))[:, None])
    # What an unweighted least-squares fit's error covariance is under the true C (sandwich): the generator
    # check for the plain solver, which weighs every reading alike.
    A = np.linalg.inv(u.T @ u)
    sandwich = A @ (u.T @ C @ u) @ A
    return {
        "bound_cov_mm2": cov,
        "sandwich_cov_mm2": sandwich,
        "bound_mm": float(np.sqrt(np.trace(cov))),
        "bound_white_mm": float(np.sqrt(np.trace(np.linalg.inv(J_white)))),
        "n_bound_pairs": m,
    }
