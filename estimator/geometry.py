"""Rotations, quaternions (scalar-first, w x y z), rigid registration, rotation means.

Every function accepts a single item or a stack along the first axis where it says so. Quaternions are
normalised on input where it matters; a zero quaternion is a caller error and raises ValueError.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


def normalize_quat(q_wxyz: ArrayLike) -> FloatArray:
    """Unit quaternion(s); raises ValueError on a zero or non-finite quaternion."""
    q = np.asarray(q_wxyz, dtype=float)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if not np.all(np.isfinite(n)) or np.any(n < 1e-12):
        raise ValueError("quaternion has zero or non-finite norm")
    return np.asarray(q / n)


def quat_to_matrix(q_wxyz: ArrayLike) -> FloatArray:
    """Rotation matrix (..., 3, 3) from quaternion(s) (..., 4)."""
    q = normalize_quat(q_wxyz)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    r = np.empty(q.shape[:-1] + (3, 3))
    r[..., 0, 0] = 1 - 2 * (y * y + z * z)
    r[..., 0, 1] = 2 * (x * y - w * z)
    r[..., 0, 2] = 2 * (x * z + w * y)
    r[..., 1, 0] = 2 * (x * y + w * z)
    r[..., 1, 1] = 1 - 2 * (x * x + z * z)
    r[..., 1, 2] = 2 * (y * z - w * x)
    r[..., 2, 0] = 2 * (x * z - w * y)
    r[..., 2, 1] = 2 * (y * z + w * x)
    r[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def quat_to_matrix_one(q_wxyz: ArrayLike) -> FloatArray:
    """quat_to_matrix for a single quaternion, in plain float arithmetic (about 20× faster than the
    vectorised form on one item; the live path converts one pose at a time)."""
    w, x, y, z = (float(v) for v in np.asarray(q_wxyz, dtype=float).reshape(4))
    n = (w * w + x * x + y * y + z * z) ** 0.5
    if not (1e-12 < n < float("inf")):  # also false for NaN
        raise ValueError("quaternion has zero or non-finite norm")
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat(r: ArrayLike) -> FloatArray:
    """Quaternion(s) (..., 4), w >= 0, from rotation matrix (..., 3, 3) (Shepperd's method)."""
    m = np.asarray(r, dtype=float)
    flat = m.reshape(-1, 3, 3)
    out = np.empty((flat.shape[0], 4))
    for i, a in enumerate(flat):
        tr = a[0, 0] + a[1, 1] + a[2, 2]
        if tr > 0:
            s = 2.0 * np.sqrt(tr + 1.0)
            q = [0.25 * s, (a[2, 1] - a[1, 2]) / s, (a[0, 2] - a[2, 0]) / s, (a[1, 0] - a[0, 1]) / s]
        elif a[0, 0] > a[1, 1] and a[0, 0] > a[2, 2]:
            s = 2.0 * np.sqrt(1.0 + a[0, 0] - a[1, 1] - a[2, 2])
            q = [(a[2, 1] - a[1, 2]) / s, 0.25 * s, (a[0, 1] + a[1, 0]) / s, (a[0, 2] + a[2, 0]) / s]
        elif a[1, 1] > a[2, 2]:
            s = 2.0 * np.sqrt(1.0 + a[1, 1] - a[0, 0] - a[2, 2])
            q = [(a[0, 2] - a[2, 0]) / s, (a[0, 1] + a[1, 0]) / s, 0.25 * s, (a[1, 2] + a[2, 1]) / s]
        else:
            s = 2.0 * np.sqrt(1.0 + a[2, 2] - a[0, 0] - a[1, 1])
            q = [(a[1, 0] - a[0, 1]) / s, (a[0, 2] + a[2, 0]) / s, (a[1, 2] + a[2, 1]) / s, 0.25 * s]
        qa = np.asarray(q)
        qa /= np.linalg.norm(qa)
        out[i] = qa if qa[0] >= 0 else -qa
    return out.reshape(m.shape[:-2] + (4,))


def quat_multiply(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """Hamilton product a * b (rotation b first, then a)."""
    qa, qb = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    w1, x1, y1, z1 = np.moveaxis(qa, -1, 0)
    w2, x2, y2, z2 = np.moveaxis(qb, -1, 0)
    return np.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=-1,
    )


def quat_multiply_one(a: Sequence[float], b: Sequence[float]) -> tuple[float, float, float, float]:
    """quat_multiply for one pair, in plain float arithmetic (a driver converts one pose at a time)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def relative_pose(
    q_ref: Sequence[float], p_ref: Sequence[float], q: Sequence[float], t: Sequence[float]
) -> tuple[tuple[float, float, float, float], tuple[float, float, float]]:
    """Pose marker -> reference (w >= 0, mm) from marker -> tracker and reference -> tracker."""
    conj = (q_ref[0], -q_ref[1], -q_ref[2], -q_ref[3])
    q_rel = quat_multiply_one(conj, q)
    if q_rel[0] < 0:
        q_rel = (-q_rel[0], -q_rel[1], -q_rel[2], -q_rel[3])
    d = (0.0, t[0] - p_ref[0], t[1] - p_ref[1], t[2] - p_ref[2])
    v = quat_multiply_one(quat_multiply_one(conj, d), q_ref)
    return q_rel, (v[1], v[2], v[3])


def skew(v: ArrayLike) -> FloatArray:
    """[v]x for v (..., 3): skew(v) @ w == cross(v, w)."""
    a = np.asarray(v, dtype=float)
    z = np.zeros(a.shape[:-1])
    return np.stack(
        [
            np.stack([z, -a[..., 2], a[..., 1]], axis=-1),
            np.stack([a[..., 2], z, -a[..., 0]], axis=-1),
            np.stack([-a[..., 1], a[..., 0], z], axis=-1),
        ],
        axis=-2,
    )


def rotvec_to_matrix(v: ArrayLike) -> FloatArray:
    """Rodrigues: rotation matrix (..., 3, 3) of rotation vector(s) (..., 3) in radians."""
    a = np.asarray(v, dtype=float)
    theta = np.linalg.norm(a, axis=-1)[..., None, None]
    k = skew(a)
    small = theta < 1e-8
    th = np.where(small, 1.0, theta)
    s = np.where(small, 1.0, np.sin(th) / th)
    c = np.where(small, 0.5, (1 - np.cos(th)) / (th * th))
    eye = np.broadcast_to(np.eye(3), k.shape)
    return np.asarray(eye + s * k + c * (k @ k))


def matrix_to_rotvec(r: ArrayLike) -> FloatArray:
    """Rotation vector (..., 3) of rotation matrix (..., 3, 3); exact near 0 and robust near pi."""
    m = np.asarray(r, dtype=float)
    q = matrix_to_quat(m)
    w = np.clip(q[..., 0], -1.0, 1.0)
    vec = q[..., 1:]
    s = np.linalg.norm(vec, axis=-1)
    angle = 2 * np.arctan2(s, w)
    scale = np.where(s < 1e-12, 2.0, angle / np.where(s < 1e-12, 1.0, s))
    return np.asarray(vec * scale[..., None])


def rotation_angle(r_a: ArrayLike, r_b: ArrayLike) -> FloatArray:
    """Geodesic angle (rad) between rotations."""
    rel = np.swapaxes(np.asarray(r_a, dtype=float), -1, -2) @ np.asarray(r_b, dtype=float)
    c = (np.trace(rel, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.asarray(np.arccos(np.clip(c, -1.0, 1.0)))


def register_rigid(
    x: ArrayLike, y: ArrayLike, weights: ArrayLike | None = None
) -> tuple[FloatArray, FloatArray]:
    """Least-squares R, t with y ≈ R x + t (Arun/Umeyama, with the reflection fix).

    x, y: (N, 3) corresponding points, N >= 3 and not collinear.
    """
    xa, ya = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if xa.shape != ya.shape or xa.ndim != 2 or xa.shape[1] != 3 or xa.shape[0] < 3:
        raise ValueError("register_rigid needs two (N, 3) arrays with N >= 3")
    w = np.ones(len(xa)) if weights is None else np.asarray(weights, dtype=float)
    w = w / w.sum()
    mx, my = w @ xa, w @ ya
    h = ((ya - my) * w[:, None]).T @ (xa - mx)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(u) * np.linalg.det(vt))
    s = np.diag([1.0, 1.0, d if d != 0 else 1.0])
    r = u @ s @ vt
    return r, my - r @ mx


def project_to_so3(m: ArrayLike) -> FloatArray:
    u, _, vt = np.linalg.svd(np.asarray(m, dtype=float))
    return np.asarray(u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt)


def chordal_mean(rotations: ArrayLike, weights: ArrayLike | None = None) -> FloatArray:
    """Closed-form chordal L2 mean of rotations (N, 3, 3) (Hartley et al. 2013)."""
    rs = np.asarray(rotations, dtype=float)
    w = np.ones(len(rs)) if weights is None else np.asarray(weights, dtype=float)
    return project_to_so3(np.einsum("n,nij->ij", w, rs))


def l1_rotation_mean(rotations: ArrayLike, iterations: int = 50, tol_rad: float = 1e-10) -> FloatArray:
    """Geodesic L1 mean by Weiszfeld iteration from the chordal mean: robust to outlier rotations."""
    rs = np.asarray(rotations, dtype=float)
    r = chordal_mean(rs)
    for _ in range(iterations):
        logs = matrix_to_rotvec(np.swapaxes(r, -1, -2)[None] @ rs)
        norms = np.linalg.norm(logs, axis=-1)
        w = 1.0 / np.maximum(norms, 1e-9)
        step = (w[:, None] * logs).sum(axis=0) / w.sum()
        r = r @ rotvec_to_matrix(step)
        if np.linalg.norm(step) < tol_rad:
            break
    return r
