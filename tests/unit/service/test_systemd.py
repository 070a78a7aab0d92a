"""systemd glue: sd_notify on a real datagram socket, the watchdog policy, and the unit/config files.

The fake manager is what systemd is to the daemon: an AF_UNIX datagram socket named by NOTIFY_SOCKET.
The unit file is checked with the installed systemd-analyze (verify, security --offline), which needs no
running systemd; those tests skip only when systemd-analyze is absent (.ci/run installs it).
"""

from __future__ import annotations

import fnmatch
import itertools
import logging
import os
import re
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tomllib
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from seedloc.service.sdnotify import Notifier, Watchdog
from testkit.config import TIP_IN_MARKER_MM, write_daemon_config
from testkit.processes import PY

ROOT = Path(__file__).resolve().parents[3]
SYSTEMD = ROOT / "systemd"
UNIT = SYSTEMD / "seedloc.service"


class FakeManager:
    """The receiving end of NOTIFY_SOCKET, with SO_PASSCRED so each datagram carries the sender's PID."""

    def __init__(self, address: str | bytes, env_value: str) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_PASSCRED, 1)
        self.sock.bind(address)
        self.sock.settimeout(5.0)
        self.env = {"NOTIFY_SOCKET": env_value}

    def recv(self) -> tuple[str, int]:
        """One datagram and the PID the kernel attached to it (what NotifyAccess=main checks)."""
        data, ancdata, _, _ = self.sock.recvmsg(4096, socket.CMSG_SPACE(12))
        pid = -1
        for level, kind, payload in ancdata:
            if level == socket.SOL_SOCKET and kind == socket.SCM_CREDENTIALS:
                pid = struct.unpack("iII", payload[:12])[0]
        return data.decode(), pid

    def message(self) -> str:
        return self.recv()[0]

    def assert_silent(self) -> None:
        self.sock.settimeout(0.05)
        try:
            with pytest.raises(TimeoutError):
                self.sock.recv(4096)
        finally:
            self.sock.settimeout(5.0)

    def drain(self) -> list[str]:
        """Every datagram waiting now, without blocking."""
        out = []
        self.sock.setblocking(False)
        try:
            while True:
                out.append(self.sock.recv(4096).decode())
        except BlockingIOError:
            return out
        finally:
            self.sock.settimeout(5.0)

    def fill(self, n: Notifier) -> int:
        """Send until the queue is full (the kernel refuses without blocking); returns how many fitted."""
        for sent in range(100_000):
            if not n.status("filler"):
                return sent
        raise AssertionError("the receive queue never filled")

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def manager(tmp_path: Path) -> Iterator[FakeManager]:
    path = tmp_path / "notify"
    assert len(str(path)) < 104, "AF_UNIX path too long for sun_path"
    m = FakeManager(str(path), str(path))
    yield m
    m.close()


@pytest.fixture
def abstract_manager() -> Iterator[FakeManager]:
    name = f"seedloc-test-{uuid.uuid4().hex}"
    m = FakeManager(b"\0" + name.encode(), "@" + name)
    yield m
    m.close()


# --- Notifier -----------------------------------------------------------------------------------------


@pytest.mark.parametrize("which", ["manager", "abstract_manager"])
def test_messages_arrive_as_sent(which: str, request: pytest.FixtureRequest) -> None:
    m: FakeManager = request.getfixturevalue(which)
    n = Notifier(m.env)
    assert n.enabled
    assert n.ready("publishing")
    assert m.recv() == ("READY=1\nSTATUS=publishing", os.getpid())
    assert n.status("localizing, r95 0.8 mm")
    assert m.message() == "STATUS=localizing, r95 0.8 mm"
    assert n.watchdog()
    assert m.message() == "WATCHDOG=1"
    assert n.stopping()
    assert m.message() == "STOPPING=1"
    assert n.stopping("closing recording")
    assert m.message() == "STOPPING=1\nSTATUS=closing recording"
    assert n.extend_timeout(12.5)
    assert m.message() == "EXTEND_TIMEOUT_USEC=12500000"
    assert n.ready()
    assert m.message() == "READY=1"


def test_status_newlines_cannot_inject_fields(manager: FakeManager) -> None:
    Notifier(manager.env).status("bad\nREADY=1")
    assert manager.message() == "STATUS=bad READY=1"


