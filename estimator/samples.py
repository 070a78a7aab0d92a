"""What every driver produces: immutable samples stamped with host monotonic time and the device counter.

`host_ns` is `time.monotonic_ns()` when the sample's bytes were read (or, for emulated and replayed data,
the equivalent instant on the same clock). Per-stream latency is subtracted before pairing, never here.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]
Mat3 = tuple[Vec3, Vec3, Vec3]


class PoseStatus(enum.Enum):
    """Why a pose is or is not usable. Only OK poses carry a meaningful transform."""

    OK = "ok"
    MISSING = "missing"  # tool not seen in this frame
    OUT_OF_VOLUME = "out_of_volume"  # seen but outside the characterised volume
    REJECTED = "rejected"  # seen, but a quality gate refused it (camera: reprojection, angle, border)


@dataclass(frozen=True, slots=True)
class PoseSample:
    """One marker -> tracker pose of one tool.

    q_wxyz: rotation marker -> tracker, scalar first. p_mm: marker origin in the tracker frame.
    quality: device figure of merit (NDI RMS error in mm; camera reprojection RMS in px); NaN if none.
    cov_p_mm2 / cov_r_rad2: optional 3x3 covariances of the translation (tracker frame) and of a small
    rotation error applied on the left (R_measured = exp([δ]x) R, δ in the tracker frame), for the
    estimator's errors-in-variables term; None means "use the configured tracker spec".
    """

    host_ns: int
    counter: int
    q_wxyz: Quat
    p_mm: Vec3
    status: PoseStatus = PoseStatus.OK
    tool: str = "probe"
    quality: float = float("nan")
    cov_p_mm2: Mat3 | None = None
    cov_r_rad2: Mat3 | None = None

    @property
    def valid(self) -> bool:
        return self.status is PoseStatus.OK

    @property
    def t_s(self) -> float:
        return self.host_ns * 1e-9


@dataclass(frozen=True, slots=True)
class DistanceSample:
    """One probe reading: tip-to-seed distance in mm, or None when the seed is out of range."""

    host_ns: int
    counter: int
    d_mm: float | None
    status_bits: int = 0

    @property
    def t_s(self) -> float:
        return self.host_ns * 1e-9
