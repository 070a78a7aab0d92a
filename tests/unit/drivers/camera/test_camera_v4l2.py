"""The V4L2 source against a stand-in VideoCapture (no camera here): settings, read-back, clocks, decode."""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import ClassVar

import cv2
import numpy as np
import pytest

from seedloc.drivers.base import DeviceTimeout, open_url
from seedloc.drivers.camera import source as source_mod
from seedloc.drivers.camera.model import CameraModel
from seedloc.drivers.camera.render import Imaging, Renderer, marker_target
from seedloc.estimator.samples import PoseStatus


class FakeCapture:
    """Behaves like cv2.VideoCapture on a UVC camera with CONVERT_RGB off: MJPG bytes as a 1×N array."""

    instances: ClassVar[list[FakeCapture]] = []

    def __init__(
        self, device: object, api: int, jpeg: bytes, clock_offset_ms: float, clamp_exposure: float
    ) -> None:
        self.device, self.api = device, api
        self.props: dict[int, float] = {cv2.CAP_PROP_FRAME_WIDTH: 640.0, cv2.CAP_PROP_FRAME_HEIGHT: 360.0}
        self.sets: list[tuple[int, float]] = []
        self.jpeg = np.frombuffer(jpeg, np.uint8).reshape(1, -1)
        self.clock_offset_ms = clock_offset_ms
        self.clamp_exposure = clamp_exposure
        self.fail = False
        self.released = False
        self.stamps_ms: list[float] = []  # every buffer stamp handed out
        FakeCapture.instances.append(self)

    def isOpened(self) -> bool:
        return True

    def set(self, prop: int, value: float) -> bool:
        self.sets.append((prop, value))
        if prop in (cv2.CAP_PROP_FRAME_WIDTH, cv2.CAP_PROP_FRAME_HEIGHT):
            return True  # this camera has one mode, 640x360, and keeps it
        if prop == cv2.CAP_PROP_EXPOSURE:
            value = min(value, self.clamp_exposure)
        self.props[prop] = value
        return True

    def get(self, prop: int) -> float:
        if prop == cv2.CAP_PROP_POS_MSEC:
            self.stamps_ms.append(time.monotonic_ns() * 1e-6 - 5.0 + self.clock_offset_ms)
            return self.stamps_ms[-1]
        return self.props.get(prop, 0.0)

    def read(self) -> tuple[bool, np.ndarray | None]:
        if self.fail:
            return False, None
        return True, self.jpeg

    def release(self) -> None:
        self.released = True


@pytest.fixture
def jpeg_frame() -> bytes:
    cam = CameraModel.default(640, 360)
    target = marker_target(cv2.aruco.DICT_4X4_50, 0, 60.0)
    img = Renderer(cam).render(
        [(target, np.diag([1.0, -1.0, -1.0]), np.array([10.0, 5.0, 300.0]))], Imaging()
    )
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert ok
    return buf.tobytes()


def _install(monkeypatch: pytest.MonkeyPatch, jpeg: bytes, clock_offset_ms: float = 0.0) -> None:
    FakeCapture.instances.clear()

    def factory(device: object, api: int) -> FakeCapture:
        return FakeCapture(device, api, jpeg, clock_offset_ms, clamp_exposure=50.0)

    monkeypatch.setattr(source_mod.cv2, "VideoCapture", factory)


def test_settings_clock_and_decode(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, jpeg_frame: bytes, caplog: pytest.LogCaptureFixture
) -> None:
    _install(monkeypatch, jpeg_frame)
    node = tmp_path / "video0"
    node.write_bytes(b"")
    calib = tmp_path / "cam.yaml"
    CameraModel.default(640, 360).save_opencv(calib)
    url = f"camera+v4l2://{node}?width=640&height=360&fps=30&exposure=80&calib={calib}"
    with caplog.at_level(logging.WARNING, logger="seedloc.drivers.camera.source"), open_url(url) as dev:
        before = time.monotonic_ns()
        samples = dev.read(0.5)
        cap = FakeCapture.instances[0]
        assert cap.api == cv2.CAP_V4L2
        sets = dict(cap.sets)
        assert sets[cv2.CAP_PROP_FOURCC] == cv2.VideoWriter.fourcc(*"MJPG")
        assert sets[cv2.CAP_PROP_BUFFERSIZE] == 1
        assert sets[cv2.CAP_PROP_CONVERT_RGB] == 0
        assert sets[cv2.CAP_PROP_AUTO_EXPOSURE] == 1  # manual
        # The device's buffer stamp (5 ms before the read, on CLOCK_MONOTONIC) is the capture time, not the
        # time the frame came in (which a loaded box delays past `before`: compare with the stamp itself).
        probe = samples[0]
        assert probe.status is PoseStatus.OK
        assert probe.host_ns in {round(ms * 1e6) for ms in cap.stamps_ms}
        assert before - 6_000_000 <= probe.host_ns
        # Face at (10, 5, 300) mm facing the camera; the probe frame shares its origin.
        assert np.linalg.norm(np.asarray(probe.p_mm) - np.array([10.0, 5.0, 300.0])) < 1.0
    assert cap.released
    assert any("exposure is 50" in r.getMessage() for r in caplog.records)


def test_foreign_clock_falls_back_to_receipt_time(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, jpeg_frame: bytes
) -> None:
    _install(monkeypatch, jpeg_frame, clock_offset_ms=-3.6e6)  # an hour off: not CLOCK_MONOTONIC
    node = tmp_path / "video0"
    node.write_bytes(b"")
    with open_url(f"camera+v4l2://{node}?width=640&height=360") as dev:
        before = time.monotonic_ns()
        s = dev.read(0.5)[0]
        assert before <= s.host_ns <= time.monotonic_ns()
        FakeCapture.instances[0].fail = True
        with pytest.raises(DeviceTimeout):
            dev.read(0.5)


def test_wrong_size_is_a_config_error(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, jpeg_frame: bytes
) -> None:
    _install(monkeypatch, jpeg_frame)
    node = tmp_path / "video0"
    node.write_bytes(b"")
    dev = open_url(f"camera+v4l2://{node}?width=1280&height=720")
    with pytest.raises(source_mod.DeviceConfigError, match="640x360"):
        dev.open()
    assert FakeCapture.instances[0].released
