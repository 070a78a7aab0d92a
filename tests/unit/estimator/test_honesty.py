"""The uncertainty stays honest on data the estimator was not built from (issue: honest everywhere).

The acquisitions come from testkit/acquisition.py (the honesty benchmark's generator), written without
drivers/scene.py. Each test pins one property that, when broken, let the 95 % ellipsoid miss the truth there.
"""

import dataclasses

import numpy as np
import pytest

from seedloc.estimator import live, quality, solve
from seedloc.estimator.geometry import matrix_to_quat, skew
from seedloc.estimator.live import LiveConfig
from seedloc.estimator.quality import NoiseSpec
from seedloc.estimator.sync import DistanceTrack, Pairs, PoseTrack
from seedloc.service.livetrace import replay_live
from testkit import acquisition


def test_the_covariance_counts_errors_that_readings_share() -> None:
    """Readings in groups of ten share one error (a slow camera frame): their information is that of one
    reading each, and a covariance that treats them as independent is ten times too small."""
    rng = np.random.default_rng(3)
    n, group = 2000, 10
    # Readings close in time see the seed from nearly the same direction.
    u = np.repeat(rng.normal(size=(n // group, 3)), group, axis=0) + 0.05 * rng.normal(size=(n, 3))
    jac = u / np.linalg.norm(u, axis=1)[:, None]
    t_s = np.arange(n) * 0.02  # 50 Hz: a group spans 0.2 s, inside one block of the sandwich
    estimates, reported, naive = [], [], []
    for _ in range(300):
        e = np.repeat(rng.normal(size=n // group), group) + 0.1 * rng.normal(size=n)
        estimates.append(np.linalg.lstsq(jac, e, rcond=None)[0])
        reported.append(solve._covariance(e, jac, None, n, t_s))
        naive.append(solve._covariance(e, jac, None, n, None))
    actual = np.cov(np.array(estimates).T)
    ratio = np.trace(np.mean(reported, axis=0)) / np.trace(actual)
    assert 0.75 < ratio < 1.35
    assert np.trace(np.mean(naive, axis=0)) < 0.25 * np.trace(actual)  # what ignoring them would report


def test_the_covariance_never_narrows_below_the_model() -> None:
    """Independent errors: the sandwich over ~60 blocks scatters around the model-based covariance (its
    smallest eigenvalue ~40 % low in some direction, by chance). The reported covariance stays at least as
    wide as the model's in every direction, and where the blocks do scatter more it follows them."""
    rng = np.random.default_rng(11)
    n = 3000
    jac = rng.normal(size=(n, 3))
    t_s = np.arange(n) / 45.0  # 67 s: 60 blocks of about a second
    lowest = []
    for _ in range(30):
        e = rng.normal(size=n)
        reported = solve._covariance(e, jac, None, n, t_s)
        model = solve._covariance(e, jac, None, n, None)
        lowest.append(np.linalg.eigvals(np.linalg.solve(model, reported)).real.min())
    assert min(lowest) > 1.0 - 1e-9
    # 15 readings, seen from nearly one direction, share one error
    jac = np.repeat(rng.normal(size=(n // 15, 3)), 15, axis=0) + 0.05 * rng.normal(size=(n, 3))
    shared = np.repeat(rng.normal(size=n // 15), 15) + 0.3 * rng.normal(size=n)
    reported = solve._covariance(shared, jac, None, n, t_s)
    model = solve._covariance(shared, jac, None, n, None)
    assert np.trace(reported) > 5.0 * np.trace(model)


def test_the_covariance_counts_a_slow_drift_that_the_fit_absorbs() -> None:
    """A range offset drifting with an 8 s correlation over 30 s (±0.4 mm): its mean over the acquisition
    is, to first order, a seed shift along the mean line of sight, so the fit absorbs it and the residuals
    show only the rest. The covariance still counts it: on average it is as large as the actual scatter
    (reading the residuals' autocovariance as it is gave 0.6 of it)."""
    from scipy.signal import lfilter

    rng = np.random.default_rng(5)
    n = 1350  # 30 s at 45 Hz
    t_s = np.arange(n) / 45.0
    # Lines of sight 7–34° off the depth axis, a new one every second (the hand's strokes).
    tilt = np.radians(np.repeat(rng.uniform(7, 34, n // 45), 45))
    az = np.repeat(rng.uniform(0, 2 * np.pi, n // 45), 45)
    u = np.c_[np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)]
    jac = u + 0.02 * rng.normal(size=(n, 3))
    phi = np.exp(-1.0 / (45 * 8.0))
    estimates, reported = [], []
    for _ in range(100):
        drift = lfilter(
            [np.sqrt(1 - phi**2) * 0.2], [1.0, -phi], rng.normal(size=n), zi=[phi * 0.2 * rng.normal()]
        )[0]
        e = drift + 0.5 * rng.normal(size=n)
        x = np.linalg.lstsq(jac, e, rcond=None)[0]
        estimates.append(x)
        reported.append(solve._covariance(e - jac @ x, jac, None, n, t_s))
    actual = np.cov(np.array(estimates).T)
    assert np.trace(np.mean(reported, axis=0)) > 0.85 * np.trace(actual)


def test_the_covariance_counts_the_noise_in_the_lines_of_sight() -> None:
    """2-mm tip noise at 8–30 mm: each measured line of sight scatters by ~0.1 rad, which looks like extra
    spread of directions, and so like lateral information the readings do not have. On these 60 runs, without
    taking it out of the bread the truth fell outside the 95 % ellipsoid in 28 % (mean Mahalanobis² 5.9);
    with it, in 3 % (3.2)."""
    rng = np.random.default_rng(7)
    n, runs = 400, 60
    opts = solve.SolveOptions(spec=NoiseSpec(sigma_d_mm=0.3, sigma_p_mm=(2.0, 2.0, 2.0), sigma_r_deg=0.0))
    m2 = []
    for _ in range(runs):
        tilt, az = np.radians(rng.uniform(0, 25, n)), rng.uniform(0, 2 * np.pi, n)
        u = np.c_[np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)]
        r = rng.uniform(8, 30, n)
        tips = -u * r[:, None] + 2.0 * rng.normal(size=(n, 3))  # around a seed at the origin
        i = np.arange(n)
        pairs = Pairs(
            np.arange(n) / 45.0,
            r + 0.3 * rng.normal(size=n),
            np.repeat(np.eye(3)[None], n, 0),
            tips,
            i,
            i,
            i,
            None,
            None,
            np.ones(n),
            np.ones(n),
            np.zeros(n),
        )
        model = solve.PairModel(
            pairs, np.zeros(3), opts, tips_mm=tips, sig_tip=np.repeat(4.0 * np.eye(3)[None], n, 0)
        )
        fit = solve.solve_pairs(model, np.full(3, 0.5), max_iter=20)
        m2.append(float(fit.x[:3] @ np.linalg.solve(fit.cov[:3, :3], fit.x[:3])))
    assert np.mean(np.asarray(m2) <= 7.815) >= 0.92
    assert np.mean(m2) < 3.5


def test_the_time_offset_from_noisy_poses_is_unbiased_and_its_sd_honest() -> None:
    """HMD-grade poses (2 mm at 30 Hz) beside 45-Hz readings. τ's sensitivity from the difference of the
    two bracketing poses carried their noise, correlated with the reading's own pose error: τ came out
    9–11 ms off with an sd of 0.7 ms. With the motion's velocity (PoseTrack.rates) it is within its sd."""
    for seed in (1, 2):
        run = _run("drift", seed, 30.0, drift_sd_mm=0.0)
        sol = solve.localize(
            run.pose_track(),
            run.distance_track(),
            run.tip_mm,
            solve.SolveOptions(spec=run.configured, time_offset_s=None),
        )
        assert sol.time_offset_sd_s is not None
        assert abs(sol.time_offset_s - run.tau_s) < 3.0 * sol.time_offset_sd_s


def test_a_slow_pose_stream_does_not_bias_the_seed_through_interpolation() -> None:
    """15 Hz poses of a hand that turns: tips interpolated on straight lines between poses cut the turns,
    ranges come out short and the seed moves by tens of µm, a bias no covariance counts. Noise-free poses
    and ranges isolate it: the seed stays well within what linear pairing costs (acquisition.interpolation_floor)."""
    run = _run("shared-pose", 5, 40.0, sigma_p_mm=(0.0, 0.0, 0.0), sigma_r_deg=0.0, sigma_d_mm=0.001)
    run.dist_d_mm = np.where(np.isfinite(run.dist_d_mm), run.dist_range_true_mm, np.nan)
    sol = solve.localize(
        run.pose_track(),
        run.distance_track(),
        run.tip_mm,
        solve.SolveOptions(spec=run.configured, time_offset_s=run.tau_s, robust=False, eiv=False),
    )
    floor = acquisition.interpolation_floor(run)
    assert floor > 0.01  # the motion does bend between poses
    assert np.linalg.norm(sol.seed_mm - run.seed_mm) < 0.3 * floor


def _run(family: str, seed: int, seconds: float = 40.0, **changes: object) -> acquisition.Run:
    fam = acquisition.FAMILIES[family]
    if changes:
        acquisition.FAMILIES[family] = dataclasses.replace(fam, **changes)  # type: ignore[arg-type]
    try:
        return acquisition.generate(family, np.random.default_rng(seed), seconds)
    finally:
        acquisition.FAMILIES[family] = fam


def test_batch_covariance_carries_the_time_offset_uncertainty() -> None:
    """With τ solved, the seed's covariance is marginal over τ: wider, along ∂s/∂τ, than at τ fixed."""
    run = _run("tau", 1)
    poses, dists = run.pose_track(), run.distance_track()
    free = solve.localize(
        poses, dists, run.tip_mm, solve.SolveOptions(spec=run.configured, time_offset_s=None)
    )
    assert free.time_offset_identified is True
    assert free.time_offset_sd_s is not None and free.time_offset_sd_s > 0
    fixed = solve.localize(
        poses, dists, run.tip_mm, solve.SolveOptions(spec=run.configured, time_offset_s=free.time_offset_s)
    )
    extra = free.covariance_mm2 - fixed.covariance_mm2
    assert np.linalg.eigvalsh(extra)[0] > -0.05 * np.trace(fixed.covariance_mm2)
    # What τ's uncertainty moves the seed by: ∂s/∂τ from solves at τ̂ ± 2 ms, times τ's variance.
    at = [
        solve.localize(poses, dists, run.tip_mm, solve.SolveOptions(spec=run.configured, time_offset_s=tau))
        for tau in (free.time_offset_s - 0.002, free.time_offset_s + 0.002)
    ]
    gain = (at[1].seed_mm - at[0].seed_mm) / 0.004
    expected = float(gain @ gain) * free.time_offset_sd_s**2
    assert 0.5 * expected < np.trace(extra) < 2.0 * expected


def test_an_unidentified_time_offset_stays_at_its_prior_and_says_so() -> None:
    """Readings taken while the probe hardly moves cannot tell τ: the solver keeps the configured τ and
    reports it as not identified, instead of a confident jump to a far minimum."""
    run = _run("optical", 2, 20.0)
    poses = run.pose_track()
    # Freeze the probe: every pose is the first one, so the ranges do not change with τ.
    still = PoseTrack.from_arrays(
        poses.t_s, np.repeat(poses.q_wxyz[:1], len(poses), 0), np.repeat(poses.p_mm[:1], len(poses), 0)
    )
    rng = np.random.default_rng(0)
    r0 = float(np.linalg.norm(run.seed_mm - (still.R[0] @ run.tip_mm + still.p_mm[0])))
    d = DistanceTrack(run.dist_t_s, r0 + rng.normal(0, 0.5, len(run.dist_t_s)))
    # One pose gives no geometry: add a second frozen probe position seen later, still without motion.
    opts = solve.SolveOptions(spec=run.configured, time_offset_s=None, tau_prior_s=0.03)
    with pytest.raises(solve.SolveError):  # one direction cannot locate a seed at all: said, not guessed
        solve.localize(still, d, run.tip_mm, opts)
    # With the usual motion but τ's prior far tighter than the data, τ is the prior's and flagged.
    sol = solve.localize(
        poses, run.distance_track(), run.tip_mm, dataclasses.replace(opts, tau_prior_sd_s=1e-4)
    )
    assert sol.time_offset_identified is False
    assert abs(sol.time_offset_s - 0.03) < 1e-3


def test_noise_components_are_learned_from_the_residuals() -> None:
    """Configured 0.5 mm, the distances really have 1.5 mm; camera pose noise of 1/1/3 mm lies along an
    axis nobody configured. The solver reports what it learned, and finds the camera's depth axis."""
    under = _run("underconfigured", 4)
    sol = solve.localize(
        under.pose_track(),
        under.distance_track(),
        under.tip_mm,
        solve.SolveOptions(spec=under.configured, time_offset_s=0.0),
    )
    # What the ranges tell is the total along each line of sight (range noise and pose noise seen along
    # it add up); how much of an isotropic part is which, the prior decides. True: 1.5² + 0.3² mm².
    pr = solve._Model(
        under.pose_track(), under.distance_track(), 0.0, solve.SolveOptions(), False, False, under.tip_mm
    ).pairs
    v = sol.seed_mm - pr.tips(under.tip_mm)
    u = v / np.linalg.norm(v, axis=1)[:, None]
    along = sol.noise.sigma_d_mm**2 + np.einsum("ni,ij,nj->n", u, sol.noise.cov_p_mm2, u)
    assert 0.8 * (1.5**2 + 0.3**2) < float(np.median(along)) < 1.25 * (1.5**2 + 0.3**2)
    assert sol.noise.sigma_d_mm > 1.0  # far from the configured 0.5
    cam = _run("camera", 5, 60.0, sigma_r_deg=0.0, outlier_frac=(0.0, 0.0), distance_nu=None)
    sol = solve.localize(
        cam.pose_track(),
        cam.distance_track(),
        cam.tip_mm,
        solve.SolveOptions(spec=cam.configured, time_offset_s=cam.tau_s),
    )
    true_axis = np.linalg.eigh(cam.pose_cov_tip_mm2[0])[1][:, -1]
    learned_axis = np.linalg.eigh(sol.noise.cov_p_mm2)[1][:, -1]
    assert abs(float(true_axis @ learned_axis)) > np.cos(np.radians(25))
    assert np.linalg.norm(sol.seed_mm - cam.seed_mm) < 3 * np.sqrt(np.trace(sol.covariance_mm2))


def test_the_pose_stream_tells_its_own_noise() -> None:
    """A quadratic through five poses follows the hand; what the centre pose leaves over is the tracker's
    noise. Camera grade (1/1/3 mm in a random frame, 0.8°, 8 % gross pose errors): the covariance's axes and
    sizes and σ_r come back; noise-free poses give next to nothing (the motion is followed, not counted)."""
    cam = _run("camera", 5, 30.0)
    poses = cam.pose_track()
    jitter = quality.pose_jitter(poses.t_s, poses.R, poses.p_mm, poses.valid)
    assert jitter is not None
    cov_p, sigma_r_deg = jitter
    sr = np.radians(acquisition.FAMILIES["camera"].sigma_r_deg)
    lever = skew(cam.pose_R_true[0] @ cam.tip_mm)  # the tip's covariance less the rotation's part
    w_true, v_true = np.linalg.eigh(cam.pose_cov_tip_mm2[0] - sr**2 * lever @ lever.T)
    w, v = np.linalg.eigh(cov_p)
    np.testing.assert_allclose(np.sqrt(w), np.sqrt(w_true), rtol=0.2)
    assert abs(float(v[:, -1] @ v_true[:, -1])) > np.cos(np.radians(15))
    assert sigma_r_deg == pytest.approx(0.8, rel=0.2)
    exact = PoseTrack.from_arrays(cam.pose_t_s, matrix_to_quat(cam.pose_R_true), cam.pose_p_true_mm)
    cov_0, sigma_r_0 = quality.pose_jitter(exact.t_s, exact.R, exact.p_mm, exact.valid) or (np.eye(3), 1.0)
    assert float(np.sqrt(np.max(np.linalg.eigvalsh(cov_0)))) < 0.02  # mm, against 1–3 mm of noise
    assert sigma_r_0 < 0.02


def test_the_pose_noise_measured_from_the_poses_splits_what_the_ranges_cannot() -> None:
    """An isotropic pose noise adds to every range as range noise does: the ranges alone cannot tell the
    two apart, and with the configured 0.5 mm / 0.1 mm as the prior the 0.3-mm poses of the
    underconfigured family were learned as 0.1 mm and the range noise took the rest. With the pose
    stream's own jitter as the pose prior, both come out near the truth (1.5 mm, 0.3 mm)."""
    under = _run("underconfigured", 4, 30.0)
    sol = solve.localize(
        under.pose_track(),
        under.distance_track(),
        under.tip_mm,
        solve.SolveOptions(spec=under.configured, time_offset_s=0.0),
    )
    assert sol.noise.sigma_d_mm == pytest.approx(1.5, rel=0.1)
    assert np.sqrt(np.linalg.eigvalsh(sol.noise.cov_p_mm2)) == pytest.approx([0.3, 0.3, 0.3], rel=0.25)
    assert sol.noise.sigma_r_deg == pytest.approx(0.15, rel=0.25)


def test_every_round_of_noise_learning_starts_from_the_configured_prior() -> None:
    """The batch learns the noise, re-fits and learns again: every round's prior is the configured noise.
    Were it the previous round's estimate, the same residuals would count again each round and the pose
    variances drift away (here from the true 0.1 mm to 0.26 mm in four rounds on the same residuals)."""
    run = _run("optical", 3, 30.0)
    opts = solve.SolveOptions(spec=run.configured, time_offset_s=run.tau_s)
    poses = run.pose_track().valid_only()
    model = solve._Model(poses, run.distance_track(), run.tau_s, opts, False, False, run.tip_mm)
    x = solve._irls(model, run.seed_mm, True, 20).x
    rounds = []
    for _ in range(4):  # the same residuals each time: the estimate settles, it does not walk
        model.learn_noise(x, None)
        s = model.opts.spec
        rounds.append([s.sigma_d_mm, *s.sigma_p_mm, s.sigma_r_deg])
    assert np.allclose(rounds[-1], rounds[-2], rtol=1e-3)
    assert max(rounds[-1][1:4]) < 0.2


def test_live_covariance_carries_the_time_offset_uncertainty() -> None:
    """The live filter publishes a covariance marginal over τ: the same stream with τ's prior made exact
    publishes a smaller one."""
    run = _run("tau", 3, 12.0)
    poses, dists = run.pose_track(), run.distance_track()
    tip = (float(run.tip_mm[0]), float(run.tip_mm[1]), float(run.tip_mm[2]))
    loose = replay_live(poses, dists, LiveConfig(tip_mm=tip, spec=run.configured))[-1]
    exact = replay_live(
        poses,
        dists,
        LiveConfig(tip_mm=tip, spec=run.configured, time_offset_s=run.tau_s, time_offset_sd_s=1e-6),
    )[-1]
    assert loose.time_offset_identified and np.isfinite(loose.time_offset_sd_s)
    assert abs(loose.time_offset_s - run.tau_s) < 5 * loose.time_offset_sd_s + 1e-3
    assert np.trace(loose.covariance_mm2) > 1.02 * np.trace(exact.covariance_mm2)
    assert live.LiveState(loose.state) is not live.LiveState.DIVERGED


def test_readings_pair_across_dropped_frames_batch_and_live() -> None:
    """A tracker export marks 10 % of the frames invalid (tool missing for one frame): a reading next to one
    pairs between the valid frames either side, so almost no reading is lost (pairing only between
    adjacent valid frames loses one in five)."""
    run = _run("blank-rows", 4, 15.0)
    poses, dists = run.pose_track(), run.distance_track()
    assert 0.05 < np.mean(~poses.valid) < 0.15
    readings = int(np.sum(np.isfinite(dists.d_mm) & (dists.t_s > poses.t_s[0]) & (dists.t_s < poses.t_s[-1])))
    sol = solve.localize(poses, dists, run.tip_mm, solve.SolveOptions(spec=run.configured))
    assert sol.n_used + sol.n_rejected >= 0.97 * readings
    tip = (float(run.tip_mm[0]), float(run.tip_mm[1]), float(run.tip_mm[2]))
    last = replay_live(poses, dists, LiveConfig(tip_mm=tip, spec=run.configured))[-1]
    assert last.n_pairs >= 0.97 * readings


def test_gross_pose_errors_are_gated_until_none_is_left() -> None:
    """5–10 % gross pose errors: gating the poses whose readings are outliers once leaves more of them
    flagged on the refit (their error hid behind a worse neighbour's); the batch gates again until none is
    (at most solve.GATE_ROUNDS times), as a plain solver that gates until nothing more goes."""
    for seed in (0, 1):
        run = _run("outliers", seed, 20.0)
        poses, dists = run.pose_track().valid_only(), run.distance_track()
        opts = solve.SolveOptions(spec=run.configured, time_offset_s=run.tau_s)
        model = solve._Model(poses, dists, run.tau_s, opts, False, False, run.tip_mm)
        fit = solve._irls(model, run.seed_mm + 1.0, True, 30)
        once = solve._gate_poses(poses, model, fit, opts)
        assert once is not None
        m1 = solve._Model(once, dists, run.tau_s, opts, False, False, run.tip_mm)
        assert solve._gate_poses(once, m1, solve._irls(m1, fit.x, True, 20), opts) is not None
        gated, m, f = solve._gate_until_clean(poses, dists, run.tau_s, opts, run.tip_mm, model, fit)
        assert len(gated) < len(once)
        assert solve._gate_poses(gated, m, f, opts) is None


def test_the_pose_stream_tells_a_gross_pose_from_its_neighbours() -> None:
    """A pose's tip against a quadratic through its neighbours: within the stream's own jitter for a clean
    pose (Mahalanobis² about χ²₃), far outside it for a 2-mm gross error. A clean pose next to a gross one
    is predicted from the poses beyond it when both are suspects, so its neighbour does not spoil it."""
    run = _run("optical", 2, 20.0)
    poses = run.pose_track()
    tips = poses.p_mm + poses.R @ run.tip_mm
    clean = np.arange(100, 1100, 7)
    got = quality.in_line_residuals(poses.t_s, tips, clean)
    assert got is not None
    _, m2, usable = got
    assert usable.all() and 2.4 < float(np.mean(m2)) < 3.6
    gross, beside = clean[::2], clean[::2] + 1
    moved = tips.copy()
    moved[gross] += 2.0 * np.array([0.6, 0.0, 0.8])
    _, m2_gross, _ = quality.in_line_residuals(poses.t_s, moved, gross) or (None, np.zeros(1), None)
    assert np.all(m2_gross > 3 * quality.CHI2_3_99)
    both = np.sort(np.r_[gross, beside])
    got = quality.in_line_residuals(poses.t_s, moved, both)
    assert got is not None
    _, m2_both, usable = got
    assert usable.all() and np.all(m2_both[np.isin(both, gross)] > 3 * quality.CHI2_3_99)
    m2_beside = m2_both[np.isin(both, beside)]
    assert float(np.mean(m2_beside)) < 4.5 and np.mean(m2_beside < quality.CHI2_3_99) > 0.95
    # Predicted through the gross neighbour instead (it is not a suspect), most look gross themselves.
    _, m2_spoilt, _ = quality.in_line_residuals(poses.t_s, moved, beside) or (None, np.zeros(1), None)
    assert np.mean(m2_spoilt > quality.CHI2_3_99) > 0.9


def test_the_pose_stream_finds_its_own_gross_errors() -> None:
    """quality.stream_outliers, the stream alone: 5-mm errors at scattered poses, two of them side by side,
    are found and nothing else is (a gross pose also spoils its neighbours' fits, by less); a clean stream
    and a noise-free one whose motion turns give none. On camera grade (1/1/3 mm, 8 % gross errors of
    5–50 mm) what it finds is gross: the many it leaves, within 10 sd of the jitter, are the readings'
    gate's to judge."""
    run = _run("optical", 2, 20.0)
    poses = run.pose_track()
    tips = poses.p_mm + poses.R @ run.tip_mm
    assert len(quality.stream_outliers(poses.t_s, tips)) == 0
    gross = np.r_[np.arange(100, 1100, 37), 500, 501]
    moved = tips.copy()
    moved[gross] += 5.0 * np.array([0.0, 0.6, 0.8])
    assert quality.stream_outliers(poses.t_s, moved).tolist() == np.unique(gross).tolist()
    exact = PoseTrack.from_arrays(run.pose_t_s, matrix_to_quat(run.pose_R_true), run.pose_p_true_mm)
    assert len(quality.stream_outliers(exact.t_s, exact.p_mm + exact.R @ run.tip_mm)) == 0
    cam = _run("camera", 5, 30.0)
    p = cam.pose_track()
    found = quality.stream_outliers(p.t_s, p.p_mm + p.R @ cam.tip_mm)
    assert len(found) > 10 and np.mean(cam.pose_outlier[found]) >= 0.9


def test_gross_poses_nobody_reads_at_do_not_take_their_clean_neighbours_with_them() -> None:
    """60 Hz poses, 45 Hz readings: a quarter of the poses are no reading's nearest, and a gross error there
    is not flagged by the readings' gate; its clean neighbour was, instead, and gated (its in-line test
    leant on the gross pose). With the stream's own gross errors taken out first (solve._without_stream_
    outliers), the solve leaves out about as many poses as are gross; it left a quarter more before."""
    n_gated, n_gross = 0, 0
    for seed in (0, 1, 3):
        run = _run("outliers", seed, 20.0)
        opts = solve.SolveOptions(spec=run.configured)
        n_gated += solve.localize(run.pose_track(), run.distance_track(), run.tip_mm, opts).n_gated_poses
        n_gross += int(np.sum(run.pose_outlier & run.pose_valid))
    assert 0.9 * n_gross <= n_gated <= 1.1 * n_gross


def test_the_pose_stream_test_skips_poses_whose_neighbours_repeat_a_time() -> None:
    """A tracker export may stamp frames alike. Pose 299's four neighbours then have only two times, and no
    quadratic goes through them: those poses are not judged (usable False) rather than failing the solve."""
    run = _run("optical", 3, 10.0)
    t = run.pose_t_s.copy()
    t[298], t[301] = t[297], t[300]
    poses = PoseTrack.from_arrays(t, run.pose_q_wxyz, run.pose_p_mm)
    got = quality.in_line_residuals(poses.t_s, poses.p_mm + poses.R @ run.tip_mm, np.array([299, 400]))
    assert got is not None
    assert got[2].tolist() == [False, True]


def test_a_heavy_reading_at_a_clean_pose_is_cleared_by_the_pose_stream_and_a_gross_pose_is_not() -> None:
    """60 Hz poses, 45 Hz readings: one reading per pose, and no other reading leans on a pose enough to
    witness it. A reading 3 mm short flags its pose; the pose stream shows that pose where its neighbours
    put it, so the reading is the outlier and the pose stays (before, heavy-tailed distances gated about
    40 clean poses a run). A pose measured 3 mm off towards the seed spoils its readings the same way and is
    not cleared: the stream shows the 3 mm."""
    run = _run("optical", 6, 20.0)
    poses, dists = run.pose_track().valid_only(), run.distance_track()
    opts = solve.SolveOptions(spec=run.configured, time_offset_s=run.tau_s)
    model = solve._Model(poses, dists, run.tau_s, opts, False, False, run.tip_mm)
    fit = solve._irls(model, run.seed_mm, True, 30)
    pairs = model.pairs
    heavy = np.arange(200, len(pairs) - 200, 23)
    flagged = np.unique(pairs.nearest[heavy])
    short = dataclasses.replace(fit, resid_mm=fit.resid_mm + np.isin(np.arange(len(pairs)), heavy) * 3.0)
    z = short.resid_mm * (fit.z / np.where(fit.resid_mm == 0, 1.0, fit.resid_mm))
    witnessed = solve._cleared_poses(poses, pairs, z, flagged, 3.0 * fit.scale)
    assert np.mean(witnessed) < 0.2  # the readings beside them cannot tell
    assert np.mean(solve._in_line_poses(poses, pairs, short, flagged, run.tip_mm)) > 0.95
    # The same poses, each measured 3 mm nearer the seed: the stream clears none of them.
    tips = pairs.tips(run.tip_mm)
    p = poses.p_mm.copy()
    for k in flagged:
        mine = pairs.nearest == k
        u = np.mean(run.seed_mm - tips[mine], axis=0)
        p[k] += 3.0 * u / np.linalg.norm(u)
    moved = dataclasses.replace(poses, p_mm=p)
    m_moved = solve._Model(moved, dists, run.tau_s, opts, False, False, run.tip_mm)
    f_moved = solve._irls(m_moved, run.seed_mm, True, 30)
    assert not np.any(solve._in_line_poses(moved, m_moved.pairs, f_moved, flagged, run.tip_mm))


def test_the_solve_reports_the_poses_its_gate_left_out() -> None:
    """Nothing silent: a pose the gate leaves out is counted in the solution (`seedloc solve` prints it)."""
    run = _run("outliers", 8, 20.0)
    sol = solve.localize(
        run.pose_track(), run.distance_track(), run.tip_mm, solve.SolveOptions(spec=run.configured)
    )
    n_outliers = int(np.sum(run.pose_outlier & run.pose_valid))
    assert 0.5 * n_outliers <= sol.n_gated_poses <= 2.0 * n_outliers
    assert sol.as_dict()["n_gated_poses"] == sol.n_gated_poses
    clean = _run("optical", 8, 20.0)
    opts = solve.SolveOptions(spec=clean.configured)
    assert solve.localize(clean.pose_track(), clean.distance_track(), clean.tip_mm, opts).n_gated_poses < 5


def test_the_loss_follows_the_residuals_tails() -> None:
    """The final fit's Cauchy constant is the one of least asymptotic variance on its residuals: Gaussian
    tails are fitted nearly by least squares, heavy tails and gross errors keep a robust loss."""
    rng = np.random.default_rng(3)
    gauss = rng.normal(size=3000)
    assert solve._tuning_for(gauss, 1.0) == max(solve.TUNING_GRID)
    assert solve._tuning_for(2.0 * gauss, 2.0) == max(solve.TUNING_GRID)  # in units of the robust scale
    assert solve._tuning_for(rng.standard_t(2.5, size=3000), 1.0) == solve.CAUCHY_C
    gross = np.where(rng.random(3000) < 0.05, rng.normal(scale=20.0, size=3000), gauss)
    assert solve._tuning_for(gross, 1.0) <= 3.0  # a 20-sd error still weighs 2 % of a clean reading
    for family, expected in (("optical", max(solve.TUNING_GRID)), ("student-t", solve.CAUCHY_C)):
        run = _run(family, 2, 20.0)
        opts = solve.SolveOptions(spec=run.configured)
        sol = solve.localize(run.pose_track(), run.distance_track(), run.tip_mm, opts)
        assert sol.cauchy_c == expected, family
        assert sol.as_dict()["cauchy_c"] == expected
