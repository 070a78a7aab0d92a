"""End-to-end: `seedloc demo --headless`, the README's first command, from start to its summary."""

from __future__ import annotations

import json
import os
import subprocess

import pytest

from tests.hil.support import PY

pytestmark = pytest.mark.slow  # daemons in real time


@pytest.mark.skipif(os.environ.get("SEEDLOC_SKIP_DEMO") == "1", reason="SEEDLOC_SKIP_DEMO=1")
def test_demo_headless_calibrates_the_tip_then_localises() -> None:
    p = subprocess.run(
        [*PY, "demo", "--headless", "--duration", "36"],
        check=False,
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    summary = json.loads(p.stdout[p.stdout.index("{\n") :])
    assert summary["tip_error_mm"] < 0.5
    assert summary["error_mm"] < 0.5
    assert summary["daemon_exit"] == 0
    # Without a terminal too, the demo starts the cart's page and stops it cleanly.
    assert summary["ui"].startswith("http://127.0.0.1:") and summary["ui_exit"] == 0
