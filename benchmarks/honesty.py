"""Adversarial honesty benchmark: does the published 95 % ellipsoid hold the seed on data seedloc was not tuned to?

    .venv/bin/python -m benchmarks.honesty --runs 50 --families all --jobs 2 --out results.json
    .venv/bin/python -m benchmarks.honesty --runs 3 --families camera --live-seconds 0      # a smoke run
    .venv/bin/python -m benchmarks.honesty --tabulate results.json    # the tables again, from a run's JSON
    .venv/bin/python -m benchmarks.honesty --compare before.json after.json   # two estimators, run by run

The acquisitions come from testkit/acquisition.py, a trajectory and noise model written from the physics of a
hand-held distance probe over a tracked marker and independent of `drivers/scene.py`: a seed 1–1.5 m from the
tracker, a probe sweeping over it from above at 20–60 mm/s (ranges 5–50 mm, blank beyond 50 mm), pointed roughly
at it with a 10–25° tilt, poses at the family's rate, distances at 45 Hz stamped with the family's offset τ (a
distance stamped t goes with the pose at t − τ). Each family fixes the TRUE noise and what the user CONFIGURES
(the spec handed to the solver); the two differ on purpose in most families.

Each run is written as interchange CSVs (design §5.2), read back through the real reader, then
- batch: `solve.localize` with τ solved (the `seedloc solve` default): coverage of the 95 % ellipsoid
  (Mahalanobis² of the truth under the reported covariance ≤ χ²₃(0.95)), 3-D error, |τ error|, solve time;
- live: the live filter replayed over the first `--live-seconds`, with the configured spec and τ; coverage is
  the fraction of published estimates after 10 s whose ellipsoid holds the truth;
- a plain robust range solver (Cauchy loss, τ profile, per-pose outlier gate) on the same files;
- the bound: the Gaussian CRLB of the seed under the generator's TRUE correlated error structure (shared and
  interpolated pose errors, distance drift), τ known and outliers removed.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import multiprocessing
import os
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from seedloc.estimator import solve
from seedloc.estimator.live import LiveConfig
from seedloc.estimator.sync import DistanceTrack, PoseTrack
from seedloc.service import interchange
from seedloc.service.livetrace import replay_live
from testkit.acquisition import (
    FAMILIES,
    FloatArray,
    Run,
    generate,
    interpolation_floor,
    realised_noise,
    write_csvs,
)
from testkit.baselines import correlated_bound, plain_solve

CHI2_3_95 = 7.814727903251178  # 95 % quantile of χ² with 3 degrees of freedom
LIVE_SETTLE_S = 10.0  # live coverage counts estimates published after this much of the acquisition


# --------------------------------------------------------------------------------------------------------------
# Evaluation


def _mahalanobis2(err: FloatArray, cov: FloatArray) -> float:
    try:
        return float(err @ np.linalg.solve(cov, err))
    except np.linalg.LinAlgError:
        return float("inf")


def evaluate(run: Run, live: bool = True, live_seconds: float = 30.0) -> dict[str, Any]:
    """Write the run's CSVs, read them back, and measure batch, live, plain solver and bound."""
    out: dict[str, Any] = {"family": run.family, "tau_true_s": run.tau_s, "noise": realised_noise(run)}
    with tempfile.TemporaryDirectory(prefix="honesty-") as tmp:
        pose_csv, dist_csv = write_csvs(run, Path(tmp))
        try:
            poses = interchange.read_poses(pose_csv)
            dists = interchange.read_distances(dist_csv)
        except Exception as exc:  # noqa: BLE001 — the reader refusing a file is a failed run, with its message
            out["error"] = f"read: {type(exc).__name__}: {exc}"
            return out
    bound = correlated_bound(run)
    bound_cov = bound.pop("bound_cov_mm2")
    sandwich_cov = bound.pop("sandwich_cov_mm2")
    out.update(bound)
    out["interp_floor_mm"] = interpolation_floor(run)
    opts = solve.SolveOptions(spec=run.configured, time_offset_s=None, tip_cov_mm2=_tip_cov(run))
    try:
        t0 = time.perf_counter()
        sol = solve.localize(poses, dists, run.tip_in_use_mm, opts)
        out["solve_s"] = time.perf_counter() - t0
        e = sol.seed_mm - run.seed_mm
        out["err_mm"] = float(np.linalg.norm(e))
        out["m2"] = _mahalanobis2(e, sol.covariance_mm2)
        out["covered"] = out["m2"] <= CHI2_3_95
        out["r95_mm"] = float(sol.r95_mm)
        out["tau_err_ms"] = (sol.time_offset_s - run.tau_s) * 1e3
        out["tau_sd_ms"] = None if sol.time_offset_sd_s is None else sol.time_offset_sd_s * 1e3
        out["robust_scale"] = float(sol.robust_scale)
    except Exception as exc:  # noqa: BLE001 — a solver failure is a failed run, with its message
        out["error"] = f"batch: {type(exc).__name__}: {exc}"
    try:
        t0 = time.perf_counter()
        pl = plain_solve(poses, dists, run.tip_in_use_mm)
        out["plain_s"] = time.perf_counter() - t0
        out["plain_err_mm"] = float(np.linalg.norm(pl["seed_mm"] - run.seed_mm))
        out["plain_tau_err_ms"] = (pl["tau_s"] - run.tau_s) * 1e3
        out["plain_gated_poses"] = pl["n_gated_poses"]
        # Generator check: an efficient estimator's error lies inside the bound's 95 % ellipsoid ~95 % of runs.
        out["plain_m2_bound"] = _mahalanobis2(pl["seed_mm"] - run.seed_mm, bound_cov)
        out["plain_m2_sandwich"] = _mahalanobis2(pl["seed_mm"] - run.seed_mm, sandwich_cov)
        out["plain_m2_own"] = _mahalanobis2(pl["seed_mm"] - run.seed_mm, pl["cov_mm2"])
    except Exception as exc:  # noqa: BLE001 — recorded, the other measurements still count
        out["plain_error"] = f"{type(exc).__name__}: {exc}"
    if live and live_seconds > 0:
        try:
            out.update(_evaluate_live(run, poses, dists, live_seconds))
        except Exception as exc:  # noqa: BLE001 — recorded, the batch measurements still count
            out["live_error"] = f"{type(exc).__name__}: {exc}"
    return out


