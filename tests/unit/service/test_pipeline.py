"""The daemon's core without threads: state machine, commands, and every message against its schema."""

from __future__ import annotations

import dataclasses
import functools
import json
from importlib import resources
from typing import Any

import numpy as np
import pytest
from jsonschema import Draft202012Validator

from seedloc.drivers.scene import Scene, scenario
from seedloc.estimator.geometry import quat_to_matrix_one
from seedloc.service.config import ConfigError, parse_config
from seedloc.service.pipeline import Calibration, Command, CommandError, Pipeline, parse_command

SCHEMA_BY_KEY = {
    "seed": "seed.json",
    "probe/tip": "tip.json",
    "probe/distance": "distance.json",
    "guidance": "guidance.json",
    "event": "record.event.json",
    "calibration": "record.calibration.json",
}


@functools.cache  # checking a schema costs 30 ms; the tests validate thousands of messages
def validator(name: str) -> Draft202012Validator:
    text = (resources.files("seedloc.service") / "schemas" / name).read_text(encoding="utf-8")
    schema = json.loads(text)
    Draft202012Validator.check_schema(schema)
    return Draft202012Validator(schema)


def feed(p: Pipeline, scene: Scene, seconds: float) -> list[Any]:
    """Both streams of the scene, merged by time, as the daemon's queue would deliver them."""
    poses = [scene.pose_sample(k) for k in range(int(seconds * scene.tracker.rate_hz))]
    dists = [scene.distance_sample(k) for k in range(int(seconds * scene.distance.rate_hz))]
    # Each sample made once (a pose costs a millisecond); sorted by (time, poses first, counter).
    items = [(s.host_ns, 0, s.counter) for s in poses] + [(s.host_ns, 1, s.counter) for s in dists]
    out = []
    for _, kind, k in sorted(items):
        if kind == 0:
            out += p.on_pose("tracker", poses[k])
        else:
            out += p.on_distance("probe", dists[k])
    return out


def pipeline(tip: tuple[float, float, float] | None) -> Pipeline:
    cfg = parse_config({"node": {"name": "t"}, "recording": {"enabled": False}})
    cal = None if tip is None else Calibration(tip, 0.0, "test")
    return Pipeline(cfg, cal, wall_offset_s=1.7e9, state_dir=None)


def test_every_published_message_matches_its_schema_and_the_estimate_converges() -> None:
    scene = scenario("S1", 3)
    p = pipeline(scene.tip_in_marker_mm)
    assert p.state == "localizing"
    outs = feed(p, scene, 12.0)
    seen = set()
    for o in outs:
        validator(SCHEMA_BY_KEY[o.key]).validate(json.loads(json.dumps(o.payload)))
        seen.add(o.key)
    assert seen == {"seed", "probe/tip", "probe/distance", "guidance"}
    validator("status.json").validate(
        json.loads(json.dumps({**p.status(), "devices": {}, "recording": None}))
    )
    last = [o.payload for o in outs if o.key == "seed"][-1]
    assert np.linalg.norm(np.asarray(last["position_mm"]) - scene.seed_mm) < 0.3
    assert last["stop_ready"]


def test_without_a_tip_the_pipeline_waits_and_says_how_to_proceed() -> None:
    p = pipeline(None)
    assert p.state == "idle"
    assert "tip-calibration" in p.message
    with pytest.raises(CommandError, match="no tip calibration"):
        p.on_command(Command("start", {"mode": "localize"}, 0))
    assert p.state == "idle"


def run_tip_calibration(seconds: float) -> tuple[Scene, Pipeline, dict[str, Any], list[Any]]:
    """A pipeline without a tip, through a tip calibration on `seconds` of scene S3: the scene, the
    pipeline, and the calibrate-tip command's reply and messages."""
    scene = scenario("S3", 2)
    scene = dataclasses.replace(scene, motion=dataclasses.replace(scene.motion, duration_s=seconds))
    p = pipeline(None)
    p.on_command(Command("start", {"mode": "tip-calibration"}, 0))
    feed(p, scene, seconds)
    reply, outs = p.on_command(Command("calibrate-tip", {}, 1))
    return scene, p, reply, outs


