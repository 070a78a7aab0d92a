"""What a wake-up costs on this box: the same Python work, done in a burst or once per wake-up at a real rate.

    .venv/bin/python -m benchmarks.wakeups [--items 3000] [--rate 105]

The daemon's threads wake once per sample (105 a second: NDI 60 Hz + probe 45 Hz) and do a few hundred
microseconds of Python and numpy each time. This measures, without any of seedloc, how much CPU one fixed
work item costs (a few small numpy products, a norm, a JSON encoding: the shape of the fast path's work):

- burst: a producer thread puts the items on a queue as fast as it can, a consumer thread does them;
- handoff: the producer puts one item every 1/rate s, the consumer does it (the daemon's reader → pipeline
  thread);
- alone: one thread sleeps until the next 1/rate tick, then does the item itself (no queue, no second
  thread): what any design pays that wakes this often.

CPU is the working thread's user and system time (getrusage RUSAGE_THREAD), per item. Where `handoff` and
`alone` cost several times `burst` in *user* time, the extra is the processor resuming cold after each
sleep, not the kernel's futex or scheduler work, and only fewer wake-ups take it back. Prints the machine
and its load with a markdown table; nothing is asserted anywhere.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import queue
import resource
import sys
import threading
import time
from collections.abc import Callable

import numpy as np


def work() -> str:
    """One fixed item: the size of a fast-path sample's own work (about 100 µs warm on the 2-core box)."""
    r = np.eye(3)
    v = np.array([1.0, 2.0, 3.0])
    for _ in range(12):
        b = r @ v
        c = np.outer(b, b) / np.linalg.norm(b)
    return json.dumps({"schema": "x/1", "t": time.time(), "p": b.tolist(), "c": c.tolist()})


def _thread_rusage() -> tuple[float, float]:
    ru = resource.getrusage(resource.RUSAGE_THREAD)
    return ru.ru_utime, ru.ru_stime


def _consume(q: queue.Queue[int | None], out: dict[str, float]) -> None:
    u0, s0 = _thread_rusage()
    n = 0
    while q.get() is not None:
        work()
        n += 1
    u1, s1 = _thread_rusage()
    out.update(user_s=u1 - u0, sys_s=s1 - s0, n=n)


def _with_consumer(feed: Callable[[queue.Queue[int | None]], None]) -> dict[str, float]:
    q: queue.Queue[int | None] = queue.Queue()
    out: dict[str, float] = {}
    th = threading.Thread(target=_consume, args=(q, out), name="consumer")
    th.start()
    try:
        feed(q)
    finally:
        q.put(None)
        th.join()
    return out


def burst(items: int, rate_hz: float) -> dict[str, float]:
    del rate_hz

    def feed(q: queue.Queue[int | None]) -> None:
        for i in range(items):
            q.put(i)

    return _with_consumer(feed)


def handoff(items: int, rate_hz: float) -> dict[str, float]:
    def feed(q: queue.Queue[int | None]) -> None:
        next_t = time.monotonic()
        for i in range(items):
            next_t += 1.0 / rate_hz
            time.sleep(max(0.0, next_t - time.monotonic()))
            q.put(i)

    return _with_consumer(feed)


def alone(items: int, rate_hz: float) -> dict[str, float]:
    u0, s0 = _thread_rusage()
    next_t = time.monotonic()
    for _ in range(items):
        next_t += 1.0 / rate_hz
        time.sleep(max(0.0, next_t - time.monotonic()))
        work()
    u1, s1 = _thread_rusage()
    return {"user_s": u1 - u0, "sys_s": s1 - s0, "n": items}


MODES = {"burst": burst, "handoff": handoff, "alone": alone}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--items", type=int, default=3000, help="work items per mode and round (default 3000)")
    ap.add_argument("--rate", type=float, default=105.0, help="wake-ups a second when paced (default 105)")
    ap.add_argument(
        "--rounds", type=int, default=2, help="each mode this many times, interleaved (default 2)"
    )
    args = ap.parse_args(argv)
    if args.items < 1 or args.rate <= 0 or args.rounds < 1:
        ap.error("--items, --rate and --rounds must be positive")
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    print(
        f"machine: {platform.platform()}, Python {platform.python_version()}, {os.cpu_count()} CPUs, "
        f"load average {load}",
        flush=True,
    )
    work()  # imports and first-call set-up out of the figures
    print(f"| mode | items | user µs / item | sys µs / item | CPU at {args.rate:g} / s |")
    print("|---|---|---|---|---|")
    for _ in range(args.rounds):
        for name, mode in MODES.items():
            r = mode(args.items, args.rate)
            user_us, sys_us = 1e6 * r["user_s"] / r["n"], 1e6 * r["sys_s"] / r["n"]
            share = (user_us + sys_us) * 1e-6 * args.rate * 100
            print(f"| {name} | {int(r['n'])} | {user_us:.0f} | {sys_us:.0f} | {share:.1f} % |", flush=True)
    print(f"load average {', '.join(f'{x:.2f}' for x in os.getloadavg())} at the end")
    return 0


if __name__ == "__main__":
    sys.exit(main())
