import numpy as np

from seedloc.estimator.sync import DistanceTrack, PoseTrack, pair_at_poses, pair_streams


def _track(t, valid=None):
    n = len(t)
    q = np.tile([1.0, 0, 0, 0], (n, 1))
    p = np.c_[np.asarray(t) * 10.0, np.zeros(n), np.zeros(n)]  # moves 10 mm/s along x
    return PoseTrack.from_arrays(np.asarray(t, float), q, p, valid)


def test_pairs_interpolate_at_distance_time_minus_offset():
    poses = _track([0.0, 0.1, 0.2, 0.3])
    d = DistanceTrack(np.array([0.15, 0.25]), np.array([5.0, 6.0]))
    pairs, stats = pair_streams(poses, d, time_offset_s=0.05)
    assert stats.n_pairs == 2
    assert np.allclose(pairs.p_mm[:, 0], [1.0, 2.0])  # poses at 0.10 and 0.20
    assert np.allclose(pairs.tips(np.zeros(3))[:, 0], [1.0, 2.0])


def test_no_reading_and_missing_tool_and_gap_are_counted_not_paired():
    poses = _track([0.0, 0.01, 0.02, 0.03, 0.5, 0.51], valid=np.array([1, 1, 0, 1, 1, 1], bool))
    d = DistanceTrack(
        np.array([0.005, 0.012, 0.015, 0.025, 0.3, 0.505]), np.array([1.0, np.nan, 2.0, 3.0, 4.0, 5.0])
    )
    pairs, stats = pair_streams(poses, d, max_gap_s=0.1)
    assert stats.n_no_reading == 1
    # 0.015 and 0.025 touch the invalid pose at 0.02; 0.3 sits in a 0.47 s gap
    assert stats.n_no_pose == 3
    assert list(pairs.index) == [0, 5]


def test_pair_at_poses_fits_a_line_through_the_readings():
    poses = _track(np.arange(0, 1, 1 / 15))
    td = np.arange(0, 1, 1 / 45) + 0.003
    d = DistanceTrack(td, 20.0 + 3.0 * td)  # a straight line: the local fit is exact
    pairs, _ = pair_at_poses(poses, d, time_offset_s=0.0)
    assert len(pairs) >= 13
    assert np.allclose(pairs.d_mm, 20.0 + 3.0 * pairs.t_s, atol=1e-9)
    assert np.allclose(pairs.d_slope, 3.0)
    assert np.all(
        pairs.d_gain[1:] < 1.0
    )  # readings either side: less noise than one (the first extrapolates)


def _cubic_path(t):
    t = np.asarray(t, float)
    return np.c_[3.0 + 40.0 * t - 25.0 * t**2 + 8.0 * t**3, 5.0 * t**2 - 2.0 * t**3, 60.0 * t**3]


def test_the_tip_between_poses_follows_a_curved_path() -> None:
    """A 15 Hz pose stream of a tip moving on a cubic path: the tip interpolated at every reading lies on
    the path (a straight line between the brackets cuts the curve, by ~0.1 mm here)."""
    rng = np.random.default_rng(4)
    t = np.arange(0.0, 2.0, 1 / 15) + rng.uniform(-0.004, 0.004, 30)
    t.sort()
    poses = PoseTrack.from_arrays(t, np.tile([1.0, 0, 0, 0], (len(t), 1)), _cubic_path(t))
    td = np.arange(0.1, 1.85, 1 / 45)
    pairs, _ = pair_streams(poses, DistanceTrack(td, np.full(len(td), 20.0)))
    tips = pairs.tips(np.zeros(3))
    assert np.abs(tips - _cubic_path(pairs.t_s)).max() < 1e-9
    i0, w, _ = poses.brackets(pairs.t_s, 0.1)
    chord = (1 - w)[:, None] * poses.p_mm[i0] + w[:, None] * poses.p_mm[i0 + 1]
    assert np.abs(chord - _cubic_path(pairs.t_s)).max() > 0.05  # what a straight line would give
    assert np.all((pairs.noise_gain > 0.55) & (pairs.noise_gain <= 1.0))  # 0.64–1 at even spacing


