"""The emulated world: a seed, a probe moving through an acquisition protocol, and sensor models.

Everything is a pure function of scene time t (seconds from the start of the acquisition) and of the
scene's RNG seed, so separate emulators (tracker, probe, camera), the offline simulator and the tests all
agree on one truth. Sensor noise for sample k of a stream is drawn from a counter-based generator keyed by
(rng_seed, stream, k // block), so sample k is the same whether drawn alone or in bulk.

Frames: the *local* frame has the seed (at rest) at its origin and +z pointing to the side the probe
comes from ("above"); `R_local_to_tracker`, `p_local_to_tracker_mm` place it in the tracker frame (an
optical tracker about 1.5 m away, or a camera about 40 cm away). Poses are marker -> tracker; the tip is
fixed in the marker frame, about 150 mm along marker +z, and the probe axis (marker +z) points at the seed
with a smooth tilt and a slow roll.

Not modelled: magnetic distortion, time-correlated distance noise, marker occlusion patterns.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from seedloc.estimator.samples import DistanceSample, PoseSample, PoseStatus

FloatArray = NDArray[np.float64]
_BLOCK = 256
_STREAM_DISTANCE = 1
_STREAM_POSE = {"probe": 2, "reference": 3, "pointer": 4}
_STREAM_MISC = 9


@dataclass(frozen=True)
class DistanceModel:
    """The seed probe: d = (1 + scale)·r + bias + N(0, sigma²); no reading beyond range_mm."""

    sigma_mm: float = 0.5
    bias_mm: float = 0.0
    scale: float = 0.0
    range_mm: float = 50.0
    rate_hz: float = 45.0
    latency_s: float = 0.0  # stamped this late on the host clock


@dataclass(frozen=True)
class TrackerModel:
    """Pose noise of the tracker or camera, in the tracker frame (camera: z is the depth axis)."""

    sigma_p_mm: tuple[float, float, float] = (0.1, 0.1, 0.1)
    sigma_r_deg: float = 0.05
    rate_hz: float = 60.0
    missing_fraction: float = 0.005
    outlier_fraction: float = 0.0
    outlier_mm: tuple[float, float] = (5.0, 100.0)
    latency_s: float = 0.0

    @property
    def cov_p_mm2(self) -> FloatArray:
        return np.diag(np.square(self.sigma_p_mm))

    @property
    def cov_r_rad2(self) -> FloatArray:
        return np.eye(3) * np.deg2rad(self.sigma_r_deg) ** 2


OPTICAL = TrackerModel()
CAMERA = TrackerModel(
    sigma_p_mm=(0.8, 0.8, 2.5), sigma_r_deg=1.0, rate_hz=15.0, missing_fraction=0.01, outlier_fraction=0.10
)


@dataclass(frozen=True)
class Motion:
    """How the probe moves.

    protocol: "p1" (around the seed from above), "p2" (p1 above, then flipped below), "updown" (towards
    and away from the seed along the line of sight, for temporal calibration).
    region: "hemisphere" (ranges range_min..range_max, polar angle <= max_polar_deg) or "skin" (tip on the
    plane z = depth_mm, ranges <= range_max).
    """

    protocol: str = "p1"
    duration_s: float = 120.0
    speed_mm_s: float = 35.0
    region: str = "hemisphere"
    range_min_mm: float = 10.0
    range_max_mm: float = 50.0
    max_polar_deg: float = 80.0
    depth_mm: float = 30.0
    tilt_deg: float = 20.0
    roll_deg_s: float = 6.0


@dataclass(frozen=True)
class SeedMotion:
    """Seed displacement in the local frame: a drift over [drift_from_s, drift_to_s], then optionally a step
    (tissue pushed)."""

    drift_mm_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    drift_from_s: float = 0.0
    drift_to_s: float = float("inf")
    step_at_s: float | None = None
    step_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Scene:
    """One emulated acquisition. Construct directly or through `SCENARIOS`."""

    rng_seed: int = 0
    motion: Motion = field(default_factory=Motion)
    distance: DistanceModel = field(default_factory=DistanceModel)
    tracker: TrackerModel = OPTICAL
    tip_in_marker_mm: tuple[float, float, float] = (5.0, -8.0, 150.0)
    R_local_to_tracker: tuple[tuple[float, float, float], ...] = ((1, 0, 0), (0, 1, 0), (0, 0, 1))
    p_local_to_tracker_mm: tuple[float, float, float] = (60.0, -110.0, -1450.0)
    seed_motion: SeedMotion = field(default_factory=SeedMotion)
    # A patient-fixed reference marker, static in the tracker frame (its pose in the local frame).
    reference_in_local_mm: tuple[float, float, float] = (80.0, 60.0, 20.0)
    # A second tool of the same tracker, a pointer the surgeon navigates to the seed (design §5.4).
    pointer_tip_in_marker_mm: tuple[float, float, float] = (0.0, 0.0, 120.0)

    # ----- truth -------------------------------------------------------------------------------------
    @property
    def seed_mm(self) -> FloatArray:
        """Seed at rest, tracker frame."""
        return np.asarray(self.p_local_to_tracker_mm, dtype=float)

    def seed_at(self, t_s: float | FloatArray) -> FloatArray:
        """Seed position (tracker frame) at scene time(s); shape (3,) or (N, 3)."""
        t = np.asarray(t_s, dtype=float)
        sm = self.seed_motion
        moving = np.clip(t, sm.drift_from_s, sm.drift_to_s) - sm.drift_from_s
        local = moving[..., None] * np.asarray(sm.drift_mm_s)
        if sm.step_at_s is not None:
            local = local + (t[..., None] >= sm.step_at_s) * np.asarray(sm.step_mm)
        return np.asarray(local @ self._R_lt.T + self.seed_mm)

    def tip_at(self, t_s: float | FloatArray) -> FloatArray:
        """True tip position in the tracker frame."""
        return np.asarray(self._path.tip_local(np.asarray(t_s, dtype=float)) @ self._R_lt.T + self.seed_mm)

    def pose_at(self, t_s: float | FloatArray) -> tuple[FloatArray, FloatArray]:
        """True marker -> tracker pose: R (..., 3, 3), p_mm (..., 3)."""
        t = np.asarray(t_s, dtype=float)
        aim = (self.seed_at(t) - self.seed_mm) @ self._R_lt  # the probe is aimed at where the seed is now
        r_local, q_local = self._path.pose_local(t, aim)
        r = self._R_lt @ r_local
        tip = q_local @ self._R_lt.T + self.seed_mm
        p = tip - r @ np.asarray(self.tip_in_marker_mm)
        return r, p

    def pointer_tip_at(self, t_s: float | FloatArray) -> FloatArray:
        """True pointer tip (tracker frame): the emulated surgeon brings it in towards the seed and back out,
        90 mm → 12 mm → 90 mm every 30 s, along an approach from above that turns slowly."""
        t = np.asarray(t_s, dtype=float)
        d = 51.0 + 39.0 * np.cos(2 * np.pi * t / 30.0)
        az = 0.4 + 0.6 * np.sin(2 * np.pi * t / 47.0)
        el = np.deg2rad(50.0 + 10.0 * np.sin(2 * np.pi * t / 37.0))
        u_local = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)
        return np.asarray(self.seed_at(t) + d[..., None] * (u_local @ self._R_lt.T))

    def pointer_pose_at(self, t_s: float | FloatArray) -> tuple[FloatArray, FloatArray]:
        """True pointer marker -> tracker pose: marker +z along the pointer, which is held 5–11° off the
        line to the seed (its `ahead` angle), turning about it."""
        t = np.asarray(t_s, dtype=float)
        tip = self.pointer_tip_at(t)
        los = _unit(self.seed_at(t) - tip)
        ref = np.where(np.abs(los[..., 2:3]) < 0.9, np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]))
        e1 = _unit(np.cross(ref, los))
        e2 = np.cross(los, e1)
        off = np.deg2rad(8.0 + 3.0 * np.sin(2 * np.pi * t / 13.0))
        turn = 2 * np.pi * t / 11.0
        axis = np.cos(off)[..., None] * los + np.sin(off)[..., None] * (
            np.cos(turn)[..., None] * e1 + np.sin(turn)[..., None] * e2
        )
        x0 = _unit(np.cross(np.where(np.abs(axis[..., 2:3]) < 0.9, [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]), axis))
        r = np.stack([x0, np.cross(axis, x0), axis], axis=-1)
        p = tip - r @ np.asarray(self.pointer_tip_in_marker_mm)
        return r, p

    def true_range(self, t_s: float | FloatArray) -> FloatArray:
        return np.asarray(np.linalg.norm(self.seed_at(t_s) - self.tip_at(t_s), axis=-1))

    def reference_pose(self) -> tuple[FloatArray, FloatArray]:
        """True pose of the patient-fixed reference marker (marker -> tracker)."""
        return self._R_lt.copy(), self._R_lt @ np.asarray(self.reference_in_local_mm) + self.seed_mm

    # ----- sensors -----------------------------------------------------------------------------------
    def distance_time(self, k: int | NDArray[np.int64]) -> FloatArray:
        """Scene time at which distance sample k is taken (the probe's clock has its own phase)."""
        return np.asarray((np.asarray(k) + 0.37) / self.distance.rate_hz)

    def n_distances(self) -> int:
        return int(np.floor(self.motion.duration_s * self.distance.rate_hz - 0.37)) + 1

    def distances(self, ks: NDArray[np.int64]) -> tuple[FloatArray, FloatArray]:
        """Distance samples ks: (host time stamp in scene seconds, d_mm with NaN for no reading)."""
        ks = np.asarray(ks, dtype=np.int64)
        t = self.distance_time(ks)
        r = self.true_range(t)
        dm = self.distance
        noise = self._noise(_STREAM_DISTANCE, ks, 1)[:, 0]
        d = (1.0 + dm.scale) * r + dm.bias_mm + dm.sigma_mm * noise
        d = np.where(r > dm.range_mm, np.nan, np.maximum(d, 0.0))
        return t + dm.latency_s, d

    def distance_sample(self, k: int, t0_ns: int = 0) -> DistanceSample:
        t, d = self.distances(np.array([k]))
        dv = None if np.isnan(d[0]) else float(d[0])
        return DistanceSample(host_ns=t0_ns + round(t[0] * 1e9), counter=k, d_mm=dv)

    def pose_time(self, k: int | NDArray[np.int64]) -> FloatArray:
        return np.asarray(np.asarray(k) / self.tracker.rate_hz)

    def n_poses(self) -> int:
        return int(np.floor(self.motion.duration_s * self.tracker.rate_hz)) + 1

    def poses(
        self, ks: NDArray[np.int64], tool: str = "probe"
    ) -> tuple[FloatArray, FloatArray, FloatArray, NDArray[np.bool_]]:
        """Measured poses ks: (time stamp s, q_wxyz (N, 4), p_mm (N, 3), valid (N,)).

        Invalid (missing) poses still carry the noisy transform so a caller may inspect it; drivers turn
        them into a status, never a pose.
        """
        ks = np.asarray(ks, dtype=np.int64)
        t = self.pose_time(ks)
        tm = self.tracker
        if tool == "reference":
            r0, p0 = self.reference_pose()
            r_true = np.broadcast_to(r0, (len(ks), 3, 3))
            p_true = np.broadcast_to(p0, (len(ks), 3))
        elif tool == "pointer":
            r_true, p_true = self.pointer_pose_at(t)
        else:
            r_true, p_true = self.pose_at(t)
        z = self._noise(_STREAM_POSE[tool], ks, 10)
        dtheta = np.deg2rad(tm.sigma_r_deg) * z[:, 0:3]
        r_meas = Rotation.from_rotvec(dtheta).as_matrix() @ r_true
        p_meas = p_true + z[:, 3:6] * np.asarray(tm.sigma_p_mm)
        u = _uniform(z[:, 6:9])
        outlier = u[:, 0] < tm.outlier_fraction
        if tool == "probe" and np.any(outlier):
            direction = z[outlier, 7:10]
            direction /= np.linalg.norm(direction, axis=1, keepdims=True)
            size = tm.outlier_mm[0] + u[outlier, 1] * (tm.outlier_mm[1] - tm.outlier_mm[0])
            p_meas[outlier] += direction * size[:, None]
        valid = u[:, 2] >= tm.missing_fraction
        q = Rotation.from_matrix(r_meas).as_quat(scalar_first=True)
        q = np.where(q[:, :1] < 0, -q, q)
        return t + tm.latency_s, q, p_meas, valid

    def pose_sample(self, k: int, tool: str = "probe", t0_ns: int = 0) -> PoseSample:
        t, q, p, valid = self.poses(np.array([k]), tool)
        qt = (float(q[0, 0]), float(q[0, 1]), float(q[0, 2]), float(q[0, 3]))
        pt = (float(p[0, 0]), float(p[0, 1]), float(p[0, 2]))
        status = PoseStatus.OK if valid[0] else PoseStatus.MISSING
        return PoseSample(
            host_ns=t0_ns + round(t[0] * 1e9), counter=k, q_wxyz=qt, p_mm=pt, status=status, tool=tool
        )

    # ----- internals ---------------------------------------------------------------------------------
    @functools.cached_property
    def _R_lt(self) -> FloatArray:
        return np.asarray(self.R_local_to_tracker, dtype=float)

    @functools.cached_property
    def _path(self) -> _Path:
        return _Path(self.motion, self.rng_seed)

    def _noise(self, stream: int, ks: NDArray[np.int64], width: int) -> FloatArray:
        out = np.empty((len(ks), width))
        blocks = ks // _BLOCK
        for b in np.unique(blocks):
            sel = blocks == b
            out[sel] = _noise_block(self.rng_seed, stream, int(b), width)[ks[sel] % _BLOCK]
        return out


@functools.lru_cache(maxsize=64)
def _noise_block(rng_seed: int, stream: int, block: int, width: int) -> FloatArray:
    rng = np.random.default_rng([rng_seed, stream, block, width])
    return rng.standard_normal((_BLOCK, width))


def _uniform(z: FloatArray) -> FloatArray:
    """Map standard normals to U(0, 1) (keeps one noise table per stream)."""
    from scipy.special import ndtr

    return np.asarray(ndtr(z))


class _Path:
    """Tip path (local frame) at constant speed through random way-points, and the probe orientation."""

    def __init__(self, motion: Motion, rng_seed: int) -> None:
        self.m = motion
        rng = np.random.default_rng([rng_seed, _STREAM_MISC])
        if motion.protocol == "updown":
            self._updown_dir = _unit(np.array([0.15, -0.1, 1.0]))
            self._poly = None
        else:
            self._poly, self._arc = self._build(rng)
        self._phases = rng.uniform(0, 2 * np.pi, 6)
        self._roll0 = rng.uniform(0, 2 * np.pi)

    def _waypoint(self, rng: np.random.Generator, below: bool) -> FloatArray:
        m = self.m
        if m.region == "skin":
            r_lat_max = np.sqrt(max(m.range_max_mm**2 - m.depth_mm**2, 1.0))
            rho = r_lat_max * np.sqrt(rng.uniform())
            phi = rng.uniform(0, 2 * np.pi)
            pt = np.array([rho * np.cos(phi), rho * np.sin(phi), m.depth_mm])
        else:
            cos_max = np.cos(np.deg2rad(m.max_polar_deg))
            cz = rng.uniform(cos_max, 1.0)
            phi = rng.uniform(0, 2 * np.pi)
            sz = np.sqrt(1 - cz * cz)
            rng_mm = rng.uniform(m.range_min_mm, m.range_max_mm)
            pt = rng_mm * np.array([sz * np.cos(phi), sz * np.sin(phi), cz])
        if below:
            pt[2] = -pt[2]
        return pt

    def _build(self, rng: np.random.Generator) -> tuple[FloatArray, FloatArray]:
        m = self.m
        need = m.speed_mm_s * m.duration_s * 1.05 + 100.0
        pts: list[FloatArray] = [self._waypoint(rng, False)]
        length = 0.0
        half = need / 2 if m.protocol == "p2" else np.inf
        flipped = False
        while length < need:
            if not flipped and length > half:
                # Flip the phantom: go round the outside, out of probe range, then continue below.
                side = _unit(np.r_[pts[-1][:2], 0.0] + 1e-9)
                pts.append(side * 70.0)
                flipped = True
            nxt = self._waypoint(rng, flipped)
            length += float(np.linalg.norm(nxt - pts[-1]))
            pts.append(nxt)
        poly = _catmull_rom(np.asarray(pts), 24)
        arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(poly, axis=0), axis=1))]
        return poly, arc

    def tip_local(self, t: FloatArray) -> FloatArray:
        if self._poly is None:
            w = 2 * np.pi * 0.32
            r = 27.5 + 17.5 * np.sin(w * t)
            return np.asarray(r[..., None] * self._updown_dir)
        s = np.clip(self.m.speed_mm_s * t, 0.0, self._arc[-1])
        return np.stack([np.interp(s, self._arc, self._poly[:, i]) for i in range(3)], axis=-1)

    def pose_local(self, t: FloatArray, seed_local: FloatArray) -> tuple[FloatArray, FloatArray]:
        q = self.tip_local(t)
        los = _unit(seed_local - q)  # tip -> seed
        ph = self._phases
        amp = np.deg2rad(self.m.tilt_deg)
        tx = amp * (0.8 * np.sin(0.31 * t + ph[0]) + 0.4 * np.sin(0.83 * t + ph[1]))
        ty = amp * (0.8 * np.sin(0.23 * t + ph[2]) + 0.4 * np.sin(0.67 * t + ph[3]))
        # Tilt about two axes perpendicular to the line of sight.
        ref = np.where(np.abs(los[..., 2:3]) < 0.9, np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]))
        e1 = _unit(np.cross(ref, los))
        e2 = np.cross(los, e1)
        tilt = Rotation.from_rotvec(tx[..., None] * e1 + ty[..., None] * e2)
        axis = tilt.apply(los.reshape(-1, 3)).reshape(los.shape)
        # Marker frame: z along the probe axis, then a slow roll about it.
        x0 = _unit(np.cross(np.where(np.abs(axis[..., 2:3]) < 0.9, [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]), axis))
        y0 = np.cross(axis, x0)
        r0 = np.stack([x0, y0, axis], axis=-1)
        roll = self._roll0 + np.deg2rad(self.m.roll_deg_s) * t + 0.5 * np.sin(0.2 * t + ph[4])
        r_roll = (
            Rotation.from_euler("z", np.atleast_1d(roll)[:, None]).as_matrix().reshape(np.shape(t) + (3, 3))
        )
        r = r0 @ r_roll
        # Tip on the path: the marker origin follows from the fixed tip offset (the axis passes near the
        # tip, not exactly through it, since the tip has lateral components).
        return r, q


