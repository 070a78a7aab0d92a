"""Camera devices: a frame source (V4L2 camera, video file or image folder, synthetic renderer) feeding the
marker-pose pipeline, exposed as one pose `Device` per URL (design §5.0).

    camera+v4l2:///dev/video0?width=1280&height=720&fps=30&exposure=80&calib=cam.yaml
    camera+file:///data/run.avi?calib=cam.yaml&pace=fast
    camera+file:///data/frames?fps=30&calib=cam.yaml&loop=1&epoch_ns=…   (a folder of images)
    camera+synthetic://?scene=S2&seed=0&width=1280&height=720&fps=30&fault=lost@20%2B1.5

Options common to all: dict (DICT_4X4_50), id (0), marker_mm (60), calib (OpenCV YAML/JSON or ROS
camera_info), ref_id / ref_mm (a patient-fixed reference marker), frame (tracker | reference: express the
probe pose in the reference marker's frame), extrinsic (FileStorage `camera_to_world`, 4x4, mm: poses in
that world frame instead of the camera frame), refine (edges | apriltag | subpix), max_rms_px, min_side_px,
max_view_deg, min_border_px, corner_px (corner noise for the covariance).

The synthetic camera's `fault=lost@T+D,...` (seconds of scene time from `epoch_ns`) makes it vanish for D s
as an unplugged USB camera does: reads and opens fail with DeviceDisconnected until the window is over.

Samples: one PoseSample per frame and tool ("probe", and "reference" when ref_id is set), stamped with the
capture instant on the monotonic clock and the frame index; status MISSING when the marker is not seen,
REJECTED when a quality gate refuses it (the measured pose is still carried), quality = reprojection RMS
(px), cov_p_mm2 / cov_r_rad2 from the corner-noise model. The probe pose is of the probe-marker frame
(`marker.PROBE_IN_FACE`), marker -> tracker.
"""

from __future__ import annotations

import abc
import logging
import math
import os
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any
from urllib.parse import unquote, urlsplit

import cv2
import numpy as np
from numpy.typing import NDArray

from seedloc.drivers.base import (
    Device,
    DeviceConfigError,
    DeviceDisconnected,
    DeviceEnded,
    DevicePermissionError,
    DeviceTimeout,
    Sample,
    UrlOptions,
    no_pose,
)
from seedloc.drivers.camera.marker import (
    PROBE_IN_FACE,
    REFERENCE_IN_FACE,
    MarkerDetector,
    MarkerPose,
    MarkerSpec,
    PoseTracker,
    QualityGates,
    Refine,
    Transform,
)
from seedloc.drivers.camera.model import CalibrationFileError, CameraModel, load_extrinsic
from seedloc.drivers.camera.render import Imaging, Renderer, marker_target
from seedloc.drivers.faults import parse_faults
from seedloc.drivers.scene import Scene, SceneClock, scene_from_query
from seedloc.estimator.geometry import matrix_to_quat
from seedloc.estimator.samples import PoseSample, PoseStatus

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
U8Array = NDArray[np.uint8]

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm"}


