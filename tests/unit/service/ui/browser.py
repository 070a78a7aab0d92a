"""What the page tests share: Debian's chromium, the seedloc processes (testkit), screenshots, text waits."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import time
from pathlib import Path
from typing import Any

import pytest

from testkit.processes import ndi_emulator
from tests.hil.support import SCENE, free_port, wait_port, write_config

CHROMIUM = next(
    (p for p in ("/usr/bin/chromium", shutil.which("chromium") or "") if p and os.path.exists(p)), None
)
NEEDS_CHROMIUM = pytest.mark.skipif(
    CHROMIUM is None, reason="no chromium browser (apt-get install chromium; .ci/run installs it)"
)
SHOTS = Path(os.environ["SEEDLOC_UI_SHOTS"]) if os.environ.get("SEEDLOC_UI_SHOTS") else None


def start_cart(folder: Path, node: str, zport: int) -> tuple[subprocess.Popen[bytes], Path]:
    """The cart on emulators: the NDI emulator playing the HIL scene from a second from now (returned once
    it listens), and the config of a daemon on it (the emulated probe too) that listens for zenoh on zport
    and records nothing."""
    ndi_port = free_port()
    epoch_ns = time.monotonic_ns() + 1_000_000_000
    with open(folder / "ndi.log", "wb") as f:
        proc = ndi_emulator(ndi_port, SCENE, epoch_ns, f)
    wait_port(ndi_port)
    zenoh_table = {"listen": [f"tcp/127.0.0.1:{zport}"]}
    return proc, write_config(folder, node, zenoh_table, ndi_port, epoch_ns, {"enabled": False})


def text(page: Any, sel: str) -> str:
    return str(page.locator(sel).inner_text())


def wait_text(page: Any, sel: str, pattern: str, timeout_s: float = 30.0) -> str:
    deadline = time.monotonic() + timeout_s
    seen = ""
    while time.monotonic() < deadline:
        seen = text(page, sel)
        if re.search(pattern, seen):
            return seen
        page.wait_for_timeout(100)
    raise AssertionError(f"{sel} never matched {pattern!r}; last {seen!r}")


def shot(page: Any, name: str, full_page: bool = True) -> None:
    """Keep a screenshot under $SEEDLOC_UI_SHOTS (to look at), when set."""
    if SHOTS is not None:
        SHOTS.mkdir(parents=True, exist_ok=True)
        # Bytes, not path=: Playwright writes a path from a thread pool of its own loop.
        (SHOTS / f"{name}.png").write_bytes(page.screenshot(full_page=full_page))
