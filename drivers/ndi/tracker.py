"""NDI Polaris driver: the Combined API over a pyserial URL (serial port or TCP socket).

URLs (design §5.0):

    ndi:///dev/ttyUSB0?baud=115200        Spectra/Vicra on a serial port (or the emulator's pty)
    ndi+socket://10.0.0.7:8765            Vega on TCP (pyserial `socket://`)

Options (docs/ndi.md has the table): `tools` (comma list of `name` or `name=path.rom`; a bare name uses
the built-in stand-in definition the emulator knows, see roms.py; default `probe`), `frame` (`tracker`
or a tool name, e.g. `reference`: the other tools' poses are then marker -> that tool), `baud` (serial,
default 115200), `timeout` (s per tracking reply, 0.5), `setup_timeout` (s per setup command, 6),
`reset_wait` (s to wait for the reply to a serial break, 7 as ndicapi), `bx2` (`auto`/`0`/`1`), `rate`
(20/30/60 Hz asks the device for that rate; by default the device's own rate is read and used).

Connect: serial — break, wait for `RESET` (else send the `RESET` command, first at 9600, then at the
configured rate for a device left fast by an earlier session), INIT, COMM to `baud` with the host port
switched after the OKAY; TCP — INIT, no COMM. Then VER, APIREV, the tracking rate (GET), free stale
handles, load each tool (PHRQ + PVWR chunks), PINIT, PENA, TSTART. Tracking polls BX (BX2 when APIREV
offers it) just after each expected frame. The device frame number (uint32, wraps) is the sample counter
and the clock: host_ns = frame number × period + an offset fitted from below on the poll send times, so
transport jitter does not reach the timestamps. A frame is reported at most once per tool; a missing or
out-of-volume tool yields a sample with that status and a NaN pose. Faults surface as DeviceTimeout /
DeviceDisconnected / ProtocolError / DeviceReplyError; the caller closes and re-opens (reconnection is
its policy).
"""

from __future__ import annotations

import collections
import contextlib
import logging
import math
import socket
import termios
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal
from urllib.parse import unquote, urlsplit

import serial

from seedloc.drivers.base import (
    Device,
    DeviceConfigError,
    DeviceDisconnected,
    DeviceError,
    DevicePermissionError,
    DeviceReplyError,
    DeviceTimeout,
    ProtocolError,
    Sample,
    UrlOptions,
    no_pose,
)
from seedloc.drivers.clock import CounterUnwrapper, MinOffsetClock, SlidingMin
from seedloc.drivers.ndi import protocol as p
from seedloc.drivers.ndi.roms import ROM_MAGIC, make_rom
from seedloc.estimator.geometry import relative_pose
from seedloc.estimator.samples import PoseSample, PoseStatus

log = logging.getLogger(__name__)
wire_log = logging.getLogger(__name__ + ".wire")

_OPTIONS = {"tools", "frame", "baud", "timeout", "setup_timeout", "reset_wait", "bx2", "rate"}
_RATE_PARAMS = ("Param.Tracking.Track Frequency", "Param.Tracking.Illuminator Rate")
_RATE_ENUM = {"0": 20.0, "1": 30.0, "2": 60.0}
_POLL_S = 0.02  # pyserial read granularity; deadlines are kept by this module
# What a dead port raises through pyserial (termios.error is not an OSError).
_LINK_ERRORS = (serial.SerialException, OSError, termios.error)
_PROBE_EVERY = 8  # frames between polls that probe for an earlier frame boundary


@dataclass(frozen=True)
class ToolSpec:
    """A tool to load: its name (PoseSample.tool) and its definition bytes (.rom)."""

    name: str
    rom: bytes


@dataclass(frozen=True)
class TrackerOptions:
    link_url: str  # what pyserial opens
    serial: bool
    tools: tuple[ToolSpec, ...]
    frame: str = "tracker"
    baud: int = 115200
    timeout_s: float = 0.5
    setup_timeout_s: float = 6.0
    reset_wait_s: float = 7.0
    bx2: Literal["auto", "0", "1"] = "auto"
    rate_hz: float | None = None