def image_files(folder: Path | str) -> list[Path]:
    """The images in a folder (IMAGE_SUFFIXES, any case), in name order; DeviceConfigError if none."""
    files = sorted(f for f in Path(folder).iterdir() if f.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise DeviceConfigError(f"{folder}: no images ({', '.join(sorted(IMAGE_SUFFIXES))})")
    return files


@dataclass(frozen=True)
class Frame:
    """One grey frame. capture_ns: when it was exposed, on the time.monotonic_ns() clock.

    truth (synthetic only): face -> camera pose (R, t_mm) of every rendered marker id.
    """

    index: int
    capture_ns: int
    gray: U8Array
    truth: dict[int, tuple[FloatArray, FloatArray]] | None = None


class FrameSource(abc.ABC):
    """Where frames come from. `camera` is the model the source knows (synthetic), else None."""

    camera: CameraModel | None = None
    dropped: int = 0

    @abc.abstractmethod
    def open(self) -> None: ...

    @abc.abstractmethod
    def grab(self, timeout_s: float) -> Frame | None:
        """The next frame, or None when none is due within timeout_s."""

    @abc.abstractmethod
    def close(self) -> None: ...


# ----- V4L2 --------------------------------------------------------------------------------------------
class V4L2Source(FrameSource):
    """A UVC camera through OpenCV's V4L2 backend: MJPG, fixed size and rate, one buffer, manual exposure.

    Settings are applied once before the first read (each of FOURCC, size and BUFFERSIZE restarts the
    stream) and read back, since the driver may clamp a value silently. MJPG buffers are decoded straight
    to grey (CONVERT_RGB off): ArUco needs only grey, and that halves the decode cost. The capture time is
    the V4L2 buffer timestamp (CAP_PROP_POS_MSEC) when it is on the monotonic clock, else host receipt.
    """

    def __init__(
        self,
        device: str | int,
        width: int,
        height: int,
        fps: float,
        fourcc: str = "MJPG",
        buffers: int = 1,
        exposure: float | None = None,
        gain: float | None = None,
        focus: float | None = None,
    ) -> None:
        self.device = device
        self.width, self.height, self.fps = width, height, fps
        self.fourcc, self.buffers = fourcc, buffers
        self.exposure, self.gain, self.focus = exposure, gain, focus
        self._cap: cv2.VideoCapture | None = None
        self._index = 0
        self._device_clock: bool | None = None

    def open(self) -> None:
        if isinstance(self.device, str):
            if not os.path.exists(self.device):
                raise DeviceDisconnected(f"camera {self.device} does not exist (unplugged?)")
            if not os.access(self.device, os.R_OK | os.W_OK):
                raise DevicePermissionError(
                    f"no access to {self.device}: add the user to the 'video' group or install the udev rule"
                )
        cap = cv2.VideoCapture(self.device, cv2.CAP_V4L2)
        if not cap.isOpened():
            cap.release()
            raise DeviceDisconnected(f"camera {self.device} did not open with V4L2")
        cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter.fourcc(*self.fourcc))
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.width)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height)
        cap.set(cv2.CAP_PROP_FPS, self.fps)
        cap.set(cv2.CAP_PROP_BUFFERSIZE, self.buffers)  # stale frames add up to 4 × 33 ms of latency
        cap.set(cv2.CAP_PROP_CONVERT_RGB, 0)
        if self.exposure is not None:
            cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, 1)  # raw V4L2 menu value: 1 = manual
            cap.set(cv2.CAP_PROP_EXPOSURE, self.exposure)  # UVC unit 100 µs
        if self.gain is not None:
            cap.set(cv2.CAP_PROP_GAIN, self.gain)
        if self.focus is not None:
            cap.set(cv2.CAP_PROP_AUTOFOCUS, 0)  # focus must stay where the calibration was made
            cap.set(cv2.CAP_PROP_FOCUS, self.focus)
        w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        if (w, h) != (self.width, self.height):
            cap.release()
            raise DeviceConfigError(
                f"camera {self.device} gives {w}x{h}, not the requested {self.width}x{self.height}"
            )
        for prop, want, name in (
            (cv2.CAP_PROP_FPS, self.fps, "fps"),
            (cv2.CAP_PROP_EXPOSURE, self.exposure, "exposure"),
            (cv2.CAP_PROP_GAIN, self.gain, "gain"),
            (cv2.CAP_PROP_FOCUS, self.focus, "focus"),
        ):
            got = cap.get(prop)
            if want is not None and abs(got - want) > 1e-3 * max(abs(want), 1.0):
                log.warning(
                    "camera %s: %s is %g, asked for %g (the driver clamped it)", self.device, name, got, want
                )
        self._cap = cap
        self._index = 0
        self._device_clock = None

    def grab(self, timeout_s: float) -> Frame | None:
        cap = self._cap
        if cap is None:
            raise DeviceDisconnected("camera is closed")
        ok, buf = cap.read()  # blocks for at most one frame period on a streaming camera
        host_ns = time.monotonic_ns()
        if not ok or buf is None:
            raise DeviceTimeout(f"camera {self.device}: no frame (stalled or unplugged)")
        gray = _to_gray(buf)
        if gray is None:
            self.dropped += 1
            return None
        stamp_ms = cap.get(cv2.CAP_PROP_POS_MSEC)
        if self._device_clock is None:
            self._device_clock = stamp_ms > 0 and abs(stamp_ms * 1e6 - host_ns) < 1e9
            if not self._device_clock:
                log.warning(
                    "camera %s: buffer timestamps are not on CLOCK_MONOTONIC; using receipt time", self.device
                )
        capture_ns = round(stamp_ms * 1e6) if self._device_clock else host_ns
        frame = Frame(self._index, capture_ns, gray)
        self._index += 1
        return frame

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


def _to_gray(buf: NDArray[Any]) -> U8Array | None:
    if buf.ndim == 2 and buf.shape[0] == 1:  # raw MJPG bytes
        img = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
        return None if img is None else np.asarray(img, dtype=np.uint8)
    if buf.ndim == 3 and buf.shape[2] == 3:
        return np.asarray(cv2.cvtColor(buf, cv2.COLOR_BGR2GRAY), dtype=np.uint8)
    if buf.ndim == 3 and buf.shape[2] == 2:  # YUYV without conversion: channel 0 is luma
        return np.ascontiguousarray(buf[:, :, 0])
    return np.asarray(buf, dtype=np.uint8) if buf.ndim == 2 else None


