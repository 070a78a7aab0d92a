"""Synthetic acquisitions for the honesty tests and benchmark: a hand-held distance probe over a tracked marker.

The trajectory and noise model is written from the physics of the task and independent of `drivers/scene.py`:
a seed 1–1.5 m from the tracker, a probe sweeping over it from above at 20–60 mm/s (ranges 5–50 mm, blank
beyond 50 mm), pointed roughly at it with a 10–25° tilt, poses at the family's rate, distances at 45 Hz
stamped with the family's offset τ (a distance stamped t goes with the pose at t − τ). Each family fixes the
TRUE noise and what the user CONFIGURES (the spec handed to the solver); the two differ on purpose in most
families. `generate` draws one acquisition from an rng: the same rng gives the same acquisition.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from seedloc.estimator.quality import CAMERA_SPEC, OPTICAL_SPEC, NoiseSpec
from seedloc.estimator.sync import DistanceTrack, PoseTrack

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.intp]

DISTANCE_RATE_HZ = 45.0
MAX_RANGE_MM = 50.0  # the probe reads nothing beyond this
MAX_GAP_S = 0.1  # pairing gap of the linear pairing below (the estimator's default too)
WAYPOINT_SEP_MM = 10.0  # successive way-points of the sweep at least this far apart
PATH_SMOOTH_MM = 6.0  # the sweep's turns are rounded over this arc length (Gaussian)
HAND_LAG_S = 0.4  # the hand follows the line of sight to the seed with this lag (Gaussian smoothing)

# --------------------------------------------------------------------------------------------------------------
# Families


@dataclass(frozen=True)
class Family:
    """One scenario family: the true noise of the acquisition and what the user configures."""

    name: str
    pose_rate_hz: float = 60.0
    sigma_p_mm: tuple[float, float, float] = (0.1, 0.1, 0.1)  # per axis of the pose-noise frame
    random_noise_frame: bool = False  # pose translation noise anisotropic in a random (camera) frame
    sigma_r_deg: float = 0.05
    sigma_d_mm: float = 0.5  # standard deviation of the distance noise (also for Student-t)
    distance_nu: float | None = None  # Student-t degrees of freedom; None: Gaussian
    outlier_frac: tuple[float, float] = (0.0, 0.0)  # fraction of gross pose outliers, drawn per run
    outlier_mm: tuple[float, float] = (5.0, 50.0)  # their translation error magnitude
    tau_s: tuple[float, float] = (0.0, 0.0)  # true τ drawn uniformly per run
    drift_sd_mm: float = 0.0  # slow distance offset: Gaussian process, squared-exponential kernel
    drift_length_s: float = 8.0
    drop_frac: float = 0.0  # poses dropped and written as valid=0 rows with blank pose fields
    # The tip the user has is off by a draw from its calibration's covariance (sd across and along the tip
    # direction), and that covariance is configured with it.
    tip_sd_mm: tuple[float, float] = (0.0, 0.0)
    configured: NoiseSpec = field(default_factory=lambda: OPTICAL_SPEC)
    configured_name: str = "optical"
    configured_tau_s: float = 0.0  # what the user tells the live filter (none of the families set one)


FAMILIES: dict[str, Family] = {
    f.name: f
    for f in (
        Family("optical"),
        Family(
            "camera",
            pose_rate_hz=20.0,
            sigma_p_mm=(1.0, 1.0, 3.0),
            random_noise_frame=True,
            sigma_r_deg=0.8,
            distance_nu=3.0,
            outlier_frac=(0.08, 0.08),
            tau_s=(-0.02, -0.02),
            configured=CAMERA_SPEC,
            configured_name="camera",
        ),
        Family("underconfigured", sigma_p_mm=(0.3, 0.3, 0.3), sigma_r_deg=0.15, sigma_d_mm=1.5),
        Family("overconfigured", sigma_p_mm=(0.1 / 3,) * 3, sigma_r_deg=0.05 / 3, sigma_d_mm=0.5 / 3),
        Family("shared-pose", pose_rate_hz=15.0, sigma_p_mm=(0.3, 0.3, 0.3)),
        Family("student-t", distance_nu=2.5),
        Family("outliers", outlier_frac=(0.05, 0.10)),
        Family(
            "drift",
            pose_rate_hz=30.0,
            sigma_p_mm=(2.0, 2.0, 2.0),
            sigma_r_deg=0.5,
            sigma_d_mm=1.0,
            drift_sd_mm=0.2,
            tau_s=(0.045, 0.045),
            configured=CAMERA_SPEC,
            configured_name="camera",
        ),
        Family("tau", tau_s=(0.0, 0.1)),
        Family("blank-rows", drop_frac=0.10),
        Family("tip-error", tip_sd_mm=(0.1, 0.05)),
    )
}


# --------------------------------------------------------------------------------------------------------------
# Generator


@dataclass
class Run:
    """One synthetic acquisition with everything the evaluation needs to know about its truth."""

    family: str
    seed_mm: FloatArray  # truth, tracker frame
    tip_mm: FloatArray  # marker frame, known to the solver
    tau_s: float
    configured: NoiseSpec
    configured_tau_s: float
    # pose stream as written (stamps, measured pose), plus the truth behind it
    pose_t_s: FloatArray
    pose_q_wxyz: FloatArray
    pose_p_mm: FloatArray
    pose_valid: BoolArray  # False: dropped (written blank)
    pose_outlier: BoolArray  # gross error added
    pose_R_true: FloatArray  # (N, 3, 3) marker -> tracker
    pose_p_true_mm: FloatArray
    pose_cov_tip_mm2: (
        FloatArray  # (N, 3, 3) covariance of the measured tip (translation + lever-arm rotation)
    )
    # distance stream as written (NaN: no reading), plus the truth behind it
    dist_t_s: FloatArray
    dist_d_mm: FloatArray
    dist_range_true_mm: FloatArray  # |seed − tip| at the reading's physical time
    dist_tip_true_mm: FloatArray  # true tip at the reading's physical time
    drift_mm: FloatArray  # the slow offset included in dist_d_mm
    sigma_d_mm: float
    drift_sd_mm: float
    drift_length_s: float
    tilt_deg: FloatArray  # angle between the probe axis and the line of sight to the seed, per pose
    speed_mm_s: FloatArray  # tip speed per pose
    tip_given_mm: FloatArray | None = None  # the tip the solver is given (None: the true one)...
    tip_cov_mm2: FloatArray | None = None  # ...and the covariance configured with it

    @property
    def tip_in_use_mm(self) -> FloatArray:
        return self.tip_mm if self.tip_given_mm is None else self.tip_given_mm

    def pose_track(self) -> PoseTrack:
        return PoseTrack.from_arrays(self.pose_t_s, self.pose_q_wxyz, self.pose_p_mm, self.pose_valid)

    def distance_track(self) -> DistanceTrack:
        return DistanceTrack(self.dist_t_s.copy(), self.dist_d_mm.copy())


def unit(v: FloatArray) -> FloatArray:
    return np.asarray(v / np.linalg.norm(v, axis=-1, keepdims=True), dtype=float)


def _smooth_series(
    rng: np.random.Generator, t: FloatArray, n_terms: int, period_s: tuple[float, float]
) -> Any:
    """A smooth random signal in [-1, 1]: a normalised sum of sinusoids with random periods and phases."""
    periods = rng.uniform(*period_s, n_terms)
    phases = rng.uniform(0, 2 * np.pi, n_terms)
    amps = rng.uniform(0.5, 1.0, n_terms)
    x = np.sum(amps[:, None] * np.sin(2 * np.pi * t[None, :] / periods[:, None] + phases[:, None]), axis=0)
    return x / np.sum(amps)


def _tip_path(rng: np.random.Generator, seed: FloatArray, up: FloatArray, t_phys: FloatArray) -> FloatArray:
    """Tip positions (tracker frame) over physical time: a smooth sweep above the seed at 20–60 mm/s."""
    from scipy.interpolate import CubicSpline

    duration = float(t_phys[-1] - t_phys[0])
    # Speed profile first, so the path is long enough for it.
    tt = np.linspace(t_phys[0], t_phys[-1], max(int(duration * 200), 200))
    speed = 40.0 + 20.0 * _smooth_series(rng, tt, 3, (4.0, 15.0))
    arc = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * np.diff(tt))])
    # Way-points in a cone above the seed (polar angle ≤ 50° from `up`, range 6–50 mm), each a fresh spot.
    e1 = unit(np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0]))
    e2 = np.cross(up, e1)
    pts: list[FloatArray] = []
    total = 0.0
    while total < arc[-1] * 1.3 + 50.0:
        r = rng.uniform(6.0, 50.0)
        cth = rng.uniform(np.cos(np.deg2rad(50.0)), 1.0)
        phi = rng.uniform(0, 2 * np.pi)
        sth = np.sqrt(1 - cth**2)
        p = seed + r * (cth * up + sth * (np.cos(phi) * e1 + np.sin(phi) * e2))
        if pts and np.linalg.norm(p - pts[-1]) < WAYPOINT_SEP_MM:
            continue
        if pts:
            total += float(np.linalg.norm(p - pts[-1]))
        pts.append(p)
    P = np.array(pts)
    chord = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))])
    spline = CubicSpline(chord, P, axis=0)
    fine = np.linspace(0, chord[-1], int(chord[-1] * 20) + 2)
    fp = spline(fine)
    if PATH_SMOOTH_MM > 0:  # a hand rounds its turns: smooth along the path, which keeps the speed profile
        fp = _gaussian_smooth(np.asarray(fp, dtype=float), float(fine[1] - fine[0]), PATH_SMOOTH_MM)
    fine_arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(fp, axis=0), axis=1))])
    # Arc length of each physical time -> spline parameter -> position.
    arc_t = np.interp(t_phys, tt, arc)
    along = np.interp(arc_t, fine_arc, np.arange(len(fp)))
    i = np.minimum(along.astype(int), len(fp) - 2)
    f = (along - i)[:, None]
    q = (1 - f) * fp[i] + f * fp[i + 1]
    # The spline overshoots a little; keep the tip off the seed (a probe cannot sit on it).
    off = q - seed
    r = np.linalg.norm(off, axis=1)
    q = np.where((r < 5.0)[:, None], seed + off / r[:, None] * 5.0, q)
    return np.asarray(q, dtype=float)


def _gaussian_smooth(x: FloatArray, dt_s: float, sigma_s: float) -> FloatArray:
    """Zero-phase Gaussian smoothing along axis 0 (edges padded by reflection)."""
    half = int(np.ceil(3 * sigma_s / dt_s))
    k = np.exp(-0.5 * (np.arange(-half, half + 1) * dt_s / sigma_s) ** 2)
    k /= k.sum()
    pad = np.pad(x, ((half, half), (0, 0)), mode="reflect")
    out = np.stack([np.convolve(pad[:, j], k, mode="valid") for j in range(x.shape[1])], axis=1)
    return np.asarray(out, dtype=float)


def _orientations(
    rng: np.random.Generator,
    t_phys: FloatArray,
    seed: FloatArray,
    tips: FloatArray,
    up: FloatArray,
    tip_mm: FloatArray,
) -> FloatArray:
    """Marker -> tracker rotations: the probe axis (direction of the tip offset) points roughly at the seed.

    The hand follows the line of sight with a lag (Gaussian smoothing over HAND_LAG_S) and holds a tilt of
    10–25° from it, whose direction and the roll about the axis wander slowly."""
    dt = float(t_phys[1] - t_phys[0])
    los = unit(_gaussian_smooth(unit(seed - tips), dt, HAND_LAG_S))
    ref = unit(np.cross(up, [0.0, 0.0, 1.0] if abs(up[2]) < 0.9 else [1.0, 0.0, 0.0]))  # fixed, ⊥ up
    b1 = unit(np.cross(ref, los))
    b2 = np.cross(los, b1)
    tilt = np.deg2rad(17.5 + 7.5 * _smooth_series(rng, t_phys, 2, (5.0, 15.0)))
    azim = rng.uniform(0, 2 * np.pi) + rng.choice([-1, 1]) * rng.uniform(0.2, 0.6) * t_phys
    azim = azim + 0.8 * _smooth_series(rng, t_phys, 2, (3.0, 10.0))
    axis = np.cos(tilt)[:, None] * los + np.sin(tilt)[:, None] * (
        np.cos(azim)[:, None] * b1 + np.sin(azim)[:, None] * b2
    )
    roll = rng.uniform(0, 2 * np.pi) + np.deg2rad(40.0) * _smooth_series(rng, t_phys, 2, (4.0, 12.0))
    w1 = unit(np.cross(ref, axis))
    w2 = np.cross(axis, w1)
    x_w = np.cos(roll)[:, None] * w1 + np.sin(roll)[:, None] * w2
    F_world = np.stack([x_w, np.cross(axis, x_w), axis], axis=2)  # columns
    a_m = unit(tip_mm)
    m1 = unit(np.cross([0.0, 1.0, 0.0], a_m))
    F_marker = np.stack([m1, np.cross(a_m, m1), a_m], axis=1)
    return np.asarray(F_world @ F_marker.T, dtype=float)


def _rotation_between(a: FloatArray, b: FloatArray) -> Any:
    return np.rad2deg(np.arccos(np.clip(np.sum(unit(a) * unit(b), axis=-1), -1.0, 1.0)))


def _skew(v: FloatArray) -> FloatArray:
    z = np.zeros(v.shape[:-1])
    return np.stack(
        [
            np.stack([z, -v[..., 2], v[..., 1]], -1),
            np.stack([v[..., 2], z, -v[..., 0]], -1),
            np.stack([-v[..., 1], v[..., 0], z], -1),
        ],
        -2,
    )


Motion = Callable[[FloatArray], tuple[FloatArray, FloatArray]]


def _motion(
    rng: np.random.Generator, seed: FloatArray, up: FloatArray, tip: FloatArray, duration_s: float
) -> Motion:
    """The physical motion on a fine grid, which both streams sample: true tip and rotation at physical
    times t (cubic tip, slerp rotation on the 600 Hz grid)."""
    from scipy.interpolate import CubicSpline
    from scipy.spatial.transform import Slerp

    margin = 0.5
    t_phys = np.arange(-margin, duration_s + margin, 1.0 / 600.0)
    tips_f = _tip_path(rng, seed, up, t_phys)
    R_f = _orientations(rng, t_phys, seed, tips_f, up, tip)
    rot_f = Rotation.from_matrix(R_f)

    def motion_at(t: FloatArray) -> tuple[FloatArray, FloatArray]:
        tip_t = CubicSpline(t_phys, tips_f, axis=0)(t)
        return np.asarray(tip_t, dtype=float), np.asarray(Slerp(t_phys, rot_f)(t).as_matrix(), dtype=float)

    return motion_at


def _pose_stream(
    rng: np.random.Generator,
    fam: Family,
    motion_at: Motion,
    seed: FloatArray,
    tip: FloatArray,
    duration_s: float,
) -> dict[str, Any]:
    """The tracker's poses (its clock is the reference; stamps are physical times) and the truth behind them,
    as Run fields."""
    pose_t = rng.uniform(0, 1.0 / fam.pose_rate_hz) + np.arange(0.0, duration_s, 1.0 / fam.pose_rate_hz)
    n = len(pose_t)
    tip_true, R_true = motion_at(pose_t)
    p_true = tip_true - np.einsum("nij,j->ni", R_true, tip)
    frame = Rotation.random(random_state=rng).as_matrix() if fam.random_noise_frame else np.eye(3)
    cov_p = frame @ np.diag(np.square(fam.sigma_p_mm)) @ frame.T
    e_p = rng.multivariate_normal(np.zeros(3), cov_p, size=n)
    sr = np.deg2rad(fam.sigma_r_deg)
    dtheta = rng.normal(0.0, sr, size=(n, 3))  # marker frame
    R_meas = R_true @ Rotation.from_rotvec(dtheta).as_matrix()
    p_meas = p_true + e_p
    frac = rng.uniform(*fam.outlier_frac)
    outlier = rng.random(n) < frac
    n_out = int(outlier.sum())
    p_meas[outlier] += unit(rng.normal(size=(n_out, 3))) * rng.uniform(*fam.outlier_mm, n_out)[:, None]
    valid = rng.random(n) >= fam.drop_frac
    q_meas = Rotation.from_matrix(R_meas).as_quat()[:, [3, 0, 1, 2]]
    # A tracker sends a continuous quaternion: keep the hemisphere of the previous one.
    for i in range(1, n):
        if q_meas[i] @ q_meas[i - 1] < 0:
            q_meas[i] = -q_meas[i]
    lever = np.einsum("nij,j->ni", R_true, tip)  # rotation error moves the tip across the lever arm
    S = _skew(lever)
    return {
        "pose_t_s": pose_t,
        "pose_q_wxyz": q_meas,
        "pose_p_mm": p_meas,
        "pose_valid": valid,
        "pose_outlier": outlier,
        "pose_R_true": R_true,
        "pose_p_true_mm": p_true,
        "pose_cov_tip_mm2": cov_p[None] + sr**2 * S @ np.transpose(S, (0, 2, 1)),
        "tilt_deg": _rotation_between(lever, seed - tip_true),
        "speed_mm_s": np.linalg.norm(np.gradient(tip_true, pose_t, axis=0), axis=1),
    }


def _distance_stream(
    rng: np.random.Generator, fam: Family, motion_at: Motion, seed: FloatArray, tau: float, duration_s: float
) -> dict[str, Any]:
    """Distances at 45 Hz on the probe's stamps (the reading stamped t was measured at physical time t − τ)
    and the truth behind them, as Run fields."""
    dist_t = rng.uniform(0, 1.0 / DISTANCE_RATE_HZ) + np.arange(0.0, duration_s, 1.0 / DISTANCE_RATE_HZ)
    dtip, _ = motion_at(dist_t - tau)
    rng_true = np.linalg.norm(seed - dtip, axis=1)
    if fam.distance_nu is None:
        noise = rng.normal(0.0, fam.sigma_d_mm, len(dist_t))
    else:
        nu = fam.distance_nu
        noise = rng.standard_t(nu, len(dist_t)) * fam.sigma_d_mm * np.sqrt((nu - 2.0) / nu)
    drift = np.zeros(len(dist_t))
    if fam.drift_sd_mm > 0:
        # Random Fourier features of a squared-exponential kernel: smooth, stationary, known covariance.
        m = 64
        omega = rng.normal(0.0, 1.0 / fam.drift_length_s, m)
        phase = rng.uniform(0, 2 * np.pi, m)
        drift = fam.drift_sd_mm * np.sqrt(2.0 / m) * np.cos(np.outer(dist_t - tau, omega) + phase).sum(axis=1)
    d = rng_true + noise + drift
    return {
        "dist_t_s": dist_t,
        "dist_d_mm": np.where(rng_true > MAX_RANGE_MM, np.nan, np.maximum(d, 0.0)),
        "dist_range_true_mm": rng_true,
        "dist_tip_true_mm": dtip,
        "drift_mm": drift,
    }


def generate(family_name: str, rng: np.random.Generator, duration_s: float = 60.0) -> Run:
    """One acquisition of the family, drawn with `rng`."""
    fam = FAMILIES[family_name]
    direction = unit(rng.normal(size=3) + np.array([0.0, 0.0, 2.5]))  # in front of the tracker
    seed = direction * rng.uniform(1000.0, 1500.0)
    up = unit(-direction + 0.6 * rng.normal(size=3))  # the skin faces the tracker, roughly
    tip = np.array([rng.uniform(0, 10), rng.uniform(0, 10), rng.uniform(120, 180)])
    tau = float(rng.uniform(*fam.tau_s))
    motion_at = _motion(rng, seed, up, tip, duration_s)
    poses = _pose_stream(rng, fam, motion_at, seed, tip, duration_s)
    distances = _distance_stream(rng, fam, motion_at, seed, tau, duration_s)
    tip_error: dict[str, Any] = {}
    if any(fam.tip_sd_mm):  # drawn last: the other families' acquisitions stay what they were
        axis = unit(tip)
        along = np.outer(axis, axis)
        cov = fam.tip_sd_mm[0] ** 2 * (np.eye(3) - along) + fam.tip_sd_mm[1] ** 2 * along
        tip_error = {"tip_given_mm": tip + rng.multivariate_normal(np.zeros(3), cov), "tip_cov_mm2": cov}
    return Run(
        family=family_name,
        seed_mm=seed,
        tip_mm=tip,
        tau_s=tau,
        configured=fam.configured,
        configured_tau_s=fam.configured_tau_s,
        sigma_d_mm=fam.sigma_d_mm,
        drift_sd_mm=fam.drift_sd_mm,
        drift_length_s=fam.drift_length_s,
        **poses,
        **distances,
        **tip_error,
    )


# --------------------------------------------------------------------------------------------------------------
# Interchange files (design §5.2), written here so that dropped poses are rows with blank pose fields


def write_csvs(run: Run, folder: Path) -> tuple[Path, Path]:
    poses, dists = folder / "poses.csv", folder / "distances.csv"
    with open(poses, "w", encoding="utf-8") as f:
        f.write("t_s,qw,qx,qy,qz,x_mm,y_mm,z_mm,valid\n")
        for i in range(len(run.pose_t_s)):
            if not run.pose_valid[i]:
                f.write(f"{run.pose_t_s[i]:.6f},,,,,,,,0\n")
                continue
            q, p = run.pose_q_wxyz[i], run.pose_p_mm[i]
            f.write(
                f"{run.pose_t_s[i]:.6f},{q[0]:.9f},{q[1]:.9f},{q[2]:.9f},{q[3]:.9f},"
                f"{p[0]:.5f},{p[1]:.5f},{p[2]:.5f},1\n"
            )
    with open(dists, "w", encoding="utf-8") as f:
        f.write("t_s,d_mm\n")
        f.writelines(
            f"{t:.6f},{'' if not np.isfinite(d) else f'{d:.5f}'}\n"
            for t, d in zip(run.dist_t_s, run.dist_d_mm, strict=True)
        )
    return poses, dists


# --------------------------------------------------------------------------------------------------------------
# Linear pairing: each reading with the pose interpolated between its bracketing poses


@dataclass
class Paired:
    tips: FloatArray
    d: FloatArray
    nearest: Any  # index of the nearest pose in the original track, per pair
    i0: Any  # the two bracketing poses, per pair
    i1: Any


def brackets(
    pose_t_s: FloatArray, usable: BoolArray, tq_s: FloatArray, has_reading: BoolArray
) -> tuple[IntArray, IntArray, FloatArray, BoolArray]:
    """For each reading at pose time tq_s: its bracketing usable poses i0, i1 (at most MAX_GAP_S apart),
    the interpolation weight of i1, and which readings have them (the mask over all readings)."""
    idx = np.flatnonzero(usable)
    tv = pose_t_s[idx]
    k = np.searchsorted(tv, tq_s, side="right") - 1
    ok = (k >= 0) & (k < len(tv) - 1) & has_reading
    k = np.where(ok, k, 0)
    ok &= (tv[np.minimum(k + 1, len(tv) - 1)] - tv[k]) <= MAX_GAP_S
    k = k[ok]
    i0, i1 = idx[k], idx[k + 1]
    return i0, i1, (tq_s[ok] - pose_t_s[i0]) / (pose_t_s[i1] - pose_t_s[i0]), ok


def pair_plain(
    poses: PoseTrack, dists: DistanceTrack, tip: FloatArray, tau: float, keep: BoolArray
) -> Paired:
    """Pair each reading with the pose interpolated (linear + slerp) at t − τ between usable poses."""
    i0, i1, w, ok = brackets(poses.t_s, poses.valid & keep, dists.t_s - tau, np.isfinite(dists.d_mm))
    qx = poses.q_wxyz[:, [1, 2, 3, 0]]
    r0, r1 = Rotation.from_quat(qx[i0]), Rotation.from_quat(qx[i1])
    rot = r0 * Rotation.from_rotvec(w[:, None] * (r0.inv() * r1).as_rotvec())
    p = (1 - w)[:, None] * poses.p_mm[i0] + w[:, None] * poses.p_mm[i1]
    tips = rot.apply(tip) + p
    nearest = np.where(w < 0.5, i0, i1)
    return Paired(np.asarray(tips, dtype=float), dists.d_mm[ok], nearest, i0, i1)


def interpolation_floor(run: Run) -> float:
    """Seed error of a least-squares fit to noise-free poses and ranges (τ known): what pairing by interpolating
    between pose samples costs on this motion, a systematic error the bound does not contain."""
    R = Rotation.from_matrix(run.pose_R_true)
    q = R.as_quat()[:, [3, 0, 1, 2]]
    poses = PoseTrack.from_arrays(run.pose_t_s, q, run.pose_p_true_mm, run.pose_valid & ~run.pose_outlier)
    d = np.where(np.isfinite(run.dist_d_mm), run.dist_range_true_mm, np.nan)
    pr = pair_plain(
        poses, DistanceTrack(run.dist_t_s, d), run.tip_mm, run.tau_s, np.ones(len(poses), dtype=bool)
    )
    sol = least_squares(
        lambda s: np.linalg.norm(s - pr.tips, axis=1) - pr.d,
        run.seed_mm,
        jac=lambda s: unit(s - pr.tips),
    )
    return float(np.linalg.norm(sol.x - run.seed_mm))


# --------------------------------------------------------------------------------------------------------------
# What the generator produced


def mad_sigma(r: FloatArray) -> float:
    """The standard deviation a normal sample with this median absolute deviation has (at least 1 µm)."""
    return float(max(1.4826 * np.median(np.abs(r - np.median(r))), 1e-3))


def realised_noise(run: Run) -> dict[str, Any]:
    """What the generator actually produced: a check that each family is what it says."""
    ok = run.pose_valid & ~run.pose_outlier
    ep = run.pose_p_mm[ok] - run.pose_p_true_mm[ok]
    qx = run.pose_q_wxyz[ok][:, [1, 2, 3, 0]]
    rot_err = (Rotation.from_matrix(run.pose_R_true[ok]).inv() * Rotation.from_quat(qx)).as_rotvec()
    fin = np.isfinite(run.dist_d_mm)
    de = run.dist_d_mm[fin] - run.dist_range_true_mm[fin] - run.drift_mm[fin]
    ev = np.sqrt(np.linalg.eigvalsh(np.cov(ep.T)))
    return {
        "pose_sd_axes_mm": [float(x) for x in ev],
        "rot_sd_deg": float(np.rad2deg(np.sqrt(np.mean(rot_err**2)))),
        "dist_sd_mm": float(np.std(de)),
        "dist_mad_sigma_mm": float(mad_sigma(de)),
        "drift_max_mm": float(np.max(np.abs(run.drift_mm))),
        "range_min_mm": float(np.min(run.dist_range_true_mm)),
        "range_p50_mm": float(np.median(run.dist_range_true_mm)),
        "range_max_mm": float(np.max(run.dist_range_true_mm)),
        "frac_blank": float(np.mean(~fin)),
        "speed_p5_mm_s": float(np.percentile(run.speed_mm_s, 5)),
        "speed_p95_mm_s": float(np.percentile(run.speed_mm_s, 95)),
        "tilt_p5_deg": float(np.percentile(run.tilt_deg, 5)),
        "tilt_p95_deg": float(np.percentile(run.tilt_deg, 95)),
        "frac_outlier": float(np.mean(run.pose_outlier)),
        "frac_dropped": float(np.mean(~run.pose_valid)),
        "tip_error_mm": float(np.linalg.norm(run.tip_in_use_mm - run.tip_mm)),
    }
