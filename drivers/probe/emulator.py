"""Emulated seed probe: an in-process pyusb backend, and a CDC-ACM writer for a pty.

`EmulatedUsbBackend` is a real `usb.backend.IBackend`: the driver hands it to `usb.core.find(backend=…)`
and then runs exactly the pyusb calls it makes on hardware (find, configuration, claim, bulk or interrupt
reads, clear_halt, string descriptors). No libusb or kernel support is needed. `SerialProbeEmulator`
writes the same frames to the master side of a pty for `probe+serial://`.

Both stream distances from `drivers/scene.py`: sample K (k = K mod the scene's sample count, in loop
K // count) is delivered at its scene time plus the scene's `DistanceModel.latency_s`, on the host's
monotonic clock through `SceneClock`; readings beyond the model's range carry no distance.

Device behaviour assumed (the real probe's is not public): the probe streams while its interface is
claimed, keeps a FIFO of `fifo_frames` readings for a slow host (older ones are dropped and the next frame
carries STATUS_OVERRUN), sends whole frames, at most one 64-byte packet per transfer, and re-enumerates
at a new bus address after a replug, with its sequence number still following the scene.

Faults, from the URL (`fault=KIND@START[+DURATION]`, comma-separated, seconds of scene time: from
`epoch_ns`, else from the emulator's start) or by method on the backend (see `EmulatedUsbBackend`). A
`probe+emu://` device builds its backend once and keeps it across re-opens, so the host's re-open after a
fault meets the same schedule, with the faults already over behind it.

    unplug@2+0.5    gone for 0.5 s (ENODEV on every handle), then back at the next address
    timeout@2+1.5   no readings for 1.5 s (the sequence number jumps over them)
    stall@2         the IN endpoints halt (EPIPE) until the host clears the halt
    stall@2+1       a wedged endpoint: it halts again after every clear for 1 s
    corrupt@2       the first frame due at or after 2 s is damaged; with +D every frame for D s
    truncate@2      the same, but the frame loses its second half (the reader must find the next one)
    eacces[@T+D]    opening the device fails with EACCES (no udev rule), for D s or for ever
    busy[@T+D]      claiming the interface fails with EBUSY (another process holds it)

Not modelled: USB bus timing, short-packet semantics beyond "one packet per transfer", device commands.
"""

from __future__ import annotations

import collections
import errno
import logging
import math
import os
import threading
import time
import tty
from array import array
from collections.abc import Callable, Iterable, Sequence
from types import SimpleNamespace
from typing import Any

import numpy as np
import usb.backend
import usb.core

from seedloc.drivers import faults
from seedloc.drivers.base import DeviceConfigError, UrlOptions
from seedloc.drivers.faults import Fault
from seedloc.drivers.probe.protocol import (
    DEFAULT_PID,
    DEFAULT_VID,
    DEVICE_US_MOD,
    SEQ_MOD,
    STATUS_OVERRUN,
    Frame,
    FrameCodec,
    SP16Codec,
)
from seedloc.drivers.scene import Scene, SceneClock, scene_from_query

log = logging.getLogger(__name__)

EP_BULK_IN = 0x81
EP_INTR_IN = 0x82
PACKET_BYTES = 64
MAX_ADDRESS = 127

Clock = Callable[[], int]


# ----- faults ---------------------------------------------------------------------------------------
FAULT_KINDS = ("unplug", "timeout", "stall", "corrupt", "truncate", "eacces", "busy")


def parse_faults(spec: str) -> list[Fault]:
    """Faults from a URL's `fault=` value (drivers/faults.py); DeviceConfigError names the bad item."""
    return faults.parse_faults(spec, FAULT_KINDS)


