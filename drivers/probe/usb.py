"""Seed-probe driver: one `ProbeDevice` over a byte link, the link chosen by the URL.

    probe+usb://VID:PID?serial=…&interface=0&ep=0x81&read_size=256    pyusb (libusb-1.0)
    probe+serial:///dev/ttyACM0?baud=115200                          a probe presenting as CDC-ACM
    probe+emu://[VID:PID]?scene=S1&seed=0&epoch_ns=…&fault=…         the emulated USB probe

Options shared by all: `codec=` (protocol.CODECS, default sp16), `stale_s=` (no valid frame for this long
is a DeviceTimeout, default 1.0), `max_corrupt=` (this many damaged frames in a row is a ProtocolError,
default 10: a wrong codec or a broken link, not noise), `dump=PATH` (append every byte read to PATH, to
capture a real probe's stream whatever the codec). `probe+emu://` also takes the emulator's options
(emulator.EMU_OPTIONS) and builds an `EmulatedUsbBackend`, which the *same* `UsbLink` hands to
`usb.core.find(backend=…)`: the backend is the seam, the reading code has no emulator branch.

Errors are translated here, once: unplug (ENODEV, EIO) is DeviceDisconnected, and the next `open()` finds
the device again by VID:PID (and serial), never by bus address, which changes on replug; EACCES is a
DevicePermissionError naming the udev rule and the group; EPIPE (endpoint stall) is cleared in place and
counted; a transfer timeout is "nothing yet" until `stale_s` passes. Corrupt frames are dropped and
counted (`stats.corrupt`), never turned into distances.

`DistanceSample.counter` is the probe's sequence number extended past its 16-bit wrap; `host_ns` is the
frame's arrival on `time.monotonic_ns()`: the read's time, except that a frame that waited in the device
FIFO is dated by the device clock (timing.ArrivalStamper), so queued frames keep their real spacing.
"""

from __future__ import annotations

import collections
import errno
import logging
import time
from typing import Any, BinaryIO, Protocol
from urllib.parse import unquote, urlsplit

import serial
import usb.core
import usb.util

from seedloc.drivers.base import (
    Device,
    DeviceConfigError,
    DeviceDisconnected,
    DeviceError,
    DevicePermissionError,
    DeviceTimeout,
    ProtocolError,
    Sample,
    UrlOptions,
)
from seedloc.drivers.probe.protocol import (
    DEFAULT_PID,
    DEFAULT_VID,
    STATUS_OVERRUN,
    Frame,
    FrameCodec,
    FrameReader,
    SeqUnwrapper,
    codec_by_name,
)
from seedloc.drivers.probe.timing import ArrivalStamper
from seedloc.estimator.samples import DistanceSample

log = logging.getLogger(__name__)
# Raw traffic, below DEBUG: enable seedloc.drivers.probe.wire at level WIRE to see every transfer.
wire_log = logging.getLogger(f"{__name__.rsplit('.', 1)[0]}.wire")
WIRE = 5

UDEV_RULE_FILE = "60-seedloc-probe.rules"
UDEV_RULE_PATH = f"/etc/udev/rules.d/{UDEV_RULE_FILE}"
USB_GROUP = "plugdev"
SERIAL_GROUP = "dialout"

_COMMON_OPTIONS = {"codec", "stale_s", "max_corrupt", "dump"}
_USB_OPTIONS = {"serial", "interface", "ep", "read_size"}
_SERIAL_OPTIONS = {"baud"}


def permission_message(what: str, group: str) -> str:
    """How to fix an EACCES on the probe: the udev rule file and the group."""
    return (
        f"{what}: permission denied. Install the udev rule from the seedloc source tree: "
        f"sudo cp systemd/{UDEV_RULE_FILE} {UDEV_RULE_PATH} (set the probe's VID:PID in it), add the daemon's user to group '{group}' "
        f"(systemd: SupplementaryGroups={group}), then run "
        "'sudo udevadm control --reload-rules && sudo udevadm trigger' and re-plug the probe"
    )


class Link(Protocol):
    """A byte source the probe's frames arrive on."""

    description: str
    counters: dict[str, int]

    def open(self) -> None: ...

    def read_chunk(self, timeout_s: float) -> bytes:
        """Bytes that arrived within timeout_s; b"" if none. Raises DeviceError on a fault."""
        ...

    def close(self) -> None: ...