def test_tip_calibration_through_the_state_machine() -> None:
    scene, p, reply, outs = run_tip_calibration(50.0)
    cal = reply["calibration"]
    assert np.linalg.norm(np.asarray(cal["tip_mm"]) - np.asarray(scene.tip_in_marker_mm)) < 0.3
    assert p.state == "idle"
    assert p.calibration is not None
    for o in outs:
        validator(SCHEMA_BY_KEY[o.key]).validate(json.loads(json.dumps(o.payload)))
    r, _ = p.on_command(Command("start", {"mode": "localize"}, 2))
    assert r["state"] == "localizing"


@pytest.mark.parametrize(
    ("verb", "payload", "params", "message"),
    [
        ("launch", b"", {}, "unknown command"),
        ("start", b"{", {}, "not JSON"),
        ("start", b"3", {}, "JSON object"),
        ("start", b"{}", {}, "mode must be one of"),
        ("start", b'{"mode": "localize", "x": 1}', {}, "unknown option"),
        ("reset", b"", {"now": "1"}, "unknown option"),
        ("start", b" " * 5000, {}, "limit"),
    ],
)
def test_bad_commands_are_refused_with_a_reason(
    verb: str, payload: bytes, params: dict[str, str], message: str
) -> None:
    with pytest.raises(CommandError, match=message):
        parse_command(verb, payload, params, 0)


def test_a_refused_command_changes_nothing() -> None:
    scene = scenario("S1", 0)
    p = pipeline(scene.tip_in_marker_mm)
    feed(p, scene, 3.0)
    before = (p.state, p.n_poses, p.latest)
    with pytest.raises(CommandError, match="needs state tip-calibration"):
        p.on_command(Command("calibrate-tip", {}, 0))
    assert (p.state, p.n_poses, p.latest) == before
    assert parse_command("start", b"", {"mode": "tracking"}, 0).args == {"mode": "tracking"}


def test_a_sample_older_than_its_predecessor_is_counted_not_fed() -> None:
    scene = scenario("S1", 0)
    p = pipeline(scene.tip_in_marker_mm)
    feed(p, scene, 2.0)
    late = dataclasses.replace(scene.pose_sample(10), host_ns=scene.pose_sample(10).host_ns)
    outs = p.on_pose("tracker", late)
    assert [o.payload["kind"] for o in outs if o.key == "event"] == ["out-of-order"]
    old = scene.distance_sample(3)
    outs = p.on_distance("probe", old)
    assert any(o.key == "event" and o.payload["kind"] == "out-of-order" for o in outs)
    assert p.n_out_of_order == 2
    assert p.status()["samples"]["out_of_order"] == 2


