"""Offline verbs: `solve`, `calibrate-tip`, `simulate` (design §5.2–5.3)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from seedloc.drivers.scene import SCENARIO_HELP, SCENARIOS, Scene, scenario
from seedloc.estimator import quality, solve
from seedloc.estimator.sync import DistanceTrack, PoseTrack
from seedloc.service import interchange
from seedloc.service.errors import UserError

TRACKER_SPECS = {"optical": quality.OPTICAL_SPEC, "camera": quality.CAMERA_SPEC}


def acquisition(scene: Scene) -> tuple[PoseTrack, DistanceTrack]:
    """The whole emulated acquisition as the interchange files would hold it."""
    t, q, p, valid = scene.poses(np.arange(scene.n_poses()))
    td, d = scene.distances(np.arange(scene.n_distances()))
    return PoseTrack.from_arrays(t, q, p, valid), DistanceTrack(td, d)


def truth_of(name: str, scene: Scene) -> dict[str, Any]:
    return {
        "scenario": name,
        "description": SCENARIO_HELP.get(name, ""),
        "rng_seed": scene.rng_seed,
        "seed_mm": scene.seed_mm.tolist(),
        "tip_mm": list(scene.tip_in_marker_mm),
        "time_offset_s": scene.distance.latency_s - scene.tracker.latency_s,
        "distance_bias_mm": scene.distance.bias_mm,
        "distance_scale": scene.distance.scale,
    }


def _parse_vec3(text: str, what: str) -> np.ndarray:
    try:
        v = np.array([float(x) for x in text.split(",")])
    except ValueError:
        raise UserError(f"{what} must be three numbers separated by commas, got {text!r}") from None
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise UserError(f"{what} must be three finite numbers separated by commas, got {text!r}")
    return v


def _time_offset(text: str) -> float | None:
    if text == "auto":
        return None
    try:
        v = float(text)
    except ValueError:
        raise UserError(f"--time-offset must be 'auto' or seconds, got {text!r}") from None
    if not np.isfinite(v) or abs(v) > 1.0:
        raise UserError(f"--time-offset must be within ±1 s, got {text!r}")
    return v


def _spec(args: argparse.Namespace) -> quality.NoiseSpec:
    base = TRACKER_SPECS[args.tracker]
    try:
        return quality.NoiseSpec(
            sigma_d_mm=args.sigma_d if args.sigma_d is not None else base.sigma_d_mm,
            sigma_p_mm=base.sigma_p_mm,
            sigma_r_deg=base.sigma_r_deg,
        )
    except ValueError as exc:
        raise UserError(str(exc)) from None


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--poses", required=True, type=Path, help="poses.csv: t_s,qw,qx,qy,qz,x_mm,y_mm,z_mm[,valid]"
    )
    p.add_argument(
        "--distances", required=True, type=Path, help="distances.csv: t_s,d_mm (empty d_mm: no reading)"
    )
    p.add_argument(
        "--time-offset",
        default="auto",
        help="τ in seconds (a distance stamped t goes with the pose at t − τ), or 'auto' to solve it within "
        "±0.2 s of its prior (the tip file's τ, else 0; sd 0.1 s), marginalised into the covariance; the output's "
        "time_offset_identified says whether the motion told τ (default auto)",
    )
    p.add_argument(
        "--tracker",
        choices=sorted(TRACKER_SPECS),
        default="optical",
        help="prior of the pose noise: optical (NDI, 0.1 mm / 0.05°) or camera (marker, 0.8/0.8/2.5 mm / 1°). The "
        "noise in use is learned from the residuals (reported as `noise`); this only starts it (default optical)",
    )
    p.add_argument(
        "--sigma-d", type=float, default=None, help="prior of the distance noise σ in mm (default 0.5)"
    )
    p.add_argument(
        "--no-robust",
        action="store_true",
        help="plain least squares instead of the Cauchy loss (whose constant the residuals' tails choose, "
        "reported as cauchy_c)",
    )


def add_parsers(sub: Any) -> None:
    s = sub.add_parser(
        "solve",
        help="locate the seed from interchange CSV files (tip known)",
        description="Solve the seed position (tracker frame, mm) from poses.csv and distances.csv with a known tip, "
        "and print one JSON object: seed_mm, covariance_mm2, r95_mm, time_offset_s, residual_rms_mm, n_used, "
        "n_rejected, n_gated_poses (poses left out as gross pose errors), ...",
    )
    _add_common(s)
    tip = s.add_mutually_exclusive_group(required=True)
    tip.add_argument("--tip", type=Path, help="tip JSON written by `seedloc calibrate-tip`")
    tip.add_argument("--tip-mm", help="tip in the marker frame as x,y,z (mm)")
    s.add_argument(
        "--range-offset-sd",
        type=float,
        default=0.0,
        metavar="MM",
        help="a budget (sd, mm) for an offset of the distance readings that stays nearly constant over the "
        "acquisition: the probe's bias left after its calibration, a slow drift, as measured on the bench. "
        "With the tip fixed the data cannot show such an offset (the fit takes it as a seed shift); this "
        "carries it as the tip's uncertainty along its axis, so the covariance counts it; default 0 (none)",
    )
    s.add_argument(
        "--baseline", action="store_true", help="also report the published baseline solver's answer"
    )
    s.add_argument("--live", action="store_true", help="also run the live filter over the acquisition")
    s.add_argument(
        "--trace", type=Path, help="with --live: write the live estimate after every update to this CSV"
    )
    s.set_defaults(func=cmd_solve)

    c = sub.add_parser(
        "calibrate-tip",
        help="calibrate the probe tip (and τ) from a Protocol 2 acquisition",
        description="Solve seed, tip (marker frame) and time offset together from a Protocol 2 acquisition "
        "(circle above the seed, then flipped below, tilting the probe 15–20°). Prints JSON; --out writes the "
        "same JSON to a file that `seedloc solve --tip` accepts.",
    )
    _add_common(c)
    c.add_argument("--out", type=Path, help="also write the result to this JSON file")
    c.set_defaults(func=cmd_calibrate_tip)

    m = sub.add_parser(
        "simulate",
        help="write an emulated acquisition (interchange CSVs + truth.json) for a scenario",
        description="Scenarios:\n" + "\n".join(f"  {k:15s} {v}" for k, v in SCENARIO_HELP.items()),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    m.add_argument(
        "scenario", choices=list(SCENARIOS), metavar="SCENARIO", help="one of " + ", ".join(SCENARIOS)
    )
    m.add_argument("outdir", type=Path, help="folder for poses.csv, distances.csv, truth.json")
    m.add_argument("--seed", type=int, default=0, help="RNG seed (default 0)")
    m.set_defaults(func=cmd_simulate)


def _options(
    args: argparse.Namespace,
    tau: float | None,
    tau_prior_s: float = 0.0,
    tip_cov_mm2: tuple[tuple[float, float, float], ...] | None = None,  # checked (solve.tip_cov_rows)
) -> solve.SolveOptions:
    return solve.SolveOptions(
        spec=_spec(args),
        robust=not args.no_robust,
        time_offset_s=tau,
        tau_prior_s=tau_prior_s,
        tip_cov_mm2=tip_cov_mm2,
    )


def _load(args: argparse.Namespace) -> tuple[PoseTrack, DistanceTrack]:
    return interchange.read_poses(args.poses), interchange.read_distances(args.distances)


def cmd_solve(args: argparse.Namespace) -> int:
    if args.trace and not args.live:
        raise UserError("--trace needs --live")
    poses, dists = _load(args)
    tip_tau: float | None = None
    tip_cov = None  # --tip-mm: a tip taken as exact
    if args.tip is not None:
        tip, tip_tau, tip_cov = interchange.read_tip(args.tip)
    else:
        tip = _parse_vec3(args.tip_mm, "--tip-mm")
    tau = _time_offset(args.time_offset)
    try:
        cov_rows = solve.with_range_offset(tip_cov, tip, args.range_offset_sd)
    except ValueError as exc:
        raise UserError(f"--range-offset-sd: {exc}") from None
    try:
        sol = solve.localize(poses, dists, tip, _options(args, tau, tip_tau or 0.0, cov_rows))
    except solve.SolveError as exc:
        raise UserError(str(exc)) from None
    out: dict[str, Any] = sol.as_dict()
    out["frame"] = "tracker"
    out["range_offset_sd_mm"] = args.range_offset_sd
    if args.baseline:
        try:
            b = solve.baseline_localize(poses, dists, tip)
            out["baseline"] = {"seed_mm": b.seed_mm.tolist(), "n_used": b.n_used}
        except solve.SolveError as exc:
            out["baseline"] = {"error": str(exc)}
    if args.live:
        from seedloc.service.livetrace import run_live

        out["live"] = run_live(
            poses, dists, tip, _options(args, sol.time_offset_s, 0.0, cov_rows), args.trace
        )
    print(json.dumps(out, indent=2))
    return 0


def cmd_calibrate_tip(args: argparse.Namespace) -> int:
    poses, dists = _load(args)
    tau = _time_offset(args.time_offset)
    opts = _options(args, tau)
    try:
        sol = solve.calibrate_tip(poses, dists, opts)
    except solve.SolveError as exc:
        raise UserError(str(exc)) from None
    out = sol.as_dict()
    out["poses_file"] = str(args.poses)
    out["distances_file"] = str(args.distances)
    text = json.dumps(out, indent=2)
    if args.out:
        args.out.write_text(text + "\n", encoding="utf-8")
        _save_plots(args.out, out, sol, poses, dists, opts)
    print(text)
    return 0


def _save_plots(
    tip_file: Path,
    out: dict[str, Any],
    sol: solve.TipSolution,
    poses: PoseTrack,
    dists: DistanceTrack,
    opts: solve.SolveOptions,
) -> None:
    """The calibration's plot data beside the tip file, as the daemon saves its own: a daemon that loads
    this tip file shows them on the cart's calibration page (docs/ui.md)."""
    import socket
    import time

    from seedloc.service.calibration_detail import detail_message, save_detail

    if sol.diagnostics is None:
        return
    firsts = [float(tr.t_s[0]) for tr in (poses, dists) if len(tr)]
    save_detail(
        detail_message(
            node=socket.gethostname(),
            kind="tip-calibration",
            calibration=out,
            diagnostics=sol.diagnostics,
            t0_s=min(firsts, default=0.0),
            date_unix_s=time.time(),
            time_offset_sd_s=sol.time_offset_sd_s,
            residual_rms_mm=sol.residual_rms_mm,
            n_used=sol.n_used,
            n_rejected=sol.n_rejected,
            opts=opts,
        ),
        tip_file,
    )


def cmd_simulate(args: argparse.Namespace) -> int:
    scene = scenario(args.scenario, args.seed)
    args.outdir.mkdir(parents=True, exist_ok=True)
    poses, dists = acquisition(scene)
    interchange.write_poses(args.outdir / "poses.csv", poses)
    interchange.write_distances(args.outdir / "distances.csv", dists)
    (args.outdir / "truth.json").write_text(json.dumps(truth_of(args.scenario, scene), indent=2) + "\n")
    print(
        f"wrote {len(poses)} poses and {len(dists)} distances ({dists.n_no_reading} out of range) to {args.outdir}",
        file=sys.stderr,
    )
    return 0