def _unit(v: FloatArray) -> FloatArray:
    return np.asarray(v / np.linalg.norm(v, axis=-1, keepdims=True))


def _catmull_rom(pts: FloatArray, per_segment: int) -> FloatArray:
    p = np.vstack([pts[0], pts, pts[-1]])
    s = np.linspace(0, 1, per_segment, endpoint=False)[:, None]
    out = []
    for i in range(1, len(p) - 2):
        p0, p1, p2, p3 = p[i - 1], p[i], p[i + 1], p[i + 2]
        out.append(
            0.5
            * (
                2 * p1
                + (-p0 + p2) * s
                + (2 * p0 - 5 * p1 + 4 * p2 - p3) * s**2
                + (-p0 + 3 * p1 - 3 * p2 + p3) * s**3
            )
        )
    out.append(p[-2][None])
    return np.vstack(out)


# ----- scenarios ---------------------------------------------------------------------------------------
_CAMERA_PLACEMENT = {
    "R_local_to_tracker": ((1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, -1.0)),
    "p_local_to_tracker_mm": (20.0, -10.0, 400.0),
}


def _s1(seed: int) -> Scene:
    return Scene(rng_seed=seed)


def _s2(seed: int) -> Scene:
    return Scene(rng_seed=seed, tracker=CAMERA, **_CAMERA_PLACEMENT)  # type: ignore[arg-type]


