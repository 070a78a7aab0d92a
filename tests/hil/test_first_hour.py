"""`seedloc demo` as a new user meets it: from start to its summary, where to connect, a port already
taken, a signal from `timeout` or systemd, and the demo's folder.

Every demo of the suite is in this file, so they run one after another on one worker: each listens on
the usual IGTL and page ports when they look free, and two demos started together would both see them
free and one daemon would lose the bind."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Self

import cv2
import numpy as np
import pytest
import zenoh

from testkit.config import write_daemon_config
from tests.hil.support import PY, free_port, start_daemon, stop, wait_for

pytestmark = [
    pytest.mark.skipif(os.environ.get("SEEDLOC_SKIP_DEMO") == "1", reason="SEEDLOC_SKIP_DEMO=1"),
    pytest.mark.slow,  # demos and daemons in real time
]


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


class Demo:
    """`seedloc demo --headless` in a child process, its stdout lines collected by a thread."""

    def __init__(self, tmp: Path, *args: str) -> None:
        env = dict(os.environ, TMPDIR=str(tmp))  # the demo's folder goes under the test's own
        self.proc = subprocess.Popen(
            [*PY, "demo", "--headless", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env
        )
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, name="demo-stdout")
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for raw in self.proc.stdout:
            self.lines.append(raw.decode(errors="replace").rstrip("\n"))

    def wait_line(self, pattern: str, timeout_s: float = 90.0) -> re.Match[str]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for line in list(self.lines):
                m = re.search(pattern, line)
                if m:
                    return m
            if self.proc.poll() is not None and not self._reader.is_alive():
                break
            time.sleep(0.05)
        raise AssertionError(f"no line matching {pattern!r}: {self.lines}")

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        """A demo the test did not end (it failed first) is killed, so it leaves nothing behind."""
        if self.proc.poll() is None:
            self.proc.kill()
            self.finish()

    def finish(self, timeout_s: float = 60.0) -> int:
        try:
            code = self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            code = self.proc.wait(10)
        self._reader.join(10)
        assert self.proc.stdout is not None and self.proc.stderr is not None
        self.proc.stdout.close()
        self.stderr = self.proc.stderr.read().decode(errors="replace")
        self.proc.stderr.close()
        return code


def children_of(pid: int) -> set[int]:
    """Live (not zombie) processes whose parent is pid, from /proc."""
    out = set()
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            state, ppid = stat.rsplit(")", 1)[1].split()[:2]
            if int(ppid) == pid and state != "Z":
                out.add(int(entry.name))
    return out


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def assert_they_end(pids: set[int], timeout_s: float = 30.0) -> None:
    """Every pid ends within timeout_s; any that did not is killed, so a failure leaves nothing behind."""
    try:
        wait_for(lambda: not any(alive(p) for p in pids), timeout_s, "the demo's children to end")
    finally:
        for p in pids:
            if alive(p):
                os.kill(p, signal.SIGKILL)


@contextmanager
def held_port() -> Iterator[int]:
    """A port something already listens on, as when a zenoh router or another demo runs."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        yield int(s.getsockname()[1])


