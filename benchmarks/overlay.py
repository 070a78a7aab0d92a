"""The cart page's camera overlay (issue 15): frames drawn per second on the page, and what publishing them
costs the daemon.

    .venv/bin/python -m benchmarks.overlay --seconds 20

A pre-rendered camera: 10 s of the synthetic camera (scene S2, 1280×720, 30 fps, the marker on the probe)
written once as an MJPG AVI, played by `seedloc run` as `camera+file://...&loop=1` in real time with its
calibration, so the daemon decodes, detects and estimates as with a real camera. `seedloc ui` runs in its
own process and one page is open in headless Chromium (Debian's, through Playwright) at 1280×800.

Two windows of --seconds each, after a warm-up: first nobody watches (the daemon publishes no frame), then
the page shows the video. The daemon's CPU (utime+stime of its process, % of one core) in each window,
and their difference: what the frames cost, encoder and zenoh together. Also the encoder thread's own CPU
(`status.video.cpu_s`), the frames published and dropped, and on the page the frames drawn per second and
capture → drawn latency (the frame's t_unix_s against performance.timeOrigin + now, one host, one clock).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import zenoh

from seedloc.drivers.camera.model import CameraModel
from seedloc.drivers.camera.source import from_url
from seedloc.service.demo import free_port
from seedloc.service.watch import client_config
from testkit.browser import chromium
from testkit.config import write_daemon_config
from testkit.figures import p50_p99
from testkit.processes import spawn_daemon, ui_on_peer, wait_ready
from testkit.procstat import cpu_s, rss_mb

NODE = "bench"


def render_video(path: Path, seconds: float, width: int, height: int, fps: float) -> int:
    """The synthetic camera's frames as an MJPG AVI (what a recorded session on disk looks like)."""
    dev = from_url(f"camera+synthetic://?scene=S2&width={width}&height={height}&fps={fps}&pace=fast")
    src = dev.source
    src.open()
    out = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), fps, (width, height), isColor=False)
    n = round(seconds * fps)
    try:
        for _ in range(n):
            f = src.grab(1.0)
            assert f is not None
            out.write(f.gray)
    finally:
        out.release()
        src.close()
    return n


def status(session: zenoh.Session) -> dict[str, Any]:
    for r in session.get(f"seedloc/{NODE}/status", timeout=5.0):
        if r.ok is not None:
            return dict(json.loads(r.ok.payload.to_bytes()))
    raise RuntimeError("no status from the daemon")


def _start(
    folder: Path, args: argparse.Namespace, zport: int, procs: list[subprocess.Popen[bytes]]
) -> tuple[str, int]:
    """The daemon on the pre-rendered camera and `seedloc ui` for it (appended to procs as they start);
    returns the page's address and the video's frames."""
    video = folder / "run.avi"
    n_frames = render_video(video, 10.0, 1280, 720, 30.0)
    calib = folder / "cam.yaml"
    CameraModel.default(1280, 720).save_opencv(calib)
    cfg = write_daemon_config(
        folder / "seedloc.toml",
        node=NODE,
        zenoh={"listen": [f"tcp/127.0.0.1:{zport}"]},
        devices={"camera": f"camera+file://{video}?calib={calib}&loop=1"},
        recording={"enabled": False},
        video={"fps": args.fps, "width": args.width},
    )
    daemon = spawn_daemon(cfg, folder, folder / "daemon.log")
    procs.append(daemon)
    wait_ready(daemon, folder / "daemon.log")
    ui, url = ui_on_peer(NODE, zport, free_port(), folder / "ui.log")
    procs.append(ui)
    return url, n_frames


def _nobody_watching(session: zenoh.Session, daemon_pid: int, seconds: float) -> dict[str, Any]:
    """A window with no page open: the daemon's CPU %, its RSS and the frames it published meanwhile."""
    time.sleep(3.0)  # warm-up: the camera open, the detector built
    st0 = status(session)
    c0, t0 = cpu_s(daemon_pid), time.monotonic()
    time.sleep(seconds)
    idle_pct = 100 * (cpu_s(daemon_pid) - c0) / (time.monotonic() - t0)
    idle_rss = rss_mb(daemon_pid)
    st1 = status(session)
    return {
        "daemon_cpu_pct": idle_pct,
        "daemon_rss_mb": idle_rss,
        "frames_published": st1.get("video", {}).get("published", 0)
        - st0.get("video", {}).get("published", 0),
    }


