"""Hardening, end to end: the fault campaign in short, and a daemon killed with SIGKILL mid-recording.

The campaign is benchmarks/soak.py at a faster pace (a fault every few seconds instead of every 10–20 s):
both daemons, every transport, a stalled zenoh viewer. The 10-minute figures are in docs/benchmarks.md.
"""

from __future__ import annotations

import contextlib
import signal
import subprocess
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from seedloc.service.recording import read_recording
from seedloc.service.replay import replay_file
from testkit.soak import campaign
from tests.hil.support import PY, start_daemon, wait_for, write_config

pytestmark = pytest.mark.slow  # daemons in real time


@pytest.fixture(scope="module")
def short_campaign(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    work = tmp_path_factory.mktemp("soak")
    # 40 s: 8 s before the first fault, 22 s of faults (29 planned with this seed, every kind of each
    # transport; the checks below want 20), 10 s quiet for the last recoveries and the final estimate.
    return campaign(40.0, 10.0, ["camera", "optical"], work, progress=lambda _m: None, pace=0.22)


def test_every_transport_takes_faults(short_campaign: dict[str, Any]) -> None:
    kinds = {k for r in short_campaign.values() for k in r["by_kind"]}
    for prefix in ("ndi-", "usb-", "serial-", "camera-lost", "subscriber-stall"):
        assert any(k.startswith(prefix) for k in kinds), f"no {prefix} fault in {sorted(kinds)}"
    assert sum(r["faults"] for r in short_campaign.values()) >= 20


@pytest.mark.parametrize("node", ["optical", "camera"])
def test_the_daemon_survives_and_every_device_recovers(short_campaign: dict[str, Any], node: str) -> None:
    r = short_campaign[node]
    assert r["exited_during_run"] is None
    assert r["exit_code_at_sigterm"] == 0
    assert r["recovery_s"]["unrecovered"] == 0
    # The benchmark holds these to 2 s; a loaded CI box gets slack, a 5-s backoff would still fail.
    assert r["recovery_s"]["max"] < 4.0, r["recovery_s"]


@pytest.mark.parametrize("node", ["optical", "camera"])
def test_nothing_recorded_twice_and_every_hole_is_an_event(short_campaign: dict[str, Any], node: str) -> None:
    r = short_campaign[node]
    assert r["recording_complete"]
    assert r["repeats"] == 0
    assert r["counter_jumps"] == r["jumps_with_gap_event"]
    assert r["outages"] >= 1  # the campaign did take the devices away ...
    assert r["outages"] == r["outages_with_fault_event"]  # ... and each time the recording says why


@pytest.mark.parametrize("node", ["optical", "camera"])
def test_a_stalled_viewer_does_not_stall_the_others(short_campaign: dict[str, Any], node: str) -> None:
    r, h = short_campaign[node], short_campaign[node]["healthy_subscriber"]
    assert r["stalled_subscriber_received"] > 0
    # Everything the daemon published while the healthy viewer listened reached it, without extra pauses.
    assert h["estimates"] >= 0.98 * h["published_meanwhile"] > 0, h
    assert h["longest_silence_s"] < h["longest_publish_gap_s"] + 1.0, h


@pytest.mark.parametrize("node", ["optical", "camera"])
def test_the_estimate_after_the_faults_is_as_good_as_it_says(
    short_campaign: dict[str, Any], node: str
) -> None:
    r = short_campaign[node]
    assert r["final_error_mm"] is not None
    assert r["final_error_mm"] <= 2.0 * r["final_r95_mm"], r


@contextlib.contextmanager
def running_daemon(
    tmp_path: Path, recording: dict[str, Any] | None = None
) -> Iterator[tuple[subprocess.Popen[bytes], dict[str, Any]]]:
    """`seedloc run` against the NDI emulator (in this process) and the emulated USB probe."""
    from seedloc.drivers.ndi.emulator import Emulator, EmulatorConfig

    epoch = time.monotonic_ns()
    with Emulator(EmulatorConfig(scene="S1", epoch_ns=epoch)) as ndi:
        cfg = write_config(
            tmp_path, "hard", {"listen": ["tcp/127.0.0.1:0"]}, ndi.tcp.address[1], epoch, recording
        )
        proc = start_daemon(cfg, tmp_path, "daemon")
        try:
            yield proc, proc.ready  # type: ignore[attr-defined]
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(5)
            if proc.stdout is not None:
                proc.stdout.close()


def _channels_flushed(path: Path) -> Counter[str]:
    """How many messages of each channel the daemon has flushed to its recording so far."""
    return Counter(m.channel for m in read_recording(path)[0]) if path.exists() else Counter()


def test_sigkill_leaves_a_readable_recording_that_recover_finalises(tmp_path: Path) -> None:
    with running_daemon(tmp_path) as (proc, ready):
        # Killed mid-session, once the file holds every kind of sample and estimates for replay to check.
        wait_for(
            lambda: (
                (c := _channels_flushed(Path(ready["recording"])))["estimate"] >= 20
                and c["config"]
                and c["pose"]
                and c["distance"]
            ),
            30.0,
            "20 estimates in the recording",
        )
        killed_unix_s = time.time()
        proc.send_signal(signal.SIGKILL)
        assert proc.wait(10) == -signal.SIGKILL
    path = Path(ready["recording"])
    msgs, report = read_recording(path)
    assert not report.complete  # no footer: it was killed
    assert {"config", "pose", "distance"} <= {m.channel for m in msgs}
    assert report.last_log_time_ns is not None
    lost_s = killed_unix_s - report.last_log_time_ns * 1e-9
    assert lost_s < 2.0, f"the file ends {lost_s:.2f} s before the kill (flush period 1 s)"

    out = tmp_path / "recovered.mcap"
    res = subprocess.run(
        [*PY, "recover", str(path), "--out", str(out)],
        check=False,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 0, res.stderr
    assert "summary" in res.stdout.lower() or "cut" in res.stdout.lower(), res.stdout
    assert f"Wrote {report.messages} messages" in res.stdout
    again, report2 = read_recording(out)
    assert report2.complete and len(again) == len(msgs)
    replayed = replay_file(out)
    assert replayed["reproduced"], replayed


def test_a_long_session_rotates_its_recording_and_the_parts_replay_together(tmp_path: Path) -> None:
    from seedloc.service.errors import UserError

    with running_daemon(tmp_path, {"rotate_s": 2}) as (proc, _ready):
        # Two rotations, and the third part has its head on disk; the stop finalises the third.
        def three_parts() -> bool:
            parts = sorted((tmp_path / "recordings").glob("*.mcap"))
            return len(parts) >= 3 and _channels_flushed(parts[-1])["config"] > 0

        wait_for(three_parts, 30.0, "a third part of the recording")
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(20) == 0
    parts = sorted((tmp_path / "recordings").glob("*.mcap"))
    assert len(parts) >= 3
    heads = [next(m.payload for m in read_recording(p)[0] if m.channel == "config") for p in parts]
    assert "continues" not in heads[0]
    assert [h["continues"] for h in heads[1:]] == [p.name for p in parts[:-1]]
    res = replay_file(*parts)
    assert res["reproduced"] and res["parts"] == len(parts) and res["estimates_recorded"] > 0, res
    with pytest.raises(UserError, match="replay the parts together"):
        replay_file(parts[1])
    with pytest.raises(UserError, match="does not continue"):
        replay_file(parts[0], parts[2])
