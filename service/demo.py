"""`seedloc demo`: the whole system on emulated devices, as a user would run it.

It starts the NDI emulator (a separate process on TCP, as a Vega on the network would be), writes a
config whose probe is the emulated USB device, starts `seedloc run` on it and `seedloc ui` (the cart's
page, on 127.0.0.1:8080 when that port is free), and then acts as an operator
over zenoh: tip calibration (Protocol 2: around the seed above, then flipped below), then localisation,
showing the live estimate against the emulated truth. Its zenoh endpoint is tcp/127.0.0.1:7447 (zenoh's
usual port, where the README's client and `seedloc watch` connect), another free port when that one is
taken; it prints which. Every process it starts, it stops, also when the demo is stopped by a signal; on
Linux the kernel stops them if the demo is killed outright. Its temporary folder goes too, unless --keep.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from seedloc.drivers.scene import scenario
from seedloc.service.errors import UserError
from seedloc.service.watch import View, client_config, render, watch_loop

IGTL_PORT = 18944
ZENOH_PORT = 7447  # zenoh's usual port: the README's client and `seedloc watch` connect there by default
UI_PORT = 8080  # the page's usual address; another free port when something already listens there


def _port_free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def command(
    session: zenoh.Session,
    node: str,
    verb: str,
    payload: dict[str, Any] | None = None,
    timeout_s: float = 60.0,
) -> dict[str, Any]:
    """Send cmd/<verb>; return the JSON reply or raise UserError with the daemon's error text."""
    replies = list(
        session.get(f"seedloc/{node}/cmd/{verb}", payload=json.dumps(payload or {}), timeout=timeout_s)
    )
    if not replies:
        raise UserError(f"no reply to cmd/{verb}: is the daemon running?")
    r = replies[0]
    if r.ok is None:
        text = r.err.payload.to_string() if r.err is not None else "{}"
        raise UserError(f"cmd/{verb} refused: {json.loads(text).get('error')}")
    reply: dict[str, Any] = json.loads(r.ok.payload.to_string())
    return reply


def add_demo_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--headless", action="store_true", help="no live view: progress lines and a JSON summary")
    p.add_argument(
        "--duration",
        type=float,
        default=70.0,
        help="seconds in all: ~55 %% tip calibration, then localisation",
    )
    p.add_argument("--seed-at", default=None, help="place the emulated seed at X,Y,Z mm in the tracker frame")
    p.add_argument(
        "--zenoh-port",
        type=int,
        default=ZENOH_PORT,
        help=f"the daemon's zenoh port on 127.0.0.1 (default {ZENOH_PORT}, where the README's client and "
        "`seedloc watch` connect; another free one, said so, when it is taken)",
    )
    p.add_argument(
        "--keep",
        action="store_true",
        help="keep the demo's folder (config, logs, recording, calibration) and print its path; without it "
        "the folder is removed at exit unless the demo failed",
    )


def pick_port(wanted: int, what: str, say: Callable[[str], None]) -> int:
    """`wanted` when nothing listens on 127.0.0.1:wanted, else a free port, saying so."""
    if _port_free(wanted):
        return wanted
    port = free_port()
    say(f"{what} port 127.0.0.1:{wanted} is taken (another seedloc or zenoh router?); using {port} instead")
    return port


def run_demo(args: argparse.Namespace) -> int:
    if args.duration < 20:
        raise UserError(
            "--duration must be at least 20 s (tip calibration needs the probe to go round the seed)"
        )
    if not 1 <= args.zenoh_port <= 65535:
        raise UserError(f"--zenoh-port must be 1..65535, got {args.zenoh_port}")
    scene_name = "demo" if args.seed_at is None else f"demo:{args.seed_at}"
    try:
        scene = scenario(scene_name, 0)
    except KeyError as exc:
        raise UserError(f"--seed-at: {exc.args[0]}") from None
    say = (
        (lambda m: print(m, flush=True))
        if args.headless
        else (lambda m: print(m, file=sys.stderr, flush=True))
    )
    ports = {"zenoh": pick_port(args.zenoh_port, "zenoh", say), "ndi": free_port()}
    ports["igtl"] = IGTL_PORT if _port_free(IGTL_PORT) else free_port()  # Slicer's default, unless taken
    work = Path(tempfile.mkdtemp(prefix="seedloc-demo-"))
    summary: dict[str, Any] = {"work_dir": str(work)}
    previous = {sig: signal.signal(sig, _exit_on_signal) for sig in STOP_SIGNALS}
    failed = True  # until the demo ends well, or is stopped by a signal: then the folder has the logs
    try:
        code = _run(args, scene_name, scene, work, ports, summary, say)
        failed = code != 0
    except SystemExit:
        failed = False
        raise
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        _tidy(work, args.keep, failed, summary, say)
    if args.headless:
        print(json.dumps(summary, indent=2))
    return code


STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)


def _exit_on_signal(signum: int, _frame: object) -> None:
    """Leave through the `finally` blocks (children stopped, folder tidied); a second signal is ignored so
    that the clean-up runs to its end."""
    for sig in STOP_SIGNALS:
        signal.signal(sig, signal.SIG_IGN)
    raise SystemExit(128 + signum)


def _tidy(work: Path, keep: bool, failed: bool, summary: dict[str, Any], say: Callable[[str], None]) -> None:
    if keep or failed:
        say(f"{'the demo failed; ' if failed and not keep else ''}its folder is kept: {work}")
        return
    shutil.rmtree(work, ignore_errors=True)
    summary["work_dir"] = None
    summary["recording"] = None


def _write_config(work: Path, scene_name: str, scene: Any, ports: dict[str, int], epoch_ns: int) -> Path:
    cfg_path = work / "seedloc.toml"
    cfg_path.write_text(
        f"""# written by seedloc demo
[node]
name = "demo"
[zenoh]
listen = ["tcp/127.0.0.1:{ports["zenoh"]}"]
[devices]
tracker = "ndi+socket://127.0.0.1:{ports["ndi"]}?tools=probe,pointer"
probe = "probe+emu://?scene={scene_name}&seed=0&epoch_ns={epoch_ns}"
[estimator]
tip_file = "{work / "tip.json"}"
[navigation]
tools = ["pointer"]
[navigation.pointer]
tip_mm = {list(scene.pointer_tip_in_marker_mm)}
[recording]
dir = "{work}"
[openigtlink]
listen = "127.0.0.1:{ports["igtl"]}"
"""
    )
    return cfg_path


def _run(
    args: argparse.Namespace,
    scene_name: str,
    scene: Any,
    work: Path,
    ports: dict[str, int],
    summary: dict[str, Any],
    say: Callable[[str], None],
) -> int:
    """Start the emulator, the daemon and the page, operate over zenoh, stop them all; the exit code."""
    epoch_ns = time.monotonic_ns() + 3_000_000_000  # scene time 0 once everything is up
    cfg_path = _write_config(work, scene_name, scene, ports, epoch_ns)
    summary.update(truth_seed_mm=scene.seed_mm.tolist(), truth_tip_mm=list(scene.tip_in_marker_mm))
    procs: list[subprocess.Popen[bytes]] = []
    try:
        _start(procs, work, cfg_path, scene_name, ports, epoch_ns, summary, say)
        endpoint = f"tcp/127.0.0.1:{ports['zenoh']}"
        with zenoh.open(client_config([endpoint])) as session:
            _operate(session, args, scene, epoch_ns, summary, say)
    finally:
        _stop_all(procs)
        summary["daemon_exit"] = procs[1].returncode if len(procs) > 1 else None
        summary["ui_exit"] = procs[2].returncode if len(procs) > 2 else None
    return 0 if summary.get("error_mm", np.inf) < 1.0 and summary.get("daemon_exit") == 0 else 1


def _start(
    procs: list[subprocess.Popen[bytes]],
    work: Path,
    cfg_path: Path,
    scene_name: str,
    ports: dict[str, int],
    epoch_ns: int,
    summary: dict[str, Any],
    say: Callable[[str], None],
) -> None:
    """The NDI emulator, the daemon and the page, in `procs` as they start (so that all are stopped)."""
    zenoh_at = f"tcp/127.0.0.1:{ports['zenoh']}"
    ndi_at = f"127.0.0.1:{ports['ndi']}"
    emulator = ["emulate", "ndi", "--listen", ndi_at, "--scene", scene_name, "--epoch-ns", str(epoch_ns)]
    _wait_listening(ports["ndi"], _spawn(procs, emulator, work / "ndi.log", subprocess.DEVNULL))
    daemon = _spawn(procs, ["run", "--config", str(cfg_path), "--state-dir", str(work)], work / "daemon.log")
    ready = _first_line(daemon)
    if not ready:
        raise UserError(f"the daemon did not start; see {work / 'daemon.log'}")
    summary.update(recording=json.loads(ready).get("recording"), zenoh=zenoh_at, seed_key="seedloc/demo/seed")
    say(f"daemon up (NDI emulator on {ndi_at}); folder {work}")
    say(
        f"zenoh: connect to {zenoh_at}; the estimate is published on seedloc/demo/seed (the README's client "
        f"subscribes to seedloc/*/seed; or: seedloc watch --node demo --connect {zenoh_at})"
    )
    say(f"OpenIGTLink for 3D Slicer on 127.0.0.1:{ports['igtl']} (docs/slicer.md)")
    summary["openigtlink"] = f"127.0.0.1:{ports['igtl']}"
    ui_port = UI_PORT if _port_free(UI_PORT) else free_port()
    page = ["ui", "--node", "demo", "--connect", zenoh_at, "--listen", f"127.0.0.1:{ui_port}"]
    ui_ready = _first_line(_spawn(procs, page, work / "ui.log"))
    if ui_ready:
        summary["ui"] = json.loads(ui_ready)["ui"]
        say(f"the cart's page: {summary['ui']} (open it in a browser; it follows the demo live)")
    else:  # the demo goes on without it
        say(f"the page did not start; see {work / 'ui.log'}")


