"""`seedloc emulate ndi|probe`: the device emulators served for a daemon or any other client.

The emulators themselves are drivers (drivers/ndi/emulator.py, drivers/probe/emulator.py), selected by
URL like hardware; this is only their command line.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import sys
import threading
import time
import tty
from collections.abc import Callable, Iterator
from types import FrameType

from seedloc.drivers.base import DeviceConfigError
from seedloc.drivers.ndi import emulator as ndi_emulator
from seedloc.drivers.ndi import protocol as ndi_protocol
from seedloc.drivers.probe import emulator as probe_emulator
from seedloc.drivers.probe.protocol import codec_by_name
from seedloc.drivers.scene import scenario, scene_from_query


def add_ndi_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `seedloc emulate ndi`."""
    parser.add_argument(
        "--listen", default=None, help="TCP address to serve, e.g. 127.0.0.1:8765 (loopback only)"
    )
    parser.add_argument(
        "--pty", default=None, metavar="PATH", help="also serve a pseudo-terminal, linked at PATH"
    )
    parser.add_argument("--tools", type=int, default=2, help="emulated tools in view (probe, reference, ...)")
    parser.add_argument(
        "--rate", type=float, default=60.0, choices=(20.0, 30.0, 60.0), help="tracking rate, Hz"
    )
    parser.add_argument("--scene", default="S1", help="scenario name (drivers/scene.py), default S1")
    parser.add_argument("--seed", type=int, default=0, help="scene RNG seed")
    parser.add_argument("--epoch-ns", type=int, default=None, help="scene time 0 on CLOCK_MONOTONIC")
    parser.add_argument("--apirev", default="G.001.005", help="APIREV reply; G.003.xxx offers BX2 (Vega)")
    parser.add_argument("--freeze-tag", default="Polaris Vicra Rev 007.000", help="VER 0 Freeze Tag")
    parser.add_argument(
        "--faults",
        default="",
        help="KIND@T[+D] in scene seconds, e.g. drop@2,corrupt@3+0.5,stall@4+1.5,disconnect@10+0.5,oov@12+2",
    )


def run_ndi(args: argparse.Namespace) -> int:
    """Serve until SIGINT/SIGTERM; prints where it listens. Bad options raise DeviceConfigError (the CLI
    prints it as one line)."""
    if args.listen is None and args.pty is None:
        raise DeviceConfigError("give --listen HOST:PORT and/or --pty PATH")
    tcp = None
    if args.listen is not None:
        host, _, port_text = args.listen.rpartition(":")
        if not port_text.isdigit():
            raise DeviceConfigError(f"--listen {args.listen!r}: expected HOST:PORT, e.g. 127.0.0.1:8765")
        tcp = (host or "127.0.0.1", int(port_text))
    try:
        config = ndi_emulator.EmulatorConfig(
            tools=args.tools,
            rate_hz=args.rate,
            scene=args.scene,
            seed=args.seed,
            epoch_ns=args.epoch_ns,
            apirev=args.apirev,
            freeze_tag=args.freeze_tag,
        )
        faults = ndi_emulator.parse_faults(args.faults)
        scenario(args.scene, args.seed)
    except (ValueError, KeyError, ndi_protocol.ProtocolError) as exc:
        raise DeviceConfigError(str(exc)) from None
    with _stop_signals() as done:
        try:
            emu = ndi_emulator.Emulator(config, tcp=tcp, pty_link=args.pty)
        except (OSError, ValueError) as exc:
            raise DeviceConfigError(f"cannot serve the NDI emulator: {exc}") from None
        with emu:
            emu.faults.set(**{k: v for k, v in vars(faults).items() if not k.startswith("_")})
            if emu.tcp is not None:
                print(f"ndi emulator listening on {emu.tcp_url}", flush=True)
            if emu.pty is not None:
                print(f"ndi emulator serial port {emu.pty.path} (ndi://{args.pty})", flush=True)
            while not done.wait(0.2):
                pass
    return 0


@contextlib.contextmanager
def _stop_signals() -> Iterator[threading.Event]:
    """An event that SIGINT and SIGTERM set while inside (the old handlers come back after). An emulator
    waits on it, so a signal never lands as a KeyboardInterrupt between starting its thread and stopping
    it, which left the thread running and the process waiting on it for ever."""
    done = threading.Event()

    def _stop(signum: int, frame: FrameType | None) -> None:
        done.set()

    old = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield done
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def add_probe_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `seedloc emulate probe` (a CDC-ACM probe on a pty)."""
    parser.add_argument("--scene", default="S1", help="scenario name (default S1)")
    parser.add_argument("--seed", type=int, default=0, help="scene RNG seed")
    parser.add_argument("--epoch-ns", type=int, default=None, help="scene epoch on CLOCK_MONOTONIC")
    parser.add_argument("--codec", default="sp16", help="frame codec (sp16, ascii)")
    parser.add_argument("--seconds", type=float, default=None, help="stop after this long")


def run_probe(args: argparse.Namespace) -> int:
    """Serve the emulated probe on a pty and print the port to open with probe+serial://."""
    try:
        scene = scene_from_query({"scene": args.scene, "seed": str(args.seed)})
    except (KeyError, ValueError) as exc:
        raise DeviceConfigError(str(exc)) from None
    with _stop_signals() as done:
        master, slave = os.openpty()
        tty.setraw(slave)  # clean bytes even for a client that opens the port after the first frames
        emu = probe_emulator.SerialProbeEmulator.from_scene(
            master, scene, codec_by_name(args.codec), args.epoch_ns
        )
        print(f"probe+serial://{os.ttyname(slave)}?codec={args.codec}", file=sys.stdout, flush=True)
        try:
            emu.start()
            deadline = None if args.seconds is None else time.monotonic() + args.seconds
            while not done.wait(0.2) and (deadline is None or time.monotonic() < deadline):
                pass
        finally:
            emu.stop()
            os.close(slave)
    return 0


# family -> (add-arguments function, run function, help)
EMULATORS: dict[
    str, tuple[Callable[[argparse.ArgumentParser], None], Callable[[argparse.Namespace], int], str]
] = {
    "ndi": (add_ndi_arguments, run_ndi, "NDI Polaris tracker (Combined API) on TCP and/or a pseudo-terminal"),
    "probe": (add_probe_arguments, run_probe, "seed probe as a CDC-ACM serial device on a pseudo-terminal"),
}