def _page_watching(
    page: Any, session: zenoh.Session, daemon_pid: int, ui_pid: int, seconds: float
) -> dict[str, Any]:
    """A window with the page showing the video: the daemon's and the ui's CPU %, the encoder's, frames
    published, dropped, received and drawn per second, and capture → drawn latency on the page."""
    state = "window.seedlocOverlay.state"
    page.wait_for_function(f"() => window.seedlocOverlay && {state}.drawn > 5", timeout=30000)
    page.wait_for_timeout(2000)
    v2 = status(session)["video"]
    c2, u2, t2 = cpu_s(daemon_pid), cpu_s(ui_pid), time.monotonic()
    n2 = page.evaluate(f"{state}.drawLog.length")
    r2 = page.evaluate(f"[{state}.frames, {state}.skipped]")
    t_end = t2 + seconds
    while time.monotonic() < t_end:
        page.wait_for_timeout(250)  # Playwright's loop serves the page meanwhile
    t3 = time.monotonic()
    watch_pct = 100 * (cpu_s(daemon_pid) - c2) / (t3 - t2)
    ui_pct = 100 * (cpu_s(ui_pid) - u2) / (t3 - t2)
    v3 = status(session)["video"]
    log = page.evaluate(f"{state}.drawLog")[n2:]
    r3 = page.evaluate(f"[{state}.frames, {state}.skipped]")
    lat = np.array([drawn_ms - capture_ms for _, drawn_ms, capture_ms in log])
    window = t3 - t2
    return {
        "daemon_cpu_pct": watch_pct,
        "frames_published_per_s": (v3["published"] - v2["published"]) / window,
        "frames_dropped_busy": v3["dropped"] - v2["dropped"],
        "encoder_thread_cpu_pct": 100 * (v3["cpu_s"] - v2["cpu_s"]) / window,
        "page_frames_received_per_s": (r3[0] - r2[0]) / window,
        "page_frames_drawn_per_s": len(log) / window,
        "page_frames_skipped_while_decoding": r3[1] - r2[1],
        "capture_to_drawn_ms": p50_p99(lat),
        "ui_cpu_pct": ui_pct,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--seconds", type=float, default=20.0, help="each window (nobody watching, page watching)"
    )
    ap.add_argument("--fps", type=float, default=10.0, help="[video] fps, the rate cap")
    ap.add_argument("--width", type=int, default=640, help="[video] width")
    ap.add_argument("--chromium", default="/usr/bin/chromium")
    args = ap.parse_args(argv)
    folder = Path(tempfile.mkdtemp(prefix="seedloc-overlay-bench-"))
    zport = free_port()
    procs: list[subprocess.Popen[bytes]] = []
    session = zenoh.open(client_config([f"tcp/127.0.0.1:{zport}"]))
    try:
        url, n_frames = _start(folder, args, zport, procs)
        daemon, ui = procs
        idle = _nobody_watching(session, daemon.pid, args.seconds)
        with chromium(args.chromium) as browser:
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.goto(url)
            watching = _page_watching(page, session, daemon.pid, ui.pid, args.seconds)
        daemon_rss, ui_rss = rss_mb(daemon.pid), rss_mb(ui.pid)
    finally:
        session.close()
        for p in reversed(procs):
            p.terminate()
            p.wait(15)
    out = {
        "seconds": args.seconds,
        "video_fps_cap": args.fps,
        "video_width": args.width,
        "camera": f"{n_frames} frames 1280x720 at 30 fps, MJPG AVI, looped in real time",
        "nobody_watching": idle,
        "page_watching": watching,
        "frame_publishing_cpu_pct_of_one_core": watching["daemon_cpu_pct"] - idle["daemon_cpu_pct"],
        "daemon_rss_mb": daemon_rss,
        "ui_rss_mb": ui_rss,
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
