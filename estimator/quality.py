"""Quality of an acquisition and of an estimate: noise model, CRLB, r95, GDOP, coverage, stop rule.

The range noise of pair i is σ_i² = σ_d² + m_i · u_iᵀ Σ_i u_i: the distance noise plus the tip-position
noise seen along the line of sight u_i (errors in variables, linearised), where Σ_i = Σ_p + [R_i t]× Σ_r
[R_i t]×ᵀ and m_i is the number of readings paired with the same pose. The factor m_i accounts, to first
order, for readings that share one pose's error (distances faster than poses): m readings of one pose carry
the information of m/(σ_d² + m σ_p²), not m/(σ_d² + σ_p²).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from seedloc.estimator.geometry import matrix_to_rotvec, skew
from seedloc.estimator.sync import PoseTrack

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

CHI2_3_95 = 7.814727903251178  # 95 % quantile of chi-square with 3 degrees of freedom
N_CELLS = 20


@dataclass(frozen=True)
class NoiseSpec:
    """The sensors' noise as configured: distance σ and the tracker's pose covariance (tracker frame)."""

    sigma_d_mm: float = 0.5
    sigma_p_mm: tuple[float, float, float] = (0.1, 0.1, 0.1)
    sigma_r_deg: float = 0.05
    cov_p_offdiag_mm2: tuple[float, float, float] = (0.0, 0.0, 0.0)  # xy, xz, yz (learned, anisotropic)

    def __post_init__(self) -> None:
        if not self.sigma_d_mm > 0:
            raise ValueError("sigma_d_mm must be > 0")
        if any(not s >= 0 for s in self.sigma_p_mm) or not self.sigma_r_deg >= 0:
            raise ValueError("pose sigmas must be >= 0")

    @property
    def cov_p_mm2(self) -> FloatArray:
        (sx, sy, sz), (xy, xz, yz) = self.sigma_p_mm, self.cov_p_offdiag_mm2
        return np.array([[sx * sx, xy, xz], [xy, sy * sy, yz], [xz, yz, sz * sz]], dtype=float)

    def as_dict(self) -> dict[str, object]:
        return {
            "sigma_d_mm": self.sigma_d_mm,
            "cov_p_mm2": self.cov_p_mm2.tolist(),
            "sigma_r_deg": self.sigma_r_deg,
        }

    @property
    def cov_r_rad2(self) -> FloatArray:
        return np.eye(3) * np.deg2rad(self.sigma_r_deg) ** 2


OPTICAL_SPEC = NoiseSpec()
CAMERA_SPEC = NoiseSpec(sigma_d_mm=0.5, sigma_p_mm=(0.8, 0.8, 2.5), sigma_r_deg=1.0)


def tip_covariance(
    R: FloatArray,
    tip_in_marker_mm: FloatArray,
    spec: NoiseSpec,
    cov_p: FloatArray | None,
    cov_r: FloatArray | None,
) -> FloatArray:
    """Σ_i (N, 3, 3) of the measured tip position in the tracker frame."""
    lever = R @ np.asarray(tip_in_marker_mm, dtype=float)  # (N, 3)
    k = skew(lever)
    cp = spec.cov_p_mm2 if cov_p is None else cov_p
    cr = spec.cov_r_rad2 if cov_r is None else cov_r
    return np.asarray(cp + k @ cr @ np.swapaxes(k, -1, -2))


JITTER_HALF = 2  # pose_jitter: a quadratic through 2·JITTER_HALF + 1 consecutive poses...
JITTER_MIN_WINDOWS = 30  # ...and at least this many clean windows, or the configured noise stands
CHI2_3_99 = 11.344866730144373  # 99 % quantile of chi-square with 3 degrees of freedom
# E[χ²₃ | χ²₃ ≤ q] / 3 at q = CHI2_3_99: P(χ²₅ ≤ q) / P(χ²₃ ≤ q), the trimmed covariance's shortfall
_TRIM_3_99 = 0.9647


def pose_jitter(
    t_s: FloatArray, R: FloatArray, p_mm: FloatArray, valid: BoolArray
) -> tuple[FloatArray, float] | None:
    """The pose stream's own noise: Σ_p (3×3, mm², tracker frame) and σ_r (degrees), or None.

    The hand moves smoothly on the scale of a few pose periods and the tracker's error does not: a quadratic
    through 2·JITTER_HALF + 1 consecutive, evenly spaced valid poses follows the motion, and what the centre
    pose leaves over is its noise (variance scaled by 1 − the hat value). Windows do not overlap, so their
    residuals are independent. Robust: windows beyond the 99 % ellipsoid (a gross pose error) are trimmed
    and the covariance corrected for the trimming. Motion the quadratic cannot follow (a tremor at the pose
    rate) only adds, so this can overstate the noise, never understate it; learn_noise takes it as the prior
    in place of the configured pose noise. The rotation noise is taken isotropic (marker frame)."""
    n, k = len(t_s), JITTER_HALF
    w = 2 * k + 1
    if n < w * JITTER_MIN_WINDOWS:
        return None
    starts = np.arange(0, n - w + 1, w)
    idx = starts[:, None] + np.arange(w)[None, :]
    dt = np.diff(t_s[idx], axis=1)
    med = float(np.median(dt))
    ok = np.all(valid[idx], axis=1) & np.all(np.abs(dt - med) <= 0.2 * med, axis=1)
    idx = idx[ok]
    if len(idx) < JITTER_MIN_WINDOWS or not med > 0:
        return None
    x = np.arange(-k, k + 1, dtype=float)
    v = np.vander(x, 3)
    hat = v @ np.linalg.pinv(v)
    leave = hat[k] * -1.0
    leave[k] += 1.0  # the centre's residual: (e_k − H_k) · samples
    gain = float(leave @ leave)  # = 1 − H_kk
    centre = R[idx[:, k]]
    rel = np.swapaxes(centre, -1, -2)[:, None] @ R[idx]  # rotations relative to the centre (marker frame)
    res_r = np.einsum("j,mji->mi", leave, matrix_to_rotvec(rel)) / np.sqrt(gain)
    res_p = np.einsum("j,mji->mi", leave, p_mm[idx]) / np.sqrt(gain)
    cov_p, keep_p = trimmed_covariance(res_p)
    cov_r, keep_r = trimmed_covariance(res_r)
    if min(keep_p, keep_r) < JITTER_MIN_WINDOWS:
        return None
    return cov_p, float(np.degrees(np.sqrt(np.trace(cov_r) / 3.0)))


def trimmed_covariance(res: FloatArray, rounds: int = 4) -> tuple[FloatArray, int]:
    """Covariance of residual vectors (M, 3) without those beyond the 99 % ellipsoid, corrected for the
    trimming; the start is the per-axis MAD. Returns it and how many residuals it kept."""
    scale = np.median(np.abs(res - np.median(res, axis=0)), axis=0) / 0.6745
    cov = np.diag(np.maximum(scale, 1e-9) ** 2)
    keep = np.ones(len(res), dtype=bool)
    for _ in range(rounds):
        try:
            m2 = np.einsum("mi,ij,mj->m", res, np.linalg.inv(cov), res)
        except np.linalg.LinAlgError:
            break
        keep = m2 <= CHI2_3_99
        if np.count_nonzero(keep) < 4:
            break
        kept = res[keep]
        cov = kept.T @ kept / len(kept) / _TRIM_3_99
    return np.asarray(cov), int(np.count_nonzero(keep))


IN_LINE_SPAN = 4.5  # in_line_residuals: neighbours within this many pose periods (two suspects skipped)


# stream_outliers: a tip 10 sd off its neighbours' motion is beyond any jitter (and a hand's turn: the
# quadratic's own misfit is in the trimmed covariance)...
STREAM_OUTLIER_CHI2 = 100.0
# ...and against at least this jitter per axis: the best optical tracker's static error (Vega, 0.045 mm
# RMSE: reference/ndi-combined-api.md), so that a noise-free simulated stream's turns are not gross.
STREAM_FLOOR_MM = 0.05
STREAM_HALF = 3  # the neighbours either side a pose is judged against; any 4 of them may predict it
_SUBSETS = np.array(
    [c for c in np.ndindex(*(2,) * (2 * STREAM_HALF)) if sum(c) == 4], dtype=bool
)  # (15, 6): which 4 of the 6 neighbours


def stream_outliers(t_s: FloatArray, tips_mm: FloatArray) -> IntArray:
    """The poses whose tip lies off the stream's own motion by far more than its jitter, by the stream alone.

    Each pose's tip is predicted by a quadratic in time through 4 of its 6 nearest neighbours (3 either
    side): the 4 that a quadratic fits best, so that up to two gross neighbours (a reflection held for two
    frames) do not move the prediction, nor make a clean pose beside them look gross. The offset's
    Mahalanobis² is taken under its trimmed covariance over the whole stream (at least STREAM_FLOOR_MM per
    axis); beyond STREAM_OUTLIER_CHI2 the pose is a gross error, provided the 4 agree among themselves.
    Returns their indices (none when the stream is too short to tell its jitter)."""
    n = len(t_s)
    none = np.zeros(0, dtype=np.int64)
    if n < (2 * JITTER_HALF + 1) * JITTER_MIN_WINDOWS:
        return none
    period = float(np.median(np.diff(t_s)))
    if not period > 0:
        return none
    steps = np.r_[np.arange(-STREAM_HALF, 0), np.arange(1, STREAM_HALF + 1)]
    raw = np.arange(n)[:, None] + steps
    ok = np.all((raw >= 0) & (raw < n), axis=1)
    nb = np.clip(raw, 0, n - 1)
    dt = (t_s[nb] - t_s[:, None]) / period
    ok &= np.all(np.abs(dt) <= IN_LINE_SPAN, axis=1)
    ok &= np.all(np.diff(np.insert(dt, STREAM_HALF, 0.0, axis=1), axis=1) > 1e-6, axis=1)
    dt = np.where(ok[:, None], dt, steps.astype(float))  # a regular window where unusable
    # Each subset's 4 times (n, 15, 4) and tips (n, 15, 4, 3); the misfit of its quadratic along v.
    cols = np.nonzero(_SUBSETS)[1].reshape(len(_SUBSETS), 4)
    sub_t, sub_y = dt[:, cols], tips_mm[nb[:, cols]]
    g_all, v = _quadratic_at_zero(sub_t)
    left = np.einsum("mck,mcki->mci", v, sub_y)  # (n, 15, 3)
    best = np.argmin(np.sum(left**2, axis=-1), axis=1)
    rows = np.arange(n)
    g, yb, misfit = g_all[rows, best], sub_y[rows, best], left[rows, best]  # g: weights on the 4 neighbours
    pred = np.einsum("mk,mki->mi", g, yb)
    res = tips_mm - pred
    gain = np.sqrt(1.0 + np.sum(g * g, axis=1))
    cov, kept = trimmed_covariance(res[ok] / gain[ok, None])
    if kept < JITTER_MIN_WINDOWS:
        return none
    info = np.linalg.inv(cov + STREAM_FLOOR_MM**2 * np.eye(3))
    m2 = np.einsum("mi,ij,mj->m", res, info, res) / gain**2
    # The 4 neighbours must agree among themselves: their quadratic's misfit, in the same metric, is a
    # single pose's noise (χ²₃). Where no 4 of the 6 agree (three gross poses near), the pose is not judged.
    agree = np.einsum("mi,ij,mj->m", misfit, info, misfit) <= CHI2_3_99
    return np.asarray(np.flatnonzero(ok & agree & (m2 > STREAM_OUTLIER_CHI2)), dtype=np.int64)


def _quadratic_at_zero(dt: FloatArray) -> tuple[FloatArray, FloatArray]:
    """For 4 distinct times (..., 4): the least-squares quadratic's value at 0 as weights on the 4 points,
    and the one direction v the quadratic leaves over (unit; the third divided difference, which every
    quadratic zeroes). That value is the cubic through the points (Lagrange weights L at 0) less v's part,
    L − (L·v) v: closed form, where a batched solve or SVD per window was most of the cost."""
    gaps = dt[..., :, None] - dt[..., None, :]
    gaps[..., np.arange(4), np.arange(4)] = 1.0
    w = 1.0 / np.prod(gaps, axis=-1)
    v = w / np.linalg.norm(w, axis=-1, keepdims=True)
    lagrange = np.prod(np.where(np.eye(4, dtype=bool), 1.0, -dt[..., None, :] / gaps), axis=-1)
    return lagrange - np.sum(lagrange * v, axis=-1, keepdims=True) * v, v


def in_line_residuals(
    t_s: FloatArray, tips_mm: FloatArray, suspects: IntArray
) -> tuple[FloatArray, FloatArray, BoolArray] | None:
    """How far each suspect pose's tip lies off the stream's own motion, and whether that is its jitter.

    The residual is the tip minus a quadratic in time through the nearest two poses on either side that
    are not suspects; its Mahalanobis² is taken under that same residual's covariance over every other
    pose (trimmed as in pose_jitter, so a few gross errors do not widen it). Returns (residual (M, 3) mm,
    Mahalanobis² (M,), usable (M,): its neighbours lie within IN_LINE_SPAN pose periods), or None when the
    stream is too short or too gappy to tell its jitter. A gross pose error shows here whatever the
    readings say; a heavy-tailed reading at a clean pose does not."""
    n = len(t_s)
    if n < (2 * JITTER_HALF + 1) * JITTER_MIN_WINDOWS or len(suspects) == 0:
        return None
    period = float(np.median(np.diff(t_s)))
    if not period > 0:
        return None
    others = np.setdiff1d(np.arange(n), suspects)
    res, gain, ok = _off_motion(t_s, tips_mm, others, others, period)
    cov, kept = trimmed_covariance(res[ok] / gain[ok, None])
    if kept < JITTER_MIN_WINDOWS:
        return None
    res, gain, ok = _off_motion(t_s, tips_mm, np.asarray(suspects), others, period)
    m2 = np.einsum("mi,ij,mj->m", res, np.linalg.inv(cov), res) / gain**2
    return res, m2, ok


def _off_motion(
    t_s: FloatArray, tips_mm: FloatArray, centre: IntArray, others: IntArray, period: float
) -> tuple[FloatArray, FloatArray, BoolArray]:
    """Each centre's tip minus a quadratic through the two nearest `others` on either side (not itself),
    the residual's sd gain over one pose's noise, and whether those neighbours exist and are near."""
    lo = np.searchsorted(others, centre, "left")
    hi = np.searchsorted(others, centre, "right")
    slots = np.stack([lo - 2, lo - 1, hi, hi + 1], axis=1)
    ok = np.all((slots >= 0) & (slots < len(others)), axis=1)
    nb = others[np.clip(slots, 0, len(others) - 1)]
    dt = (t_s[nb] - t_s[centre][:, None]) / period
    ok &= np.all(np.abs(dt) <= IN_LINE_SPAN, axis=1)
    ok &= np.all(np.diff(dt, axis=1) > 1e-6, axis=1)  # two frames stamped alike: no quadratic through them
    dt = np.where(ok[:, None], dt, np.array([-2.0, -1.0, 1.0, 2.0]))  # a regular window where unusable
    g = np.where(ok[:, None], _quadratic_at_zero(dt)[0], 0.0)  # the fit at the centre, on the neighbours
    res = tips_mm[centre] - np.einsum("mj,mji->mi", g, tips_mm[nb])
    return res, np.sqrt(1.0 + np.sum(g * g, axis=1)), ok


def prior_from_poses(spec: NoiseSpec, poses: PoseTrack) -> tuple[NoiseSpec, bool]:
    """The configured noise with its pose components replaced by the pose stream's own (pose_jitter)
    where the stream tells them, and whether it did; σ_d stays the configured one."""
    jitter = pose_jitter(poses.t_s, poses.R, poses.p_mm, poses.valid)
    if jitter is None:
        return spec, False
    cov_p, sigma_r_deg = jitter
    return NoiseSpec(
        sigma_d_mm=spec.sigma_d_mm,
        sigma_p_mm=(float(np.sqrt(cov_p[0, 0])), float(np.sqrt(cov_p[1, 1])), float(np.sqrt(cov_p[2, 2]))),
        sigma_r_deg=sigma_r_deg,
        cov_p_offdiag_mm2=(float(cov_p[0, 1]), float(cov_p[0, 2]), float(cov_p[1, 2])),
    ), True


NOISE_PRIOR_REL_SD = 2.0  # each configured variance is known to within this many times itself...
ROTATION_PRIOR_WEIGHT = 1.0  # ...and σ_r² at least as well as the data know it
# Pose components measured from the pose stream itself (pose_jitter, hundreds of windows): known to within
# this fraction of themselves, which leaves the range residuals to tell σ_d, the part they do identify.
MEASURED_POSE_REL_SD = 0.25
MIN_NOISE_READINGS = 30  # fewer inliers than this teach nothing: the prior is returned as it is


def learn_noise(
    resid_mm: FloatArray,
    u: FloatArray,
    R: FloatArray,
    tip_in_marker_mm: FloatArray,
    d_gain: FloatArray,
    pose_gain: FloatArray,
    weights: FloatArray,
    prior: NoiseSpec,
    cov_p: FloatArray | None = None,
    cov_r: FloatArray | None = None,
    trimmed_fraction: float = 1.0,
    pose_measured: bool = False,
) -> NoiseSpec:
    """Variance components from range residuals: σ_d, the full pose-translation covariance, σ_r.

    Each squared residual estimates its own variance, σ_d² g_d + g_p (uᵀΣ_p u + σ_r² |t_i × u|²), which is
    linear in (σ_d², the six entries of Σ_p, σ_r²); a weighted least-squares fit over all readings
    (Helmert/MINQUE-style, weights 1/var² and the robust weights) gives them. The configured noise (or the
    mean per-pose covariance) is the prior: each variance known to within NOISE_PRIOR_REL_SD times itself
    (off-diagonals on the scale of their diagonals). It decides what the data cannot tell apart: an
    isotropic part of the pose noise adds to every reading exactly as range noise does, and Σ_p's shape
    shows only as far as the lines of sight vary. A prior on the data's scale instead let a 3× range noise
    teach 1 mm of pose noise where there was 0.3 mm, and the EIV correction then biased the seed.
    Σ_p comes out positive semi-definite, σ_d at least 1 % of its prior. `trimmed_fraction`: the variance
    kept by the weights' trimming (the squared residuals are divided by it).
    """
    if np.count_nonzero(weights) < MIN_NOISE_READINGS:
        return prior
    f = _variance_design(u, R, tip_in_marker_mm, d_gain, pose_gain)
    theta0 = _noise_prior(prior, cov_p, cov_r)
    y = np.asarray(resid_mm, dtype=float) ** 2 / trimmed_fraction
    theta = _fit_variances(f, y, np.asarray(weights, dtype=float), theta0, pose_measured)
    xx, yy, zz, xy, xz, yz = theta[1:7]
    return NoiseSpec(
        sigma_d_mm=float(np.sqrt(theta[0])),
        sigma_p_mm=(float(np.sqrt(xx)), float(np.sqrt(yy)), float(np.sqrt(zz))),
        sigma_r_deg=float(np.rad2deg(np.sqrt(theta[7]))),
        cov_p_offdiag_mm2=(float(xy), float(xz), float(yz)),
    )


def _variance_design(
    u: FloatArray, R: FloatArray, tip_in_marker_mm: FloatArray, d_gain: FloatArray, pose_gain: FloatArray
) -> FloatArray:
    """Each reading's variance as a linear function (N, 8) of (σ_d², Σp xx yy zz xy xz yz, σ_r²)."""
    ux, uy, uz = u[:, 0], u[:, 1], u[:, 2]
    lever = R @ np.asarray(tip_in_marker_mm, dtype=float)
    rot = np.sum(np.cross(lever, u) ** 2, axis=1)
    return np.column_stack(
        [
            d_gain,
            *(
                pose_gain[:, None]
                * np.column_stack([ux * ux, uy * uy, uz * uz, 2 * ux * uy, 2 * ux * uz, 2 * uy * uz])
            ).T,
            pose_gain * rot,
        ]
    )


