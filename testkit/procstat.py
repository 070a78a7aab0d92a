"""A process's CPU time and resident memory from /proc, for benchmarks and the fault campaign."""

from __future__ import annotations

import os
from pathlib import Path


def cpu_s(pid: int) -> float:
    """utime + stime of the process, in seconds."""
    return _stat_cpu_s(Path(f"/proc/{pid}/stat"))


def thread_cpu_s(native_id: int) -> float:
    """utime + stime of one thread of this process (threading.Thread.native_id), in seconds."""
    return _stat_cpu_s(Path(f"/proc/self/task/{native_id}/stat"))


def wakeups(pid: int) -> int:
    """Voluntary context switches of all the process's threads so far: each is a sleep its thread woke from
    (a blocking read, a queue, a lock or the interpreter's lock)."""
    n = 0
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            status = (task / "status").read_text()
        except FileNotFoundError:  # a thread that ended meanwhile
            continue
        n += next(int(line.split()[1]) for line in status.splitlines() if line.startswith("voluntary_ctxt"))
    return n


def _stat_cpu_s(stat: Path) -> float:
    fields = stat.read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def rss_mb(pid: int) -> float:
    """Resident set size in MiB (NaN if /proc does not say)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def memory_mib(pid: int | str = "self") -> dict[str, float]:
    """VmRSS and its anonymous and file-backed parts (RssAnon, RssFile) in MiB, from /proc/PID/status."""
    out = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "RssAnon", "RssFile"):
            out[key] = int(value.split()[0]) / 1024
    return out
