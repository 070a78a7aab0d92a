"""Daemon benchmark (issue 7 §7, issue 16): sample read → estimate published latency, CPU and RSS over a run.

    .venv/bin/python -m benchmarks.daemon --seconds 60                   # optical: NDI 60 Hz + probe 45 Hz
    .venv/bin/python -m benchmarks.daemon --seconds 60 --probe emu       # … the probe emulated in the daemon
    .venv/bin/python -m benchmarks.daemon --seconds 60 --camera file     # camera 1280×720 @ 30 fps from a file
    .venv/bin/python -m benchmarks.daemon --seconds 60 --camera synthetic  # … rendered live (plain `--camera`)

The daemon runs as `seedloc run` in its own process against the emulators, each in a process of its own:
the NDI emulator on TCP, and the probe (`--probe serial`, the default) as a CDC-ACM serial device on a
pseudo-terminal, which the daemon reads through probe+serial:// as it would a real probe. So the daemon's
CPU is its drivers and its work, not the simulated world. `--probe emu` puts the emulated USB backend
(probe+emu://) inside the daemon instead, as the tests do, and its simulation then counts too.
The camera comes two ways:
- `file`: scenario S2 (seed 0, 1280×720, 30 fps) is first rendered once, by the same SyntheticSource that
  `camera+synthetic://` uses, into a folder of lossless PGM frames with the camera's calibration beside
  them (`--frames DIR` keeps and re-uses it: the frames of a folder written by an earlier run are not
  rendered again). The daemon reads them as `camera+file://DIR?fps=30&calib=…&epoch_ns=…`, paced in real
  time, on the probe emulator's epoch, so the frames and the distances show the same instant of the
  scene. Rendering is not counted: this is the daemon with a 720p30 camera (decoding a PGM is a read).
- `synthetic`: `camera+synthetic://` renders every frame in the daemon, so the CPU includes rendering.
Latency, two ways: inside the daemon, from the instant the driver handed over the sample that completed an
estimate to the publish call (status.latency_ms); and at a zenoh subscriber on the same box, from that
sample's own timestamp (`read_mono_s`: the NDI frame clock, the camera's capture instant, the probe's
arrival stamp) to receipt, which adds the driver's polling and the zenoh hop (CLOCK_MONOTONIC is shared
by processes); and that subscriber p99 again from 10 s into the measured window on, past the young
filter's fresh starts.
CPU is utime+stime of the daemon process and every process under it (a camera worker, if any) over the
measured window, as % of one core; RSS summed over them at the end (PSS too: shared library pages counted
once); and how often the daemon's threads woke from a sleep (voluntary context switches per second), which
on a virtual machine costs more than most of their work (benchmarks/wakeups.py). The last estimate's
distance to the scene's true seed is printed: figures of a daemon whose estimate did not converge would
mean nothing.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import platform
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from seedloc.service.demo import free_port
from seedloc.service.watch import client_config
from testkit.config import TIP_IN_MARKER_MM, unit_allocator_env, write_daemon_config
from testkit.processes import ndi_emulator, probe_emulator, spawn_daemon, wait_ready
from testkit.procstat import cpu_s, rss_mb, wakeups

SCENE_SEED = 0
WIDTH, HEIGHT, FPS = 1280, 720, 30.0
WARMUP_S = 5.0
START_S = 3.0  # from the epoch's choice to scene time 0: the daemon is up and its devices are open by then


def machine() -> str:
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    return f"{platform.platform()}, Python {platform.python_version()}, {os.cpu_count()} CPUs, load average {load}"


def family(pid: int) -> list[int]:
    """pid and every process under it (a camera worker, its own helpers)."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        for task in Path(f"/proc/{p}/task").glob("*/children"):
            with contextlib.suppress(OSError):  # the process ended meanwhile
                todo.extend(int(c) for c in task.read_text().split())
    return out


def cpus(pids: list[int]) -> dict[int, float]:
    """CPU seconds of each process that is still there."""
    out = {}
    for p in pids:
        with contextlib.suppress(OSError):
            out[p] = cpu_s(p)
    return out


