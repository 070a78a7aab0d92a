"""The tip's own uncertainty is counted in the seed's covariance, batch and live.

Every reading shares the tip: its calibration error does not average out, and along the probe axis it moves
the seed about one for one (reference/estimation.md §1.4). The acquisitions come from testkit/acquisition.py.
"""

import numpy as np
import pytest

from seedloc.estimator import live, solve
from seedloc.estimator.live import LiveConfig
from seedloc.service.livetrace import feed, replay_live
from testkit import acquisition

# A calibration's spread: ~0.05 mm across the probe, 0.15 mm along it (the axis is the marker's z here).
TIP_COV_MM2 = ((0.05**2, 0.0, 0.0), (0.0, 0.05**2, 0.0), (0.0, 0.0, 0.15**2))


def _optical(seed: int, seconds: float) -> acquisition.Run:
    return acquisition.generate("optical", np.random.default_rng(seed), seconds)


def _m2(err: np.ndarray, cov: np.ndarray) -> float:
    return float(err @ np.linalg.solve(cov, err))


def test_the_tip_refined_by_the_readings_widens_the_seed_as_the_block_inverse_says() -> None:
    """With its covariance given, the tip is fitted with the calibration as its prior. The seed's marginal
    covariance is then the fixed-tip one plus A Σ_t|data Aᵀ: A = ∂seed/∂tip (here from re-solving with a
    shifted tip) and Σ_t|data the tip's covariance after the readings (reported, and narrower than the
    calibration's). The live filter's anchors rest on this identity (anchor._step_tip)."""
    run = _optical(3, 30.0)
    poses, dists = run.pose_track(), run.distance_track()
    opts = solve.SolveOptions(spec=run.configured, time_offset_s=0.0)
    base = solve.localize(poses, dists, run.tip_mm, opts)
    assert base.tip_mm is None  # taken as exact: nothing refined, nothing reported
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
    assert with_tip.tip_mm is not None and with_tip.tip_covariance_mm2 is not None
    after = with_tip.tip_covariance_mm2
    assert np.trace(after) < 0.8 * np.trace(np.asarray(TIP_COV_MM2))
    expected = shifted @ after @ shifted.T
    added = with_tip.covariance_mm2 - base.covariance_mm2
    np.testing.assert_allclose(added, expected, rtol=0.1, atol=0.05 * float(np.max(np.abs(expected))))
    assert _m2(with_tip.seed_mm - base.seed_mm, with_tip.covariance_mm2) < 1.0  # the true tip barely moves


def test_a_miscalibrated_tip_is_refined_and_stays_inside_the_ellipsoid() -> None:
    """Runs whose tip is off by a draw from the calibration's covariance: with that covariance given, the
    readings pull the tip towards the truth, the seed comes out closer, and the truth lies inside the 95 %
    ellipsoid in most runs; taken as exact, in few."""
    rng = np.random.default_rng(21)
    inside_given, inside_exact, err_given, err_exact, tip_before, tip_after = [], [], [], [], [], []
    for i in range(12):
        run = _optical(100 + i, 15.0)
        poses, dists = run.pose_track(), run.distance_track()
        tip = run.tip_mm + rng.multivariate_normal(np.zeros(3), np.asarray(TIP_COV_MM2))
        for cov, inside, err in ((TIP_COV_MM2, inside_given, err_given), (None, inside_exact, err_exact)):
            opts = solve.SolveOptions(spec=run.configured, time_offset_s=0.0, tip_cov_mm2=cov)
            sol = solve.localize(poses, dists, tip, opts)
            inside.append(_m2(sol.seed_mm - run.seed_mm, sol.covariance_mm2) <= 7.81)
            err.append(float(np.linalg.norm(sol.seed_mm - run.seed_mm)))
            if sol.tip_mm is not None:
                tip_before.append(float(np.linalg.norm(tip - run.tip_mm)))
                tip_after.append(float(np.linalg.norm(sol.tip_mm - run.tip_mm)))
    assert np.mean(inside_given) >= 0.8
    assert np.mean(inside_exact) <= 0.4
    assert np.sqrt(np.mean(np.square(err_given))) < 0.85 * np.sqrt(np.mean(np.square(err_exact)))
    assert np.mean(tip_after) < 0.85 * np.mean(tip_before)


def test_the_live_filter_refines_the_tip_as_the_batch_does() -> None:
    """The live filter's anchors step the tip with the calibration as its prior: a miscalibrated tip ends
    where the batch puts it, the estimate with it, and the published covariance is the batch's, marginal
    over the tip."""
    run = _optical(7, 20.0)
    poses, dists = run.pose_track(), run.distance_track()
    wrong = run.tip_mm + np.array([0.06, -0.05, 0.15])
    tip = (float(wrong[0]), float(wrong[1]), float(wrong[2]))
    filt = live.LiveFilter(LiveConfig(tip_mm=tip, spec=run.configured, tip_cov_mm2=TIP_COV_MM2))
    given = feed(filt, poses, dists)[-1]
    exact = replay_live(poses, dists, LiveConfig(tip_mm=tip, spec=run.configured))[-1]
    batch = solve.localize(
        poses,
        dists,
        wrong,
        solve.SolveOptions(spec=run.configured, time_offset_s=0.0, tip_cov_mm2=TIP_COV_MM2),
    )
    assert batch.tip_mm is not None
    assert np.linalg.norm(filt.tip - batch.tip_mm) < 0.3 * np.linalg.norm(wrong - batch.tip_mm)
    assert np.linalg.norm(np.subtract(given.position_mm, batch.seed_mm)) < 0.3 * np.linalg.norm(
        np.subtract(exact.position_mm, batch.seed_mm)
    )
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