def readme_client_gets_a_seed(endpoint: str, timeout_s: float) -> dict[str, object]:
    """The README's ten-line client, connected where the demo said."""
    cfg = zenoh.Config.from_json5(
        json.dumps(
            {
                "mode": "peer",
                "connect": {"endpoints": [endpoint]},
                "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            }
        )
    )
    with zenoh.open(cfg) as session:
        sub = session.declare_subscriber("seedloc/*/seed", zenoh.handlers.RingChannel(16))
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            sample = sub.try_recv()
            if sample is not None:
                msg: dict[str, object] = json.loads(sample.payload.to_string())
                return msg
            time.sleep(0.1)
    raise AssertionError(f"no seedloc/*/seed on {endpoint} within {timeout_s:.0f} s")


def test_demo_on_a_taken_port_says_where_to_connect_and_sigterm_ends_everything(tmp_path: Path) -> None:
    with held_port() as taken, Demo(tmp_path, "--duration", "20", "--zenoh-port", str(taken)) as demo:
        m = demo.wait_line(rf"zenoh port 127\.0\.0\.1:{taken} is taken.*using (\d+) instead")
        endpoint = f"tcp/127.0.0.1:{m.group(1)}"
        demo.wait_line(rf"zenoh: connect to {re.escape(endpoint)}; .*seedloc/demo/seed")
        children = children_of(demo.proc.pid)
        assert len(children) >= 2  # the NDI emulator and the daemon (the page starts next)
        msg = readme_client_gets_a_seed(endpoint, 90.0)
        assert msg["node"] == "demo"
        children |= children_of(demo.proc.pid)
        assert len(children) == 3  # emulator, daemon, page
        demo.proc.send_signal(signal.SIGTERM)
        code = demo.finish()
    assert_they_end(children)
    assert code == 128 + signal.SIGTERM, demo.stderr[-2000:]
    assert not list(tmp_path.glob("seedloc-demo-*"))  # the folder goes with the demo


def test_demo_keep_keeps_its_folder_and_prints_it(tmp_path: Path) -> None:
    with Demo(tmp_path, "--duration", "20", "--zenoh-port", str(free_port()), "--keep") as demo:
        demo.wait_line(r"^daemon up")
        children = children_of(demo.proc.pid)
        demo.proc.send_signal(signal.SIGTERM)
        code = demo.finish()
    assert_they_end(children)
    assert code == 128 + signal.SIGTERM
    folders = list(tmp_path.glob("seedloc-demo-*"))
    assert len(folders) == 1 and (folders[0] / "daemon.log").is_file()
    assert any(line.endswith(f"its folder is kept: {folders[0]}") for line in demo.lines), demo.lines


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_demo_children_end_even_when_the_demo_is_killed(tmp_path: Path) -> None:
    with Demo(tmp_path, "--duration", "20", "--zenoh-port", str(free_port())) as demo:
        demo.wait_line(r"^daemon up")
        children = children_of(demo.proc.pid)
        assert len(children) >= 2
        demo.proc.kill()  # no clean-up runs in the demo: the kernel tells its children
        demo.finish()
    assert_they_end(children)


def test_the_daemon_reports_a_file_that_ended_and_runs_on(tmp_path: Path) -> None:
    video = tmp_path / "run.avi"
    writer = cv2.VideoWriter(
        str(video), cv2.CAP_FFMPEG, cv2.VideoWriter.fourcc(*"MJPG"), 10.0, (320, 240), False
    )
    for k in range(5):
        writer.write(np.full((240, 320), 60 + 10 * k, np.uint8))
    writer.release()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = write_daemon_config(
        tmp_path / "seedloc.toml",
        node="files",
        zenoh={"listen": [endpoint]},
        devices={"camera": f"camera+file://{video}?pace=fast", "probe": "probe+emu://?scene=S1&seed=0"},
        recording={"enabled": False},
    )
    proc = start_daemon(cfg, tmp_path, "daemon")
    try:
        with zenoh.open(
            zenoh.Config.from_json5(
                json.dumps(
                    {
                        "mode": "peer",
                        "connect": {"endpoints": [endpoint]},
                        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
                    }
                )
            )
        ) as session:

            def camera_status() -> dict[str, object] | None:
                replies = [r.ok for r in session.get("seedloc/files/status", timeout=2.0) if r.ok is not None]
                if not replies:
                    return None
                cam: dict[str, object] = json.loads(replies[0].payload.to_string())["devices"]["camera"]
                return cam if cam.get("stopped") else None

            wait_for(camera_status, 30.0, "the camera to be reported stopped")
            cam = camera_status()
            assert cam is not None and str(cam["stopped"]).startswith("ended: ") and cam["reconnects"] == 0
            time.sleep(1.0)  # it stays stopped: not re-opened and replayed
            again = camera_status()
            assert again is not None and again["reconnects"] == 0 and again["errors"] == 0
        assert proc.poll() is None  # the daemon runs on
    finally:
        code = stop(proc)
    assert code == 0, (tmp_path / "daemon.log").read_text()[-2000:]
