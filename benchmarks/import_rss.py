"""The optical daemon's import floor: resident memory each library adds as `seedloc run` imports it.

    .venv/bin/python -m benchmarks.import_rss

Imports, in one fresh process and in this order, what the daemon's module imports (numpy, the scipy
subpackages that filterpy's EKF module pulls in through filterpy.stats → scipy.stats, filterpy, zenoh, MCAP,
then seedloc's daemon itself), and prints VmRSS after each with its anonymous and file-backed parts from
/proc/self/status. So the table says how much of the daemon's RSS is there before it does any work, and
which import brings it. The file-backed part depends on what the page cache holds of each shared library:
compare side by side on one machine. The figures are in docs/benchmarks.md.
"""

from __future__ import annotations

import importlib
import sys

from testkit.procstat import memory_mib

# The order matters only for attribution: each row is what that import adds to the ones above it.
MODULES = (
    "numpy",
    "scipy.linalg",
    "scipy.special",
    "scipy.sparse",
    "scipy.optimize",
    "scipy.integrate",
    "scipy.interpolate",
    "scipy.stats",
    "filterpy.kalman",
    "zenoh",
    "mcap.writer",
    "seedloc.service.daemon",
)


def main() -> int:
    if any(m in sys.modules for m in MODULES):
        raise SystemExit("run this in a fresh interpreter: python -m benchmarks.import_rss")
    print("| import | + RSS MiB | + anonymous | + file-backed | RSS after |")
    print("|---|---|---|---|---|")
    before = memory_mib()
    print(f"| (interpreter) | | | | {before['VmRSS']:.1f} |")
    for name in MODULES:
        importlib.import_module(name)
        now = memory_mib()
        d = {k: now[k] - before[k] for k in now}
        print(f"| {name} | {d['VmRSS']:.1f} | {d['RssAnon']:.1f} | {d['RssFile']:.1f} | {now['VmRSS']:.1f} |")
        before = now
    return 0


if __name__ == "__main__":
    sys.exit(main())
