"""Follow-up probes of the honesty benchmark's families (docs/benchmarks.md, issue 12), on its own seeds:

    .venv/bin/python -m benchmarks.honesty_probes prefix --family drift --runs 50 --spans 15,30,60
    .venv/bin/python -m benchmarks.honesty_probes live --family drift --runs 150 [--range-offset-sd 0.2]
    .venv/bin/python -m benchmarks.honesty_probes driftless --runs 150 --spans 10,15,30
    .venv/bin/python -m benchmarks.honesty_probes tip --runs 50
    .venv/bin/python -m benchmarks.honesty_probes gate --family outliers --runs 150 [--no-stream-outliers]
    .venv/bin/python -m benchmarks.honesty_probes eiv --family blank-rows --runs 50 [--tau-fixed] [--linear]
        [--no-noise-learning]
    .venv/bin/python -m benchmarks.honesty_probes batch --family drift --runs 50 [--noise-prior-sd 3]
        [--rotation-prior-weight 0.33] [--tau-fixed] [--witness-weight 2] [--in-line-chi2 0] [--tuning 2.385]
    .venv/bin/python -m benchmarks.honesty_probes plain --family student-t --runs 150 --plain-c 1.5,4

- prefix: the batch (τ solved) on each acquisition's first N seconds: coverage of its 95 % ellipsoid, mean
  Mahalanobis², median r95, RMS error. What the live filter adopts at those times. With --range-offset-sd
  (here and in live) the run carries that budget for an offset of its ranges (solve.with_range_offset).
- driftless: the drift family's batch on each acquisition's first N seconds (--spans), with its drift and
  without it (taken out of the same distances): coverage of each, how far the drift moves the seed against
  how much it widens the covariance, by terciles of the drift's mean over the span. A drift whose mean over
  the span is large and whose change over it is small is, to first order, a seed shift along the mean line
  of sight: no residual shows it.
- live: the live filter replayed as the benchmark replays it: coverage of the published 95 % ellipsoid per
  5-s bin after the benchmark's settling time, every update and the anchored ones alone (the anchor's
  seed and covariance, with the readings that came while it was solved), and the share of runs covered
  in under half their updates (a few runs wholly out, or every run a little).
- tip: the tip-error family solved WITHOUT the tip's covariance (the estimator before it was counted).
- eiv: the batch with and without the EIV correction, against the plain solver; the correction's shift s
  against the error e of the fit without it (mean cosine, 2·E[e·s], E|s|²); τ's error and the poses gated,
  seedloc's (with the correction) against the plain solver's; the squared error less the plain solver's,
  paired by run, with its standard error (is a gap between the two RMS more than the runs' scatter).
  --linear: linear tip interpolation only (no cubic); --no-noise-learning: the configured noise, not
  learned from residuals. These two patch module constants of the estimator for the run (an ablation,
  not an option of seedloc).
- gate: where the batch's pose gate stands, per run: seedloc's RMS, and seedloc's on the plain solver's
  kept poses and on the generator's own (every gross pose out); the poses gated, of them clean, and the
  gross poses kept; what quality.stream_outliers finds (of it gross) and its time per call.
  --no-stream-outliers: the solve without that pre-filter (solve._without_stream_outliers), as before it.
  --tuning C[,C...]: the final fit's Cauchy constants to choose from (solve.TUNING_GRID); 2.385 alone: as
  before they were chosen by solve._tuning_for.
- batch: the batch (τ solved, or with --tau-fixed held at the truth; the tip's covariance where the family
  has one, as the benchmark) alone: RMS, coverage, mean Mahalanobis², the learned noise's medians, the
  error along each covariance's axes (weak to strong, mean squared in sd: 1 where that axis is sized
  right), the poses the gate left out per run and the Cauchy constants the final fits chose.
  --noise-prior-sd and --rotation-prior-weight patch quality.NOISE_PRIOR_REL_SD and ROTATION_PRIOR_WEIGHT (the noise prior's
  width) for the run, for any probe; --witness-weight patches solve.WITNESS_WEIGHT (above 1: no pose is
  cleared by its witnesses, the pose gate as it was before them); --in-line-chi2 patches
  solve.IN_LINE_CHI2 (0: no pose is cleared by the pose stream, the gate as it was before that).
- plain: the reference itself. seedloc's batch (as the benchmark runs it) and the plain solver as the
  benchmark runs it, without its per-pose gate, and with the gate at each Cauchy constant of --plain-c
  (robust sd): RMS of each, and each one's squared error less seedloc's, paired by run, with its standard
  error (positive: seedloc the more accurate). Where the plain solver's edge comes from. Last, seedloc
  with the tip interpolated on the line between its two poses instead of the cubic through four
  (sync.CUBIC_MAX_SPAN 0), paired the same way.
"""

