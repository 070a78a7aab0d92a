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
from tests.hil.support import SCENE, wait_port

CHROMIUM = next(
    (p for p in ("/usr/bin/chromium", shutil.which("chromium") or "") if p and os.path.exists(p)), None
)
NEEDS_CHROMIUM = pytest.mark.skipif(
    CHROMIUM is None, reason="no chromium browser (apt-get install chromium; .ci/run installs it)"
)
SHOTS = Path(os.environ["SEEDLOC_UI_SHOTS"]) if os.environ.get("SEEDLOC_UI_SHOTS") else None


def start_ndi_emulator(port: int, epoch_ns: int, log: Path) -> subprocess.Popen[bytes]:
    """The NDI emulator on 127.0.0.1:port playing the HIL scene from epoch_ns, once it listens."""
    with open(log, "wb") as f:
        proc = ndi_emulator(port, SCENE, epoch_ns, f)
    wait_port(port)
    return proc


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