def test_next_to_a_missing_pose_the_tip_is_interpolated_on_a_straight_line() -> None:
    t = np.arange(0.0, 1.0, 0.05)
    valid = np.ones(len(t), bool)
    valid[9] = False  # readings between poses 10 and 11 have no cubic: pose 9 is one of its four
    poses = PoseTrack.from_arrays(t, np.tile([1.0, 0, 0, 0], (len(t), 1)), _cubic_path(t), valid)
    td = np.array([0.51, 0.53, 0.58])
    pairs, _ = pair_streams(poses, DistanceTrack(td, np.full(3, 20.0)))
    w = (pairs.t_s - t[10]) / 0.05
    chord = (1 - w)[:, None] * poses.p_mm[10] + w[:, None] * poses.p_mm[11]
    # 0.51 and 0.53 lie between poses 10 and 11, whose cubic would need the missing pose 9
    assert np.allclose(pairs.tips(np.zeros(3))[:2], chord[:2])
    assert np.allclose(pairs.noise_gain[:2], (1 - w[:2]) ** 2 + w[:2] ** 2)
    assert np.abs(pairs.tips(np.zeros(3))[2] - _cubic_path([0.58])[0]).max() < 1e-9  # 11–12: cubic again


def _circle_track(rate_hz: float, noise_mm: float, seed: int = 0) -> tuple[PoseTrack, np.ndarray]:
    """A marker moving on a 40-mm circle at 2 rad/s (80 mm/s), no rotation; and its true velocity."""
    t = np.arange(0.0, 4.0, 1.0 / rate_hz)
    p = 40.0 * np.c_[np.cos(2 * t), np.sin(2 * t), np.zeros_like(t)]
    v = 80.0 * np.c_[-np.sin(2 * t), np.cos(2 * t), np.zeros_like(t)]
    p = p + noise_mm * np.random.default_rng(seed).normal(size=p.shape)
    q = np.tile([1.0, 0.0, 0.0, 0.0], (len(t), 1))
    return PoseTrack.from_arrays(t, q, p), v


def test_the_tips_velocity_is_the_motions_not_the_noises() -> None:
    """τ's sensitivity u·q̇ needs the hand's velocity. The two bracketing poses' difference carries their
    noise (at 30 Hz and 2 mm: 85 mm/s, against a hand's 40): the smoothed slope follows the motion and
    keeps a tenth of that noise."""
    clean, v_true = _circle_track(30.0, 0.0)
    tip = np.array([0.0, 0.0, 0.0])
    i0 = np.arange(5, len(clean) - 6)
    t_mid = 0.5 * (clean.t_s[i0] + clean.t_s[i0 + 1])
    v_mid = 0.5 * (v_true[i0] + v_true[i0 + 1])
    v = clean.tip_velocity(i0, t_mid, tip)
    assert np.max(np.linalg.norm(v - v_mid, axis=1)) < 0.03 * 80.0  # a slope over ±0.15 s of a turn
    noisy, _ = _circle_track(30.0, 2.0, seed=1)
    smooth_err = np.linalg.norm(noisy.tip_velocity(i0, t_mid, tip) - v_mid, axis=1)
    bracket = (noisy.p_mm[i0 + 1] - noisy.p_mm[i0]) * 30.0
    bracket_err = np.linalg.norm(bracket - v_mid, axis=1)
    assert np.sqrt(np.mean(smooth_err**2)) < 0.15 * np.sqrt(np.mean(bracket_err**2))


def test_a_gated_out_pose_spoils_no_neighbours_velocity() -> None:
    track, v_true = _circle_track(60.0, 0.0)
    p = track.p_mm.copy()
    p[100] += 30.0  # a gross pose error, gated out (invalid) by the solver
    valid = np.ones(len(track), dtype=bool)
    valid[100] = False
    gated = PoseTrack(track.t_s, track.q_wxyz, p, valid)
    _, pdot = gated.rates()
    near = np.r_[94:100, 101:107]
    assert np.max(np.linalg.norm(pdot[near] - v_true[near], axis=1)) < 0.03 * 80.0