# ----- files -------------------------------------------------------------------------------------------
class FileSource(FrameSource):
    """A video file (FFMPEG; frame times from its PTS) or a folder of images (frame k at k / fps).

    pace "realtime": frame k is delivered when its time since the first frame has passed on the host
    clock; "fast": as fast as they decode. Either way capture_ns = start + frame time, so the samples carry
    the recording's time line. At the end: loop again (loop=1), or raise DeviceEnded ("end of file after N
    frames"), on every later grab too, so a reader stops instead of re-opening and repeating the file.

    epoch_ns (optional): the start is that CLOCK_MONOTONIC instant instead of the open, so a pre-rendered
    scene keeps time with emulators on the same epoch; with real-time pacing an open after it starts at the
    frame due then (with loop=1, at its place in the lap), as a live camera or the synthetic source would,
    a re-open after a fault included.
    """

    def __init__(
        self,
        path: str,
        pace: str = "realtime",
        fps: float | None = None,
        loop: bool = False,
        epoch_ns: int | None = None,
    ) -> None:
        if pace not in ("realtime", "fast"):
            raise DeviceConfigError(f"pace must be 'realtime' or 'fast', got {pace!r}")
        self.path = path
        self.pace = pace
        self.fps = fps
        self.loop = loop
        self.epoch_ns = epoch_ns
        self._cap: cv2.VideoCapture | None = None
        self._images: list[Path] = []
        self._k = 0
        self._index = 0
        self._start_ns = 0
        self._lap_offset_s = 0.0
        self._last_t_s = 0.0
        self._pending: tuple[float, U8Array] | None = None

    def open(self) -> None:
        p = Path(self.path)
        if p.is_dir():
            self._images = image_files(self.path)
        elif p.is_file():
            cap = cv2.VideoCapture(str(p), cv2.CAP_FFMPEG)
            if not cap.isOpened():
                cap.release()
                raise DeviceConfigError(f"{self.path}: not a video file OpenCV can read")
            self._cap = cap
            if self.fps is None:
                fps = cap.get(cv2.CAP_PROP_FPS)
                self.fps = fps if fps > 0 else 30.0
        else:
            raise DeviceConfigError(f"{self.path}: no such file or folder")
        if self.fps is None:
            self.fps = 30.0
        self._k = 0
        self._index = 0
        self._start_ns = time.monotonic_ns() if self.epoch_ns is None else self.epoch_ns
        self._lap_offset_s = 0.0
        self._last_t_s = 0.0
        self._pending = None
        if self.epoch_ns is not None and self.pace == "realtime":
            self._skip_to(math.floor((time.monotonic_ns() - self.epoch_ns) * 1e-9 * self.fps))

    def _skip_to(self, k: int) -> None:
        """Start at frame k of the time line (k // frames laps in) instead of frame 0."""
        assert self.fps is not None
        if self._images:
            n = len(self._images)
        else:
            n = int(self._cap.get(cv2.CAP_PROP_FRAME_COUNT)) if self._cap is not None else 0
        if k <= 0 or n <= 0:  # not due yet, or a container that does not say its length: from the start
            return
        if k >= n and not self.loop:
            self.close()
            raise DeviceEnded(
                f"{self.path}: file ended after {n} frames (end of file, before the reader came)"
            )
        lap, k = divmod(k, n)
        self._lap_offset_s = lap * n / self.fps
        self._index = lap * n + k
        self._k = k
        if self._cap is not None:
            self._cap.set(cv2.CAP_PROP_POS_FRAMES, k)

    def _next(self) -> tuple[float, U8Array] | None:
        """(frame time s, grey) of the next frame of this lap, or None at the end."""
        assert self.fps is not None
        if self._images:
            if self._k >= len(self._images):
                return None
            img = cv2.imread(str(self._images[self._k]), cv2.IMREAD_GRAYSCALE)
            if img is None:
                raise DeviceConfigError(f"{self._images[self._k]}: unreadable image")
            t = self._k / self.fps
        else:
            assert self._cap is not None
            ok, bgr = self._cap.read()
            if not ok or bgr is None:
                return None
            pos = self._cap.get(cv2.CAP_PROP_POS_MSEC)
            t = pos * 1e-3 if pos >= 0 else self._k / self.fps
            img = _to_gray(bgr)
            if img is None:
                return None
        self._k += 1
        return t, np.asarray(img, dtype=np.uint8)

    def grab(self, timeout_s: float) -> Frame | None:
        if self._pending is None:
            nxt = self._next()
            if nxt is None:
                if not self.loop:
                    raise DeviceEnded(f"{self.path}: file ended after {self._index} frames (end of file)")
                assert self.fps is not None
                self._lap_offset_s = self._last_t_s + 1.0 / self.fps
                self._rewind()
                nxt = self._next()
                if nxt is None:
                    raise DeviceDisconnected(f"{self.path}: empty after rewind")
            self._pending = (nxt[0] + self._lap_offset_s, nxt[1])
        t_s, gray = self._pending
        due_ns = self._start_ns + round(t_s * 1e9)
        if self.pace == "realtime":
            wait_s = (due_ns - time.monotonic_ns()) * 1e-9
            if wait_s > timeout_s:
                time.sleep(max(timeout_s, 0.0))
                return None
            if wait_s > 0:
                time.sleep(wait_s)
        self._pending = None
        self._last_t_s = t_s
        frame = Frame(self._index, due_ns, gray)
        self._index += 1
        return frame

    def _rewind(self) -> None:
        self._k = 0
        if self._cap is not None:
            self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


