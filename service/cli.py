"""The `seedloc` console script: one command, a verb per task (design §5.3).

Every verb returns an exit code; a user error (bad file, bad option) is one line on stderr naming what
is wrong and how to fix it, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable

from seedloc.service.errors import UserError

# family -> module offering add_emulate_arguments(parser) and run_emulator(args) -> int
EMULATORS = {
    "ndi": "seedloc.drivers.ndi.emulator",
}


def _build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="seedloc",
        description="Live 3-D localisation of a magnetic seed from a tracked distance probe.",
    )
    sub = p.add_subparsers(dest="verb", metavar="VERB", required=True)

    from seedloc.service import offline

    offline.add_parsers(sub)

    m = sub.add_parser(
        "monitor",
        help="open one device and print its samples as JSON lines, then a summary",
        description="Open one device by URL (ndi://, ndi+socket://, probe+usb://, probe+serial://, probe+emu://, "
        "camera+v4l2://, camera+file://, camera+synthetic://) and print one JSON object per sample, then a "
        "summary line with rate, drops and errors.",
    )
    m.add_argument("url", help="device URL, e.g. ndi+socket://127.0.0.1:8765 or probe+emu://?scene=S1")
    m.add_argument("--seconds", type=float, default=5.0, help="how long to listen (default 5)")
    m.add_argument("--max-samples", type=int, default=None, help="stop after this many samples")
    m.set_defaults(func=_cmd_monitor)

    e = sub.add_parser("emulate", help="serve device emulators for a daemon or any other client")
    esub = e.add_subparsers(dest="family", metavar="FAMILY", required=True)
    for family, module in EMULATORS.items():
        try:
            mod = importlib.import_module(module)
        except ImportError:
            continue
        ep = esub.add_parser(family, help=(mod.__doc__ or "").strip().splitlines()[0])
        mod.add_emulate_arguments(ep)
        ep.set_defaults(func=mod.run_emulator)
    return p


def _cmd_monitor(args: argparse.Namespace) -> int:
    from seedloc.service.monitor import run_monitor

    return run_monitor(args.url, args.seconds, max_samples=args.max_samples)


def main(argv: list[str] | None = None) -> int:
    parser = _build_parser()
    args = parser.parse_args(argv)
    func: Callable[[argparse.Namespace], int] = args.func
    try:
        return func(args)
    except UserError as exc:
        print(f"seedloc {args.verb}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except Exception as exc:
        # Device and value errors that reach here are still the user's to fix (URL, file); say so plainly.
        from seedloc.drivers.base import DeviceError

        if isinstance(exc, DeviceError | ValueError | OSError):
            print(f"seedloc {args.verb}: error: {exc}", file=sys.stderr)
            return 2
        raise


if __name__ == "__main__":
    sys.exit(main())
