"""`seedloc ui` benchmark (issue 15): publish → drawn on the page, measured in the browser; the ui's CPU, RSS.

    .venv/bin/python -m benchmarks.ui --seconds 60

This process is the daemon's side of zenoh: a peer on loopback that publishes `seed` at 45 Hz and
`probe/tip` at 60 Hz (and `status` every second), each seed stamped with its publish wall-clock time.
`seedloc ui` runs in its own process, and one page is open in headless Chromium (Debian's, through
Playwright) at 1280×800. The page logs the wall-clock time at which each estimate was first rendered
(performance.timeOrigin + performance.now(), after renderer.render in the animation frame); the latency is
that minus the publish time, on one host and one clock. An estimate superseded before the next frame is
never drawn and not counted (its count is printed); so that dropping more of them cannot flatter the figure,
`every_seed_ms` counts every published estimate until it or a newer one was first drawn. CPU is utime+stime of the ui process over the measured
window as % of one core, RSS at the end. WebGL runs on SwiftShader here (no GPU), on the same 2 cores.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from seedloc.service.demo import free_port
from testkit.browser import chromium
from testkit.figures import p50_p99
from testkit.messages import seed_message, status_message
from testkit.processes import peer, ui_on_peer
from testkit.procstat import cpu_s, rss_mb

NODE = "bench"


def _seed(seq: int, t: float, rng: np.random.Generator) -> dict[str, object]:
    r = 0.4 + 0.1 * np.sin(seq / 50)
    a = rng.normal(size=(3, 3)) * 0.05
    cov = (np.diag([r**2 / 7.8, (r / 2) ** 2 / 7.8, (r / 3) ** 2 / 7.8]) + a @ a.T * 0.01).tolist()
    position_mm = (np.array([60.0, -110.0, -1450.0]) + rng.normal(size=3) * 0.05).tolist()
    return seed_message(NODE, seq, position_mm, cov, r, t_unix_s=t)


def _tip(k: int, t: float) -> dict[str, object]:
    phase = k / 60
    tip = [60 + 30 * np.cos(phase), -110 + 30 * np.sin(phase), -1450 + 20 + 5 * np.sin(3 * phase)]
    return {
        "schema": "seedloc.tip/1",
        "node": NODE,
        "t_unix_s": t,
        "frame": "tracker",
        "tip_mm": tip,
        "axis": [0.0, 0.0, -1.0],
    }


def _publish_and_watch(
    page: Any, pubs: dict[str, Any], ui_pid: int, seconds: float
) -> tuple[dict[int, float], float, float]:
    """Publish status at 1 Hz, tips at 60 Hz and seeds at 45 Hz for a 5 s warm-up and then `seconds`;
    returns the seeds published in the measured window (seq → publish wall-clock s), the ui's CPU
    (% of one core) over that window and its RSS (MiB) at the end."""
    rng = np.random.default_rng(0)
    published: dict[int, float] = {}
    t0 = time.monotonic()
    warm_s = 5.0
    cpu0 = None
    n_seed = n_tip = 0
    next_seed = next_tip = next_status = t0
    while (now := time.monotonic()) < t0 + warm_s + seconds:
        if cpu0 is None and now >= t0 + warm_s:
            cpu0, t_cpu0 = cpu_s(ui_pid), now
        if now >= next_status:
            pubs["status"].put(json.dumps(status_message(NODE, "benchmark")))
            next_status += 1.0
        if now >= next_tip:
            pubs["probe/tip"].put(json.dumps(_tip(n_tip, time.time())))
            n_tip += 1
            next_tip += 1 / 60
        if now >= next_seed:
            wall = time.time()
            pubs["seed"].put(json.dumps(_seed(n_seed, wall, rng)))
            if now >= t0 + warm_s:
                published[n_seed] = wall
            n_seed += 1
            next_seed += 1 / 45
        # Let Playwright's loop run (it serves the page's events) between publishes.
        page.wait_for_timeout(max(1.0, 1e3 * (min(next_seed, next_tip) - time.monotonic())))
    assert cpu0 is not None
    return published, 100 * (cpu_s(ui_pid) - cpu0) / (time.monotonic() - t_cpu0), rss_mb(ui_pid)


def _measure(
    args: argparse.Namespace,
) -> tuple[dict[int, float], list[tuple[int, float, float]], float, float]:
    """The ui and a page against this process as the daemon: the seeds published (seq → wall s), the
    page's draw log ([seq, drawn ms, received ms]), the ui's CPU % and RSS MiB."""
    zport = free_port()
    session = peer(listen=[f"tcp/127.0.0.1:{zport}"])
    pubs = {
        k: session.declare_publisher(f"seedloc/{NODE}/{k}", encoding=zenoh.Encoding.APPLICATION_JSON)
        for k in ("seed", "probe/tip", "status")
    }
    with tempfile.TemporaryDirectory(prefix="seedloc-ui-bench-") as tmp:
        ui, url = ui_on_peer(NODE, zport, free_port(), Path(tmp) / "ui.log")
        try:
            with chromium(args.chromium) as browser:
                page = browser.new_page(viewport={"width": 1280, "height": 800})
                page.goto(url)
                page.wait_for_function("() => window.seedlocPage !== undefined")
                if args.hide_canvas:
                    page.evaluate("document.getElementById('view3d').style.display = 'none'")
                published, cpu_pct, rss = _publish_and_watch(page, pubs, ui.pid, args.seconds)
                page.wait_for_timeout(500)
                log = page.evaluate("window.seedlocPage.drawLog")
        finally:
            ui.terminate()
            ui.wait(15)
            session.close()
    return published, log, cpu_pct, rss


def _every_seed_ms(published: dict[int, float], log: list[tuple[int, float, float]]) -> list[float]:
    """Every published estimate: until the first frame that showed it or a newer one (ms)."""
    firsts = sorted((seq, t_ms) for seq, t_ms, _ in log if seq in published)
    every: list[float] = []
    j = 0
    for seq in sorted(published):
        while j < len(firsts) and firsts[j][0] < seq:
            j += 1
        if j < len(firsts):
            every.append(firsts[j][1] - 1e3 * published[seq])
    return every


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--chromium", default="/usr/bin/chromium")
    ap.add_argument("--hide-canvas", action="store_true", help="no 3-D view: what the rendering costs")
    args = ap.parse_args(argv)
    published, log, cpu_pct, rss = _measure(args)
    lat = np.array([t_ms - 1e3 * published[seq] for seq, t_ms, _ in log if seq in published])
    recv = np.array([r_ms - 1e3 * published[seq] for seq, _, r_ms in log if seq in published])
    every = _every_seed_ms(published, log)
    out = {
        "seconds": args.seconds,
        "seeds_published": len(published),
        "seeds_drawn": int(lat.size),
        "latency_ms": {**p50_p99(lat), "max": float(lat.max())},
        "every_seed_ms": p50_p99(every),
        "publish_to_page_message_ms": p50_p99(recv),
        "ui_cpu_pct_of_one_core": cpu_pct,
        "ui_rss_mb": rss,
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
