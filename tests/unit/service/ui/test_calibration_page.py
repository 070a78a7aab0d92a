"""The calibration result page in headless Chromium, after a real time calibration on the emulated cart.

As on the cart: the NDI emulator on TCP, `seedloc run` with the emulated probe and a known tip, one
`seedloc ui`; the page's Time calibration and Solve τ buttons run the calibration, the reply links to
/calibration, and that page must show the daemon's numbers and draw its three plots (checked on pixels).
"""

from __future__ import annotations

import io
import json
import re
import subprocess
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from testkit.browser import chromium
from testkit.processes import spawn_daemon, spawn_ui, wait_ready
from tests.hil.support import free_port, stop
from tests.unit.service.ui.browser import (
    CHROMIUM,
    NEEDS_CHROMIUM,
    SHOTS,
    start_cart,
    text,
    wait_text,
)

pytestmark = [NEEDS_CHROMIUM, pytest.mark.slow]  # the daemon in real time

ACQUISITION_S = 4.0  # of real time: ~180 readings, plenty for τ (the solver needs 20 pairs)


@pytest.fixture(scope="module")
def cart(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    folder = tmp_path_factory.mktemp("calpage")
    procs: list[subprocess.Popen[bytes]] = []
    try:
        ndi, cfg = start_cart(folder, "calpage", free_port())
        procs.append(ndi)
        # The daemon, the ui and the browser start side by side: each takes seconds to import on a busy box.
        daemon = spawn_daemon(cfg, folder, folder / "daemon.log")
        procs.append(daemon)
        ui = spawn_ui(["--config", str(cfg), "--listen", f"127.0.0.1:{free_port()}"], folder / "ui.log")
        procs.append(ui)
        with chromium(CHROMIUM) as browser:
            wait_ready(daemon, folder / "daemon.log")
            yield {"browser": browser, "url": wait_ready(ui, folder / "ui.log")["ui"]}
    finally:
        for p in reversed(procs):
            stop(p)


def _pixels(png: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)


def _blue(img: np.ndarray) -> int:  # used readings and the τ cost curve
    return int(((img[..., 2] > 150) & (img[..., 2] > img[..., 0] + 80)).sum())


def _green(img: np.ndarray) -> int:  # the chosen τ
    return int(
        ((img[..., 1] > 150) & (img[..., 1] > img[..., 0] + 60) & (img[..., 1] > img[..., 2] + 30)).sum()
    )


def test_after_a_time_calibration_the_page_shows_its_numbers_and_plots(cart: dict[str, Any]) -> None:
    errors: list[str] = []
    ctx = cart["browser"].new_context(viewport={"width": 1280, "height": 800})
    try:
        page = ctx.new_page()
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(cart["url"] + "calibration")  # before any calibration: the daemon's own reason, no plots
        wait_text(
            page,
            "#cal-verdict",
            "No calibration result to show: the calibration in use .from config. was not solved here",
        )
        assert not page.locator("#plot-time").is_visible()
        page.goto(cart["url"])
        wait_text(page, "#role", "operator")
        wait_text(page, "#link", "daemon connected")
        page.click("button.cmd[data-mode=time-calibration]")
        wait_text(page, "#reply", r"start time-calibration: done")
        page.wait_for_timeout(1e3 * ACQUISITION_S)
        page.click("button.cmd[data-verb=calibrate-time]")
        reply = wait_text(page, "#reply", r"calibrate-time: (done|refused)", 60)
        assert "done" in reply, reply
        tau_ms = re.search(r"τ (-?[0-9.]+) ms", reply)
        assert tau_ms, reply
        if SHOTS is not None:
            SHOTS.mkdir(parents=True, exist_ok=True)
            (SHOTS / "calibrated-1280.png").write_bytes(page.screenshot())
        page.click("#reply-calibration")  # the reply offers the plots
        page.wait_for_url(re.compile(r"/calibration$"))
        page.wait_for_function("() => window.seedlocCalibration.draws > 0", timeout=15_000)

        shown = page.evaluate("window.seedlocCalibration.detail")
        detail = page.request.get(cart["url"] + "calibration.json").json()
        assert shown == detail and detail["kind"] == "time-calibration"
        r = detail["residuals"]
        assert r["n"] == detail["n_used"] + detail["n_rejected"] == len(r["resid_mm"]) > 100
        # The numbers on the page are the calibration's: the command's reply, then the detail.
        assert f"{1e3 * detail['time_offset_s']:.1f}" == tau_ms.group(1)
        assert text(page, "#fig-tau").startswith(
            f"{1e3 * detail['time_offset_s']:.1f} ± {1e3 * detail['time_offset_sd_s']:.1f} ms"
        )
        assert text(page, "#fig-tip") == "[5.00, -8.00, 150.00]"
        assert text(page, "#fig-counts") == f"{detail['n_used']} used · {detail['n_rejected']} rejected"
        assert text(page, "#fig-gated") == f"{detail['n_gated_poses']} as gross pose errors"
        assert text(page, "#fig-rms").startswith(f"{detail['residual_rms_mm']:.2f} mm")
        assert text(page, "#fig-kind") == "time calibration"
        verdict = text(page, "#cal-verdict")
        if detail["verdict"]["ok"]:
            assert verdict.startswith("✓ Nothing looks wrong")
        else:
            assert all(p in verdict for p in detail["verdict"]["problems"]), verdict
        # The plots are drawn: readings (blue) on both residual plots, the profile and the chosen τ.
        for sel in ("#plot-time", "#plot-range"):
            assert _blue(_pixels(page.locator(sel).screenshot())) > 300, sel
        tau_img = _pixels(page.locator("#plot-tau").screenshot())
        assert _blue(tau_img) > 200 and _green(tau_img) > 100
        if SHOTS is not None:
            (SHOTS / "calibration-1280.png").write_bytes(page.screenshot(full_page=True))
            (SHOTS / "calibration-detail.json").write_text(json.dumps(detail))
        # The live page shows the same τ as the calibration in use, and links here.
        page.click("a.back")
        wait_text(page, "#calibration", rf"τ {re.escape(tau_ms.group(1))} ms")
        assert page.locator("#calibration-link").get_attribute("href") == "/calibration"
    finally:
        ctx.close()
    tablet = cart["browser"].new_context(viewport={"width": 768, "height": 1024})
    try:
        page = tablet.new_page()
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(cart["url"] + "calibration")
        page.wait_for_function("() => window.seedlocCalibration.draws > 0", timeout=15_000)
        assert page.evaluate("document.documentElement.scrollWidth") <= 768
        for sel in ("#cal-verdict", "#fig-tau", "#plot-time", "#plot-range", "#plot-tau"):
            box = page.locator(sel).bounding_box()
            assert box is not None and box["width"] > 200 and box["x"] >= 0 and box["x"] + box["width"] <= 768
        assert _blue(_pixels(page.locator("#plot-time").screenshot())) > 300
        if SHOTS is not None:
            (SHOTS / "calibration-768.png").write_bytes(page.screenshot(full_page=True))
    finally:
        tablet.close()
    assert errors == [], errors
