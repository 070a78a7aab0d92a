"""Camera model files: OpenCV YAML/JSON and ROS camera_info round trips, and clear errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from seedloc.drivers.camera.model import CalibrationFileError, CameraModel, load_extrinsic


@pytest.mark.parametrize("suffix", [".yaml", ".json"])
def test_opencv_file_round_trip(tmp_path: Path, suffix: str) -> None:
    cam = CameraModel.default(800, 600)
    path = tmp_path / f"cam{suffix}"
    cam.save_opencv(path, {"avg_reprojection_error": 0.12})
    back = CameraModel.load(path)
    assert back.size == (800, 600)
    np.testing.assert_allclose(back.K, cam.K)
    np.testing.assert_allclose(back.dist, cam.dist)


def test_ros_camera_info_is_read_back(tmp_path: Path) -> None:
    cam = CameraModel.default(640, 480)
    path = tmp_path / "camera_info.yaml"
    cam.save_ros(path)
    text = path.read_text()
    assert "distortion_model: plumb_bob" in text
    assert "projection_matrix" in text
    back = CameraModel.load(path)
    np.testing.assert_allclose(back.K, cam.K, rtol=1e-9)
    np.testing.assert_allclose(back.dist, cam.dist, rtol=1e-9)


def test_missing_field_is_named(tmp_path: Path) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text("%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\n")
    with pytest.raises(CalibrationFileError, match="camera_matrix"):
        CameraModel.load(path)
    with pytest.raises(CalibrationFileError, match="does not exist"):
        CameraModel.load(tmp_path / "nope.yaml")


def test_extrinsic_must_be_a_rotation(tmp_path: Path) -> None:
    good = tmp_path / "ext.json"
    m = np.eye(4)
    m[:3, 3] = (10.0, 20.0, 30.0)
    _write_matrix(good, m)
    _, t = load_extrinsic(good)
    np.testing.assert_allclose(t, (10, 20, 30))
    bad = tmp_path / "bad.json"
    m[0, 0] = 2.0
    _write_matrix(bad, m)
    with pytest.raises(CalibrationFileError, match="rotation"):
        load_extrinsic(bad)


def _write_matrix(path: Path, m: np.ndarray) -> None:
    import cv2

    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("camera_to_world", m)
    fs.release()
