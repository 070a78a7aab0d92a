"""One convention for a pose that is not there: NaN rotation and position, from every driver."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from seedloc.drivers.base import no_pose, open_url
from seedloc.estimator.samples import PoseSample, PoseStatus
from seedloc.estimator.sync import PoseTrack


def _blank_video(path: Path, n_frames: int) -> Path:
    writer = cv2.VideoWriter(
        str(path), cv2.CAP_FFMPEG, cv2.VideoWriter.fourcc(*"MJPG"), 10.0, (320, 240), False
    )
    for _ in range(n_frames):
        writer.write(np.full((240, 320), 90, np.uint8))
    writer.release()
    return path


def test_a_camera_that_sees_no_marker_gives_nan_poses_with_no_information_covariances(tmp_path: Path) -> None:
    video = _blank_video(tmp_path / "blank.avi", 3)
    got: list[PoseSample] = []
    with open_url(f"camera+file://{video}?pace=fast") as dev:
        while len(got) < 3:
            got.extend(s for s in dev.read(0.2) if isinstance(s, PoseSample))
    for s in got:
        assert s.status is PoseStatus.MISSING and not s.valid
        assert all(math.isnan(v) for v in (*s.q_wxyz, *s.p_mm))  # not an identity at the origin
        assert s.cov_p_mm2 is not None and min(np.linalg.eigvalsh(np.asarray(s.cov_p_mm2))) >= 1e6
        assert s.cov_r_rad2 is not None
    track = PoseTrack.from_samples(got)
    assert not track.valid.any() and track.cov_p_mm2 is not None  # per-pose covariances kept


def test_no_pose_is_never_valid_and_never_finite() -> None:
    for status in (PoseStatus.MISSING, PoseStatus.OUT_OF_VOLUME):
        s = no_pose(5, 7, status, "probe")
        assert (s.host_ns, s.counter, s.tool, s.valid) == (5, 7, "probe", False)
        assert not any(math.isfinite(v) for v in (*s.q_wxyz, *s.p_mm))
        assert s.cov_p_mm2 is None and s.cov_r_rad2 is None
