"""The cart's page in headless Chromium, as a person uses it, against the whole system on emulators.

Processes: the NDI emulator on TCP, `seedloc run` with the emulated USB probe (a known tip, so it starts
localising), and two `seedloc ui`: one as on the cart (loopback pages are operators) and one as a LAN
would see it (loopback is view-only, the operator token unlocks). The cart's ui also connects to a zenoh
peer in this process that publishes navigated tools (`tool/<name>`) under the daemon's node, with
distances the tests choose (the emulated tracker has no pointer here). The browser is Debian's chromium driven
by Playwright; these tests skip only when no chromium is installed (.ci/run installs it).
"""

from __future__ import annotations

import io
import json
import re
import subprocess
import threading
import time
from collections.abc import Iterator
from typing import Any
from urllib.parse import urlsplit

import numpy as np
import pytest
import zenoh

from seedloc.drivers.scene import scenario
from testkit.browser import checked_page, chromium
from testkit.processes import peer, spawn_daemon, start_ui, wait_ready
from tests.hil.support import SCENE, free_port, stop
from tests.unit.service.ui.browser import (
    CHROMIUM,
    NEEDS_CHROMIUM,
    SHOTS,
    shot,
    start_cart,
    text,
    wait_text,
)

pytestmark = [NEEDS_CHROMIUM, pytest.mark.slow]  # the daemon in real time

TOKEN = "cart-7-operator-token-for-tests"


