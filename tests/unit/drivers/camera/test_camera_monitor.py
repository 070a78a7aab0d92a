"""`seedloc monitor camera+synthetic://…` end to end through the console script's entry point."""

from __future__ import annotations

import json
import time

import pytest

from seedloc.service.cli import main


def test_monitor_prints_marker_poses_and_a_summary(capsys: pytest.CaptureFixture[str]) -> None:
    # The parser imports every verb's module (1-2 s on a loaded box); done first, so that the second
    # monitored falls where it is meant to.
    with pytest.raises(SystemExit):
        main(["monitor", "--help"])
    capsys.readouterr()
    # Start the real-time scene at 89.3 s, where the probe marker faces the camera (S2 starts edge-on and
    # turns away again after 91.7 s).
    epoch_ns = time.monotonic_ns() - round(89.3e9)
    url = f"camera+synthetic://?scene=S2&width=640&height=360&fps=15&ref_id=1&epoch_ns={epoch_ns}"
    assert main(["monitor", url, "--seconds", "1.0"]) == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.strip().splitlines()]
    poses = [x for x in lines if x.get("kind") == "pose"]
    summary = lines[-1]
    assert summary["kind"] == "summary"
    probe = [x for x in poses if x["tool"] == "probe"]
    assert {x["tool"] for x in poses} == {"probe", "reference"}
    assert 8 <= len(probe) <= 17  # 15 fps for one second
    valid = [x for x in probe if x["valid"]]
    assert len(valid) >= len(probe) // 2
    for x in valid:
        assert len(x["q_wxyz"]) == 4
        assert len(x["p_mm"]) == 3
        assert 150.0 < x["p_mm"][2] < 450.0  # the probe marker 20-45 cm in front of the camera
        assert 0.0 < x["quality"] < 0.3
    frames = [x["frame"] for x in probe]
    assert frames == sorted(frames)
    assert summary["samples"] == len(poses)
    assert summary["frames"] == len(probe)
    assert summary["faults"] == 0
