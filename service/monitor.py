"""`seedloc monitor URL`: open one device, print its samples as JSON lines, then a summary.

The device is read by `drivers.base.Reconnecting`, as the daemon reads it, but re-opened a fixed
FAULT_PAUSE_S after each fault (someone is watching: no growing backoff). The same fault again and again
is printed once, then once more with its count when the run of repeats ends. A configuration error
(DeviceConfigError) stops at once: retrying cannot fix it. A source that ends (a file: DeviceEnded) stops
the monitor, which says so.
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import dataclass, field
from typing import TextIO

from seedloc.drivers.base import (
    Device,
    DeviceConfigError,
    DeviceEnded,
    DeviceError,
    ReaderListener,
    Reconnecting,
    open_url,
)
from seedloc.estimator.samples import DistanceSample, PoseSample

FAULT_PAUSE_S = 0.2  # between a fault and the re-open


def sample_json(sample: PoseSample | DistanceSample, t0_ns: int) -> dict[str, object]:
    t_s = round((sample.host_ns - t0_ns) * 1e-9, 6)
    if isinstance(sample, DistanceSample):
        return {"t_s": t_s, "kind": "distance", "d_mm": sample.d_mm, "seq": sample.counter}
    quality = None if math.isnan(sample.quality) else sample.quality
    return {
        "t_s": t_s,
        "kind": "pose",
        "tool": sample.tool,
        "frame": sample.counter,
        "q_wxyz": list(sample.q_wxyz) if sample.valid else None,
        "p_mm": list(sample.p_mm) if sample.valid else None,
        "valid": sample.valid,
        "status": sample.status.value,
        "quality": quality,
    }


@dataclass
class _Tally:
    """What the monitor saw: samples, faults (a run of identical ones counted, not repeated) and the end."""

    out: TextIO
    samples: int = 0
    faults: list[str] = field(default_factory=list)
    repeat_text: str = ""  # the fault being repeated, and how many times in a row
    repeat_n: int = 0
    ended: str | None = None

    def line(self, obj: dict[str, object]) -> None:
        self.out.write(json.dumps(obj, ensure_ascii=False) + "\n")

    def fault(self, exc: DeviceError) -> None:
        text = f"{type(exc).__name__}: {exc}"
        self.faults.append(text)
        if text == self.repeat_text:
            self.repeat_n += 1
            return
        self.end_repeats()
        self.repeat_text, self.repeat_n = text, 1
        self.line({"kind": "fault", "error": type(exc).__name__, "message": str(exc)})

    def end_repeats(self) -> None:
        """Close a run of identical faults: one more line with the count, if it repeated."""
        if self.repeat_n > 1:
            error, message = self.repeat_text.split(": ", 1)
            self.line(
                {
                    "kind": "fault",
                    "error": error,
                    "message": f"{message} (×{self.repeat_n})",
                    "count": self.repeat_n,
                }
            )
        self.repeat_text, self.repeat_n = "", 0


class _Listener(ReaderListener):
    def __init__(self, tally: _Tally, t0_ns: int, reader: Reconnecting, max_samples: int | None) -> None:
        self.tally, self.t0_ns, self.reader, self.max_samples = tally, t0_ns, reader, max_samples

    def on_sample(self, sample: PoseSample | DistanceSample) -> None:
        tally = self.tally
        tally.end_repeats()
        tally.line(sample_json(sample, self.t0_ns))
        tally.samples += 1
        if self.max_samples is not None and tally.samples >= self.max_samples:
            self.reader.stop.set()

    def on_fault(self, exc: DeviceError, opening: bool) -> None:
        self.tally.fault(exc)
        self.tally.out.flush()


def run_monitor(url: str, seconds: float, out: TextIO | None = None, max_samples: int | None = None) -> int:
    """Print samples for `seconds`; 0 when any arrived. A configuration error is raised after the summary."""
    # stdout is looked up at call time, so a redirected stdout is honoured.
    tally = _Tally(sys.stdout if out is None else out)
    device: Device = open_url(url)
    reader = Reconnecting(device, backoff_start_s=FAULT_PAUSE_S, backoff_max_s=FAULT_PAUSE_S)
    t0_ns = time.monotonic_ns()
    final: DeviceError | None = None
    try:
        final = reader.run(_Listener(tally, t0_ns, reader, max_samples), until_ns=t0_ns + int(seconds * 1e9))
    finally:
        device.close()
        if isinstance(final, DeviceConfigError):
            tally.fault(final)
        tally.end_repeats()
        if isinstance(final, DeviceEnded):
            tally.ended = str(final)
            tally.line({"kind": "end", "message": str(final)})
        _summary(tally, url, device, t0_ns)
    if isinstance(final, DeviceConfigError):
        raise final  # the console script names it and exits 2: a re-open would fail the same way
    return 0 if tally.samples > 0 else 1


def _summary(tally: _Tally, url: str, device: Device, t0_ns: int) -> None:
    elapsed = (time.monotonic_ns() - t0_ns) * 1e-9
    summary: dict[str, object] = {
        "kind": "summary",
        "url": url,
        "seconds": round(elapsed, 3),
        "rate_hz": round(tally.samples / elapsed, 2) if elapsed > 0 else 0.0,
        "faults": len(tally.faults),
    }
    if tally.ended is not None:
        summary["ended"] = tally.ended
    summary.update(device.stats.as_dict())
    tally.line(summary)
    tally.out.flush()
