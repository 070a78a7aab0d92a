"""sd_notify without libsystemd: tell systemd we are ready, what we are doing, and that we are alive.

The protocol is one datagram of newline-separated `KEY=value` fields sent to the AF_UNIX socket named by
`$NOTIFY_SOCKET` (a path, or an abstract name written with a leading '@'). With no `$NOTIFY_SOCKET`
(not run by systemd, or a unit without Type=notify) every call is a no-op, so the daemon calls these
unconditionally.

`Watchdog` is the policy on top: ping `WATCHDOG=1` from the daemon's main loop only while every liveness
check passes, so a hung reader thread stops the pings and systemd restarts the daemon. A ping from a
free-running timer would hide exactly the hangs the watchdog exists to catch.
"""

from __future__ import annotations

import logging
import math
import os
import socket
from collections.abc import Callable, Mapping

log = logging.getLogger(__name__)

Checks = Callable[[], dict[str, bool]]


def _socket_address(raw: str) -> str | bytes | None:
    """The address to sendto() for a `$NOTIFY_SOCKET` value, or None if we cannot use it."""
    if raw.startswith("@"):
        # Abstract namespace: the name is the bytes after a leading NUL, not NUL-terminated.
        return b"\0" + raw[1:].encode()
    if raw.startswith("/"):
        return raw
    # vsock:CID:PORT (systemd >= 254, for VMs) and anything else: not for a daemon on a cart.
    return None


