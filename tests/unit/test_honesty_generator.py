"""The honesty benchmark's generator (testkit/acquisition.py): its acquisitions are what its families say they
are; and the benchmark's plain solver and bound, which check it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from seedloc.estimator.sync import DistanceTrack, PoseTrack
from seedloc.service import interchange
from testkit import acquisition
from testkit.baselines import correlated_bound, plain_solve

DURATION_S = 20.0


def _run(family: str, seed: int = 7) -> acquisition.Run:
    return acquisition.generate(family, np.random.default_rng(seed), DURATION_S)


def test_geometry_is_a_probe_sweeping_over_the_seed() -> None:
    run = _run("optical")
    assert 1000.0 <= np.linalg.norm(run.seed_mm) <= 1500.0
    assert 120.0 <= run.tip_mm[2] <= 180.0 and np.all((run.tip_mm[:2] >= 0) & (run.tip_mm[:2] <= 10))
    assert run.dist_range_true_mm.min() >= 5.0 - 1e-9
    assert 20.0 <= np.median(run.dist_range_true_mm) <= 40.0
    assert np.percentile(run.speed_mm_s, 5) >= 15.0 and np.percentile(run.speed_mm_s, 95) <= 65.0
    assert 10.0 <= np.median(run.tilt_deg) <= 25.0
    # Beyond the probe's reach there is no reading, and only there.
    far = run.dist_range_true_mm > acquisition.MAX_RANGE_MM
    assert np.array_equal(np.isnan(run.dist_d_mm), far)
    assert np.allclose(np.diff(run.dist_t_s), 1.0 / acquisition.DISTANCE_RATE_HZ)
    assert np.allclose(np.diff(run.pose_t_s), 1.0 / acquisition.FAMILIES["optical"].pose_rate_hz)


def test_a_distance_stamped_t_goes_with_the_pose_at_t_minus_tau() -> None:
    run = _run("tau", seed=3)
    assert 0.0 <= run.tau_s <= 0.1
    # Noise-free poses from the truth: pairing at the true τ reproduces the true ranges, at τ + 40 ms it does not.
    q = np.array([Rotation.from_matrix(r).as_quat()[[3, 0, 1, 2]] for r in run.pose_R_true])
    poses = PoseTrack.from_arrays(run.pose_t_s, q, run.pose_p_true_mm)
    ranges = DistanceTrack(run.dist_t_s, run.dist_range_true_mm)
    keep = np.ones(len(poses), dtype=bool)

    def rms_at(tau: float) -> float:
        pr = acquisition.pair_plain(poses, ranges, run.tip_mm, tau, keep)
        return float(np.sqrt(np.mean((np.linalg.norm(run.seed_mm - pr.tips, axis=1) - pr.d) ** 2)))

    assert rms_at(run.tau_s) < 0.02
    assert rms_at(run.tau_s + 0.04) > 0.3


def test_camera_noise_is_anisotropic_heavy_tailed_with_outliers() -> None:
    run = _run("camera")
    n = acquisition.realised_noise(run)
    lo, mid, hi = n["pose_sd_axes_mm"]
    assert 0.8 < lo < mid < 1.25 and 2.6 < hi < 3.4
    assert 0.7 < n["rot_sd_deg"] < 0.9
    assert 0.04 < n["frac_outlier"] < 0.12
    # Student-t: the standard deviation is the configured 0.5 mm, the bulk (MAD) is narrower.
    assert 0.4 < n["dist_sd_mm"] < 0.6 and n["dist_mad_sigma_mm"] < 0.9 * n["dist_sd_mm"]
    assert run.tau_s == pytest.approx(-0.02)


def test_drift_is_slow_and_bounded() -> None:
    run = _run("drift")
    assert 0.05 < np.max(np.abs(run.drift_mm)) < 0.8
    # Slow: the offset barely moves from one reading to the next.
    assert np.max(np.abs(np.diff(run.drift_mm))) < 0.01


def test_blank_rows_are_written_blank_and_read_back_as_invalid(tmp_path: Path) -> None:
    run = _run("blank-rows")
    assert 0.05 < np.mean(~run.pose_valid) < 0.15
    pose_csv, dist_csv = acquisition.write_csvs(run, tmp_path)
    lines = pose_csv.read_text().splitlines()
    assert lines[0] == "t_s,qw,qx,qy,qz,x_mm,y_mm,z_mm,valid"
    blank = [ln for ln in lines[1:] if ln.endswith(",0")]
    assert len(blank) == int(np.sum(~run.pose_valid)) and all(",,,,,,," in ln for ln in blank)
    poses = interchange.read_poses(pose_csv)
    dists = interchange.read_distances(dist_csv)
    assert np.array_equal(poses.valid, run.pose_valid)
    assert np.allclose(poses.p_mm[poses.valid], run.pose_p_mm[run.pose_valid], atol=1e-5)
    assert np.array_equal(np.isnan(dists.d_mm), np.isnan(run.dist_d_mm))


def test_bound_counts_shared_and_slow_errors() -> None:
    # Independent readings: the correlated bound is the white one.
    b = correlated_bound(_run("optical"))
    assert b["bound_mm"] == pytest.approx(b["bound_white_mm"], rel=0.1)
    # Three readings per pose error, or a slow offset: the readings carry less information than they seem to.
    for fam in ("shared-pose", "drift"):
        b = correlated_bound(_run(fam))
        assert b["bound_mm"] > 1.15 * b["bound_white_mm"], fam


def test_plain_solver_finds_seed_and_tau_and_gates_outliers() -> None:
    run = _run("outliers", seed=11)
    res = plain_solve(run.pose_track(), run.distance_track(), run.tip_mm)
    assert np.linalg.norm(res["seed_mm"] - run.seed_mm) < 0.3
    assert abs(res["tau_s"] - run.tau_s) < 0.005
    # Gross pose errors of 10 mm and more are gated, except a few that weigh on no reading at the fitted τ.
    big = run.pose_outlier & (np.linalg.norm(run.pose_p_mm - run.pose_p_true_mm, axis=1) > 10.0)
    assert np.mean(res["gated_poses"][big]) > 0.75
    # Without its gate (the probes' ablation) nothing is gated, and the gross poses then cost accuracy.
    ungated = plain_solve(run.pose_track(), run.distance_track(), run.tip_mm, gate=False)
    assert ungated["n_gated_poses"] == 0
    err = np.linalg.norm(res["seed_mm"] - run.seed_mm)
    assert np.linalg.norm(ungated["seed_mm"] - run.seed_mm) > err
