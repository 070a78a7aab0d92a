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

from benchmarks.daemon import cpu_s, rss_mb
from seedloc.drivers.camera.model import CameraModel
from seedloc.drivers.camera.source import from_url
from seedloc.service.demo import free_port
from testkit.config import write_daemon_config

PY = [sys.executable, "-m", "seedloc.service.cli"]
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
    video = folder / "run.avi"
    n_frames = render_video(video, 10.0, 1280, 720, 30.0)
    calib = folder / "cam.yaml"
    CameraModel.default(1280, 720).save_opencv(calib)
    zport, ui_port = free_port(), free_port()
    cfg = write_daemon_config(
        folder / "seedloc.toml",
        node=NODE,
        zenoh={"listen": [f"tcp/127.0.0.1:{zport}"]},
        devices={"camera": f"camera+file://{video}?calib={calib}&loop=1"},
        recording={"enabled": False},
        video={"fps": args.fps, "width": args.width},
    )
    procs: list[subprocess.Popen[bytes]] = []
    session = zenoh.open(
        zenoh.Config.from_json5(
            json.dumps(
                {
                    "mode": "peer",
                    "connect": {"endpoints": [f"tcp/127.0.0.1:{zport}"]},
                    "listen": {"endpoints": []},
                    "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
                }
            )
        )
    )
    try:
        with open(folder / "daemon.log", "wb") as log:
            daemon = subprocess.Popen(
                [*PY, "run", "--config", str(cfg), "--state-dir", str(folder)],
                stdout=subprocess.PIPE,
                stderr=log,
            )
        procs.append(daemon)
        assert daemon.stdout is not None and daemon.stdout.readline(), (folder / "daemon.log").read_text()
        with open(folder / "ui.log", "wb") as log:
            ui = subprocess.Popen(
                [
                    *PY,
                    "ui",
                    "--node",
                    NODE,
                    "--connect",
                    f"tcp/127.0.0.1:{zport}",
                    "--listen",
                    f"127.0.0.1:{ui_port}",
                ],
                stdout=subprocess.PIPE,
                stderr=log,
            )
        procs.append(ui)
        assert ui.stdout is not None
        url = json.loads(ui.stdout.readline())["ui"]
        time.sleep(3.0)  # warm-up: the camera open, the detector built
        st0 = status(session)
        c0, t0 = cpu_s(daemon.pid), time.monotonic()
        time.sleep(args.seconds)
        idle_pct = 100 * (cpu_s(daemon.pid) - c0) / (time.monotonic() - t0)
        idle_rss = rss_mb(daemon.pid)
        st1 = status(session)
        from playwright.sync_api import sync_playwright

        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=args.chromium, args=["--no-sandbox"])
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.goto(url)
            page.wait_for_function(
                "() => window.seedlocOverlay && window.seedlocOverlay.state.drawn > 5", timeout=30000
            )
            page.wait_for_timeout(2000)
            st2 = status(session)
            c2, u2, t2 = cpu_s(daemon.pid), cpu_s(ui.pid), time.monotonic()
            n2 = page.evaluate("window.seedlocOverlay.state.drawLog.length")
            r2 = page.evaluate("[window.seedlocOverlay.state.frames, window.seedlocOverlay.state.skipped]")
            t_end = t2 + args.seconds
            while time.monotonic() < t_end:
                page.wait_for_timeout(250)  # Playwright's loop serves the page meanwhile
            t3 = time.monotonic()
            watch_pct = 100 * (cpu_s(daemon.pid) - c2) / (t3 - t2)
            ui_pct = 100 * (cpu_s(ui.pid) - u2) / (t3 - t2)
            st3 = status(session)
            log = page.evaluate("window.seedlocOverlay.state.drawLog")[n2:]
            r3 = page.evaluate("[window.seedlocOverlay.state.frames, window.seedlocOverlay.state.skipped]")
            browser.close()
        daemon_rss, ui_rss = rss_mb(daemon.pid), rss_mb(ui.pid)
    finally:
        session.close()
        for p in reversed(procs):
            p.terminate()
            p.wait(15)
    v1, v2, v3 = st1.get("video", {}), st2["video"], st3["video"]
    lat = np.array([drawn_ms - capture_ms for _, drawn_ms, capture_ms in log])
    window = t3 - t2
    out = {
        "seconds": args.seconds,
        "video_fps_cap": args.fps,
        "video_width": args.width,
        "camera": f"{n_frames} frames 1280x720 at 30 fps, MJPG AVI, looped in real time",
        "nobody_watching": {
            "daemon_cpu_pct": idle_pct,
            "daemon_rss_mb": idle_rss,
            "frames_published": v1.get("published", 0) - st0.get("video", {}).get("published", 0),
        },
        "page_watching": {
            "daemon_cpu_pct": watch_pct,
            "frames_published_per_s": (v3["published"] - v2["published"]) / window,
            "frames_dropped_busy": v3["dropped"] - v2["dropped"],
            "encoder_thread_cpu_pct": 100 * (v3["cpu_s"] - v2["cpu_s"]) / window,
            "page_frames_received_per_s": (r3[0] - r2[0]) / window,
            "page_frames_drawn_per_s": len(log) / window,
            "page_frames_skipped_while_decoding": r3[1] - r2[1],
            "capture_to_drawn_ms": {
                "p50": float(np.percentile(lat, 50)),
                "p99": float(np.percentile(lat, 99)),
            },
            "ui_cpu_pct": ui_pct,
        },
        "frame_publishing_cpu_pct_of_one_core": watch_pct - idle_pct,
        "daemon_rss_mb": daemon_rss,
        "ui_rss_mb": ui_rss,
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