# ----- USB -----------------------------------------------------------------------------------------------
class UsbLink:
    """A vendor-class USB interface read through pyusb, on any pyusb backend (libusb1 or emulated)."""

    def __init__(
        self,
        vid: int,
        pid: int,
        *,
        serial_number: str | None = None,
        interface: int = 0,
        endpoint: int | None = None,
        read_size: int = 256,
        backend: Any = None,
    ) -> None:
        self.vid, self.pid = vid, pid
        self.serial_number = serial_number
        self.interface = interface
        self.endpoint = endpoint
        self.read_size = read_size
        self.backend = backend  # None: libusb1, resolved once at the first open (pyusb issue #79)
        self.description = f"USB {vid:04x}:{pid:04x}" + (f" serial {serial_number}" if serial_number else "")
        self.counters = {"stalls": 0, "read_timeouts": 0, "reenumerations": 0, "opens": 0}
        self.bus_address: tuple[int | None, int | None] | None = None
        self._dev: Any = None
        self._ep_address = 0
        self._stall_run = 0

    def open(self) -> None:
        backend = self._resolve_backend()
        dev = None
        try:
            dev = self._find(backend)
            self._configure(dev)
            intf = self._interface(dev)
            try:
                if dev.is_kernel_driver_active(self.interface):
                    dev.detach_kernel_driver(self.interface)
            except NotImplementedError:
                pass  # backends without kernel drivers (and non-Linux libusb)
            usb.util.claim_interface(dev, self.interface)
            self._ep_address = self._pick_endpoint(intf)
        except usb.core.USBError as exc:
            where = None
            if dev is not None:
                where = (dev.bus, dev.address)
                usb.util.dispose_resources(dev)
            raise self._translate(exc, "opening", where) from exc
        except DeviceError:
            if dev is not None:
                usb.util.dispose_resources(dev)
            raise
        where = (dev.bus, dev.address)
        if self.bus_address is not None and where != self.bus_address:
            self.counters["reenumerations"] += 1
            log.info("%s re-found at bus %s address %s (was %s)", self.description, *where, self.bus_address)
        self.bus_address = where
        self.counters["opens"] += 1
        self._dev = dev

    def _resolve_backend(self) -> Any:
        if self.backend is None:
            import usb.backend.libusb1

            self.backend = usb.backend.libusb1.get_backend()
            if self.backend is None:
                raise DeviceConfigError(
                    f"{self.description}: no libusb-1.0 found for pyusb; install it (Debian: apt install "
                    "libusb-1.0-0)"
                )
        return self.backend

    def _find(self, backend: Any) -> Any:
        found = list(usb.core.find(find_all=True, backend=backend, idVendor=self.vid, idProduct=self.pid))
        chosen = None
        for dev in found:
            if chosen is None and self._serial_matches(dev):
                chosen = dev
            else:
                usb.util.dispose_resources(dev)  # reading a serial opened it
        if chosen is None:
            seen = f" ({len(found)} with other serial numbers)" if found else ""
            raise DeviceDisconnected(
                f"{self.description}: not found{seen}; is it plugged in? (lsusb -d {self.vid:04x}:{self.pid:04x})"
            )
        if len(found) > 1 and self.serial_number is None:
            log.warning("%s: %d devices match; using the first; add ?serial=", self.description, len(found))
        return chosen

    def _serial_matches(self, dev: Any) -> bool:
        if self.serial_number is None:
            return True
        # usb.util.get_langids, not dev.serial_number: the property swallows the USBError (EACCES!) and
        # reports "no langid" instead.
        langids = usb.util.get_langids(dev)
        if not langids or not dev.iSerialNumber:
            return False
        return bool(usb.util.get_string(dev, dev.iSerialNumber, langids[0]) == self.serial_number)

    def _configure(self, dev: Any) -> None:
        # Linux configures a device at enumeration; SET_CONFIGURATION again would reset it lightly, so
        # only configure a device that reports none.
        try:
            dev.get_active_configuration()
        except usb.core.USBError as exc:
            if exc.errno not in (None, errno.ENOENT):
                raise
            dev.set_configuration()

    def _interface(self, dev: Any) -> Any:
        intf = usb.util.find_descriptor(dev.get_active_configuration(), bInterfaceNumber=self.interface)
        if intf is None:
            raise DeviceConfigError(f"{self.description}: no interface {self.interface}")
        return intf

    def _pick_endpoint(self, intf: Any) -> int:
        ins = [
            ep
            for ep in intf
            if usb.util.endpoint_direction(ep.bEndpointAddress) == usb.util.ENDPOINT_IN
            and usb.util.endpoint_type(ep.bmAttributes)
            in (usb.util.ENDPOINT_TYPE_BULK, usb.util.ENDPOINT_TYPE_INTR)
        ]
        if self.endpoint is None:
            if not ins:
                raise DeviceConfigError(
                    f"{self.description}: interface {self.interface} has no bulk/interrupt IN"
                )
            ep = ins[0]
        else:
            match = [e for e in ins if e.bEndpointAddress == self.endpoint]
            if not match:
                have = ", ".join(f"{e.bEndpointAddress:#04x}" for e in ins) or "none"
                raise DeviceConfigError(
                    f"{self.description}: no IN endpoint {self.endpoint:#04x}; have {have}"
                )
            ep = match[0]
        if self.read_size % ep.wMaxPacketSize:
            # libusb reports EOVERFLOW when a packet does not fit the buffer.
            raise DeviceConfigError(
                f"{self.description}: read_size={self.read_size} is not a multiple of the endpoint's "
                f"wMaxPacketSize {ep.wMaxPacketSize}"
            )
        return int(ep.bEndpointAddress)

    def read_chunk(self, timeout_s: float) -> bytes:
        dev = self._dev
        if dev is None:
            raise DeviceDisconnected(f"{self.description}: not open")
        try:
            data = dev.read(self._ep_address, self.read_size, timeout=max(1, round(timeout_s * 1000)))
        except usb.core.USBTimeoutError:
            self.counters["read_timeouts"] += 1
            return b""
        except usb.core.USBError as exc:
            if exc.errno != errno.EPIPE:
                raise self._translate(exc, "reading") from exc
            self._clear_stall(timeout_s)
            return b""
        self._stall_run = 0
        return bytes(data)

    def _clear_stall(self, timeout_s: float) -> None:
        self.counters["stalls"] += 1
        self._stall_run += 1
        if self._stall_run == 1:
            log.warning("%s: endpoint %#04x stalled; clearing the halt", self.description, self._ep_address)
        else:
            # A wedged endpoint: do not hammer it; the owner's stale_s timeout ends this.
            log.debug("%s: stalled again (%d in a row)", self.description, self._stall_run)
            time.sleep(min(timeout_s, 0.01))
        try:
            self._dev.clear_halt(self._ep_address)
        except usb.core.USBError as exc:
            raise self._translate(exc, "clearing a stall") from exc

    def close(self) -> None:
        dev, self._dev = self._dev, None
        if dev is not None:
            # Drop every reference: a stale handle can keep the interface claimed after a replug.
            usb.util.dispose_resources(dev)

    def _translate(
        self, exc: usb.core.USBError, doing: str, where: tuple[int | None, int | None] | None = None
    ) -> DeviceError:
        what = self.description
        where = where or self.bus_address
        if where is not None:
            what += f" (bus {where[0]} address {where[1]})"
        err = exc.errno
        if err in (errno.ENODEV, errno.EIO, errno.ENOENT):
            return DeviceDisconnected(f"{what}: gone while {doing} ({exc}); re-open finds it again")
        if err == errno.EACCES:
            node = ""
            if where is not None and None not in where:
                node = f" (device node /dev/bus/usb/{where[0]:03d}/{where[1]:03d})"
            return DevicePermissionError(permission_message(what + node, USB_GROUP))
        if err == errno.EBUSY:
            return DeviceError(
                f"{what}: interface {self.interface} is busy while {doing}: another process (a second "
                "seedloc?) or a kernel driver holds it"
            )
        if err == errno.EOVERFLOW:
            return ProtocolError(f"{what}: transfer larger than read_size={self.read_size} while {doing}")
        if err == errno.ETIMEDOUT:
            return DeviceTimeout(f"{what}: timed out while {doing}")
        return DeviceError(f"{what}: USB error while {doing}: {exc}")


