"""Camera devices by URL: synthetic stream against the scene's truth, file replay timing, config errors."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from seedloc.drivers.base import DeviceConfigError, DeviceDisconnected, DeviceEnded, open_url
from seedloc.drivers.camera.marker import Transform
from seedloc.drivers.camera.model import CameraModel
from seedloc.drivers.camera.render import Imaging
from seedloc.drivers.camera.source import CameraDevice, FileSource, SyntheticSource
from seedloc.drivers.scene import scenario
from seedloc.estimator.geometry import quat_to_matrix, rotation_angle
from seedloc.estimator.samples import PoseSample, PoseStatus

FPS = 30.0
SMALL = "width=640&height=360&pace=fast"
# S2 swings the probe over an 80° hemisphere with a 150 mm lever arm, so the marker is mostly edge-on or
# out of view; from 89.3 s to 90.6 s it faces the camera well inside a 640x360 frame.
T_VISIBLE = 89.4


def _read_frames(dev: CameraDevice, n: int) -> list[PoseSample]:
    out: list[PoseSample] = []
    while dev.counts["frames"] < n:
        out.extend(s for s in dev.read(0.5) if isinstance(s, PoseSample))
    return out


def _start_at(t_s: float) -> int:
    """epoch_ns that makes a real-time synthetic camera start at scene time t_s (S2 is edge-on at t = 0)."""
    return time.monotonic_ns() - round(t_s * 1e9)


def test_synthetic_poses_match_the_scene_and_give_the_scene_tip() -> None:
    scene = scenario("S2", 0)
    with open_url(f"camera+synthetic://?scene=S2&{SMALL}") as dev:
        assert isinstance(dev, CameraDevice)
        assert dev.kind == "pose"
        dev.source._k = round(T_VISIBLE * FPS)  # type: ignore[attr-defined]
        samples = _read_frames(dev, 12)
    probe = [s for s in samples if s.tool == "probe"]
    assert len(probe) == 12
    ok = [s for s in probe if s.status is PoseStatus.OK]
    assert len(ok) >= 10
    tip = np.asarray(scene.tip_in_marker_mm)
    for s in ok:
        t = s.counter / FPS
        r_true, p_true = scene.pose_at(t)
        r = quat_to_matrix(s.q_wxyz)
        assert np.linalg.norm(np.asarray(s.p_mm) - p_true) < 0.5
        assert np.degrees(float(rotation_angle(r, r_true))) < 0.3
        # The pose is of the probe-marker frame: with the scene's tip offset it lands on the true tip.
        assert np.linalg.norm(r @ tip + np.asarray(s.p_mm) - scene.tip_at(t)) < 1.5
        cov_p = np.asarray(s.cov_p_mm2)
        cov_r = np.asarray(s.cov_r_rad2)
        assert np.all(np.linalg.eigvalsh(cov_p) > 0)
        assert np.all(np.linalg.eigvalsh(cov_r) > 0)
        assert 0.0 < s.quality < 0.3
    # Frame stamps follow the frame times exactly (fast pacing keeps the recording's time line).
    np.testing.assert_allclose(np.diff([s.host_ns for s in probe]), 1e9 / FPS, atol=1)


def test_edge_on_and_missing_frames_carry_a_status() -> None:
    with open_url(f"camera+synthetic://?scene=S2&{SMALL}&occlusion=1") as dev:
        dev.source._k = round(T_VISIBLE * FPS)  # type: ignore[attr-defined]
        samples = _read_frames(dev, 6)
        counts = dict(dev.counts)
    statuses = {s.status for s in samples}
    assert PoseStatus.OK not in statuses  # a finger over a corner every frame
    assert statuses <= {PoseStatus.REJECTED, PoseStatus.MISSING}
    assert counts["frames"] == 6
    with open_url(f"camera+synthetic://?scene=S2&{SMALL}") as dev:
        samples = _read_frames(dev, 3)  # t = 0: the probe marker is seen edge-on (view ~89°)
        assert all(s.status is not PoseStatus.OK for s in samples)
        assert dev.stats.no_reading == 3
        rejected = [s for s in samples if s.status is PoseStatus.REJECTED]
        for s in rejected:
            assert np.isfinite(s.p_mm).all()  # the refused pose is still carried for inspection


def test_reference_marker_and_reference_frame() -> None:
    scene = scenario("S2", 0)
    url = f"camera+synthetic://?scene=S2&{SMALL}&ref_id=1"
    with open_url(url) as dev:
        dev.source._k = round(T_VISIBLE * FPS)  # type: ignore[attr-defined]
        cam_samples = _read_frames(dev, 4)
    with open_url(url + "&frame=reference") as dev:
        dev.source._k = round(T_VISIBLE * FPS)  # type: ignore[attr-defined]
        ref_samples = _read_frames(dev, 4)
    r_ref, p_ref = scene.reference_pose()
    refs = [s for s in cam_samples if s.tool == "reference" and s.valid]
    assert refs
    for s in refs:
        assert np.linalg.norm(np.asarray(s.p_mm) - p_ref) < 0.5
    in_ref = [s for s in ref_samples if s.tool == "probe" and s.valid]
    assert in_ref
    world_from_ref = Transform(r_ref, p_ref)
    for s in in_ref:
        r_true, p_true = scene.pose_at(s.counter / FPS)
        expect = world_from_ref.inverse().compose(Transform(r_true, p_true))
        assert np.linalg.norm(np.asarray(s.p_mm) - expect.t) < 1.0
        # The reference's own noise is part of the probe-in-reference covariance.
        assert np.trace(np.asarray(s.cov_p_mm2)) > 0


def test_extrinsic_puts_poses_in_the_world_frame(tmp_path: Path) -> None:
    m = np.eye(4)
    m[:3, :3] = cv2.Rodrigues(np.array([0.1, -0.2, 0.3]))[0]
    m[:3, 3] = (100.0, -50.0, 20.0)
    ext = tmp_path / "ext.yaml"
    fs = cv2.FileStorage(str(ext), cv2.FILE_STORAGE_WRITE)
    fs.write("camera_to_world", m)
    fs.release()
    scene = scenario("S2", 0)
    with open_url(f"camera+synthetic://?scene=S2&{SMALL}&extrinsic={ext}") as dev:
        dev.source._k = round(T_VISIBLE * FPS)  # type: ignore[attr-defined]
        samples = [s for s in _read_frames(dev, 3) if s.valid]
    assert samples
    for s in samples:
        _, p_true = scene.pose_at(s.counter / FPS)
        assert np.linalg.norm(np.asarray(s.p_mm) - (m[:3, :3] @ p_true + m[:3, 3])) < 0.5


def _write_video(path: Path, n: int, fps: float) -> list[np.ndarray]:
    """Frames of the synthetic camera, also written as an MJPG AVI at fps."""
    src = _synthetic_source()
    src.open()
    frames = []
    k0 = round(T_VISIBLE * FPS)
    for k in range(n):
        src._k = k0 + k
        frames.append(src.grab(0.0).gray)  # type: ignore[union-attr]
    src.close()
    writer = cv2.VideoWriter(
        str(path), cv2.CAP_FFMPEG, cv2.VideoWriter.fourcc(*"MJPG"), fps, (640, 360), False
    )
    for f in frames:
        writer.write(f)
    writer.release()
    return frames


def _synthetic_source() -> SyntheticSource:
    dev = open_url(f"camera+synthetic://?scene=S2&{SMALL}")
    assert isinstance(dev, CameraDevice)
    assert isinstance(dev.source, SyntheticSource)
    return dev.source


def test_video_file_replays_at_its_frame_times(tmp_path: Path) -> None:
    video = tmp_path / "run.avi"
    _write_video(video, 6, 10.0)
    calib = tmp_path / "cam.yaml"
    CameraModel.default(640, 360).save_opencv(calib)
    with open_url(f"camera+file://{video}?calib={calib}&pace=fast") as dev:
        samples = [s for s in _read_frames(dev, 6) if s.tool == "probe"]
        with pytest.raises(DeviceDisconnected, match="end of file"):
            dev.read(0.1)
    stamps = np.array([s.host_ns for s in samples])
    np.testing.assert_allclose(np.diff(stamps), 100e6, atol=1e3)  # the file's 10 fps PTS
    assert [s.counter for s in samples] == list(range(6))
    assert sum(s.valid for s in samples) >= 5  # MJPG-compressed frames still give poses
    # Real-time pacing: frame k is not delivered before its time has come.
    t0 = time.monotonic_ns()
    with open_url(f"camera+file://{video}?calib={calib}&pace=realtime") as dev:
        samples = [s for s in _read_frames(dev, 4) if s.tool == "probe"]
        assert time.monotonic_ns() - t0 >= 0.3e9
    assert all(s.host_ns <= time.monotonic_ns() for s in samples)
    np.testing.assert_allclose(np.diff([s.host_ns for s in samples]), 100e6, atol=1e3)


def test_image_folder_and_loop(tmp_path: Path) -> None:
    folder = tmp_path / "seq"
    folder.mkdir()
    src = _synthetic_source()
    src.open()
    for k in range(3):
        src._k = round(T_VISIBLE * FPS) + k
        cv2.imwrite(str(folder / f"frame_{k:04d}.png"), src.grab(0.0).gray)  # type: ignore[union-attr]
    src.close()
    with open_url(f"camera+file://{folder}?fps=20&pace=fast&loop=1") as dev:
        samples = [s for s in _read_frames(dev, 7) if s.tool == "probe"]
    stamps = np.array([s.host_ns for s in samples])
    # 20 fps; the second lap continues the time line instead of jumping back.
    np.testing.assert_allclose(np.diff(stamps), 50e6, atol=1e3)
    assert sum(s.valid for s in samples) >= 6


def test_a_file_on_an_epoch_starts_at_the_frame_due_then(tmp_path: Path) -> None:
    """epoch_ns puts a pre-rendered scene on the emulators' time line: a late open starts at the frame due
    (in its lap with loop=1), stamped epoch + frame time; past the end without loop it has ended."""
    folder = tmp_path / "seq"
    folder.mkdir()
    for k in range(10):
        cv2.imwrite(str(folder / f"frame_{k:04d}.pgm"), np.full((36, 64), 10 * k, np.uint8))
    epoch = time.monotonic_ns() - round(0.26e9)  # frame 5 of 20 fps is due, frame 6 not yet
    src = FileSource(str(folder), fps=20.0, epoch_ns=epoch)
    src.open()
    frames = [f for f in (src.grab(0.5) for _ in range(3)) if f is not None]
    src.close()
    assert [f.index for f in frames[:2]] == [5, 6]
    assert frames[0].capture_ns == epoch + 250_000_000
    assert int(frames[0].gray[0, 0]) == 50  # the picture of frame 5, not of frame 0
    epoch = time.monotonic_ns() - round(0.61e9)  # 0.61 s into a 0.5-s file: lap 2, frame 2
    src = FileSource(str(folder), fps=20.0, loop=True, epoch_ns=epoch)
    src.open()
    f = src.grab(0.5)
    src.close()
    assert f is not None and f.index == 12 and int(f.gray[0, 0]) == 20
    assert f.capture_ns == epoch + 600_000_000
    with pytest.raises(DeviceEnded, match="end of file"):
        FileSource(str(folder), fps=20.0, epoch_ns=epoch).open()


def test_calibration_size_must_match_the_frames(tmp_path: Path) -> None:
    calib = tmp_path / "cam.yaml"
    CameraModel.default(1280, 720).save_opencv(calib)
    with (
        open_url(f"camera+synthetic://?scene=S2&{SMALL}&calib={calib}") as dev,
        pytest.raises(DeviceConfigError, match="640x360"),
    ):
        dev.read(0.5)


def test_missing_v4l2_camera_is_a_disconnect() -> None:
    dev = open_url("camera+v4l2:///dev/video-seedloc-test-none?width=640&height=480&fps=30&exposure=80")
    with pytest.raises(DeviceDisconnected, match="does not exist"):
        dev.open()
    assert not dev.is_open


def test_missing_file_is_a_config_error(tmp_path: Path) -> None:
    dev = open_url(f"camera+file://{tmp_path}/none.avi")
    with pytest.raises(DeviceConfigError, match="no such file"):
        dev.open()


def test_late_reader_loses_frames_like_a_one_buffer_camera() -> None:
    with open_url("camera+synthetic://?scene=S2&width=320&height=180&fps=30") as dev:
        dev.read(0.5)
        time.sleep(0.3)  # about nine frame periods without reading
        samples = dev.read(0.5)
        assert samples
        assert dev.stats.extra["dropped_frames"] >= 5
        # The frame delivered is the newest one, stamped at its own frame time.
        assert samples[0].counter >= 6
        assert samples[0].host_ns <= time.monotonic_ns()


def test_synthetic_imaging_options_still_give_poses() -> None:
    """Heavier blur and noise, JPEG, strong lighting changes, supersampling 3: still accurate poses."""
    scene = scenario("S2", 0)
    url = f"camera+synthetic://?scene=S2&{SMALL}&blur=1.3&noise=4&jpeg=80&lighting=0.3&ss=3"
    with open_url(url) as dev:
        assert isinstance(dev, CameraDevice) and isinstance(dev.source, SyntheticSource)
        assert dev.source.options.imaging == Imaging(blur_px=1.3, noise_dn=4.0, jpeg_quality=80, ss=3)
        assert dev.source.options.lighting == 0.3
        dev.source._k = round(T_VISIBLE * FPS)
        samples = [s for s in _read_frames(dev, 6) if s.valid]
    assert len(samples) >= 4
    for s in samples:
        _, p_true = scene.pose_at(s.counter / FPS)
        assert np.linalg.norm(np.asarray(s.p_mm) - p_true) < 1.0


def test_v4l2_index_urls_parse() -> None:
    dev = open_url("camera+v4l2://2?width=640&height=480&fps=60&fourcc=YUYV&buffers=2")
    assert isinstance(dev, CameraDevice)
    src = dev.source
    assert (src.device, src.width, src.height, src.fps, src.fourcc, src.buffers) == (
        2,
        640,
        480,
        60.0,
        "YUYV",
        2,
    )  # type: ignore[attr-defined]


def test_a_lost_synthetic_camera_fails_until_its_window_is_over() -> None:
    # Lost from 1 s from now for 1.5 s: the first open (a renderer to build) comes before the window and
    # the second open inside it even on a loaded box (0.3 s and 0.4 s of slack were not always enough).
    epoch = time.monotonic_ns() - round(10.0 * 1e9)
    url = f"camera+synthetic://?scene=S2&width=640&height=360&epoch_ns={epoch}&fault=lost@11%2B1.5"
    dev = open_url(url)
    dev.open()
    try:
        with pytest.raises(DeviceDisconnected, match="lost"):  # noqa: PT012 - reads until the window opens
            for _ in range(100):
                dev.read(0.1)
    finally:
        dev.close()
    with pytest.raises(DeviceDisconnected, match="lost"):
        open_url(url).open()  # still inside the window
    time.sleep(max(0.0, epoch * 1e-9 + 12.55 - time.monotonic()))
    with open_url(url) as back:
        assert any(back.read(0.2) for _ in range(10))


@pytest.mark.parametrize("spec", ["lost@1", "gone@1+2", "lost@x+1", "lost@1+0"])
def test_bad_camera_faults_are_config_errors(spec: str) -> None:
    with pytest.raises(DeviceConfigError, match="bad camera fault"):
        open_url(f"camera+synthetic://?fault={spec.replace('+', '%2B')}")
