"""`seedloc camera-calibrate`: intrinsics from ChArUco board views (a folder of images or a live camera).

Writes the OpenCV FileStorage YAML (the file `calib=` reads), a ROS camera_info YAML next to it, and a
picture of where the board's corners were seen, since the reprojection RMS says little about accuracy:
a model fitted to views that miss the image corners can be 2 px off there at an RMS of 0.06 px
(reference/camera-aruco.md §3). Cover the corners and edges, tilt the board 30–45°, take 25–40 views,
with the focus fixed as it will be in use.

Boards: squares X × Y (`--board 9x6`), square and marker sides in mm, a predefined dictionary. Boards
made with OpenCV < 4.6 or calib.io with an even number of rows need `--legacy`; otherwise markers are
found but no corners, silently.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from seedloc.drivers.base import DeviceConfigError, DeviceError
from seedloc.drivers.camera.model import CameraModel
from seedloc.drivers.camera.source import image_files

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
U8Array = NDArray[np.uint8]


@dataclass(frozen=True)
class BoardSpec:
    squares_x: int = 9
    squares_y: int = 6
    square_mm: float = 25.0
    marker_mm: float = 18.0
    dictionary: str = "DICT_5X5_100"
    legacy: bool = False

    def board(self) -> cv2.aruco.CharucoBoard:
        d = getattr(cv2.aruco, self.dictionary, None)
        if not isinstance(d, int):
            raise DeviceConfigError(f"unknown ArUco dictionary {self.dictionary!r} (e.g. DICT_5X5_100)")
        if self.marker_mm >= self.square_mm:
            raise DeviceConfigError("--marker-mm must be smaller than --square-mm")
        b = cv2.aruco.CharucoBoard(
            (self.squares_x, self.squares_y),
            self.square_mm,
            self.marker_mm,
            cv2.aruco.getPredefinedDictionary(d),
        )
        b.setLegacyPattern(self.legacy)
        return b


@dataclass(frozen=True)
class View:
    name: str
    object_points: FloatArray  # (N, 3) mm, board frame
    image_points: FloatArray  # (N, 2) px


class BoardFinder:
    """ChArUco corners of one board in grey images."""

    def __init__(self, spec: BoardSpec) -> None:
        self.board = spec.board()
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE  # ChArUco refines its X-corners itself
        self._detector = cv2.aruco.CharucoDetector(self.board, cv2.aruco.CharucoParameters(), params)

    def find(self, gray: U8Array, name: str, min_corners: int) -> View | None:
        corners, ids, _, _ = self._detector.detectBoard(gray)
        if ids is None or corners is None or len(ids) < min_corners:
            return None
        if self.board.checkCharucoCornersCollinear(ids):
            return None  # a line of corners constrains nothing about the model
        # ChArUco corners are one (N, 2) array, not the per-marker list the stubs describe.
        obj, img = self.board.matchImagePoints(corners, ids)  # type: ignore[call-overload]
        return View(name, np.asarray(obj, float).reshape(-1, 3), np.asarray(img, float).reshape(-1, 2))


@dataclass(frozen=True)
class Result:
    camera: CameraModel
    rms_px: float
    std_intrinsics: FloatArray  # fx, fy, cx, cy, then distortion
    per_view_rms_px: FloatArray
    views: list[View]
    coverage: float  # fraction of an 8x6 grid of image cells holding at least one corner


def calibrate(
    views: list[View], size: tuple[int, int], rational: bool = False, name: str = "camera"
) -> Result:
    if len(views) < 4:
        raise DeviceConfigError(
            f"only {len(views)} usable board view(s); need at least 4 (25-40 recommended)"
        )
    flags = cv2.CALIB_RATIONAL_MODEL if rational else 0
    obj = [v.object_points.astype(np.float32).reshape(-1, 1, 3) for v in views]
    img = [v.image_points.astype(np.float32).reshape(-1, 1, 2) for v in views]
    k0, d0 = np.eye(3), np.zeros(8 if rational else 5)  # outputs; not used as a guess without the flag
    rms, k, dist, _, _, std_int, _, per_view = cv2.calibrateCameraExtended(
        obj, img, size, k0, d0, flags=flags
    )
    cam = CameraModel(size[0], size[1], np.asarray(k, float), np.asarray(dist, float).reshape(-1), name=name)
    return Result(
        cam,
        float(rms),
        np.asarray(std_int, float).reshape(-1),
        np.asarray(per_view, float).reshape(-1),
        views,
        _coverage(views, size),
    )


def _coverage(views: list[View], size: tuple[int, int], cells: tuple[int, int] = (8, 6)) -> float:
    w, h = size
    hit = np.zeros(cells[::-1], bool)
    for v in views:
        cx = np.clip((v.image_points[:, 0] / w * cells[0]).astype(int), 0, cells[0] - 1)
        cy = np.clip((v.image_points[:, 1] / h * cells[1]).astype(int), 0, cells[1] - 1)
        hit[cy, cx] = True
    return float(hit.mean())


def coverage_picture(result: Result, path: Path) -> None:
    """Every detected corner, coloured by view, on the image grid; uncovered cells shaded red."""
    w, h = result.camera.size
    img = np.full((h, w, 3), 255, np.uint8)
    cells = (8, 6)
    for j in range(cells[1]):
        for i in range(cells[0]):
            x0, x1 = i * w // cells[0], (i + 1) * w // cells[0]
            y0, y1 = j * h // cells[1], (j + 1) * h // cells[1]
            inside = [
                v
                for v in result.views
                if np.any(
                    (v.image_points[:, 0] >= x0)
                    & (v.image_points[:, 0] < x1)
                    & (v.image_points[:, 1] >= y0)
                    & (v.image_points[:, 1] < y1)
                )
            ]
            if not inside:
                img[y0:y1, x0:x1] = (220, 220, 255)
            cv2.rectangle(img, (x0, y0), (x1 - 1, y1 - 1), (200, 200, 200), 1)
    for n, v in enumerate(result.views):
        hue = int(180 * n / max(len(result.views), 1))
        colour = cv2.cvtColor(np.array([[[hue, 255, 200]]], np.uint8), cv2.COLOR_HSV2BGR)[0, 0]
        for x, y in v.image_points:
            cv2.circle(
                img, (round(x), round(y)), max(2, w // 400), tuple(int(c) for c in colour), -1, cv2.LINE_AA
            )
    text = f"{len(result.views)} views, RMS {result.rms_px:.3f} px, coverage {100 * result.coverage:.0f}%"
    cv2.putText(img, text, (10, 30), cv2.FONT_HERSHEY_SIMPLEX, max(0.5, w / 1600), (0, 0, 0), 2, cv2.LINE_AA)
    cv2.imwrite(str(path), img)


def views_from_folder(
    folder: Path, finder: BoardFinder, min_corners: int
) -> tuple[list[View], tuple[int, int]]:
    files = image_files(folder)
    views: list[View] = []
    size: tuple[int, int] | None = None
    for f in files:
        gray = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        if gray is None:
            log.warning("%s: unreadable, skipped", f)
            continue
        s = (gray.shape[1], gray.shape[0])
        if size is None:
            size = s
        elif s != size:
            raise DeviceConfigError(f"{f}: {s[0]}x{s[1]} differs from the first image's {size[0]}x{size[1]}")
        v = finder.find(np.asarray(gray, np.uint8), f.name, min_corners)
        if v is None:
            log.info("%s: board not found (or too few corners)", f.name)
        else:
            views.append(v)
    if size is None:
        raise DeviceConfigError(f"{folder}: no readable images")
    return views, size


def views_from_camera(
    url: str, finder: BoardFinder, min_corners: int, n_views: int, seconds: float
) -> tuple[list[View], tuple[int, int]]:
    """Collect views from a camera URL: keep a frame when the board has moved since the last kept one."""
    from seedloc.drivers.camera.source import from_url

    source = from_url(url).source
    views: list[View] = []
    size: tuple[int, int] | None = None
    last: View | None = None
    deadline = time.monotonic() + seconds
    source.open()
    try:
        while len(views) < n_views and time.monotonic() < deadline:
            try:
                frame = source.grab(0.2)
            except DeviceError as exc:  # end of a file, or a camera fault: use what we have
                log.info("camera: %s", exc)
                break
            if frame is None:
                continue
            size = (frame.gray.shape[1], frame.gray.shape[0])
            v = finder.find(frame.gray, f"frame {frame.index}", min_corners)
            if v is None or (last is not None and _too_similar(v, last, size)):
                continue
            views.append(v)
            last = v
            log.info(
                "view %d of %d (frame %d, %d corners)", len(views), n_views, frame.index, len(v.image_points)
            )
    finally:
        source.close()
    if size is None:
        raise DeviceConfigError(f"{url}: no frames")
    return views, size


def _too_similar(a: View, b: View, size: tuple[int, int]) -> bool:
    """Same view twice adds nothing but weight: require the corners' centre or spread to change."""
    shift = float(np.linalg.norm(a.image_points.mean(axis=0) - b.image_points.mean(axis=0)))
    spread = abs(float(a.image_points.std()) - float(b.image_points.std()))
    return shift < 0.04 * math.hypot(*size) and spread < 0.02 * math.hypot(*size)
