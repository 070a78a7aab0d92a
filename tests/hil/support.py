"""Helpers the end-to-end tests share: a daemon config, wait for a port or a condition, stop a process."""

from __future__ import annotations

import signal
import socket
import subprocess
import time
from pathlib import Path
from typing import Any

SCENE = "S1"


def write_config(
    folder: Path, node: str, zenoh_lines: str, ndi_port: int, epoch_ns: int, recording_lines: str = ""
) -> Path:
    """A daemon config: the NDI emulator on TCP at ndi_port, the emulated USB probe, scene S1, a known tip."""
    cfg = folder / f"{node}.toml"
    cfg.write_text(f"""
[node]
name = "{node}"
[zenoh]
{zenoh_lines}
[devices]
tracker = "ndi+socket://127.0.0.1:{ndi_port}"
probe = "probe+emu://?scene={SCENE}&seed=0&epoch_ns={epoch_ns}"
[estimator]
tip_mm = [5.0, -8.0, 150.0]
[recording]
dir = "{folder}"
{recording_lines}
""")
    return cfg


def wait_port(port: int, timeout_s: float = 15.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise TimeoutError(f"nothing listens on 127.0.0.1:{port}")


def stop(proc: subprocess.Popen[bytes]) -> int:
    """SIGTERM, then SIGKILL after 15 s; the exit code."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        code = proc.wait(15)
    except subprocess.TimeoutExpired:
        proc.kill()
        code = proc.wait(5)
    if proc.stdout is not None:
        proc.stdout.close()
    return code


def wait_for(pred: Any, timeout_s: float, what: str) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")
