"""The camera model (pinhole + Brown–Conrady distortion) and its files.

Files: OpenCV FileStorage YAML or JSON with `camera_matrix` and `distortion_coefficients` as
`cv2.calibrateCamera` produces them (plus `image_width`, `image_height`), and ROS `camera_info` YAML,
which `load` also reads. Pixel convention is OpenCV's: the centre of pixel (0, 0) is at (0, 0).
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

# The reference camera of the synthetic studies: 70° horizontal FOV, principal point a few pixels off
# centre and mild webcam barrel distortion (k1, k2, p1, p2, k3).
_DEFAULT_HFOV_DEG = 70.0
_DEFAULT_PP_OFFSET = (3.2 / 1280.0, -2.1 / 720.0)
DEFAULT_DISTORTION = (-0.08, 0.06, 0.0004, -0.0003, -0.01)


class CalibrationFileError(ValueError):
    """A calibration or extrinsic file is missing, unreadable or lacks a field."""


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics for one resolution. K is 3x3 (px), dist holds 4, 5, 8, 12 or 14 OpenCV coefficients."""

    width: int
    height: int
    K: FloatArray
    dist: FloatArray = field(default_factory=lambda: np.zeros(5))
    name: str = ""

    @classmethod
    def default(cls, width: int = 1280, height: int = 720, distorted: bool = True) -> CameraModel:
        f = (width / 2.0) / math.tan(math.radians(_DEFAULT_HFOV_DEG / 2.0))
        cx = (width - 1) / 2.0 + _DEFAULT_PP_OFFSET[0] * width
        cy = (height - 1) / 2.0 + _DEFAULT_PP_OFFSET[1] * height
        k = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
        d = np.array(DEFAULT_DISTORTION if distorted else (0.0,) * 5, dtype=float)
        return cls(width, height, k, d, name="default-70deg")

    @property
    def size(self) -> tuple[int, int]:
        return self.width, self.height

    def project(self, points_mm: FloatArray, R: FloatArray, t_mm: FloatArray) -> FloatArray:
        """Distorted pixel coordinates (N, 2) of points (N, 3) given in a frame with pose (R, t) in the camera."""
        rvec, _ = cv2.Rodrigues(np.asarray(R, dtype=float))
        px, _ = cv2.projectPoints(
            np.asarray(points_mm, dtype=float).reshape(-1, 1, 3),
            rvec,
            np.asarray(t_mm, float),
            self.K,
            self.dist,
        )
        return np.asarray(px.reshape(-1, 2), dtype=float)

    def undistort_to_normalized(self, px: FloatArray) -> FloatArray:
        """Normalized image coordinates (x/z, y/z) of distorted pixels (N, 2), iterated to 1e-10."""
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10)
        pts = np.asarray(px, dtype=np.float64).reshape(-1, 1, 2)
        out = cv2.undistortPoints(pts, self.K, self.dist, None, None, None, crit)
        return np.asarray(out.reshape(-1, 2), dtype=float)

    # ----- files ---------------------------------------------------------------------------------------
    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> CameraModel:
        """Read OpenCV YAML/JSON (`camera_matrix`, `distortion_coefficients`) or ROS camera_info YAML."""
        p = Path(path)
        with _storage(p, "calibration") as fs:
            k = _read_matrix(fs, "camera_matrix", p)
            d = _read_matrix(fs, "distortion_coefficients", p)
            w = fs.getNode("image_width")
            h = fs.getNode("image_height")
            if w.empty() or h.empty():
                raise CalibrationFileError(f"{str(p)!r}: image_width / image_height missing")
            width, height = int(w.real()), int(h.real())
            name_node = fs.getNode("camera_name")
            name = name_node.string() if not name_node.empty() and name_node.isString() else p.stem
        if k.shape != (3, 3):
            raise CalibrationFileError(f"{str(p)!r}: camera_matrix must be 3x3, got {k.shape}")
        d = d.reshape(-1)
        if d.size not in (4, 5, 8, 12, 14):
            raise CalibrationFileError(f"{str(p)!r}: distortion_coefficients must have 4/5/8/12/14 values")
        return cls(width, height, k.astype(float), d.astype(float), name=name)

    def save_opencv(self, path: str | os.PathLike[str], extra: dict[str, float | str] | None = None) -> None:
        """OpenCV FileStorage; YAML 1.0 header for .yaml/.yml (older readers choke on 1.2), JSON for .json."""
        p = str(path)
        flags = cv2.FILE_STORAGE_WRITE
        if not p.endswith(".json"):
            flags |= cv2.FILE_STORAGE_FORMAT_YAML_1_0
        fs = cv2.FileStorage(p, flags)
        try:
            fs.write("image_width", self.width)
            fs.write("image_height", self.height)
            fs.write("camera_name", self.name or "camera")
            fs.write("camera_matrix", self.K)
            fs.write("distortion_coefficients", self.dist.reshape(1, -1))
            for key, value in (extra or {}).items():
                fs.write(key, value)
        finally:
            fs.release()

    def save_ros(self, path: str | os.PathLike[str]) -> None:
        """ROS camera_info YAML (camera_calibration_parsers layout) for a monocular camera."""
        d = self.dist.reshape(-1)
        model = "plumb_bob" if d.size <= 5 else "rational_polynomial"
        if d.size < 5:
            d = np.r_[d, np.zeros(5 - d.size)]
        p = np.hstack([self.K, np.zeros((3, 1))])

        def row(values: FloatArray) -> str:
            return "[" + ", ".join(f"{v:.10g}" for v in np.asarray(values).reshape(-1)) + "]"

        text = (
            f"image_width: {self.width}\n"
            f"image_height: {self.height}\n"
            f"camera_name: {self.name or 'camera'}\n"
            f"camera_matrix:\n  rows: 3\n  cols: 3\n  data: {row(self.K)}\n"
            f"distortion_model: {model}\n"
            f"distortion_coefficients:\n  rows: 1\n  cols: {d.size}\n  data: {row(d)}\n"
            f"rectification_matrix:\n  rows: 3\n  cols: 3\n  data: {row(np.eye(3))}\n"
            f"projection_matrix:\n  rows: 3\n  cols: 4\n  data: {row(p)}\n"
        )
        Path(path).write_text(text)