# ----- serial (CDC-ACM) -----------------------------------------------------------------------------------
class SerialLink:
    """A probe that presents as a serial port (CDC-ACM, /dev/ttyACM*), read with pyserial."""

    def __init__(self, port: str, baud: int = 115200) -> None:
        self.port = port
        self.baud = baud
        self.description = f"serial {port}"
        self.counters = {"read_timeouts": 0, "opens": 0}
        self._serial: serial.Serial | None = None

    def open(self) -> None:
        try:
            # timeout=0 until a read: read_chunk gives each read what is left of its deadline.
            self._serial = serial.serial_for_url(self.port, baudrate=self.baud, timeout=0, exclusive=True)
        except serial.SerialException as exc:
            raise serial_error(exc, self.description) from exc
        self.counters["opens"] += 1

    def read_chunk(self, timeout_s: float) -> bytes:
        port = self._serial
        if port is None:
            raise DeviceDisconnected(f"{self.description}: not open")
        deadline = time.monotonic() + timeout_s
        try:
            while True:
                # One wait for the first byte, up to the deadline: not a poll every few ms, since on this
                # kind of box each wake-up costs more than the frame's own work (docs/benchmarks.md).
                port.timeout = max(deadline - time.monotonic(), 0.0)
                data = bytes(port.read(max(1, port.in_waiting)))
                if data:
                    waiting = port.in_waiting
                    return data + bytes(port.read(waiting)) if waiting else data
                if time.monotonic() >= deadline:
                    self.counters["read_timeouts"] += 1
                    return b""
        except (serial.SerialException, OSError) as exc:
            raise DeviceDisconnected(f"{self.description}: gone while reading ({exc})") from exc

    def close(self) -> None:
        port, self._serial = self._serial, None
        if port is not None:
            try:
                port.close()
            except OSError as exc:  # closing a vanished tty may fail; the port is unusable either way
                log.debug("%s: close failed: %s", self.description, exc)