class Notifier:
    """Client for the systemd notification socket. Cheap: one short-lived socket per message.

    `environ` defaults to `os.environ`, read once here; tests pass their own mapping.
    """

    def __init__(self, environ: Mapping[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        raw = env.get("NOTIFY_SOCKET", "")
        self._address = _socket_address(raw) if raw else None
        if raw and self._address is None:
            log.warning("NOTIFY_SOCKET=%r is not a path or an abstract name; not notifying systemd", raw)
        self._watchdog_usec = env.get("WATCHDOG_USEC", "")
        self._watchdog_pid = env.get("WATCHDOG_PID", "")
        self._send_failed = False

    @property
    def enabled(self) -> bool:
        """True when there is a notification socket to talk to."""
        return self._address is not None

    def notify(self, *fields: str) -> bool:
        """Send `KEY=value` fields in one datagram. Returns whether it was sent.

        Never blocks: a datagram socket's sender waits while the receiver's queue is full (10 datagrams
        by default, net.unix.max_dgram_qlen), and a busy PID 1 must not stall the daemon's main loop, so
        a full queue drops the message. A failure is logged (once until the next success) and swallowed:
        losing a status line must never take the daemon down; `Watchdog` retries a lost ping next tick.
        """
        if self._address is None or not fields:
            return False
        payload = "\n".join(fields).encode()
        try:
            with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as sock:
                sock.sendto(payload, socket.MSG_DONTWAIT | socket.MSG_NOSIGNAL, self._address)
        except OSError as exc:
            if not self._send_failed:
                log.warning("sd_notify to %r failed: %s", self._address, exc)
            self._send_failed = True
            return False
        self._send_failed = False
        return True

    def ready(self, status: str = "") -> bool:
        """READY=1 (Type=notify: the unit becomes active), with a status line if given."""
        return self.notify("READY=1", *_status_if_any(status))

    def status(self, text: str) -> bool:
        """STATUS=: the free text `systemctl status` shows."""
        return self.notify(_status_field(text))

    def watchdog(self) -> bool:
        """WATCHDOG=1: one keep-alive ping. Prefer `Watchdog.tick`, which checks liveness first."""
        return self.notify("WATCHDOG=1")

    def stopping(self, status: str = "") -> bool:
        """STOPPING=1: we got the stop request and are shutting down cleanly."""
        return self.notify("STOPPING=1", *_status_if_any(status))

    def extend_timeout(self, seconds: float) -> bool:
        """EXTEND_TIMEOUT_USEC=: ask for more time to start or stop (e.g. a slow tracker initialisation)."""
        return self.notify(f"EXTEND_TIMEOUT_USEC={max(0, math.ceil(seconds * 1e6))}")

    def watchdog_interval_s(self) -> float | None:
        """The full WatchdogSec= interval systemd expects pings within, or None if it expects none.

        None when WATCHDOG_USEC is unset or not a positive integer, or when WATCHDOG_PID names another
        process (the variables were inherited by a child, which must not ping on the daemon's behalf).
        Ping at half this interval (`Watchdog` does).
        """
        if self._address is None:
            return None
        try:
            usec = int(self._watchdog_usec)
        except ValueError:
            return None
        if usec <= 0:
            return None
        if self._watchdog_pid:
            try:
                pid = int(self._watchdog_pid)
            except ValueError:
                return None
            if pid != os.getpid():
                return None
        return usec / 1e6


def _status_field(text: str) -> str:
    # A newline would start a new field: "ok\nREADY=1" must not become a READY notification.
    return "STATUS=" + " ".join(text.splitlines())


def _status_if_any(text: str) -> list[str]:
    """The STATUS= field of a state change, or none when it has no status text."""
    return [_status_field(text)] if text else []


class Watchdog:
    """Ping systemd from the main loop, at half the watchdog interval, only while all checks pass.

    `checks()` returns {name: alive} for each thing that must be live (a reader thread that delivered
    recently, the pipeline that ran, the zenoh session still open); it must be cheap, since it runs on
    every due tick until everything passes. While a check fails no ping is sent and `systemctl status`
    says which one, so a restart by the watchdog can be explained from the status line and the journal.

    No thread of its own: the caller calls `tick(time.monotonic())` from its loop, at least a few times
    per ping period. With no watchdog configured (`period_s is None`) `tick` does nothing.
    """

    def __init__(
        self,
        notifier: Notifier,
        checks: Checks,
        *,
        healthy_status: str | Callable[[], str] = "running",
    ) -> None:
        self._notifier = notifier
        self._checks = checks
        self._healthy_status = healthy_status
        interval_s = notifier.watchdog_interval_s()
        self.period_s: float | None = None if interval_s is None else interval_s / 2.0
        self._last_ping_s: float | None = None
        self._failing: tuple[str, ...] = ()
        self._pending_status: str | None = None

    @property
    def enabled(self) -> bool:
        return self.period_s is not None

    @property
    def failing(self) -> tuple[str, ...]:
        """Names of the checks that failed at the last evaluation (empty once they pass)."""
        return self._failing

    def tick(self, now_s: float) -> bool:
        """Evaluate the checks if a ping is due and ping if they all pass. Returns whether it pinged."""
        if self.period_s is None:
            return False
        last = self._last_ping_s
        # A clock that went backwards (a caller mixing clocks) counts as due rather than never due.
        if last is not None and 0.0 <= now_s - last < self.period_s:
            return False
        failing = self._evaluate()
        if failing != self._failing:
            if failing:
                log.warning("watchdog: holding pings, not live: %s", ", ".join(failing))
                self._pending_status = f"watchdog held: {', '.join(failing)} not live"
            else:
                log.info("watchdog: all checks live again (were failing: %s)", ", ".join(self._failing))
                healthy = self._healthy_status
                self._pending_status = healthy() if callable(healthy) else healthy
            self._failing = failing
        # A status that could not be sent (queue full) is retried on the next tick, until it is.
        if self._pending_status is not None and self._notifier.status(self._pending_status):
            self._pending_status = None
        if failing:
            return False
        if not self._notifier.watchdog():
            return False  # not sent (queue full, socket gone): due again on the next tick
        self._last_ping_s = now_s
        return True

    def _evaluate(self) -> tuple[str, ...]:
        try:
            results = self._checks()
        except Exception as exc:
            # A broken check is a bug in the daemon; not pinging lets systemd restart it, with a reason.
            log.exception("watchdog: liveness checks raised")
            return (f"checks ({type(exc).__name__})",)
        if not results:
            # No checks registered would mean "ping unconditionally", the free-running timer we avoid.
            return ("checks (none registered)",)
        return tuple(sorted(name for name, alive in results.items() if not alive))
