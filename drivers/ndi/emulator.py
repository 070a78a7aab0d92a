"""NDI Polaris emulator: the Combined API as a state machine, served on TCP and on a pseudo-terminal.

The device (`PolarisDevice`) is a pure protocol state machine: `handle(command bytes) -> Reply`. It keeps
port handles (PHRQ allocates, PVWR loads a tool definition, PINIT initialises, PENA enables), the
setup/tracking mode, the COMM line rate, and answers TX/BX/BX2 with the poses of `drivers/scene.py` at
the configured tracking rate (20/30/60 Hz) on the host monotonic clock (`SceneClock`, `epoch_ns`).
Misuse gets the error a Polaris gives (ERROR0C in the wrong mode, 0D/0E/0F for a handle not loaded /
initialised / enabled, 04 for a bad command CRC, ...). Two transports wrap it:

- TCP on 127.0.0.1 (a Vega): one client at a time, in arrival order; COMM is accepted and ignored.
- A pseudo-terminal (a Spectra/Vicra on a serial cable): a client opens the slave path like a real
  port. The emulator watches the line rate the client sets (termios of the pty pair) and drops bytes
  sent at a rate other than the device's, as a real UART would see garbage. A break is invisible on a
  pty, so only the `RESET` command (or the emulator's power-on state, 9600 baud) resets the rate.

`Faults` injects dropped, corrupted and bad-CRC replies, stalls, a disconnect after N tracking frames
and tools leaving the volume, by method or on a schedule in the emulators' one grammar (`--faults
drop@2,stall@4+1.5,disconnect@10`, drivers/faults.py); faults act on tracking replies (TX/BX/BX2), where
a running system meets them. Not modelled: marker geometry (a .rom is matched to an emulated tool by a tag, see `roms.py`),
active and wired tools, strays, alerts, volumes, STREAM, device-side command timeouts.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import math
import os
import selectors
import socket
import struct
import termios
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Self

import numpy as np

from seedloc.drivers import faults
from seedloc.drivers.faults import Fault
from seedloc.drivers.ndi import protocol as p
from seedloc.drivers.ndi.roms import ROM_MAGIC, rom_tool_name
from seedloc.drivers.scene import Scene, SceneClock, scenario

log = logging.getLogger(__name__)

RATE_ENUM = {0: 20.0, 1: 30.0, 2: 60.0}
_MAX_HANDLES = 12
_POSE_BLOCK = 64
_COMMAND_LOG = 20_000
_ROM_BYTES = 0x800
_TOOL_NAMES = ("probe", "reference")  # what untagged definitions are tracked as, in loading order
_SCENE_TOOLS = (*_TOOL_NAMES, "pointer")  # tools the scene moves (a tagged definition may name any)
_TRACKING_WORDS = {"TX", "BX", "BX2"}
_SETUP_ONLY = {"PHSR", "PHRQ", "PHF", "PVWR", "PINIT", "PENA", "PDIS", "PHINF", "TSTART", "COMM", "IRATE"}
_NEEDS_INIT = {"PHSR", "PHRQ", "PHF", "PVWR", "PINIT", "PENA", "PDIS", "PHINF", "TSTART", "TSTOP"}
# termios speed constants for the COMM rates a Linux host can set (1,228,739 is opened as 19200).
_TERMIOS_SPEED = {
    9600: termios.B9600,
    19200: termios.B19200,
    38400: termios.B38400,
    57600: termios.B57600,
    115200: termios.B115200,
    230400: termios.B230400,
    921600: getattr(termios, "B921600", -1),
    1228739: termios.B19200,
}


@dataclass
class Faults:
    """Fault injection knobs; counters are one-shot and count down. Safe to change from any thread.

    drop / corrupt / bad_crc / truncate: the next N tracking replies are not sent / have a body byte
    flipped / carry a wrong CRC / lose their second half. stall_s: the next tracking reply is sent this
    late. disconnect_after: after N more tracking replies the link drops (TCP: the connection is reset,
    as when a Vega reboots; pty: the device goes silent for `unplug_s`, then powers up again at 9600 baud). out_of_volume: emulated tools (by name) now
    outside the measurement volume.
    """

    drop: int = 0
    corrupt: int = 0
    bad_crc: int = 0
    truncate: int = 0
    stall_s: float = 0.0
    disconnect_after: int | None = None
    unplug_s: float = 0.5
    out_of_volume: set[str] = field(default_factory=set)  # tool names; "*": every tool
    schedule: list[Fault] = field(default_factory=list)  # KIND@T[+D] (parse_faults), turned into the above
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False, compare=False)

    def set(self, **changes: object) -> None:
        with self._lock:
            for k, v in changes.items():
                if k.startswith("_") or not hasattr(self, k):
                    raise AttributeError(f"unknown fault {k!r}")
                setattr(self, k, v)

    def take(self, now_s: float | None = None) -> tuple[str | None, float]:
        """The next tracking reply's fault: (None | drop | corrupt | bad_crc | truncate | disconnect, stall).
        `now_s` (scene time) applies the scheduled faults that are due."""
        with self._lock:
            if now_s is not None:
                self._apply_schedule(now_s)
            stall, self.stall_s = self.stall_s, 0.0
            kind: str | None = None
            if self.disconnect_after is not None:
                if self.disconnect_after <= 0:
                    self.disconnect_after = None
                    return "disconnect", stall
                self.disconnect_after -= 1
            for name in ("drop", "corrupt", "bad_crc", "truncate"):
                if getattr(self, name) > 0:
                    setattr(self, name, getattr(self, name) - 1)
                    kind = name
                    break
            return kind, stall

    def is_out_of_volume(self, tool: str) -> bool:
        with self._lock:
            return tool in self.out_of_volume or "*" in self.out_of_volume

    def _apply_schedule(self, now_s: float) -> None:
        """A reply fault at T hits the first tracking reply at or after T, with +D every reply until T + D;
        stall@T+D delays one reply D s; disconnect@T[+D] drops the link (a pty goes silent D s); oov@T+D
        takes every tool out of the volume."""
        keep = []
        for f in self.schedule:
            if now_s < f.at_s:
                keep.append(f)
                continue
            over = f.duration_s is None or now_s >= f.at_s + f.duration_s
            if f.kind == "stall":
                self.stall_s = 1.0 if f.duration_s is None else f.duration_s
            elif f.kind == "disconnect":
                self.disconnect_after = 0
                self.unplug_s = self.unplug_s if f.duration_s is None else f.duration_s
            elif f.kind == "oov":
                (self.out_of_volume.discard if over else self.out_of_volume.add)("*")
            elif not over or f.duration_s is None:
                setattr(self, f.kind, getattr(self, f.kind) + 1)
            if f.kind in ("drop", "corrupt", "bad_crc", "truncate", "oov") and not over:
                keep.append(f)
        self.schedule = keep


FAULT_KINDS = ("drop", "corrupt", "bad_crc", "truncate", "stall", "disconnect", "oov")


def parse_faults(text: str) -> Faults:
    """`drop@2,corrupt@3+0.5,stall@4+1.5,disconnect@10+0.5,oov@12+2` (drivers/faults.py) -> Faults."""
    return Faults(schedule=faults.parse_faults(text, FAULT_KINDS, "NDI", ("oov",)))


@dataclass(frozen=True)
class EmulatorConfig:
    """What the emulated Polaris is: tools in view, rate, firmware identity, scene and clock."""

    tools: int = 2  # emulated tools in view: probe, reference, then static extras
    rate_hz: float = 60.0
    freeze_tag: str = "Polaris Vicra Rev 007.000"
    firmware: str = "Polaris Vicra Control Firmware"
    apirev: str = "G.001.005"
    scene: str = "S1"
    seed: int = 0
    epoch_ns: int | None = None  # scene time 0 on the monotonic clock; default: emulator start
    frame0: int = 1_450_000_000  # frame number at epoch (Vega-like: large, never reset)
    error_mm: float = 0.12  # reported RMS fit error

    def __post_init__(self) -> None:
        if self.rate_hz not in RATE_ENUM.values():
            raise ValueError(f"rate must be 20, 30 or 60 Hz, got {self.rate_hz}")
        if not 0 <= self.tools <= 8:
            raise ValueError(f"tools must be 0..8, got {self.tools}")
        p.parse_apirev(self.apirev)


_QUERY_FIELDS = {
    "tools": int,
    "rate": float,
    "scene": str,
    "seed": int,
    "epoch_ns": int,
    "apirev": str,
    "freeze_tag": str,
    "frame0": int,
}


def config_from_query(params: dict[str, str]) -> EmulatorConfig:
    """An EmulatorConfig from URL-style options (`tools`, `rate`, `scene`, `seed`, `epoch_ns`, `apirev`,
    `freeze_tag`, `frame0`), e.g. for a demo that starts the emulator in-process. Raises ValueError
    naming the bad option."""
    unknown = set(params) - set(_QUERY_FIELDS)
    if unknown:
        raise ValueError(
            f"unknown emulator option(s) {', '.join(sorted(unknown))}; allowed: {', '.join(_QUERY_FIELDS)}"
        )
    values: dict[str, object] = {}
    for key, text in params.items():
        try:
            values["rate_hz" if key == "rate" else key] = _QUERY_FIELDS[key](text)
        except ValueError:
            raise ValueError(
                f"emulator option {key}={text!r} is not a valid {_QUERY_FIELDS[key].__name__}"
            ) from None
    try:
        scenario(str(values.get("scene", "S1")), int(str(values.get("seed", 0))))
    except KeyError as exc:
        raise ValueError(exc.args[0]) from None
    return EmulatorConfig(**values)  # type: ignore[arg-type]


@dataclass
class _Port:
    rom: bytearray = field(default_factory=lambda: bytearray(_ROM_BYTES))
    occupied: bool = False
    initialised: bool = False
    enabled: bool = False
    tool: str | None = None  # the emulated tool this handle tracks

    @property
    def status(self) -> int:
        return (
            (p.PortStatus.OCCUPIED if self.occupied else 0)
            | (p.PortStatus.INITIALISED if self.initialised else 0)
            | (p.PortStatus.ENABLED if self.enabled else 0)
        )


@dataclass(frozen=True)
class Reply:
    """What the device sends for one command, and what happens to the link afterwards."""

    data: bytes
    tracking: bool = False
    new_baud: int | None = None  # switch the device's line rate once `data` has been sent


class PolarisDevice:
    """The Combined API state machine. Not thread-safe; transports serialise calls with `lock`."""

    def __init__(self, config: EmulatorConfig, clock_ns: Callable[[], int] = time.monotonic_ns) -> None:
        self.config = config
        self.faults = Faults()
        self.lock = threading.Lock()
        self._clock_ns = clock_ns
        epoch = config.epoch_ns if config.epoch_ns is not None else clock_ns()
        self._scene_base = scenario(config.scene, config.seed)
        self._clock = SceneClock(epoch, self._scene_base.motion.duration_s)
        self._epoch_ns = epoch
        self._set_rate(config.rate_hz)
        self._frame_offset = config.frame0
        self._names = [
            _TOOL_NAMES[i] if i < len(_TOOL_NAMES) else f"tool{i + 1}" for i in range(config.tools)
        ]
        self.commands: list[str] = []  # recent command words received, for tests and logs
        self.power_on()

    # ----- state -------------------------------------------------------------------------------------
    def power_on(self) -> None:
        """Power-on / reset state: 9600 baud, not initialised, no handles."""
        self.baud = 9600
        self.initialised = False
        self.tracking = False
        self.ports: dict[int, _Port] = {}
        self.user_strings = [""] * 5

    def _set_rate(self, rate_hz: float) -> None:
        self.rate_hz = rate_hz
        tracker = replace(self._scene_base.tracker, rate_hz=rate_hz)
        self._scene: Scene = replace(self._scene_base, tracker=tracker)
        self._n_poses = self._scene.n_poses()
        self._pose_cache: dict[tuple[str, int], tuple[list[list[float]], list[list[float]], list[bool]]] = {}

    def frame_index(self, now_ns: int | None = None) -> int:
        """Camera frames since the epoch (an absolute count; the wire frame adds an offset)."""
        now = self._clock_ns() if now_ns is None else now_ns
        return math.floor((now - self._epoch_ns) * 1e-9 * self.rate_hz)

    def scene_time_s(self) -> float:
        """Seconds since the scene epoch: the time base of the fault schedule."""
        return (self._clock_ns() - self._epoch_ns) * 1e-9

    def wire_frame(self, j: int) -> int:
        return (self._frame_offset + j) % p.UINT32

    def _change_rate(self, rate_hz: float) -> None:
        # Keep the frame counter continuous across a rate change.
        now = self._clock_ns()
        frame_now = self._frame_offset + self.frame_index(now)
        self._set_rate(rate_hz)
        self._frame_offset = frame_now - self.frame_index(now)

    # ----- commands ----------------------------------------------------------------------------------
    def handle(self, raw: bytes) -> Reply:
        try:
            cmd = p.decode_command(raw)
        except p.CommandError as exc:
            return self._error(exc.code)
        self.commands.append(cmd.word)
        if len(self.commands) > _COMMAND_LOG:
            del self.commands[: _COMMAND_LOG // 2]  # a long-running emulator must not grow without bound
        word = cmd.word
        if word in _NEEDS_INIT and not self.initialised:
            return self._error(p.Err.SYSTEM_NOT_INITIALISED)
        if self.tracking and word in _SETUP_ONLY:
            return self._error(p.Err.BAD_MODE)
        if not self.tracking and (word in _TRACKING_WORDS or word == "TSTOP"):
            return self._error(p.Err.BAD_MODE)
        handler = getattr(self, f"_cmd_{word.lower()}", None)
        if handler is None:
            return self._error(p.Err.INVALID_COMMAND)
        try:
            result: Reply = handler(cmd.params)
        except p.CommandError as exc:
            return self._error(exc.code)
        return result

    @staticmethod
    def _text(payload: str) -> Reply:
        return Reply(p.frame_text(payload))

    def _error(self, code: int) -> Reply:
        return self._text(f"ERROR{code:02X}")

    def _handle_param(self, params: str) -> tuple[int, _Port]:
        """The port handle the parameters start with (two hex digits) and its port; NOT_ALLOCATED if none."""
        if len(params) < 2:
            raise p.CommandError(p.Err.BAD_PARAMS)
        try:
            h = int(params[:2], 16)
        except ValueError:
            raise p.CommandError(p.Err.BAD_HANDLE) from None
        port = self.ports.get(h)
        if port is None:
            raise p.CommandError(p.Err.NOT_ALLOCATED)
        return h, port

    def _cmd_init(self, params: str) -> Reply:
        self.initialised, self.tracking, self.ports = True, False, {}
        return self._text("OKAY")

    def _cmd_reset(self, params: str) -> Reply:
        self.power_on()
        return Reply(p.frame_text("RESET"), new_baud=9600)

    def _cmd_comm(self, params: str) -> Reply:
        fields = ("0123456789A", "01", "012", "01", "01")  # rate, data bits, parity, stop bits, handshake
        if len(params) != 5 or any(c.upper() not in ok for c, ok in zip(params, fields, strict=True)):
            raise p.CommandError(p.Err.BAD_COMM)
        if params[0].upper() not in p.COMM_BAUD:
            raise p.CommandError(p.Err.BAD_COMM)
        # Only the rate is modelled; the framing and handshake flags are accepted (a pty has no
        # RTS/CTS, and NDI's sample code asks for handshake with `COMM 60001`).
        return Reply(p.frame_text("OKAY"), new_baud=p.COMM_BAUD[params[0].upper()])

    def _cmd_ver(self, params: str) -> Reply:
        c = self.config
        if params.strip() in ("", "0", "4"):
            return self._text(
                p.build_ver(
                    c.firmware,
                    {
                        "NDI S/N": "P6-00000",
                        "Characterization Date": "06/05/24",
                        "Freeze Tag": c.freeze_tag,
                        "Freeze Date": "01/04/10",
                    },
                )
                + "(C) Northern Digital Inc.\n"
            )
        if params.strip() == "5":
            return self._text("024")
        if params.strip() in ("1", "2", "3"):
            return self._text(f"{c.firmware} sensor {params.strip()}\n")
        raise p.CommandError(p.Err.OUT_OF_RANGE)

    def _cmd_apirev(self, params: str) -> Reply:
        return self._text(self.config.apirev)

    def _cmd_beep(self, params: str) -> Reply:
        if params.strip() not in tuple("123456789"):
            raise p.CommandError(p.Err.OUT_OF_RANGE)
        return self._text("1")

    def _parameters(self) -> dict[str, str]:
        rate = {v: k for k, v in RATE_ENUM.items()}[self.rate_hz]
        out = {
            "Param.Tracking.Illuminator Rate": str(rate),
            "Param.Tracking.Track Frequency": str(rate),
            "Features.Firmware.Version": "007.000.012",
            "Features.Tools.Passive Ports": str(_MAX_HANDLES),
            "Device.Type.0": "PS",
        }
        out.update({f"Param.User.String{i}": s for i, s in enumerate(self.user_strings)})
        return out

    def _cmd_get(self, params: str) -> Reply:
        values = self._parameters()
        name = params.strip()
        if name.endswith("*"):
            chosen = {k: v for k, v in values.items() if k.startswith(name[:-1])}
        else:
            chosen = {name: values[name]} if name in values else {}
        if not chosen:
            raise p.CommandError(p.Err.NO_PARAMETER)
        return self._text(p.build_get(chosen))

    def _cmd_getinfo(self, params: str) -> Reply:
        name = params.strip()
        values = self._parameters()
        if name not in values:
            raise p.CommandError(p.Err.NO_PARAMETER)
        return self._text(f"{name}={values[name]};String;Read;;;;{name}")

    def _cmd_set(self, params: str) -> Reply:
        name, sep, value = params.partition("=")
        if not sep:
            raise p.CommandError(p.Err.BAD_PARAMS)
        if name in ("Param.Tracking.Illuminator Rate", "Param.Tracking.Track Frequency"):
            if self.tracking:
                raise p.CommandError(p.Err.BAD_MODE)
            if value not in ("0", "1", "2"):
                raise p.CommandError(p.Err.BAD_VALUE)
            self._change_rate(RATE_ENUM[int(value)])
            return self._text("OKAY")
        if name.startswith("Param.User.String") and name[-1:].isdigit() and int(name[-1]) < 5:
            self.user_strings[int(name[-1])] = value
            return self._text("OKAY")
        raise p.CommandError(p.Err.NO_PARAMETER)

    def _cmd_irate(self, params: str) -> Reply:
        if params.strip() not in ("0", "1", "2"):
            raise p.CommandError(p.Err.OUT_OF_RANGE)
        self._change_rate(RATE_ENUM[int(params.strip())])
        return self._text("OKAY")

    def _cmd_phsr(self, params: str) -> Reply:
        try:
            which = int(params[:2], 16) if params.strip() else p.PHSR_ALL
        except ValueError:
            raise p.CommandError(p.Err.OUT_OF_RANGE) from None
        rows = []
        for h, port in sorted(self.ports.items()):
            keep = {
                p.PHSR_ALL: True,
                p.PHSR_TO_FREE: False,  # passive tools are never unplugged
                p.PHSR_NOT_INIT: port.occupied and not port.initialised,
                p.PHSR_NOT_ENABLED: port.initialised and not port.enabled,
                p.PHSR_ENABLED: port.enabled,
            }.get(which)
            if keep is None:
                raise p.CommandError(p.Err.OUT_OF_RANGE)
            if keep:
                rows.append((h, port.status))
        return self._text(p.build_phsr(rows))

    def _cmd_phrq(self, params: str) -> Reply:
        if len(params) != 14:
            raise p.CommandError(p.Err.BAD_PARAMS)
        if params[9] not in "1*":
            # Only passive (wireless) tools exist here.
            raise p.CommandError(p.Err.OUT_OF_RANGE)
        for h in range(1, _MAX_HANDLES + 1):
            if h not in self.ports:
                self.ports[h] = _Port()
                return self._text(p.build_phrq(h))
        raise p.CommandError(p.Err.ALL_ALLOCATED)

    def _cmd_phf(self, params: str) -> Reply:
        h, _ = self._handle_param(params)
        del self.ports[h]
        return self._text("OKAY")

    def _cmd_pvwr(self, params: str) -> Reply:
        if len(params) != 134:
            raise p.CommandError(p.Err.BAD_PARAMS)
        _, port = self._handle_param(params)
        try:
            address = int(params[2:6], 16)
            data = bytes.fromhex(params[6:])
        except ValueError:
            raise p.CommandError(p.Err.BAD_PARAMS) from None
        if address % 64 or address + 64 > _ROM_BYTES:
            raise p.CommandError(p.Err.OUT_OF_RANGE)
        if address == 0 and data[:4] != ROM_MAGIC:
            raise p.CommandError(p.Err.BAD_TOOL_DEFINITION)
        port.rom[address : address + 64] = data
        port.occupied = port.rom[:4] == ROM_MAGIC
        port.initialised = port.enabled = False
        return self._text("OKAY")

    def _cmd_pinit(self, params: str) -> Reply:
        _, port = self._handle_param(params)
        if not port.occupied:
            raise p.CommandError(p.Err.NO_TOOL)
        port.tool = self._assign_tool(port)
        port.initialised = True
        return self._text("OKAY")

    def _assign_tool(self, port: _Port) -> str:
        name = rom_tool_name(bytes(port.rom))
        if name is not None:
            return name
        taken = {q.tool for q in self.ports.values() if q.tool is not None and q is not port}
        for candidate in [*self._names, *(f"tool{i + 1}" for i in range(len(self._names), _MAX_HANDLES))]:
            if candidate not in taken:
                return candidate
        return "unknown"

    def _cmd_pena(self, params: str) -> Reply:
        if len(params) != 3:
            raise p.CommandError(p.Err.BAD_PARAMS)
        _, port = self._handle_param(params)
        if params[2].upper() not in "SDB":
            raise p.CommandError(p.Err.BAD_PRIORITY)
        return self._set_enabled(port, True)

    def _cmd_pdis(self, params: str) -> Reply:
        _, port = self._handle_param(params)
        return self._set_enabled(port, False)

    def _set_enabled(self, port: _Port, enabled: bool) -> Reply:
        """PENA needs an initialised handle, PDIS an enabled one."""
        if not (port.initialised if enabled else port.enabled):
            raise p.CommandError(p.Err.NOT_INITIALISED if enabled else p.Err.NOT_ENABLED)
        port.enabled = enabled
        return self._text("OKAY")

    def _cmd_phinf(self, params: str) -> Reply:
        h, port = self._handle_param(params)
        try:
            option = int(params[2:6], 16) if len(params) >= 6 else 1
        except ValueError:
            raise p.CommandError(p.Err.BAD_PARAMS) from None
        if not port.occupied:
            return self._text("UNOCCUPIED")
        out = ""
        if option & 0x0001:
            out += p.build_phinf(p.PortInfo("02000000", "NDI", "000", f"{h:08X}", port.status))
        widths = [(0x0002, 8), (0x0004, 20), (0x0008, 2), (0x0010, 2)]
        for bit, width in widths:
            if option & bit:
                out += (port.tool or "").ljust(width)[:width] if bit == 0x0004 else "0" * width
        if option & 0x0020:
            out += f"00000000{'0'}1{h:02X}00"
        if option & 0x0040:
            out += "00"
        return self._text(out)

    def _cmd_tstart(self, params: str) -> Reply:
        if params.strip() not in ("", "80"):
            raise p.CommandError(p.Err.OUT_OF_RANGE)
        if params.strip() == "80":
            self._frame_offset = -self.frame_index()
        self.tracking = True
        return self._text("OKAY")

    def _cmd_tstop(self, params: str) -> Reply:
        self.tracking = False
        return self._text("OKAY")

    # ----- tracking ----------------------------------------------------------------------------------
    def _reply_option(self, params: str) -> int:
        text = params.strip()
        if not text:
            return p.ReplyOption.TRANSFORMS
        try:
            option = int(text[:4], 16)
        except ValueError:
            raise p.CommandError(p.Err.BAD_PARAMS) from None
        if option & ~(p.ReplyOption.TRANSFORMS | p.ReplyOption.ALL_TRANSFORMS | 0x1000):
            # Tool/marker info, single strays and 3-D markers are not modelled.
            raise p.CommandError(p.Err.OUT_OF_RANGE)
        return option

    def _pose(self, tool: str, k: int) -> tuple[tuple[float, ...], tuple[float, ...], bool]:
        # Poses are computed for a block of frames at once: one vectorised scene call per ~1 s of
        # frames instead of one per reply keeps the emulator's reply time well under a millisecond.
        block = k // _POSE_BLOCK
        cached = self._pose_cache.get((tool, block))
        if cached is None:
            if len(self._pose_cache) > 16:
                self._pose_cache.clear()
            ks = np.arange(block * _POSE_BLOCK, (block + 1) * _POSE_BLOCK, dtype=np.int64)
            scene_tool = tool if tool in _SCENE_TOOLS else "reference"
            _, q, pos, valid = self._scene.poses(ks, scene_tool)
            if tool not in _SCENE_TOOLS:
                # Extra tools: static markers placed 100 mm apart beside the reference.
                idx = int(tool[4:]) if tool[4:].isdigit() else 3
                pos = pos + np.array([100.0 * (idx - 2), 0.0, 0.0])
            cached = (q.tolist(), pos.tolist(), valid.tolist())
            self._pose_cache[(tool, block)] = cached
        i = k - block * _POSE_BLOCK
        return tuple(cached[0][i]), tuple(cached[1][i]), bool(cached[2][i])

    def tracking_reply(self, option: int, now_ns: int | None = None) -> p.TrackingReply:
        """The enabled handles' poses at the current camera frame."""
        now = self._clock_ns() if now_ns is None else now_ns
        j = self.frame_index(now)
        k = math.floor(self._clock.scene_time_s(now) * self.rate_hz) % self._n_poses
        frame = self.wire_frame(j)
        tools = []
        for h, port in sorted(self.ports.items()):
            if not port.enabled:
                continue
            status = port.status
            name = port.tool or ""
            in_view = name in self._names or name in _SCENE_TOOLS[len(_TOOL_NAMES) :]  # a tagged pointer
            oov = in_view and self.faults.is_out_of_volume(name)
            if oov:
                status |= p.PortStatus.OUT_OF_VOLUME
            if not in_view:
                tools.append(p.ToolTransform(h, p.ToolState.MISSING, port_status=status, frame=frame))
                continue
            q, t, valid = self._pose(name, k)
            if not valid or (oov and not option & p.ReplyOption.ALL_TRANSFORMS):
                tools.append(p.ToolTransform(h, p.ToolState.MISSING, port_status=status, frame=frame))
                continue
            tools.append(
                p.ToolTransform(
                    h,
                    p.ToolState.VALID,
                    (q[0], q[1], q[2], q[3]),
                    (t[0], t[1], t[2]),
                    self.config.error_mm,
                    status,
                    frame,
                )
            )
        ts = time.time_ns() - (self._clock_ns() - now)
        return p.TrackingReply(tuple(tools), 0, ts, frame)

    def _cmd_tx(self, params: str) -> Reply:
        option = self._reply_option(params)
        text = p.build_tx(self.tracking_reply(option))
        if option & 0x1000:
            head, _, status = text.rpartition("\n")
            text = head + "\n00" + status if head else text[:-4] + "00" + text[-4:]
        return Reply(p.frame_text(text), tracking=True)

    def _cmd_bx(self, params: str) -> Reply:
        option = self._reply_option(params)
        data = p.build_bx(self.tracking_reply(option))
        if option & 0x1000:
            # Zero passive strays: one count byte before the system status.
            body = p.unframe_binary(data)
            data = p.frame_binary(body[:-2] + b"\x00" + body[-2:])
        return Reply(data, tracking=True)

    def _cmd_bx2(self, params: str) -> Reply:
        return Reply(p.build_bx2(self.tracking_reply(p.ReplyOption.TRANSFORMS)), tracking=True)