from __future__ import annotations

import argparse
import multiprocessing
import sys
import time
from typing import Any

import numpy as np

from benchmarks.honesty import (
    LIVE_SETTLE_S,
    _mahalanobis2,
    _run_seed,
    _tip_cov,
    first_seconds,
    live_config,
    machine,
)
from seedloc.estimator import quality, solve, sync
from seedloc.estimator.sync import DistanceTrack, PoseTrack
from seedloc.service.livetrace import replay_live
from testkit.acquisition import Run, generate
from testkit.baselines import plain_solve

CHI2_3_95 = 7.81


def _run(family: str, index: int) -> Run:
    return generate(family, np.random.default_rng(_run_seed(family, index)), 60.0)


def _prefix(args: tuple[str, int, list[float], float]) -> list[float]:
    family, index, spans, offset_sd = args
    run = _run(family, index)
    tip_cov = solve.with_range_offset(_tip_cov(run), run.tip_in_use_mm, offset_sd)
    opts = solve.SolveOptions(spec=run.configured, time_offset_s=None, tip_cov_mm2=tip_cov)
    poses, dists = run.pose_track(), run.distance_track()
    out = []
    for span in spans:
        p, d, _ = first_seconds(poses, dists, span)
        sol = solve.localize(p, d, run.tip_in_use_mm, opts)
        e = sol.seed_mm - run.seed_mm
        out += [_mahalanobis2(e, sol.covariance_mm2), sol.r95_mm, float(e @ e)]
    return out


def _driftless(args: tuple[str, int, list[float]]) -> list[float]:
    """Per span: Mahalanobis² with the generator's drift and without it (the same run, the drift taken out of
    the distances), the drift's own shift of the seed |δ|², the trace it added to the covariance, and the
    drift's mean and sd over the span."""
    family, index, spans = args
    run = _run(family, index)
    poses, dists = run.pose_track(), run.distance_track()
    opts = solve.SolveOptions(spec=run.configured, time_offset_s=None)
    out: list[float] = []
    for span in spans:
        p, d, _ = first_seconds(poses, dists, span)
        drift_mm = run.drift_mm[: len(d)]  # the span's readings are the first len(d) (times in order)
        d0 = DistanceTrack(d.t_s, d.d_mm - drift_mm)
        sols = [solve.localize(p, x, run.tip_in_use_mm, opts) for x in (d, d0)]
        m2 = [_mahalanobis2(s.seed_mm - run.seed_mm, s.covariance_mm2) for s in sols]
        shift = sols[0].seed_mm - sols[1].seed_mm
        added = float(np.trace(sols[0].covariance_mm2 - sols[1].covariance_mm2))
        drift = drift_mm[np.isfinite(d.d_mm)]
        out += [*m2, float(shift @ shift), added, float(np.mean(drift)), float(np.std(drift))]
    return out


def _live(args: tuple[str, int, float, float]) -> list[float]:
    """Per 5-s bin after LIVE_SETTLE_S: updates inside the 95 % ellipsoid, updates, their summed
    Mahalanobis²; then the same for the anchored updates alone (the anchor's own seed and covariance)."""
    family, index, seconds, offset_sd = args
    run = _run(family, index)
    p, d, t0 = first_seconds(run.pose_track(), run.distance_track(), seconds)
    tip_cov = solve.with_range_offset(_tip_cov(run), run.tip_in_use_mm, offset_sd)
    ests = replay_live(p, d, live_config(run, tip_cov))
    bins = np.arange(LIVE_SETTLE_S, seconds + 1e-9, 5.0)
    out = np.zeros((2, len(bins) - 1, 3))
    for e in ests:
        k = int(np.searchsorted(bins, e.t_s - t0, side="right")) - 1
        if not 0 <= k < len(bins) - 1:
            continue
        m2 = _mahalanobis2(np.asarray(e.position_mm) - run.seed_mm, np.asarray(e.covariance_mm2))
        for row in (0, 1) if e.anchored else (0,):
            out[row, k] += (m2 <= CHI2_3_95, 1, m2)
    return list(out.ravel())