def _s3(seed: int) -> Scene:
    return Scene(rng_seed=seed, motion=Motion(protocol="p2"))


def _s4_calibration(seed: int) -> Scene:
    return Scene(rng_seed=seed, motion=Motion(protocol="p2"), distance=DistanceModel(bias_mm=0.5, scale=0.02))


def _s4(seed: int) -> Scene:
    return replace(_s4_calibration(seed), motion=Motion(protocol="p1"), rng_seed=seed + 100_000)


def _s5(seed: int) -> Scene:
    return Scene(rng_seed=seed, distance=DistanceModel(latency_s=0.060))


def _s6(seed: int) -> Scene:
    return Scene(rng_seed=seed, motion=Motion(region="skin", depth_mm=30.0, range_max_mm=35.0))


def _updown(seed: int) -> Scene:
    return Scene(
        rng_seed=seed,
        motion=Motion(protocol="updown", duration_s=20.0),
        distance=DistanceModel(latency_s=0.060),
    )


def _demo(seed: int) -> Scene:
    return Scene(rng_seed=seed, motion=Motion(protocol="p2", duration_s=40.0))


def _moving(seed: int) -> Scene:
    return Scene(
        rng_seed=seed,
        seed_motion=SeedMotion(drift_mm_s=(0.5, 0.0, 0.0), step_at_s=60.0, step_mm=(0.0, 5.0, 0.0)),
    )