def test_a_calibration_left_running_keeps_its_newest_samples_and_says_so(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from seedloc.service import pipeline as pl

    monkeypatch.setattr(pl, "CALIBRATION_MAX_POSES", 50)
    monkeypatch.setattr(pl, "CALIBRATION_MAX_DISTANCES", 40)
    scene = scenario("S1", 0)
    p = pipeline(None)
    p.on_command(Command("start", {"mode": "tip-calibration"}, 0))
    outs = feed(p, scene, 3.0)  # 180 poses, 135 readings
    full = [o.payload for o in outs if o.key == "event" and o.payload["kind"] == "calibration-window-full"]
    assert [e["stream"] for e in full] == ["poses"]  # once, naming the first stream that filled
    assert p.status()["buffered"] == {"poses": 50, "distances": 40}
    newest = scene.pose_sample(int(3.0 * scene.tracker.rate_hz) - 1).host_ns
    assert p._poses[-1].host_ns == newest


def test_every_verb_is_carried_out_and_every_state_is_reachable_and_reported() -> None:
    """The command table and the state enum agree with the wire: each verb of parse_command has a
    handler, and each state a start mode (or is idle), a message, and its name in status and replies."""
    from seedloc.service.pipeline import START_MODES, STATES, VERBS, State

    assert set(STATES) == {s.value for s in State} == {*(m.value for m in START_MODES.values()), "idle"}
    refusals = []
    for verb in VERBS:
        p = pipeline((0.0, 0.0, 120.0))
        args = {"mode": "localize"} if verb == "start" else {}
        try:
            p.on_command(Command(verb, args, 0))
        except CommandError as exc:  # refused for the state it is in (no estimate yet, not calibrating)
            refusals.append(str(exc))
    assert len(refusals) == 3 and not any("unknown command" in r for r in refusals)
    for mode, state in START_MODES.items():
        p = pipeline((0.0, 0.0, 120.0))
        reply, _ = p.on_command(Command("start", {"mode": mode}, 0))
        assert p.state is state and p.message and p.message != "idle"
        assert (
            json.loads(json.dumps(reply))["state"]
            == json.loads(json.dumps(p.status()))["state"]
            == state.value
        )


def test_the_calibrated_tip_s_covariance_goes_to_the_live_filter() -> None:
    """After calibrate-tip the seed's covariance counts the tip's own uncertainty (solve.tip_term)."""
    cov = ((0.01, 0.0, 0.0), (0.0, 0.01, 0.0), (0.0, 0.0, 0.04))
    cfg = parse_config({"node": {"name": "t"}, "recording": {"enabled": False}})
    cal = Calibration(
        (5.0, -8.0, 150.0), 0.0, "tip-calibration", {"tip_covariance_mm2": [list(r) for r in cov]}
    )
    p = Pipeline(cfg, cal, wall_offset_s=1.7e9, state_dir=None)
    assert p.live is not None and p.live.cfg.tip_cov_mm2 == cov
    assert pipeline((5.0, -8.0, 150.0)).live.cfg.tip_cov_mm2 is None  # a configured tip: taken as exact


def test_the_configured_range_offset_budget_goes_along_the_tip_axis() -> None:
    """estimator.range_offset_sd_mm adds its variance along the tip's axis, on top of the tip's own
    covariance, for the live filter and the time calibration alike; out of range it is refused."""
    tip = (0.0, 0.0, 150.0)
    cfg = parse_config(
        {"node": {"name": "t"}, "recording": {"enabled": False}, "estimator": {"range_offset_sd_mm": 0.3}}
    )
    cal = Calibration(tip, 0.0, "test", {"tip_covariance_mm2": (0.01 * np.eye(3)).tolist()})
    p = Pipeline(cfg, cal, wall_offset_s=1.7e9, state_dir=None)
    assert p.live is not None
    np.testing.assert_allclose(p.live.cfg.tip_cov_mm2, np.diag([0.01, 0.01, 0.01 + 0.09]))
    assert p.status()["range_offset_sd_mm"] == 0.3  # the cart shows the budget in use
    with pytest.raises(ConfigError, match=r"estimator.range_offset_sd_mm = -0.1 is out of range"):
        parse_config({"node": {"name": "t"}, "estimator": {"range_offset_sd_mm": -0.1}})


def test_the_published_tip_is_the_tip_the_estimate_uses() -> None:
    """A calibration that gives its covariance is refined by the live filter (anchor._step_tip); probe/tip
    and status show the refined tip, so a headset or Slicer draws the tip the seed was solved with."""
    scene = scenario("S1", 3)
    true = np.asarray(scene.tip_in_marker_mm)
    wrong = true + np.array([0.4, -0.4, 0.6])
    cfg = parse_config({"node": {"name": "t"}, "recording": {"enabled": False}})
    cov = (0.25 * np.eye(3)).tolist()
    p = Pipeline(cfg, Calibration(tuple(wrong), 0.0, "test", {"tip_covariance_mm2": cov}), 1.7e9, None)
    outs = feed(p, scene, 15.0)
    first = next(o.payload for o in outs if o.key == "probe/tip")
    assert np.allclose(first["tip_in_marker_mm"], wrong)  # before the first anchor: the calibration's
    assert p.live is not None
    in_use = p.live.tip
    assert np.linalg.norm(in_use - true) < 0.6 * np.linalg.norm(wrong - true)  # the readings refined it
    assert np.allclose(p.status()["tip_in_use_mm"], in_use)
    assert p.status()["calibration"]["tip_mm"] == list(wrong)  # the calibration itself is unchanged
    # The next pose's message is built before that pose reaches the filter, so with this tip.
    more = p.on_pose("tracker", scene.pose_sample(int(15.0 * scene.tracker.rate_hz)))
    (tip,) = [o.payload for o in more if o.key == "probe/tip"]
    validator("tip.json").validate(json.loads(json.dumps(tip)))
    assert np.allclose(tip["tip_in_marker_mm"], in_use)
    r = quat_to_matrix_one(tuple(tip["marker_q_wxyz"]))
    assert np.allclose(tip["tip_mm"], r @ in_use + np.asarray(tip["marker_p_mm"]))


def test_a_replay_adopts_each_anchor_at_the_estimate_the_recording_says_it_was_adopted() -> None:
    """The daemon adopts an anchor when its worker has solved it, so where depends on the box; the seed
    messages say where (`anchored`), and a replay that follows them reproduces every estimate, across
    two acquisitions (the second filter's estimates are counted from its own first seq)."""
    from concurrent.futures import Executor, Future

    from seedloc.service.replay import _adoptions

    class Held(Executor):
        def __init__(self) -> None:
            self.pending: list[tuple[Future[Any], Any, Any]] = []

        def submit(self, fn, /, *args, **kwargs):  # type: ignore[no-untyped-def]
            f: Future[Any] = Future()
            self.pending.append((f, fn, args))
            return f

    scene = scenario("S1", 5)
    cfg = parse_config({"node": {"name": "t"}, "recording": {"enabled": False}})
    cal = Calibration(scene.tip_in_marker_mm, 0.0, "test")
    poses = [scene.pose_sample(k) for k in range(int(10.0 * scene.tracker.rate_hz))]
    dists = [scene.distance_sample(k) for k in range(int(10.0 * scene.distance.rate_hz))]
    items = sorted(
        [(s.host_ns, 0, s) for s in poses] + [(s.host_ns, 1, s) for s in dists], key=lambda x: x[:2]
    )
    restart_ns = items[len(items) // 2][0]

    def run(p: Pipeline, held: Held | None) -> list[dict[str, Any]]:
        out: list[Any] = []
        restarted = False
        for ns, kind, s in items:
            if not restarted and ns >= restart_ns:
                out += p.on_command(Command("start", {"mode": "localize"}, ns))[1]
                restarted = True
            out += p.on_pose("tracker", s) if kind == 0 else p.on_distance("probe", s)
            # Each anchor solved only a dozen (then two dozen) estimates past the anchor point it was due at.
            late = 35 if restarted else 22
            if held is not None and held.pending and p.live is not None and p.live._since_anchor >= late:
                for f, fn, args in held.pending:
                    f.set_result(fn(*args))
                held.pending.clear()
        return [json.loads(json.dumps(o.payload)) for o in out if o.record == "estimate"]

    held = Held()
    recorded = run(Pipeline(cfg, cal, 1.7e9, None, held), held)
    adoptions = _adoptions(recorded)
    assert adoptions is not None and len(adoptions) > 10
    seqs = [m["seq"] for m in recorded]
    assert any(a > seqs[-1] - 200 for a in adoptions) and any(a < seqs[0] + 200 for a in adoptions)
    in_place = run(Pipeline(cfg, cal, 1.7e9, None), None)
    assert [m["anchored"] for m in in_place] != [m["anchored"] for m in recorded]  # it did adopt later
    replayed = run(Pipeline(cfg, cal, 1.7e9, None, adoptions=adoptions), None)
    assert replayed == recorded
    assert _adoptions([{k: v for k, v in m.items() if k != "anchored"} for m in recorded]) is None