def _spawn(
    procs: list[subprocess.Popen[bytes]], words: list[str], log_path: Path, stdout: int = subprocess.PIPE
) -> subprocess.Popen[bytes]:
    """`seedloc WORDS` as a child that ends with this process, its stderr in log_path; appended to procs."""
    with open(log_path, "wb") as log_file:  # the child holds its own copy of the descriptor
        procs.append(
            subprocess.Popen(
                [sys.executable, "-c", _CHILD_MAIN, str(os.getpid()), *words],
                stdout=stdout,
                stderr=log_file,
                env=dict(os.environ, NO_COLOR="1"),
            )
        )
    return procs[-1]


def _first_line(proc: subprocess.Popen[bytes]) -> bytes:
    """The first line the child writes on stdout (its ready line), b"" when it ends without one."""
    assert proc.stdout is not None
    return proc.stdout.readline()


def _operate(
    session: zenoh.Session,
    args: argparse.Namespace,
    scene: Any,
    epoch_ns: int,
    summary: dict[str, Any],
    say: Callable[[str], None],
) -> None:
    """The operator: tip calibration, then localisation, against the emulated truth."""
    truth = scene.seed_mm
    view = View(session, "demo")
    _wait_until_streaming(session, epoch_ns)
    t1 = 0.55 * args.duration
    t2 = args.duration - t1
    say(f"phase 1: tip calibration for {t1:.0f} s — the emulated surgeon circles the seed above, then below")
    command(session, "demo", "start", {"mode": "tip-calibration"})
    # The live view clears the screen: its title keeps where to connect in sight.
    page = f" · page {summary['ui']}" if "ui" in summary else ""
    page += f" · zenoh {summary['zenoh']}"
    _show(view, t1, truth, "tip calibration: collecting" + page, args.headless)
    say("solving the tip (seed, tip and time offset together)...")
    cal = command(session, "demo", "calibrate-tip", timeout_s=120.0)["calibration"]
    tip_err = float(np.linalg.norm(np.asarray(cal["tip_mm"]) - np.asarray(scene.tip_in_marker_mm)))
    summary.update(tip_mm=cal["tip_mm"], tip_error_mm=tip_err, time_offset_s=cal["time_offset_s"])
    say(
        f"tip {np.round(cal['tip_mm'], 3).tolist()} mm (error {tip_err:.3f} mm), τ {1e3 * cal['time_offset_s']:.1f} ms"
    )
    say(f"phase 2: localisation for {t2:.0f} s")
    t_start = time.monotonic()
    command(session, "demo", "start", {"mode": "localize"})
    first_ready = _show(view, t2, truth, "localising" + page, args.headless, t_start)
    est = command(session, "demo", "estimate")
    err = float(np.linalg.norm(np.asarray(est["position_mm"]) - truth))
    summary.update(
        seed_mm=est["position_mm"],
        error_mm=err,
        r95_mm=est["r95_mm"],
        state=est["state"],
        stop_ready=est["stop_ready"],
        stop_ready_after_s=first_ready,
        n_used=est["n_used"],
    )
    view.pump()
    pointer = view.tools.get("pointer")
    if pointer is not None and pointer["distance_mm"] is not None:
        summary.update(_pointer_check(scene, pointer, epoch_ns))
        say(
            f"pointer: {pointer['distance_mm']:.1f} ± {pointer['distance_sd_mm']:.2f} mm to the seed "
            f"(truth {summary['pointer_true_distance_mm']:.1f} mm), {pointer['ahead_deg']:.1f}° off its axis"
        )
    command(session, "demo", "stop")
    ready_text = "" if first_ready is None else f", stop-ready after {first_ready:.1f} s"
    say(f"final: error {err:.3f} mm, r95 {est['r95_mm']:.3f} mm, {est['state']}{ready_text}")


