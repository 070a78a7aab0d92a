import dataclasses

import numpy as np
import pytest

from seedloc.drivers.scene import DistanceModel, Motion, TrackerModel, scenario
from seedloc.estimator import quality, solve
from seedloc.estimator.geometry import matrix_to_quat
from seedloc.estimator.sync import DistanceTrack, PoseTrack, pair_streams

NOISELESS = quality.NoiseSpec(sigma_d_mm=0.5, sigma_p_mm=(0.0, 0.0, 0.0), sigma_r_deg=0.0)


def exact_acquisition(name: str, tau_s: float, seed: int = 0, duration_s: float = 40.0):
    """Noise-free poses at 60 Hz and distances stamped exactly τ later, so interpolation is exact."""
    scene = scenario(name, seed)
    scene = dataclasses.replace(scene, motion=dataclasses.replace(scene.motion, duration_s=duration_s))
    t = np.arange(0, duration_s, 1 / 60)
    r, p = scene.pose_at(t)
    tip = np.asarray(scene.tip_in_marker_mm)
    rng = np.linalg.norm(scene.seed_mm - (r @ tip + p), axis=1)
    d = np.where(rng > 50, np.nan, rng)
    poses = PoseTrack.from_arrays(t, matrix_to_quat(r), p)
    return scene, poses, DistanceTrack(t + tau_s, d)


@pytest.mark.parametrize("robust", [True, False])
def test_localize_recovers_noiseless_truth(robust):
    scene, poses, dists = exact_acquisition("S1", 0.0)
    sol = solve.localize(
        poses, dists, np.asarray(scene.tip_in_marker_mm), solve.SolveOptions(spec=NOISELESS, robust=robust)
    )
    assert np.linalg.norm(sol.seed_mm - scene.seed_mm) < 1e-6


def test_localize_recovers_noiseless_truth_and_time_offset():
    scene, poses, dists = exact_acquisition("S1", 0.057)
    # τ's prior pulls a MAP estimate towards the configured τ; made vague, the solver itself must be exact.
    opts = solve.SolveOptions(spec=NOISELESS, time_offset_s=None, tau_prior_sd_s=100.0)
    sol = solve.localize(poses, dists, np.asarray(scene.tip_in_marker_mm), opts)
    assert np.linalg.norm(sol.seed_mm - scene.seed_mm) < 1e-6
    assert abs(sol.time_offset_s - 0.057) < 1e-6


def test_tip_calibration_recovers_noiseless_truth_with_time_offset():
    scene, poses, dists = exact_acquisition("S3", -0.033, duration_s=60.0)
    opts = solve.SolveOptions(spec=NOISELESS, time_offset_s=None, tau_prior_sd_s=100.0)
    sol = solve.calibrate_tip(poses, dists, opts)
    assert np.linalg.norm(sol.seed_mm - scene.seed_mm) < 1e-6
    assert np.linalg.norm(sol.tip_mm - np.asarray(scene.tip_in_marker_mm)) < 1e-6
    assert abs(sol.time_offset_s + 0.033) < 1e-6


def _noisy(scene):
    t, q, p, v = scene.poses(np.arange(scene.n_poses()))
    td, d = scene.distances(np.arange(scene.n_distances()))
    return PoseTrack.from_arrays(t, q, p, v), DistanceTrack(td, d)


def test_tip_calibration_refuses_an_acquisition_without_tilt():
    scene = scenario("S3", 0)
    scene = dataclasses.replace(scene, motion=dataclasses.replace(scene.motion, tilt_deg=0.5, duration_s=60))
    poses, dists = _noisy(scene)
    with pytest.raises(solve.SolveError, match="tilt the probe"):
        solve.calibrate_tip(poses, dists)


def test_robust_solver_survives_camera_outliers_where_the_baseline_does_not():
    scene = scenario("S2", 1)
    scene = dataclasses.replace(scene, motion=dataclasses.replace(scene.motion, duration_s=60))
    poses, dists = _noisy(scene)
    tip = np.asarray(scene.tip_in_marker_mm)
    sol = solve.localize(poses, dists, tip, solve.SolveOptions(spec=quality.CAMERA_SPEC))
    base = solve.baseline_localize(poses, dists, tip)
    err = np.linalg.norm(sol.seed_mm - scene.seed_mm)
    assert err < 1.0
    assert np.linalg.norm(base.seed_mm - scene.seed_mm) > 3 * err
    assert sol.n_rejected > 0


def test_covariance_is_symmetric_positive_definite_and_r95_matches():
    scene = dataclasses.replace(scenario("S1", 2), motion=Motion(duration_s=30))
    poses, dists = _noisy(scene)
    sol = solve.localize(poses, dists, np.asarray(scene.tip_in_marker_mm))
    c = sol.covariance_mm2
    assert np.allclose(c, c.T)
    assert np.all(np.linalg.eigvalsh(c) > 0)
    assert np.isclose(sol.r95_mm, quality.r95(c))
    assert np.isclose(np.linalg.norm(sol.weak_axis), 1.0)