# ----- transports -------------------------------------------------------------------------------------
def _corrupt(data: bytes, kind: str) -> bytes:
    buf = bytearray(data)
    if kind == "bad_crc":
        if buf[:2] == p.BINARY_START:
            buf[-1] ^= 0xFF
        else:
            buf[-2] = ord("0") if buf[-2] != ord("0") else ord("1")
    else:
        i = max(p.BINARY_HEADER_LEN, len(buf) // 2) if buf[:2] == p.BINARY_START else (len(buf) - 5) // 2
        buf[min(i, len(buf) - 3)] ^= 0x20
    return bytes(buf)


class _Link:
    """One transport's serving loop around the shared device."""

    def __init__(self, device: PolarisDevice, stop: threading.Event) -> None:
        self.device = device
        self.stop = stop

    def respond(self, line: bytes) -> tuple[bytes | None, Reply | None, bool]:
        """(bytes to send or None, the reply, disconnect?) for one command line."""
        with self.device.lock:
            reply = self.device.handle(line)
        if log.isEnabledFor(logging.DEBUG):
            log.debug("emulator: %r -> %r", line, reply.data[:40])
        if not reply.tracking:
            return reply.data, reply, False
        kind, stall = self.device.faults.take(self.device.scene_time_s())
        if stall > 0:
            log.info("emulator: stalling a tracking reply for %.2f s", stall)
            self.stop.wait(stall)
        if kind == "disconnect":
            log.info("emulator: injected disconnect")
            return None, reply, True
        if kind == "drop":
            log.info("emulator: dropping a tracking reply")
            return None, reply, False
        if kind in ("corrupt", "bad_crc"):
            log.info("emulator: sending a %s tracking reply", kind)
            return _corrupt(reply.data, kind), reply, False
        if kind == "truncate":
            log.info("emulator: sending half a tracking reply")
            return reply.data[: len(reply.data) // 2], reply, False
        return reply.data, reply, False


class TcpServer(_Link):
    """Serves the device on 127.0.0.1; one client at a time, later ones wait in the backlog."""

    def __init__(self, device: PolarisDevice, host: str, port: int, stop: threading.Event) -> None:
        super().__init__(device, stop)
        if host not in ("127.0.0.1", "localhost", "::1"):
            raise ValueError(f"the emulator listens on loopback only, not {host!r}")
        self._sock = socket.create_server((host, port), backlog=4)
        self._sock.settimeout(0.05)
        self.address: tuple[str, int] = self._sock.getsockname()[:2]
        self.connections = 0
        self._thread = threading.Thread(target=self._run, name=f"ndi-emu-tcp:{self.address[1]}")
        self._thread.start()

    def _run(self) -> None:
        try:
            while not self.stop.is_set():
                try:
                    conn, peer = self._sock.accept()
                except TimeoutError:
                    continue
                self.connections += 1
                log.info("emulator: client %s connected", peer)
                with conn:
                    self._session(conn)
                log.info("emulator: client %s gone", peer)
        finally:
            self._sock.close()

    def _session(self, conn: socket.socket) -> None:
        conn.settimeout(0.05)
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        buf = b""
        while not self.stop.is_set():
            try:
                chunk = conn.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            if not chunk:
                return
            buf += chunk
            while b"\r" in buf:
                line, _, buf = buf.partition(b"\r")
                data, _, disconnect = self.respond(line + b"\r")
                if disconnect:  # a reset, not an orderly close: the host sees ECONNRESET
                    conn.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
                    return
                if data is not None:
                    try:
                        conn.sendall(data)
                    except OSError:
                        return

    def join(self) -> None:
        self._thread.join(5.0)


class PtyServer(_Link):
    """Serves the device on a pseudo-terminal; `path` is the slave a client opens like a serial port."""

    def __init__(self, device: PolarisDevice, stop: threading.Event, link: str | None = None) -> None:
        super().__init__(device, stop)
        self._master, self._slave = os.openpty()
        # Raw 9600 8N1 until a client configures the port (a fresh pty would echo and map CR).
        tty.setraw(self._slave)
        attrs = termios.tcgetattr(self._slave)
        attrs[4] = attrs[5] = termios.B9600
        termios.tcsetattr(self._slave, termios.TCSANOW, attrs)
        os.set_blocking(self._master, False)
        self.path = os.ttyname(self._slave)
        self.link = link
        if link is not None:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(link)
            os.symlink(self.path, link)
        self.garbled = 0  # bytes received at a line rate other than the device's
        self._thread = threading.Thread(target=self._run, name=f"ndi-emu-pty:{self.path}")
        self._thread.start()

    def host_speed(self) -> int:
        return int(termios.tcgetattr(self._master)[5])

    def _run(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self._master, selectors.EVENT_READ)
        buf = b""
        try:
            while not self.stop.is_set():
                if not sel.select(0.05):
                    continue
                try:
                    chunk = os.read(self._master, 4096)
                except BlockingIOError:
                    continue
                except OSError as exc:
                    if exc.errno == errno.EIO:  # no client has the slave open
                        self.stop.wait(0.05)
                        continue
                    raise
                with self.device.lock:
                    expected = _TERMIOS_SPEED.get(self.device.baud, -1)
                if self.host_speed() != expected:
                    self.garbled += len(chunk)
                    buf = b""
                    log.debug("emulator: %d bytes at the wrong line rate dropped", len(chunk))
                    continue
                buf += chunk
                while b"\r" in buf:
                    line, _, buf = buf.partition(b"\r")
                    data, reply, disconnect = self.respond(line + b"\r")
                    if disconnect:
                        self._unplug()
                        buf = b""
                        break
                    if data is not None:
                        self._write(data)
                    if reply is not None and reply.new_baud is not None:
                        with self.device.lock:
                            self.device.baud = reply.new_baud
        finally:
            sel.close()

    def _unplug(self) -> None:
        # A serial cable cannot be closed from the device side: go silent, then power up again.
        self.stop.wait(self.device.faults.unplug_s)
        with contextlib.suppress(OSError):
            while os.read(self._master, 4096):
                pass
        with self.device.lock:
            self.device.power_on()

    def _write(self, data: bytes) -> None:
        view = memoryview(data)
        deadline = time.monotonic() + 0.5
        while view and time.monotonic() < deadline and not self.stop.is_set():
            try:
                n = os.write(self._master, view)
            except BlockingIOError:
                time.sleep(0.001)
                continue
            view = view[n:]
        if view:
            log.warning("emulator: pty input of the client is full; %d bytes lost", len(view))

    def join(self) -> None:
        self._thread.join(5.0)
        if self.link is not None:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.link)
        os.close(self._slave)
        os.close(self._master)


class Emulator:
    """One emulated Polaris served on TCP and/or a pty. Use as a context manager, or call close()."""

    def __init__(
        self,
        config: EmulatorConfig | None = None,
        *,
        tcp: tuple[str, int] | None = ("127.0.0.1", 0),
        pty: bool = False,
        pty_link: str | None = None,
        clock_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self.device = PolarisDevice(config or EmulatorConfig(), clock_ns)
        self._stop = threading.Event()
        self.tcp: TcpServer | None = None
        self.pty: PtyServer | None = None
        try:
            if tcp is not None:
                self.tcp = TcpServer(self.device, tcp[0], tcp[1], self._stop)
            if pty or pty_link is not None:
                self.pty = PtyServer(self.device, self._stop, pty_link)
        except BaseException:
            self.close()
            raise

    @property
    def faults(self) -> Faults:
        return self.device.faults

    @property
    def tcp_url(self) -> str:
        assert self.tcp is not None
        host, port = self.tcp.address
        return f"ndi+socket://{host}:{port}"

    @property
    def serial_url(self) -> str:
        assert self.pty is not None
        return f"ndi://{self.pty.path}"

    def close(self) -> None:
        self._stop.set()
        for server in (self.tcp, self.pty):
            if server is not None:
                server.join()
        self.tcp = self.pty = None

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
