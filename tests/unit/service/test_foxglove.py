"""Foxglove channels of a recording, checked against Foxglove's own published JSON schemas."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from jsonschema import Draft202012Validator
from mcap.reader import make_reader

from seedloc.drivers.scene import scenario
from seedloc.service import recording as rec
from seedloc.service.foxglove import CHI2_3_95, ENTITY_EVERY_S, FoxgloveScene, stamp
from seedloc.service.pipeline import Output
from tests.unit.service.test_pipeline import feed, pipeline

DATA = Path(__file__).resolve().parents[2] / "data" / "foxglove"


def published(name: str) -> Draft202012Validator:
    schema = json.loads((DATA / f"{name}.json").read_text())
    Draft202012Validator.check_schema(schema)
    return Draft202012Validator(schema)


OURS = {c: Draft202012Validator(rec.schema_for(c)) for c in rec.FOXGLOVE_CHANNELS}
THEIRS = {"foxglove/tf": published("FrameTransforms"), "foxglove/scene": published("SceneUpdate")}


@pytest.fixture(scope="module")
def session() -> tuple[list[Output], list[tuple[str, dict[str, Any]]]]:
    """A localisation of scene S1 through the pipeline, and what FoxgloveScene makes of its messages."""
    scene = scenario("S1", 3)
    outs = feed(pipeline(scene.tip_in_marker_mm), scene, 6.0)
    fox = FoxgloveScene()
    made = [m for o in outs for m in fox.messages(o.key, o.payload)]
    return outs, made


def test_every_message_validates_against_foxgloves_schema_and_ours(session: Any) -> None:
    _outs, made = session
    assert {c for c, _ in made} == {"foxglove/tf", "foxglove/scene"}
    for channel, payload in made:
        payload = json.loads(json.dumps(payload, allow_nan=False))  # as recorded: strict JSON
        THEIRS[channel].validate(payload)
        OURS[channel].validate(payload)
    ids = {e["id"] for c, p in made if c == "foxglove/scene" for e in p["entities"]}
    assert ids == {"seed", "probe", "tip-path"}
    seeds = [
        e["timestamp"] for c, p in made if c == "foxglove/scene" for e in p["entities"] if e["id"] == "seed"
    ]
    gaps = np.diff([t["sec"] + t["nsec"] * 1e-9 for t in seeds])
    assert gaps.min() >= ENTITY_EVERY_S - 1e-6 and len(seeds) > 30  # throttled, yet ten a second


def test_the_tf_is_the_marker_pose_in_metres_and_the_arrow_ends_at_the_tip(session: Any) -> None:
    outs, made = session
    tips = [o.payload for o in outs if o.key == "probe/tip"]
    tfs = [p["transforms"][0] for c, p in made if c == "foxglove/tf"]
    assert len(tips) / 2 - 2 <= len(tfs) <= len(tips) / 2 + 2  # 60 Hz poses, the tf at up to ~30 Hz
    tf = tfs[10]
    tip = next(x for x in tips if stamp(x["t_unix_s"]) == tf["timestamp"])
    assert (tf["parent_frame_id"], tf["child_frame_id"]) == ("tracker", "probe")
    q = tf["rotation"]
    assert [q["w"], q["x"], q["y"], q["z"]] == pytest.approx(tip["marker_q_wxyz"])
    assert [tf["translation"][k] * 1e3 for k in "xyz"] == pytest.approx(tip["marker_p_mm"])
    probe = next(e for c, p in made if c == "foxglove/scene" for e in p["entities"] if e["id"] == "probe")
    assert probe["frame_locked"] and probe["frame_id"] == "probe"
    arrow = probe["arrows"][0]
    o = arrow["pose"]["orientation"]
    w, x, y, z = o["w"], o["x"], o["y"], o["z"]
    along = np.array([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)])  # R · +x
    end_mm = along * (arrow["shaft_length"] + arrow["head_length"]) * 1e3
    np.testing.assert_allclose(end_mm, scenario("S1", 3).tip_in_marker_mm, atol=1e-6)


def test_the_seed_sphere_is_the_95_percent_ellipsoid(session: Any) -> None:
    outs, made = session
    entity = [e for c, p in made if c == "foxglove/scene" for e in p["entities"] if e["id"] == "seed"][-1]
    # Entities come at most ten times a second: the estimate this one was made from has its time.
    seed = next(
        o.payload for o in outs if o.key == "seed" and stamp(o.payload["t_unix_s"]) == entity["timestamp"]
    )
    sphere = entity["spheres"][0]
    o = sphere["pose"]["orientation"]
    w, x, y, z = o["w"], o["x"], o["y"], o["z"]
    r = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
    semi_mm = np.array([sphere["size"][k] for k in "xyz"]) * 1e3 / 2
    # R diag(a²) Rᵀ = k² Σ: the sphere's axes are the ellipsoid's, its radii k·√λ.
    np.testing.assert_allclose(
        r @ np.diag(semi_mm**2) @ r.T, CHI2_3_95 * np.asarray(seed["covariance_mm2"]), atol=1e-9
    )
    assert max(semi_mm) == pytest.approx(seed["r95_mm"], rel=1e-6)
    assert [sphere["pose"]["position"][k] * 1e3 for k in "xyz"] == pytest.approx(seed["position_mm"])
    assert entity["timestamp"]["sec"] == int(seed["t_unix_s"])


def test_the_recorder_registers_the_foxglove_channels_on_first_use(tmp_path: Path, session: Any) -> None:
    _outs, made = session
    path = tmp_path / "s.mcap"
    with rec.Recorder(path) as r:
        r.write("estimate", json.loads(json.dumps(next(o.payload for o in _outs if o.key == "seed"))), 1)
        for i, (channel, payload) in enumerate(made[:50]):
            r.write(channel, payload, 2 + i)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    topics = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
    assert topics["/foxglove/tf"].name == "foxglove.FrameTransforms"
    assert topics["/foxglove/scene"].name == "foxglove.SceneUpdate"
    assert all(s.encoding == "jsonschema" for s in topics.values())
    assert {c.message_encoding for c in summary.channels.values()} == {"json"}
    messages, report = rec.read_recording(path)
    assert report.complete and {m.channel for m in messages} >= {"/foxglove/tf", "/foxglove/scene"}
    # A recording without them keeps its channel list (replay, and files written before them).
    with rec.Recorder(tmp_path / "plain.mcap") as r:
        pass
    with open(tmp_path / "plain.mcap", "rb") as f:
        plain = make_reader(f).get_summary()
    assert plain is not None and not any(c.topic.startswith("/foxglove") for c in plain.channels.values())


def test_an_unknown_channel_is_still_refused(tmp_path: Path) -> None:
    with rec.Recorder(tmp_path / "s.mcap") as r, pytest.raises(ValueError, match="foxglove/tf"):
        r.write("foxglove/other", {}, 1)
