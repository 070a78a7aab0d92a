"""The AR overlay on the cart's page (overlay.js): the camera video with the seed and its 95 % ellipsoid
drawn over it, in headless Chromium.

Real parts: the daemon's side is a zenoh peer on loopback with the daemon's own FramePublisher (the
frame's JPEG and calibration exactly as `seedloc run` publishes them), `seedloc ui` in its own process,
and the page in Debian's chromium through Playwright. The projection is checked against
cv2.projectPoints, and the drawn seed at the pixel where cv2 puts it.
"""

from __future__ import annotations

import base64
import json
import subprocess
import threading
import time
from collections.abc import Iterator
from typing import Any

import cv2
import numpy as np
import pytest
import zenoh

from seedloc.drivers.camera.marker import Transform
from seedloc.drivers.camera.model import CameraModel
from seedloc.drivers.camera.source import Frame
from seedloc.service.camera_frames import FramePublisher, scaled_intrinsics
from seedloc.service.config import VideoSettings
from testkit.browser import checked_page, chromium
from testkit.messages import seed_message, status_message
from testkit.processes import eventually, peer, ui_on_peer
from tests.hil.support import free_port, stop
from tests.unit.service.ui.browser import CHROMIUM, NEEDS_CHROMIUM, shot

pytestmark = [NEEDS_CHROMIUM, pytest.mark.slow]  # Chromium's start-up: begin early on a worker

NODE = "overlay"
K95_2 = 7.814727903251178
# A calibrated 1280×720 camera with real-looking distortion; the frames go out at 640×360.
CAM = CameraModel(
    1280,
    720,
    np.array([[905.0, 0.0, 641.3], [0.0, 903.0, 355.2], [0.0, 0.0, 1.0]]),
    np.array([-0.11, 0.07, 0.0012, -0.0007, -0.02]),
    name="bench-cam",
)
R_EST_TO_CAM = cv2.Rodrigues(np.array([0.12, -0.2, 0.05]))[0]
T_EST_TO_CAM = np.array([15.0, -8.0, 40.0])
SEED_CAM_MM = np.array([62.0, -41.0, 310.0])  # where the camera sees the seed
SEED_MM = R_EST_TO_CAM.T @ (SEED_CAM_MM - T_EST_TO_CAM)  # the estimate, in its own frame
COV_MM2 = np.array([[9.0, 2.0, -1.0], [2.0, 4.0, 0.5], [-1.0, 0.5, 16.0]])


@pytest.fixture(scope="module")
def cart(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    folder = tmp_path_factory.mktemp("overlay")
    zport = free_port()
    session = peer(listen=[f"tcp/127.0.0.1:{zport}"])
    frames = FramePublisher(session, f"seedloc/{NODE}", NODE, VideoSettings(fps=10, width=640), 0.0)
    frames.start()
    pubs = {
        k: session.declare_publisher(f"seedloc/{NODE}/{k}", encoding=zenoh.Encoding.APPLICATION_JSON)
        for k in ("status", "health/camera", "seed")
    }
    done = threading.Event()

    def beat() -> None:  # the daemon's 1 s status and health, so the page sees a live camera
        while not done.wait(0.5):
            pubs["status"].put(json.dumps(status_message(NODE)))
            pubs["health/camera"].put(
                json.dumps(
                    {
                        "schema": "seedloc.health/1",
                        "node": NODE,
                        "device": "camera",
                        "connected": True,
                        "url": "camera+file:///data/run.avi?calib=cam.yaml",
                        "rate_hz": 30.0,
                        "errors": 0,
                        "reconnects": 0,
                        "last_error": None,
                        "last_sample_age_s": 0.01,
                        "stopped": None,
                        "driver": {},
                    }
                )
            )

    beater = threading.Thread(target=beat, name="test-overlay-beat")
    beater.start()
    procs: list[subprocess.Popen[bytes]] = []
    try:
        ui, url = ui_on_peer(NODE, zport, free_port(), folder / "ui.log")
        procs.append(ui)
        with chromium(CHROMIUM) as browser:
            yield {"browser": browser, "url": url, "frames": frames, "seed": pubs["seed"]}
    finally:
        for p in procs:
            stop(p)
        done.set()
        beater.join(5)
        assert frames.stop()
        session.close()


@pytest.fixture
def page(cart: dict[str, Any]) -> Iterator[Any]:
    with checked_page(cart["browser"]) as p:
        p.goto(cart["url"])
        p.wait_for_function("() => window.seedlocOverlay !== undefined")
        yield p


def test_projection_matches_cv2_project_points(page: Any) -> None:
    rng = np.random.default_rng(7)
    k = CAM.K
    models = [
        np.zeros(4),
        np.array([-0.11, 0.07, 0.0012, -0.0007]),
        CAM.dist,
        np.array([0.2, -0.4, 0.001, 0.002, 0.1, 0.15, -0.2, 0.05]),  # rational
        np.array([0.2, -0.4, 0.001, 0.002, 0.1, 0.15, -0.2, 0.05, 0.003, -0.002, 0.001, 0.004]),  # thin prism
        np.array([-0.1, 0.05, 0.001, 0.002, 0.01, 0, 0, 0, 0, 0, 0, 0, 0.02, -0.03]),  # tilted sensor
    ]
    pts = np.c_[rng.uniform(-200, 200, (40, 2)), rng.uniform(150, 800, 40)]
    for dist in models:
        want, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), k, dist)
        got = page.evaluate(
            "([pts, K, d]) => pts.map((p) => window.seedlocOverlay.project(p, K, d))",
            [pts.tolist(), k.tolist(), dist.tolist()],
        )
        assert np.allclose(np.array(got), want.reshape(-1, 2), atol=1e-6), dist
    assert page.evaluate("window.seedlocOverlay.project([1, 2, -5], [[1,0,0],[0,1,0],[0,0,1]], [])") is None