def parse_url(url: str) -> TrackerOptions:
    """Validate a device URL into options; raises DeviceConfigError naming the bad part."""
    parts = urlsplit(url)
    q = UrlOptions(url, _OPTIONS)
    if parts.scheme == "ndi":
        if parts.netloc or not parts.path:
            raise DeviceConfigError(f"{url!r}: expected ndi:///dev/ttyUSB0 (a device path)")
        link, is_serial = unquote(parts.path), True
    elif parts.scheme == "ndi+socket":
        if not parts.hostname or parts.port is None:
            raise DeviceConfigError(
                f"{url!r}: expected ndi+socket://HOST:PORT, e.g. ndi+socket://10.0.0.7:8765"
            )
        link, is_serial = f"socket://{parts.hostname}:{parts.port}", False
    else:
        raise DeviceConfigError(f"{url!r}: not an ndi:// or ndi+socket:// URL")
    tools = _parse_tools(url, q.text("tools", "probe"))
    frame = q.text("frame", "tracker")
    if frame != "tracker" and frame not in {t.name for t in tools}:
        raise DeviceConfigError(f"{url!r}: frame={frame!r} names no tool in tools=")
    baud = q.integer("baud", 115200)
    if baud not in p.BAUD_COMM:
        raise q.bad("baud", f"a Polaris rate: one of {sorted(p.BAUD_COMM)}")
    rate = q.choice("rate", "", ("20", "30", "60"))
    return TrackerOptions(
        link_url=link,
        serial=is_serial,
        tools=tools,
        frame=frame,
        baud=baud,
        timeout_s=q.number("timeout", 0.5, 0.01, 60),
        setup_timeout_s=q.number("setup_timeout", 6.0, 0.05, 60),
        reset_wait_s=q.number("reset_wait", 7.0, 0.0, 30),
        bx2=q.choice("bx2", "auto", ("auto", "0", "1")),  # type: ignore[arg-type]
        rate_hz=float(rate) if rate else None,
    )


def _parse_tools(url: str, text: str) -> tuple[ToolSpec, ...]:
    specs = []
    for item in filter(None, (s.strip() for s in text.split(","))):
        name, sep, path = item.partition("=")
        if not name.isidentifier():
            raise DeviceConfigError(f"{url!r}: tool name {name!r} must be a plain word")
        if sep:
            try:
                rom = Path(path).read_bytes()
            except OSError as exc:
                raise DeviceConfigError(f"{url!r}: cannot read tool definition {path!r}: {exc}") from exc
            if rom[:4] != ROM_MAGIC or not 64 <= len(rom) <= 0x800:
                raise DeviceConfigError(f"{url!r}: {path!r} is not an NDI tool definition (.rom)")
        else:
            rom = make_rom(name)
        specs.append(ToolSpec(name, rom))
    names = [s.name for s in specs]
    if not specs or len(set(names)) != len(names):
        raise DeviceConfigError(f"{url!r}: tools= needs one or more distinct names")
    return tuple(specs)