def role(pid: int, daemon: int) -> str:
    """What a process under the daemon is, for the breakdown."""
    if pid == daemon:
        return "daemon"
    try:
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        ppid = int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
    except (OSError, ValueError):
        return "?"
    if "resource_tracker" in cmd:
        return "resource tracker"
    if "forkserver" in cmd:
        return "fork server" if ppid == daemon else "camera worker"
    return cmd[:60]


def pss_mb(pid: int) -> float:
    """Proportional set size in MiB (shared pages divided among their users; NaN if /proc does not say)."""
    try:
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
            if line.startswith("Pss:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


def render_frames(folder: Path, seconds: float) -> tuple[Path, int, bool]:
    """Render S2 into folder/frame_NNNNN.pgm (lossless) with folder/cam.yaml, unless a complete earlier
    rendering is there. Returns (calibration, frames, whether the file covers the whole scene: then it
    loops with the scene, as the emulators do)."""
    import cv2

    from seedloc.drivers.base import open_url
    from seedloc.drivers.camera.source import CameraDevice, SyntheticSource

    url = (
        f"camera+synthetic://?scene=S2&seed={SCENE_SEED}&width={WIDTH}&height={HEIGHT}&fps={FPS:g}&pace=fast"
    )
    dev = open_url(url)
    assert isinstance(dev, CameraDevice) and isinstance(dev.source, SyntheticSource)
    src = dev.source
    scene_frames = round(src.scene.motion.duration_s * FPS)
    n = min(scene_frames, math.ceil((seconds + WARMUP_S + START_S + 10.0) * FPS))
    calib, stamp = folder / "cam.yaml", folder / "rendered.json"
    want = {"url": url, "frames": n}
    if stamp.exists() and json.loads(stamp.read_text()) == want:
        print(f"frames: {n} in {folder}, rendered earlier", file=sys.stderr)
        return calib, n, n == scene_frames
    folder.mkdir(parents=True, exist_ok=True)
    for old in folder.glob("frame_*.pgm"):
        old.unlink()
    assert src.camera is not None
    src.camera.save_opencv(calib)
    t0 = time.perf_counter()
    src.open()
    try:
        for k in range(n):
            frame = src.grab(0.0)
            assert frame is not None and frame.index == k
            if not cv2.imwrite(str(folder / f"frame_{k:05d}.pgm"), frame.gray):
                raise SystemExit(f"could not write {folder}")
    finally:
        src.close()
    stamp.write_text(json.dumps(want))
    print(
        f"frames: rendered {n} ({n / FPS:.0f} s of S2) into {folder} in {time.perf_counter() - t0:.0f} s",
        file=sys.stderr,
    )
    return calib, n, n == scene_frames


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--seconds", type=float, default=60.0, help=f"measured window, after {WARMUP_S:g} s of warm-up"
    )
    ap.add_argument(
        "--camera",
        nargs="?",
        const="synthetic",
        choices=("file", "synthetic"),
        help="camera configuration instead of the NDI tracker: 'file' reads pre-rendered frames (rendering "
        "not counted), 'synthetic' (the default of a bare --camera) renders them in the daemon",
    )
    ap.add_argument(
        "--frames",
        type=Path,
        help="with --camera file: the folder for the rendered frames, kept "
        "and re-used by later runs (default: a temporary folder, removed at the end)",
    )
    ap.add_argument(
        "--probe",
        choices=("serial", "emu"),
        default="serial",
        help="'serial' (default): the probe emulator in a process of its own on a pseudo-terminal, read "
        "through probe+serial://; 'emu': the emulated USB backend inside the daemon (probe+emu://), its "
        "simulation counted in the daemon's CPU",
    )
    ap.add_argument(
        "--unit-env",
        action="store_true",
        help="run the daemon with the systemd unit's allocator "
        "settings (the MALLOC_* of systemd/seedloc.service), as deployed; without it, glibc's defaults",
    )
    ap.add_argument(
        "--keep",
        action="store_true",
        help="keep the run's folder (config, daemon log, recording) and print its path; without it the "
        "folder is removed at the end, unless the run failed",
    )
    return ap