def serial_error(exc: serial.SerialException, what: str) -> DeviceError:
    """Translate pyserial's open error (it carries the OS errno) for a probe port."""
    err = getattr(exc, "errno", None)
    if err == errno.EACCES:
        return DevicePermissionError(permission_message(what, SERIAL_GROUP))
    if err in (errno.ENOENT, errno.ENODEV, errno.ENXIO, errno.EIO):
        return DeviceDisconnected(f"{what}: not present ({exc}); is the probe plugged in?")
    if err in (errno.EBUSY, errno.EAGAIN):
        return DeviceError(f"{what}: in use by another process ({exc})")
    return DeviceDisconnected(f"{what}: cannot open ({exc})")


# ----- the device -----------------------------------------------------------------------------------------
class ProbeDevice(Device):
    """The seed probe: frames from a `Link`, decoded by a codec, as DistanceSamples."""

    kind = "distance"

    def __init__(
        self,
        url: str,
        link: Link,
        codec: FrameCodec,
        *,
        stale_s: float = 1.0,
        max_corrupt: int = 10,
        dump_path: str | None = None,
    ) -> None:
        super().__init__(url)
        self.link = link
        self.codec = codec
        self.stale_s = stale_s
        self.max_corrupt = max_corrupt
        # Every byte read, appended to a file: how a real probe's unknown format gets captured.
        self.dump_path = dump_path
        self._dump: BinaryIO | None = None
        self._reader = FrameReader(codec)
        self._unwrap = SeqUnwrapper()
        self._overruns = 0
        self._last_frame_ns = 0
        self._stamper = ArrivalStamper()
        self._wire: collections.deque[tuple[int, bytes]] = collections.deque(maxlen=16)

    def _open(self) -> None:
        try:
            self.link.open()
        finally:
            self._sync_stats()
        if self.dump_path is not None:
            try:
                self._dump = open(self.dump_path, "ab")  # noqa: SIM115 - held open between reads
            except OSError as exc:
                self.link.close()
                raise DeviceConfigError(f"dump={self.dump_path}: {exc}") from exc
        self._reader.reset()
        self._stamper.reset()
        self._last_frame_ns = time.monotonic_ns()
        self._sync_stats()

    def _close(self) -> None:
        dump, self._dump = self._dump, None
        if dump is not None:
            dump.close()
        self.link.close()

    def _read(self, timeout_s: float) -> list[Sample]:
        deadline = time.monotonic_ns() + round(timeout_s * 1e9)
        try:
            while True:
                remaining_s = (deadline - time.monotonic_ns()) * 1e-9
                chunk = self.link.read_chunk(max(remaining_s, 0.001))
                read_ns = time.monotonic_ns()
                if chunk:
                    self._wire.append((read_ns, chunk))
                    if self._dump is not None:
                        self._dump.write(chunk)
                    if wire_log.isEnabledFor(WIRE):
                        wire_log.log(WIRE, "%s in %s", self.link.description, chunk.hex(" "))
                    corrupt_before = self._reader.corrupt
                    frames = self._reader.feed(chunk)
                    self._log_corrupt(corrupt_before)
                    if frames:
                        # Good frames are delivered even if damaged ones followed them; a damaged run
                        # that goes on raises on a later read.
                        return self._samples(frames, read_ns)
                    self._raise_on_corrupt_run()
                now = time.monotonic_ns()
                if now - self._last_frame_ns > self.stale_s * 1e9:
                    raise DeviceTimeout(
                        f"{self.link.description}: no valid frame for {(now - self._last_frame_ns) * 1e-9:.2f} s "
                        f"(expected ~45 Hz)"
                    )
                if now >= deadline:
                    return []
        finally:
            self._sync_stats()

    def _samples(self, frames: list[Frame], read_ns: int) -> list[Sample]:
        self._last_frame_ns = read_ns
        stamps = self._stamper.stamp_batch([f.device_us for f in frames], read_ns)
        out: list[Sample] = []
        for f, host_ns in zip(frames, stamps, strict=True):
            out.append(DistanceSample(host_ns, self._unwrap(f.seq), f.d_mm, f.status))
            if f.status & STATUS_OVERRUN:
                self._overruns += 1
        return out

    def _log_corrupt(self, corrupt_before: int) -> None:
        r = self._reader
        if r.corrupt > corrupt_before and r.last_error is not None:
            log.debug(
                "%s: corrupt frame: %s %s", self.link.description, r.last_error, r.last_error.raw.hex(" ")
            )

    def _raise_on_corrupt_run(self) -> None:
        r = self._reader
        if r.consecutive_corrupt >= self.max_corrupt:
            r.consecutive_corrupt = 0
            # The evidence without running DEBUG in production: the last transfers, once, at ERROR.
            wire_log.error(
                "%s: last %d reads before the protocol error:\n%s",
                self.link.description,
                len(self._wire),
                "\n".join(f"{t_ns} {chunk.hex(' ')}" for t_ns, chunk in self._wire),
            )
            raise ProtocolError(
                f"{self.link.description}: {self.max_corrupt} corrupt frames in a row (last: {r.last_error}); "
                f"is codec={self.codec.name} right for this probe?"
            )

    def _sync_stats(self) -> None:
        self.stats.corrupt = self._reader.corrupt
        extra = self.stats.extra
        extra.update(self.link.counters)
        extra["lost"] = self._unwrap.lost
        extra["seq_restarts"] = self._unwrap.restarts
        extra["overruns"] = self._overruns