def _noise_prior(prior: NoiseSpec, cov_p: FloatArray | None, cov_r: FloatArray | None) -> FloatArray:
    """The prior's variance components (σ_d², Σp xx yy zz xy xz yz, σ_r²): the per-pose covariances' mean
    where there are any, else the configured spec."""
    cp = prior.cov_p_mm2 if cov_p is None else np.mean(cov_p, axis=0)
    sr2 = (
        np.deg2rad(prior.sigma_r_deg) ** 2
        if cov_r is None
        else float(np.mean(np.trace(cov_r, axis1=1, axis2=2)) / 3)
    )
    return np.array([prior.sigma_d_mm**2, cp[0, 0], cp[1, 1], cp[2, 2], cp[0, 1], cp[0, 2], cp[1, 2], sr2])


def _fit_variances(
    f: FloatArray, y: FloatArray, weights: FloatArray, theta0: FloatArray, pose_measured: bool = False
) -> FloatArray:
    """The components θ with f θ ≈ y (squared residuals): weights 1/var² and the robust weights, three
    reweighting rounds, each variance known to within NOISE_PRIOR_REL_SD times its prior θ0."""
    diag = np.maximum(theta0[1:4], 1e-8)
    scale = np.r_[theta0[0], diag, np.sqrt(diag[[0, 0, 1]] * diag[[1, 2, 2]]), theta0[7]]
    rel = np.full(8, NOISE_PRIOR_REL_SD)
    if pose_measured:
        rel[1:] = MEASURED_POSE_REL_SD
    lam = 1.0 / (rel * np.maximum(scale, 1e-8)) ** 2
    theta = theta0
    for _ in range(3):
        var = np.maximum(f @ theta, 1e-6)
        w = weights / var**2
        info = f.T @ (w[:, None] * f)
        # σ_r shows in the range variance only through the tilt (|t × u|² is small while the probe points at
        # the seed), yet sets most of the cross-track EIV correction: hold it as firmly as the data.
        lam[7] = max(float(lam[7]), ROTATION_PRIOR_WEIGHT * float(info[7, 7]))
        theta = np.linalg.solve(info + np.diag(lam), f.T @ (w * y) + lam * theta0)
        theta = _project(theta, theta0)
    return theta


