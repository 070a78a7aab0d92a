"""Synthetic camera images: flat printed targets (an ArUco marker plate, a ChArUco board) seen by a
pinhole-plus-distortion camera, with optical blur, sensor noise, lighting changes and optional JPEG.

How a frame is made, cheaply enough for 30 fps at 1280×720:
- the background is fixed low-frequency grey texture, made once;
- each target is rendered only inside the bounding box of its projected outline, at `ss`× supersampling:
  the distorted pixel grid is mapped to normalized rays through a per-camera undistortion map (made once,
  iterated to 1e-10), rays to target-plane coordinates by the inverse plane homography, and the texture is
  sampled with bilinear `remap` from a pyramid level whose texel is about one supersampled pixel (so edges
  are anti-aliased, not quantised), then integrated back with INTER_AREA;
- blur is applied to the target boxes only (the background is already smooth), noise to the whole frame.
Pixel centres follow OpenCV (pixel (0, 0) is centred at (0, 0)); at supersampling ss the sub-sample i of
pixel u sits at u + (i - (ss - 1) / 2) / ss, which is exactly `cv2.resize`'s mapping, so resize is used to
interpolate the undistortion map onto the supersampled grid.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from seedloc.drivers.camera.model import CameraModel

FloatArray = NDArray[np.float64]
U8Array = NDArray[np.uint8]

# Print levels of a matte laser print under room light, not the full 0/255 range.
INK_DN = 25
PAPER_DN = 225


class PlanarTarget:
    """A flat target: a grey texture covering width_mm × height_mm, centred on its frame's origin.

    Target frame: origin at the centre, x right and y up as the texture is viewed from the printed side,
    z out of the printed face. Texel (row r, col c) of pyramid level l covers a square of `mm_per_texel[l]`.
    """

    def __init__(self, texture: U8Array, width_mm: float) -> None:
        if texture.ndim != 2 or texture.dtype != np.uint8:
            raise ValueError("texture must be a 2-D uint8 image")
        self.width_mm = float(width_mm)
        self.height_mm = self.width_mm * texture.shape[0] / texture.shape[1]
        self.levels: list[U8Array] = [texture]
        while min(self.levels[-1].shape) >= 32:
            t = self.levels[-1]
            half = cv2.resize(t, (t.shape[1] // 2, t.shape[0] // 2), interpolation=cv2.INTER_AREA)
            self.levels.append(np.asarray(half, dtype=np.uint8))
        self.mm_per_texel = [self.width_mm / lv.shape[1] for lv in self.levels]

    def outline_mm(self, n_per_side: int = 8) -> FloatArray:
        """Points along the outline (N, 3), dense enough to bound the outline under lens distortion."""
        hw, hh = self.width_mm / 2, self.height_mm / 2
        s = np.linspace(-1.0, 1.0, n_per_side, endpoint=False)
        top = np.c_[s * hw, np.full_like(s, hh)]
        right = np.c_[np.full_like(s, hw), -s * hh]
        bottom = np.c_[-s * hw, np.full_like(s, -hh)]
        left = np.c_[np.full_like(s, -hw), s * hh]
        xy = np.vstack([top, right, bottom, left])
        return np.c_[xy, np.zeros(len(xy))]

    def texture_from_plane(self, level: int) -> FloatArray:
        """3x3 map from plane (x_mm, y_mm, 1) to remap coordinates (col, row, 1) of a pyramid level."""
        s = self.mm_per_texel[level]
        return np.array(
            [
                [1.0 / s, 0.0, self.width_mm / (2 * s) - 0.5],
                [0.0, -1.0 / s, self.height_mm / (2 * s) - 0.5],
                [0.0, 0.0, 1.0],
            ]
        )


def marker_target(
    dictionary: int, marker_id: int, side_mm: float, margin_mm: float = 15.0, module_px: int = 128
) -> PlanarTarget:
    """An ArUco marker (black square of side_mm) on a white plate with a margin on every side."""
    d = cv2.aruco.getPredefinedDictionary(dictionary)
    modules = d.markerSize + 2
    img = cv2.aruco.generateImageMarker(d, marker_id, modules * module_px, borderBits=1)
    margin_px = round(margin_mm / side_mm * modules * module_px)
    plate = cv2.copyMakeBorder(
        img, margin_px, margin_px, margin_px, margin_px, cv2.BORDER_CONSTANT, value=255
    )
    plate = _print_levels(np.asarray(plate, dtype=np.uint8))
    width_mm = side_mm * plate.shape[1] / (modules * module_px)
    return PlanarTarget(plate, width_mm)


def charuco_target(
    board: cv2.aruco.CharucoBoard, square_px: int = 64, margin_squares: float = 0.5
) -> PlanarTarget:
    """A ChArUco board texture on white paper, in the board's length unit (seedloc makes boards in mm)."""
    nx, ny = board.getChessboardSize()
    sq_mm = float(board.getSquareLength())
    # generateImage trips over its own rounding for some exact sizes (e.g. 48 px squares): try the next sizes.
    img = None
    for px in (square_px, square_px + 1, square_px + 2, square_px + 4):
        try:
            img = board.generateImage((nx * px, ny * px), marginSize=0, borderBits=1)
        except cv2.error:
            continue
        square_px = px
        break
    if img is None:
        raise ValueError(f"cannot draw a ChArUco board at {square_px} px a square")
    margin_px = round(margin_squares * square_px)
    img = cv2.copyMakeBorder(img, margin_px, margin_px, margin_px, margin_px, cv2.BORDER_CONSTANT, value=255)
    return PlanarTarget(_print_levels(np.asarray(img, dtype=np.uint8)), sq_mm * img.shape[1] / square_px)