# ----- URLs -----------------------------------------------------------------------------------------------
def _parse_ids(netloc: str, url: str) -> tuple[int, int]:
    if not netloc:
        return DEFAULT_VID, DEFAULT_PID
    try:
        vid_s, pid_s = netloc.split(":")
        vid, pid = int(vid_s, 16), int(pid_s, 16)
    except ValueError:
        raise DeviceConfigError(
            f"expected VID:PID in hex (e.g. 1209:0001) in {url!r}, got {netloc!r}"
        ) from None
    if not (0 <= vid <= 0xFFFF and 0 <= pid <= 0xFFFF):
        raise DeviceConfigError(f"VID and PID are 16-bit in {url!r}")
    return vid, pid


def from_url(url: str, *, backend: Any = None) -> ProbeDevice:
    """The probe a URL names (not yet opened). `backend` overrides pyusb's backend for probe+usb://."""
    parts = urlsplit(url)
    scheme = parts.scheme
    if scheme == "probe+serial":
        allowed = _COMMON_OPTIONS | _SERIAL_OPTIONS
    elif scheme == "probe+usb":
        allowed = _COMMON_OPTIONS | _USB_OPTIONS
    elif scheme == "probe+emu":
        from seedloc.drivers.probe.emulator import EMU_OPTIONS

        allowed = _COMMON_OPTIONS | _USB_OPTIONS | EMU_OPTIONS
    else:
        raise DeviceConfigError(f"not a probe URL: {url!r}")
    params = UrlOptions(url, allowed)
    codec = codec_by_name(params.text("codec", "sp16"))
    stale_s = params.number("stale_s", 1.0, 0.05, 60.0)
    max_corrupt = params.integer("max_corrupt", 10, 1, 1_000_000)

    link: Link
    if scheme == "probe+serial":
        port = unquote(parts.netloc + parts.path)
        if not port:
            raise DeviceConfigError(f"no port in {url!r}; e.g. probe+serial:///dev/ttyACM0")
        link = SerialLink(port, params.integer("baud", 115200, 50, 12_000_000))
    else:
        vid, pid = _parse_ids(parts.netloc, url)
        if scheme == "probe+emu" and backend is None:
            from seedloc.drivers.probe.emulator import backend_from_params

            backend = backend_from_params(params, codec, vid, pid)  # the device's own, for its life
        link = UsbLink(
            vid,
            pid,
            serial_number=params.raw.get("serial"),
            interface=params.integer("interface", 0, 0, 255),
            endpoint=params.integer("ep", 0, 0x81, 0x8F) if "ep" in params else None,
            read_size=params.integer("read_size", 256, 8, 65536),
            backend=backend,
        )
    return ProbeDevice(
        url, link, codec, stale_s=stale_s, max_corrupt=max_corrupt, dump_path=params.text("dump") or None
    )