def test_reads_notify_socket_from_the_process_environment(manager: FakeManager) -> None:
    # The daemon constructs Notifier() with no arguments; the datagram must come from its own PID.
    env = {**os.environ, **manager.env}
    code = "from seedloc.service.sdnotify import Notifier; import sys; sys.exit(0 if Notifier().ready('up') else 1)"
    proc = subprocess.run([sys.executable, "-c", code], env=env, timeout=60, check=False)
    assert proc.returncode == 0
    text, pid = manager.recv()
    assert text == "READY=1\nSTATUS=up"
    assert pid > 0
    assert pid != os.getpid()


def test_no_notify_socket_is_a_no_op() -> None:
    n = Notifier({})
    assert not n.enabled
    assert not n.ready("x")
    assert not n.status("x")
    assert not n.watchdog()
    assert not n.stopping()
    assert n.watchdog_interval_s() is None


def test_unusable_socket_is_logged_once_and_never_raises(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    n = Notifier({"NOTIFY_SOCKET": str(tmp_path / "gone")})
    with caplog.at_level(logging.WARNING, logger="seedloc.service.sdnotify"):
        assert not n.watchdog()
        assert not n.watchdog()
    assert len([r for r in caplog.records if "sd_notify" in r.getMessage()]) == 1


def test_unsupported_address_disables_notifications(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING, logger="seedloc.service.sdnotify"):
        n = Notifier({"NOTIFY_SOCKET": "vsock:2:1234"})
    assert not n.enabled
    assert "vsock:2:1234" in caplog.text


@pytest.mark.parametrize(
    ("usec", "pid", "expected"),
    [
        ("10000000", None, 10.0),
        ("10000000", "self", 10.0),
        ("10000000", "other", None),  # inherited by a child: not ours to ping
        ("0", None, None),
        ("-5", None, None),
        ("ten", None, None),
        (None, None, None),
    ],
)
def test_watchdog_interval_from_environment(
    manager: FakeManager, usec: str | None, pid: str | None, expected: float | None
) -> None:
    env = dict(manager.env)
    if usec is not None:
        env["WATCHDOG_USEC"] = usec
    if pid is not None:
        env["WATCHDOG_PID"] = str(os.getpid() if pid == "self" else os.getpid() + 1)
    assert Notifier(env).watchdog_interval_s() == expected


# --- Watchdog policy ----------------------------------------------------------------------------------


def _watchdog(
    m: FakeManager, checks: dict[str, bool], healthy_status: str | Callable[[], str] = "running"
) -> Watchdog:
    notifier = Notifier({**m.env, "WATCHDOG_USEC": "2000000"})  # WatchdogSec=2s
    return Watchdog(notifier, lambda: dict(checks), healthy_status=healthy_status)


def test_pings_at_half_the_interval_while_all_checks_pass(manager: FakeManager) -> None:
    wd = _watchdog(manager, {"ndi": True, "probe": True, "pipeline": True})
    assert wd.period_s == 1.0
    assert wd.tick(100.0)  # first tick pings at once
    assert manager.message() == "WATCHDOG=1"
    assert not wd.tick(100.5)
    assert not wd.tick(100.999)
    manager.assert_silent()
    assert wd.tick(101.0)
    assert manager.message() == "WATCHDOG=1"


def test_main_loop_pings_regularly_and_stops_while_a_thread_is_stuck(manager: FakeManager) -> None:
    checks = {"ndi": True, "probe": True}
    wd = _watchdog(manager, checks)  # WatchdogSec=2s, ping period 1 s
    pings: list[float] = []
    for k in range(121):  # 12 s of a 10 Hz main loop
        t = k / 10
        checks["probe"] = not 4.0 <= t < 7.0  # the probe reader hangs for 3 s
        if wd.tick(t):
            pings.append(t)
        received = manager.drain()
        assert received.count("WATCHDOG=1") == (1 if pings and pings[-1] == t else 0)
    gaps = {a: b - a for a, b in itertools.pairwise(pings)}
    healthy = [g for a, g in gaps.items() if not 3.0 <= a < 7.0]
    # Healthy: a ping every period (the loop's 0.1 s step is the only slack), well inside WatchdogSec.
    assert healthy
    assert all(abs(g - 1.0) < 1e-9 for g in healthy)
    # Stuck: no ping from 4 s to 7 s, a gap longer than WatchdogSec, so systemd would kill and restart.
    assert not [p for p in pings if 4.0 <= p < 7.0]
    assert max(gaps.values()) > 2.0
    assert 7.0 in pings  # and pings resume on the first tick after recovery


def test_failing_check_is_reported_once_then_cleared(manager: FakeManager) -> None:
    checks = {"ndi": True, "probe": False, "pipeline": False}
    wd = _watchdog(manager, checks, healthy_status=lambda: "localizing")
    assert not wd.tick(0.0)
    assert manager.message() == "STATUS=watchdog held: pipeline, probe not live"
    assert wd.failing == ("pipeline", "probe")
    # Still failing on later ticks: no ping and no repeated status datagram.
    assert not wd.tick(0.1)
    assert not wd.tick(5.0)
    manager.assert_silent()
    checks["pipeline"] = True
    assert not wd.tick(5.1)
    assert manager.message() == "STATUS=watchdog held: probe not live"
    checks["probe"] = True
    assert wd.tick(5.2)
    assert manager.message() == "STATUS=localizing"
    assert manager.message() == "WATCHDOG=1"
    assert wd.failing == ()


@pytest.mark.timeout(20)  # a blocking sendto() would hang here, not fail slowly
def test_a_full_queue_drops_instead_of_blocking(
    manager: FakeManager, caplog: pytest.LogCaptureFixture
) -> None:
    # PID 1 busy: the manager's queue is full. The daemon's loop must not stall in sendto().
    n = Notifier(manager.env)
    with caplog.at_level(logging.WARNING, logger="seedloc.service.sdnotify"):
        assert manager.fill(n) > 0
        assert not n.watchdog()
    assert "sd_notify" in caplog.text
    manager.drain()
    assert n.watchdog()
    assert manager.message() == "WATCHDOG=1"


@pytest.mark.timeout(20)
def test_a_dropped_ping_or_status_is_retried_on_the_next_tick(manager: FakeManager) -> None:
    checks = {"ndi": True}
    wd = _watchdog(manager, checks)
    assert wd.tick(0.0)
    manager.drain()
    manager.fill(Notifier(manager.env))
    assert not wd.tick(1.0)  # due, all live, but the ping could not be sent
    manager.drain()
    assert wd.tick(1.1)  # still due: sent now, not a period later
    assert manager.drain() == ["WATCHDOG=1"]
    checks["ndi"] = False
    manager.fill(Notifier(manager.env))
    assert not wd.tick(2.2)  # the "held" status is dropped too
    manager.drain()
    assert not wd.tick(2.3)
    assert manager.drain() == ["STATUS=watchdog held: ndi not live"]
    assert not wd.tick(2.4)
    assert manager.drain() == []


def test_raising_or_empty_checks_hold_the_pings(manager: FakeManager) -> None:
    def broken() -> dict[str, bool]:
        raise RuntimeError("bug")

    n = Notifier({**manager.env, "WATCHDOG_USEC": "1000000"})
    assert not Watchdog(n, broken).tick(0.0)
    assert "checks (RuntimeError)" in manager.message()
    assert not Watchdog(n, dict).tick(0.0)
    assert "none registered" in manager.message()
    manager.assert_silent()


def test_without_watchdog_usec_tick_does_nothing(manager: FakeManager) -> None:
    calls = []

    def checks() -> dict[str, bool]:
        calls.append(1)
        return {"ndi": True}

    wd = Watchdog(Notifier(manager.env), checks)
    assert not wd.enabled
    assert not wd.tick(0.0)
    assert not wd.tick(10.0)
    assert calls == []
    manager.assert_silent()


# --- the daemon under a fake manager (what systemd sees of `seedloc run`) ----------------------------


def _run_command(cfg: Path, state_dir: Path) -> list[str]:
    """`seedloc run` on this config (the unit's ExecStart), its state in state_dir."""
    return [*PY, "run", "--config", str(cfg), "--state-dir", str(state_dir)]


def test_daemon_notifies_ready_pings_and_stops_on_sigterm(manager: FakeManager, tmp_path: Path) -> None:
    from tests.hil.support import free_port

    cfg = write_daemon_config(
        tmp_path / "seedloc.toml",
        node="notifytest",
        zenoh={"listen": [f"tcp/127.0.0.1:{free_port()}"]},
        devices={"probe": "probe+emu://?scene=S1&seed=0"},
        estimator={"tip_mm": TIP_IN_MARKER_MM},
        recording={"enabled": False},
    )
    env = {**os.environ, **manager.env, "WATCHDOG_USEC": "1000000"}  # WatchdogSec=1s: ping every 0.5 s
    manager.sock.settimeout(30.0)  # interpreter, numpy, zenoh start-up on a loaded CI box
    proc = subprocess.Popen(
        _run_command(cfg, tmp_path), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    try:
        text, pid = manager.recv()
        assert text.startswith("READY=1\nSTATUS=")
        # NotifyAccess=main: systemd accepts only datagrams sent by the main PID itself.
        assert pid == proc.pid
        pings = [manager.recv() for _ in range(3)]
        assert pings == [("WATCHDOG=1", proc.pid)] * 3
        _stop_cleanly(manager, proc)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=10)


def _stop_cleanly(manager: FakeManager, proc: subprocess.Popen[bytes]) -> None:
    """SIGTERM: the watchdog pings stop with STOPPING=1, and the process exits 0."""
    proc.send_signal(signal.SIGTERM)
    while (text := manager.message()) == "WATCHDOG=1":
        pass
    assert text.startswith("STOPPING=1")
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err.decode()[-2000:]


def test_daemon_exits_78_on_a_bad_config_before_notifying(manager: FakeManager, tmp_path: Path) -> None:
    # The exit code RestartPreventExitStatus=78 relies on; and no READY for a daemon that never ran.
    cfg = write_daemon_config(tmp_path / "seedloc.toml", estimator={"sigma_d_mm": -1})
    env = {**os.environ, **manager.env}
    proc = subprocess.run(
        _run_command(cfg, tmp_path), env=env, capture_output=True, text=True, timeout=60, check=False
    )
    assert proc.returncode == 78
    assert "sigma_d_mm" in proc.stderr
    manager.assert_silent()


# --- unit file, checked by systemd-analyze --------------------------------------------------------------

needs_analyze = pytest.mark.skipif(
    shutil.which("systemd-analyze") is None,
    reason="systemd-analyze not installed (apt-get install systemd; .ci/run does this)",
)


def _analyze(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["systemd-analyze", *args], capture_output=True, text=True, timeout=60, check=False)


def _unit_with_existing_exec(tmp_path: Path, extra: str = "") -> Path:
    # verify checks that ExecStart's binary exists and is executable; /opt/seedloc/venv is the target's
    # path, not this machine's, so verify a copy that runs this venv's console script instead.
    exe = shutil.which("seedloc", path=str(Path(sys.executable).parent))
    assert exe, "the venv's seedloc console script is missing"
    text = UNIT.read_text()
    assert "ExecStart=/opt/seedloc/venv/bin/seedloc run" in text
    text = text.replace("ExecStart=/opt/seedloc/venv/bin/seedloc", f"ExecStart={exe}") + extra
    copy = tmp_path / "seedloc.service"
    copy.write_text(text)
    return copy


@needs_analyze
def test_unit_verifies_clean(tmp_path: Path) -> None:
    proc = _analyze("verify", "--recursive-errors=no", "--man=no", str(_unit_with_existing_exec(tmp_path)))
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.strip() == ""


@needs_analyze
def test_unit_as_shipped_fails_only_on_the_target_executable() -> None:
    proc = _analyze("verify", "--recursive-errors=no", "--man=no", str(UNIT))
    complaints = [line for line in proc.stderr.splitlines() if line.strip()]
    if Path("/opt/seedloc/venv/bin/seedloc").exists():  # run on a deployed box: nothing to complain about
        assert proc.returncode == 0, complaints
        return
    assert complaints
    assert all("/opt/seedloc/venv/bin/seedloc" in line for line in complaints), complaints


@needs_analyze
def test_verify_would_catch_a_typo(tmp_path: Path) -> None:
    # The clean result above means something: a misspelt key makes the same command fail.
    typo = _unit_with_existing_exec(tmp_path, extra="\n[Service]\nWatchdogSecs=5s\n")
    assert _analyze("verify", "--recursive-errors=no", "--man=no", str(typo)).returncode != 0


@needs_analyze
def test_unit_security_exposure_at_most_2_5() -> None:
    proc = _analyze("security", "--offline=yes", str(UNIT))
    if proc.returncode != 0 and "offline" in proc.stderr:
        pytest.skip(f"this systemd-analyze has no --offline: {proc.stderr.strip()}")
    assert proc.returncode == 0, proc.stderr
    found = re.search(r"Overall exposure level for seedloc\.service: (\d+\.\d+)", proc.stdout)
    assert found, proc.stdout[-2000:]
    assert float(found.group(1)) <= 2.5
    # --threshold is on the 0..100 scale (25 = 2.5) and gives CI a non-zero exit above it.
    assert _analyze("security", "--offline=yes", "--threshold=25", str(UNIT)).returncode == 0


# --- unit file contents the deployment docs rely on ---------------------------------------------------


def _unit_entries(path: Path) -> dict[tuple[str, str], list[str]]:
    entries: dict[tuple[str, str], list[str]] = {}
    section = ""
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("["):
            section = line.strip("[]")
            continue
        key, _, value = line.partition("=")
        entries.setdefault((section, key.strip()), []).append(value.strip())
    return entries


def test_unit_restart_and_notify_policy() -> None:
    e = _unit_entries(UNIT)

    def one(section: str, key: str) -> str:
        assert len(e[(section, key)]) == 1, key
        return e[(section, key)][0]

    assert one("Service", "Type") == "notify"
    assert one("Service", "NotifyAccess") == "main"
    assert one("Service", "Restart") == "on-failure"
    assert "78" in one("Service", "RestartPreventExitStatus").split()
    assert (
        one("Service", "ExecStart") == "/opt/seedloc/venv/bin/seedloc run --config /etc/seedloc/seedloc.toml"
    )
    assert one("Service", "WatchdogSec")
    assert one("Service", "StateDirectory") == "seedloc"
    # A start limit that can actually be hit with this RestartSec (the defaults, 5 in 10 s, never are).
    restart_s = float(one("Service", "RestartSec").removesuffix("s"))
    burst = int(one("Unit", "StartLimitBurst"))
    assert burst * restart_s < float(one("Unit", "StartLimitIntervalSec"))
    # Devices: the four driver groups, and not PrivateDevices (which hides them).
    allowed = {v.split()[0] for v in e[("Service", "DeviceAllow")]}
    assert allowed == {"char-ttyUSB", "char-ttyACM", "char-usb_device", "char-video4linux"}
    assert one("Service", "DevicePolicy") == "closed"
    assert ("Service", "PrivateDevices") not in e
    assert set(one("Service", "SupplementaryGroups").split()) == {"dialout", "plugdev", "video"}


# --- sysusers / tmpfiles, applied to a scratch root ---------------------------------------------------


@pytest.mark.skipif(shutil.which("systemd-sysusers") is None, reason="systemd-sysusers not installed")
@pytest.mark.skipif(os.geteuid() != 0, reason="tmpfiles chown needs root")
def test_sysusers_and_tmpfiles_apply(tmp_path: Path) -> None:
    etc = tmp_path / "etc"
    etc.mkdir()
    (etc / "passwd").write_text("root:x:0:0:root:/root:/bin/sh\n")
    (etc / "group").write_text("root:x:0:\ndialout:x:20:\nvideo:x:44:\n")  # no plugdev, as on Fedora
    for tool, conf in (("systemd-sysusers", "seedloc.sysusers"), ("systemd-tmpfiles", "seedloc.tmpfiles")):
        args = [tool, f"--root={tmp_path}"] + (["--create"] if tool == "systemd-tmpfiles" else [])
        proc = subprocess.run(
            [*args, str(SYSTEMD / conf)], capture_output=True, text=True, timeout=60, check=False
        )
        assert proc.returncode == 0, proc.stderr
    users = {line.split(":")[0]: line.split(":") for line in (etc / "passwd").read_text().splitlines()}
    assert users["seedloc"][5] == "/var/lib/seedloc"
    assert users["seedloc"][6] == "/usr/sbin/nologin"
    groups = {line.split(":")[0]: line.split(":") for line in (etc / "group").read_text().splitlines()}
    for g in ("dialout", "plugdev", "video"):
        assert "seedloc" in groups[g][3].split(","), g
    uid, gid = int(users["seedloc"][2]), int(groups["seedloc"][2])
    for d in (tmp_path / "var/lib/seedloc", etc / "seedloc"):
        st = d.stat()
        assert st.st_mode & 0o7777 == 0o750, d
    assert (tmp_path / "var/lib/seedloc").stat().st_uid == uid
    assert (etc / "seedloc").stat().st_gid == gid


# --- udev rules and example config --------------------------------------------------------------------

_TOKEN = re.compile(r'\s*([A-Z_]+)(\{[^}]*\})?\s*(==|!=|\+=|-=|:=|=)\s*"([^"]*)"\s*(?:,|$)')
_MATCH_ONLY = {"ACTION", "SUBSYSTEM", "SUBSYSTEMS", "KERNEL", "KERNELS", "DRIVER", "DRIVERS", "ATTRS"}


def _rules(path: Path) -> list[list[tuple[str, str, str]]]:
    rules = []
    for raw in path.read_text().splitlines():
        if not raw.strip() or raw.lstrip().startswith("#"):
            continue
        tokens, pos = [], 0
        while pos < len(raw):
            m = _TOKEN.match(raw, pos)
            assert m, f"cannot parse udev rule at {raw[pos:]!r}"
            key, attr, op, value = m.groups()
            if key in _MATCH_ONLY:
                assert op in ("==", "!="), f"{key}{attr or ''}{op}: a match key needs == (udev ignores it)"
            tokens.append((key + (attr or ""), op, value))
            pos = m.end()
        rules.append(tokens)
    return rules


def test_ndi_udev_rules_match_the_ndi_usb_ids() -> None:
    # The IDs the Linux ftdi_sio driver lists for NDI (reference §5.4), and nothing else.
    ndi_ids = {("0403", f"da7{i}") for i in range(5)} | {("23f2", f"000{i}") for i in range(3, 10)}
    others = {("0403", "6001"), ("0403", "da75"), ("23f2", "0002"), ("1209", "0001")}
    tty_rules = []
    for rule in _rules(SYSTEMD / "60-seedloc-ndi.rules"):
        d = {k: (op, v) for k, op, v in rule}
        vid, pid = d["ATTRS{idVendor}"][1], d["ATTRS{idProduct}"][1]
        if d.get("SUBSYSTEM") == ("==", "tty"):
            tty_rules.append((vid, pid))
            assert d["GROUP"] == ("=", "dialout")
            assert d["MODE"] == ("=", "0660")

    def matched(v: str, p: str) -> bool:
        return any(fnmatch.fnmatchcase(v, rv) and fnmatch.fnmatchcase(p, rp) for rv, rp in tty_rules)

    assert all(matched(v, p) for v, p in ndi_ids)
    assert not any(matched(v, p) for v, p in others)


def test_udev_rule_lint_rejects_an_assignment_used_as_match(tmp_path: Path) -> None:
    bad = tmp_path / "bad.rules"
    bad.write_text('SUBSYSTEM=="tty", ATTRS{idVendor}="0403", GROUP="dialout"\n')
    with pytest.raises(AssertionError, match="match key"):
        _rules(bad)
    _rules(SYSTEMD / "60-seedloc-probe.rules")  # the probe helper's rules pass the same lint


def test_example_config_has_exactly_the_loader_keys() -> None:
    cfg = tomllib.loads((SYSTEMD / "seedloc.toml").read_text())
    assert cfg == {
        "node": {},  # name is commented out: the default is the host name
        "zenoh": {"mode": "peer", "listen": ["tcp/127.0.0.1:7447"], "connect": [], "config_file": ""},
        "devices": {
            "tracker": "ndi+socket://10.0.0.7:8765?tools=probe=/etc/seedloc/probe.rom",
            "probe": "probe+usb://1209:0001",
            "camera": "",
        },
        "estimator": {
            "tracker_noise": "optical",
            "sigma_d_mm": 0.5,
            "tip_file": "/var/lib/seedloc/tip.json",
            "time_offset_s": 0.0,
            "mode": "localize",
            "stop_r95_mm": 1.0,
            "range_offset_sd_mm": 0.0,
        },
        "latency": {"tracker_s": 0.0, "probe_s": 0.0, "camera_s": 0.0},
        "recording": {"enabled": True, "dir": "", "rotate_s": 3600},
        "openigtlink": {"listen": ""},
        "foxglove": {"listen": ""},
        "ui": {"listen": "127.0.0.1:8080", "token_file": "", "loopback_operator": True},
        "video": {"fps": 10, "width": 640, "jpeg_quality": 70},
    }


def test_example_config_and_its_commented_alternatives_load_with_the_daemon_loader() -> None:
    from seedloc.service.config import load_config, parse_config

    text = (SYSTEMD / "seedloc.toml").read_text()
    cfg = load_config(SYSTEMD / "seedloc.toml")
    assert cfg.devices.probe == "probe+usb://1209:0001"
    assert cfg.zenoh.listen == ("tcp/127.0.0.1:7447",)
    base = tomllib.loads(text)
    section, tried = "", 0
    for line in text.splitlines():
        if line.startswith("["):
            section = line.strip("[]")
        m = re.match(r"# ([a-z_]+ = .+)$", line)
        if not m:
            continue
        variant = {k: dict(v) for k, v in base.items()}
        variant[section].update(tomllib.loads(m.group(1)))
        if "camera" in m.group(1) and section == "devices":  # the camera replaces the tracker
            variant["devices"]["tracker"] = ""
            variant["estimator"]["tracker_noise"] = "camera"
        parse_config(variant, f"seedloc.toml, uncommented {m.group(1)!r}")
        tried += 1
    assert tried >= 5


# --- seedloc-ui.service -------------------------------------------------------------------------------

UI_UNIT = SYSTEMD / "seedloc-ui.service"


@needs_analyze
def test_ui_unit_verifies_clean_and_is_tightly_sandboxed(tmp_path: Path) -> None:
    exe = shutil.which("seedloc", path=str(Path(sys.executable).parent))
    assert exe
    text = UI_UNIT.read_text()
    assert "ExecStart=/opt/seedloc/venv/bin/seedloc ui --config /etc/seedloc/seedloc.toml" in text
    copy = tmp_path / "seedloc-ui.service"
    copy.write_text(text.replace("ExecStart=/opt/seedloc/venv/bin/seedloc", f"ExecStart={exe}"))
    proc = _analyze("verify", "--recursive-errors=no", "--man=no", str(copy))
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.strip() == ""
    sec = _analyze("security", "--offline=yes", str(UI_UNIT))
    if sec.returncode != 0 and "offline" in sec.stderr:
        pytest.skip(f"this systemd-analyze has no --offline: {sec.stderr.strip()}")
    found = re.search(r"Overall exposure level for seedloc-ui\.service: (\d+\.\d+)", sec.stdout)
    assert found, sec.stdout[-2000:]
    assert float(found.group(1)) <= 2.0  # no devices at all: tighter than the daemon's 2.5


def test_ui_unit_policy() -> None:
    e = _unit_entries(UI_UNIT)
    one = {k: v[0] for k, v in e.items() if len(v) == 1}
    assert one[("Service", "Type")] == "notify" and one[("Service", "NotifyAccess")] == "main"
    assert one[("Service", "Restart")] == "on-failure"
    assert "78" in one[("Service", "RestartPreventExitStatus")].split()
    assert one[("Service", "PrivateDevices")] == "yes" and ("Service", "DeviceAllow") not in e
    assert one[("Service", "User")] == "seedloc"
    assert ("Unit", "Requires") not in e  # the page outlives a daemon restart and says so
    assert "seedloc.service" in one[("Unit", "After")].split()


def test_ui_notifies_ready_and_exits_78_on_a_bad_token_file(manager: FakeManager, tmp_path: Path) -> None:
    from tests.hil.support import free_port

    cfg = write_daemon_config(
        tmp_path / "seedloc.toml", node="uiunit", ui={"listen": f"127.0.0.1:{free_port()}"}
    )
    env = {**os.environ, **manager.env, "WATCHDOG_USEC": "1000000"}
    manager.sock.settimeout(30.0)
    cmd = [*PY, "ui", "--config", str(cfg)]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        text, pid = manager.recv()
        assert text.startswith("READY=1\nSTATUS=serving http://127.0.0.1:") and pid == proc.pid
        assert [manager.recv() for _ in range(2)] == [("WATCHDOG=1", proc.pid)] * 2
        _stop_cleanly(manager, proc)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=10)
    bad = subprocess.run(
        [*cmd, "--token-file", str(tmp_path / "missing.token")],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert bad.returncode == 78
    assert "missing.token: cannot read" in bad.stderr
