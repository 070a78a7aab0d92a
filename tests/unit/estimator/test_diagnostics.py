"""The solvers' Diagnostics (what the cart's calibration page draws): each paired reading's residual at the
solution, its used/rejected flag, and τ's profile, checked against an independent recomputation."""

import dataclasses

import numpy as np

from seedloc.drivers.scene import scenario
from seedloc.estimator import quality, solve
from seedloc.estimator.geometry import matrix_to_quat
from seedloc.estimator.sync import DistanceTrack, PoseTrack

TAU_S = 0.05
SPEC = quality.NoiseSpec(sigma_d_mm=0.5, sigma_p_mm=(0.0, 0.0, 0.0), sigma_r_deg=0.0)


def acquisition(
    name: str, duration_s: float, seed: int = 4
) -> tuple[object, PoseTrack, DistanceTrack, np.ndarray]:
    """Exact poses at 60 Hz; readings at 45 Hz stamped τ late, with 0.5 mm noise and 3 % readings 8–15 mm long."""
    scene = scenario(name, seed)
    scene = dataclasses.replace(scene, motion=dataclasses.replace(scene.motion, duration_s=duration_s))
    t = np.arange(0, duration_s, 1 / 60)
    r, p = scene.pose_at(t)
    poses = PoseTrack.from_arrays(t, matrix_to_quat(r), p)
    td = np.arange(0.05, duration_s - 0.05, 1 / 45)
    rd, pd = scene.pose_at(td)
    tip = np.asarray(scene.tip_in_marker_mm)
    rng = np.random.default_rng(seed)
    true = np.linalg.norm(scene.seed_mm - (rd @ tip + pd), axis=1)
    gross = rng.random(len(td)) < 0.03
    d = true + rng.normal(0, 0.5, len(td)) + gross * rng.uniform(8, 15, len(td))
    return scene, poses, DistanceTrack(td + TAU_S, np.where(true > 50, np.nan, d)), gross


def plain_residuals(
    poses: PoseTrack, seed_mm: np.ndarray, tip: np.ndarray, t_s: np.ndarray, tau: float, d_mm: np.ndarray
) -> np.ndarray:
    """||s − q(t − τ)|| − d, with the tip q = R t + p of each pose interpolated linearly at each reading's time."""
    tips = poses.R @ tip + poses.p_mm
    q = np.stack([np.interp(t_s - tau, poses.t_s, tips[:, k]) for k in range(3)], axis=1)
    return np.asarray(np.linalg.norm(seed_mm - q, axis=1) - d_mm)


def test_localize_with_tau_keeps_every_residual_and_a_profile_whose_minimum_is_the_solved_tau() -> None:
    scene, poses, dists, gross = acquisition("S1", 20.0)
    tip = np.asarray(scene.tip_in_marker_mm)
    sol = solve.localize(poses, dists, tip, solve.SolveOptions(spec=SPEC, time_offset_s=None))
    d = sol.diagnostics
    assert d is not None
    assert len(d.t_s) == len(d.d_mm) == len(d.resid_mm) == len(d.inlier) == sol.n_used + sol.n_rejected
    assert int(d.inlier.sum()) == sol.n_used and sol.n_rejected > 0
    # The rejected readings are the gross ones (readings matched to the track by their time).
    k = np.searchsorted(dists.t_s, d.t_s)
    assert np.all(dists.t_s[k] == d.t_s)
    assert np.mean(gross[k][~d.inlier]) > 0.9 and np.mean(~d.inlier[gross[k]]) > 0.9
    # Residuals as the page plots them: predicted − measured at the solution, recomputed independently.
    again = plain_residuals(poses, sol.seed_mm, tip, d.t_s, sol.time_offset_s, d.d_mm)
    # The solver blends the poses cubically, this check linearly: on a circling tip they differ by < 0.06 mm.
    assert np.allclose(d.resid_mm, again, atol=0.06) and np.median(np.abs(d.resid_mm - again)) < 0.005
    assert np.isclose(np.sqrt(np.mean(d.resid_mm[d.inlier] ** 2)), sol.residual_rms_mm)
    # The profile: the whole grid, its lowest point within one grid step of the refined τ (near the truth).
    opts = solve.SolveOptions()
    assert len(d.tau_grid_s) == 2 * round(opts.tau_range_s / opts.tau_step_s) + 1
    assert abs(sol.time_offset_s - TAU_S) < 0.005
    assert abs(d.tau_grid_s[np.argmin(d.tau_cost)] - sol.time_offset_s) <= opts.tau_step_s
    assert np.nanargmin(d.tau_rms_mm) == np.argmin(d.tau_cost)
    assert d.tau_cost.max() - d.tau_cost.min() > 100.0  # a sharp profile: τ is identified


def test_with_tau_given_there_is_no_profile() -> None:
    scene, poses, dists, _ = acquisition("S1", 10.0)
    sol = solve.localize(
        poses, dists, np.asarray(scene.tip_in_marker_mm), solve.SolveOptions(spec=SPEC, time_offset_s=TAU_S)
    )
    d = sol.diagnostics
    assert d is not None and len(d.tau_grid_s) == 0 and len(d.resid_mm) == sol.n_used + sol.n_rejected