# ----- synthetic ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SyntheticOptions:
    """How the synthetic camera forms its frames: `imaging` is the base of every frame, whose blur and gain
    then vary from frame to frame."""

    fps: float = 30.0
    # Supersampling 2 keeps a 1280×720 stream at 30 fps, accuracy as with 3.
    imaging: Imaging = field(default_factory=lambda: Imaging(ss=2))
    lighting: float = 0.15  # amplitude of the slow gain change (0.15 = ±15 %)
    occlusion: float = 0.0  # fraction of frames in which a finger covers part of the probe marker
    pace: str = "realtime"
    lost_s: tuple[tuple[float, float], ...] = ()  # (start, end) windows, seconds after the epoch


def parse_lost(spec: str) -> tuple[tuple[float, float], ...]:
    """`lost@T+D,lost@T+D` (drivers/faults.py) -> ((T, T + D), ...); DeviceConfigError names the bad item."""
    return tuple(
        (f.at_s, f.at_s + (f.duration_s or 0.0)) for f in parse_faults(spec, ("lost",), "camera", ("lost",))
    )


class SyntheticSource(FrameSource):
    """Frames of the emulated scene: the probe marker (and optionally the reference marker) rendered at
    the scene's true poses, frame k at scene time k / fps (looping with the scene).

    The scene's tracker frame is the camera frame (scenario S2 places the seed about 40 cm in front).
    Pacing "realtime" follows a SceneClock like every emulator (a late reader loses frames, as a one-buffer
    camera does, and they are counted as dropped); "fast" renders back to back.
    """

    camera: CameraModel  # always known: the frames are rendered with it

    def __init__(
        self,
        scene: Scene,
        camera: CameraModel,
        probe: MarkerSpec,
        reference: MarkerSpec | None,
        options: SyntheticOptions,
        epoch_ns: int | None = None,
    ) -> None:
        if options.pace not in ("realtime", "fast"):
            raise DeviceConfigError(f"pace must be 'realtime' or 'fast', got {options.pace!r}")
        if float(scene.seed_mm[2]) < 100.0:
            raise DeviceConfigError(
                "the scene does not place the seed in front of the camera (tracker z > 100 mm); use scene=S2"
            )
        self.scene = scene
        self.camera = camera
        self.probe = probe
        self.reference = reference
        self.options = options
        self.epoch_ns = epoch_ns
        self._renderer: Renderer | None = None
        self._targets = {probe.marker_id: marker_target(probe.dictionary, probe.marker_id, probe.side_mm)}
        if reference is not None:
            self._targets[reference.marker_id] = marker_target(
                reference.dictionary, reference.marker_id, reference.side_mm
            )
        self._clock: SceneClock | None = None
        self._k = 0

    def open(self) -> None:
        if self._renderer is None:
            self._renderer = Renderer(self.camera, rng_seed=self.scene.rng_seed)
        if self.epoch_ns is None:  # scene time 0 is the first open; a re-open after a fault goes on from it
            self.epoch_ns = time.monotonic_ns()
        epoch = self.epoch_ns
        self._check_lost(epoch, time.monotonic_ns())
        self._clock = SceneClock(epoch, self.scene.motion.duration_s)
        self._k = max(0, math.floor((time.monotonic_ns() - epoch) * 1e-9 * self.options.fps))
        if self.options.pace == "fast":
            self._k = 0

    def frame_truth(self, k: int) -> dict[int, tuple[FloatArray, FloatArray]]:
        """Face -> camera poses of the rendered markers in frame k."""
        t = (k / self.options.fps) % self.scene.motion.duration_s
        r_probe, p_probe = self.scene.pose_at(t)
        face = Transform(np.asarray(r_probe), np.asarray(p_probe)).compose(PROBE_IN_FACE.inverse())
        out = {self.probe.marker_id: (face.R, face.t)}
        if self.reference is not None:
            r_ref, p_ref = self.scene.reference_pose()
            ref = Transform(r_ref, p_ref).compose(REFERENCE_IN_FACE.inverse())
            out[self.reference.marker_id] = (ref.R, ref.t)
        return out

    def _check_lost(self, epoch_ns: int, now_ns: int) -> None:
        t = (now_ns - epoch_ns) * 1e-9
        for start, end in self.options.lost_s:
            if start <= t < end:
                raise DeviceDisconnected(f"synthetic camera lost (emulated unplug, back at {end:.1f} s)")

    def grab(self, timeout_s: float) -> Frame | None:
        if self._clock is None or self._renderer is None:
            raise DeviceDisconnected("synthetic camera is closed")
        fps = self.options.fps
        epoch = self._clock.epoch_ns
        self._check_lost(epoch, time.monotonic_ns())
        if self.options.pace == "realtime":
            now = time.monotonic_ns()
            k_now = math.floor((now - epoch) * 1e-9 * fps)
            if k_now > self._k:  # the reader was late: the camera kept only the newest frame
                self.dropped += k_now - self._k
                self._k = k_now
            due_ns = epoch + round(self._k / fps * 1e9)
            wait_s = (due_ns - now) * 1e-9
            if wait_s > timeout_s:
                time.sleep(max(timeout_s, 0.0))
                return None
            if wait_s > 0:
                time.sleep(wait_s)
        k = self._k
        self._k += 1
        truth = self.frame_truth(k)
        gray = self._render(k, truth)
        return Frame(k, epoch + round(k / fps * 1e9), gray, truth)

    def _render(self, k: int, truth: dict[int, tuple[FloatArray, FloatArray]]) -> U8Array:
        assert self._renderer is not None
        o = self.options
        rng = np.random.default_rng([self.scene.rng_seed, 4242, k])
        t = k / o.fps
        gain = 1.0 + o.lighting * (
            0.7 * math.sin(2 * math.pi * t / 7.0) + 0.3 * math.sin(2 * math.pi * t / 1.3)
        )
        imaging = replace(
            o.imaging, blur_px=o.imaging.blur_px * float(rng.uniform(0.85, 1.15)), gain=o.imaging.gain * gain
        )
        targets = [(self._targets[mid], r, p) for mid, (r, p) in truth.items()]
        occluders = []
        if o.occlusion > 0 and rng.uniform() < o.occlusion:
            r, p = truth[self.probe.marker_id]
            h = self.probe.side_mm / 2
            corner = rng.integers(4)
            # A finger tip over one corner: a blob reaching ~0.3 of the side into the marker.
            sx, sy = (-1, 1, 1, -1)[corner], (1, 1, -1, -1)[corner]
            pts = np.array(
                [
                    [sx * h * 1.6, sy * h * 1.6, 0],
                    [sx * h * 0.4, sy * h * 1.6, 0],
                    [sx * h * 0.4, sy * h * 0.4, 0],
                    [sx * h * 1.6, sy * h * 0.4, 0],
                ]
            )
            occluders.append((self.camera.project(pts, r, p), 150))
        return self._renderer.render(targets, imaging, occluders)

    def close(self) -> None:
        self._clock = None