@dataclass
class Setup:
    """What a run is: its folder, config, ports, scene, the scene's epoch (monotonic ns) and the frames."""

    work: Path
    cfg: Path  # written by _run, once the probe emulator has said where it is
    pose: dict[str, str]  # the pose device's entry of the config's [devices]
    noise: str
    zport: int
    ndi_port: int
    scene: str
    epoch: int
    frames_dir: Path | None


def _setup(args: argparse.Namespace) -> Setup:
    """The run's folder and daemon config: the NDI emulator's tracker or the camera, and the probe; with
    --camera file, the frames rendered first (before the epoch is chosen: rendering takes a while)."""
    work = Path(tempfile.mkdtemp(prefix="seedloc-bench-"))
    zport, ndi_port = free_port(), free_port()
    scene = "S2" if args.camera else "S1"
    frames_dir = None
    if args.camera == "file":
        frames_dir = args.frames if args.frames is not None else work / "frames"
        calib, _n, whole = render_frames(frames_dir, args.seconds)
    epoch = time.monotonic_ns() + round(START_S * 1e9)
    if args.camera == "file":
        assert frames_dir is not None
        pose = {
            "camera": f"camera+file://{frames_dir.resolve()}?fps={FPS:g}&calib={calib.resolve()}"
            f"&epoch_ns={epoch}&loop={int(whole)}"
        }
        noise = "camera"
    elif args.camera == "synthetic":
        pose = {
            "camera": f"camera+synthetic://?scene={scene}&seed={SCENE_SEED}&epoch_ns={epoch}&width={WIDTH}"
            f"&height={HEIGHT}&fps={FPS:g}"
        }
        noise = "camera"
    else:
        pose = {"tracker": f"ndi+socket://127.0.0.1:{ndi_port}"}
        noise = "optical"
    return Setup(work, work / "bench.toml", pose, noise, zport, ndi_port, scene, epoch, frames_dir)


def _write_config(setup: Setup, probe_url: str) -> None:
    write_daemon_config(
        setup.cfg,
        node="bench",
        zenoh={"listen": [f"tcp/127.0.0.1:{setup.zport}"]},
        devices={**setup.pose, "probe": probe_url},
        estimator={"tip_mm": TIP_IN_MARKER_MM, "tracker_noise": setup.noise},
        recording={"dir": setup.work},
    )


@dataclass
class Window:
    """The measured window: receipt latencies (s; `steady` from 10 s on), the samples' own stamps
    (read_mono_s), the last estimate, CPU s per process at both ends, the daemon's status after it and
    each process's (role, RSS MiB, PSS MiB) at the end."""

    lat: list[float]
    steady: list[float]
    read_s: list[float]
    last: dict[str, object]
    cpu0: dict[int, float]
    cpu1: dict[int, float]
    t0: float
    t1: float
    st: dict[str, Any]
    procs_end: dict[int, tuple[str, float, float]]
    daemon_wakeups: int  # voluntary context switches of the daemon's threads in the window


def _measure(d: subprocess.Popen[bytes], setup: Setup, seconds: float) -> Window:
    """Subscribe to the daemon's estimates, wait out the warm-up and measure for `seconds`."""
    with zenoh.open(client_config([f"tcp/127.0.0.1:{setup.zport}"])) as s:
        sub = s.declare_subscriber("seedloc/bench/seed", zenoh.handlers.FifoChannel(100_000))
        time.sleep(max(0.0, (setup.epoch - time.monotonic_ns()) * 1e-9) + WARMUP_S)  # connect, first anchors
        while sub.try_recv() is not None:
            pass
        pids = family(d.pid)
        cpu0, t0, wake0 = cpus(pids), time.monotonic(), wakeups(d.pid)
        lat, steady, read_s = [], [], []
        last: dict[str, object] = {}
        while time.monotonic() - t0 < seconds:
            x = sub.recv()
            now = time.monotonic()
            last = json.loads(x.payload.to_string())
            read_s.append(float(last["read_mono_s"]))  # type: ignore[arg-type]
            lat.append(now - read_s[-1])
            if now - t0 > 10.0:  # past the first anchors' fresh starts (the first ~300 pairs)
                steady.append(lat[-1])
        cpu1, t1, wake1 = cpus(pids), time.monotonic(), wakeups(d.pid)
        st = json.loads(next(iter(s.get("seedloc/bench/cmd/status", timeout=5))).ok.payload.to_string())
        procs_end = {p: (role(p, d.pid), rss_mb(p), pss_mb(p)) for p in family(d.pid)}
    return Window(lat, steady, read_s, last, cpu0, cpu1, t0, t1, st, procs_end, wake1 - wake0)


