"""What a new user meets in the first hour: a file that ends, a configuration error, a repeated fault,
a coordinate that starts with '-', and `watch` with nothing on the other end."""

from __future__ import annotations

import io
import json
import socket
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import zenoh

from seedloc.drivers.base import DeviceEnded, open_url
from seedloc.drivers.camera.model import CameraModel
from seedloc.service.cli import _build_parser, join_coordinates, main
from seedloc.service.demo import pick_port
from seedloc.service.devices import DeviceEvent, DeviceRunner
from seedloc.service.monitor import run_monitor
from seedloc.service.watch import View, client_config, render
from testkit.config import write_daemon_config
from testkit.devices import DeviceEvents
from testkit.processes import PY
from tests.hil.support import free_port, wait_for


def _video(path: Path, n_frames: int) -> Path:
    """An MJPG AVI of n plain grey 320×240 frames at 10 fps."""
    writer = cv2.VideoWriter(
        str(path), cv2.CAP_FFMPEG, cv2.VideoWriter.fourcc(*"MJPG"), 10.0, (320, 240), False
    )
    for k in range(n_frames):
        writer.write(np.full((240, 320), 60 + 10 * k, np.uint8))
    writer.release()
    return path


def _lines(text: str) -> list[dict[str, object]]:
    return [json.loads(x) for x in text.splitlines()]


# ----- a file ends --------------------------------------------------------------------------------------
def test_file_source_reports_its_end_on_every_later_read(tmp_path: Path) -> None:
    video = _video(tmp_path / "run.avi", 4)
    with open_url(f"camera+file://{video}?pace=fast") as dev:
        frames = 0
        while frames < 4:
            frames += len(dev.read(0.1))
        for _ in range(2):
            with pytest.raises(DeviceEnded, match="file ended after 4 frames"):
                dev.read(0.1)


def test_monitor_stops_at_the_end_of_a_file_and_says_so(tmp_path: Path) -> None:
    video = _video(tmp_path / "run.avi", 5)
    out = io.StringIO()
    assert run_monitor(f"camera+file://{video}?pace=fast", seconds=3.0, out=out) == 0
    lines = _lines(out.getvalue())
    poses = [x for x in lines if x["kind"] == "pose"]
    assert [x["frame"] for x in poses] == [0, 1, 2, 3, 4]  # once, not repeated until the time is up
    assert [x["kind"] for x in lines[-2:]] == ["end", "summary"]
    assert "file ended after 5 frames" in str(lines[-1]["ended"])
    assert lines[-1]["faults"] == 0 and lines[-1]["reconnects"] == 0


def _runner_events(url: str) -> tuple[DeviceRunner, list[DeviceEvent]]:
    """A started daemon reader of url, and the outage events it reports (read them once it has stopped)."""
    sink = DeviceEvents()
    runner = DeviceRunner("camera", url, sink)
    runner.start()
    return runner, sink.events


def test_daemon_reader_stops_at_the_end_of_a_file_and_reports_it(tmp_path: Path) -> None:
    video = _video(tmp_path / "run.avi", 3)
    runner, events = _runner_events(f"camera+file://{video}?pace=fast")
    try:
        wait_for(lambda: runner.stopped, 20.0, "the reader to stop at the end of the file")
    finally:
        assert runner.stop()
    assert runner.stopped.startswith("ended: ") and "after 3 frames" in runner.stopped
    assert [e.kind for e in events] == ["device-connected", "device-stopped"]  # not re-opened
    assert events[-1].detail["reason"] == "ended"
    assert runner.alive  # a finished source is not a wedged thread: the watchdog stays quiet
    health = runner.health("n")
    assert health["stopped"] == runner.stopped and health["connected"] is False


# ----- configuration errors stop at once; repeated faults print once with a count -----------------------
def _mismatched_camera(tmp_path: Path) -> str:
    """A camera whose frames (640×360) do not match its calibration (1280×720): a configuration error at
    the first frame, every time it is opened."""
    calib = tmp_path / "cam.yaml"
    CameraModel.default(1280, 720).save_opencv(calib)
    return f"camera+synthetic://?scene=S2&width=640&height=360&pace=fast&calib={calib}"


def test_monitor_stops_at_a_configuration_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["monitor", _mismatched_camera(tmp_path), "--seconds", "2"]) == 2
    captured = capsys.readouterr()
    lines = _lines(captured.out)
    faults = [x for x in lines if x["kind"] == "fault"]
    assert len(faults) == 1 and faults[0]["error"] == "DeviceConfigError"
    assert lines[-1]["kind"] == "summary" and lines[-1]["faults"] == 1
    assert "640x360" in captured.err and "seedloc monitor: error:" in captured.err