def _tip(index: int) -> float:
    run = _run("tip-error", index)
    opts = solve.SolveOptions(spec=run.configured, time_offset_s=None)
    sol = solve.localize(run.pose_track(), run.distance_track(), run.tip_in_use_mm, opts)
    return _mahalanobis2(sol.seed_mm - run.seed_mm, sol.covariance_mm2)


def _eiv(args: tuple[str, int, bool]) -> list[float]:
    family, index, tau_fixed = args
    run = _run(family, index)
    tau = run.tau_s if tau_fixed else None
    poses, dists = run.pose_track(), run.distance_track()
    with_eiv = solve.localize(
        poses, dists, run.tip_in_use_mm, solve.SolveOptions(spec=run.configured, time_offset_s=tau)
    )
    without = solve.localize(
        poses, dists, run.tip_in_use_mm, solve.SolveOptions(spec=run.configured, time_offset_s=tau, eiv=False)
    )
    plain = plain_solve(poses, dists, run.tip_in_use_mm)
    return [
        *(without.seed_mm - run.seed_mm),
        *(with_eiv.seed_mm - without.seed_mm),
        *(plain["seed_mm"] - run.seed_mm),
        with_eiv.time_offset_s - run.tau_s,
        plain["tau_s"] - run.tau_s,
        with_eiv.n_gated_poses,
        plain["n_gated_poses"],
    ]


def _batch(args: tuple[str, int, bool]) -> list[float]:
    family, index, tau_fixed = args
    run = _run(family, index)
    opts = solve.SolveOptions(
        spec=run.configured, time_offset_s=run.tau_s if tau_fixed else None, tip_cov_mm2=_tip_cov(run)
    )
    sol = solve.localize(run.pose_track(), run.distance_track(), run.tip_in_use_mm, opts)
    e, n = sol.seed_mm - run.seed_mm, sol.noise
    # The error along the covariance's own axes, weak first, in its sd there: which axis is mis-sized.
    var, axes = np.linalg.eigh(sol.covariance_mm2)
    z2 = ((axes.T @ e) ** 2 / var)[::-1]
    return [
        float(e @ e),
        _mahalanobis2(e, sol.covariance_mm2),
        n.sigma_d_mm,
        *n.sigma_p_mm,
        n.sigma_r_deg,
        *z2,
        sol.n_gated_poses,
        np.nan if sol.cauchy_c is None else sol.cauchy_c,
    ]


_KEPT: dict[str, np.ndarray] = {}  # the final track's stamps of the last solve (gate probe)
_gate_until_clean = solve._gate_until_clean


def _recording_gate(poses: PoseTrack, *args: Any, **kwargs: Any) -> Any:
    out = _gate_until_clean(poses, *args, **kwargs)
    _KEPT["t_s"] = out[0].t_s.copy()
    return out


def _gate(args: tuple[str, int, bool]) -> list[float]:
    family, index, _ = args
    run = _run(family, index)
    poses, dists, tip = run.pose_track(), run.distance_track(), run.tip_in_use_mm
    opts = solve.SolveOptions(spec=run.configured, time_offset_s=None)

    def err2(p: PoseTrack) -> float:
        e = solve.localize(p, dists, tip, opts).seed_mm - run.seed_mm
        return float(e @ e)

    solve._gate_until_clean = _recording_gate
    try:
        ours = err2(poses)
    finally:
        solve._gate_until_clean = _gate_until_clean
    valid, gross = run.pose_valid, run.pose_outlier & run.pose_valid
    kept = np.isin(run.pose_t_s, _KEPT["t_s"]) & valid
    plain = plain_solve(poses, dists, tip)
    p = poses.valid_only()
    t0 = time.perf_counter()
    found = quality.stream_outliers(p.t_s, p.p_mm + p.R @ tip)
    stream_ms = 1e3 * (time.perf_counter() - t0)
    return [
        ours,
        err2(PoseTrack(poses.t_s, poses.q_wxyz, poses.p_mm, valid & ~plain["gated_poses"])),
        err2(PoseTrack(poses.t_s, poses.q_wxyz, poses.p_mm, valid & ~gross)),
        float(np.sum((plain["seed_mm"] - run.seed_mm) ** 2)),
        float(np.sum(valid & ~kept)),
        float(np.sum(valid & ~kept & ~gross)),
        float(np.sum(gross & kept)),
        float(np.sum(gross)),
        float(len(found)),
        float(np.sum(run.pose_outlier[np.flatnonzero(valid)][found])),
        stream_ms,
    ]


