"""Square-marker pose from a grey image: detection, corner refinement, IPPE + LM, ambiguity, quality, covariance.

Pipeline per frame (reference/camera-aruco.md §0):
1. Fast detection: ArUco with SUBPIX corners, inside the previous frame's box when the marker was seen
   (1–2 ms instead of 7–12 ms on a full 1280×720 frame), else on the whole frame.
   `minDistanceToBorder = 0`, because the detector otherwise drops a marker whose white plate touches the
   image border (§2.6); the border gate below does that job per corner instead.
2. Refinement: the AprilTag quad fit, run only on a box around the fast corners, minus its 0.5 px
   pixel-centre offset. SUBPIX corners of an L-corner are pulled inwards as blur grows, which reads the
   range 1–6 mm long at 60 cm; the refined corners carry no such bias (§2.4). Large markers are refined
   on a 2× downscaled box to bound the cost. If refinement fails or disagrees, the SUBPIX corners are
   used and the pose is flagged.
3. Pose: IPPE_SQUARE's two candidates, each LM-refined (IPPE alone is poor near frontal views). When the
   two fit about equally well and differ in rotation, the one closer to the previous pose is taken; with
   no recent previous pose the frame is refused rather than risk starting on a flipped pose.
4. Quality gates: reprojection RMS, apparent size, side ratio and convexity, viewing angle, distance of
   the corners to the image border.
5. Covariance: Σ = σ_c² (JᵀJ)⁻¹ with J the corner Jacobian with respect to the pose, σ_c the corner noise.

Marker face frame (what the pose is of): origin at the centre of the black square, x right and y up in
the marker image, z out of the printed face. Poses are face -> camera, lengths in mm.
"""

from __future__ import annotations

import enum
import logging
import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from seedloc.drivers.camera.model import CameraModel
from seedloc.estimator.geometry import rotation_angle, skew

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
U8Array = NDArray[np.uint8]

APRILTAG_OFFSET_PX = 0.5  # AprilTag puts pixel centres at (0.5, 0.5); OpenCV at (0, 0)


class Refine(enum.Enum):
    EDGES = "edges"  # SUBPIX detection, then straight-line fits to the four edges (default)
    APRILTAG = "apriltag"  # SUBPIX detection, then AprilTag quad fit on a box, offset corrected
    SUBPIX = "subpix"  # SUBPIX only (range biased long as blur grows)


@dataclass(frozen=True)
class MarkerSpec:
    """One printed square marker: dictionary, id and the side of the black square in mm."""

    dictionary: int = cv2.aruco.DICT_4X4_50
    marker_id: int = 0
    side_mm: float = 60.0

    def object_points(self) -> FloatArray:
        """Corners in the face frame in detector order TL, TR, BR, BL (as IPPE_SQUARE wants them)."""
        h = self.side_mm / 2.0
        return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


@dataclass(frozen=True)
class QualityGates:
    """Per-frame gates; a pose failing one is REJECTED with the gate's name as the reason."""

    max_rms_px: float = 0.3  # one corner off by about 1.2 px (RMS ≈ 0.25 × the corner error)
    min_side_px: float = 40.0  # below ~35 px pose flips become common
    max_side_ratio: float = 3.0
    max_view_deg: float = 65.0  # angle between the face normal and the line of sight
    min_border_px: float = 5.0
    ambiguity_ratio: float = 0.3  # best/second RMS above this with distinct rotations = ambiguous
    ambiguity_deg: float = 5.0
    max_prior_age_s: float = 0.5  # previous pose older than this does not resolve an ambiguity
    corner_sigma_px: float = 0.02  # floor of the corner noise used for the covariance
    rms_smoothing: float = 0.05  # weight of a new frame in the running mean of RMS² (about 20 frames)
    frontal_deg: float = 10.0  # below this viewing angle the rotation is flagged (weak, noisy)
    frontal_side_px: float = 120.0  # frontal poses of smaller markers get their covariance inflated
    unrefined_sigma_px: float = 0.3  # corner noise assumed when edge refinement failed (SUBPIX corners)


