"""The last calibration's plot data (`calibration/detail`): built from the solve, bounded, schema-valid,
a verdict that names what looks wrong, and kept beside the tip file across a restart."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from seedloc.drivers.scene import scenario
from seedloc.estimator import quality, solve
from seedloc.estimator.samples import DistanceSample
from seedloc.service import calibration_detail as cd
from seedloc.service.config import parse_config
from seedloc.service.pipeline import Calibration, Command, save_calibration
from tests.hil.support import free_port
from tests.unit.service.test_pipeline import feed, pipeline, run_tip_calibration, validator


@dataclasses.dataclass(frozen=True)
class ShortReadings:
    """The scene with every 40th reading 8 mm short, for the residual listing to mark as rejected. (Gross
    pose errors no longer give rejected readings: the solve takes them out of the pose stream first.)"""

    scene: Any

    def __getattr__(self, name: str) -> Any:
        return getattr(self.scene, name)

    def distance_sample(self, k: int, t0_ns: int = 0) -> DistanceSample:
        s = self.scene.distance_sample(k, t0_ns)
        return s if k % 40 or s.d_mm is None or s.d_mm < 10.0 else dataclasses.replace(s, d_mm=s.d_mm - 8.0)


def test_a_time_calibration_keeps_its_residuals_and_tau_profile() -> None:
    scene = scenario("S1", 3)
    scene = dataclasses.replace(scene, distance=dataclasses.replace(scene.distance, latency_s=0.06))
    p = pipeline(scene.tip_in_marker_mm)
    assert p.calibration_detail is None
    p.on_command(Command("start", {"mode": "time-calibration"}, 0))
    feed(p, ShortReadings(scene), 15.0)
    reply, _ = p.on_command(Command("calibrate-time", {}, 7_000_000_000))
    d = p.calibration_detail
    assert d is not None
    validator("calibration_detail.json").validate(json.loads(json.dumps(d, allow_nan=False)))
    assert d["kind"] == "time-calibration" and d["date_unix_s"] == pytest.approx(1.7e9 + 7.0)
    assert d["time_offset_s"] == reply["calibration"]["time_offset_s"]
    assert d["time_offset_sd_s"] == reply["calibration"]["time_offset_sd_s"]
    assert d["tip_mm"] == list(scene.tip_in_marker_mm)
    r = d["residuals"]
    assert r["n"] == r["shown"] == d["n_used"] + d["n_rejected"] == len(r["t_s"]) == len(r["resid_mm"])
    assert d["n_rejected"] > 0 and len(r["rejected"]) == d["n_rejected"]
    assert d["n_gated_poses"] <= 3  # S1's tracker has no gross errors (a short reading may gate its pose)
    used = np.delete(np.asarray(r["resid_mm"]), r["rejected"])
    assert np.sqrt(np.mean(used**2)) == pytest.approx(d["residual_rms_mm"], abs=1e-3)
    # Time from the acquisition's start; the readings' own ranges.
    assert 0.0 <= min(r["t_s"]) < 0.5 and 14.0 < max(r["t_s"]) <= 15.1  # readings stamped 60 ms late
    assert min(r["d_mm"]) > 0.0 and max(r["d_mm"]) <= 50.0 + 3.0
    # The profile's lowest grid point is within a grid step of the solved τ: the profile is scored before the
    # pose gate, and the joint refinement on the gated poses may move τ across half a step (here 80 → 62 ms,
    # for a latency of 60). How near the solved τ is to the scene's latency is the estimator's business:
    # tests/unit/estimator/test_diagnostics.py.
    prof = d["tau_profile"]
    assert min(prof["cost"]) == 0.0
    best = prof["tau_s"][int(np.argmin(prof["cost"]))]
    assert abs(best - d["time_offset_s"]) <= solve.SolveOptions().tau_step_s + 1e-9
    assert 0.03 < d["time_offset_s"] < 0.1 and d["time_offset_identified"] is True
    assert d["verdict"] == {"ok": True, "problems": []}, d["verdict"]
    assert len(json.dumps(d)) < 100_000


def test_a_tip_calibration_keeps_the_tips_sd_and_its_plots(tip_calibrated: tuple[dict, dict]) -> None:
    reply, d = tip_calibrated
    validator("calibration_detail.json").validate(json.loads(json.dumps(d, allow_nan=False)))
    cal = reply["calibration"]
    assert d["kind"] == "tip-calibration" and d["tip_mm"] == cal["tip_mm"]
    assert d["tip_sd_mm"] == pytest.approx(np.sqrt(np.diag(cal["tip_covariance_mm2"])).tolist())
    assert (d["n_used"], d["n_rejected"]) == (cal["n_used"], cal["n_rejected"])
    assert d["residuals"]["n"] == cal["n_used"] + cal["n_rejected"]
    assert d["residual_rms_mm"] == cal["residual_rms_mm"] and len(d["tau_profile"]["tau_s"]) == 21
    assert d["n_gated_poses"] is None  # the tip calibration's solve does not count them


def test_a_time_calibration_through_many_gross_poses_says_so() -> None:
    """15 % of the tracker's poses centimetres off (reflections): the readings pair between the good poses,
    so hardly any is rejected, and the verdict names the poses instead."""
    scene = scenario("S1", 3)
    scene = dataclasses.replace(scene, tracker=dataclasses.replace(scene.tracker, outlier_fraction=0.15))
    p = pipeline(scene.tip_in_marker_mm)
    p.on_command(Command("start", {"mode": "time-calibration"}, 0))
    feed(p, scene, 15.0)
    p.on_command(Command("calibrate-time", {}, 7_000_000_000))
    d = p.calibration_detail
    assert d is not None
    validator("calibration_detail.json").validate(json.loads(json.dumps(d, allow_nan=False)))
    n_poses = int(15.0 * scene.tracker.rate_hz)
    assert 0.12 * n_poses < d["n_gated_poses"] < 0.18 * n_poses
    assert d["n_rejected"] < 0.10 * (d["n_used"] + d["n_rejected"])
    assert [q for q in d["verdict"]["problems"] if "of the poses were left out as gross pose errors" in q]


@pytest.fixture(scope="module")
def tip_calibrated() -> tuple[dict, dict]:
    _, p, reply, _ = run_tip_calibration(30.0)
    assert p.calibration_detail is not None
    return reply, p.calibration_detail


def test_readings_beyond_the_bound_are_decimated_keeping_the_rejected() -> None:
    inlier = np.ones(13_500, dtype=bool)
    inlier[::45] = False  # 300 rejected
    keep = cd.decimate(inlier)
    assert len(keep) <= cd.MAX_POINTS and np.all(np.diff(keep) > 0)
    assert set(np.flatnonzero(~inlier)) <= set(keep)
    assert keep[0] == 0 and keep[-1] == len(inlier) - 1  # the whole acquisition, not its start
    many = np.zeros(5000, dtype=bool)  # more rejected than MAX_REJECTED_POINTS: still bounded
    assert len(cd.decimate(many)) == cd.MAX_REJECTED_POINTS
    assert np.array_equal(cd.decimate(np.ones(10, dtype=bool)), np.arange(10))


def test_the_verdict_names_what_looks_wrong() -> None:
    opts = solve.SolveOptions(spec=quality.OPTICAL_SPEC)
    good = {
        "residual_rms_mm": 0.5,
        "n_used": 1000,
        "n_rejected": 10,
        "time_offset_s": 0.03,
        "time_offset_sd_s": 0.002,
    }
    assert cd.verdict(**good, opts=opts) == []
    assert cd.verdict(**{**good, "time_offset_sd_s": None}, opts=opts) == []  # τ given: nothing to judge
    problems = cd.verdict(
        residual_rms_mm=2.4, n_used=800, n_rejected=200, time_offset_s=0.2, time_offset_sd_s=0.08, opts=opts
    )
    text = " | ".join(problems)
    assert len(problems) == 4, text
    assert "τ not identified" in text and "edge of the searched ±200 ms" in text
    assert "residual RMS 2.40 mm is 4.7× the configured range noise 0.51 mm" in text
    assert "20 % of the readings were rejected" in text
    # Gross pose errors leave no rejected reading (they are out of the pose stream before pairing).
    assert cd.verdict(**good, opts=opts, n_gated_poses=30, n_poses=1000) == []
    gated = cd.verdict(**good, opts=opts, n_gated_poses=150, n_poses=1000)
    assert len(gated) == 1 and "15 % of the poses were left out as gross pose errors" in gated[0]


def test_without_a_calibration_since_start_there_is_no_detail() -> None:
    p = pipeline((5.0, -8.0, 150.0))
    assert p.calibration == Calibration((5.0, -8.0, 150.0), 0.0, "test")
    assert p.calibration_detail is None


def test_the_plots_are_saved_beside_the_tip_file_and_outlive_a_restart(tmp_path: Path) -> None:
    from seedloc.service.daemon import Daemon

    scene = scenario("S1", 3)
    cfg = parse_config(
        {
            "node": {"name": "restart"},
            "recording": {"enabled": False},
            "zenoh": {"listen": [f"tcp/127.0.0.1:{free_port()}"]},
        }
    )
    tip_file = tmp_path / "tip.json"
    save_calibration(Calibration(scene.tip_in_marker_mm, 0.0, "tip-calibration"), tip_file)
    first = Daemon(cfg, state_dir=tmp_path)
    try:
        assert first.calibration is not None and first.calibration.source == str(tip_file)
        assert first.pipeline.calibration_detail is None  # a tip file without plots of its own
        first.pipeline.on_command(Command("start", {"mode": "time-calibration"}, 0))
        feed(first.pipeline, scene, 8.0)
        _, outs = first.pipeline.on_command(Command("calibrate-time", {}, 1))
        first._emit(outs, 1)  # as after a command: the calibration is saved, and now its plots too
        detail = first.pipeline.calibration_detail
    finally:
        first.bus.close()
    assert detail is not None and cd.detail_path(tip_file) == tmp_path / "tip.detail.json"
    assert json.loads(cd.detail_path(tip_file).read_text()) == json.loads(json.dumps(detail))
    second = Daemon(cfg, state_dir=tmp_path)
    try:
        assert second.pipeline.calibration_detail == json.loads(json.dumps(detail))
    finally:
        second.bus.close()
    # A tip file replaced by another calibration: the saved plots are not its own, and are not shown.
    save_calibration(Calibration((1.0, 2.0, 140.0), 0.0, "tip-calibration"), tip_file)
    assert cd.load_detail(tip_file, (1.0, 2.0, 140.0), 0.0) is None
    cd.detail_path(tip_file).write_text("{")
    assert cd.load_detail(tip_file, (1.0, 2.0, 140.0), 0.0) is None