# ----- the pose device -----------------------------------------------------------------------------------
# What a frame tap is handed for every processed frame: the frame, the camera model in use, and the
# transform from the estimate's frame (tracker, world or reference marker) to the camera, or None when it
# is unknown in this frame (frame=reference and the reference not accepted). Runs on the reader thread.
FrameTap = Callable[[Frame, CameraModel, Transform | None], None]


class CameraDevice(Device):
    """Marker poses from a frame source. One reader thread owns it (not thread-safe).

    `frame_tap` (optional) sees every processed frame on the reader thread and must return at once
    (service/camera_frames.py hands the frame to its own encoder thread).
    """

    kind = "pose"

    def __init__(
        self,
        url: str,
        source: FrameSource,
        probe: MarkerSpec,
        reference: MarkerSpec | None = None,
        calib: CameraModel | None = None,
        gates: QualityGates | None = None,
        refine: Refine = Refine.EDGES,
        in_reference: bool = False,
        extrinsic: Transform | None = None,
    ) -> None:
        super().__init__(url)
        if in_reference and reference is None:
            raise DeviceConfigError(f"frame=reference needs ref_id in {url!r}")
        if reference is not None and reference.marker_id == probe.marker_id:
            raise DeviceConfigError(f"ref_id must differ from id in {url!r}")
        self.source = source
        self.probe = probe
        self.reference = reference
        self.calib = calib
        self.gates = gates if gates is not None else QualityGates()
        self.refine = refine
        self.in_reference = in_reference
        self.extrinsic = extrinsic if extrinsic is not None else Transform(np.eye(3), np.zeros(3))
        self.camera: CameraModel | None = None
        self._detector: MarkerDetector | None = None
        self._trackers: dict[str, PoseTracker] = {}
        self.counts: Counter[str] = Counter()
        self.frame_tap: FrameTap | None = None
        self._world_to_camera = self.extrinsic.inverse()

    def _open(self) -> None:
        self.source.open()
        self._detector = None  # built at the first frame, once the image size is known

    def _close(self) -> None:
        self.source.close()

    def _setup(self, width: int, height: int) -> None:
        cam = self.calib or self.source.camera
        if cam is None:
            log.warning(
                "%s: no calib= file; assuming a 70° field of view (poses will be approximate)", self.url
            )
            cam = CameraModel.default(width, height)
        if cam.size != (width, height):
            raise DeviceConfigError(
                f"{self.url}: frames are {width}x{height} but the calibration is for {cam.width}x{cam.height}"
            )
        self.camera = cam
        ids = [self.probe.marker_id] + ([self.reference.marker_id] if self.reference else [])
        self._detector = MarkerDetector(self.probe.dictionary, ids, self.refine, cam)
        self._trackers = {"probe": PoseTracker(self.probe, cam, self.gates)}
        if self.reference is not None:
            self._trackers["reference"] = PoseTracker(self.reference, cam, self.gates)

    def _read(self, timeout_s: float) -> list[Sample]:
        frame = self.source.grab(timeout_s)
        self.stats.extra["dropped_frames"] = self.source.dropped
        if frame is None:
            return []
        if self._detector is None:
            self._setup(frame.gray.shape[1], frame.gray.shape[0])
        return self.process(frame)

    def process(self, frame: Frame) -> list[Sample]:
        """Poses of one frame (public so recorded frames can be re-run through the same pipeline)."""
        if self._detector is None:
            self._setup(frame.gray.shape[1], frame.gray.shape[0])
        assert self._detector is not None
        detections = self._detector.detect(frame.gray)
        self.counts["frames"] += 1
        poses = {
            tool: tr.update(detections.get(tr.spec.marker_id), frame.capture_ns)
            for tool, tr in self._trackers.items()
        }
        for mp in poses.values():
            if mp.reasons:
                log.debug(
                    "frame %d marker %d refused (%s): rms %.3f px, side %.0f px, view %.0f°, border %.0f px",
                    frame.index,
                    mp.marker_id,
                    ", ".join(mp.reasons),
                    mp.rms_px,
                    mp.side_px,
                    mp.view_deg,
                    mp.border_px,
                )
            for reason in mp.reasons:
                self.counts[f"rejected_{reason}"] += 1
            for flag in mp.flags:
                self.counts[f"flag_{flag}"] += 1
        out: list[Sample] = []
        ref_tf = None
        ref_pose = poses.get("reference")
        if ref_pose is not None:
            ref_tf = self._to_tracker(ref_pose, REFERENCE_IN_FACE)
            out.append(self._sample(frame, "reference", ref_pose, ref_tf))
        probe_pose = poses["probe"]
        probe_tf = self._to_tracker(probe_pose, PROBE_IN_FACE)
        if self.in_reference and probe_tf is not None:
            if ref_tf is None or ref_pose is None or not ref_pose.accepted:
                self.counts["no_reference"] += 1
                out.insert(0, self._missing(frame, "probe"))
                self._publish_counts()
                self._tap(frame, ref_pose)
                return out
            probe_tf = ref_tf.inverse().compose(probe_tf)
        out.insert(0, self._sample(frame, "probe", probe_pose, probe_tf))
        self._publish_counts()
        self._tap(frame, ref_pose)
        return out

    def _tap(self, frame: Frame, ref_pose: MarkerPose | None) -> None:
        if self.frame_tap is None or self.camera is None:
            return
        if self.in_reference:  # the estimate is in the reference marker's frame, which moves in the image
            to_cam = None
            if (
                ref_pose is not None
                and ref_pose.accepted
                and ref_pose.R is not None
                and ref_pose.t_mm is not None
            ):
                to_cam = Transform(ref_pose.R, ref_pose.t_mm).compose(REFERENCE_IN_FACE)
        else:  # the tracker frame: the camera frame, or the extrinsic's world frame
            to_cam = self._world_to_camera
        try:
            self.frame_tap(frame, self.camera, to_cam)
        except Exception:  # a viewer's video must never cost a pose
            log.exception("%s: frame tap failed", self.url)

    def _publish_counts(self) -> None:
        self.stats.extra.update(self.counts)
        self.stats.extra["dropped_frames"] = self.source.dropped

    def _to_tracker(self, mp: MarkerPose, tool_in_face: Transform) -> Transform | None:
        if mp.R is None or mp.t_mm is None:
            return None
        cov = mp.cov6 if mp.cov6 is not None else np.zeros((6, 6))
        face = Transform(mp.R, mp.t_mm, cov)
        return self.extrinsic.compose(face.compose(tool_in_face))

    @staticmethod
    def _missing(frame: Frame, tool: str) -> PoseSample:
        # Covariances that say "no information" rather than None ("use the spec"), so a track of camera
        # samples keeps per-pose covariances throughout.
        return no_pose(frame.capture_ns, frame.index, PoseStatus.MISSING, tool, _NO_INFO_P, _NO_INFO_R)

    def _sample(self, frame: Frame, tool: str, mp: MarkerPose, tf: Transform | None) -> PoseSample:
        if not mp.seen or tf is None:
            return self._missing(frame, tool)
        q = matrix_to_quat(tf.R)
        cov_r, cov_p = tf.cov6[:3, :3], tf.cov6[3:, 3:]
        return PoseSample(
            host_ns=frame.capture_ns,
            counter=frame.index,
            q_wxyz=(float(q[0]), float(q[1]), float(q[2]), float(q[3])),
            p_mm=(float(tf.t[0]), float(tf.t[1]), float(tf.t[2])),
            status=PoseStatus.OK if mp.accepted else PoseStatus.REJECTED,
            tool=tool,
            quality=mp.rms_px,
            cov_p_mm2=_mat3(cov_p),
            cov_r_rad2=_mat3(cov_r),
        )