def _print_levels(img: U8Array) -> U8Array:
    scale = (PAPER_DN - INK_DN) / 255.0
    return np.asarray(cv2.convertScaleAbs(img, alpha=scale, beta=INK_DN), dtype=np.uint8)


def textured_background(width: int, height: int, rng: np.random.Generator, mean_dn: float = 110.0) -> U8Array:
    """Low-frequency grey clutter (a few blurred blobs and a gradient), no marker-like edges."""
    small = rng.normal(0.0, 1.0, (max(height // 40, 2), max(width // 40, 2))).astype(np.float32)
    field = cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC)
    field = cv2.GaussianBlur(field, (0, 0), 12.0)
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    gradient = 20.0 * (xx / width - 0.5) + 10.0 * (yy / height - 0.5)
    bg = mean_dn + 25.0 * field / max(float(np.std(field)), 1e-6) + gradient
    return np.clip(bg, 0, 255).astype(np.uint8)


@dataclass(frozen=True)
class Imaging:
    """Image-formation settings: blur sigma (px), noise sigma (DN), lighting gain/offset, JPEG quality (0 = off)."""

    blur_px: float = 0.8
    noise_dn: float = 2.0
    gain: float = 1.0
    offset_dn: float = 0.0
    jpeg_quality: int = 0
    ss: int = 3


class Renderer:
    """Renders targets at given poses for one camera; owns the undistortion map and the background."""

    def __init__(self, camera: CameraModel, background: U8Array | None = None, rng_seed: int = 0) -> None:
        self.camera = camera
        self._rng = np.random.default_rng([rng_seed, 77])
        w, h = camera.size
        self.background = (
            background
            if background is not None
            else textured_background(w, h, np.random.default_rng(rng_seed))
        )
        if self.background.shape != (h, w):
            raise ValueError(f"background is {self.background.shape[::-1]}, camera is {(w, h)}")
        grid = np.stack(np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64)), axis=-1)
        norm = camera.undistort_to_normalized(grid.reshape(-1, 2))
        # Rays of every distorted pixel (x/z, y/z), float32 two-channel: what resize interpolates.
        self._rays = norm.reshape(h, w, 2).astype(np.float32)
        # Noise: one bank twice the frame size, read at a random offset each frame (cv2.randn of a full
        # frame alone costs several ms).
        self._noise_bank = np.empty((2 * h, 2 * w), np.int16)
        self._noise_sigma = -1.0

    def render(
        self,
        targets: list[tuple[PlanarTarget, FloatArray, FloatArray]],
        imaging: Imaging = Imaging(),
        occluders: list[tuple[FloatArray, int]] | None = None,
    ) -> U8Array:
        """One grey frame. targets: (target, R_cam_target, t_cam_target_mm). occluders: (polygon px, DN)."""
        img = self.background.copy()
        boxes = []
        for target, r, t in targets:
            box = self._draw_target(img, target, np.asarray(r, float), np.asarray(t, float), imaging.ss)
            if box is not None:
                boxes.append(box)
        for poly, dn in occluders or []:
            cv2.fillPoly(img, [np.round(np.asarray(poly)).astype(np.int32)], int(dn), lineType=cv2.LINE_AA)
        if imaging.blur_px > 0:
            pad = math.ceil(3 * imaging.blur_px) + 1
            h, w = img.shape
            for x0, y0, x1, y1 in boxes:
                xa, ya, xb, yb = max(x0 - pad, 0), max(y0 - pad, 0), min(x1 + pad, w), min(y1 + pad, h)
                roi = img[ya:yb, xa:xb]
                roi[...] = cv2.GaussianBlur(roi, (0, 0), imaging.blur_px)
        if imaging.gain != 1.0 or imaging.offset_dn != 0.0:
            img = np.asarray(
                cv2.convertScaleAbs(img, alpha=imaging.gain, beta=imaging.offset_dn), dtype=np.uint8
            )
        if imaging.noise_dn > 0:
            h, w = img.shape
            dy, dx = self._rng.integers(0, h), self._rng.integers(0, w)
            if imaging.noise_dn != self._noise_sigma:
                # From the renderer's own seeded generator: cv2.randn draws from OpenCV's process-wide RNG,
                # so the frames (and a calibration from them) depended on what else had drawn from it.
                bank = self._rng.normal(0.0, imaging.noise_dn, self._noise_bank.shape)
                self._noise_bank[...] = np.clip(np.rint(bank), -32768, 32767)
                self._noise_sigma = imaging.noise_dn
            noise = self._noise_bank[dy : dy + h, dx : dx + w]
            img = np.clip(img.astype(np.int16) + noise, 0, 255).astype(np.uint8)
        if imaging.jpeg_quality > 0:
            ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, imaging.jpeg_quality])
            if ok:
                img = np.asarray(cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE), dtype=np.uint8)
        return img

    def _draw_target(
        self, img: U8Array, target: PlanarTarget, r: FloatArray, t: FloatArray, ss: int
    ) -> tuple[int, int, int, int] | None:
        outline = target.outline_mm()
        cam_pts = outline @ r.T + t
        if np.any(cam_pts[:, 2] <= 1.0):
            return None  # behind or touching the camera: not drawn
        px = self.camera.project(outline, r, t)
        h, w = img.shape
        x0 = max(math.floor(px[:, 0].min()) - 2, 0)
        y0 = max(math.floor(px[:, 1].min()) - 2, 0)
        x1 = min(math.ceil(px[:, 0].max()) + 3, w)
        y1 = min(math.ceil(px[:, 1].max()) + 3, h)
        if x1 <= x0 or y1 <= y0:
            return None
        level = self._pick_level(target, r, t, ss)
        # Texture coordinates of every pixel of the padded box (ray -> plane by the inverse of [r1 r2 t],
        # then plane -> texture), then resized onto the supersampled grid: the map is smooth, so
        # interpolating it is far cheaper than transforming ss² times as many points, and as exact.
        xa, ya, xb, yb = max(x0 - 1, 0), max(y0 - 1, 0), min(x1 + 1, w), min(y1 + 1, h)
        plane_to_ray = np.column_stack([r[:, 0], r[:, 1], t])
        h_tex = target.texture_from_plane(level) @ np.linalg.inv(plane_to_ray)
        rays = self._rays[ya:yb, xa:xb]
        coarse = cv2.perspectiveTransform(rays.reshape(-1, 1, 2), h_tex.astype(np.float64)).reshape(
            rays.shape
        )
        maps = cv2.resize(coarse, ((xb - xa) * ss, (yb - ya) * ss), interpolation=cv2.INTER_LINEAR)
        maps = maps[(y0 - ya) * ss : (y1 - ya) * ss, (x0 - xa) * ss : (x1 - xa) * ss]
        hi = cv2.resize(img[y0:y1, x0:x1], ((x1 - x0) * ss, (y1 - y0) * ss), interpolation=cv2.INTER_NEAREST)
        cv2.remap(
            target.levels[level],
            maps,
            None,
            cv2.INTER_LINEAR,
            dst=hi,
            borderMode=cv2.BORDER_TRANSPARENT,
        )
        img[y0:y1, x0:x1] = cv2.resize(hi, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
        return x0, y0, x1, y1

    def _pick_level(self, target: PlanarTarget, r: FloatArray, t: FloatArray, ss: int) -> int:
        """Finest texel at least one supersampled pixel (along the least foreshortened axis): the edge ramp
        then spans about one sub-sample, so edge positions are interpolated rather than quantised."""
        pts = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
        px = self.camera.project(pts, r, t)
        px_per_mm = max(float(np.linalg.norm(px[1] - px[0])), float(np.linalg.norm(px[2] - px[0])), 1e-6)
        mm_per_hr_px = 1.0 / (px_per_mm * ss)
        for i, s in enumerate(target.mm_per_texel):
            if s >= mm_per_hr_px:
                return i
        return len(target.levels) - 1
