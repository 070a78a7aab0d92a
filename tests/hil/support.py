"""Helpers the end-to-end tests share: a free port, a daemon config, the NDI emulator and the daemon as
processes, a query, wait for a port or a condition, stop a process."""

from __future__ import annotations

import itertools
import json
import os
import random
import re
import signal
import socket
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import zenoh

from testkit.config import TIP_IN_MARKER_MM, Table, write_daemon_config
from testkit.processes import PY

SCENE = "S1"

# Test servers take their ports from a block below Linux's ephemeral range (32768–60999), where bind(0) and
# outgoing connections take theirs, one block per xdist worker: between the check below and the server's
# own bind, no client's source port, no zenoh link and no other worker can take the port. A test process
# runs at most one block's worth of servers; the random start keeps two suites on one box apart.
_PORT_BLOCK = 800
_PORT_BASE = 20000


def _worker_index() -> int:
    m = re.fullmatch(r"gw(\d+)", os.environ.get("PYTEST_XDIST_WORKER", ""))
    i = int(m.group(1)) if m else 0
    if _PORT_BASE + (i + 1) * _PORT_BLOCK > 32768:
        raise RuntimeError(
            f"xdist worker {i}: at most {(32768 - _PORT_BASE) // _PORT_BLOCK} workers have ports"
        )
    return i


def _port_cycle() -> Iterator[int]:
    lo = _PORT_BASE + _worker_index() * _PORT_BLOCK
    start = random.randrange(_PORT_BLOCK)
    return itertools.cycle([lo + (start + i) % _PORT_BLOCK for i in range(_PORT_BLOCK)])


_ports = _port_cycle()


def free_port() -> int:
    """A loopback TCP port that nothing holds now and that this process has not handed out before (until
    the block wraps). The port is not held: the server binds it itself; see the block above for why no
    one else takes it meanwhile."""
    for _ in range(_PORT_BLOCK):
        port = next(_ports)
        with socket.socket() as s:  # no SO_REUSEADDR: a port with connections in TIME_WAIT counts as taken
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
        return port
    lo = _PORT_BASE + _worker_index() * _PORT_BLOCK
    raise RuntimeError(f"no free port on 127.0.0.1 in {lo}–{lo + _PORT_BLOCK - 1}")


def write_config(
    folder: Path, node: str, zenoh: Table, ndi_port: int, epoch_ns: int, recording: Table | None = None
) -> Path:
    """A daemon config: the NDI emulator on TCP at ndi_port, the emulated USB probe, scene S1, a known tip,
    recordings in folder (with the other `recording` keys given)."""
    return write_daemon_config(
        folder / f"{node}.toml",
        node=node,
        zenoh=zenoh,
        devices={
            "tracker": f"ndi+socket://127.0.0.1:{ndi_port}",
            "probe": f"probe+emu://?scene={SCENE}&seed=0&epoch_ns={epoch_ns}",
        },
        estimator={"tip_mm": TIP_IN_MARKER_MM},
        recording={"dir": folder, **(recording or {})},
    )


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


class Emulator:
    def __init__(self, port: int, epoch_ns: int, log: Path) -> None:
        self.port, self.epoch_ns, self.log = port, epoch_ns, log
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self) -> None:
        with open(self.log, "ab") as f:
            self.proc = subprocess.Popen(
                [
                    *PY,
                    "emulate",
                    "ndi",
                    "--listen",
                    f"127.0.0.1:{self.port}",
                    "--scene",
                    SCENE,
                    "--epoch-ns",
                    str(self.epoch_ns),
                ],
                stdout=subprocess.DEVNULL,
                stderr=f,
            )
        wait_port(self.port)

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)


def start_daemon(cfg: Path, folder: Path, name: str) -> subprocess.Popen[bytes]:
    with open(folder / f"{name}.log", "wb") as log:
        proc = subprocess.Popen(
            [*PY, "run", "--config", str(cfg), "--state-dir", str(folder)], stdout=subprocess.PIPE, stderr=log
        )
    assert proc.stdout is not None
    line = proc.stdout.readline()
    assert line, f"daemon did not start: {(folder / f'{name}.log').read_text()}"
    proc.ready = json.loads(line)  # type: ignore[attr-defined]
    return proc


def get(
    session: zenoh.Session, key: str, payload: Any = None, timeout: float = 10.0
) -> tuple[dict[str, Any] | None, str | None]:
    body = payload if isinstance(payload, bytes | str) else json.dumps(payload or {})
    replies = list(session.get(key, payload=body, timeout=timeout))
    assert replies, f"no reply on {key}"
    r = replies[0]
    if r.ok is not None:
        return json.loads(r.ok.payload.to_string()), None
    assert r.err is not None
    return None, json.loads(r.err.payload.to_string())["error"]
