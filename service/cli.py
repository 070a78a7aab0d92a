"""The `seedloc` console script: one command, a verb per task (design §5.3).

Every verb returns an exit code; a user error (bad file, bad option) is one line on stderr naming what
is wrong and how to fix it, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import re
import sys
from collections.abc import Callable

from seedloc.service.errors import UserError

# verb -> (module, add-arguments function, run function, help)
VERBS = {
    "run": (
        "seedloc.service.daemon",
        "add_run_arguments",
        "run",
        "the daemon: devices -> live estimate -> zenoh, with recording",
    ),
    "demo": (
        "seedloc.service.demo",
        "add_demo_arguments",
        "run_demo",
        "emulators + daemon + live view: tip calibration, then localisation, against the emulated truth",
    ),
    "watch": (
        "seedloc.service.watch",
        "add_watch_arguments",
        "run_watch",
        "a zenoh client showing the live estimate, r95, coverage, guidance and device health",
    ),
    "ui": (
        "seedloc.service.ui.server",
        "add_ui_arguments",
        "run_ui",
        "the cart's web page: a zenoh client of the daemon serving live 3-D view, status and commands",
    ),
    "replay": (
        "seedloc.service.replay",
        "add_replay_arguments",
        "run_replay",
        "re-run a session recording and check that it reproduces the recorded estimates",
    ),
    "recover": (
        "seedloc.service.recording",
        "add_recover_arguments",
        "run_recover",
        "rewrite a damaged or unfinished recording as a complete MCAP file, reporting what was cut",
    ),
    "camera-calibrate": (
        "seedloc.service.camera_calibrate",
        "add_calibrate_arguments",
        "run_calibrate",
        "calibrate a camera with a ChArUco board (folder of images or live camera)",
    ),
}


# Options whose value is a list of coordinates: a negative first one ("-112.5,38,-1437") looks like an
# option to argparse, so such a value is joined to its option ("--seed-at=-112.5,38,-1437") first.
COORDINATE_OPTIONS = ("--seed-at", "--tip-mm")
_NEGATIVE_NUMBER = re.compile(r"-\.?\d")


def join_coordinates(words: list[str]) -> list[str]:
    """The command line with every coordinate option's negative value written as --option=value."""
    out: list[str] = []
    k = 0
    while k < len(words):
        w = words[k]
        if w == "--":  # after it nothing is an option
            return out + words[k:]
        nxt = words[k + 1] if k + 1 < len(words) else ""
        if w in COORDINATE_OPTIONS and _NEGATIVE_NUMBER.match(nxt):
            out.append(f"{w}={nxt}")
            k += 2
        else:
            out.append(w)
            k += 1
    return out


def _build_parser(verb: str | None = None) -> argparse.ArgumentParser:
    """The whole command line; with `verb`, only that verb's module is imported for its options (the
    others are listed by name and help): `seedloc run` would otherwise carry the page server's aiohttp and
    the camera calibration's OpenCV for its whole life (28 MB of its RSS, docs/benchmarks.md). A verb that
    is none of VERBS (`solve`, `monitor`, a typo, `--help`) imports none of them; None imports them all."""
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

    for name, (module, add_name, run_name, text) in VERBS.items():
        if verb is not None and name != verb:
            sub.add_parser(name, help=text)
            continue
        try:
            mod = importlib.import_module(module)
        except ImportError as exc:  # a broken optional part must not take the other verbs down
            sub.add_parser(name, help=f"(unavailable: {exc})")
            continue
        vp = sub.add_parser(name, help=text, description=text[0].upper() + text[1:] + ".")
        getattr(mod, add_name)(vp)
        vp.set_defaults(func=getattr(mod, run_name))

    e = sub.add_parser("emulate", help="serve device emulators for a daemon or any other client")
    esub = e.add_subparsers(dest="family", metavar="FAMILY", required=True)
    from seedloc.service.emulate import EMULATORS

    for family, (add_arguments, run_emulator, text) in EMULATORS.items():
        ep = esub.add_parser(family, help=text, description=text[0].upper() + text[1:] + ".")
        add_arguments(ep)
        ep.set_defaults(func=run_emulator)
    return p


def _cmd_monitor(args: argparse.Namespace) -> int:
    from seedloc.service.monitor import run_monitor

    return run_monitor(args.url, args.seconds, max_samples=args.max_samples)


def main(argv: list[str] | None = None) -> int:
    words = sys.argv[1:] if argv is None else argv
    if words[:1] == ["ui"]:  # the page's server has a parser of its own, with the page's longer help
        from seedloc.service.ui.server import main as ui_main

        return ui_main(words[1:])
    # `seedloc solve` imported every verb's module for its parser, 0.9 s of its 2.1 s start-up.
    parser = _build_parser(words[0] if words else "")
    args = parser.parse_args(join_coordinates(words))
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