def _run(args: argparse.Namespace, setup: Setup) -> Window:
    """The NDI emulator (without a camera), the probe emulator (with --probe serial) and the daemon as
    processes, measured, then stopped."""
    procs = []
    try:
        if not args.camera:
            procs.append(ndi_emulator(setup.ndi_port, setup.scene, setup.epoch, subprocess.DEVNULL))
            time.sleep(1.0)
        if args.probe == "serial":
            probe, probe_url = probe_emulator(setup.scene, SCENE_SEED, setup.epoch, setup.work / "probe.log")
            procs.append(probe)
        else:
            probe_url = f"probe+emu://?scene={setup.scene}&seed={SCENE_SEED}&epoch_ns={setup.epoch}"
        _write_config(setup, probe_url)
        env = {**os.environ, **(unit_allocator_env() if args.unit_env else {})}
        d = spawn_daemon(setup.cfg, setup.work, setup.work / "daemon.log", env=env)
        procs.append(d)
        wait_ready(d, setup.work / "daemon.log")
        print(f"daemon pid {d.pid}", file=sys.stderr, flush=True)
        return _measure(d, setup, args.seconds)
    finally:
        for p in reversed(procs):
            p.send_signal(signal.SIGTERM)
        for p in procs:
            p.wait(15)
            if p.stdout is not None:
                p.stdout.close()


def _print_processes(w: Window) -> tuple[float, float]:
    """Each process's CPU %, RSS and PSS, and their sum; returns (CPU % of all, RSS MiB of all)."""
    both = w.cpu0.keys() & w.cpu1.keys()  # a process that ended inside the window is not counted
    c0, c1 = sum(w.cpu0[p] for p in both), sum(w.cpu1[p] for p in both)
    rss = sum(r for _, r, _ in w.procs_end.values())
    for p, (name, r, ps) in w.procs_end.items():
        busy = 100 * (w.cpu1[p] - w.cpu0[p]) / (w.t1 - w.t0) if p in w.cpu0 and p in w.cpu1 else math.nan
        print(f"  pid {p} {name}: CPU {busy:.1f} %, RSS {r:.0f} MB, PSS {ps:.0f} MB", file=sys.stderr)
    cpu_pct = 100 * (c1 - c0) / (w.t1 - w.t0)
    print(
        f"  all {len(w.procs_end)}: CPU {cpu_pct:.1f} %, RSS {rss:.0f} MB, "
        f"PSS {sum(ps for _, _, ps in w.procs_end.values()):.0f} MB",
        file=sys.stderr,
    )
    # What the CPU is mostly made of on a virtual machine (benchmarks/wakeups.py): how often threads sleep.
    print(
        f"  daemon wake-ups: {w.daemon_wakeups / (w.t1 - w.t0):.0f}/s (its threads' voluntary context switches)",
        file=sys.stderr,
    )
    return cpu_pct, rss


def _print_pipeline_alone(work: Path, seconds: float) -> None:
    """The pipeline alone: replay the session's recording (the same Pipeline, no devices, no zenoh)."""
    from seedloc.service.replay import replay_file

    rec = next((work / "recordings").glob("*.mcap"))
    r0 = time.perf_counter()
    replay_file(rec)
    print(
        f"pipeline alone (replay of {rec.name}, reading the file included): {time.perf_counter() - r0:.2f} s "
        f"for a session of about {seconds + WARMUP_S:.0f} s",
        file=sys.stderr,
    )


