"""Fault campaign (issue 8 §1): daemons at full rates against the emulators while faults are injected.

    .venv/bin/python -m benchmarks.soak                     # the campaign behind docs/benchmarks.md (19 min)
    .venv/bin/python -m benchmarks.soak --control           # the same run without faults, for comparison
    .venv/bin/python -m benchmarks.soak --warmup-min 0 --minutes 2 --only optical

Two daemons (`seedloc run`, each its own process, with the allocator settings of systemd/seedloc.service)
run side by side, so every transport takes faults:

  optical  NDI tracker over TCP (the emulator runs in this process; faults set while it runs: a TCP
           reset, a stalled reply, corrupted, truncated and bad-CRC replies, a lost reply) and the probe on
           emulated USB inside the daemon (faults from its URL schedule, on the scene clock: unplug and
           replug, a wedged endpoint, silence, corrupted and truncated frames).
  camera   the synthetic camera (lost, as an unplugged USB camera) and the probe over a serial pty that
           this process writes (line stalls, corrupted and truncated frames).

Each daemon also has a zenoh subscriber that stalls (its callback sleeps for a while) and a healthy one
that counts estimates. The first `--warmup-min` minutes carry no fault (the live filter's window fills to
its bound), then `--minutes` of faults of which the last `--quiet-s` seconds are quiet again; the estimate
at the end is compared with the truth, and every minute's with the same minute of a `--control` run.
After SIGTERM the recording is checked sample by sample.

Figures per daemon: exits (must be none); faults injected; recovery time of each fault (the fault over,
or the device's fault event if later, to the device's next recorded sample); the recording's accounting
(samples whose counter repeats, counter jumps with and without a gap event, outages with and without a
fault event); RSS growth from the first to the last minute after the warm-up; the healthy subscriber's
longest silence; the final error against the truth and the estimate's own r95.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path

from testkit.soak import SCENES, campaign


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=10.0, help="length of the faults' run (default 10)")
    ap.add_argument(
        "--warmup-min",
        type=float,
        default=8.0,
        help="fault-free minutes first, while the live filter's window fills (default 8)",
    )
    ap.add_argument("--quiet-s", type=float, default=60.0, help="fault-free seconds at the end (default 60)")
    ap.add_argument("--only", choices=sorted(SCENES), action="append", help="run one daemon (repeatable)")
    ap.add_argument("--pace", type=float, default=1.0, help="scale the time between faults (0.3: 3x as many)")
    ap.add_argument("--control", action="store_true", help="the same run without any fault, for comparison")
    ap.add_argument(
        "--keep", type=Path, default=None, help="folder for logs and recordings (default: a temp dir)"
    )
    args = ap.parse_args(argv)
    work = args.keep or Path(tempfile.mkdtemp(prefix="seedloc-soak-"))
    work.mkdir(parents=True, exist_ok=True)
    print(f"logs and recordings in {work}", file=sys.stderr, flush=True)
    res = campaign(
        args.minutes * 60.0,
        args.quiet_s,
        args.only or sorted(SCENES),
        work,
        lambda m: print(m, file=sys.stderr, flush=True),
        math.inf if args.control else args.pace,
        args.warmup_min * 60.0,
    )
    print(json.dumps(res, indent=2))
    ok = all(
        r["exited_during_run"] is None
        and r["recovery_s"]["unrecovered"] == 0
        and r["exit_code_at_sigterm"] == 0
        and r["repeats"] == 0
        and r["counter_jumps"] == r["jumps_with_gap_event"]
        and r["outages"] == r["outages_with_fault_event"]
        for r in res.values()
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
