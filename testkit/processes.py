"""The seedloc processes that tests and benchmarks start, and their zenoh peer on loopback.

`seedloc run`, `seedloc ui`, `seedloc emulate ndi` and `seedloc emulate probe` as subprocesses of this interpreter, each with its
stderr in a log file that a failed start quotes; a zenoh peer with multicast scouting off that talks only
to the endpoints it is given; and a poll for a condition that may take a while to come true.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import zenoh

from seedloc.service.bus import zenoh_config
from seedloc.service.config import ZenohSettings

PY = [sys.executable, "-m", "seedloc.service.cli"]


def peer(listen: Sequence[str] = (), connect: Sequence[str] = ()) -> zenoh.Session:
    """A zenoh peer on exactly these endpoints (scouting off: it finds nobody it was not told about)."""
    return zenoh.open(zenoh_config(ZenohSettings(mode="peer", listen=tuple(listen), connect=tuple(connect))))


def ndi_emulator(port: int, scene: str, epoch_ns: int, stderr: Any) -> subprocess.Popen[bytes]:
    """`seedloc emulate ndi` on 127.0.0.1:port playing scene from epoch_ns (monotonic ns); stderr is a
    file or subprocess.DEVNULL. Not waited for: it listens a moment later."""
    argv = [*PY, "emulate", "ndi", "--scene", scene, "--epoch-ns", str(epoch_ns)]
    return subprocess.Popen(
        [*argv, "--listen", f"127.0.0.1:{port}"], stdout=subprocess.DEVNULL, stderr=stderr
    )


def probe_emulator(scene: str, seed: int, epoch_ns: int, log: Path) -> tuple[subprocess.Popen[bytes], str]:
    """`seedloc emulate probe`: the probe as a CDC-ACM serial device on a pseudo-terminal, playing scene
    (RNG seed) from epoch_ns, in a process of its own, its stderr in `log`; with the probe+serial:// URL
    it prints once it serves."""
    argv = [*PY, "emulate", "probe", "--scene", scene, "--seed", str(seed), "--epoch-ns", str(epoch_ns)]
    with open(log, "wb") as f:
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=f)
    assert proc.stdout is not None
    url = proc.stdout.readline().decode().strip()
    if not url.startswith("probe+serial://"):
        proc.kill()
        proc.wait()
        raise RuntimeError(f"seedloc emulate probe did not start ({url!r}); {log}:\n{log.read_text()}")
    return proc, url


def spawn_daemon(
    cfg: Path, state_dir: Path, log: Path, *options: str, env: Mapping[str, str] | None = None
) -> subprocess.Popen[bytes]:
    """`seedloc run --config cfg [options] --state-dir state_dir`, stderr to log. Not waited for: the
    caller starts what else it needs meanwhile, then wait_ready."""
    argv = [*PY, "run", "--config", str(cfg), *options, "--state-dir", str(state_dir)]
    with open(log, "wb") as f:
        return subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=f, env=env)


def wait_ready(proc: subprocess.Popen[bytes], log: Path) -> dict[str, Any]:
    """The JSON line a seedloc process prints once it serves; if it ended instead, fail with its log."""
    assert proc.stdout is not None
    line = proc.stdout.readline()
    assert line, f"ended before it was ready; {log}:\n{log.read_text()}"
    return dict(json.loads(line))


def spawn_ui(args: list[str], log: Path) -> subprocess.Popen[bytes]:
    """`seedloc ui` with args, stderr to log. Not waited for (see wait_ready: its line holds the address)."""
    with open(log, "wb") as f:
        return subprocess.Popen([*PY, "ui", *args], stdout=subprocess.PIPE, stderr=f)


def start_ui(args: list[str], log: Path) -> tuple[subprocess.Popen[bytes], str]:
    """`seedloc ui` with args, stderr to log; returns the process and the address it printed once ready."""
    proc = spawn_ui(args, log)
    return proc, str(wait_ready(proc, log)["ui"])


def ui_on_peer(node: str, zenoh_port: int, ui_port: int, log: Path) -> tuple[subprocess.Popen[bytes], str]:
    """`seedloc ui` for node on 127.0.0.1:ui_port, connected to the zenoh peer on 127.0.0.1:zenoh_port
    (the daemon, or a session that publishes as it does); the process and the page's address."""
    connect = f"tcp/127.0.0.1:{zenoh_port}"
    return start_ui(["--node", node, "--connect", connect, "--listen", f"127.0.0.1:{ui_port}"], log)


def eventually(cond: Callable[[], object], timeout_s: float = 5.0) -> bool:
    """Whether cond() came true within timeout_s (polled every 10 ms; asked once more at the end)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.01)
    return bool(cond())