class _FrameClock:
    """host_ns of frame f = min over recent frames of (poll send time − f·period): a one-sided fit
    (drivers/clock.py).

    A poll that returns a new frame f was sent no earlier than (about) the instant frame f became
    available, so send − f·period bounds the clock offset from above; the minimum over a sliding
    window is the best estimate and lets it follow slow drift between the device and host clocks.
    Polling slightly before the predicted frame (see NdiTracker._read) keeps pushing the bound down
    until it meets the real frame boundary, so the stamps are as regular as the device's frames.

    The bound holds only for a reply the device made at once. One answered late (a loaded box) carries
    the frame of when it answered, newer than the send time allows, and as the window's minimum it
    stamped every frame early by that delay for a whole window (110 ms for 480 frames, in a full-suite
    run). So a reply whose round trip exceeds the window's promptest by more than a quarter period is
    stamped from the fit but not observed (`late_replies`).
    """

    def __init__(self, period_ns: float, window: int = 256) -> None:
        self.period_ns = period_ns
        self._fit = MinOffsetClock(window - 1)  # keyed by update count: the last `window` updates
        self._round_trip = SlidingMin(window - 1)
        self._n = 0
        self.late_replies = 0

    def update(self, frame_rel: int, sent_ns: int, round_trip_ns: int = 0) -> int:
        self._round_trip.push(self._n, round_trip_ns)
        if self._n == 0 or round_trip_ns <= self._round_trip.value + self.period_ns / 4:
            self._fit.observe(self._n, frame_rel * self.period_ns, sent_ns)
        else:
            self.late_replies += 1
        self._n += 1
        return round(self._fit.host(frame_rel * self.period_ns))


