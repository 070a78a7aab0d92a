"""The one fault grammar of the emulators: `KIND@T[+D]`, comma-separated.

T and D are seconds of scene time (from the emulator's `epoch_ns`, else from its start): the fault begins
at T and, with `+D`, lasts D seconds. What a kind does is the emulator's business; the grammar, and the
error that names a bad item, are the same for the probe (`probe+emu://?fault=`), the camera
(`camera+synthetic://?fault=`) and the NDI tracker (`seedloc emulate ndi --faults`).
"""

from __future__ import annotations

import re
from collections.abc import Collection
from dataclasses import dataclass

from seedloc.drivers.base import DeviceConfigError

# "+" in a URL query decodes to a space (parse_qs), so both separate START and DURATION.
_FAULT_RE = re.compile(r"([a-z_]+)(?:@(\d+(?:\.\d*)?))?(?:[+ ](\d+(?:\.\d*)?))?")


@dataclass(frozen=True)
class Fault:
    """One scheduled fault: `kind` at `at_s` seconds of scene time, for `duration_s` (None: the kind's own)."""

    kind: str
    at_s: float = 0.0
    duration_s: float | None = None


def parse_faults(
    spec: str, kinds: Collection[str], what: str = "", timed: Collection[str] = ()
) -> list[Fault]:
    """Faults from `spec`; a kind in `timed` needs its +D. DeviceConfigError names the bad item."""
    out = []
    for item in filter(None, (s.strip() for s in spec.split(","))):
        m = _FAULT_RE.fullmatch(item)
        kind = m.group(1) if m else ""
        ok = m is not None and kind in kinds and (kind not in timed or (m.group(3) and float(m.group(3)) > 0))
        if not ok or m is None:
            need = " (+DURATION required, > 0)" if timed else ""
            raise DeviceConfigError(
                f"bad {what + ' ' if what else ''}fault {item!r}: expected KIND@START[+DURATION]{need} with "
                f"KIND one of {', '.join(kinds)}"
            )
        _, at, dur = m.groups()
        out.append(Fault(kind, float(at or 0.0), None if dur is None else float(dur)))
    return out