@contextmanager
def _storage(path: Path, what: str) -> Iterator[cv2.FileStorage]:
    """The file open for reading as an OpenCV FileStorage, released after; CalibrationFileError naming
    `what` file it is when it does not exist or is not OpenCV YAML/JSON."""
    if not path.is_file():
        raise CalibrationFileError(f"{what} file {str(path)!r} does not exist")
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        if not fs.isOpened():
            raise CalibrationFileError(f"{what} file {str(path)!r} is not OpenCV YAML/JSON")
        yield fs
    finally:
        fs.release()


def _read_matrix(fs: cv2.FileStorage, key: str, path: Path) -> FloatArray:
    node = fs.getNode(key)
    if node.empty():
        raise CalibrationFileError(f"{str(path)!r}: {key} missing")
    if node.isMap() and not node.getNode("data").empty() and node.getNode("dt").empty():
        # ROS camera_info: {rows, cols, data: [...]}
        data = node.getNode("data")
        values = np.array([data.at(i).real() for i in range(data.size())], dtype=float)
        rows = int(node.getNode("rows").real()) if not node.getNode("rows").empty() else 1
        return values.reshape(rows, -1)
    m = node.mat()
    if m is None:
        raise CalibrationFileError(f"{str(path)!r}: {key} is not a matrix")
    return np.asarray(m, dtype=float)


def load_extrinsic(path: str | os.PathLike[str]) -> tuple[FloatArray, FloatArray]:
    """A fixed camera -> world transform: FileStorage key `camera_to_world`, a 4x4 matrix in mm.

    Returns (R, t_mm) with x_world = R x_camera + t.
    """
    p = Path(path)
    with _storage(p, "extrinsic") as fs:
        m = _read_matrix(fs, "camera_to_world", p)
    if m.shape != (4, 4):
        raise CalibrationFileError(f"{str(p)!r}: camera_to_world must be 4x4, got {m.shape}")
    r = m[:3, :3]
    if not np.allclose(r.T @ r, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
        raise CalibrationFileError(f"{str(p)!r}: camera_to_world rotation is not a proper rotation")
    return r.copy(), m[:3, 3].copy()