def test_too_few_pairs_is_a_clear_error():
    scene = dataclasses.replace(
        scenario("S1", 0),
        motion=Motion(duration_s=0.2),
        distance=DistanceModel(),
        tracker=TrackerModel(missing_fraction=0.0),
    )
    poses, dists = _noisy(scene)
    with pytest.raises(solve.SolveError, match="usable distance–pose pairs"):
        solve.localize(poses, dists, np.asarray(scene.tip_in_marker_mm))


def test_crlb_of_a_hemisphere_matches_the_study():
    # Study §1.2: hemisphere, σ_d = 0.5, optical, N = 2300 → RMS bound ≈ 0.033 mm.
    scene = scenario("S1", 0)
    t = np.sort(np.random.default_rng(0).uniform(0, 120, 2300))
    r, p = scene.pose_at(t)
    tip = np.asarray(scene.tip_in_marker_mm)
    crlb = quality.crlb_seed(scene.seed_mm, r @ tip + p, r, tip, quality.OPTICAL_SPEC)
    assert 0.025 < quality.rms_of(crlb) < 0.042


def test_median_by_key_is_numpys_median_of_each_group() -> None:
    rng = np.random.default_rng(1)
    for n in (0, 1, 2, 7, 60):
        keys = rng.integers(0, 15, n)
        values = np.round(rng.normal(size=n), 1)  # ties as well
        got_keys, got = solve.median_by_key(keys, values)
        want_keys = np.unique(keys)
        assert np.array_equal(got_keys, want_keys)
        assert np.array_equal(got, [np.median(values[keys == k]) for k in want_keys])


def _sweep_and_readings(shift_pose: int | None = None, shift_mm: float = 0.0):
    """30 Hz poses sweeping past a seed, 43.7 Hz exact readings; the tip is the marker origin. With
    shift_pose, that one pose is measured shift_mm nearer the seed than it was."""
    t = np.arange(60) / 30.0
    p = np.c_[np.linspace(0.0, 30.0, 60), np.zeros(60), np.zeros(60)]
    seed = np.array([15.0, 0.0, -30.0])
    t_d = np.arange(0.1, t[-1] - 0.1, 1 / 43.7)
    d = np.linalg.norm(
        seed - np.c_[np.interp(t_d, t, p[:, 0]), np.zeros(len(t_d)), np.zeros(len(t_d))], axis=1
    )
    measured = p.copy()
    if shift_pose is not None:
        measured[shift_pose] += shift_mm * (seed - p[shift_pose]) / np.linalg.norm(seed - p[shift_pose])
    poses = PoseTrack.from_arrays(t, np.tile([1.0, 0.0, 0.0, 0.0], (60, 1)), measured)
    return poses, seed, DistanceTrack(t_d, d)


def _z(poses, seed, dists, sigma_mm=0.05):
    pairs, _ = pair_streams(poses, dists)
    return pairs, (np.linalg.norm(seed - pairs.tips(np.zeros(3)), axis=1) - pairs.d_mm) / sigma_mm


def test_a_distance_outlier_is_cleared_by_its_poses_witnesses_and_a_pose_error_is_not():
    # One reading 10 sd off: its pose is flagged, and a reading that leans on the same pose and fits clears
    # it. Without the witnesses every such pose would be gated (its neighbours' interpolation widened for
    # nothing); a rule that clears every pose would keep the gross ones below.
    poses, seed, dists = _sweep_and_readings()
    cleared = []
    for i in range(10, 70):
        bad = DistanceTrack(dists.t_s, dists.d_mm + np.where(np.arange(len(dists)) == i, -0.5, 0.0))
        pairs, z = _z(poses, seed, bad)
        assert abs(z[i]) == pytest.approx(10.0, rel=1e-6)
        cleared.append(bool(solve._cleared_poses(poses, pairs, z, pairs.nearest[i : i + 1], 3.0)[0]))
    assert 0.3 < np.mean(cleared) < 1.0  # no other reading leans on some poses by 0.25: no witness
    # A pose measured 3 mm off towards the seed spoils every reading interpolated through it: never cleared.
    for k in range(8, 52):
        poses_k, seed, dists = _sweep_and_readings(shift_pose=k, shift_mm=3.0)
        pairs, z = _z(poses_k, seed, dists)
        assert np.max(np.abs(z[pairs.nearest == k])) > 3.0
        assert not solve._cleared_poses(poses_k, pairs, z, np.array([k]), 3.0)[0]