@pytest.fixture(scope="module")
def cart(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    folder = tmp_path_factory.mktemp("ui")
    zport = free_port()
    procs: list[subprocess.Popen[bytes]] = []
    sessions: list[Any] = []
    try:
        ndi, cfg = start_cart(folder, "uipage", zport)
        procs.append(ndi)
        tools_port = free_port()
        tools = peer(listen=[f"tcp/127.0.0.1:{tools_port}"])
        sessions.append(tools)
        daemon = spawn_daemon(cfg, folder, folder / "daemon.log")
        procs.append(daemon)
        wait_ready(daemon, folder / "daemon.log")
        operator, op_url = start_ui(
            [
                "--config",
                str(cfg),
                "--listen",
                f"127.0.0.1:{free_port()}",
                "--connect",
                f"tcp/127.0.0.1:{zport}",
                "--connect",
                f"tcp/127.0.0.1:{tools_port}",
            ],
            folder / "ui.log",
        )
        procs.append(operator)
        (folder / "ui.token").write_text(TOKEN + "\n")
        lan, lan_url = start_ui(
            [
                "--config",
                str(cfg),
                "--listen",
                f"127.0.0.1:{free_port()}",
                "--no-loopback-operator",
                "--token-file",
                str(folder / "ui.token"),
            ],
            folder / "ui-lan.log",
        )
        procs.append(lan)
        with chromium(CHROMIUM) as browser:
            yield {"browser": browser, "url": op_url, "lan_url": lan_url, "folder": folder, "tools": tools}
    finally:
        for p in reversed(procs):
            stop(p)
        for z in sessions:
            z.close()
    for name in ("ui.log", "ui-lan.log"):
        assert TOKEN not in (folder / name).read_text()


@pytest.fixture
def page(cart: dict[str, Any]) -> Iterator[Any]:
    with checked_page(cart["browser"]) as p:
        yield p


def test_page_loads_only_from_loopback_and_weighs_under_1_mb(cart: dict[str, Any], page: Any) -> None:
    requests: list[str] = []
    sizes: dict[str, int] = {}

    def on_response(r: Any) -> None:
        if r.url.startswith("http"):
            sizes[r.url] = len(r.body())

    page.on("request", lambda r: requests.append(r.url))
    page.on("websocket", lambda ws: requests.append(ws.url))
    page.on("response", on_response)
    page.goto(cart["url"])
    wait_text(page, "#link", "daemon connected")
    page.wait_for_load_state("networkidle")
    hosts = {urlsplit(u).hostname for u in requests if not u.startswith("data:")}
    assert hosts == {"127.0.0.1"}, requests
    assert any(u.startswith("ws://127.0.0.1:") and u.endswith("/ws") for u in requests)
    assert any("three.module.min.js" in u for u in requests)
    total = sum(sizes.values())
    assert total <= 1_000_000, sizes
    assert total > 700_000  # three.js is in it: the sum measures what the page really loads
    assert page.locator("#video").is_hidden()  # the tracker is not a camera: no video panel


def test_shows_a_converging_estimate_from_the_emulated_devices(cart: dict[str, Any], page: Any) -> None:
    page.goto(cart["url"])
    wait_text(page, "#role", "operator")
    wait_text(page, "#estimate", r"\d+ used")

    def used() -> int:
        m = re.search(r"(\d+) used", text(page, "#estimate"))
        return int(m.group(1)) if m else 0

    used_before = used()
    page.click("button.cmd[data-mode=localize]")  # a new acquisition: watch it converge from the start
    wait_text(page, "#reply", r"start localize: done, state localizing")
    r95: list[float] = []
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:
        m = re.match(r"([0-9.]+)", text(page, "#r95"))
        if m and (r95 or used() < used_before):  # from the new acquisition's first estimate on
            r95.append(float(m.group(1)))
            # As tests/hil waits for: a fresh acquisition can be briefly overconfident in its first hundreds.
            if r95[-1] < 0.5 and used() > 600:
                break
        page.wait_for_timeout(250)
    shot(page, "converged-1280")
    assert text(page, "#state") == "localizing"
    # From many millimetres down to under one: the page follows the estimate as it converges.
    assert r95[-1] < 0.5 and max(r95) > 4 * r95[-1], " ".join(f"{x:.2f}" for x in r95)
    seed = re.search(r"seed \[([-0-9., ]+)\] mm \(tracker\)", text(page, "#estimate"))
    assert seed, text(page, "#estimate")
    pos = np.array([float(x) for x in seed.group(1).split(",")])
    assert np.linalg.norm(pos - scenario(SCENE, 0).seed_mm) < 1.0
    assert re.search(r"probe\s+up", text(page, "#devices")) and re.search(
        r"tracker\s+up", text(page, "#devices")
    )
    assert "tip [5.00, -8.00, 150.00] mm" in text(page, "#calibration")
    assert "start" in text(page, "#events")


def test_a_tip_the_live_filter_refined_shows_beside_the_calibration(cart: dict[str, Any], page: Any) -> None:
    """status carries the tip in use; once the live filter has moved it off the calibration's, the page
    says so. The cart's tip is configured, so exact: a status as a refining daemon sends it comes from the
    test, twenty times a second against the daemon's one."""
    page.goto(cart["url"])
    calibrated = r"tip \[5\.00, -8\.00, 150\.00\] mm \(marker frame\)"
    wait_text(page, "#calibration", calibrated + " · τ")
    status = {
        "schema": "seedloc.status/1",
        "node": "uipage",
        "state": "localizing",
        "message": "localizing",
        "calibration": {"tip_mm": [5.0, -8.0, 150.0], "time_offset_s": 0.0, "source": "config"},
        "tip_in_use_mm": [5.21, -8.02, 149.93],
        "devices": {},
        "recording": None,
    }
    stop_publishing = threading.Event()

    def publishing() -> None:
        while not stop_publishing.wait(0.05):
            cart["tools"].put(
                "seedloc/uipage/status", json.dumps(status), encoding=zenoh.Encoding.APPLICATION_JSON
            )

    publisher = threading.Thread(target=publishing, name="test-status-publisher")
    publisher.start()
    try:
        wait_text(
            page,
            "#calibration",
            calibrated + r", in use \[5\.21, -8\.02, 149\.93\] \(refined by the readings\)",
        )
        shot(page, "tip-refined-1280")
    finally:
        stop_publishing.set()
        publisher.join()
    wait_text(page, "#calibration", calibrated + " · τ")  # the daemon's own status again: the tip as given


def test_buttons_change_the_state_and_a_refusal_shows_the_daemons_text(
    cart: dict[str, Any], page: Any
) -> None:
    page.goto(cart["url"])
    wait_text(page, "#role", "operator")
    page.click("button.cmd[data-verb=stop]")
    wait_text(page, "#reply", r"stop: done, state idle")
    wait_text(page, "#state", r"^idle$")
    page.click("button.cmd[data-verb=calibrate-tip]")
    reply = wait_text(page, "#reply", "refused")
    assert reply.startswith("calibrate-tip refused: calibrate-tip needs state tip-calibration (now idle)"), (
        reply
    )
    assert "bad" in (page.get_attribute("#reply", "class") or "")
    shot(page, "refused-1280")
    page.click("button.cmd[data-mode=tracking]")
    wait_text(page, "#state", r"^tracking$")
    page.click("button.cmd[data-mode=localize]")
    wait_text(page, "#state", r"^localizing$")


def test_a_view_only_page_cannot_command_until_unlocked(cart: dict[str, Any], page: Any) -> None:
    page.goto(cart["lan_url"])
    wait_text(page, "#link", "daemon connected")
    assert text(page, "#role") == "view only"
    assert "enter the operator token" in text(page, "#viewonly")
    assert page.locator("button.cmd").count() == 8
    assert all(b.is_disabled() for b in page.locator("button.cmd").all())
    shot(page, "view-only-1280")
    state = text(page, "#state")
    # Enabled by hand in the page, the button still gets nowhere: the server refuses, the daemon is untouched.
    page.evaluate("document.querySelector('button.cmd[data-verb=stop]').disabled = false")
    page.click("button.cmd[data-verb=stop]")
    assert "view only" in wait_text(page, "#reply", "refused")
    page.wait_for_timeout(1500)  # a status message a second: long enough to see a change if one happened
    assert text(page, "#state") == state
    page.fill("#token", "not-the-token-at-all")
    page.click("#auth button")
    wait_text(page, "#reply", "wrong operator token")
    assert text(page, "#role") == "view only"
    page.fill("#token", TOKEN)
    page.click("#auth button")
    wait_text(page, "#role", "operator")
    assert page.input_value("#token") == ""  # not left in the form
    assert TOKEN not in page.url
    assert not any(b.is_disabled() for b in page.locator("button.cmd").all())


def test_the_3d_view_draws_the_seed_probe_and_path(cart: dict[str, Any], page: Any) -> None:
    from PIL import Image

    page.goto(cart["url"])
    wait_text(page, "#stop-ready", "STOP-READY", 60)
    page.wait_for_function("() => window.seedlocPage.tips > 100")
    png = page.locator("#scene").screenshot()
    if SHOTS is not None:
        (SHOTS / "canvas.png").write_bytes(png)
    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    h, w, _ = img.shape
    background = np.array([0x11, 0x14, 0x18])
    drawn = np.abs(img - background).sum(axis=2) > 40
    assert drawn.mean() > 0.01, f"only {drawn.mean():.4f} of the canvas is drawn"
    # The close-up in the bottom right shows the ellipsoid (pink), the path shows blue lines.
    s = int(min(w, h) * 0.38)
    inset = img[h - 8 - s : h - 8, w - 8 - s : w - 8]
    pink = (inset[..., 0] > 80) & (inset[..., 0] > inset[..., 1] + 30) & (inset[..., 2] > inset[..., 1])
    assert pink.mean() > 0.1, f"ellipsoid pixels {pink.mean():.4f}"
    yellow = (inset[..., 0] > 150) & (inset[..., 1] > 100) & (inset[..., 2] < 90)
    assert yellow.sum() > 20, "no weak axis in the close-up"
    blue = (img[..., 2] > 150) & (img[..., 2] > img[..., 0] + 60)
    assert blue.sum() > 200, "no tip path drawn"


def test_the_page_fits_a_768_px_tablet(cart: dict[str, Any]) -> None:
    ctx = cart["browser"].new_context(viewport={"width": 768, "height": 1024})
    try:
        p = ctx.new_page()
        p.goto(cart["url"])
        wait_text(p, "#link", "daemon connected")
        p.wait_for_function("() => window.seedlocPage.seeds > 0")
        assert p.evaluate("document.documentElement.scrollWidth") <= 768
        for sel in ("#scene", "#state", "#r95", "#stop-ready", "button.cmd[data-verb=stop]", "#devices"):
            box = p.locator(sel).bounding_box()
            assert (
                box is not None and box["width"] > 0 and box["x"] >= 0 and box["x"] + box["width"] <= 768
            ), sel
        shot(p, "tablet-768")
    finally:
        ctx.close()


def test_eigen_decomposition_in_the_page_matches_numpy(cart: dict[str, Any], page: Any) -> None:
    # The ellipsoid's axes come from the page's own 3×3 solver; check it against numpy on hard cases.
    page.goto(cart["url"])
    page.wait_for_function("() => typeof window.seedlocEig === 'function'")
    rng = np.random.default_rng(3)
    cases = [np.diag([4.0, 1.0, 0.25]), np.eye(3) * 0.01, np.diag([1e-6, 1e-6, 1.0])]
    for _ in range(20):
        a = rng.normal(size=(3, 3))
        cases.append(a @ a.T * 10 ** rng.uniform(-3, 1))
    for c in cases:
        out = page.evaluate("(c) => window.seedlocEig(c)", c.tolist())
        vals, vecs = np.array(out["values"]), np.array(out["vectors"])
        assert np.allclose(np.sort(vals), np.linalg.eigvalsh(c), rtol=1e-9, atol=1e-12 * np.abs(c).max())
        assert np.allclose(vecs @ np.diag(vals) @ vecs.T, c, atol=1e-9 * np.abs(c).max())
        assert np.allclose(vecs.T @ vecs, np.eye(3), atol=1e-9)


def _tool_message(name: str, tip_mm: np.ndarray, seed_mm: np.ndarray, sd_mm: float, i: int) -> dict[str, Any]:
    """A tool/<name> message as service/navigation.py makes it, against a seed at seed_mm."""
    v = seed_mm - tip_mm
    d = float(np.linalg.norm(v))
    axis = np.array([0.0, 0.0, -1.0])
    return {
        "schema": "seedloc.tool/1",
        "node": "uipage",
        "tool": name,
        "t_unix_s": time.time(),
        "frame": "tracker",
        "tip_mm": tip_mm.tolist(),
        "axis": axis.tolist(),
        "frame_counter": i,
        "distance_mm": d,
        "direction": (v / d).tolist(),
        "distance_sd_mm": sd_mm,
        "ahead_deg": float(np.degrees(np.arccos(np.clip(axis @ v / d, -1, 1)))),
        "seed_seq": 1,
    }


def test_navigated_tools_show_their_distance_and_are_drawn_then_go_stale(
    cart: dict[str, Any], page: Any
) -> None:
    seed = scenario(SCENE, 0).seed_mm
    # 43.9 mm from the seed (far: violet) and 3.9 mm (near: green)
    tips = {"pointer": seed + [30.0, -20.0, 25.0], "pen": seed + [-3.0, 2.0, 1.5]}
    sds = {"pointer": 0.42, "pen": 0.318}
    page.goto(cart["url"])
    wait_text(page, "#link", "daemon connected")
    assert page.locator("#tools").is_hidden()  # no tool yet: no tool panel
    sent: dict[str, dict[str, Any]] = {}

    def publish(i: int) -> None:
        for name, tip in tips.items():
            sent[name] = _tool_message(name, tip, seed, sds[name], i)
            cart["tools"].put(
                f"seedloc/uipage/tool/{name}",
                json.dumps(sent[name]),
                encoding=zenoh.Encoding.APPLICATION_JSON,
            )

    def publishing() -> None:  # at 20 Hz, as a tracker that sees both tools, until told to stop
        i = 0
        while not stop_publishing.wait(0.05):
            publish(i := i + 1)

    stop_publishing = threading.Event()
    publisher = threading.Thread(target=publishing, name="test-tools-publisher")
    publisher.start()
    try:
        _check_tools_shown_and_drawn(cart, page, tips, sent)
    finally:
        stop_publishing.set()
        publisher.join()
    # No message for over a second: stale, said so, and greyed in the view.
    wait_text(page, '#tools .tool[data-tool="pointer"]', r"STALE: no pose for \d+ s", 5)
    assert page.evaluate("window.seedlocPage.tools.pointer.stale")
    page.wait_for_function("() => window.seedlocPage.toolsDrawn.pointer.colour === 0x6b7683")
    shot(page, "tools-stale-1280")


def _check_tools_shown_and_drawn(
    cart: dict[str, Any], page: Any, tips: dict[str, np.ndarray], sent: dict[str, dict[str, Any]]
) -> None:
    from PIL import Image

    page.wait_for_function("(n) => Object.keys(window.seedlocPage.tools).length === n", arg=len(tips))
    for name in tips:
        row = page.locator(f'#tools .tool[data-tool="{name}"]')
        shown = row.inner_text()
        d, sd = sent[name]["distance_mm"], sent[name]["distance_sd_mm"]
        # The distance shown is the one published, with its 95 % interval and the angle off the axis.
        assert row.locator(".d").inner_text() == f"{d:.1f}", shown
        assert f"± {1.959964 * sd:.2f} mm (95 %)" in shown, shown
        assert f"seed {sent[name]['ahead_deg']:.0f}° off the tool's axis" in shown, shown
        assert "STALE" not in shown

    # Drawn: the tool's colour on the canvas around its tip, where its label is. (Where the tip is drawn is
    # read just after the picture: the view follows the daemon's path as it grows, a little at a time, so a
    # picture taken while it moved is taken again, a few times at most.)
    def tips_drawn() -> tuple[dict[str, Any], dict[str, int]]:
        img = np.asarray(Image.open(io.BytesIO(page.locator("#scene").screenshot())).convert("RGB")).astype(
            int
        )
        drawn = page.evaluate("window.seedlocPage.toolsDrawn")
        hits = {}
        for name, t in drawn.items():
            colour = np.array([(t["colour"] >> 16) & 255, (t["colour"] >> 8) & 255, t["colour"] & 255])
            x, y = round(t["x"]), round(t["y"])
            near_tip = img[max(y - 20, 0) : y + 21, max(x - 20, 0) : x + 21]
            hits[name] = int((np.abs(near_tip - colour).sum(axis=2) < 60).sum())
        return drawn, hits

    for _ in range(5):
        drawn, hits = tips_drawn()
        if all(h >= 10 for h in hits.values()):
            break
    assert set(drawn) == set(tips)
    assert all(t["in_scene"] and t["visible"] and t["shown"] for t in drawn.values()), drawn
    assert drawn["pen"]["colour"] == 0x7CFF4F and drawn["pointer"]["colour"] == 0xB388FF  # near, far
    for name, t in drawn.items():
        assert hits[name] >= 10, f"{name} is not drawn at {round(t['x'])},{round(t['y'])}"
        label = page.locator(".tool-label", has_text=name)
        assert label.is_visible() and f"{sent[name]['distance_mm']:.1f} mm" in label.inner_text()
    shot(page, "tools-1280")
    # On a tablet the rows fit too.
    ctx = cart["browser"].new_context(viewport={"width": 768, "height": 1024})
    try:
        tablet = ctx.new_page()
        tablet.goto(cart["url"])
        tablet.wait_for_function("() => Object.keys(window.seedlocPage.tools).length === 2")
        assert tablet.evaluate("document.documentElement.scrollWidth") <= 768
        box = tablet.locator("#tools").bounding_box()
        assert box is not None and box["x"] >= 0 and box["x"] + box["width"] <= 768
        shot(tablet, "tools-768")
    finally:
        ctx.close()