_NO_INFO_P = ((1e6, 0.0, 0.0), (0.0, 1e6, 0.0), (0.0, 0.0, 1e6))  # (1 m)²
_NO_INFO_R = ((10.0, 0.0, 0.0), (0.0, 10.0, 0.0), (0.0, 0.0, 10.0))  # (3 rad)²


def _mat3(
    m: FloatArray,
) -> tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]:
    return (
        (float(m[0, 0]), float(m[0, 1]), float(m[0, 2])),
        (float(m[1, 0]), float(m[1, 1]), float(m[1, 2])),
        (float(m[2, 0]), float(m[2, 1]), float(m[2, 2])),
    )


# ----- URL -----------------------------------------------------------------------------------------------
_COMMON = {
    "dict",
    "id",
    "marker_mm",
    "calib",
    "ref_id",
    "ref_mm",
    "frame",
    "extrinsic",
    "refine",
    "max_rms_px",
    "min_side_px",
    "max_view_deg",
    "min_border_px",
    "corner_px",
}
_V4L2 = {"width", "height", "fps", "fourcc", "buffers", "exposure", "gain", "focus"}
_FILE = {"pace", "fps", "loop", "epoch_ns"}
_SYNTH = {
    "fault",
    "scene",
    "seed",
    "epoch_ns",
    "width",
    "height",
    "fps",
    "blur",
    "noise",
    "jpeg",
    "lighting",
    "occlusion",
    "ss",
    "pace",
}


