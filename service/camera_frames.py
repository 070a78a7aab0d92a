"""Camera frames for viewers: downscaled grey JPEGs on `seedloc/<node>/camera/frame` (docs/zenoh.md), for
the cart page's AR overlay (docs/ui.md).

Off when nobody watches: the publisher's matching listener says whether any subscriber matches the key,
and until one does a frame costs the camera's reader thread one attribute read. While someone watches,
the reader thread hands every frame that the rate cap lets through to this module's own encoder thread
through a one-frame slot: a frame that finds the slot still full replaces the older one (counted as
dropped), so encoding never delays a pose, however slow the box. cv2.resize and cv2.imencode release the
GIL, so the pipeline thread runs meanwhile.

Payload: the JPEG bytes (Encoding IMAGE_JPEG). Attachment: one JSON object (schema
"seedloc.camera-frame/1", `schemas/camera-frame.json`): the frame's index and capture time, its size,
the intrinsics scaled to that size, the distortion, and the transform from the estimate's frame to the
camera in this frame (null when unknown), so that a viewer can draw the seed over the image.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from typing import Any

import cv2
import numpy as np
import zenoh

from seedloc.drivers.camera.marker import Transform
from seedloc.drivers.camera.model import CameraModel
from seedloc.drivers.camera.source import Frame
from seedloc.service.config import VideoSettings

log = logging.getLogger(__name__)

KEY = "camera/frame"
SCHEMA = "seedloc.camera-frame/1"
MATCH_POLL_S = 0.1  # how often the encoder thread reads the matching listener when idle


def scaled_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """K for an image resized by (sx, sy), with OpenCV's convention that pixel (0, 0)'s centre is (0, 0):
    u' = sx (u + 0.5) − 0.5, as cv2.resize samples. The distortion coefficients do not change."""
    k = np.array(K, dtype=float, copy=True)
    k[0, 0] *= sx
    k[0, 1] *= sx
    k[0, 2] = sx * (K[0, 2] + 0.5) - 0.5
    k[1, 1] *= sy
    k[1, 2] = sy * (K[1, 2] + 0.5) - 0.5
    return k


def frame_size(width: int, height: int, max_width: int) -> tuple[int, int]:
    """The published size: at most max_width wide, aspect kept, never upscaled."""
    if width <= max_width:
        return width, height
    return max_width, max(1, round(height * max_width / width))


