"""What every device driver shares: the error tree, counters, the Device base class and URL dispatch.

A driver translates its library's exceptions (serial, usb, cv2) into this small tree at its boundary, so
the service can tell "retry" (DeviceTimeout, DeviceDisconnected, ProtocolError) from "fix the config"
(DeviceConfigError, DevicePermissionError) and from "finished" (DeviceEnded: a file at its end).
A driver reports faults by raising; what to do about them is `Reconnecting`'s policy (below), which the
daemon's readers and `seedloc monitor` both use: built once from its URL, a device is re-opened after a
fault with capped exponential backoff, and its `DeviceStats` are the one set of counters.

URL schemes pick the backend (design §5.0); an emulator is selected exactly like hardware.
"""

from __future__ import annotations

import abc
import contextlib
import importlib
import logging
import math
import threading
import time
from collections.abc import Collection, Iterator
from dataclasses import dataclass, field
from types import TracebackType
from typing import Literal, Self
from urllib.parse import parse_qs, urlsplit

from seedloc.estimator.samples import DistanceSample, Mat3, PoseSample, PoseStatus

Sample = PoseSample | DistanceSample

_NAN4 = (math.nan, math.nan, math.nan, math.nan)
_NAN3 = (math.nan, math.nan, math.nan)


def no_pose(
    host_ns: int,
    counter: int,
    status: PoseStatus,
    tool: str,
    cov_p_mm2: Mat3 | None = None,
    cov_r_rad2: Mat3 | None = None,
) -> PoseSample:
    """A pose that is not there (tool missing, out of volume): NaN rotation and position, in every driver,
    so no consumer can take it for the identity. A driver that gives per-pose covariances gives ones that
    say "no information", so a track of its samples keeps them throughout."""
    return PoseSample(
        host_ns, counter, _NAN4, _NAN3, status, tool, cov_p_mm2=cov_p_mm2, cov_r_rad2=cov_r_rad2
    )


log = logging.getLogger(__name__)


class DeviceError(Exception):
    """Base of every device fault."""


class DeviceConfigError(DeviceError, ValueError):
    """The URL or a device option is wrong; retrying will not help."""


class DevicePermissionError(DeviceError, PermissionError):
    """The OS refused access (udev rule or group missing); the message says how to fix it."""


class DeviceTimeout(DeviceError, TimeoutError):
    """The device did not answer in time."""


class DeviceDisconnected(DeviceError, ConnectionError):
    """The link went away (unplugged, socket closed)."""


class DeviceEnded(DeviceDisconnected):
    """The source has nothing more to give (a video file at its end). Re-opening would start it again, so
    a reader stops reading it instead of reconnecting."""


class ProtocolError(DeviceError):
    """The device sent something that does not parse (bad CRC, corrupt or truncated frame)."""


class DeviceReplyError(DeviceError):
    """The device answered with an error code for a command."""

    def __init__(self, message: str, code: int | None = None) -> None:
        super().__init__(message if code is None else f"{message} [code {code:#04x}]")
        self.code = code


@dataclass
class DeviceStats:
    """Counters a driver keeps; read by `monitor` and published on health/<device>."""

    samples: int = 0
    no_reading: int = 0  # distance: out of range; pose: tool missing / out of volume
    corrupt: int = 0
    errors: int = 0
    reconnects: int = 0
    last_sample_ns: int | None = None
    extra: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict[str, object]:
        out: dict[str, object] = {
            "samples": self.samples,
            "no_reading": self.no_reading,
            "corrupt": self.corrupt,
            "errors": self.errors,
            "reconnects": self.reconnects,
        }
        out.update(self.extra)
        return out