def from_url(url: str) -> CameraDevice:
    """The camera device a camera+v4l2 / camera+file / camera+synthetic URL names (not yet opened)."""
    parts = urlsplit(url)
    scheme = parts.scheme
    allowed = _COMMON | {"camera+v4l2": _V4L2, "camera+file": _FILE, "camera+synthetic": _SYNTH}.get(
        scheme, set()
    )
    q = UrlOptions(url, allowed)
    try:
        probe = MarkerSpec(
            _dictionary(q.text("dict", "DICT_4X4_50")), q.integer("id", 0), q.number("marker_mm", 60)
        )
        reference = None
        if "ref_id" in q:
            reference = MarkerSpec(
                probe.dictionary, q.integer("ref_id", 0), q.number("ref_mm", q.number("marker_mm", 60))
            )
        calib = CameraModel.load(q.raw["calib"]) if "calib" in q else None
        extrinsic = None
        if "extrinsic" in q:
            r, t = load_extrinsic(q.raw["extrinsic"])
            extrinsic = Transform(r, t)
        gates = QualityGates(**_url_fields(QualityGates(), q, _GATE_OPTIONS))
        refine = Refine(q.text("refine", "edges"))
        frame = q.text("frame", "tracker")
        if frame not in ("tracker", "reference"):
            raise DeviceConfigError(f"frame must be 'tracker' or 'reference', got {frame!r}")
        source = _source(url, q, probe, reference)
    except CalibrationFileError as exc:
        raise DeviceConfigError(f"{url!r}: {exc}") from exc
    except (ValueError, KeyError) as exc:
        if isinstance(exc, DeviceConfigError):
            raise
        raise DeviceConfigError(f"bad option in {url!r}: {exc}") from exc
    return CameraDevice(url, source, probe, reference, calib, gates, refine, frame == "reference", extrinsic)


