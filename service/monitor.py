"""`seedloc monitor URL`: open one device, print its samples as JSON lines, then a summary."""

from __future__ import annotations

import json
import math
import sys
import time
from typing import TextIO

from seedloc.drivers.base import Device, DeviceError, open_url
from seedloc.estimator.samples import DistanceSample, PoseSample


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


def run_monitor(url: str, seconds: float, out: TextIO | None = None, max_samples: int | None = None) -> int:
    """Print samples for `seconds`; device faults are printed and counted, and the device re-opened."""
    out = sys.stdout if out is None else out  # looked up at call time, so redirected stdout is honoured
    device: Device = open_url(url)
    t0_ns = time.monotonic_ns()
    deadline = t0_ns + int(seconds * 1e9)
    n = 0
    faults: list[str] = []
    try:
        while time.monotonic_ns() < deadline and (max_samples is None or n < max_samples):
            try:
                if not device.is_open:
                    device.open()
                for s in device.read(0.1):
                    out.write(json.dumps(sample_json(s, t0_ns)) + "\n")
                    n += 1
            except DeviceError as exc:
                faults.append(f"{type(exc).__name__}: {exc}")
                out.write(
                    json.dumps({"kind": "fault", "error": type(exc).__name__, "message": str(exc)}) + "\n"
                )
                device.close()
                device.stats.reconnects += 1
                time.sleep(0.2)
            out.flush()
    finally:
        device.close()
    elapsed = (time.monotonic_ns() - t0_ns) * 1e-9
    summary: dict[str, object] = {
        "kind": "summary",
        "url": url,
        "seconds": round(elapsed, 3),
        "rate_hz": round(n / elapsed, 2) if elapsed > 0 else 0.0,
        "faults": len(faults),
    }
    summary.update(device.stats.as_dict())
    out.write(json.dumps(summary) + "\n")
    out.flush()
    return 0 if n > 0 else 1