def _project(theta: FloatArray, theta0: FloatArray) -> FloatArray:
    """Components that are variances: σ_d² ≥ (1 % of its prior)², Σ_p ⪰ 0, σ_r² ≥ 0."""
    out = theta.copy()
    out[0] = max(out[0], 1e-4 * theta0[0])
    xx, yy, zz, xy, xz, yz = out[1:7]
    w, v = np.linalg.eigh(np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]]))
    c = (v * np.maximum(w, 0.0)) @ v.T
    out[1:7] = [c[0, 0], c[1, 1], c[2, 2], c[0, 1], c[0, 2], c[1, 2]]
    out[7] = max(out[7], 0.0)
    return out


def shared_pose_counts(nearest: IntArray) -> FloatArray:
    """m_i: how many pairs share pair i's nearest pose."""
    _, inv, counts = np.unique(nearest, return_inverse=True, return_counts=True)
    return np.asarray(counts[inv], dtype=float)


def range_variance(
    u: FloatArray, sigma_tip: FloatArray, sigma_d_mm: float, m: FloatArray | None = None
) -> FloatArray:
    """σ_i² (N,) from unit lines of sight u (N, 3) and tip covariances (N, 3, 3)."""
    along = np.einsum("ni,nij,nj->n", u, sigma_tip, u)
    mm = 1.0 if m is None else m
    return np.asarray(sigma_d_mm**2 + mm * along)