def test_daemon_reader_does_not_retry_a_configuration_error(tmp_path: Path) -> None:
    runner, events = _runner_events(_mismatched_camera(tmp_path))
    try:
        wait_for(lambda: runner.stopped, 20.0, "the reader to stop at the configuration error")
    finally:
        assert runner.stop()
    assert runner.stopped.startswith("configuration error: ") and "640x360" in runner.stopped
    assert runner.errors == 1 and runner.reconnects == 0
    assert [e.kind for e in events] == ["device-connected", "device-stopped"]
    assert events[-1].detail["reason"] == "config"


def test_monitor_prints_a_repeated_fault_once_with_its_count() -> None:
    out = io.StringIO()
    # The emulated probe refuses every open the same way (no udev rule).
    assert run_monitor("probe+emu://?fault=eacces", seconds=1.2, out=out) == 1
    lines = _lines(out.getvalue())
    faults = [x for x in lines if x["kind"] == "fault"]
    summary = lines[-1]
    assert int(summary["faults"]) >= 3  # type: ignore[call-overload]
    assert len(faults) == 2, faults  # the first at once, then one line for the repeats
    assert faults[0]["error"] == faults[1]["error"] == "DevicePermissionError"
    assert faults[1]["count"] == summary["faults"]
    assert str(faults[1]["message"]) == f"{faults[0]['message']} (×{summary['faults']})"


def test_monitor_a_repeat_run_ends_when_samples_come_back() -> None:
    out = io.StringIO()
    # Unplugged for 0.7 s: the re-opens fail alike ("not found"), then readings resume.
    assert run_monitor("probe+emu://?scene=S1&seed=0&fault=unplug@0.3%2B0.7", seconds=2.0, out=out) == 0
    lines = _lines(out.getvalue())
    counted = [k for k, x in enumerate(lines) if "count" in x]
    assert len(counted) == 1, lines
    k = counted[0]
    assert lines[k - 1]["kind"] == "fault" and str(lines[k]["message"]).startswith(
        str(lines[k - 1]["message"])
    )
    assert lines[k + 1]["kind"] == "distance"  # the run is closed when readings come back
    assert sum(x["kind"] == "fault" for x in lines) == 3  # gone, not found, not found (×N)


