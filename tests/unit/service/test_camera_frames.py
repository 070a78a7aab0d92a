"""Camera frames for viewers (service/camera_frames.py): off until a subscriber matches, at the rate cap,
downscaled with the intrinsics scaled to match, and never in the camera's way.

Real parts: the synthetic camera device (rendered frames, marker detection), the publisher on a zenoh peer
on loopback, and a second zenoh peer that subscribes as `seedloc ui` does. Counts, not wall-clock speed.
"""

from __future__ import annotations

import itertools
import json
import re
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import jsonschema
import numpy as np
import pytest
import zenoh

from seedloc.drivers.camera.marker import Transform
from seedloc.drivers.camera.model import CameraModel
from seedloc.drivers.camera.source import CameraDevice, from_url
from seedloc.service.camera_frames import FramePublisher, frame_size, scaled_intrinsics
from seedloc.service.config import ConfigError, VideoSettings, parse_config
from testkit.processes import eventually, peer
from tests.hil.support import free_port

SCHEMA = json.loads((Path(__file__).resolve().parents[3] / "service/schemas/camera-frame.json").read_text())


@pytest.fixture
def sessions() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    port = free_port()
    daemon = peer(listen=[f"tcp/127.0.0.1:{port}"])
    viewer = peer(connect=[f"tcp/127.0.0.1:{port}"])
    try:
        yield daemon, viewer
    finally:
        viewer.close()
        daemon.close()


def _read_frames(dev: CameraDevice, pub: FramePublisher, n: int) -> list[int]:
    """n frames through the device (the tap runs on this thread), the encoder idle after each one, so
    that every frame the cap lets through is published: the counts are exact."""
    indices = []
    while len(indices) < n:
        before = dev.counts["frames"]
        dev.read(0.5)
        if dev.counts["frames"] > before:
            indices.append(int(dev.counts["frames"]) - 1)
            assert pub.wait_idle(5.0)
    return indices


def test_frames_go_only_while_someone_subscribes_and_at_the_rate_cap(
    sessions: tuple[zenoh.Session, zenoh.Session],
) -> None:
    daemon, viewer = sessions
    # 30 fps camera at 1280×720 (scene time: pace=fast renders as fast as it can, stamped 1/30 s apart).
    dev = from_url("camera+synthetic://?scene=S2&width=1280&height=720&fps=30&pace=fast&ss=1")
    pub = FramePublisher(daemon, "seedloc/t", "t", VideoSettings(fps=10, width=640), wall_offset_s=1000.0)
    dev.frame_tap = pub.offer
    pub.start()
    dev.open()
    try:
        _read_frames(dev, pub, 9)
        assert not pub.watching and pub.published == 0 and pub.offered == 0  # nobody watches: nothing encoded

        sub = viewer.declare_subscriber("seedloc/t/camera/frame", zenoh.handlers.FifoChannel(1000))
        assert eventually(lambda: pub.watching), "the matching listener never saw the subscriber"
        _read_frames(dev, pub, 30)  # 1 s of camera time
        got = _collect(sub, 10)
        # 30 frames at 30 fps under a 10 fps cap: every third goes, none is dropped (encoder idle).
        assert pub.published == 10 and pub.dropped == 0, pub.stats()
        assert len(got) == 10
        metas = [m for m, _ in got]
        for m in metas:
            jsonschema.validate(m, SCHEMA)
        idx = [m["index"] for m in metas]
        assert all(b - a == 3 for a, b in itertools.pairwise(idx)), idx
        gaps = np.diff([m["t_mono_s"] for m in metas])
        assert np.all(gaps >= 0.1 - 1e-6), gaps  # never over the cap, on the frames' own capture times
        m, jpeg = got[-1]
        img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_UNCHANGED)
        assert img.shape == (360, 640) and (m["width"], m["height"]) == (640, 360)
        assert (m["source_width"], m["source_height"]) == (1280, 720)
        assert m["t_unix_s"] == pytest.approx(m["t_mono_s"] + 1000.0)
        # The synthetic camera's model, scaled by one half; the tracker frame is the camera frame.
        cam = CameraModel.default(1280, 720)
        assert np.allclose(m["K"], scaled_intrinsics(cam.K, 0.5, 0.5))
        assert np.allclose(m["dist"], cam.dist)
        assert m["estimate_to_camera"] == {"R": np.eye(3).tolist(), "t_mm": [0.0, 0.0, 0.0]}

        sub.undeclare()
        assert eventually(lambda: not pub.watching), "the publisher never saw the subscriber leave"
        published = pub.published
        _read_frames(dev, pub, 9)
        assert pub.published == published  # off again
    finally:
        dev.close()
        assert pub.stop()


def _collect(sub: Any, n: int, timeout_s: float = 5.0) -> list[tuple[dict[str, Any], bytes]]:
    """What the subscriber received: n messages, or fewer after the timeout (then a little more time, so
    that one too many would show)."""
    out: list[tuple[dict[str, Any], bytes]] = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        s = sub.try_recv()
        if s is None:
            if len(out) >= n:
                break
            time.sleep(0.01)
            continue
        assert s.encoding == zenoh.Encoding.IMAGE_JPEG
        out.append((json.loads(s.attachment.to_bytes()), s.payload.to_bytes()))
        if len(out) == n:
            deadline = min(deadline, time.monotonic() + 0.2)
    return out