class FramePublisher:
    """Owns the `camera/frame` publisher and the encoder thread. `offer` runs on the camera's reader."""

    def __init__(
        self,
        session: zenoh.Session,
        prefix: str,
        node: str,
        settings: VideoSettings,
        wall_offset_s: float,
        latency_s: float = 0.0,
        frame_name: str = "tracker",
        device: str = "camera",
    ) -> None:
        self.settings = settings
        self.node, self.device, self.frame_name = node, device, frame_name
        self.wall_offset_s, self.latency_s = wall_offset_s, latency_s
        self.period_ns = round(1e9 / settings.fps) if settings.fps > 0 else 0
        self._pub = session.declare_publisher(
            f"{prefix}/{KEY}",
            encoding=zenoh.Encoding.IMAGE_JPEG,
            # A viewer on a slow link loses frames on its own link; the daemon never waits for it.
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.DATA_LOW,  # below the estimates on a shared link
        )
        self._matching = self._pub.declare_matching_listener()
        # The stubs say bool; zenoh 1.10 returns a MatchingStatus.
        status = self._pub.matching_status
        self.watching = bool(getattr(status, "matching", status))
        self._due_ns = 0  # capture time from which the next frame may go (the rate cap)
        self._lock = threading.Lock()
        self._slot: tuple[Frame, CameraModel, Transform | None] | None = None
        self._wake = threading.Event()
        self._idle = threading.Event()
        self._idle.set()
        self.stop_event = threading.Event()
        self._thread = threading.Thread(target=self._run, name="seedloc-camera-frames")
        self.offered = 0  # frames the reader handed over while someone watched and the cap allowed
        self.published = 0
        self.dropped = 0  # replaced in the slot before the encoder took them (the encoder was busy)
        self.errors = 0
        self.encode_s = 0.0  # resize + encode + put, summed, wall time
        self.cpu_s = 0.0  # the same, CPU time of the encoder thread

    # ----- lifecycle ---------------------------------------------------------------------------------
    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> bool:
        self.stop_event.set()
        self._wake.set()
        if self._thread.is_alive():
            self._thread.join(timeout_s)
        stopped = not self._thread.is_alive()
        try:
            self._matching.undeclare()
            self._pub.undeclare()
        except zenoh.ZError:  # the session is already closed
            pass
        return stopped

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def stats(self) -> dict[str, Any]:
        return {
            "watching": self.watching,
            "fps_max": self.settings.fps,
            "width_max": self.settings.width,
            "published": self.published,
            "dropped": self.dropped,
            "errors": self.errors,
            "cpu_s": round(self.cpu_s, 3),
        }

    def wait_idle(self, timeout_s: float) -> bool:
        """True once the slot is empty and no frame is being encoded (tests and benchmarks)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                empty = self._slot is None
            if empty and self._idle.wait(0.01):
                with self._lock:
                    if self._slot is None:
                        return True
            time.sleep(0.002)
        return False

    # ----- the reader thread -------------------------------------------------------------------------
    def offer(self, frame: Frame, camera: CameraModel, to_camera: Transform | None) -> None:
        """CameraDevice.frame_tap: keep the frame if someone watches and the rate cap allows it."""
        if not self.watching or self.period_ns <= 0:
            return
        c = frame.capture_ns
        if c < self._due_ns:
            return
        # The n-th frame that goes is at least (n − 1) periods after the first: never over the cap. A
        # camera whose frames jitter around the period keeps the cap's rate (not half of it), because the
        # schedule advances by a period from the previous due time, not from the frame.
        self._due_ns = (
            c + self.period_ns if c - self._due_ns >= self.period_ns else self._due_ns + self.period_ns
        )
        with self._lock:
            if self._slot is not None:
                self.dropped += 1
            self._slot = (frame, camera, to_camera)
            self.offered += 1
        self._wake.set()

    # ----- the encoder thread ------------------------------------------------------------------------
    def _poll_matching(self) -> None:
        changed = False
        while (st := self._matching.try_recv()) is not None:
            self.watching, changed = bool(st.matching), True
        if changed:
            log.info(
                "camera frames: %s", "a viewer subscribed" if self.watching else "no viewer; not encoding"
            )
            if self.watching:
                self._due_ns = 0

    def _run(self) -> None:
        while not self.stop_event.is_set():
            self._poll_matching()
            if not self._wake.wait(MATCH_POLL_S):
                continue
            self._wake.clear()
            with self._lock:
                item, self._slot = self._slot, None
                if item is not None:
                    self._idle.clear()
            if item is None:
                continue
            try:
                if self.watching:
                    self._publish(*item)
            except Exception:  # a viewer's video must never stop the daemon
                self.errors += 1
                if self.errors <= 5 or self.errors % 100 == 0:
                    log.exception("camera frame not published (%d errors so far)", self.errors)
            finally:
                self._idle.set()

    def metadata(
        self, frame: Frame, camera: CameraModel, to_camera: Transform | None, width: int, height: int
    ) -> dict[str, Any]:
        src_h, src_w = frame.gray.shape[:2]
        k = scaled_intrinsics(camera.K, width / src_w, height / src_h)
        t_s = frame.capture_ns * 1e-9 - self.latency_s
        return {
            "schema": SCHEMA,
            "node": self.node,
            "device": self.device,
            "index": frame.index,
            "t_unix_s": t_s + self.wall_offset_s,
            "t_mono_s": t_s,
            "width": width,
            "height": height,
            "source_width": src_w,
            "source_height": src_h,
            "K": k.tolist(),
            "dist": [float(x) for x in np.asarray(camera.dist).reshape(-1)],
            "camera": camera.name,
            "frame": self.frame_name,
            "estimate_to_camera": None
            if to_camera is None
            else {
                "R": np.asarray(to_camera.R, float).tolist(),
                "t_mm": np.asarray(to_camera.t, float).tolist(),
            },
        }

    def encode(self, gray: np.ndarray) -> tuple[bytes, int, int]:
        h, w = gray.shape[:2]
        out_w, out_h = frame_size(w, h, self.settings.width)
        small = (
            gray
            if (out_w, out_h) == (w, h)
            else cv2.resize(gray, (out_w, out_h), interpolation=cv2.INTER_AREA)
        )
        ok, buf = cv2.imencode(".jpg", small, [cv2.IMWRITE_JPEG_QUALITY, self.settings.jpeg_quality])
        if not ok:
            raise ValueError("cv2.imencode refused the frame")
        return buf.tobytes(), out_w, out_h

    def _publish(self, frame: Frame, camera: CameraModel, to_camera: Transform | None) -> None:
        t0, c0 = time.perf_counter(), time.thread_time()
        jpeg, w, h = self.encode(frame.gray)
        meta = self.metadata(frame, camera, to_camera, w, h)
        self._pub.put(jpeg, attachment=json.dumps(meta, allow_nan=False, separators=(",", ":")))
        self.published += 1
        self.encode_s += time.perf_counter() - t0
        self.cpu_s += time.thread_time() - c0
