"""`camera-calibrate`: recovers a synthetic camera's intrinsics from rendered ChArUco views."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from seedloc.drivers.base import DeviceConfigError
from seedloc.drivers.camera.calibrate import BoardSpec
from seedloc.drivers.camera.model import CameraModel
from seedloc.drivers.camera.render import Imaging, Renderer, charuco_target
from seedloc.service.camera_calibrate import add_calibrate_arguments, run_calibrate

TRUE_CAMERA = CameraModel(
    640,
    480,
    np.array([[520.0, 0.0, 322.5], [0.0, 522.0, 236.0], [0.0, 0.0, 1.0]]),
    np.array([-0.12, 0.08, 0.001, -0.0005, 0.0]),
)


def _views(n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    target = charuco_target(BoardSpec().board(), square_px=48)
    renderer = Renderer(TRUE_CAMERA, rng_seed=seed)
    frames = []
    for k in range(n):
        z = rng.uniform(330.0, 430.0)
        # Spread the board over the image (corners too), tilted 15-40° about a random in-plane axis.
        u, v = (k % 3 - 1) * 0.22, ((k // 3) % 3 - 1) * 0.16
        t = np.array([u * z, v * z, z])
        axis = rng.normal(size=3)
        axis[2] = 0.0
        tilt = Rotation.from_rotvec(np.deg2rad(rng.uniform(15, 40)) * axis / np.linalg.norm(axis))
        r = (
            tilt
            * Rotation.from_matrix(np.diag([1.0, -1.0, -1.0]))
            * Rotation.from_euler("z", rng.uniform(-20, 20), degrees=True)
        ).as_matrix()
        frames.append(renderer.render([(target, r, t)], Imaging(blur_px=0.7, noise_dn=2.0)))
    return frames


def _args(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_calibrate_arguments(p)
    return p.parse_args(list(argv))


def _calibrate(folder: Path, seed: int) -> Path:
    folder.mkdir()
    for k, img in enumerate(_views(12, seed)):
        cv2.imwrite(str(folder / f"view_{k:02d}.png"), img)
    out = folder.parent / f"cal{seed}" / "cam.yaml"
    assert run_calibrate(_args(str(folder), "--out", str(out))) == 0
    return out


def _worst_ray_error_px(cam: CameraModel) -> float:
    """How far the calibrated model puts the true rays of a 9 × 7 grid over the whole image (corners too)."""
    grid = np.stack(np.meshgrid(np.linspace(20, 620, 9), np.linspace(20, 460, 7)), axis=-1).reshape(-1, 2)
    rays = TRUE_CAMERA.undistort_to_normalized(grid)
    px = cv2.projectPoints(
        np.c_[rays, np.ones(len(rays))].reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K, cam.dist
    )[0]
    return float(np.max(np.linalg.norm(px.reshape(-1, 2) - grid, axis=1)))


def test_calibration_recovers_the_intrinsics(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = _calibrate(tmp_path / "views", 0)
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["views"] >= 10
    assert report["rms_px"] < 0.3
    cam = CameraModel.load(out)
    assert cam.size == (640, 480)
    np.testing.assert_allclose(np.diag(cam.K)[:2], np.diag(TRUE_CAMERA.K)[:2], rtol=0.01)
    np.testing.assert_allclose(cam.K[:2, 2], TRUE_CAMERA.K[:2, 2], atol=3.0)
    assert cam.dist[0] == pytest.approx(-0.12, abs=0.03)
    ros = CameraModel.load(out.with_name("cam.camera_info.yaml"))
    np.testing.assert_allclose(ros.K, cam.K, rtol=1e-8)
    assert cv2.imread(str(out.with_name("cam.coverage.png"))).shape == (480, 640, 3)
    # The model, not the parameters, is what matters: rays across the image agree to under 1 px for a
    # typical set of 12 views. A corner no view reached is extrapolated: 0.3–1.5 px over the sets tried.
    worst = [_worst_ray_error_px(cam)]
    worst += [_worst_ray_error_px(CameraModel.load(_calibrate(tmp_path / f"v{s}", s))) for s in (1, 2)]
    assert float(np.median(worst)) < 1.0
    assert max(worst) < 2.0


def test_live_calibration_from_a_camera_url(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    video = tmp_path / "board.avi"
    views = _views(8, seed=1)
    writer = cv2.VideoWriter(
        str(video), cv2.CAP_FFMPEG, cv2.VideoWriter.fourcc(*"MJPG"), 10.0, (640, 480), False
    )
    for img in views:
        for _ in range(2):  # each view twice: the duplicate must be skipped
            writer.write(img)
    writer.release()
    out = tmp_path / "live.json"
    assert run_calibrate(_args(f"camera+file://{video}?pace=fast", "--out", str(out), "--views", "20")) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert 6 <= report["views"] <= 8
    cam = CameraModel.load(out)
    assert cam.K[0, 0] == pytest.approx(520.0, rel=0.02)


def test_too_few_views_is_an_error(tmp_path: Path) -> None:
    folder = tmp_path / "empty"
    folder.mkdir()
    cv2.imwrite(str(folder / "blank.png"), np.full((480, 640), 128, np.uint8))
    with pytest.raises(DeviceConfigError, match="usable board view"):
        run_calibrate(_args(str(folder), "--out", str(tmp_path / "x.yaml")))
    with pytest.raises(DeviceConfigError, match="9x6"):
        run_calibrate(_args(str(folder), "--board", "nine"))