def test_the_outline_is_the_95_percent_ellipsoids_silhouette(page: Any) -> None:
    # Each outline point, undistorted back to a ray, must just touch the ellipsoid: along the ray the
    # smallest Mahalanobis² to the seed is the 95 % level. And the centre is where cv2 projects the seed.
    k = scaled_intrinsics(CAM.K, 0.5, 0.5)
    tf = {"R": R_EST_TO_CAM.tolist(), "t_mm": T_EST_TO_CAM.tolist()}
    g = page.evaluate(
        "([s, c, T, K, d]) => window.seedlocOverlay.overlayGeometry(s, c, T, K, d)",
        [SEED_MM.tolist(), COV_MM2.tolist(), tf, k.tolist(), CAM.dist.tolist()],
    )
    want, _ = cv2.projectPoints(SEED_MM, cv2.Rodrigues(R_EST_TO_CAM)[0], T_EST_TO_CAM, k, CAM.dist)
    assert np.allclose(g["centre"], want.reshape(2), atol=1e-6)
    outline = np.array(g["outline"])
    assert outline.shape == (120, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)
    rays = cv2.undistortPoints(outline.reshape(-1, 1, 2), k, CAM.dist, None, None, None, crit).reshape(-1, 2)
    d = np.c_[rays, np.ones(len(rays))]
    q = np.linalg.inv(R_EST_TO_CAM @ COV_MM2 @ R_EST_TO_CAM.T)
    m = SEED_CAM_MM
    dq_m, dq_d = np.einsum("ij,jk,k->i", d, q, m), np.einsum("ij,jk,ik->i", d, q, d)
    min_maha2 = m @ q @ m - dq_m**2 / dq_d
    assert np.allclose(min_maha2, K95_2, rtol=1e-6), min_maha2
    # It goes round the centre (the seed is inside it in the image).
    ang = np.unwrap(np.arctan2(outline[:, 1] - want[0, 0, 1], outline[:, 0] - want[0, 0, 0]))
    assert abs(abs(ang[-1] - ang[0]) - 2 * np.pi * 119 / 120) < 0.1