def fisher_seed(u: FloatArray, var: FloatArray) -> FloatArray:
    """J_s = Σ u uᵀ/σ²."""
    return np.asarray(np.einsum("ni,nj,n->ij", u, u, 1.0 / var))


def fisher_seed_tip(u: FloatArray, R: FloatArray, var: FloatArray) -> FloatArray:
    """J₆ for (s, t): g_i = [u_i ; −R_iᵀ u_i]."""
    g = np.concatenate([u, -np.einsum("nji,nj->ni", R, u)], axis=1)
    return np.asarray(np.einsum("ni,nj,n->ij", g, g, 1.0 / var))


def lines_of_sight(seed_mm: FloatArray, tips_mm: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Unit vectors tip -> seed (N, 3) and ranges (N,)."""
    v = np.asarray(seed_mm) - tips_mm
    r = np.linalg.norm(v, axis=1)
    return v / np.maximum(r, 1e-9)[:, None], r


def crlb_seed(
    seed_mm: FloatArray,
    tips_mm: FloatArray,
    R: FloatArray,
    tip_in_marker_mm: FloatArray,
    spec: NoiseSpec,
    nearest: IntArray | None = None,
    cov_p: FloatArray | None = None,
    cov_r: FloatArray | None = None,
    noise_gain: FloatArray | None = None,
) -> FloatArray:
    """Cramér–Rao bound (3×3 covariance) on the seed for this acquisition, tip known."""
    u, _ = lines_of_sight(seed_mm, tips_mm)
    m = None if nearest is None else shared_pose_counts(nearest)
    sig = tip_covariance(R, tip_in_marker_mm, spec, cov_p, cov_r)
    if noise_gain is not None:
        sig = sig * noise_gain[:, None, None]
    var = range_variance(u, sig, spec.sigma_d_mm, m)
    return np.asarray(np.linalg.inv(fisher_seed(u, var)))


def crlb_seed_tip(
    seed_mm: FloatArray,
    tips_mm: FloatArray,
    R: FloatArray,
    tip_in_marker_mm: FloatArray,
    spec: NoiseSpec,
    nearest: IntArray | None = None,
) -> FloatArray:
    """Cramér–Rao bound (6×6) on (seed, tip) for this acquisition."""
    u, _ = lines_of_sight(seed_mm, tips_mm)
    m = None if nearest is None else shared_pose_counts(nearest)
    var = range_variance(u, tip_covariance(R, tip_in_marker_mm, spec, None, None), spec.sigma_d_mm, m)
    return np.asarray(np.linalg.pinv(fisher_seed_tip(u, R, var)))


def rms_of(cov: FloatArray) -> float:
    """RMS 3-D error implied by a covariance: sqrt(tr P)."""
    return float(np.sqrt(np.trace(cov)))


def r95(cov: FloatArray) -> float:
    """Largest semi-axis of the 95 % ellipsoid (mm)."""
    return float(np.sqrt(CHI2_3_95 * max(np.linalg.eigvalsh(cov)[-1], 0.0)))


def weak_axis(cov: FloatArray) -> FloatArray:
    """Unit eigenvector of the largest eigenvalue, sign fixed so its largest component is positive."""
    _, v = np.linalg.eigh(cov)
    a = v[:, -1]
    return np.asarray(a if a[np.argmax(np.abs(a))] > 0 else -a)


def gdop(u: FloatArray) -> float:
    """GDOP₁ = sqrt(N · tr((Σ u uᵀ)⁻¹)); 3.0 for a sphere of directions, 3.1 for a hemisphere."""
    a = u.T @ u
    try:
        tr = float(np.trace(np.linalg.inv(a)))
    except np.linalg.LinAlgError:
        return float("inf")
    return float(np.sqrt(len(u) * tr)) if tr > 0 else float("inf")  # round-off on a singular set


def condition(u: FloatArray) -> float:
    w = np.linalg.eigvalsh(u.T @ u)
    return float(w[-1] / w[0]) if w[0] > 0 else float("inf")


def coverage_cells(u: FloatArray, up: FloatArray | None = None) -> IntArray:
    """Count of readings in each of 20 equal-area cells of the hemisphere of approach directions.

    Directions are seed -> tip (−u), folded onto the hemisphere around `up` (default: their mean), so a
    flipped acquisition (Protocol 2) counts on the same map. Four rings of equal area (cos θ steps of 0.25)
    times five sectors.
    """
    d = -np.asarray(u, dtype=float)
    if len(d) == 0:
        return np.zeros(N_CELLS, dtype=np.int64)
    if up is None:
        m = np.abs(d).mean(axis=0) * np.sign(d.sum(axis=0) + 1e-12)
        up = m / max(np.linalg.norm(m), 1e-12)
    up = np.asarray(up, dtype=float)
    ref = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(up, ref)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    c = np.abs(d @ up)
    ring = np.minimum((4 * (1.0 - c)).astype(np.int64), 3)
    az = np.arctan2(d @ e2, d @ e1) % (2 * np.pi)
    sector = np.minimum((az / (2 * np.pi) * 5).astype(np.int64), 4)
    return np.bincount(ring * 5 + sector, minlength=N_CELLS).astype(np.int64)


def covered(cells: IntArray, min_count: int = 5) -> int:
    """Cells with at least `min_count` readings."""
    return int(np.count_nonzero(cells >= min_count))


@dataclass(frozen=True)
class StopRule:
    """design §4 and the study's tested rule: stop when r95, geometry (GDOP < 5 or cond(J) < 20: a narrow
    cone through a skin plane has GDOP ≈ 6 but cond ≈ 16 and is well determined), coverage and model
    consistency all say so."""

    r95_mm: float = 1.0
    max_gdop: float = 5.0
    max_cond: float = 20.0
    min_cells: int = 5
    max_residual_ratio: float = 1.5

    def ready(
        self,
        r95_mm: float,
        gdop_value: float,
        cells_covered: int,
        residual_ratio: float,
        cond_value: float = np.inf,
    ) -> bool:
        return bool(
            r95_mm < self.r95_mm
            and (gdop_value < self.max_gdop or cond_value < self.max_cond)
            and cells_covered >= self.min_cells
            and residual_ratio < self.max_residual_ratio
        )