def _tip_cov(run: Run) -> tuple[tuple[float, float, float], ...] | None:
    """The tip covariance the user configures with the tip it has (None: the tip is exact)."""
    return None if run.tip_cov_mm2 is None else solve.tip_cov_rows(run.tip_cov_mm2)


def first_seconds(
    poses: PoseTrack, dists: DistanceTrack, seconds: float
) -> tuple[PoseTrack, DistanceTrack, float]:
    """Both streams up to `seconds` after the earlier of their first stamps, and that stamp."""
    t_start = float(min(poses.t_s[0], dists.t_s[0]))
    pm = poses.t_s <= t_start + seconds
    dm = dists.t_s <= t_start + seconds
    p = PoseTrack(poses.t_s[pm], poses.q_wxyz[pm], poses.p_mm[pm], poses.valid[pm])
    return p, DistanceTrack(dists.t_s[dm], dists.d_mm[dm]), t_start


def live_config(run: Run, tip_cov_mm2: tuple[tuple[float, float, float], ...] | None) -> LiveConfig:
    """The live filter as the user configures it for the run: the tip in use, the configured noise and τ."""
    t = run.tip_in_use_mm
    return LiveConfig(
        tip_mm=(float(t[0]), float(t[1]), float(t[2])),
        spec=run.configured,
        time_offset_s=run.configured_tau_s,
        tip_cov_mm2=tip_cov_mm2,
    )


def _evaluate_live(run: Run, poses: PoseTrack, dists: DistanceTrack, seconds: float) -> dict[str, Any]:
    p, d, t_start = first_seconds(poses, dists, seconds)
    cfg = live_config(run, _tip_cov(run))
    t0 = time.perf_counter()
    ests = replay_live(p, d, cfg)
    dt = time.perf_counter() - t0
    late = [e for e in ests if e.t_s >= t_start + LIVE_SETTLE_S]
    inside = []
    for e in late:
        err = np.asarray(e.position_mm) - run.seed_mm
        inside.append(_mahalanobis2(err, np.asarray(e.covariance_mm2)) <= CHI2_3_95)
    final_err = float(np.linalg.norm(np.asarray(ests[-1].position_mm) - run.seed_mm)) if ests else None
    return {
        "live_n": len(late),
        "live_inside": int(np.sum(inside)),
        "live_coverage": float(np.mean(inside)) if inside else None,
        "live_final_err_mm": final_err,
        "live_s": dt,
    }


# --------------------------------------------------------------------------------------------------------------
# Driver


