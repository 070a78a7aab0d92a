"""The last calibration's plot data, for a person at the cart to judge it by (docs/ui.md, docs/zenoh.md).

After `calibrate-tip` or `calibrate-time` the daemon keeps one `seedloc.calibration-detail/1` object and
answers it on the queryable `seedloc/<node>/calibration/detail`: every paired reading's range residual
against its time and its measured range (used or rejected), τ's profile at its grid, the figures, and a
verdict naming what looks wrong. The `calibration` message itself stays small; this one is bounded
(MAX_POINTS readings) and asked for only by whoever draws it. It is saved beside the tip file, so after
a restart the calibration loaded from that file still has its plots.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from seedloc.estimator import solve
from seedloc.estimator.quality import NoiseSpec

log = logging.getLogger(__name__)

DETAIL_SCHEMA = "seedloc.calibration-detail/1"
MAX_POINTS = 2000  # readings sent at most; a 5-minute acquisition has 13 500 (pipeline.CALIBRATION_MAX_*)
MAX_REJECTED_POINTS = 500  # of those, rejected readings kept first: they are what a person looks for
RMS_WARN_FACTOR = 2.0  # residual RMS above this many times the configured range noise: say so
REJECTED_WARN_FRACTION = 0.10  # more readings rejected as outliers than this: say so


def range_noise_mm(spec: NoiseSpec) -> float:
    """The configured noise of one range residual: the distance σ and the tracker's position σ along a
    line of sight of random direction (the rotation's share is small along the probe's own axis)."""
    return float(np.sqrt(spec.sigma_d_mm**2 + np.mean(np.square(spec.sigma_p_mm))))


def decimate(inlier: np.ndarray, max_points: int = MAX_POINTS) -> np.ndarray:
    """Indices of at most max_points readings, in time order: the rejected ones first (up to
    MAX_REJECTED_POINTS, evenly spread), then the used ones evenly spread over the acquisition."""
    n = len(inlier)
    if n <= max_points:
        return np.arange(n)
    rejected, used = np.flatnonzero(~inlier), np.flatnonzero(inlier)
    n_rej = min(len(rejected), MAX_REJECTED_POINTS)
    keep_rej = (
        rejected[np.linspace(0, len(rejected) - 1, n_rej).round().astype(int)] if n_rej else rejected[:0]
    )
    n_used = min(len(used), max_points - n_rej)
    keep_used = used[np.linspace(0, len(used) - 1, n_used).round().astype(int)] if n_used else used[:0]
    return np.sort(np.unique(np.r_[keep_rej, keep_used]))


def verdict(
    *,
    residual_rms_mm: float,
    n_used: int,
    n_rejected: int,
    time_offset_s: float,
    time_offset_sd_s: float | None,
    opts: solve.SolveOptions,
    n_gated_poses: int | None = None,
    n_poses: int = 0,
) -> list[str]:
    """What looks wrong, one sentence each; empty when nothing does. n_gated_poses of n_poses: the poses
    the solve left out as gross pose errors (None: it does not tell, as the tip calibration)."""
    problems = []
    if time_offset_sd_s is not None:
        if not tau_identified(time_offset_sd_s, opts):
            problems.append(
                f"τ not identified: its sd {1e3 * time_offset_sd_s:.0f} ms is not much below its prior's "
                f"{1e3 * opts.tau_prior_sd_s:.0f} ms; move the probe to and fro along the line of sight"
            )
        if abs(time_offset_s - opts.tau_prior_s) > opts.tau_range_s - 0.5 * opts.tau_step_s:
            problems.append(
                f"τ = {1e3 * time_offset_s:.0f} ms is at the edge of the searched ±{1e3 * opts.tau_range_s:.0f} ms:"
                " the streams' latency may lie outside it"
            )
    expected = range_noise_mm(opts.spec)
    if not residual_rms_mm <= RMS_WARN_FACTOR * expected:
        problems.append(
            f"residual RMS {residual_rms_mm:.2f} mm is {residual_rms_mm / expected:.1f}× the configured range "
            f"noise {expected:.2f} mm (estimator.sigma_d_mm and the tracker's): check the probe, the marker "
            "and the configured noise"
        )
    total = n_used + n_rejected
    if total and n_rejected > REJECTED_WARN_FRACTION * total:
        problems.append(
            f"{100.0 * n_rejected / total:.0f} % of the readings were rejected as outliers "
            f"(more than {100 * REJECTED_WARN_FRACTION:.0f} %): look for a loose marker or a disturbed probe"
        )
    # Gross pose errors leave no rejected reading behind (the solve takes them out of the pose stream
    # first), so they are counted here in their own right.
    if n_gated_poses is not None and n_poses and n_gated_poses > REJECTED_WARN_FRACTION * n_poses:
        problems.append(
            f"{100.0 * n_gated_poses / n_poses:.0f} % of the poses were left out as gross pose errors "
            f"(more than {100 * REJECTED_WARN_FRACTION:.0f} %): look for reflections in the tracker's view "
            "or a damaged marker"
        )
    return problems


def tau_identified(time_offset_sd_s: float | None, opts: solve.SolveOptions) -> bool | None:
    """Whether the data pinned τ down (its sd well below its prior's); None when τ was not solved."""
    if time_offset_sd_s is None:
        return None
    return bool(time_offset_sd_s < solve.TAU_IDENTIFIED_FRACTION * opts.tau_prior_sd_s)


def _r(a: np.ndarray, digits: int) -> list[float | None]:
    """Rounded for the wire (a few kB less per thousand points); NaN becomes null."""
    return [None if not np.isfinite(x) else round(float(x), digits) for x in a]


def detail_message(
    *,
    node: str,
    kind: str,
    calibration: dict[str, Any],
    diagnostics: solve.Diagnostics,
    t0_s: float,
    date_unix_s: float,
    time_offset_sd_s: float | None,
    residual_rms_mm: float,
    n_used: int,
    n_rejected: int,
    opts: solve.SolveOptions,
    n_gated_poses: int | None = None,
    n_poses: int = 0,
) -> dict[str, Any]:
    """The `seedloc.calibration-detail/1` object (service/schemas/calibration_detail.json).

    kind: "tip-calibration" or "time-calibration"; calibration: the calibration now in use (as_dict);
    t0_s: the acquisition's first sample time, on the diagnostics' clock; n_gated_poses of n_poses: as
    verdict's.
    """
    cov = calibration.get("tip_covariance_mm2")
    tip_sd = None if cov is None else [float(np.sqrt(max(cov[i][i], 0.0))) for i in range(3)]
    tau = float(calibration["time_offset_s"])
    problems = verdict(
        residual_rms_mm=residual_rms_mm,
        n_used=n_used,
        n_rejected=n_rejected,
        time_offset_s=tau,
        time_offset_sd_s=time_offset_sd_s,
        opts=opts,
        n_gated_poses=n_gated_poses,
        n_poses=n_poses,
    )
    d = diagnostics
    return {
        "schema": DETAIL_SCHEMA,
        "node": node,
        "kind": kind,
        "date_unix_s": date_unix_s,
        "tip_mm": list(calibration["tip_mm"]),
        "tip_sd_mm": tip_sd,
        "time_offset_s": tau,
        "time_offset_sd_s": time_offset_sd_s,
        "time_offset_identified": tau_identified(time_offset_sd_s, opts),
        "residual_rms_mm": residual_rms_mm if np.isfinite(residual_rms_mm) else None,
        "n_used": n_used,
        "n_rejected": n_rejected,
        "n_gated_poses": n_gated_poses,
        "range_noise_mm": range_noise_mm(opts.spec),
        "duration_s": float(np.ptp(d.t_s)) if len(d.t_s) else 0.0,
        "residuals": _residuals(d, t0_s),
        "tau_profile": _tau_profile(d, opts),
        "verdict": {"ok": not problems, "problems": problems},
    }


def _residuals(d: solve.Diagnostics, t0_s: float) -> dict[str, Any]:
    """The decimated readings: time from t0_s (s), measured range and range residual (mm), which rejected."""
    keep = decimate(d.inlier)
    return {
        "n": len(d.t_s),
        "shown": len(keep),
        "t_s": _r(d.t_s[keep] - t0_s, 3),
        "d_mm": _r(d.d_mm[keep], 3),
        "resid_mm": _r(d.resid_mm[keep], 4),
        "rejected": [int(i) for i in np.flatnonzero(~d.inlier[keep])],
    }


def _tau_profile(d: solve.Diagnostics, opts: solve.SolveOptions) -> dict[str, Any]:
    """τ's profile: the cost above its minimum and the residual RMS at each grid τ, and τ's prior."""
    cost = d.tau_cost - (np.min(d.tau_cost) if len(d.tau_cost) else 0.0)
    return {
        "tau_s": _r(d.tau_grid_s, 4),
        "cost": _r(cost, 3),
        "rms_mm": _r(d.tau_rms_mm, 4),
        "prior_s": opts.tau_prior_s,
        "prior_sd_s": opts.tau_prior_sd_s,
    }


def detail_path(tip_path: Path) -> Path:
    """Where the plot data of the calibration saved in tip_path are kept: beside it (tip.json → tip.detail.json)."""
    return tip_path.with_name(tip_path.stem + ".detail.json")


def save_detail(detail: dict[str, Any], tip_path: Path) -> None:
    """Write it beside the tip file (atomic rename). A failure is logged: the calibration itself is saved."""
    path = detail_path(tip_path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    try:
        tmp.write_text(json.dumps(detail, allow_nan=False, separators=(",", ":")) + "\n", encoding="utf-8")
        tmp.replace(path)
    except (OSError, ValueError) as exc:
        log.error("cannot save the calibration's plot data to %s: %s", path, exc)


def load_detail(
    tip_path: Path, tip_mm: tuple[float, float, float], time_offset_s: float
) -> dict[str, Any] | None:
    """The plot data saved beside tip_path, if they are those of this tip and τ (else None: a tip file
    replaced by hand, or written without its plots, has none of its own here)."""
    path = detail_path(tip_path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:
        log.warning("calibration plot data %s unreadable (%s); the page will have none", path, exc)
        return None
    if (
        isinstance(data, dict)
        and data.get("schema") == DETAIL_SCHEMA
        and data.get("tip_mm") == list(tip_mm)
        and data.get("time_offset_s") == time_offset_s
    ):
        return data
    log.info("calibration plot data %s belong to another calibration; not used", path)
    return None
