"""End-to-end: the daemon with a camera tracker (synthetic frames) and the camera frames it publishes for viewers."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from seedloc.drivers.scene import scenario
from seedloc.service.watch import client_config
from testkit.config import TIP_IN_MARKER_MM, write_daemon_config
from tests.hil.support import free_port, start_daemon, stop, wait_for

pytestmark = pytest.mark.slow  # daemons in real time


def test_camera_configuration_converges(tmp_path: Path) -> None:
    """The camera path: synthetic 1280×720 frames of the S2 scene, marker poses with per-frame covariance."""
    zport = free_port()
    epoch_ns = time.monotonic_ns() + 1_000_000_000
    cfg = write_daemon_config(
        tmp_path / "cam.toml",
        node="cam",
        zenoh={"listen": [f"tcp/127.0.0.1:{zport}"]},
        devices={
            "camera": f"camera+synthetic://?scene=S2&seed=0&epoch_ns={epoch_ns}&width=1280&height=720&fps=30",
            "probe": f"probe+emu://?scene=S2&seed=0&epoch_ns={epoch_ns}",
        },
        estimator={"tip_mm": TIP_IN_MARKER_MM, "tracker_noise": "camera"},
        recording={"enabled": False},
    )
    daemon = start_daemon(cfg, tmp_path, "cam")
    truth = scenario("S2", 0).seed_mm
    try:
        with zenoh.open(client_config([f"tcp/127.0.0.1:{zport}"])) as s:
            sub = s.declare_subscriber("seedloc/cam/seed", zenoh.handlers.RingChannel(4))

            def good() -> dict[str, Any] | None:
                msg = None
                while (x := sub.try_recv()) is not None:
                    msg = json.loads(x.payload.to_string())
                return msg if msg is not None and msg["r95_mm"] < 0.6 and msg["n_used"] > 60 else None

            msg = wait_for(good, 60.0, "a camera-based estimate with r95 < 0.6 mm")
            sub.undeclare()

            # Camera frames for viewers (docs/zenoh.md camera/frame): none until someone subscribes.
            def video() -> dict[str, Any]:
                r = next(iter(s.get("seedloc/cam/status", timeout=5.0)))
                assert r.ok is not None
                return dict(json.loads(r.ok.payload.to_bytes())["video"])

            assert video()["published"] == 0 and not video()["watching"]
            frames = s.declare_subscriber("seedloc/cam/camera/frame", zenoh.handlers.RingChannel(4))
            frame = wait_for(frames.try_recv, 10.0, "a camera frame once subscribed")
            frames.undeclare()
            meta = json.loads(frame.attachment.to_bytes())
            assert (meta["width"], meta["height"], meta["source_width"]) == (640, 360, 1280)
            assert meta["estimate_to_camera"]["R"] == np.eye(3).tolist()  # the tracker frame is the camera's
            assert frame.payload.to_bytes()[:2] == b"\xff\xd8"  # a JPEG
            assert video()["published"] > 0
    finally:
        assert stop(daemon) == 0
    err = float(np.linalg.norm(np.asarray(msg["position_mm"]) - truth))
    assert err < 0.6, f"error {err:.3f} mm with r95 {msg['r95_mm']:.3f}"
    # The frame's seed pixel: the published estimate through the frame's own calibration is in the image.
    import cv2

    uv, _ = cv2.projectPoints(
        np.asarray(msg["position_mm"]), np.zeros(3), np.zeros(3), np.array(meta["K"]), np.array(meta["dist"])
    )
    assert 0 <= uv[0, 0, 0] < 640 and 0 <= uv[0, 0, 1] < 360, uv