def _rms(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(e * e, axis=1))))


# The ablations that set a module constant of the estimator for the run (forked workers inherit them):
# option -> (module, constant, help).
_CONSTANTS = {
    "--noise-prior-sd": (quality, "NOISE_PRIOR_REL_SD", "the noise prior's relative width"),
    "--rotation-prior-weight": (quality, "ROTATION_PRIOR_WEIGHT", "how firmly σ_r's prior is held"),
    "--witness-weight": (solve, "WITNESS_WEIGHT", "above 1: no witnesses, the pose gate before them"),
    "--eiv-rel-sd": (solve, "EIV_REL_SD", "the EIV correction's uncertainty, a fraction of its shift"),
    "--in-line-chi2": (solve, "IN_LINE_CHI2", "0: no flagged pose cleared by the pose stream itself"),
}


def _patch(a: argparse.Namespace) -> None:
    """The ablations: module constants of the estimator for this run (forked workers inherit them)."""
    if a.linear:
        sync.CUBIC_MAX_SPAN = 0.0
    if a.no_noise_learning:
        solve.NOISE_ROUNDS = 0
    if a.no_stream_outliers:
        solve._without_stream_outliers = lambda poses, tip_mm: poses.valid_only()
    if a.tuning is not None:
        solve.TUNING_GRID = tuple(float(c) for c in a.tuning.split(","))
    for option, (module, name, _) in _CONSTANTS.items():
        value = getattr(a, option[2:].replace("-", "_"))
        if value is not None:
            setattr(module, name, value)