SCENARIOS: dict[str, Callable[[int], Scene]] = {
    "S1": _s1,
    "S2": _s2,
    "S3": _s3,
    "S4-calibration": _s4_calibration,
    "S4": _s4,
    "S5": _s5,
    "S6": _s6,
    "updown": _updown,
    "moving": _moving,
    "demo": _demo,
}
SCENARIO_HELP = {
    "S1": "optical tracker, Protocol 1 (hemisphere above the seed), 120 s",
    "S2": "camera-grade marker poses (depth-heavy noise, 10 % outliers, 15 Hz), 120 s",
    "S3": "tip calibration acquisition: Protocol 2 (above, then flipped below), optical",
    "S4-calibration": "S3 with a probe that reads 0.5 mm long and 2 % over scale",
    "S4": "localisation with the S4 probe (Protocol 1), for a tip calibrated on S4-calibration",
    "S5": "S1 with the distance stream stamped 60 ms late (unknown time offset)",
    "S6": "phantom-like: tip on a skin plane 30 mm above the seed, ranges <= 35 mm",
    "updown": "temporal-calibration motion: up and down along the line of sight, 20 s, 60 ms offset",
    "demo": "the demo's world: Protocol 2 (above, then below) over 40 s, repeating, optical",
    "moving": "S1 with a seed drifting 0.5 mm/s from 10 to 30 s, then pushed 5 mm sideways at 60 s",
}


