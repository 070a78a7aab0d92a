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