# field -> URL option, for the options read as they are (a number, an integer or a word)
_GATE_OPTIONS = {
    "max_rms_px": "max_rms_px",
    "min_side_px": "min_side_px",
    "max_view_deg": "max_view_deg",
    "min_border_px": "min_border_px",
    "corner_sigma_px": "corner_px",
}
_SYNTHETIC_OPTIONS = {"fps": "fps", "lighting": "lighting", "occlusion": "occlusion", "pace": "pace"}
_IMAGING_OPTIONS = {"blur_px": "blur", "noise_dn": "noise", "jpeg_quality": "jpeg", "ss": "ss"}


def _url_fields(defaults: object, q: UrlOptions, option_of: dict[str, str]) -> dict[str, Any]:
    """Field values from the URL (field -> option name), each parsed as its default in `defaults` is
    typed (int, float or str), and that default where the option is absent."""
    out: dict[str, Any] = {}
    for name, option in option_of.items():
        default = getattr(defaults, name)
        if isinstance(default, int):
            out[name] = q.integer(option, default)
        elif isinstance(default, float):
            out[name] = q.number(option, default)
        else:
            out[name] = q.text(option, default)
    return out


def _dictionary(name: str) -> int:
    key = name.upper() if name.upper().startswith("DICT_") else f"DICT_{name.upper()}"
    value = getattr(cv2.aruco, key, None)
    if not isinstance(value, int):
        raise DeviceConfigError(f"unknown ArUco dictionary {name!r} (e.g. DICT_4X4_50)")
    return value


def _source(url: str, q: UrlOptions, probe: MarkerSpec, reference: MarkerSpec | None) -> FrameSource:
    parts = urlsplit(url)
    scheme, netloc, path = parts.scheme, parts.netloc, unquote(parts.path)
    if scheme == "camera+v4l2":
        dev: str | int = path if path else int(netloc or "0")
        return V4L2Source(
            dev,
            q.integer("width", 1280),
            q.integer("height", 720),
            q.number("fps", 30),
            fourcc=q.text("fourcc", "MJPG"),
            buffers=q.integer("buffers", 1),
            exposure=q.number("exposure", math.nan) if "exposure" in q else None,
            gain=q.number("gain", math.nan) if "gain" in q else None,
            focus=q.number("focus", math.nan) if "focus" in q else None,
        )
    if scheme == "camera+file":
        if not path:
            raise DeviceConfigError("camera+file needs a path: camera+file:///path/video.avi")
        return FileSource(
            path,
            q.text("pace", "realtime"),
            q.number("fps", math.nan) if "fps" in q else None,
            q.text("loop", "0") == "1",
            q.integer("epoch_ns", 0) if "epoch_ns" in q else None,
        )
    if scheme == "camera+synthetic":
        scene_q: dict[str, str] = {k: q.raw[k] for k in ("scene", "seed") if k in q}
        scene_q.setdefault("scene", "S2")
        try:
            scene = scene_from_query(scene_q)
        except KeyError as exc:
            raise DeviceConfigError(str(exc.args[0])) from None
        width, height = q.integer("width", 1280), q.integer("height", 720)
        base = SyntheticOptions()
        opts = SyntheticOptions(
            **_url_fields(base, q, _SYNTHETIC_OPTIONS),
            imaging=replace(base.imaging, **_url_fields(base.imaging, q, _IMAGING_OPTIONS)),
            lost_s=parse_lost(q.text("fault")),
        )
        epoch = q.integer("epoch_ns", 0) if "epoch_ns" in q else None
        return SyntheticSource(scene, CameraModel.default(width, height), probe, reference, opts, epoch)
    raise DeviceConfigError(f"not a camera URL scheme: {scheme!r}")