class Device(abc.ABC):
    """One device. Blocking I/O with short timeouts; not thread-safe (one reader thread owns it).

    Lifecycle: `open()` (idempotent), `read(timeout_s)` any number of times, `close()` (idempotent).
    `read` returns the samples that arrived (possibly none) and raises a DeviceError on a fault; after a
    fault the owner closes and re-opens the device.
    """

    kind: Literal["pose", "distance"]

    def __init__(self, url: str) -> None:
        self.url = url
        self.stats = DeviceStats()
        self._lock = threading.Lock()
        self._is_open = False

    @property
    def is_open(self) -> bool:
        return self._is_open

    def open(self) -> None:
        with self._lock:
            if not self._is_open:
                with self._counting_errors():
                    self._open()
                self._is_open = True

    def close(self) -> None:
        with self._lock:
            if self._is_open:
                self._is_open = False
                self._close()

    def read(self, timeout_s: float) -> list[Sample]:
        if not self._is_open:
            raise DeviceDisconnected(f"{self.url}: read on a closed device")
        with self._counting_errors():
            samples = self._read(timeout_s)
        for s in samples:
            self.stats.samples += 1
            self.stats.last_sample_ns = time.monotonic_ns()
            if isinstance(s, DistanceSample):
                if s.d_mm is None:
                    self.stats.no_reading += 1
            elif not s.valid:
                self.stats.no_reading += 1
        return samples

    @contextlib.contextmanager
    def _counting_errors(self) -> Iterator[None]:
        """Count every fault once, here, whichever driver raised it; the end of a source is not a fault."""
        try:
            yield
        except DeviceEnded:
            raise
        except DeviceError:
            self.stats.errors += 1
            raise

    @abc.abstractmethod
    def _open(self) -> None: ...

    @abc.abstractmethod
    def _close(self) -> None: ...

    @abc.abstractmethod
    def _read(self, timeout_s: float) -> list[Sample]: ...

    def __enter__(self) -> Self:
        self.open()
        return self

    def __exit__(
        self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


BACKOFF_START_S = 0.2
# Capped low so a device that is back is read again within about a second (issue 8: recovery <= 2 s);
# one failed open per second costs nothing.
BACKOFF_MAX_S = 1.0


class ReaderListener:
    """What `Reconnecting.run` reports, in order, on the thread that runs it. Every method may be left out."""

    def on_sample(self, sample: Sample) -> None:
        """A sample, as read."""

    def on_open(self) -> None:
        """The device is open (again: `device.stats.reconnects` says how many times)."""

    def on_fault(self, exc: DeviceError, opening: bool) -> None:
        """A fault that will be retried; the device is closed and re-opened after the backoff."""

    def on_close(self) -> None:
        """The device was open and is now closed (after a fault, at its end, or at the stop)."""


class Reconnecting:
    """The one open/read/close policy for a device built once from its URL: open, read with short
    timeouts, and after a fault close, wait (capped exponential backoff) and re-open the same object.

    Two faults end it instead, because a retry cannot help: DeviceConfigError (a wrong option, a library
    missing) and DeviceEnded (a file at its end; a re-open would replay it). Counters live in
    `device.stats` (errors counted by Device, reconnects here). `stop` ends `run` within one read timeout.
    """

    def __init__(
        self,
        device: Device,
        *,
        read_timeout_s: float = 0.1,
        backoff_start_s: float = BACKOFF_START_S,
        backoff_max_s: float = BACKOFF_MAX_S,
    ) -> None:
        self.device = device
        self.read_timeout_s = read_timeout_s
        self.backoff_start_s, self.backoff_max_s = backoff_start_s, backoff_max_s
        self.stop = threading.Event()
        self.heartbeat = time.monotonic()  # the loop turned: a wedged read stops it
        self.last_error = ""
        self.opening = False  # the fault that ended the run, if any, came from open()

    def run(self, listener: ReaderListener, until_ns: int | None = None) -> DeviceError | None:
        """Read until `stop` is set or the monotonic clock passes `until_ns`. Returns the DeviceConfigError
        or DeviceEnded that ended it for good, or None."""
        backoff, opened = self.backoff_start_s, False
        while not self._over(until_ns):
            self.heartbeat = time.monotonic()
            self.opening = True
            try:
                self.device.open()
            except DeviceError as exc:
                if self._fault(exc, listener):
                    return exc
            else:
                if opened:
                    self.device.stats.reconnects += 1
                opened, self.opening = True, False
                listener.on_open()
                try:
                    if self._read(listener, until_ns):
                        backoff = self.backoff_start_s
                except DeviceError as exc:
                    if self._fault(exc, listener):
                        return exc
                finally:
                    self._close()
                    listener.on_close()
            if self._over(until_ns):
                break
            self.stop.wait(self._wait_s(backoff, until_ns))
            backoff = min(backoff * 2, self.backoff_max_s)
        return None

    def _read(self, listener: ReaderListener, until_ns: int | None) -> bool:
        """Read until a fault or the end of the run; True when samples came (the backoff starts over)."""
        any_samples = False
        while not self._over(until_ns):
            self.heartbeat = time.monotonic()
            for s in self.device.read(self.read_timeout_s):
                any_samples = True
                listener.on_sample(s)
        return any_samples

    def _close(self) -> None:
        try:
            self.device.close()
        except DeviceError as exc:  # it is being given up anyway; the next open starts afresh
            log.warning("%s: error while closing: %s", self.device.url, exc)

    def _fault(self, exc: DeviceError, listener: ReaderListener) -> bool:
        """Note a fault of open (`opening`) or read; True when it ends the run (a DeviceConfigError or
        DeviceEnded, which a retry cannot help), else it is reported to the listener and retried."""
        if not isinstance(exc, DeviceEnded):
            self.last_error = f"{type(exc).__name__}: {exc}"
        if isinstance(exc, DeviceConfigError | DeviceEnded):
            return True
        listener.on_fault(exc, self.opening)
        return False

    def _over(self, until_ns: int | None) -> bool:
        return self.stop.is_set() or (until_ns is not None and time.monotonic_ns() >= until_ns)

    @staticmethod
    def _wait_s(backoff_s: float, until_ns: int | None) -> float:
        if until_ns is None:
            return backoff_s
        return max(0.0, min(backoff_s, (until_ns - time.monotonic_ns()) * 1e-9))


# scheme -> (the config role it fills, "module:function"); the function takes the URL and returns an
# unopened Device. The config's accepted schemes are derived from this table, so the two cannot disagree.
_BACKENDS = {
    "ndi": ("tracker", "seedloc.drivers.ndi.tracker:from_url"),
    "ndi+socket": ("tracker", "seedloc.drivers.ndi.tracker:from_url"),
    "igtl": ("tracker", "seedloc.drivers.igtl.source:from_url"),
    "probe+usb": ("probe", "seedloc.drivers.probe.usb:from_url"),
    "probe+serial": ("probe", "seedloc.drivers.probe.usb:from_url"),
    "probe+emu": ("probe", "seedloc.drivers.probe.usb:from_url"),
    "camera+v4l2": ("camera", "seedloc.drivers.camera.source:from_url"),
    "camera+file": ("camera", "seedloc.drivers.camera.source:from_url"),
    "camera+synthetic": ("camera", "seedloc.drivers.camera.source:from_url"),
}


def schemes(role: str) -> set[str]:
    """The URL schemes of the backends that can fill a config role ("tracker", "probe" or "camera")."""
    return {scheme for scheme, (r, _) in _BACKENDS.items() if r == role}


def open_url(url: str) -> Device:
    """The device a URL names (not yet opened). Raises DeviceConfigError for an unknown scheme."""
    scheme = urlsplit(url).scheme
    target = _BACKENDS.get(scheme)
    if target is None:
        raise DeviceConfigError(
            f"unknown device URL scheme {scheme!r} in {url!r}; known: {', '.join(sorted(_BACKENDS))}"
        )
    module, func = target[1].split(":")
    try:
        factory = getattr(importlib.import_module(module), func)
    except (ImportError, AttributeError) as exc:
        raise DeviceConfigError(f"backend for {scheme!r} is not available: {exc}") from exc
    device: Device = factory(url)
    return device


class UrlOptions:
    """The query of a device URL, read with types: every parser reads its options through this, so an
    unknown or repeated option, a value that is not a number or outside its range all fail the same way,
    with a DeviceConfigError naming the option, the value and the URL."""

    def __init__(self, url: str, allowed: set[str]) -> None:
        self.url = url
        q = parse_qs(urlsplit(url).query, keep_blank_values=True)
        unknown = set(q) - allowed
        if unknown:
            raise DeviceConfigError(
                f"unknown option(s) {', '.join(sorted(unknown))} in {url!r}; allowed: {', '.join(sorted(allowed)) or 'none'}"
            )
        for k, v in q.items():
            if len(v) != 1:
                raise DeviceConfigError(f"option {k!r} given {len(v)} times in {url!r}")
        self.raw = {k: v[0] for k, v in q.items()}

    def __contains__(self, name: str) -> bool:
        return name in self.raw

    def bad(self, name: str, need: str) -> DeviceConfigError:
        return DeviceConfigError(f"bad option in {self.url!r}: {name}={self.raw.get(name)!r} ({need})")

    def text(self, name: str, default: str = "") -> str:
        return self.raw.get(name, default)

    def choice(self, name: str, default: str, choices: Collection[str]) -> str:
        """One of `choices`; `default` when absent."""
        value = self.raw.get(name)
        if value is None:
            return default
        if value not in choices:
            raise self.bad(name, f"one of {', '.join(choices)}")
        return value

    def number(self, name: str, default: float, lo: float = -math.inf, hi: float = math.inf) -> float:
        """A float (or 0x… integer) in lo..hi; `default` when absent."""
        raw = self.raw.get(name)
        if raw is None:
            return default
        try:
            value = float(int(raw, 0)) if raw.lower().startswith("0x") else float(raw)
        except ValueError:
            value = math.nan
        if not lo <= value <= hi:  # NaN fails too
            raise self.bad(name, f"a number in {lo:g}..{hi:g}" if math.isfinite(lo + hi) else "a number")
        return value

    def integer(self, name: str, default: int, lo: int | None = None, hi: int | None = None) -> int:
        """An integer (decimal or 0x…) in lo..hi; `default` when absent."""
        raw = self.raw.get(name)
        if raw is None:
            return default
        try:
            value = int(raw, 0)
        except ValueError:
            raise self.bad(name, "an integer") from None
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            raise self.bad(name, f"an integer in {lo}..{hi}")
        return value
