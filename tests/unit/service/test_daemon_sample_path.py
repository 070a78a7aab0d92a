"""The daemon's per-sample path (Daemon._handle_sample) in this process, on a real zenoh session and a
real recorder: what goes out first, and what the file keeps."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from seedloc.drivers.scene import scenario
from seedloc.service.config import parse_config
from seedloc.service.pipeline import Calibration, save_calibration
from tests.hil.support import free_port


def test_a_samples_estimate_is_published_before_the_sample_is_recorded(tmp_path: Path) -> None:
    """The estimate's way to subscribers does not wait for the MCAP writes; the file still holds each
    sample before the estimate it completed (a replay feeds the inputs in file order)."""
    from seedloc.service.daemon import Daemon

    scene = scenario("S1", 2)
    save_calibration(Calibration(scene.tip_in_marker_mm, 0.0, "tip-calibration"), tmp_path / "tip.json")
    cfg = parse_config(
        {
            "node": {"name": "order"},
            "recording": {"enabled": True, "dir": str(tmp_path)},
            "zenoh": {"listen": [f"tcp/127.0.0.1:{free_port()}"]},
        }
    )
    d = Daemon(cfg, state_dir=tmp_path)
    events: list[tuple[str, str]] = []
    try:
        assert d.recorder is not None
        publish, write = d.bus.publish, d.recorder.write

        def noting_publish(key: str, payload: dict[str, Any]) -> None:
            events.append(("publish", key))
            publish(key, payload)

        def noting_write(channel: str, payload: Any, log_time_ns: int) -> int:
            events.append(("record", channel))
            return write(channel, payload, log_time_ns)

        d.bus.publish = noting_publish  # type: ignore[method-assign]
        d.recorder.write = noting_write  # type: ignore[method-assign]
        t0_ns = time.monotonic_ns()
        poses = [scene.pose_sample(k, t0_ns=t0_ns) for k in range(int(3.0 * scene.tracker.rate_hz))]
        dists = [scene.distance_sample(k, t0_ns=t0_ns) for k in range(int(3.0 * scene.distance.rate_hz))]
        feed = sorted(
            [("tracker", s) for s in poses] + [("probe", s) for s in dists], key=lambda x: x[1].host_ns
        )
        seeds = 0
        for device, s in feed:
            start = len(events)
            d._handle_sample(device, s, time.monotonic_ns())
            mine = events[start:]
            if ("publish", "seed") not in mine:
                continue
            seeds += 1
            sample_record = ("record", "pose" if device == "tracker" else "distance")
            assert mine.index(("publish", "seed")) < mine.index(sample_record), mine
            assert mine.index(sample_record) < mine.index(("record", "estimate")), mine
        assert seeds > 50
    finally:
        d.anchor_worker.shutdown(wait=True, cancel_futures=True)
        if d.recorder is not None:
            d.recorder.close()
        d.bus.close()
