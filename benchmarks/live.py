"""Live-filter benchmark (issue 3): error, r95 and consistency over time, stop time, cost, moving seed.

    .venv/bin/python -m benchmarks.live --runs 20 --plot docs/live-s1-s2.png

Each run replays an emulated acquisition through the LiveFilter sample by sample (as the daemon feeds it)
and compares every published estimate with the truth. Coverage is the fraction of runs whose truth lies in
the published 95 % ellipsoid at the checkpoint. Costs are wall-clock per call on this box (2 cores shared
with whatever else runs), split into plain EKF updates and updates that re-anchored.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time

import numpy as np

from seedloc.drivers.scene import Scene, scenario
from seedloc.estimator import quality, solve
from seedloc.estimator.live import LiveConfig, LiveEstimate, LiveFilter
from seedloc.estimator.quality import CHI2_3_95
from seedloc.estimator.sync import DistanceTrack, PoseTrack
from seedloc.service.offline import acquisition
from testkit.replay import add_sample, time_order

CHECKPOINTS = (5.0, 10.0, 30.0, 60.0, 120.0)


def timed_replay(
    poses: PoseTrack, dists: DistanceTrack, cfg: LiveConfig
) -> tuple[list[LiveEstimate], list[float], list[float]]:
    live = LiveFilter(cfg)
    out: list[LiveEstimate] = []
    plain: list[float] = []
    anchored: list[float] = []
    for kind, k in time_order(poses, dists):
        t0 = time.perf_counter()
        new = add_sample(live, poses, dists, kind, k)
        dt = time.perf_counter() - t0
        if new:
            (anchored if any(e.anchored for e in new) else plain).append(dt / len(new))
            out += new
    return out, plain, anchored


def at(est: list[LiveEstimate], t: float) -> LiveEstimate:
    k = int(np.searchsorted([e.t_s for e in est], t))
    return est[min(max(k - 1, 0), len(est) - 1)]


def _checkpoint(e: LiveEstimate, seed_mm: np.ndarray) -> tuple[float, float, bool]:
    """(error mm, r95 mm, whether the 95 % ellipsoid holds the truth) of one estimate."""
    v = np.asarray(e.position_mm) - seed_mm
    return (
        float(np.linalg.norm(v)),
        e.r95_mm,
        float(v @ np.linalg.solve(np.asarray(e.covariance_mm2), v)) <= CHI2_3_95,
    )


def _crlb_trace(poses: PoseTrack, dists: DistanceTrack, scene: Scene, spec: quality.NoiseSpec) -> float:
    """trace of the seed's CRLB (mm²) over the acquisition's pairs."""
    tip = np.asarray(scene.tip_in_marker_mm)
    m = solve._Model(poses, dists, 0.0, solve.SolveOptions(spec=spec), False, False, tip)
    pr = m.pairs
    return float(
        np.trace(
            quality.crlb_seed(
                scene.seed_mm, pr.tips(tip), pr.R, tip, spec, pr.nearest, noise_gain=pr.noise_gain
            )
        )
    )


def _ms(costs: list[float]) -> tuple[float, float]:
    """Median and p99 of per-call costs, in ms."""
    return 1e3 * float(np.median(costs)), 1e3 * float(np.percentile(costs, 99))


def run_scenario(
    name: str, runs: int
) -> tuple[dict[str, object], list[tuple[np.ndarray, np.ndarray, np.ndarray]]]:
    spec = quality.CAMERA_SPEC if name == "S2" else quality.OPTICAL_SPEC
    rows = {c: [] for c in CHECKPOINTS}  # type: dict[float, list[tuple[float, float, bool]]]
    stop = []
    final = []
    crlb = []
    costs_plain: list[float] = []
    costs_anchor: list[float] = []
    curves = []
    for seed in range(runs):
        scene = scenario(name, seed)
        poses, dists = acquisition(scene)
        est, plain, anch = timed_replay(poses, dists, LiveConfig(tip_mm=scene.tip_in_marker_mm, spec=spec))
        costs_plain += plain
        costs_anchor += anch
        for c in CHECKPOINTS:
            rows[c].append(_checkpoint(at(est, c), scene.seed_mm))
        ready = next((e for e in est if e.stop_ready), None)
        if ready is not None:
            stop.append((ready.t_s, float(np.linalg.norm(np.asarray(ready.position_mm) - scene.seed_mm))))
        final.append(float(np.sum((np.asarray(est[-1].position_mm) - scene.seed_mm) ** 2)))
        crlb.append(_crlb_trace(poses, dists, scene, spec))
        ts = np.array([e.t_s for e in est])
        errs = np.array([np.linalg.norm(np.asarray(e.position_mm) - scene.seed_mm) for e in est])
        r95s = np.array([e.r95_mm for e in est])
        curves.append((ts, errs, r95s))
        print(f"\r{name}: run {seed + 1}/{runs}", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    res: dict[str, object] = {
        "scenario": name,
        "runs": runs,
        "checkpoints": {c: tuple(np.mean([r[f] for r in rows[c]]) for f in range(3)) for c in CHECKPOINTS},
        "stop_ready_runs": len(stop),
        "stop_time_median_s": float(np.median([s[0] for s in stop])) if stop else float("nan"),
        "stop_err_mean": float(np.mean([s[1] for s in stop])) if stop else float("nan"),
        "stop_err_max": float(np.max([s[1] for s in stop])) if stop else float("nan"),
        "final_rms_over_crlb": float(np.sqrt(np.mean(final)) / np.sqrt(np.mean(crlb))),
        "update_ms": _ms(costs_plain),
        "anchor_ms": _ms(costs_anchor),
    }
    return res, curves


def reanchor_cost(n_pairs: int, repeats: int = 20) -> float:
    """Median time of one warm re-anchor (as the live filter runs it) over n_pairs optical pairs."""
    scene = scenario("S1", 0)
    poses, dists = acquisition(scene)
    tip = np.asarray(scene.tip_in_marker_mm)
    m = solve._Model(poses, dists, 0.0, solve.SolveOptions(), False, False, tip)
    pairs = m.pairs.subset(np.arange(min(n_pairs, len(m.pairs))))
    model = solve.PairModel(pairs, tip, solve.SolveOptions(), prior=(scene.seed_mm, 15.0))
    x0 = scene.seed_mm + 0.05
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        solve.solve_pairs(model, x0, max_iter=1, scale=1.0, eiv_steps=1)
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def moving(runs: int) -> tuple[float, float, float]:
    """Tracking mode on the moving scenario: seconds after the 5 mm step until within 1 mm (first time,
    and for good up to 75 s), and the mean error during the 0.5 mm/s drift."""
    first, good, drift = [], [], []
    for seed in range(runs):
        scene = scenario("moving", seed)
        poses, dists = acquisition(scene)
        est, _, _ = timed_replay(poses, dists, LiveConfig(tip_mm=scene.tip_in_marker_mm, tracking=True))
        t = np.array([e.t_s for e in est])
        err = np.array([np.linalg.norm(np.asarray(e.position_mm) - scene.seed_at(e.t_s)) for e in est])
        step = scene.seed_motion.step_at_s or 0.0
        post = (t > step) & (t < 75.0)
        within = np.nonzero(post & (err < 1.0))[0]
        first.append(t[within[0]] - step if len(within) else np.inf)
        bad = np.nonzero(post & (err >= 1.0))[0]
        good.append((t[bad[-1]] - step) if len(bad) else 0.0)
        drift.append(float(np.mean(err[(t > 10) & (t < 30)])))
        print(f"\rmoving: run {seed + 1}/{runs}", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    return float(np.median(first)), float(np.median(good)), float(np.mean(drift))


def plot(curves: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(curves), figsize=(6 * len(curves), 4), sharey=True)
    grid = np.linspace(1.0, 120.0, 400)
    for ax, (name, cs) in zip(np.atleast_1d(axes), curves.items(), strict=True):
        e = np.array([np.interp(grid, t, err) for t, err, _ in cs])
        r = np.array([np.interp(grid, t, r95) for t, _, r95 in cs])
        ax.fill_between(
            grid, np.percentile(e, 10, axis=0), np.percentile(e, 90, axis=0), alpha=0.25, color="C0"
        )
        ax.plot(grid, np.median(e, axis=0), color="C0", label="3-D error (median, 10–90 %)")
        ax.plot(grid, np.median(r, axis=0), color="C3", label="published r95 (median)")
        ax.axhline(1.0, color="grey", ls=":", lw=1)
        ax.set_yscale("log")
        ax.set_xlabel("time since first reading (s)")
        ax.set_title(f"{name}: live estimate, {len(cs)} runs")
        ax.grid(alpha=0.3, which="both")
    np.atleast_1d(axes)[0].set_ylabel("mm")
    np.atleast_1d(axes)[0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def first_stop_ready(names: list[str], runs: int) -> None:
    """For each scenario: the worst error of the first stop-ready estimate over `runs` seeds, its median
    time, and how many runs ever published a stop-ready estimate more than 1 mm off (τ configured as 0)."""
    for name in names:
        spec = quality.CAMERA_SPEC if name == "S2" else quality.OPTICAL_SPEC
        worst, times, bad, never = 0.0, [], 0, 0
        for seed in range(runs):
            scene = scenario(name, seed)
            est, _, _ = timed_replay(
                *acquisition(scene), LiveConfig(tip_mm=scene.tip_in_marker_mm, spec=spec)
            )
            ready = [e for e in est if e.stop_ready]
            if not ready:
                never += 1
                continue
            errs = [float(np.linalg.norm(np.asarray(e.position_mm) - scene.seed_mm)) for e in ready]
            worst, bad = max(worst, errs[0]), bad + (max(errs) > 1.0)
            times.append(ready[0].t_s)
        print(
            f"{name}: first stop-ready error worst {worst:.3f} mm, median time {np.median(times):.1f} s; "
            f"runs with a stop-ready estimate > 1 mm off: {bad} of {runs}; never ready: {never}"
        )


def long_session(seconds: float) -> None:
    """One S1 session of `seconds` (the batch bounded to LiveConfig.max_pairs): mean cost per update."""
    scene = scenario("S1", 2)
    scene = dataclasses.replace(scene, motion=dataclasses.replace(scene.motion, duration_s=seconds))
    poses, dists = acquisition(scene)
    t0 = time.perf_counter()
    est, _, _ = timed_replay(poses, dists, LiveConfig(tip_mm=scene.tip_in_marker_mm))
    dt = time.perf_counter() - t0
    err = float(np.linalg.norm(np.asarray(est[-1].position_mm) - scene.seed_mm))
    print(
        f"{seconds:.0f} s S1 session: {len(est)} updates, {1e3 * dt / len(est):.2f} ms per update on average "
        f"(re-anchors included), final error {err:.4f} mm, {est[-1].n_used} pairs in the batch"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--moving-runs", type=int, default=10)
    ap.add_argument("--plot", default=None, help="write the error/r95-against-time picture here (PNG)")
    ap.add_argument(
        "--stop-ready",
        default=None,
        metavar="S1,S5,...",
        help="only the first-stop-ready sweep over these scenarios (--runs seeds each)",
    )
    ap.add_argument("--long", type=float, default=None, metavar="SECONDS", help="only one long S1 session")
    args = ap.parse_args(argv)
    if args.stop_ready or args.long:
        if args.stop_ready:
            first_stop_ready(args.stop_ready.split(","), args.runs)
        if args.long:
            long_session(args.long)
        return 0
    results, curves = [], {}
    for name in ("S1", "S2"):
        r, c = run_scenario(name, args.runs)
        results.append(r)
        curves[name] = c
    print(
        "| scenario | "
        + " | ".join(f"{c:.0f} s: err / r95 / cov" for c in CHECKPOINTS)
        + " | stop-ready: runs, median t, err mean/max | final RMS/CRLB | update p50/p99 (ms) | re-anchor p50/p99 (ms) |"
    )
    print("|---|" + "---|" * len(CHECKPOINTS) + "---|---|---|---|")
    for r in results:
        cps = r["checkpoints"]  # type: ignore[index]
        cells = " | ".join(f"{cps[c][0]:.3f} / {cps[c][1]:.3f} / {cps[c][2]:.2f}" for c in CHECKPOINTS)  # type: ignore[index]
        print(
            f"| {r['scenario']} | {cells} | {r['stop_ready_runs']}/{r['runs']}, {r['stop_time_median_s']:.1f} s, "
            f"{r['stop_err_mean']:.3f}/{r['stop_err_max']:.3f} | {r['final_rms_over_crlb']:.2f} | "
            f"{r['update_ms'][0]:.3f} / {r['update_ms'][1]:.3f} | {r['anchor_ms'][0]:.2f} / {r['anchor_ms'][1]:.2f} |"  # type: ignore[index]
        )
    print()
    print(
        f"warm re-anchor at 1000 pairs: {reanchor_cost(1000):.2f} ms; at 5000 pairs: {reanchor_cost(5000):.2f} ms (median)"
    )
    first, good, drift = moving(args.moving_runs)
    print(
        f"moving seed (tracking, {args.moving_runs} runs): mean error during the 0.5 mm/s drift {drift:.3f} mm; "
        f"after the 5 mm step, first within 1 mm after {first:.1f} s, within 1 mm for good (to 75 s) after {good:.1f} s (medians)"
    )
    if args.plot:
        plot(curves, args.plot)
        print(f"\nplot: {args.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
