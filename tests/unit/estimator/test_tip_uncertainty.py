"""The tip's own uncertainty is counted in the seed's covariance, batch and live.

Every reading shares the tip: its calibration error does not average out, and along the probe axis it moves
the seed about one for one (reference/estimation.md §1.4). The acquisitions come from testkit/acquisition.py.
"""

import numpy as np
import pytest

from seedloc.estimator import solve
from seedloc.estimator.live import LiveConfig
from seedloc.service.livetrace import replay_live
from testkit import acquisition

# A calibration's spread: ~0.05 mm across the probe, 0.15 mm along it (the axis is the marker's z here).
TIP_COV_MM2 = ((0.05**2, 0.0, 0.0), (0.0, 0.05**2, 0.0), (0.0, 0.0, 0.15**2))


def _optical(seed: int, seconds: float) -> acquisition.Run:
    return acquisition.generate("optical", np.random.default_rng(seed), seconds)


def _m2(err: np.ndarray, cov: np.ndarray) -> float:
    return float(err @ np.linalg.solve(cov, err))


def test_the_seed_moves_with_the_tip_as_the_covariance_says() -> None:
    """∂seed/∂tip from the estimating equations is what re-solving with a shifted tip gives."""
    run = _optical(3, 30.0)
    poses, dists = run.pose_track(), run.distance_track()
    opts = solve.SolveOptions(spec=run.configured, time_offset_s=0.0)
    base = solve.localize(poses, dists, run.tip_mm, opts)
    shifted = np.zeros((3, 3))
    for j in range(3):
        dt = np.eye(3)[j] * 0.05
        plus = solve.localize(poses, dists, run.tip_mm + dt, opts, x0=base.seed_mm)
        minus = solve.localize(poses, dists, run.tip_mm - dt, opts, x0=base.seed_mm)
        shifted[:, j] = (plus.seed_mm - minus.seed_mm) / 0.1
    with_tip = solve.localize(
        poses,
        dists,
        run.tip_mm,
        solve.SolveOptions(spec=run.configured, time_offset_s=0.0, tip_cov_mm2=TIP_COV_MM2),
    )
    expected = shifted @ np.asarray(TIP_COV_MM2) @ shifted.T
    added = with_tip.covariance_mm2 - base.covariance_mm2
    np.testing.assert_allclose(added, expected, rtol=0.05, atol=0.02 * float(np.max(np.abs(expected))))
    assert np.array_equal(with_tip.seed_mm, base.seed_mm)  # the estimate itself does not change


def test_a_miscalibrated_tip_stays_inside_the_ellipsoid_when_its_covariance_is_given() -> None:
    """Runs whose tip is off by a draw from the calibration's covariance: the truth lies inside the 95 %
    ellipsoid in most of them when that covariance is given, and in few when the tip is taken as exact."""
    rng = np.random.default_rng(21)
    inside_given, inside_exact = [], []
    for i in range(12):
        run = _optical(100 + i, 15.0)
        poses, dists = run.pose_track(), run.distance_track()
        tip = run.tip_mm + rng.multivariate_normal(np.zeros(3), np.asarray(TIP_COV_MM2))
        for cov, inside in ((TIP_COV_MM2, inside_given), (None, inside_exact)):
            opts = solve.SolveOptions(spec=run.configured, time_offset_s=0.0, tip_cov_mm2=cov)
            sol = solve.localize(poses, dists, tip, opts)
            inside.append(_m2(sol.seed_mm - run.seed_mm, sol.covariance_mm2) <= 7.81)
    assert np.mean(inside_given) >= 0.8
    assert np.mean(inside_exact) <= 0.4


def test_the_live_covariance_carries_the_tip_uncertainty() -> None:
    """The live filter publishes the anchor's covariance marginal over the tip, as the batch does; the
    estimate itself is the same."""
    run = _optical(7, 20.0)
    poses, dists = run.pose_track(), run.distance_track()
    tip = (float(run.tip_mm[0]), float(run.tip_mm[1]), float(run.tip_mm[2]))
    exact = replay_live(poses, dists, LiveConfig(tip_mm=tip, spec=run.configured))[-1]
    given = replay_live(poses, dists, LiveConfig(tip_mm=tip, spec=run.configured, tip_cov_mm2=TIP_COV_MM2))[
        -1
    ]
    batch = solve.localize(
        poses,
        dists,
        run.tip_mm,
        solve.SolveOptions(spec=run.configured, time_offset_s=0.0, tip_cov_mm2=TIP_COV_MM2),
    )
    assert given.position_mm == pytest.approx(exact.position_mm, abs=1e-3)
    assert given.r95_mm > 2.0 * exact.r95_mm
    assert given.r95_mm == pytest.approx(batch.r95_mm, rel=0.25)


@pytest.mark.parametrize(
    "bad",
    [
        ((1.0, 0.0), (0.0, 1.0)),
        ((1.0, 2.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
        ((-1.0, 0, 0), (0, 1.0, 0), (0, 0, 1.0)),
    ],
)
def test_a_malformed_tip_covariance_is_refused(bad: object) -> None:
    with pytest.raises(ValueError, match="tip covariance"):
        solve.SolveOptions(tip_cov_mm2=bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="tip covariance"):
        LiveConfig(tip_mm=(0.0, 0.0, 150.0), tip_cov_mm2=bad)  # type: ignore[arg-type]
