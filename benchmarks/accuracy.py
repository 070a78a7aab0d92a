"""Accuracy benchmark of the batch solvers against the truth and the Cramér–Rao bound (issue 2, §5).

    .venv/bin/python -m benchmarks.accuracy --runs 30          # the table in docs/benchmarks.md
    .venv/bin/python -m benchmarks.accuracy --runs 2 --duration 30 --scenarios S1   # a smoke run

Each run simulates the scenario with its own RNG seed, solves it with seedloc and with the paper's baseline,
and compares with the truth. Columns: mean and p95 3-D error (mm); RMS error / RMS CRLB (the bound computed
at the truth for the same pairs); coverage = fraction of runs whose truth lies inside the reported 95 %
ellipsoid; solve time (median, s).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from seedloc.drivers.scene import Scene, scenario
from seedloc.estimator import quality, solve
from seedloc.estimator.quality import CHI2_3_95
from seedloc.service.offline import acquisition

SPECS = {"S2": quality.CAMERA_SPEC}


def _short(scene: Scene, duration: float | None) -> Scene:
    if duration is None:
        return scene
    return dataclasses.replace(scene, motion=dataclasses.replace(scene.motion, duration_s=duration))


def _crlb_seed(model_opts: solve.SolveOptions, scene: Scene, tau: float) -> float:
    poses, dists = acquisition(scene)
    tip = np.asarray(scene.tip_in_marker_mm)
    m = solve._Model(poses, dists, tau, model_opts, False, False, tip)
    pr = m.pairs
    c = quality.crlb_seed(
        scene.seed_mm, pr.tips(tip), pr.R, tip, model_opts.spec, pr.nearest, noise_gain=pr.noise_gain
    )
    return float(np.trace(c))


def run_localisation(name: str, seed: int, duration: float | None) -> dict[str, Any]:
    scene = _short(scenario(name, seed), duration)
    spec = SPECS.get(name, quality.OPTICAL_SPEC)
    poses, dists = acquisition(scene)
    tip = np.asarray(scene.tip_in_marker_mm)
    true_tau = scene.distance.latency_s - scene.tracker.latency_s
    opts = solve.SolveOptions(spec=spec, time_offset_s=None if name == "S5" else 0.0)
    t0 = time.perf_counter()
    sol = solve.localize(poses, dists, tip, opts)
    dt = time.perf_counter() - t0
    base = solve.baseline_localize(poses, dists, tip)
    e = sol.seed_mm - scene.seed_mm
    return {
        "err": float(np.linalg.norm(e)),
        "nees": float(e @ np.linalg.solve(sol.covariance_mm2, e)),
        "crlb_tr": _crlb_seed(dataclasses.replace(opts, time_offset_s=true_tau), scene, true_tau),
        "base_err": float(np.linalg.norm(base.seed_mm - scene.seed_mm)),
        "time_s": dt,
        "tau_err_ms": (sol.time_offset_s - true_tau) * 1e3,
        "tau_sd_ms": (sol.time_offset_sd_s or 0.0) * 1e3,
    }


def run_tip(name: str, seed: int, duration: float | None) -> dict[str, Any]:
    scene = _short(scenario("S3", seed), duration)
    poses, dists = acquisition(scene)
    tip_true = np.asarray(scene.tip_in_marker_mm)
    t0 = time.perf_counter()
    sol = solve.calibrate_tip(poses, dists, solve.SolveOptions(time_offset_s=None))
    dt = time.perf_counter() - t0
    base = solve.baseline_calibrate_tip(
        poses,
        dists,
        solve.init_seed_tip_linear(
            solve._Model(poses, dists, 0.0, solve.SolveOptions(), True, False, None).pairs
        )[1],
    )
    m = solve._Model(poses, dists, 0.0, solve.SolveOptions(), True, False, None)
    pr = m.pairs
    c6 = quality.crlb_seed_tip(
        scene.seed_mm, pr.tips(tip_true), pr.R, tip_true, quality.OPTICAL_SPEC, pr.nearest
    )
    e = sol.seed_mm - scene.seed_mm
    et = sol.tip_mm - tip_true
    return {
        "err": float(np.linalg.norm(e)),
        "tip_err": float(np.linalg.norm(et)),
        "nees": float(e @ np.linalg.solve(sol.seed_covariance_mm2, e)),
        "crlb_tr": float(np.trace(c6[:3, :3])),
        "crlb_tip_tr": float(np.trace(c6[3:, 3:])),
        "base_err": float(np.linalg.norm(base.seed_mm - scene.seed_mm)),
        "base_tip_err": float(
            np.linalg.norm((base.tip_mm if base.tip_mm is not None else tip_true) - tip_true)
        ),
        "time_s": dt,
        "tau_err_ms": sol.time_offset_s * 1e3,
        "tau_sd_ms": (sol.time_offset_sd_s or 0.0) * 1e3,
    }


def run_s4(name: str, seed: int, duration: float | None) -> dict[str, Any]:
    cal_scene = _short(scenario("S4-calibration", seed), duration)
    loc_scene = _short(scenario("S4", seed), duration)
    cp, cd = acquisition(cal_scene)
    t0 = time.perf_counter()
    cal = solve.calibrate_tip(cp, cd, solve.SolveOptions(time_offset_s=None))
    lp, ld = acquisition(loc_scene)
    sol = solve.localize(lp, ld, cal.tip_mm, solve.SolveOptions(time_offset_s=cal.time_offset_s))
    dt = time.perf_counter() - t0
    tip_true = np.asarray(loc_scene.tip_in_marker_mm)
    naive = solve.localize(lp, ld, tip_true, solve.SolveOptions())
    base = solve.baseline_localize(lp, ld, tip_true)
    e = sol.seed_mm - loc_scene.seed_mm
    return {
        "err": float(np.linalg.norm(e)),
        "nees": float(e @ np.linalg.solve(sol.covariance_mm2, e)),
        "crlb_tr": _crlb_seed(solve.SolveOptions(), loc_scene, 0.0),
        "base_err": float(np.linalg.norm(base.seed_mm - loc_scene.seed_mm)),
        "true_tip_err": float(np.linalg.norm(naive.seed_mm - loc_scene.seed_mm)),
        "time_s": dt,
    }


RUNNERS: dict[str, Callable[[str, int, float | None], dict[str, Any]]] = {
    "S1": run_localisation,
    "S2": run_localisation,
    "S3": run_tip,
    "S4": run_s4,
    "S5": run_localisation,
    "S6": run_localisation,
}


def summarise(name: str, rows: list[dict[str, Any]]) -> dict[str, Any]:
    err = np.array([r["err"] for r in rows])
    base = np.array([r["base_err"] for r in rows])
    crlb_rms = float(np.sqrt(np.mean([r["crlb_tr"] for r in rows])))
    out = {
        "scenario": name,
        "runs": len(rows),
        "mean": float(err.mean()),
        "p95": float(np.percentile(err, 95)),
        "rms_over_crlb": float(np.sqrt(np.mean(err**2)) / crlb_rms),
        "crlb_rms": crlb_rms,
        "coverage": float(np.mean([r["nees"] <= CHI2_3_95 for r in rows])),
        "time_s": float(np.median([r["time_s"] for r in rows])),
        "base_mean": float(base.mean()),
        "base_p95": float(np.percentile(base, 95)),
    }
    if "tip_err" in rows[0]:
        tip = np.array([r["tip_err"] for r in rows])
        out["tip_mean"] = float(tip.mean())
        out["tip_rms_over_crlb"] = float(
            np.sqrt(np.mean(tip**2)) / np.sqrt(np.mean([r["crlb_tip_tr"] for r in rows]))
        )
        out["base_tip_mean"] = float(np.mean([r["base_tip_err"] for r in rows]))
    if "tau_err_ms" in rows[0] and name in ("S3", "S5"):
        te = np.abs([r["tau_err_ms"] for r in rows])
        out["tau_mean_ms"] = float(te.mean())
        out["tau_p95_ms"] = float(np.percentile(te, 95))
        out["tau_rms_over_sd"] = float(
            np.sqrt(np.mean(te**2)) / np.sqrt(np.mean([r["tau_sd_ms"] ** 2 for r in rows]))
        )
    if "true_tip_err" in rows[0]:
        out["true_tip_mean"] = float(np.mean([r["true_tip_err"] for r in rows]))
    return out


def table(results: list[dict[str, Any]]) -> str:
    lines = [
        "| scenario | runs | seedloc mean / p95 (mm) | RMS / CRLB | CRLB RMS (mm) | 95 % coverage | solve (s) | baseline mean / p95 (mm) | notes |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        notes = []
        if "tip_mean" in r:
            notes.append(
                f"tip {r['tip_mean']:.3f} mm, RMS/CRLB {r['tip_rms_over_crlb']:.2f}; baseline tip {r['base_tip_mean']:.3f}"
            )
        if "tau_mean_ms" in r:
            notes.append(
                f"|τ err| {r['tau_mean_ms']:.2f} / {r['tau_p95_ms']:.2f} ms, RMS/σ̂ {r['tau_rms_over_sd']:.2f}"
            )
        if "true_tip_mean" in r:
            notes.append(f"with the true tip instead: {r['true_tip_mean']:.3f} mm")
        lines.append(
            f"| {r['scenario']} | {r['runs']} | {r['mean']:.3f} / {r['p95']:.3f} | {r['rms_over_crlb']:.2f} | "
            f"{r['crlb_rms']:.3f} | {r['coverage']:.2f} | {r['time_s']:.2f} | {r['base_mean']:.3f} / {r['base_p95']:.3f} | "
            f"{'; '.join(notes)} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=30)
    ap.add_argument("--scenarios", default="S1,S2,S3,S4,S5,S6")
    ap.add_argument(
        "--duration", type=float, default=None, help="shorten every acquisition to this many seconds"
    )
    args = ap.parse_args(argv)
    results = []
    for name in args.scenarios.split(","):
        rows = []
        for seed in range(args.runs):
            rows.append(RUNNERS[name](name, seed, args.duration))
            print(f"\r{name}: run {seed + 1}/{args.runs}", end="", file=sys.stderr, flush=True)
        print(file=sys.stderr)
        results.append(summarise(name, rows))
    print(table(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