def _plain(args: tuple[str, int, list[float]]) -> list[float]:
    family, index, constants = args
    run = _run(family, index)
    poses, dists, tip = run.pose_track(), run.distance_track(), run.tip_in_use_mm
    opts = solve.SolveOptions(spec=run.configured, time_offset_s=None, tip_cov_mm2=_tip_cov(run))
    seeds = [solve.localize(poses, dists, tip, opts).seed_mm, plain_solve(poses, dists, tip)["seed_mm"]]
    seeds.append(plain_solve(poses, dists, tip, gate=False)["seed_mm"])
    seeds += [plain_solve(poses, dists, tip, c_sd=c)["seed_mm"] for c in constants]
    cubic, sync.CUBIC_MAX_SPAN = sync.CUBIC_MAX_SPAN, 0.0  # seedloc with the line, for this solve only
    try:
        seeds.append(solve.localize(poses, dists, tip, opts).seed_mm)
    finally:
        sync.CUBIC_MAX_SPAN = cubic
    return [float(np.sum((x - run.seed_mm) ** 2)) for x in seeds]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("probe", choices=("prefix", "driftless", "live", "tip", "eiv", "batch", "gate", "plain"))
    ap.add_argument("--family", default="drift", help="honesty family (every probe but tip; default drift)")
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument(
        "--first",
        type=int,
        default=0,
        help="the first run's index: --first 150 --runs 150 are runs the 150-run table has not seen",
    )
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--spans", default="15,30,60", help="prefix, driftless: seconds, comma-separated")
    ap.add_argument(
        "--live-seconds", type=float, default=30.0, help="live: the replay's span, as the benchmark"
    )
    ap.add_argument(
        "--plain-c",
        default="",
        help="plain: the plain solver's Cauchy constants to try, robust sd, comma-separated",
    )
    ap.add_argument(
        "--tau-fixed",
        action="store_true",
        help="eiv, batch: τ fixed at the run's true value instead of solved",
    )
    ap.add_argument(
        "--range-offset-sd",
        type=float,
        default=0.0,
        help="prefix, live: a range-offset budget in mm configured with the run (seedloc solve "
        "--range-offset-sd), as a user who measured the probe's drift on the bench would",
    )
    ap.add_argument("--linear", action="store_true", help="eiv: linear tip interpolation only")
    ap.add_argument("--no-noise-learning", action="store_true", help="eiv: the configured noise only")
    ap.add_argument(
        "--no-stream-outliers", action="store_true", help="any probe: no pose taken out by the stream first"
    )
    ap.add_argument(
        "--tuning",
        default=None,
        help=f"any probe: the final fit's Cauchy constants to choose from, robust sd, comma-separated "
        f"({solve.CAUCHY_C} alone: as before they were chosen from the residuals)",
    )
    for option, (module, name, text) in _CONSTANTS.items():
        ap.add_argument(
            option, type=float, default=None, help=f"{module.__name__}.{name} for the run: {text}"
        )
    a = ap.parse_args(argv)
    _patch(a)
    m = machine()
    print(f"machine: {m['platform']}, nproc {m['nproc']}, load average {m['loadavg']}; {m['estimator']}")
    print("command: python -m benchmarks.honesty_probes " + " ".join(sys.argv[1:] if argv is None else argv))
    runs = range(a.first, a.first + a.runs)
    with multiprocessing.get_context("fork").Pool(a.jobs) as pool:
        if a.probe == "prefix":
            spans = [float(s) for s in a.spans.split(",")]
            r = np.array(pool.map(_prefix, [(a.family, i, spans, a.range_offset_sd) for i in runs]))
            for k, span in enumerate(spans):
                m2, r95, e2 = r[:, 3 * k], r[:, 3 * k + 1], r[:, 3 * k + 2]
                print(
                    f"{a.family}, first {span:g} s, {a.runs} runs: coverage {np.mean(m2 <= CHI2_3_95):.2f}, "
                    f"mean Mahalanobis² {m2.mean():.2f}, median r95 {np.median(r95):.3f} mm, RMS "
                    f"{np.sqrt(e2.mean()):.4f} mm"
                )
        elif a.probe == "driftless":
            spans = [float(s) for s in a.spans.split(",")]
            r = np.array(pool.map(_driftless, [(a.family, i, spans) for i in runs]))
            for k, span in enumerate(spans):
                m2, m2_0, shift2, added, mean, sd = r[:, 6 * k : 6 * k + 6].T
                by_mean = np.array_split(np.argsort(np.abs(mean)), 3)
                terciles = "; ".join(
                    f"|mean| {np.abs(mean[i]).mean():.2f} mm (sd over the span {sd[i].mean():.2f}): coverage "
                    f"{np.mean(m2[i] <= CHI2_3_95):.2f}, E|δ|² {shift2[i].mean():.1e}, added {added[i].mean():.1e}"
                    for i in by_mean
                    if len(i)  # fewer than three runs leave a tercile empty
                )
                print(
                    f"{a.family}, first {span:g} s, {a.runs} runs: coverage {np.mean(m2 <= CHI2_3_95):.2f} "
                    f"(Mahalanobis² {m2.mean():.2f}), without the drift {np.mean(m2_0 <= CHI2_3_95):.2f} "
                    f"({m2_0.mean():.2f}); the drift moves the seed by E|δ|² {shift2.mean():.1e} mm², the "
                    f"covariance's trace grows by {added.mean():.1e}; by the drift's mean over the span, "
                    f"terciles: {terciles}"
                )
        elif a.probe == "live":
            r = np.array(pool.map(_live, [(a.family, i, a.live_seconds, a.range_offset_sd) for i in runs]))
            r = r.reshape(a.runs, 2, -1, 3)
            for row, what in enumerate(("every update", "anchored updates")):
                tot = r[:, row].sum(axis=0)
                per_run = r[:, row, :, 0].sum(axis=1) / np.maximum(r[:, row, :, 1].sum(axis=1), 1)
                bins = ", ".join(
                    f"{LIVE_SETTLE_S + 5 * k:g}–{LIVE_SETTLE_S + 5 * (k + 1):g} s {b[0] / b[1]:.2f} "
                    f"(Mahalanobis² {b[2] / b[1]:.2f})"
                    for k, b in enumerate(tot)
                    if b[1]
                )
                print(
                    f"{a.family}, {a.runs} runs, {what}: coverage {tot[:, 0].sum() / tot[:, 1].sum():.2f}; "
                    f"by time {bins}; runs covered in under half their updates {np.mean(per_run < 0.5):.2f}"
                )
        elif a.probe == "batch":
            r = np.array(pool.map(_batch, [(a.family, i, a.tau_fixed) for i in runs]))
            print(
                f"{a.family}, {a.runs} runs: RMS {np.sqrt(r[:, 0].mean()):.4f} mm, coverage "
                f"{np.mean(r[:, 1] <= CHI2_3_95):.2f}, mean Mahalanobis² {r[:, 1].mean():.2f}; learned noise "
                f"(medians): σ_d {np.median(r[:, 2]):.3f} mm, σ_p {np.round(np.median(r[:, 3:6], axis=0), 3)} mm, "
                f"σ_r {np.median(r[:, 6]):.3f}°; mean squared error in sd along the covariance's axes, weak "
                f"to strong: {np.round(r[:, 7:10].mean(axis=0), 2)}; poses gated per run (mean) {r[:, 10].mean():.1f}; "
                f"Cauchy constant (robust sd) median {np.median(r[:, 11]):g}, {np.min(r[:, 11]):g}–"
                f"{np.max(r[:, 11]):g}"
            )
        elif a.probe == "gate":
            r = np.array(pool.map(_gate, [(a.family, i, False) for i in runs]))
            rms = np.sqrt(r[:, :4].mean(axis=0))
            print(
                f"{a.family}, {a.runs} runs: RMS {rms[0]:.4f} mm, on the plain solver's kept poses "
                f"{rms[1]:.4f}, on the generator's (no gross pose) {rms[2]:.4f}, plain {rms[3]:.4f}; per run: "
                f"poses gated {r[:, 4].mean():.1f}, of them clean {r[:, 5].mean():.1f}, gross kept "
                f"{r[:, 6].mean():.1f}, gross in all {r[:, 7].mean():.1f}; stream_outliers finds "
                f"{r[:, 8].mean():.1f}, of them gross {r[:, 9].mean():.1f}, median {np.median(r[:, 10]):.0f} ms"
            )
        elif a.probe == "plain":
            constants = [float(c) for c in a.plain_c.split(",") if c]
            r = np.array(pool.map(_plain, [(a.family, i, constants) for i in runs]))
            names = [
                "plain",
                "plain without its gate",
                *(f"plain at c {c:g}" for c in constants),
                "seedloc with linear tip interpolation",
            ]
            parts = []
            for name, col in zip(names, r[:, 1:].T, strict=True):
                d2 = col - r[:, 0]
                parts.append(
                    f"{name} {np.sqrt(col.mean()):.4f} (less seedloc's, paired {d2.mean():.1e} ± "
                    f"{d2.std(ddof=1) / np.sqrt(len(d2)):.1e} mm²)"
                )
            print(
                f"{a.family}, {a.runs} runs: RMS seedloc {np.sqrt(r[:, 0].mean()):.4f} mm; "
                + "; ".join(parts)
            )
        elif a.probe == "tip":
            m2 = np.array(pool.map(_tip, runs))
            print(
                f"tip-error without the tip covariance, {a.runs} runs: coverage {np.mean(m2 <= CHI2_3_95):.2f}, "
                f"mean Mahalanobis² {m2.mean():.1f}"
            )
        else:
            r = np.array(pool.map(_eiv, [(a.family, i, a.tau_fixed) for i in runs]))
            e, s, p = r[:, :3], r[:, 3:6], r[:, 6:9]
            tau_err_ms = 1e3 * r[:, 9:11]
            # Paired by run: seedloc's squared error less the plain solver's, with its standard error.
            d2 = np.sum((e + s) ** 2, axis=1) - np.sum(p * p, axis=1)
            cos = np.sum(e * s, axis=1) / np.maximum(
                np.linalg.norm(e, axis=1) * np.linalg.norm(s, axis=1), 1e-300
            )
            print(
                f"{a.family}, {a.runs} runs: RMS with EIV {_rms(e + s):.4f} mm, without {_rms(e):.4f}, plain "
                f"{_rms(p):.4f}; shift median {np.median(np.linalg.norm(s, axis=1)):.4f} mm, mean cos(e, s) "
                f"{np.mean(cos):.2f}, 2·E[e·s] {2 * np.mean(np.sum(e * s, axis=1)):.1e} mm², "
                f"E|s|² {np.mean(np.sum(s * s, axis=1)):.1e} mm²; τ error RMS {_rms(tau_err_ms[:, :1]):.2f} ms, "
                f"plain {_rms(tau_err_ms[:, 1:]):.2f}; poses gated per run {r[:, 11].mean():.1f}, plain "
                f"{r[:, 12].mean():.1f}; squared error less plain's, paired {d2.mean():.1e} ± "
                f"{d2.std(ddof=1) / np.sqrt(len(d2)):.1e} mm² (se)"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