class NdiTracker(Device):
    """A Polaris tracking the configured passive tools; read() returns PoseSamples (one per tool per
    new frame). Not thread-safe: one reader thread owns it."""

    kind = "pose"

    def __init__(self, url: str) -> None:
        super().__init__(url)
        self.options = parse_url(url)
        self._ser: serial.SerialBase | None = None
        self._buf = bytearray()
        # The last exchanges, dumped at ERROR when tracking fails: the evidence without DEBUG logs.
        self._wire: collections.deque[tuple[int, str, bytes]] = collections.deque(maxlen=32)
        self._handles: dict[int, str] = {}  # handle -> tool name
        self._frames: dict[str, CounterUnwrapper] = {}  # per tool: frame numbers since the origin
        self._clock: _FrameClock | None = None
        self._frame_origin: int | None = None
        self._use_bx2 = False
        self._period_s = 1 / 60
        self._next_poll_ns = 0
        self._last_arrival_ns = 0
        self._last_send_ns = 0
        self._lead_ns = 0
        self._frames_seen = -1
        self.version: p.Version | None = None
        self.apirev: p.ApiRevision | None = None
        self.rate_hz = 60.0

    # ----- link --------------------------------------------------------------------------------------
    def _open(self) -> None:
        o = self.options
        try:
            self._ser = serial.serial_for_url(o.link_url, baudrate=9600, timeout=_POLL_S, write_timeout=2.0)
        except serial.SerialException as exc:
            self._ser = None
            msg = str(exc)
            if "Permission denied" in msg or "Errno 13" in msg:
                raise DevicePermissionError(
                    f"{self.url}: {msg} (add the user to the dialout group or install the udev rule)"
                ) from exc
            raise DeviceDisconnected(f"{self.url}: cannot open {o.link_url}: {msg}") from exc
        try:
            self._connect()
        except DeviceError:  # already ours (DeviceTimeout and DeviceDisconnected are OSErrors too)
            self._release()
            raise
        except _LINK_ERRORS as exc:
            self._release()
            raise DeviceDisconnected(f"{self.url}: link failed while connecting: {exc}") from exc
        except BaseException:
            self._release()
            raise

    def _release(self) -> None:
        ser, self._ser = self._ser, None
        if ser is None:
            return
        sock = getattr(ser, "_socket", None)
        if isinstance(sock, socket.socket):
            # pyserial's socket:// close() skips close() when shutdown() fails (a peer that already
            # hung up), leaking the socket, and then sleeps 0.3 s; close the socket here instead.
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
            sock.close()
            ser._socket = None
            ser.is_open = False
            return
        try:
            ser.close()
        except (OSError, serial.SerialException) as exc:
            log.debug("%s: close: %s", self.url, exc)

    def _close(self) -> None:
        if self._ser is None:
            return
        try:
            self.command("TSTOP", timeout_s=min(1.0, self.options.setup_timeout_s))
            if self.options.serial and self._ser.baudrate != 9600:
                # Leave the device at 9600 so the next open (ours or another client's) finds it.
                self.command("COMM", p.comm_params(9600), timeout_s=1.0)
        except DeviceError as exc:
            log.info("%s: clean stop failed (%s); closing anyway", self.url, exc)
        finally:
            self._release()

    def _write(self, data: bytes) -> None:
        assert self._ser is not None
        self._wire.append((time.monotonic_ns(), ">", data))
        wire_log.debug("> %r", data)
        try:
            self._ser.write(data)
        except serial.SerialTimeoutException as exc:
            raise DeviceTimeout(f"{self.url}: write timed out") from exc
        except _LINK_ERRORS as exc:
            raise DeviceDisconnected(f"{self.url}: write failed: {exc}") from exc

    def _read_reply(self, timeout_s: float, binary_ok: bool) -> tuple[bytes, int]:
        """One whole reply frame and the monotonic time its last byte arrived."""
        assert self._ser is not None
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                size = p.reply_size(bytes(self._buf), binary_ok)
            except ProtocolError:
                self._wire.append((time.monotonic_ns(), "<?", bytes(self._buf)))
                self._buf.clear()
                self.stats.corrupt += 1
                raise
            if size is not None:
                raw = bytes(self._buf[:size])
                del self._buf[:size]
                self._wire.append((time.monotonic_ns(), "<", raw))
                wire_log.debug("< %r", raw)
                return raw, time.monotonic_ns()
            if time.monotonic() >= deadline:
                if self._buf:
                    self._wire.append((time.monotonic_ns(), "<?", bytes(self._buf)))
                self._buf.clear()
                raise DeviceTimeout(f"{self.url}: no complete reply within {timeout_s:g} s")
            # Ask for what is surely still missing: every reply is at least 6 bytes, and a binary
            # header gives the whole length. (pyserial's socket in_waiting says only 0 or 1.)
            buf = self._buf
            if len(buf) < p.BINARY_HEADER_LEN:
                want = p.BINARY_HEADER_LEN - len(buf)
            elif binary_ok and buf[:2] == p.BINARY_START:
                want = p.BINARY_HEADER_LEN + int.from_bytes(buf[2:4], "little") + 2 - len(buf)
            else:
                want = 1
            try:
                chunk = self._ser.read(max(want, self._ser.in_waiting))
            except _LINK_ERRORS as exc:
                raise DeviceDisconnected(f"{self.url}: link lost ({exc})") from exc
            self._buf += chunk

    def command(self, word: str, params: str = "", *, timeout_s: float | None = None) -> str:
        """Send a text command and return its payload; an ERRORxx reply raises DeviceReplyError."""
        raw = self._exchange(word, params, timeout_s, binary_ok=False)
        return p.check_error(word, self._unframe(raw))

    def _exchange(self, word: str, params: str, timeout_s: float | None, binary_ok: bool) -> bytes:
        self._buf.clear()
        if self.options.serial:
            # Like ndicapi: drop anything stale (a late reply from before a fault) before a command.
            assert self._ser is not None
            try:
                self._ser.reset_input_buffer()
            except _LINK_ERRORS as exc:
                raise DeviceDisconnected(f"{self.url}: {exc}") from exc
        self._last_send_ns = time.monotonic_ns()
        self._write(p.encode_command(word, params))
        raw, self._last_arrival_ns = self._read_reply(
            self.options.setup_timeout_s if timeout_s is None else timeout_s, binary_ok
        )
        return raw

    def _unframe(self, raw: bytes) -> str:
        try:
            return p.unframe_text(raw)
        except ProtocolError:
            self.stats.corrupt += 1
            raise

    def _okay(self, word: str, params: str = "", timeout_s: float | None = None) -> None:
        p.expect_okay(word, self.command(word, params, timeout_s=timeout_s))

    # ----- connect -----------------------------------------------------------------------------------
    def _connect(self) -> None:
        o = self.options
        if o.serial:
            self._reset_serial()
        try:
            self._okay("INIT")
        except DeviceTimeout as exc:
            what = "a break, RESET or INIT (power, cable, port, baud?)" if o.serial else "INIT"
            raise DeviceTimeout(f"{self.url}: the tracker does not answer {what}") from exc
        if o.serial and o.baud != 9600:
            self._switch_baud(o.baud)
        self.version = p.parse_ver(self.command("VER", "0"))
        try:
            self.apirev = p.parse_apirev(self.command("APIREV"))
        except DeviceReplyError:
            self.apirev = None
        self._use_bx2 = o.bx2 == "1" or (
            o.bx2 == "auto" and self.apirev is not None and self.apirev.supports_bx2
        )
        self.rate_hz = self._tracking_rate()
        self._period_s = 1.0 / self.rate_hz
        log.info(
            "%s: %s (freeze tag %r, API %s), %g Hz, %s",
            self.url,
            self.version.firmware,
            self.version.freeze_tag,
            self.apirev,
            self.rate_hz,
            "BX2" if self._use_bx2 else "BX",
        )
        for h, _status in p.parse_phsr(self.command("PHSR", f"{p.PHSR_TO_FREE:02X}")):
            self._okay("PHF", f"{h:02X}")
        self._handles = {}
        for tool in o.tools:
            h = p.parse_phrq(self.command("PHRQ", p.PHRQ_PASSIVE))
            rom = tool.rom + bytes(-len(tool.rom) % 64)
            for addr in range(0, len(rom), 64):
                self._okay("PVWR", f"{h:02X}{addr:04X}{rom[addr : addr + 64].hex().upper()}")
            self._handles[h] = tool.name
        for h, _status in p.parse_phsr(self.command("PHSR", f"{p.PHSR_NOT_INIT:02X}")):
            self._okay("PINIT", f"{h:02X}")
        for h, _status in p.parse_phsr(self.command("PHSR", f"{p.PHSR_NOT_ENABLED:02X}")):
            self._okay("PENA", f"{h:02X}D")
        enabled = {h for h, _ in p.parse_phsr(self.command("PHSR", f"{p.PHSR_ENABLED:02X}"))}
        if not set(self._handles) <= enabled:
            missing = [self._handles[h] for h in set(self._handles) - enabled]
            raise DeviceReplyError(f"{self.url}: tools not enabled after PENA: {', '.join(missing)}")
        self._okay("TSTART")
        self._frames = {}
        self._clock = _FrameClock(self._period_s * 1e9)
        self._frame_origin = None
        self._next_poll_ns = 0
        self._lead_ns = int(self._period_s * 1e9) // 16
        self._frames_seen = -1

    def _reset_serial(self) -> None:
        """Break, then the RESET reply; without one (pty, adapters without break), the RESET command.

        The command goes first at 9600, then at the configured rate (a device left fast by a session
        that died). A reset device talks at 9600, so the host listens there for the reply; if none
        comes, INIT (next) tells whether the device is there at all.
        """
        assert self._ser is not None
        o = self.options
        self._ser.reset_input_buffer()
        try:
            self._ser.send_break(0.25)
        except _LINK_ERRORS as exc:
            log.debug("%s: break not sent: %s", self.url, exc)
        if o.reset_wait_s > 0 and self._await_reset(o.reset_wait_s):
            return
        for baud in dict.fromkeys((9600, p.HOST_ALIAS.get(o.baud, o.baud))):
            self._ser.baudrate = baud
            self._ser.reset_input_buffer()
            self._write(p.encode_command("RESET", "0"))
            if baud != 9600:
                self._ser.flush()
                time.sleep(0.05)  # let the command leave at the old rate before listening at 9600
                self._ser.baudrate = 9600
            if self._await_reset(min(o.setup_timeout_s, 2.0)):
                return
            log.info("%s: no RESET reply to the RESET command sent at %d baud", self.url, baud)

    def _await_reset(self, wait_s: float) -> bool:
        """Read replies until RESET (stale ones from a previous session are skipped) or wait_s passes."""
        deadline = time.monotonic() + wait_s
        while (left := deadline - time.monotonic()) > 0:
            try:
                raw, _ = self._read_reply(left, binary_ok=True)
                if raw[:2] != p.BINARY_START and p.unframe_text(raw) == "RESET":
                    return True
            except DeviceTimeout:
                return False
            except ProtocolError:
                continue
        return False

    def _switch_baud(self, baud: int) -> None:
        assert self._ser is not None
        self._okay("COMM", p.comm_params(baud))
        # The device answers at the old rate, then switches; give the OKAY time to leave the wire.
        time.sleep(0.1)
        self._ser.baudrate = p.HOST_ALIAS.get(baud, baud)
        self._buf.clear()
        self._ser.reset_input_buffer()

    def _tracking_rate(self) -> float:
        wanted = self.options.rate_hz
        for name in _RATE_PARAMS:
            try:
                if wanted is not None:
                    enum = {v: k for k, v in _RATE_ENUM.items()}[wanted]
                    p.expect_okay("SET", self.command("SET", f"{name}={enum}"))
                value = p.parse_get(self.command("GET", name)).get(name)
            except DeviceReplyError:
                continue
            if value in _RATE_ENUM:
                return _RATE_ENUM[value]
        rate = wanted or 60.0
        log.info("%s: tracking rate not readable; assuming %g Hz", self.url, rate)
        return rate

    # ----- tracking ----------------------------------------------------------------------------------
    def _poll(self, timeout_s: float) -> tuple[p.TrackingReply, int]:
        if self._use_bx2:
            raw = self._exchange("BX2", p.BX2_OPTIONS, timeout_s, binary_ok=True)
            return self._decode(p.parse_bx2, raw), self._last_send_ns
        raw = self._exchange("BX", "0801", timeout_s, binary_ok=True)
        return self._decode(p.parse_bx, raw), self._last_send_ns

    def _decode(self, parse: Callable[[bytes], p.TrackingReply], raw: bytes) -> p.TrackingReply:
        try:
            return parse(raw)
        except ProtocolError:
            self.stats.corrupt += 1
            raise

    def _read(self, timeout_s: float) -> list[Sample]:
        deadline = time.monotonic_ns() + int(timeout_s * 1e9)
        period_ns = int(self._period_s * 1e9)
        repeats = 0
        while True:
            now = time.monotonic_ns()
            wait_ns = self._next_poll_ns - now
            if wait_ns > 0:
                if now + wait_ns > deadline:
                    time.sleep(max(0, deadline - now) * 1e-9)
                    return []
                time.sleep(wait_ns * 1e-9)
            try:
                reply, sent_ns = self._poll(self.options.timeout_s)
            except DeviceError as exc:
                self._dump_wire(exc)
                raise
            samples = self._samples(reply, sent_ns)
            if samples:
                last_ns = max(s.host_ns for s in samples)
                self._frames_seen += 1
                if repeats or self._frames_seen % _PROBE_EVERY:
                    # Just after the predicted frame: one poll per frame once the fit has settled.
                    self._lead_ns = period_ns // 16
                    self._next_poll_ns = last_ns + period_ns + period_ns // 32
                else:
                    # A new frame at the first try: the boundary may be earlier than predicted. Probe
                    # ahead of it, earlier each time (the lead doubles) until a repeat is seen; the
                    # first new frame after a repeat tightens the fit (a fast phase lock).
                    self._lead_ns = min(2 * self._lead_ns, period_ns // 2)
                    self._next_poll_ns = last_ns + period_ns - self._lead_ns
                    self._frames_seen -= 1  # keep probing until a repeat
                return samples
            repeats += 1
            self.stats.extra["repeat_polls"] = self.stats.extra.get("repeat_polls", 0) + 1
            self._next_poll_ns = time.monotonic_ns() + max(period_ns // 16, 500_000)
            if time.monotonic_ns() >= deadline:
                return []

    def _dump_wire(self, exc: DeviceError) -> None:
        t_end = time.monotonic_ns()
        lines = [f"{(t - t_end) * 1e-6:9.3f} ms {d:2} {b[:48].hex(' ')}" for t, d, b in self._wire]
        what = str(exc) if str(exc).startswith(self.url) else f"{self.url}: {exc}"
        log.error("%s; last %d exchanges:\n%s", what, len(lines), "\n".join(lines))

    def _samples(self, reply: p.TrackingReply, sent_ns: int) -> list[Sample]:
        assert self._clock is not None
        by_name: dict[str, p.ToolTransform] = {}
        for tool in reply.tools:
            tool_name = self._handles.get(tool.handle)
            if tool_name is not None:
                by_name[tool_name] = tool
        out: list[PoseSample] = []
        for name in self._handles.values():
            t = by_name.get(name)
            if t is None:
                continue
            frames = self._frames.setdefault(name, CounterUnwrapper(p.UINT32))
            last = frames.last
            step = frames.update(t.frame)
            if step == 0:
                continue  # the same camera frame again: never reported twice
            if step is None and last is not None:
                # The counter went back (device reset or TSTART 80): restart the timing model.
                log.warning("%s: %s frame went back from %d to %d", self.url, name, last, t.frame)
                self._clock = _FrameClock(self._period_s * 1e9)
                self._frame_origin, self._frames = t.frame, {name: frames}
            if step is None:
                if self._frame_origin is None:
                    self._frame_origin = t.frame
                frames.value = (t.frame - self._frame_origin) % p.UINT32
            elif step > 1:
                self.stats.extra["lost_frames"] = self.stats.extra.get("lost_frames", 0) + step - 1
            host_ns = self._clock.update(frames.value, sent_ns, self._last_arrival_ns - sent_ns)
            if self._clock.late_replies:
                self.stats.extra["late_replies"] = self._clock.late_replies
            out.append(_pose_sample(name, t, host_ns))
        result: list[Sample] = [*self._to_frame(out)]
        return result

    def _to_frame(self, samples: list[PoseSample]) -> list[PoseSample]:
        ref_name = self.options.frame
        if ref_name == "tracker":
            return samples
        ref = next((s for s in samples if s.tool == ref_name), None)
        out = []
        for s in samples:
            if s.tool == ref_name:
                out.append(s)
            elif ref is None or not ref.valid:
                out.append(_invalid(s, PoseStatus.MISSING))
            elif s.valid:
                q, t = relative_pose(ref.q_wxyz, ref.p_mm, s.q_wxyz, s.p_mm)
                out.append(
                    PoseSample(
                        s.host_ns, s.counter, q, t, s.status, s.tool, math.hypot(s.quality, ref.quality)
                    )
                )
            else:
                out.append(s)
        return out


def _pose_sample(name: str, t: p.ToolTransform, host_ns: int) -> PoseSample:
    if t.state is p.ToolState.VALID and not t.port_status & p.PortStatus.OUT_OF_VOLUME:
        q = t.q_wxyz
        n = math.sqrt(sum(v * v for v in q))
        if n > 0 and math.isfinite(n):
            qn = (q[0] / n, q[1] / n, q[2] / n, q[3] / n)
            if qn[0] < 0:
                qn = (-qn[0], -qn[1], -qn[2], -qn[3])
            return PoseSample(host_ns, t.frame, qn, t.t_mm, PoseStatus.OK, name, float(t.error_mm))
    status = PoseStatus.OUT_OF_VOLUME if t.port_status & p.PortStatus.OUT_OF_VOLUME else PoseStatus.MISSING
    return no_pose(host_ns, t.frame, status, name)


def _invalid(s: PoseSample, status: PoseStatus) -> PoseSample:
    return no_pose(s.host_ns, s.counter, status, s.tool)


def from_url(url: str) -> Device:
    """The tracker a URL names (not yet opened); raises DeviceConfigError for a bad URL."""
    return NdiTracker(url)