def _stop_all(procs: list[subprocess.Popen[bytes]]) -> None:
    """SIGTERM in reverse order of start, then SIGKILL whatever has not ended within 10 s."""
    for p in reversed(procs):
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    for p in reversed(procs):
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)
    for p in procs:
        if p.stdout is not None:
            p.stdout.close()


PR_SET_PDEATHSIG = 1  # <linux/prctl.h>

# What every child runs first, in its own interpreter, before `seedloc WORDS`: on Linux it has the kernel
# send it SIGTERM when the demo dies, however the demo dies (even SIGKILL, which runs no clean-up here),
# and leaves if the demo died before that took effect; elsewhere the demo's signal handlers are all there
# is. Not a preexec_fn: that runs Python between fork and exec (unsafe beside numpy's threads), and makes
# the fork run Python's at-fork hooks in the demo (logging's), where the SystemExit of a stop signal that
# arrives meanwhile is printed as "Exception ignored" and lost, so the demo ran on to its end.
_CHILD_MAIN = f"""
import os, runpy, sys
parent_pid = int(sys.argv.pop(1))
if sys.platform.startswith("linux"):
    import ctypes, signal
    ctypes.CDLL(None, use_errno=True).prctl({PR_SET_PDEATHSIG}, int(signal.SIGTERM))
    if os.getppid() != parent_pid:
        os._exit(1)
runpy.run_module("seedloc.service.cli", run_name="__main__", alter_sys=True)
"""


def _pointer_check(scene: Any, pointer: dict[str, Any], epoch_ns: int) -> dict[str, Any]:
    """The navigated pointer's reported distance against the emulated truth at the message's time."""
    from seedloc.drivers.scene import SceneClock

    mono_ns = round((pointer["t_unix_s"] - (time.time() - time.monotonic())) * 1e9)
    t = SceneClock(epoch_ns, scene.motion.duration_s).scene_time_s(mono_ns)
    true_d = float(np.linalg.norm(scene.seed_at(t) - scene.pointer_tip_at(t)))
    return {
        "pointer_distance_mm": pointer["distance_mm"],
        "pointer_distance_sd_mm": pointer["distance_sd_mm"],
        "pointer_true_distance_mm": true_d,
        "pointer_error_mm": pointer["distance_mm"] - true_d,
    }


def _wait_listening(port: int, proc: subprocess.Popen[bytes], timeout_s: float = 60.0) -> None:
    """Start the daemon only once the emulated tracker accepts connections (a clean first connect).

    An emulator that exits ends the wait at once; the deadline is for one that hangs, and is long because
    on a loaded 2-core box the demo took 20-45 s from its start to "daemon up"."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise UserError(f"the NDI emulator exited with code {proc.returncode}")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise UserError(f"the NDI emulator did not listen on 127.0.0.1:{port} within {timeout_s:.0f} s")


def _wait_until_streaming(session: zenoh.Session, epoch_ns: int, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        st = [r.ok for r in session.get("seedloc/demo/status", timeout=2.0) if r.ok is not None]
        if st and time.monotonic_ns() > epoch_ns:
            status = json.loads(st[0].payload.to_string())
            if status["samples"]["poses"] > 30 and status["samples"]["distances"] > 20:
                return
        time.sleep(0.2)
    raise UserError("the devices did not start streaming within 30 s; see the daemon.log in the demo folder")


def _show(
    view: View, seconds: float, truth: np.ndarray, title: str, headless: bool, t_start: float | None = None
) -> float | None:
    """Run the live view for `seconds`; return seconds from t_start to the first stop-ready estimate."""
    first: list[float] = []
    stop = threading.Event()

    def watch_ready() -> None:
        while not stop.wait(0.1):
            seed = view.latest.get("seed")
            if t_start is not None and not first and seed is not None and seed.get("stop_ready"):
                first.append(time.monotonic() - t_start)

    th = threading.Thread(target=watch_ready, name="seedloc-demo-ready")
    th.start()
    try:
        if headless:
            watch_loop(view, seconds, _NoTTY(sys.stdout), truth, title)  # type: ignore[arg-type]
        else:
            watch_loop(view, seconds, sys.stdout, truth, title)
    finally:
        stop.set()
        th.join()
    if not headless:
        print(render(view, truth, title))
    return first[0] if first else None


class _NoTTY:
    """stdout as a non-terminal, so the headless view prints lines instead of redrawing."""

    def __init__(self, out: Any) -> None:
        self._out = out

    def isatty(self) -> bool:
        return False

    def write(self, s: str) -> int:
        return int(self._out.write(s))

    def flush(self) -> None:
        self._out.flush()