def _run_seed(family: str, index: int) -> int:
    return (sum(ord(c) * 131**i for i, c in enumerate(family)) * 1_000_003 + index) % (2**63)


def _task(args: tuple[str, int, float, float]) -> dict[str, Any]:
    family, index, duration, live_seconds = args
    rng = np.random.default_rng(_run_seed(family, index))
    t0 = time.perf_counter()
    run = generate(family, rng, duration)
    res = evaluate(run, live=live_seconds > 0, live_seconds=live_seconds)
    res["index"] = index
    res["wall_s"] = time.perf_counter() - t0
    return res


def _finite(xs: list[Any]) -> list[float]:
    return [float(x) for x in xs if x is not None and np.isfinite(x)]


def _frac_inside(m2: list[Any]) -> float:
    xs = [x for x in m2 if x is not None]
    return float(np.mean([x <= CHI2_3_95 for x in xs])) if xs else float("nan")


def summarise(results: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for fam in dict.fromkeys(r["family"] for r in results):
        rs = [r for r in results if r["family"] == fam]
        ok = [r for r in rs if "err_mm" in r]
        errs = _finite([r["err_mm"] for r in ok])
        plain = _finite([r.get("plain_err_mm") for r in rs])
        bounds = _finite([r.get("bound_mm") for r in rs if "err_mm" in r])
        tau = _finite([abs(r["tau_err_ms"]) for r in ok])
        live_n = sum(r.get("live_n", 0) for r in rs)
        live_in = sum(r.get("live_inside", 0) for r in rs)
        live_runs = _finite([r.get("live_coverage") for r in rs])
        # Paired by run: seedloc's squared error less the plain solver's, and its standard error. The two RMS
        # differ by less than the runs' scatter when this is within a few se of 0.
        both = [r for r in ok if r.get("plain_err_mm") is not None]
        d2 = np.array([r["err_mm"] ** 2 - r["plain_err_mm"] ** 2 for r in both])
        rms = float(np.sqrt(np.mean(np.square(errs)))) if errs else float("nan")
        bound = float(np.sqrt(np.mean(np.square(bounds)))) if bounds else float("nan")
        out[fam] = {
            "runs": len(rs),
            "failed": len(rs) - len(ok),
            "errors": sorted({r["error"] for r in rs if "error" in r}),
            "batch_coverage": float(np.mean([r["covered"] for r in ok])) if ok else float("nan"),
            "live_coverage": live_in / live_n if live_n else float("nan"),
            "live_coverage_run_median": float(np.median(live_runs)) if live_runs else float("nan"),
            "rms_mm": rms,
            "plain_rms_mm": float(np.sqrt(np.mean(np.square(plain)))) if plain else float("nan"),
            "bound_mm": bound,
            "rms_over_bound": rms / bound if bounds else float("nan"),
            "paired_d2_mm2": float(np.mean(d2)) if len(d2) else float("nan"),
            "paired_d2_se_mm2": float(np.std(d2, ddof=1) / np.sqrt(len(d2))) if len(d2) > 1 else float("nan"),
            "tau_err_ms_median": float(np.median(tau)) if tau else float("nan"),
            "tau_err_ms_max": float(np.max(tau)) if tau else float("nan"),
            "solve_s_median": float(np.median([r["solve_s"] for r in ok])) if ok else float("nan"),
            "m2_median": float(np.median([r["m2"] for r in ok])) if ok else float("nan"),
            # generator checks: the plain solver's error against the bound's ellipsoid, and against its own
            "plain_coverage_bound": _frac_inside([r.get("plain_m2_bound") for r in rs]),
            "plain_coverage_own": _frac_inside([r.get("plain_m2_own") for r in rs]),
            "plain_coverage_sandwich": _frac_inside([r.get("plain_m2_sandwich") for r in rs]),
            "interp_floor_mm_rms": float(
                np.sqrt(np.mean(np.square(_finite([r.get("interp_floor_mm") for r in rs]))))
            ),
        }
    return out


def machine() -> dict[str, Any]:
    src = Path(solve.__file__)
    return {
        # which estimator was measured: its source and a digest of solve.py
        "estimator": f"{src.parent} (solve.py sha256 {hashlib.sha256(src.read_bytes()).hexdigest()[:12]})",
        "platform": platform.platform(),
        "python": platform.python_version(),
        "nproc": os.cpu_count(),
        "loadavg": [round(x, 2) for x in os.getloadavg()],
    }


def _fmt(x: float | None, fmt: str) -> str:
    """A table cell: the number in `fmt`, or a dash where there is none."""
    return "–" if x is None or not np.isfinite(x) else format(x, fmt)


def table(summary: dict[str, dict[str, Any]]) -> str:
    f = _fmt  # short: the rows below use it a dozen times
    lines = [
        (
            "| family | runs | failed | batch cov | live cov | RMS mm | plain RMS mm | err² − plain's, paired mm² "
            "| bound mm | RMS/bound | med \\|τ err\\| ms | max \\|τ err\\| ms | med solve s |"
        ),
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for fam, s in summary.items():
        lines.append(
            f"| {fam} | {s['runs']} | {s['failed']} | {f(s['batch_coverage'], '.2f')} | "
            f"{f(s['live_coverage'], '.2f')} | {f(s['rms_mm'], '.4f')} | {f(s['plain_rms_mm'], '.4f')} | "
            f"{f(s['paired_d2_mm2'], '+.1e')} ± {f(s['paired_d2_se_mm2'], '.1e')} | "
            f"{f(s['bound_mm'], '.3f')} | {f(s['rms_over_bound'], '.2f')} | {f(s['tau_err_ms_median'], '.1f')} | "
            f"{f(s['tau_err_ms_max'], '.1f')} | {f(s['solve_s_median'], '.2f')} |"
        )
    return "\n".join(lines)


def generator_table(results: list[dict[str, Any]], summary: dict[str, dict[str, Any]]) -> str:
    """Realised noise and geometry per family (medians over runs), and the plain solver's coverage."""
    lines = [
        (
            "| family | pose σ axes mm | rot σ ° | dist σ (MAD σ) mm | drift max mm | range min/med/max mm "
            "| blank % | speed p5–p95 mm/s | tilt p5–p95 ° | outliers % | dropped % | plain cov: bound "
            "| true-C sandwich | own | interp. floor mm |"
        ),
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for fam, s in summary.items():
        ns = [r["noise"] for r in results if r["family"] == fam]

        def med(k: str, ns: list[dict[str, Any]] = ns) -> Any:
            return np.median([n[k] for n in ns], axis=0)

        ax = med("pose_sd_axes_mm")
        lines.append(
            f"| {fam} | {ax[0]:.3f}/{ax[1]:.3f}/{ax[2]:.3f} | {med('rot_sd_deg'):.3f} | "
            f"{med('dist_sd_mm'):.3f} ({med('dist_mad_sigma_mm'):.3f}) | {med('drift_max_mm'):.2f} | "
            f"{med('range_min_mm'):.1f}/{med('range_p50_mm'):.1f}/{med('range_max_mm'):.1f} | "
            f"{100 * med('frac_blank'):.1f} | {med('speed_p5_mm_s'):.0f}–{med('speed_p95_mm_s'):.0f} | "
            f"{med('tilt_p5_deg'):.0f}–{med('tilt_p95_deg'):.0f} | {100 * med('frac_outlier'):.1f} | "
            f"{100 * med('frac_dropped'):.1f} | {s['plain_coverage_bound']:.2f} | "
            f"{s['plain_coverage_sandwich']:.2f} | {s['plain_coverage_own']:.2f} | {s['interp_floor_mm_rms']:.3f} |"
        )
    return "\n".join(lines)


def _arguments(argv: list[str] | None) -> tuple[argparse.Namespace, list[str]]:
    """The parsed command line and the families it names (the parser's error on a bad one)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument(
        "--families", default="all", help="comma-separated names or 'all': " + ", ".join(FAMILIES)
    )
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--duration", type=float, default=60.0, help="seconds per acquisition")
    ap.add_argument("--live-seconds", type=float, default=30.0, help="live replay span; 0 skips live")
    ap.add_argument("--out", type=Path, default=None, help="write per-run results and the summary as JSON")
    ap.add_argument(
        "--tabulate",
        type=Path,
        default=None,
        metavar="JSON",
        help="run nothing: print the tables of an --out file again (its runs summarised as now)",
    )
    ap.add_argument(
        "--compare",
        type=Path,
        nargs=2,
        default=None,
        metavar=("BEFORE", "AFTER"),
        help="run nothing: two --out files of the same seeds (two estimators), paired run by run",
    )
    a = ap.parse_args(argv)
    names = list(FAMILIES) if a.families == "all" else [n.strip() for n in a.families.split(",") if n.strip()]
    unknown = [n for n in names if n not in FAMILIES]
    if unknown:
        ap.error(
            f"unknown famil{'y' if len(unknown) == 1 else 'ies'} {', '.join(unknown)}; known: {', '.join(FAMILIES)}"
        )
    if a.runs < 1 or a.jobs < 1 or a.duration < 15 or a.live_seconds < 0:
        ap.error("--runs and --jobs must be >= 1, --duration >= 15 s, --live-seconds >= 0")
    return a, names


def _run_all(tasks: list[tuple[str, int, float, float]], jobs: int) -> list[dict[str, Any]]:
    """Every task on `jobs` processes, in the order of tasks whatever order they finish in."""
    t0 = time.perf_counter()
    results: list[dict[str, Any]] = []
    with multiprocessing.get_context("fork").Pool(jobs) as pool:
        # Progress on stderr: a full run takes about half an hour on two cores.
        for r in pool.imap_unordered(_task, tasks, chunksize=1):
            results.append(r)
            done = len(results)
            left = (time.perf_counter() - t0) / done * (len(tasks) - done)
            print(
                f"\r{done}/{len(tasks)} runs, about {left / 60:.0f} min left ",
                end="",
                file=sys.stderr,
                flush=True,
            )
    print(file=sys.stderr)
    order = {(n, i): k for k, (n, i, *_rest) in enumerate(tasks)}
    results.sort(key=lambda r: order[(r["family"], r["index"])])
    return results


def _load(path: Path) -> dict[str, Any] | None:
    """A saved run (--out), or None after saying on stderr why the file is none."""
    try:
        doc = json.loads(path.read_text())
        if not isinstance(doc, dict):
            raise TypeError("not a JSON object")
        for key in ("runs", "machine", "args"):  # what every saved run has
            if key not in doc:
                raise KeyError(key)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        print(
            f"{path}: not a results file of benchmarks.honesty --out ({type(exc).__name__}: {exc})",
            file=sys.stderr,
        )
        return None
    return doc


def tabulate(path: Path) -> int:
    """The tables of a saved run (--out), with its machine and command; 1 if the file is no such run."""
    doc = _load(path)
    if doc is None:
        return 1
    results, m, args = doc["runs"], doc["machine"], doc["args"]
    print(
        f"from {path}: machine {m['platform']}, nproc {m['nproc']}, load average at the start {m['loadavg']}"
    )
    print(f"estimator: {m['estimator']}; --runs {args['runs']} --families {args['families']}")
    print(f"wall time {doc['wall_s']:.0f} s\n")
    summary = summarise(results)
    print(table(summary) + "\n")
    print(generator_table(results, summary))
    return 0


def compare(before: dict[str, Any], after: dict[str, Any]) -> list[dict[str, Any]]:
    """Two saved runs of the same seeds (two estimators), paired run by run, per family they share: RMS of
    each, the squared error after less before with its standard error (negative: after is the more accurate),
    batch coverage of each and the runs that went inside or outside, live coverage of each, and the median
    robust scale of the final fits (what the loss's constant is counted in). Two tables'
    RMS differ by chance far more than the same runs' paired errors do."""
    runs_b = {(r["family"], r["index"]): r for r in before["runs"] if "err_mm" in r}
    runs_a = {(r["family"], r["index"]): r for r in after["runs"] if "err_mm" in r}

    def live(rs: list[dict[str, Any]]) -> float:  # pooled over the paired runs' updates, as summarise does
        n = sum(r.get("live_n", 0) for r in rs)
        return sum(r.get("live_inside", 0) for r in rs) / n if n else float("nan")

    out = []
    for fam in dict.fromkeys(f for f, _ in runs_a):
        keys = sorted(k for k in runs_a if k[0] == fam and k in runs_b)
        if not keys:
            continue
        b = [runs_b[k] for k in keys]
        a = [runs_a[k] for k in keys]
        d2 = np.array([y["err_mm"] ** 2 - x["err_mm"] ** 2 for x, y in zip(b, a, strict=True)])
        moved = [(bool(x["covered"]), bool(y["covered"])) for x, y in zip(b, a, strict=True)]
        out.append(
            {
                "family": fam,
                "paired": len(keys),
                "rms_before_mm": float(np.sqrt(np.mean([x["err_mm"] ** 2 for x in b]))),
                "rms_after_mm": float(np.sqrt(np.mean([y["err_mm"] ** 2 for y in a]))),
                "d2_mm2": float(np.mean(d2)),
                "d2_se_mm2": float(np.std(d2, ddof=1) / np.sqrt(len(d2))) if len(d2) > 1 else float("nan"),
                "coverage_before": float(np.mean([x for x, _ in moved])),
                "coverage_after": float(np.mean([y for _, y in moved])),
                "went_inside": sum(1 for x, y in moved if y and not x),
                "went_outside": sum(1 for x, y in moved if x and not y),
                "live_before": live(b),
                "live_after": live(a),
                # the final fit's robust scale (its residuals' MAD in learned sd), median over the runs
                "scale_before": float(np.median([x.get("robust_scale", np.nan) for x in b])),
                "scale_after": float(np.median([y.get("robust_scale", np.nan) for y in a])),
            }
        )
    return out


def compare_table(rows: list[dict[str, Any]]) -> str:
    f = _fmt  # short: the rows below use it a dozen times
    lines = [
        (
            "| family | runs paired | RMS mm before → after | err² after − before, paired mm² "
            "| batch cov before → after | went inside / outside | live cov before → after "
            "| robust scale before → after |"
        ),
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['family']} | {r['paired']} | {f(r['rms_before_mm'], '.4f')} → {f(r['rms_after_mm'], '.4f')} | "
            f"{f(r['d2_mm2'], '+.1e')} ± {f(r['d2_se_mm2'], '.1e')} | {f(r['coverage_before'], '.2f')} → "
            f"{f(r['coverage_after'], '.2f')} | {r['went_inside']} / {r['went_outside']} | "
            f"{f(r['live_before'], '.2f')} → {f(r['live_after'], '.2f')} | "
            f"{f(r['scale_before'], '.2f')} → {f(r['scale_after'], '.2f')} |"
        )
    return "\n".join(lines)


def _compare_files(before_path: Path, after_path: Path) -> int:
    before, after = _load(before_path), _load(after_path)
    if before is None or after is None:
        return 1
    for name, path, doc in (("before", before_path, before), ("after", after_path, after)):
        print(f"{name}: {path}: estimator {doc['machine']['estimator']}, --runs {doc['args']['runs']}")
    rows = compare(before, after)
    if not rows:
        print("the two files share no run (family and index) to pair", file=sys.stderr)
        return 1
    print("\n" + compare_table(rows))
    return 0


def main(argv: list[str] | None = None) -> int:
    a, names = _arguments(argv)
    if a.tabulate is not None:
        return tabulate(a.tabulate)
    if a.compare is not None:
        return _compare_files(*a.compare)
    m = machine()
    print(f"machine: {m['platform']}, Python {m['python']}, nproc {m['nproc']}, load average {m['loadavg']}")
    print(f"estimator: {m['estimator']}")
    print(
        f"command: python -m benchmarks.honesty --runs {a.runs} --families {a.families} --jobs {a.jobs} "
        f"--duration {a.duration:g} --live-seconds {a.live_seconds:g}\n"
    )
    tasks = [(n, i, a.duration, a.live_seconds) for n in names for i in range(a.runs)]
    t0 = time.perf_counter()
    results = _run_all(tasks, a.jobs)
    wall = time.perf_counter() - t0
    summary = summarise(results)
    print(table(summary))
    print(
        "\nGenerator check (medians over runs). plain cov: the fraction of runs whose plain-solver error lies "
        "inside the 95 % ellipsoid of the bound, of the unweighted fit's covariance under the true error model "
        "(sandwich), and of the plain solver's own white covariance. interp. floor: RMS seed error of a least-squares "
        "fit to the noise-free data (pairing by interpolation on this motion; not in the bound).\n"
    )
    print(generator_table(results, summary))
    print(f"\nwall time {wall:.0f} s")
    for fam, s in summary.items():
        for err in s["errors"]:
            print(f"{fam}: failed run: {err}")
    if a.out is not None:
        save(a.out, m, vars(a) | {"out": str(a.out), "tabulate": None}, wall, results, summary)
    return 0


def save(
    path: Path,
    m: dict[str, Any],
    args: dict[str, Any],
    wall_s: float,
    results: list[dict[str, Any]],
    summary: dict[str, dict[str, Any]],
) -> None:
    """The --out file: the machine, the command's arguments, the wall time, the summary and every run."""
    doc = {"machine": m, "args": args, "wall_s": wall_s, "summary": summary, "runs": results}
    path.write_text(json.dumps(doc, indent=1, default=_json_default))


def _json_default(o: object) -> object:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if dataclasses.is_dataclass(o):
        return dataclasses.asdict(o)  # type: ignore[arg-type]
    raise TypeError(type(o).__name__)


if __name__ == "__main__":
    sys.exit(main())