def scenario(name: str, rng_seed: int = 0) -> Scene:
    """Build a named scenario; raises KeyError naming the known ones.

    `NAME:x,y,z` places the seed at (x, y, z) mm in the tracker frame (the demo's --seed-at); every
    emulator that takes a scenario name takes this form, so they all agree on where the seed is.
    """
    base, _, at = name.partition(":")
    try:
        scene = SCENARIOS[base](rng_seed)
    except KeyError:
        raise KeyError(f"unknown scenario {base!r}; known: {', '.join(SCENARIOS)}") from None
    if at:
        try:
            xyz = tuple(float(v) for v in at.split(","))
        except ValueError:
            xyz = ()
        if len(xyz) != 3 or not all(np.isfinite(xyz)):
            raise KeyError(f"scenario {name!r}: the seed position after ':' must be x,y,z in mm")
        scene = replace(scene, p_local_to_tracker_mm=(xyz[0], xyz[1], xyz[2]))
    return scene


def scene_from_query(params: dict[str, str]) -> Scene:
    """A scene from device-URL options `scene=NAME` and `seed=N` (defaults S1, 0)."""
    name = params.get("scene", "S1")
    try:
        seed = int(params.get("seed", "0"))
    except ValueError:
        raise ValueError(f"seed must be an integer, got {params['seed']!r}") from None
    return scenario(name, seed)


@dataclass(frozen=True)
class SceneClock:
    """Maps the host monotonic clock to scene time, so emulators in different processes agree.

    CLOCK_MONOTONIC is shared by all processes on the box; give every emulator the same `epoch_ns`
    (e.g. through the `epoch_ns=` URL option) and they play the same instant of the same scene. Past the
    acquisition's duration the scene loops, so an always-on demo keeps moving.
    """

    epoch_ns: int
    duration_s: float

    def scene_time_s(self, now_ns: int) -> float:
        t = (now_ns - self.epoch_ns) * 1e-9
        return t % self.duration_s if self.duration_s > 0 else t