def test_daemon_refuses_a_bad_device_option_at_start(tmp_path: Path) -> None:
    cfg = write_daemon_config(
        tmp_path / "seedloc.toml",
        node="n",
        devices={"probe": "probe+emu://?scene=S1&bogus=1"},
        recording={"enabled": False},
    )
    proc = subprocess.run(
        [*PY, "run", "--config", str(cfg), "--state-dir", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert proc.returncode == 78, proc.stderr  # EX_CONFIG: systemd does not restart into the same error
    assert "devices.probe" in proc.stderr and "bogus" in proc.stderr


# ----- coordinates that start with '-' -------------------------------------------------------------------
def test_a_negative_coordinate_is_taken_as_written(capsys: pytest.CaptureFixture[str]) -> None:
    args = _build_parser().parse_args(
        join_coordinates(["demo", "--seed-at", "-112.5,38,-1437", "--headless"])
    )
    assert args.seed_at == "-112.5,38,-1437" and args.headless
    args = _build_parser().parse_args(
        join_coordinates(["solve", "--poses", "p.csv", "--distances", "d.csv", "--tip-mm", "-5,8,-150"])
    )
    assert args.tip_mm == "-5,8,-150"
    # Through the console script: the value reaches the demo, which checks --duration first.
    assert main(["demo", "--seed-at", "-112.5,38,-1437", "--duration", "1"]) == 2
    assert "--duration must be at least 20 s" in capsys.readouterr().err


def test_an_option_is_still_not_a_coordinate(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["demo", "--seed-at", "--headless"])
    assert "--seed-at: expected one argument" in capsys.readouterr().err
    assert join_coordinates(["x", "--", "--seed-at", "-1,2,3"]) == ["x", "--", "--seed-at", "-1,2,3"]


# ----- watch with nothing on the other end -----------------------------------------------------------------
def test_watch_says_when_nothing_answers(capsys: pytest.CaptureFixture[str]) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    assert (
        main(["watch", "--node", "X", "--connect", endpoint, "--seconds", "2.5", "--no-answer-s", "0.5"]) == 0
    )
    lines = capsys.readouterr().out.splitlines()
    notes = [x for x in lines if "nothing answers" in x]
    assert len(notes) == 1, lines  # said once, then it keeps waiting
    assert endpoint in notes[0] and "--connect" in notes[0]
    assert lines[-1].endswith("(no estimate yet)")


def test_watch_names_the_nodes_that_are_there(capsys: pytest.CaptureFixture[str]) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = zenoh.Config.from_json5(
        json.dumps(
            {
                "mode": "peer",
                "listen": {"endpoints": [endpoint]},
                "connect": {"endpoints": []},
                "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            }
        )
    )
    with zenoh.open(cfg) as session:
        token = session.liveliness().declare_token("seedloc/or1/alive")
        try:
            assert (
                main(
                    ["watch", "--node", "or2", "--connect", endpoint, "--seconds", "3", "--no-answer-s", "1"]
                )
                == 0
            )
        finally:
            token.undeclare()
    notes = [x for x in capsys.readouterr().out.splitlines() if "answers" in x]
    assert len(notes) == 1 and "no node 'or2'" in notes[0] and "or1" in notes[0] and "--node" in notes[0]


def test_watch_through_a_router_that_is_not_there(capsys: pytest.CaptureFixture[str]) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    assert main(["watch", "--node", "X", "--connect", endpoint, "--router", "--seconds", "1"]) == 2
    err = capsys.readouterr().err
    assert endpoint in err and "--connect" in err and "Traceback" not in err and " at /" not in err


def test_watch_with_a_malformed_endpoint_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["watch", "--node", "X", "--connect", "127.0.0.1:7447", "--seconds", "1"]) == 2
    err = capsys.readouterr().err
    assert (
        err.startswith("seedloc watch: error: cannot connect to 127.0.0.1:7447: ")
        and "<protocol>/<address>" in err
    )


# ----- the demo's zenoh port --------------------------------------------------------------------------------
def test_the_demo_listens_where_the_readme_client_connects_by_default() -> None:
    assert _build_parser().parse_args(["demo"]).zenoh_port == 7447
    assert _build_parser().parse_args(["demo", "--zenoh-port", "17447"]).zenoh_port == 17447


def test_a_taken_demo_port_is_said_and_another_used() -> None:
    said: list[str] = []
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        taken = held.getsockname()[1]
        port = pick_port(taken, "zenoh", said.append)
    assert port != taken
    assert said == [
        f"zenoh port 127.0.0.1:{taken} is taken (another seedloc or zenoh router?); using {port} instead"
    ]
    free = free_port()
    assert pick_port(free, "zenoh", said.append) == free and len(said) == 1


_SPAWN_IN_A_FRESH_PROCESS = """
import os, subprocess, sys
from pathlib import Path
from seedloc.service import demo
ran = []
os.register_at_fork(before=lambda: ran.append("before"), after_in_parent=lambda: ran.append("after"))
procs = []
demo._spawn(procs, sys.argv[2:], Path(sys.argv[1]), subprocess.DEVNULL)
print(" ".join(ran) or "none", procs[0].wait(60))
"""


def test_the_demo_starts_a_child_without_running_python_at_the_fork(tmp_path: Path) -> None:
    """A SIGTERM handled inside an at-fork hook (logging registers one) has its SystemExit printed as
    "Exception ignored" and lost: the demo then ran on to its end. Its children are started with no hook
    run, and still run their `seedloc` verb (here a short monitor) to its exit code."""
    words = ["monitor", "probe+emu://?scene=S1&seed=0", "--seconds", "0.2"]
    proc = subprocess.run(
        [sys.executable, "-c", _SPAWN_IN_A_FRESH_PROCESS, str(tmp_path / "child.log"), *words],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.stdout.split() == ["none", "0"], proc.stderr  # in a fresh process: hooks cannot be removed
    assert (tmp_path / "child.log").is_file()


def test_a_demo_port_out_of_range_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["demo", "--zenoh-port", "70000"]) == 2
    assert "--zenoh-port must be 1..65535, got 70000" in capsys.readouterr().err


def test_an_unknown_device_option_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["monitor", "probe+emu://?scene=S1&bogus=1", "--seconds", "1"]) == 2
    captured = capsys.readouterr()
    assert "unknown option(s) bogus" in captured.err and captured.out == ""


def test_watch_shows_a_device_stopped_for_good() -> None:
    with zenoh.open(client_config([])) as session:
        view = View(session, "n")
        view.health["camera"] = {
            "connected": False,
            "rate_hz": 0.0,
            "errors": 0,
            "reconnects": 0,
            "last_error": None,
            "stopped": "ended: run.avi: file ended after 3 frames",
        }
        text = render(view, None, "t")
    assert "device  camera   STOPPED  ended: run.avi: file ended after 3 frames" in text


def test_watch_shows_the_tip_in_use_once_the_live_filter_refined_it() -> None:
    calibration = {"tip_mm": [5.0, -8.0, 150.0], "time_offset_s": 0.0, "source": "tip.json"}
    with zenoh.open(client_config([])) as session:
        view = View(session, "n")
        view.latest["status"] = {
            "state": "localizing",
            "calibration": calibration,
            "tip_in_use_mm": [5.0, -8.0, 150.0],
        }
        as_given = render(view, None, "t")
        view.latest["status"]["tip_in_use_mm"] = [5.21, -8.02, 149.93]
        refined = render(view, None, "t")
    assert "tip     [5.00 -8.00 150.00] mm (marker frame), τ 0.0 ms" in as_given
    assert (
        "tip     [5.00 -8.00 150.00] mm (marker frame), in use [5.21 -8.02 149.93] (refined), τ 0.0 ms"
        in refined
    )