@dataclass(frozen=True)
class Detection:
    """Corners (4, 2) of one marker in image pixels, TL TR BR BL, and how they were refined."""

    marker_id: int
    corners: FloatArray
    refined: bool


@dataclass(frozen=True)
class MarkerPose:
    """The outcome for one marker in one frame. R, t: face -> camera (mm); None when not seen."""

    marker_id: int
    seen: bool
    accepted: bool = False
    R: FloatArray | None = None
    t_mm: FloatArray | None = None
    corners: FloatArray | None = None
    rms_px: float = math.nan
    side_px: float = math.nan
    view_deg: float = math.nan
    border_px: float = math.nan
    reasons: tuple[str, ...] = ()  # why rejected
    flags: tuple[str, ...] = ()  # accepted but worth knowing
    # 6x6 covariance of (δθ, δt): rotation error applied on the left in the camera frame (rad), then the
    # translation (mm), camera frame.
    cov6: FloatArray | None = None


class MarkerDetector:
    """Finds given marker ids in grey frames; remembers where each was for the next frame's box."""

    def __init__(
        self,
        dictionary: int,
        ids: list[int],
        refine: Refine = Refine.EDGES,
        camera: CameraModel | None = None,
    ) -> None:
        self.ids = list(ids)
        self.refine = refine
        self.camera = camera
        d = cv2.aruco.getPredefinedDictionary(dictionary)
        fast = cv2.aruco.DetectorParameters()
        fast.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        fast.minDistanceToBorder = 0
        self._fast = cv2.aruco.ArucoDetector(d, fast)
        fine = cv2.aruco.DetectorParameters()
        fine.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_APRILTAG
        fine.minDistanceToBorder = 0
        self._fine = cv2.aruco.ArucoDetector(d, fine)
        self._last: dict[int, FloatArray] = {}

    def reset(self) -> None:
        self._last.clear()

    def detect(self, gray: U8Array) -> dict[int, Detection]:
        found: dict[int, FloatArray] = {}
        if self._last and all(i in self._last for i in self.ids):
            for mid in self.ids:
                box = _box(self._last[mid], gray.shape, 0.6, 24)
                got = self._detect_fast(gray, box)
                if mid in got:
                    found[mid] = got[mid]
        if len(found) < len(self.ids):
            found = self._detect_fast(gray, (0, 0, gray.shape[1], gray.shape[0]))
        self._last = dict(found)
        out = {}
        for mid, c in found.items():
            refined = None
            if self.refine is Refine.APRILTAG:
                refined = self._refine(gray, mid, c)
            elif self.refine is Refine.EDGES:
                refined = refine_edges(gray, c, self.camera)
            out[mid] = Detection(mid, refined if refined is not None else c, refined is not None)
        return out

    def _detect_fast(self, gray: U8Array, box: tuple[int, int, int, int]) -> dict[int, FloatArray]:
        x0, y0, x1, y1 = box
        corners, ids, _ = self._fast.detectMarkers(gray[y0:y1, x0:x1])
        out: dict[int, FloatArray] = {}
        if ids is None or len(ids) == 0:
            return out
        for c, raw_id in zip(corners, np.asarray(ids).reshape(-1), strict=True):
            mid = int(raw_id)
            if mid in self.ids and mid not in out:  # a duplicate id (a second print) is ignored
                out[mid] = c.reshape(4, 2).astype(np.float64) + (x0, y0)
        return out

    def _refine(self, gray: U8Array, mid: int, coarse: FloatArray) -> FloatArray | None:
        x0, y0, x1, y1 = _box(coarse, gray.shape, 0.4, 12)
        side = _mean_side(coarse)
        # Big markers: a 2× smaller box costs a quarter (the quad fit grows faster than the area) and
        # still leaves > 80 px a side. The box is cropped to even sizes so the halving is exact.
        scale = 2 if side > 160 else 1
        x1, y1 = x0 + (x1 - x0) // scale * scale, y0 + (y1 - y0) // scale * scale
        roi: U8Array = gray[y0:y1, x0:x1]
        if scale == 2:
            half = cv2.resize(roi, ((x1 - x0) // 2, (y1 - y0) // 2), interpolation=cv2.INTER_AREA)
            roi = np.asarray(half, dtype=np.uint8)
        corners, ids, _ = self._fine.detectMarkers(roi)
        if ids is None or len(ids) == 0:
            return None
        for c, i in zip(corners, np.asarray(ids).reshape(-1), strict=True):
            if int(i) != mid:
                continue
            pts = c.reshape(4, 2).astype(np.float64) - APRILTAG_OFFSET_PX
            # A pixel centre of the 2× box at i sits at 2i + 0.5 in the full image.
            pts = pts * scale + (scale - 1) * 0.5 + (x0, y0)
            if np.max(np.linalg.norm(pts - coarse, axis=1)) > max(2.0, 0.03 * side):
                log.debug(
                    "marker %d: refined corners disagree with the fast ones; keeping the fast ones", mid
                )
                return None
            return pts
        return None


def refine_edges(gray: U8Array, coarse: FloatArray, camera: CameraModel | None) -> FloatArray | None:
    """Corners as intersections of lines fitted to the four outer edges of the black square.

    Each edge is sampled along its middle 60 % (clear of the rounded corner that biases SUBPIX), and at
    every sample the 50 % crossing between the ink and paper levels is found on a profile across the edge.
    A straight edge blurred by a symmetric PSF crosses 50 % exactly at the edge, whatever the blur. Lines
    are fitted to the undistorted points (edges are straight only without lens distortion) and their
    intersections distorted back to pixels. None if an edge cannot be measured.
    """
    side = _mean_side(coarse)
    module = side / 6.0  # 4x4 bits + border; for other sizes still well inside the black border
    half = float(np.clip(0.35 * module, 1.5, 4.0))
    offsets = np.linspace(-half, half, round(half / 0.25) * 2 + 1)
    lines = []
    for i in range(4):
        line = _edge_line(gray, coarse[i], coarse[(i + 1) % 4], offsets, camera)
        if line is None:
            return None
        lines.append(line)
    out = _corners_of(lines, camera)
    if out is None or np.max(np.linalg.norm(out - coarse, axis=1)) > max(2.0, 0.03 * side):
        return None
    return out


def _edge_line(
    gray: U8Array, a: FloatArray, b: FloatArray, offsets: FloatArray, camera: CameraModel | None
) -> FloatArray | None:
    """The line through the edge from corner a to corner b (undistorted, normalised when a camera is
    given, else pixels), measured on profiles across it at `offsets` (px); None if it cannot be measured."""
    h, w = gray.shape
    d = b - a
    length = float(np.linalg.norm(d))
    if length < 8:
        return None
    d /= length
    normal = np.array([d[1], -d[0]])  # outward for TL, TR, BR, BL order with y down
    n_samples = int(np.clip(0.8 * length, 8, 160))
    s = np.linspace(0.2, 0.8, n_samples) * length
    base = a + s[:, None] * d
    # Two passes: the 50 % level is only unbiased when the profile is centred on the edge, and the
    # coarse corners sit inside it by up to half a pixel as blur grows, so re-centre and measure again.
    good = np.ones(len(base), bool)
    for _ in range(4):
        pts = base[:, None, :] + offsets[None, :, None] * normal
        if (
            pts[..., 0].min() < 0
            or pts[..., 1].min() < 0
            or pts[..., 0].max() > w - 1
            or pts[..., 1].max() > h - 1
        ):
            return None
        o, ok = _crossings(gray, pts, offsets)
        good &= ok
        base = base + o[:, None] * normal
    edge = base[good]
    if len(edge) < 6:
        return None
    if camera is not None:
        edge = camera.undistort_to_normalized(edge)
    return _fit_line(edge)


def _corners_of(lines: list[FloatArray], camera: CameraModel | None) -> FloatArray | None:
    """Corners (4, 2) in pixels where consecutive edge lines meet (lines in the frame `_edge_line` gives);
    None when two are parallel."""
    corners = []
    for i in range(4):
        # Corner i is where edge i-1 (into it) meets edge i (out of it).
        x = np.cross(lines[i - 1], lines[i])
        if abs(x[2]) < 1e-12:
            return None
        corners.append(x[:2] / x[2])
    out = np.asarray(corners)
    if camera is not None:
        pts3 = np.c_[out, np.ones(4)]
        px, _ = cv2.projectPoints(pts3.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), camera.K, camera.dist)
        out = px.reshape(4, 2).astype(np.float64)
    return out


def _crossings(gray: U8Array, pts: FloatArray, offsets: FloatArray) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Edge offset on each profile (rows of pts, dark side first), and which profiles are usable.

    The offset comes from the area under the profile: a step from lo to hi at e on [-L, L] has area
    lo (e + L) + hi (L - e). Unlike a threshold crossing between interpolated samples, the area of a
    pixel-sampled edge does not depend on where the edge falls within a pixel (which otherwise biases
    axis-aligned edges by up to 0.15 px), and it averages the noise of the whole profile.
    """
    prof = cv2.remap(gray, pts[..., 0].astype(np.float32), pts[..., 1].astype(np.float32), cv2.INTER_LINEAR)
    prof = prof.astype(np.float64)
    k = max(2, len(offsets) // 5)
    lo, hi = prof[:, :k].mean(axis=1), prof[:, -k:].mean(axis=1)
    half = float(offsets[-1])
    area = np.trapezoid(prof, offsets, axis=1)
    contrast = hi - lo
    ok = contrast > 20.0
    e = (half * (lo + hi) - area) / np.where(ok, contrast, 1.0)
    ok &= np.abs(e) < half
    return np.where(ok, e, 0.0), ok


def _fit_line(pts: FloatArray) -> FloatArray | None:
    """Homogeneous line (a, b, c), a x + b y + c = 0, by total least squares with one outlier pass."""
    keep = np.ones(len(pts), bool)
    line = None
    for _ in range(2):
        p = pts[keep]
        if len(p) < 6:
            return None
        mean = p.mean(axis=0)
        _, _, vt = np.linalg.svd(p - mean, full_matrices=False)
        normal = vt[1]
        line = np.array([normal[0], normal[1], -float(normal @ mean)])
        r = pts @ normal + line[2]
        mad = float(np.median(np.abs(r[keep] - np.median(r[keep])))) + 1e-12
        keep = np.abs(r) < 4.0 * 1.4826 * mad + 1e-9
    return line


class PoseTracker:
    """Pose of one marker across frames: keeps the previous accepted pose to resolve ambiguity."""

    def __init__(self, spec: MarkerSpec, camera: CameraModel, gates: QualityGates = QualityGates()) -> None:
        self.spec = spec
        self.camera = camera
        self.gates = gates
        self._obj = spec.object_points()
        self._prior: tuple[FloatArray, int] | None = None  # (R, t_ns)
        self._rms2: float | None = None  # running mean of accepted frames' RMS², px²

    def reset(self) -> None:
        self._prior = None
        self._rms2 = None

    def update(self, detection: Detection | None, t_ns: int) -> MarkerPose:
        """The pose of this frame's detection (None: not seen), gated; an accepted one becomes the prior."""
        mid = self.spec.marker_id
        if detection is None:
            return MarkerPose(mid, seen=False)
        g = self.gates
        c = detection.corners
        flags: list[str] = [] if detection.refined else ["unrefined"]
        side_px, border_px, reasons = self._outline_gates(c)
        cands = self._candidates(c)
        if not cands:
            return MarkerPose(
                mid, seen=True, corners=c, side_px=side_px, border_px=border_px, reasons=("pnp",)
            )
        r_best, t_best, e_best = self._choose(cands, t_ns, flags, reasons)
        view_deg = _view_angle_deg(r_best, t_best)
        if view_deg > g.max_view_deg:
            reasons.append("edge-on")
        if e_best > g.max_rms_px:
            reasons.append("reprojection")
        if view_deg < g.frontal_deg:
            flags.append("frontal")
        cov6, rms2 = self._noise_and_covariance(r_best, t_best, e_best, detection.refined, view_deg, side_px)
        accepted = not reasons
        if accepted:
            self._prior = (r_best, t_ns)
            self._rms2 = rms2
        return MarkerPose(
            mid,
            seen=True,
            accepted=accepted,
            R=r_best,
            t_mm=t_best,
            corners=c,
            rms_px=e_best,
            side_px=side_px,
            view_deg=view_deg,
            border_px=border_px,
            reasons=tuple(reasons),
            flags=tuple(flags),
            cov6=cov6,
        )

    def _outline_gates(self, c: FloatArray) -> tuple[float, float, list[str]]:
        """Mean side (px), distance to the image border (px), and the gates the corners alone fail."""
        g = self.gates
        w, h = self.camera.size
        reasons: list[str] = []
        sides = np.linalg.norm(c - np.roll(c, -1, axis=0), axis=1)
        side_px = float(sides.mean())
        border_px = float(min(c[:, 0].min(), c[:, 1].min(), (w - 1) - c[:, 0].max(), (h - 1) - c[:, 1].max()))
        if side_px < g.min_side_px:
            reasons.append("small")
        if sides.max() > g.max_side_ratio * max(sides.min(), 1e-9) or not cv2.isContourConvex(
            c.astype(np.float32).reshape(-1, 1, 2)
        ):
            reasons.append("shape")
        if border_px < g.min_border_px:
            reasons.append("border")
        return side_px, border_px, reasons

    def _choose(
        self,
        cands: list[tuple[FloatArray, FloatArray, float]],
        t_ns: int,
        flags: list[str],
        reasons: list[str],
    ) -> tuple[FloatArray, FloatArray, float]:
        """The candidate (R, t, rms) to keep: the best fit, unless the two differ in rotation and a recent
        previous pose picks between them ("ambiguity-resolved" in `flags`); two that fit about as well with
        no recent previous pose put "ambiguous" in `reasons`."""
        g = self.gates
        if len(cands) < 2:
            return cands[0]
        r_best, _, e_best = cands[0]
        r2, _, e2 = cands[1]
        distinct = math.degrees(float(rotation_angle(r_best, r2))) > g.ambiguity_deg
        ambiguous = distinct and e_best / max(e2, 1e-12) > g.ambiguity_ratio
        prior = self._prior
        if prior is not None and (t_ns - prior[1]) * 1e-9 > g.max_prior_age_s:
            prior = None
        if distinct and prior is not None:
            # A hand-held probe cannot turn by the angle between the two solutions in one frame, so
            # any candidate that fits as well as this track's corner noise allows is judged by the
            # previous pose first: under noise the wrong one often fits better even by a factor of
            # three. A candidate fitting far worse than the track's usual RMS is not plausible, so a
            # track that started flipped is put right as soon as the image says so clearly.
            limit = g.max_rms_px
            if self._rms2 is not None:
                limit = min(limit, max(3.0 * math.sqrt(self._rms2), 3.0 * g.corner_sigma_px))
            plausible = [k for k in cands if k[2] <= limit] or cands[:1]
            pick = min(plausible, key=lambda k: float(rotation_angle(k[0], prior[0])))
            if pick is not cands[0] or ambiguous:
                flags.append("ambiguity-resolved")
            return pick
        if ambiguous:
            reasons.append("ambiguous")
        return cands[0]

    def _noise_and_covariance(
        self, r: FloatArray, t: FloatArray, rms_px: float, refined: bool, view_deg: float, side_px: float
    ) -> tuple[FloatArray, float]:
        """The pose's 6×6 covariance, and the running mean of RMS² (px²) it assumed (kept if accepted)."""
        g = self.gates
        # Corner noise from the residuals. rms is per corner (2-D), so with 8 residuals and 6 unknowns
        # E[rms²] = (8 - 6) σ² / 4 = σ²/2. One frame's RMS has only 2 degrees of freedom, so it is
        # averaged over recent accepted frames.
        a = g.rms_smoothing
        rms2 = rms_px**2 if self._rms2 is None else (1 - a) * self._rms2 + a * rms_px**2
        sigma_c = max(g.corner_sigma_px, math.sqrt(2.0 * rms2))
        if not refined:
            # SUBPIX corners carry a blur-dependent inward bias (0.1-0.6 px) the residuals cannot show.
            sigma_c = max(sigma_c, g.unrefined_sigma_px)
        cov6 = self._covariance(r, t, sigma_c)
        if view_deg < g.frontal_deg:
            # Near frontal views the two IPPE minima merge and the error is far from the linear model for
            # small markers: measured rotation NEES 9 (of 3) at 69 px a side, 3 at 137 px; the translation
            # stays near 3. Inflate the rotation rows and columns accordingly.
            s = np.r_[np.full(3, max(1.0, g.frontal_side_px / side_px)), np.ones(3)]
            cov6 = cov6 * np.outer(s, s)
        return cov6, rms2

    def _candidates(self, corners: FloatArray) -> list[tuple[FloatArray, FloatArray, float]]:
        img = corners.reshape(4, 1, 2).astype(np.float64)
        k, d = self.camera.K, self.camera.dist
        try:
            n, rvecs, tvecs, _ = cv2.solvePnPGeneric(self._obj, img, k, d, flags=cv2.SOLVEPNP_IPPE_SQUARE)
        except cv2.error as exc:
            log.debug("IPPE failed: %s", exc)
            return []
        out = []
        for i in range(int(n)):
            rvec, tvec = cv2.solvePnPRefineLM(self._obj, img, k, d, rvecs[i].copy(), tvecs[i].copy())
            proj, _ = cv2.projectPoints(self._obj, rvec, tvec, k, d)
            rms = float(np.sqrt(np.mean(np.sum((proj.reshape(4, 2) - corners) ** 2, axis=1))))
            r, _ = cv2.Rodrigues(rvec)
            if tvec.reshape(3)[2] > 0:
                out.append((np.asarray(r, float), tvec.reshape(3).astype(float), rms))
        out.sort(key=lambda k: k[2])
        return out

    def _covariance(self, r: FloatArray, t: FloatArray, sigma_c: float) -> FloatArray:
        rvec, _ = cv2.Rodrigues(r)
        _, jac = cv2.projectPoints(self._obj, rvec, t.reshape(3, 1), self.camera.K, self.camera.dist)
        j = np.asarray(jac[:, :6], float)  # d(corners) / d(rvec, tvec)
        info = j.T @ j
        try:
            cov_rt = sigma_c**2 * np.linalg.inv(info)
        except np.linalg.LinAlgError:
            return np.diag([1.0, 1.0, 1.0, 1e6, 1e6, 1e6])
        # rvec perturbation -> left rotation perturbation: δθ = J_l(rvec) δrvec.
        a = np.zeros((6, 6))
        a[:3, :3] = _left_jacobian(np.asarray(rvec, dtype=float).reshape(3))
        a[3:, 3:] = np.eye(3)
        return np.asarray(a @ cov_rt @ a.T)


def _left_jacobian(v: FloatArray) -> FloatArray:
    th = float(np.linalg.norm(v))
    k = skew(v)
    if th < 1e-8:
        return np.eye(3) + 0.5 * k
    return np.asarray(np.eye(3) + (1 - math.cos(th)) / th**2 * k + (th - math.sin(th)) / th**3 * (k @ k))


def _view_angle_deg(r: FloatArray, t: FloatArray) -> float:
    """Angle between the face normal and the direction from the marker to the camera."""
    n = r[:, 2]
    to_cam = -t / max(float(np.linalg.norm(t)), 1e-12)
    return math.degrees(math.acos(max(-1.0, min(1.0, float(n @ to_cam)))))


def _mean_side(c: FloatArray) -> float:
    return float(np.linalg.norm(c - np.roll(c, -1, axis=0), axis=1).mean())


def _box(c: FloatArray, shape: tuple[int, ...], grow: float, min_pad: int) -> tuple[int, int, int, int]:
    h, w = shape[:2]
    lo, hi = c.min(axis=0), c.max(axis=0)
    pad = np.maximum((hi - lo) * grow / 2, min_pad)
    x0, y0 = np.floor(lo - pad).astype(int)
    x1, y1 = np.ceil(hi + pad).astype(int) + 1
    return max(int(x0), 0), max(int(y0), 0), min(int(x1), w), min(int(y1), h)


@dataclass(frozen=True)
class Transform:
    """A rigid transform x_out = R x_in + t (mm) with a 6x6 covariance of (left δθ, δt) in the out frame."""

    R: FloatArray
    t: FloatArray
    cov6: FloatArray = field(default_factory=lambda: np.zeros((6, 6)))

    def compose(self, other: Transform) -> Transform:
        """self ∘ other (apply other first). Covariances are combined to first order, assumed independent."""
        r = self.R @ other.R
        t = self.R @ other.t + self.t
        # Perturb self: δθ_a, δt_a in the out frame; perturb other: δθ_b, δt_b in the middle frame.
        # δθ = δθ_a + R_a δθ_b; δt = δt_a + [-(R_a t_b)]× δθ_a + R_a δt_b.
        ja = np.zeros((6, 6))
        ja[:3, :3] = np.eye(3)
        ja[3:, :3] = -skew(self.R @ other.t)
        ja[3:, 3:] = np.eye(3)
        jb = np.zeros((6, 6))
        jb[:3, :3] = self.R
        jb[3:, 3:] = self.R
        cov = ja @ self.cov6 @ ja.T + jb @ other.cov6 @ jb.T
        return Transform(r, t, cov)

    def inverse(self) -> Transform:
        """x_in = Rᵀ x_out - Rᵀ t. δθ_inv = -Rᵀ δθ; δt_inv = -Rᵀ([t]× δθ + δt) to first order."""
        rt = self.R.T
        j = np.zeros((6, 6))
        j[:3, :3] = -rt
        j[3:, :3] = -rt @ skew(self.t)
        j[3:, 3:] = -rt
        return Transform(rt, -rt @ self.t, j @ self.cov6 @ j.T)


# The probe-marker frame of the scene and the estimator has z along the probe axis, towards the tip and
# the seed, i.e. away from the camera; the printed face's z points towards the camera. The probe frame is
# the face frame turned 180° about its x axis (same origin): x_probe = x_face, y_probe = -y_face,
# z_probe = -z_face. So a tip 150 mm "ahead" of the marker (+z probe) lies 150 mm behind the printed face.
PROBE_IN_FACE = Transform(np.diag([1.0, -1.0, -1.0]), np.zeros(3))
# A patient-fixed reference marker lies flat, face up towards the camera: its frame is the face frame.
REFERENCE_IN_FACE = Transform(np.eye(3), np.zeros(3))