def test_the_page_draws_the_seed_where_the_projection_puts_it(cart: dict[str, Any], page: Any) -> None:
    frames: FramePublisher = cart["frames"]
    page.wait_for_selector("#video", state="visible")  # a camera's health: the video panel is shown
    assert eventually(lambda: frames.watching, 15.0), (
        "seedloc ui did not subscribe to camera/frame for the page"
    )
    seed = json.dumps(
        seed_message(
            NODE, 77, SEED_MM.tolist(), COV_MM2.tolist(), 11.2, weak_axis=[0.0, 0.0, 1.0], n_used=100
        )
    )
    yy, xx = np.mgrid[0:720, 0:1280]
    gray = (100 + 40 * np.sin(xx / 37.0) * np.cos(yy / 23.0)).astype(np.uint8)  # a textured scene
    to_cam = Transform(R_EST_TO_CAM, T_EST_TO_CAM)
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    drawn = "(i) => { const s = window.seedlocOverlay.state; return s.last !== null && s.last.index === i && s.last.seq === 77; }"
    # The first frames can arrive before the ui's subscription is complete: offer until one is drawn.
    for index in range(1, 20):
        cart["seed"].put(seed)  # a fresh estimate (an old one is drawn dashed)
        page.wait_for_function("() => window.seedlocPage.lastSeq === 77")
        frames.offer(Frame(index, time.monotonic_ns(), gray), CAM, to_cam)
        try:
            page.wait_for_function(drawn, arg=index, timeout=1500)
            break
        except PlaywrightTimeout:  # that frame did not make it: offer the next one
            pass
    else:
        raise AssertionError(page.evaluate("document.getElementById('video-label').textContent"))
    shot(page, "overlay-1280")
    k = scaled_intrinsics(CAM.K, 0.5, 0.5)
    uv, _ = cv2.projectPoints(SEED_MM, cv2.Rodrigues(R_EST_TO_CAM)[0], T_EST_TO_CAM, k, CAM.dist)
    u, v = uv.reshape(2)
    size = page.evaluate(
        "(() => { const c = document.getElementById('video-canvas'); return [c.width, c.height]; })()"
    )
    assert size == [640, 360]
    # The canvas's own pixels (lossless PNG of its backing store, as getImageData reads it).
    png = page.evaluate("document.getElementById('video-canvas').toDataURL('image/png')")
    bgr = cv2.imdecode(np.frombuffer(base64.b64decode(png.split(",", 1)[1]), np.uint8), cv2.IMREAD_COLOR)
    rgba = bgr[..., ::-1]
    centre = np.array([255, 47, 160])
    iu, iv = round(u), round(v)
    assert np.abs(rgba[iv, iu, :3].astype(int) - centre).max() <= 2, (u, v, rgba[iv, iu])
    magenta = np.all(np.abs(rgba[..., :3].astype(int) - centre) <= 2, axis=2)
    ys, xs = np.nonzero(magenta)
    # The drawn dot is centred on the projected seed (canvas pixel i is OpenCV's [i - 0.5, i + 0.5]).
    assert abs(xs.mean() - u) < 0.5 and abs(ys.mean() - v) < 0.5, (xs.mean(), ys.mean(), u, v)
    assert magenta.sum() < 100  # a dot, not a smear
    # The ellipsoid's outline (pink) surrounds it, and the video is under the rest.
    pink = np.all(np.abs(rgba[..., :3].astype(int) - np.array([0xFF, 0x6B, 0x9A])) <= 40, axis=2)
    assert pink.sum() > 100
    g = np.array(page.evaluate("window.seedlocOverlay.state.last.outline"))
    assert (
        pink[
            np.clip(np.round(g[:, 1]).astype(int), 0, 359), np.clip(np.round(g[:, 0]).astype(int), 0, 639)
        ].mean()
        > 0.9
    )
    small = cv2.resize(gray, (640, 360), interpolation=cv2.INTER_AREA).astype(int)
    far = (30, 30)
    assert abs(int(rgba[far[1], far[0], 0]) - small[far[1], far[0]]) < 8  # the JPEG, drawn


def test_the_subscription_ends_with_the_last_page_and_the_video_fits_a_768_px_tablet(
    cart: dict[str, Any],
) -> None:
    frames: FramePublisher = cart["frames"]
    assert eventually(lambda: not frames.watching, 15.0), "the ui kept camera/frame after its pages closed"
    ctx = cart["browser"].new_context(viewport={"width": 768, "height": 1024})
    try:
        p = ctx.new_page()
        p.goto(cart["url"])
        p.wait_for_selector("#video", state="visible")
        assert eventually(lambda: frames.watching, 15.0)
        assert p.evaluate("document.documentElement.scrollWidth") <= 768
        shot(p, "overlay-768")
        for sel in ("#video-canvas", "#scene", "#state", "button.cmd[data-verb=stop]"):
            box = p.locator(sel).bounding_box()
            assert (
                box is not None and box["width"] > 0 and box["x"] >= 0 and box["x"] + box["width"] <= 768
            ), sel
    finally:
        ctx.close()
    assert eventually(lambda: not frames.watching, 15.0)
