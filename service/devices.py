"""One reader thread per device: `drivers.base.Reconnecting` opens, reads and re-opens it; this hands the
samples on and reports the outages.

The reader owns its Device, built once from its URL; faults (DeviceError) are counted in its DeviceStats,
reported in health and retried with capped exponential backoff, so a device that comes and goes never takes the daemon down. Two are not retried: a
configuration error (DeviceConfigError: a wrong option, a missing library; a retry fails the same way) and
the end of a source (DeviceEnded: a video file at its end; a re-open would replay it). The reader then
stops for good, says why once in the log, in health (`stopped`) and as a "device-stopped" event, and the
daemon runs on without that device. Each outage is handed
to the same sink as the samples, in order with them, as two DeviceEvents (the fault that began it and the
reconnection that ended it), so the recording says where every stream has a hole and why. A stop event
ends the thread within one read timeout plus the close.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from seedloc.drivers.base import (
    Device,
    DeviceEnded,
    DeviceError,
    DevicePermissionError,
    ReaderListener,
    Reconnecting,
    Sample,
    open_url,
)

log = logging.getLogger(__name__)

READ_TIMEOUT_S = 0.1
LIVE_WINDOW_S = 20.0


@dataclass(frozen=True)
class DeviceEvent:
    """An outage boundary, in the sample stream: "device-fault" (the first error of an outage, and any
    later one whose message differs) or "device-connected" (open; after an outage, the same device with
    its counters going on)."""

    host_ns: int
    kind: str
    detail: dict[str, Any] = field(default_factory=dict)


class DeviceRunner(ReaderListener):
    """The reader thread of one device: `Reconnecting` reads it; this hands samples and outage events to
    the sink, keeps the rate and presence, and logs. The device is built here, once: a bad URL or a
    missing library raises DeviceConfigError from the constructor, before any thread runs."""

    def __init__(
        self,
        name: str,
        url: str,
        sink: Callable[[str, Sample | DeviceEvent], None],
        on_connected: Callable[[str, bool], None] | None = None,
        factory: Callable[[str], Device] = open_url,
    ) -> None:
        self.name, self.url = name, url
        self._sink = sink
        self._on_connected = on_connected or (lambda _n, _c: None)
        self.device = factory(url)
        self._reader = Reconnecting(self.device, read_timeout_s=READ_TIMEOUT_S)
        self._thread = threading.Thread(target=self._run, name=f"seedloc-device-{name}")
        self._lock = threading.Lock()
        self.connected = False
        self._stamps: deque[float] = deque(maxlen=2000)
        self._last_sample = 0.0
        self._outage_since_ns: int | None = None  # monotonic ns of the fault that began the outage
        self._outage_error = ""
        self.stopped = ""  # why the reader stopped for good (a configuration error, the end of a file)

    @property
    def errors(self) -> int:
        return self.device.stats.errors

    @property
    def reconnects(self) -> int:
        return self.device.stats.reconnects

    @property
    def last_error(self) -> str:
        return self._reader.last_error

    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout_s: float = 3.0) -> bool:
        self._reader.stop.set()
        self._thread.join(timeout_s)
        return not self._thread.is_alive()

    @property
    def alive(self) -> bool:
        """The thread runs and its loop turned recently (a wedged read would stop the watchdog)."""
        # An open() may legitimately take a while (an NDI reset waits up to 7 s, PINIT 6 s).
        if self.stopped:  # ended on purpose and reported: not a wedged thread for the watchdog
            return True
        return self._thread.is_alive() and time.monotonic() - self._reader.heartbeat < LIVE_WINDOW_S

    def _run(self) -> None:
        final = self._reader.run(self)
        if final is not None:
            self._stop_for_good(final, opening=self._reader.opening)

    # ----- what the reader reports (ReaderListener) -------------------------------------------------
    def on_sample(self, sample: Sample) -> None:
        now = time.monotonic()
        with self._lock:
            self._stamps.append(now)
            self._last_sample = now
        self._sink(self.name, sample)

    def on_open(self) -> None:
        now = time.monotonic_ns()
        detail: dict[str, Any] = {"device": self.name, "reconnects": self.reconnects}
        if self._outage_since_ns is not None:
            detail["outage_s"] = round((now - self._outage_since_ns) * 1e-9, 3)
        self._outage_since_ns, self._outage_error = None, ""
        self._sink(self.name, DeviceEvent(now, "device-connected", detail))
        self._set_connected(True)
        log.info("%s connected (%s)", self.name, self.url)

    def on_close(self) -> None:
        self._set_connected(False)

    def on_fault(self, exc: DeviceError, opening: bool) -> None:
        now = time.monotonic_ns()
        if self._outage_since_ns is None:
            self._outage_since_ns = now
        new = self.last_error != self._outage_error  # a retry that fails the same way adds nothing
        if new:
            self._outage_error = self.last_error
            self._sink(
                self.name,
                DeviceEvent(
                    now,
                    "device-fault",
                    {
                        "device": self.name,
                        "error": self.last_error,
                        "opening": opening,
                        "errors": self.errors,
                    },
                ),
            )
        hint = " (fix the permissions; retrying)" if isinstance(exc, DevicePermissionError) else ""
        level = logging.ERROR if new or self.errors <= 3 or self.errors % 50 == 0 else logging.DEBUG
        log.log(level, "%s %s: %s%s", self.name, "cannot open" if opening else "fault", exc, hint)

    def _stop_for_good(self, exc: DeviceError, opening: bool) -> None:
        """Report the end of the reader: a configuration error or the end of the source."""
        ended = isinstance(exc, DeviceEnded)
        self.stopped = f"{'ended' if ended else 'configuration error'}: {exc}"
        self._sink(
            self.name,
            DeviceEvent(
                time.monotonic_ns(),
                "device-stopped",
                {
                    "device": self.name,
                    "reason": "ended" if ended else "config",
                    "error": f"{type(exc).__name__}: {exc}",
                    "opening": opening,
                },
            ),
        )
        if ended:
            log.info("%s: %s; not re-opened (loop=1 repeats a file)", self.name, exc)
        else:
            log.error(
                "%s: configuration error, not retried: %s (fix devices.%s and restart)",
                self.name,
                exc,
                self.name,
            )

    def _set_connected(self, c: bool) -> None:
        if c != self.connected:
            self.connected = c
            try:
                self._on_connected(self.name, c)
            except Exception:  # the presence token is best effort; the device keeps running
                log.exception("%s: presence update failed", self.name)

    def health(self, node: str) -> dict[str, object]:
        now = time.monotonic()
        with self._lock:
            recent = sum(1 for t in self._stamps if now - t <= 1.0)
            age = (now - self._last_sample) if self._last_sample else None
        stats = self.device.stats.as_dict()
        return {
            "schema": "seedloc.health/1",
            "node": node,
            "device": self.name,
            "url": self.url,
            "connected": self.connected,
            "rate_hz": float(recent),
            "errors": self.errors,
            "reconnects": self.reconnects,
            "last_error": self.last_error or None,
            "last_sample_age_s": None if age is None else round(age, 3),
            "stopped": self.stopped or None,
            "driver": stats,
        }