def test_a_busy_encoder_drops_frames_instead_of_delaying_the_camera(
    sessions: tuple[zenoh.Session, zenoh.Session],
) -> None:
    daemon, viewer = sessions
    pub = FramePublisher(daemon, "seedloc/t", "t", VideoSettings(fps=30, width=640), wall_offset_s=0.0)
    sub = viewer.declare_subscriber("seedloc/t/camera/frame", zenoh.handlers.FifoChannel(1000))

    def matched() -> bool:
        pub._poll_matching()  # the encoder thread does this; it is not started yet
        return pub.watching

    assert eventually(matched)
    # The encoder thread is not started: it is as busy as can be. offer() still returns at once, and the
    # slot keeps only the newest frame.
    from seedloc.drivers.camera.source import Frame

    gray = np.zeros((720, 1280), np.uint8)
    cam = CameraModel.default(1280, 720)
    for k in range(20):
        pub.offer(Frame(k, 1_000_000_000 + k * 33_333_334, gray), cam, None)
    assert pub.offered == 20 and pub.dropped == 19
    pub.start()
    assert pub.wait_idle(5.0)
    assert eventually(lambda: pub.published == 1)
    got = _collect(sub, 1)
    assert len(got) == 1 and got[0][0]["index"] == 19 and got[0][0]["estimate_to_camera"] is None
    sub.undeclare()
    assert pub.stop()


def test_with_frame_reference_the_tap_gets_the_reference_to_camera_transform() -> None:
    # frame=reference: the estimate is in the reference marker's frame, which the camera sees in each frame.
    dev = from_url(
        "camera+synthetic://?scene=S2&width=640&height=360&pace=fast&ss=1&ref_id=1&frame=reference"
    )
    seen: list[Transform | None] = []
    dev.frame_tap = lambda f, c, t: seen.append(t)
    dev.open()
    try:
        for _ in range(5):
            samples = dev.read(0.5)
    finally:
        dev.close()
    ref = next(s for s in samples if s.tool == "reference")
    last = seen[-1]
    assert last is not None
    # reference → camera is the reference sample's pose (the tracker frame is the camera frame).
    from seedloc.estimator.geometry import quat_to_matrix_one

    assert np.allclose(last.R, quat_to_matrix_one(ref.q_wxyz), atol=1e-9)
    assert np.allclose(last.t, ref.p_mm, atol=1e-9)


def test_video_settings_are_validated_with_the_field_named() -> None:
    assert parse_config({}, "c.toml").video == VideoSettings(fps=10.0, width=640, jpeg_quality=70)
    cfg = parse_config({"video": {"fps": 5, "width": 800, "jpeg_quality": 80}}, "c.toml")
    assert cfg.video == VideoSettings(5.0, 800, 80)
    for bad, text in (
        ({"fps": 100}, "video.fps = 100.0 is out of range"),
        ({"width": 10}, "video.width = 10 is out of range"),
        ({"width": "640"}, "video.width must be a int"),
        ({"jpeg_quality": 5}, "video.jpeg_quality = 5 is out of range"),
        ({"rate": 5}, "unknown key(s) video.rate"),
    ):
        with pytest.raises(ConfigError, match=re.escape(text)):
            parse_config({"video": bad}, "c.toml")


def test_scaled_intrinsics_match_a_resized_image() -> None:
    # A point projected with the full-size model, mapped through the resize, lands where the scaled model
    # projects it.
    cam = CameraModel.default(1280, 720)
    w, h = frame_size(1280, 720, 640)
    assert (w, h) == (640, 360) and frame_size(640, 480, 640) == (640, 480)
    k2 = scaled_intrinsics(cam.K, w / 1280, h / 720)
    pts = np.array([[10.0, -20.0, 400.0], [-150.0, 80.0, 300.0]])
    full, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), cam.K, cam.dist)
    small, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), k2, cam.dist)
    assert np.allclose(small.reshape(-1, 2), (full.reshape(-1, 2) + 0.5) * 0.5 - 0.5)


def test_with_an_extrinsic_the_tap_gets_world_to_camera(tmp_path: Path) -> None:
    # Poses in a world frame (extrinsic=): the estimate is there too, and the camera sees it through the
    # inverse of camera_to_world.
    r = cv2.Rodrigues(np.array([0.3, -0.1, 0.2]))[0]
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = r, [100.0, -20.0, 5.0]
    fs = cv2.FileStorage(str(tmp_path / "ext.yaml"), cv2.FILE_STORAGE_WRITE)
    fs.write("camera_to_world", m)
    fs.release()
    dev = from_url(
        f"camera+synthetic://?scene=S2&width=640&height=360&pace=fast&ss=1&extrinsic={tmp_path}/ext.yaml"
    )
    seen: list[Transform | None] = []
    dev.frame_tap = lambda f, c, t: seen.append(t)
    dev.open()
    try:
        dev.read(0.5)
    finally:
        dev.close()
    t = seen[-1]
    assert t is not None
    x_cam = np.array([3.0, -4.0, 300.0])
    x_world = r @ x_cam + m[:3, 3]
    assert np.allclose(t.R @ x_world + t.t, x_cam)