def _print_by_completing_sample(w: Window, epoch: int) -> None:
    """Which sample completed each estimate: a frame's capture instant lies on the camera's grid
    (epoch + k / fps, to the nanosecond), a distance's arrival stamp does not."""
    lat_ms = np.asarray(w.lat) * 1e3
    phase_ns = np.mod(np.round(np.asarray(w.read_s) * 1e9) - epoch, 1e9 / FPS)
    by_frame = np.minimum(phase_ns, 1e9 / FPS - phase_ns) < 2_000.0
    for what, sel in (("a camera frame", by_frame), ("a distance", ~by_frame)):
        if sel.any():
            p50, p99 = np.percentile(lat_ms[sel], [50, 99])
            print(
                f"  estimates completed by {what}: {sel.sum()}, sample → subscriber p50 {p50:.2f} / "
                f"p99 {p99:.2f} ms",
                file=sys.stderr,
            )


def _print_last_estimate(last: dict[str, object], scene: str, load0: float) -> None:
    from seedloc.drivers.scene import scenario

    truth = np.asarray(scenario(scene, SCENE_SEED).seed_mm)
    est = np.asarray(last.get("position_mm", [math.nan] * 3), dtype=float)
    print(
        f"last estimate: {last.get('state')}, r95 {float(last.get('r95_mm', math.nan)):.3f} mm, "  # type: ignore[arg-type]
        f"{np.linalg.norm(est - truth):.3f} mm from the true seed; "
        f"load average {load0:.2f} at the start, "
        f"{os.getloadavg()[0]:.2f} at the end",
        file=sys.stderr,
    )


def main(argv: list[str] | None = None) -> int:
    ap = _parser()
    args = ap.parse_args(argv)
    if args.frames is not None and args.camera != "file":
        ap.error("--frames goes with --camera file")
    print(f"machine: {machine()}", file=sys.stderr)
    if args.unit_env:
        print(
            f"daemon environment: {' '.join(f'{k}={v}' for k, v in unit_allocator_env().items())}",
            file=sys.stderr,
        )
    setup = _setup(args)
    try:
        _run_and_report(args, setup)
    except BaseException:
        print(f"the run failed; its folder (config, logs, recording) is kept: {setup.work}", file=sys.stderr)
        raise
    if args.keep:
        print(f"the run's folder (config, logs, recording): {setup.work}", file=sys.stderr)
    else:
        shutil.rmtree(setup.work, ignore_errors=True)
    return 0


def _run_and_report(args: argparse.Namespace, setup: Setup) -> None:
    """Run the daemon, measure it and print every figure; the table row last."""
    load0 = os.getloadavg()[0]
    w = _run(args, setup)
    lat_ms = np.asarray(w.lat) * 1e3
    cpu_pct, rss = _print_processes(w)
    _print_pipeline_alone(setup.work, args.seconds)
    if args.camera:
        _print_by_completing_sample(w, setup.epoch)
    _print_last_estimate(w.last, setup.scene, load0)
    if setup.frames_dir is not None and args.frames is None:
        shutil.rmtree(setup.frames_dir, ignore_errors=True)
    label = {"file": "camera 1280×720 @ 30 fps, file", "synthetic": "camera 1280×720 @ 30 fps, rendered live"}
    st, rate = w.st, len(w.lat) / (w.t1 - w.t0)
    print(
        f"| {label.get(args.camera or '', 'optical (NDI 60 Hz)')} + probe 45 Hz ({args.probe}) | "
        f"{args.seconds:.0f} s | "
        f"{st['latency_ms']['p50']:.2f} / {st['latency_ms']['p99']:.2f} | {np.percentile(lat_ms, 50):.2f} / "
        f"{np.percentile(lat_ms, 99):.2f} | {np.percentile(np.asarray(w.steady) * 1e3, 99):.2f} | {rate:.1f} | "
        f"{cpu_pct:.1f} % | {rss:.0f} MB | {st['dropped_samples']} |"
    )


if __name__ == "__main__":
    sys.exit(main())