# ----- the device's firmware: which bytes, when ---------------------------------------------------------
class ProbeFirmware:
    """The probe's side of the stream, a pure function of the clock values passed in.

    Produces reading K when its due time has passed, keeps unsent ones in a bounded FIFO, skips readings
    inside pause windows and damages those inside corrupt windows.
    """

    def __init__(
        self,
        scene: Scene,
        scene_clock: SceneClock,
        codec: FrameCodec,
        boot_ns: int,
        fifo_frames: int = 32,
    ) -> None:
        self.scene = scene
        self.codec = codec
        self.boot_ns = boot_ns
        self.fifo_frames = fifo_frames
        self.streaming = False
        self.pauses: list[tuple[int, int]] = []  # [start_ns, end_ns) of due times with no reading
        self.corrupt_windows: list[tuple[int, int]] = []
        self._corrupt_next = 0
        self.truncate_windows: list[tuple[int, int]] = []
        self._truncate_next = 0
        self._epoch_ns = scene_clock.epoch_ns
        self._loop_ns = round(scene_clock.duration_s * 1e9)
        self._n = scene.n_distances()
        self._rate = scene.distance.rate_hz
        self._latency_ns = round(scene.distance.latency_s * 1e9)
        self._queue: collections.deque[int] = collections.deque()
        self._head: tuple[int, bytes] | None = None  # the encoded head of the queue
        self._overrun = False
        self._produced = self.first_due_at_or_after(boot_ns)  # next K to produce
        self.dropped = 0

    @property
    def period_ns(self) -> int:
        return round(1e9 / self._rate)

    def due_ns(self, big_k: int) -> int:
        """Host monotonic instant at which reading K is delivered."""
        loop, k = divmod(big_k, self._n)
        t_s = (k + 0.37) / self._rate  # Scene.distance_time, kept scalar for speed
        return self._epoch_ns + loop * self._loop_ns + round(t_s * 1e9) + self._latency_ns

    def first_due_at_or_after(self, now_ns: int) -> int:
        loop, rem_ns = divmod(now_ns - self._epoch_ns - self._latency_ns, self._loop_ns)
        big_k = loop * self._n + max(0, math.ceil(rem_ns * 1e-9 * self._rate - 0.37))
        while self.due_ns(big_k - 1) >= now_ns:
            big_k -= 1
        while self.due_ns(big_k) < now_ns:
            big_k += 1
        return big_k

    def start(self, now_ns: int) -> None:
        """Start streaming from the next reading (interface claimed)."""
        if not self.streaming:
            self.streaming = True
            self._produced = self.first_due_at_or_after(now_ns)
            self._queue.clear()
            self._overrun = False

    def stop(self) -> None:
        self.streaming = False
        self._queue.clear()

    def pause(self, start_ns: int, end_ns: int) -> None:
        self.pauses.append((start_ns, end_ns))

    def corrupt_window(self, start_ns: int, end_ns: int) -> None:
        self.corrupt_windows.append((start_ns, end_ns))

    def corrupt_next(self, n: int) -> None:
        self._corrupt_next += n

    def truncate_window(self, start_ns: int, end_ns: int) -> None:
        self.truncate_windows.append((start_ns, end_ns))

    def truncate_next(self, n: int) -> None:
        self._truncate_next += n

    def next_due_ns(self) -> int:
        return self.due_ns(self._produced)

    def pending(self, now_ns: int) -> int:
        self._produce(now_ns)
        return len(self._queue)

    def take(self, now_ns: int, max_bytes: int) -> bytes:
        """The bytes of the queued readings that fit in max_bytes (whole frames; at least one if any).

        Raises OverflowError when a frame is due but larger than max_bytes.
        """
        self._produce(now_ns)
        out = bytearray()
        while self._queue:
            big_k = self._queue[0]
            # Encode each reading once: a frame that did not fit waits, with its flags and damage, for
            # the next transfer.
            if self._head is None or self._head[0] != big_k:
                self._head = (big_k, self._frame(big_k))
            frame = self._head[1]
            if len(out) + len(frame) > max_bytes:
                if not out:
                    raise OverflowError(f"frame of {len(frame)} bytes does not fit {max_bytes}")
                break
            self._queue.popleft()
            self._head = None
            out += frame
        return bytes(out)

    def _produce(self, now_ns: int) -> None:
        while self.due_ns(self._produced) <= now_ns:
            big_k = self._produced
            self._produced += 1
            if not self.streaming or _inside(self.due_ns(big_k), self.pauses):
                continue
            self._queue.append(big_k)
            if len(self._queue) > self.fifo_frames:
                self._queue.popleft()
                self._overrun = True
                self.dropped += 1

    def _frame(self, big_k: int) -> bytes:
        k = big_k % self._n
        _, d = self.scene.distances(np.array([k]))
        d_mm = None if np.isnan(d[0]) else float(d[0])
        due = self.due_ns(big_k)
        status = 0
        if self._overrun:
            status |= STATUS_OVERRUN
            self._overrun = False
        frame = Frame(
            seq=big_k % SEQ_MOD,
            device_us=((due - self._latency_ns - self.boot_ns) // 1000) % DEVICE_US_MOD,
            d_mm=d_mm,
            status=status,
        )
        raw = bytearray(self.codec.encode(frame))
        if self._corrupt_next > 0 or _inside(due, self.corrupt_windows):
            self._corrupt_next = max(0, self._corrupt_next - 1)
            raw[(big_k * 7) % len(raw)] ^= 0xFF
        if self._truncate_next > 0 or _inside(due, self.truncate_windows):
            self._truncate_next = max(0, self._truncate_next - 1)
            del raw[len(raw) // 2 :]
        return bytes(raw)


def _inside(t_ns: int, windows: Iterable[tuple[int, int]]) -> bool:
    return any(a <= t_ns < b for a, b in windows)


# ----- the USB device -----------------------------------------------------------------------------------
def _desc(**fields: Any) -> SimpleNamespace:
    return SimpleNamespace(**fields)


class VirtualProbe:
    """One emulated USB probe: descriptors, bus address, endpoint state and firmware."""

    def __init__(
        self,
        firmware: ProbeFirmware,
        *,
        vid: int = DEFAULT_VID,
        pid: int = DEFAULT_PID,
        serial: str = "EMU0001",
        bus: int = 1,
        address: int = 5,
        configured: bool = True,
    ) -> None:
        self.firmware = firmware
        self.vid, self.pid, self.serial = vid, pid, serial
        self.bus, self.address = bus, address
        self.present = True
        self.generation = 0  # bumped on unplug: every older handle and descriptor is dead
        # Linux sets configuration 1 at enumeration; False models a device left unconfigured.
        self.configured_at_plug = configured
        self.configuration = 1 if configured else 0
        self.claimed: set[int] = set()
        self.halted: set[int] = set()
        self.deny_access = False
        self.busy = False
        self.stalling = False  # re-halts after every clear_halt (a wedged endpoint)
        self.strings = {1: "seedloc emulator", 2: "Seed probe (emulated)", 3: serial}

    def device_descriptor(self) -> SimpleNamespace:
        return _desc(
            bLength=18,
            bDescriptorType=1,
            bcdUSB=0x0200,
            bDeviceClass=0,
            bDeviceSubClass=0,
            bDeviceProtocol=0,
            bMaxPacketSize0=64,
            idVendor=self.vid,
            idProduct=self.pid,
            bcdDevice=0x0100,
            iManufacturer=1,
            iProduct=2,
            iSerialNumber=3,
            bNumConfigurations=1,
            bus=self.bus,
            address=self.address,
            port_number=1,
            port_numbers=(1,),
            speed=3,  # usb.util.SPEED_HIGH
            generation=self.generation,
            probe=self,
        )


_CONFIG = _desc(
    bLength=9,
    bDescriptorType=2,
    wTotalLength=9 + 9 + 7 + 7,
    bNumInterfaces=1,
    bConfigurationValue=1,
    iConfiguration=0,
    bmAttributes=0x80,
    bMaxPower=50,
    extra_descriptors=[],
)
_INTERFACE = _desc(
    bLength=9,
    bDescriptorType=4,
    bInterfaceNumber=0,
    bAlternateSetting=0,
    bNumEndpoints=2,
    bInterfaceClass=0xFF,  # vendor-specific: the assumed default (docs/probe-protocol.md)
    bInterfaceSubClass=0,
    bInterfaceProtocol=0,
    iInterface=0,
    extra_descriptors=[],
)


def _in_endpoint(address: int, attributes: int, interval: int) -> SimpleNamespace:
    """An IN endpoint's descriptor, PACKET_BYTES a packet; attributes 0x02 bulk, 0x03 interrupt."""
    return _desc(
        bLength=7,
        bDescriptorType=5,
        bEndpointAddress=address,
        bmAttributes=attributes,
        wMaxPacketSize=PACKET_BYTES,
        bInterval=interval,
        bRefresh=0,
        bSynchAddress=0,
        extra_descriptors=[],
    )


_ENDPOINTS = (_in_endpoint(EP_BULK_IN, 0x02, 0), _in_endpoint(EP_INTR_IN, 0x03, 4))


class _Handle:
    def __init__(self, probe: VirtualProbe) -> None:
        self.probe = probe
        self.generation = probe.generation
        self.claimed: set[int] = set()


def _usb_error(strerror: str, code: int, err: int) -> usb.core.USBError:
    # The same shape libusb1's backend raises (usb/backend/libusb1.py), so error handling is tested for real.
    if err == errno.ETIMEDOUT:
        return usb.core.USBTimeoutError(strerror, code, err)
    return usb.core.USBError(strerror, code, err)


class EmulatedUsbBackend(usb.backend.IBackend):
    """A pyusb backend serving `VirtualProbe`s; pass it to `usb.core.find(backend=…)`.

    Test API (thread-safe; wakes a blocked read): `unplug()`, `replug(address=None)`, `pause(seconds)`,
    `stall()`, `corrupt(n)`, and the attributes `probe.deny_access` / `probe.busy`. Methods act on the
    first probe unless given another.
    """

    def __init__(
        self,
        probes: Sequence[VirtualProbe],
        faults: Sequence[Fault] = (),
        clock: Clock = time.monotonic_ns,
        start_ns: int | None = None,
    ) -> None:
        super().__init__()
        if not probes:
            raise ValueError("an emulated backend needs at least one probe")
        self.probes = list(probes)
        self._clock = clock
        self.start_ns = clock() if start_ns is None else start_ns
        self._cond = threading.Condition()
        self._events: list[tuple[int, str, Fault]] = []  # (due_ns, "start" | "end", fault)
        self.transfers = 0
        for f in faults:
            self._schedule(f)

    @property
    def probe(self) -> VirtualProbe:
        return self.probes[0]

    # ----- fault injection -------------------------------------------------------------------------
    def unplug(self, probe: VirtualProbe | None = None) -> None:
        with self._cond:
            self._unplug(probe or self.probe)
            self._cond.notify_all()

    def replug(self, address: int | None = None, probe: VirtualProbe | None = None) -> None:
        with self._cond:
            self._replug(probe or self.probe, address)
            self._cond.notify_all()

    def pause(self, seconds: float, probe: VirtualProbe | None = None) -> None:
        with self._cond:
            now = self._clock()
            (probe or self.probe).firmware.pause(now, now + round(seconds * 1e9))
            self._cond.notify_all()

    def stall(self, probe: VirtualProbe | None = None) -> None:
        with self._cond:
            (probe or self.probe).halted.update(ep.bEndpointAddress for ep in _ENDPOINTS)
            self._cond.notify_all()

    def corrupt(self, n: int = 1, probe: VirtualProbe | None = None) -> None:
        with self._cond:
            (probe or self.probe).firmware.corrupt_next(n)

    def _schedule(self, f: Fault) -> None:
        start = self.start_ns + round(f.at_s * 1e9)
        fw = self.probe.firmware
        dur = f.duration_s
        if f.kind == "timeout":
            fw.pause(start, start + round((2.0 if dur is None else dur) * 1e9))
        elif f.kind in ("corrupt", "truncate"):
            window = fw.corrupt_window if f.kind == "corrupt" else fw.truncate_window
            window(start, start + (fw.period_ns if dur is None else round(dur * 1e9)))
        else:
            self._events.append((start, "start", f))
            if f.kind == "unplug" or dur is not None:
                end = start + round((0.5 if dur is None else dur) * 1e9)
                self._events.append((end, "end", f))
            self._events.sort(key=lambda e: e[0])

    def _advance(self, now: int) -> None:
        """Apply the scheduled faults that are due (called under the lock by every backend entry)."""
        while self._events and self._events[0][0] <= now:
            _, what, f = self._events.pop(0)
            p = self.probe
            log.debug("emulated fault %s %s", f.kind, what)
            if f.kind == "unplug":
                self._unplug(p) if what == "start" else self._replug(p, None)
            elif f.kind == "stall":
                p.halted.update(ep.bEndpointAddress for ep in _ENDPOINTS)
                p.stalling = what == "start" and f.duration_s is not None
            elif f.kind == "eacces":
                p.deny_access = what == "start"
            elif f.kind == "busy":
                p.busy = what == "start"

    def _next_event_ns(self) -> int | None:
        return self._events[0][0] if self._events else None

    def _unplug(self, p: VirtualProbe) -> None:
        if p.present:
            p.present = False
            p.generation += 1
            p.claimed.clear()
            p.halted.clear()
            p.firmware.stop()

    def _replug(self, p: VirtualProbe, address: int | None) -> None:
        if not p.present:
            p.address = address if address is not None else p.address % MAX_ADDRESS + 1
            p.present = True
            p.configuration = 1 if p.configured_at_plug else 0

    def _alive(self, handle: _Handle) -> VirtualProbe:
        self._advance(self._clock())
        p = handle.probe
        if not p.present or handle.generation != p.generation:
            raise _usb_error("No such device (it may have been disconnected)", -4, errno.ENODEV)
        return p

    # ----- IBackend ----------------------------------------------------------------------------------
    def enumerate_devices(self) -> list[SimpleNamespace]:
        with self._cond:
            self._advance(self._clock())
            return [p.device_descriptor() for p in self.probes if p.present]

    def get_device_descriptor(self, dev: SimpleNamespace) -> SimpleNamespace:
        return dev

    def get_parent(self, dev: SimpleNamespace) -> None:
        return None

    def get_configuration_descriptor(self, dev: SimpleNamespace, config: int) -> SimpleNamespace:
        if config != 0:
            raise IndexError(config)
        return _CONFIG

    def get_interface_descriptor(
        self, dev: SimpleNamespace, intf: int, alt: int, config: int
    ) -> SimpleNamespace:
        if (intf, alt, config) != (0, 0, 0):
            raise IndexError((intf, alt, config))
        return _INTERFACE

    def get_endpoint_descriptor(
        self, dev: SimpleNamespace, ep: int, intf: int, alt: int, config: int
    ) -> SimpleNamespace:
        if (intf, alt, config) != (0, 0, 0) or not 0 <= ep < len(_ENDPOINTS):
            raise IndexError((ep, intf, alt, config))
        return _ENDPOINTS[ep]

    def open_device(self, dev: SimpleNamespace) -> _Handle:
        with self._cond:
            self._advance(self._clock())
            p: VirtualProbe = dev.probe
            if not p.present or dev.generation != p.generation:
                raise _usb_error("No such device (it may have been disconnected)", -4, errno.ENODEV)
            if p.deny_access:
                raise _usb_error("Access denied (insufficient permissions)", -3, errno.EACCES)
            return _Handle(p)

    def close_device(self, dev_handle: _Handle) -> None:
        with self._cond:
            for intf in list(dev_handle.claimed):
                self._release(dev_handle, intf)

    def set_configuration(self, dev_handle: _Handle, config_value: int) -> None:
        with self._cond:
            p = self._alive(dev_handle)
            if config_value not in (0, 1):
                raise _usb_error("Invalid parameter", -2, errno.EINVAL)
            p.configuration = config_value

    def get_configuration(self, dev_handle: _Handle) -> int:
        with self._cond:
            return self._alive(dev_handle).configuration

    def set_interface_altsetting(self, dev_handle: _Handle, intf: int, altsetting: int) -> None:
        with self._cond:
            self._alive(dev_handle)
            if (intf, altsetting) != (0, 0):
                raise _usb_error("Entity not found", -5, errno.ENOENT)

    def claim_interface(self, dev_handle: _Handle, intf: int) -> None:
        with self._cond:
            p = self._alive(dev_handle)
            if p.configuration == 0:
                raise _usb_error("Entity not found", -5, errno.ENOENT)
            if p.busy or (intf in p.claimed and intf not in dev_handle.claimed):
                raise _usb_error("Resource busy", -6, errno.EBUSY)
            p.claimed.add(intf)
            dev_handle.claimed.add(intf)
            p.firmware.start(self._clock())

    def release_interface(self, dev_handle: _Handle, intf: int) -> None:
        with self._cond:
            self._alive(dev_handle)
            self._release(dev_handle, intf)

    def _release(self, dev_handle: _Handle, intf: int) -> None:
        dev_handle.claimed.discard(intf)
        p = dev_handle.probe
        if dev_handle.generation == p.generation:
            p.claimed.discard(intf)
            if not p.claimed:
                p.firmware.stop()

    def bulk_read(self, dev_handle: _Handle, ep: int, intf: int, buff: array[int], timeout: int) -> int:
        return self._read(dev_handle, ep, intf, buff, timeout)

    def intr_read(self, dev_handle: _Handle, ep: int, intf: int, buff: array[int], timeout: int) -> int:
        return self._read(dev_handle, ep, intf, buff, timeout)

    def _read(self, dev_handle: _Handle, ep: int, intf: int, buff: array[int], timeout: int) -> int:
        # libusb semantics: timeout in ms, 0 = wait for ever.
        deadline = None if timeout == 0 else self._clock() + timeout * 1_000_000
        with self._cond:
            while True:
                p = self._alive(dev_handle)
                if intf not in dev_handle.claimed:
                    raise _usb_error("Entity not found", -5, errno.ENOENT)
                if ep in p.halted or p.stalling:
                    raise _usb_error("Pipe error", -9, errno.EPIPE)
                now = self._clock()
                try:
                    data = p.firmware.take(now, min(len(buff), PACKET_BYTES))
                except OverflowError:
                    raise _usb_error("Overflow", -8, errno.EOVERFLOW) from None
                if data:
                    self.transfers += 1
                    buff[: len(data)] = array("B", data)
                    return len(data)
                if deadline is not None and now >= deadline:
                    raise _usb_error("Operation timed out", -7, errno.ETIMEDOUT)
                wake = p.firmware.next_due_ns()
                for t in (deadline, self._next_event_ns()):
                    if t is not None:
                        wake = min(wake, t)
                self._cond.wait(max(wake - now, 0) * 1e-9 + 1e-4)

    def ctrl_transfer(
        self,
        dev_handle: _Handle,
        bmRequestType: int,
        bRequest: int,
        wValue: int,
        wIndex: int,
        data: array[int],
        timeout: int,
    ) -> int:
        with self._cond:
            p = self._alive(dev_handle)
            if bmRequestType == 0x80 and bRequest == 0x06 and wValue >> 8 == 0x03:
                index = wValue & 0xFF
                if index == 0:
                    payload = bytes([4, 3, 0x09, 0x04])  # LANGID en-US
                elif index in p.strings:
                    text = p.strings[index].encode("utf-16-le")
                    payload = bytes([2 + len(text), 3]) + text
                else:
                    raise _usb_error("Pipe error", -9, errno.EPIPE)
                n = min(len(payload), len(data))
                data[:n] = array("B", payload[:n])
                return n
            raise _usb_error("Pipe error", -9, errno.EPIPE)  # unsupported request: the device stalls EP0

    def clear_halt(self, dev_handle: _Handle, ep: int) -> None:
        with self._cond:
            self._alive(dev_handle).halted.discard(ep)

    def reset_device(self, dev_handle: _Handle) -> None:
        with self._cond:
            p = self._alive(dev_handle)
            p.halted.clear()

    def is_kernel_driver_active(self, dev_handle: _Handle, intf: int) -> bool:
        return False

    def detach_kernel_driver(self, dev_handle: _Handle, intf: int) -> None:
        return None

    def attach_kernel_driver(self, dev_handle: _Handle, intf: int) -> None:
        return None


EMU_OPTIONS = {"scene", "seed", "epoch_ns", "fault", "address", "emu_serial", "configured"}


def backend_from_params(
    params: UrlOptions, codec: FrameCodec, vid: int, pid: int, clock: Clock = time.monotonic_ns
) -> EmulatedUsbBackend:
    """The emulated backend a `probe+emu://` URL describes (options in EMU_OPTIONS)."""
    try:
        scene = scene_from_query(params.raw)
    except (KeyError, ValueError) as exc:
        raise DeviceConfigError(str(exc)) from None
    now = clock()
    epoch_ns = params.integer("epoch_ns", now)
    address = params.integer("address", 5, 1, MAX_ADDRESS)
    configured = params.text("configured", "1") not in ("0", "false", "no")
    firmware = ProbeFirmware(scene, SceneClock(epoch_ns, scene.motion.duration_s), codec, boot_ns=now)
    probe = VirtualProbe(
        firmware,
        vid=vid,
        pid=pid,
        serial=params.text("emu_serial", "EMU0001"),
        address=address,
        configured=configured,
    )
    return EmulatedUsbBackend([probe], parse_faults(params.text("fault")), clock=clock, start_ns=epoch_ns)


# ----- CDC-ACM over a pty -----------------------------------------------------------------------------
class SerialProbeEmulator:
    """Writes the probe's frames to the master side of a pty, as a CDC-ACM probe would.

    One writer thread, owned by this object: `start()`, then `unplug()` (closes the master, so the reader
    sees the port vanish) or `stop()` (the same, and joins the thread). Writes are non-blocking: when the
    host does not read, frames are dropped, as a device with a full buffer does.
    """

    def __init__(self, master_fd: int, firmware: ProbeFirmware, clock: Clock = time.monotonic_ns) -> None:
        self._fd: int | None = master_fd
        self.firmware = firmware
        self._clock = clock
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="probe-serial-emulator")
        self.frames_written = 0
        tty.setraw(master_fd)
        os.set_blocking(master_fd, False)

    @classmethod
    def from_scene(
        cls, master_fd: int, scene: Scene, codec: FrameCodec | None = None, epoch_ns: int | None = None
    ) -> SerialProbeEmulator:
        now = time.monotonic_ns()
        clock = SceneClock(now if epoch_ns is None else epoch_ns, scene.motion.duration_s)
        return cls(master_fd, ProbeFirmware(scene, clock, codec or SP16Codec(), boot_ns=now))

    def start(self) -> None:
        self.firmware.start(self._clock())
        self._thread.start()

    def unplug(self) -> None:
        self._stop.set()
        if not self._thread.is_alive():
            self._close_fd()

    def stop(self, timeout_s: float = 2.0) -> None:
        self.unplug()
        if self._thread.ident is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                raise RuntimeError("probe serial emulator did not stop")
        self._close_fd()

    def _close_fd(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                now = self._clock()
                data = self.firmware.take(now, 1 << 16)
                if data and self._fd is not None:
                    try:
                        os.write(self._fd, data)
                        self.frames_written += 1
                    except BlockingIOError:
                        log.debug("pty full; frame dropped")
                wait_ns = self.firmware.next_due_ns() - self._clock()
                self._stop.wait(max(wait_ns, 0) * 1e-9)
        finally:
            self._close_fd()
