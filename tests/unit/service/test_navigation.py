"""Tool navigation: a second tool of the tracker against the live estimate, checked against the scene's truth."""

from __future__ import annotations

import json
from importlib import resources
from typing import Any

import numpy as np
import pytest
from jsonschema import Draft202012Validator

from seedloc.drivers.scene import scenario
from seedloc.service.config import ConfigError, parse_config
from seedloc.service.foxglove import FoxgloveScene
from seedloc.service.navigation import Navigator
from seedloc.service.openigtlink import tool_messages
from seedloc.service.pipeline import Calibration, Pipeline
from testkit.navigation import pointer_config, pointer_poses
from tests.unit.service.test_foxglove import THEIRS

SCENE = scenario("S1", 3)
CFG = pointer_config(SCENE, "t")


def schema() -> Draft202012Validator:
    text = (resources.files("seedloc.service") / "schemas" / "tool.json").read_text()
    return Draft202012Validator(json.loads(text))


@pytest.fixture(scope="module")
def run() -> tuple[list[dict[str, Any]], list[float]]:
    """S1 localised for 8 s; the pointer's poses go to the navigator against the latest estimate."""
    p = Pipeline(CFG, Calibration(SCENE.tip_in_marker_mm, 0.0, "test"), wall_offset_s=0.0, state_dir=None)
    nav = Navigator(CFG, 0.0)
    msgs, times = [], []
    for k, s in pointer_poses(SCENE, 8, p):
        for o in nav.on_pose(s, p.latest):
            assert o.key == "tool/pointer"
            msgs.append(o.payload)
            times.append(float(SCENE.pose_time(k)))
    return msgs, times


def test_messages_match_the_schema_and_start_without_distance(run: Any) -> None:
    msgs, _ = run
    v = schema()
    for m in msgs:
        v.validate(json.loads(json.dumps(m, allow_nan=False)))
    assert msgs[0]["distance_mm"] is None and msgs[-1]["distance_mm"] is not None
    assert len(msgs) > 400  # every valid pointer pose


def test_distance_matches_the_truth_within_the_seed_error_and_its_sd_is_consistent(run: Any) -> None:
    msgs, times = run
    z, worst = [], 0.0
    for m, t in zip(msgs, times, strict=True):
        if m["distance_mm"] is None or t < 5.0:  # past the young filter's first estimates
            continue
        tip_true = SCENE.pointer_tip_at(t)
        assert np.linalg.norm(np.asarray(m["tip_mm"]) - tip_true) < 0.6  # pose noise at a 120 mm lever
        true_d = float(np.linalg.norm(SCENE.seed_mm - tip_true))
        # The error is the seed's own error plus the tip's noise (no more).
        worst = max(worst, abs(m["distance_mm"] - true_d))
        z.append((m["distance_mm"] - true_d) / m["distance_sd_mm"])
        u = (SCENE.seed_mm - tip_true) / true_d
        assert np.dot(m["direction"], u) > 0.999
    last = msgs[-1]
    assert 12.0 - 1 < last["distance_mm"] < 90.0 + 1
    assert len(z) > 150 and worst < 0.5
    assert 0.3 < float(np.std(z)) < 3.0  # the reported sd is the right size, not off by a factor of ten


def test_ahead_is_the_angle_the_scene_holds_the_pointer_at(run: Any) -> None:
    msgs, times = run
    ahead = [
        m["ahead_deg"] for m, t in zip(msgs, times, strict=True) if m["ahead_deg"] is not None and t > 5.0
    ]
    assert min(ahead) > 4.0 and max(ahead) < 12.0  # the scene holds it 5–11° off the line to the seed


def test_openigtlink_and_foxglove_carry_the_tool(run: Any) -> None:
    msgs, _ = run
    tip, text = tool_messages(msgs[-1])
    assert (tip.device_name, text.device_name) == ("PointerTipToTracker", "PointerToSeed")
    np.testing.assert_allclose(tip.matrix[:3, 3], msgs[-1]["tip_mm"], atol=1e-3)
    assert json.loads(text.string)["distance_mm"] == pytest.approx(msgs[-1]["distance_mm"])
    fox = FoxgloveScene().messages("tool/pointer", msgs[-1])
    (channel, payload), *_ = fox
    THEIRS[channel].validate(payload)
    assert payload["entities"][0]["id"] == "tool-pointer"
    assert "mm" in payload["entities"][0]["texts"][0]["text"]


@pytest.mark.parametrize(
    ("nav", "message"),
    [
        ({"tools": ["pointer"]}, r"needs tip_mm"),
        ({"tools": ["probe"], "probe": {"tip_mm": [0, 0, 1]}}, "not the localising probe"),
        ({"tools": ["a", "a"], "a": {"tip_mm": [0, 0, 1]}}, "twice"),
        (
            {"tools": ["pointer"], "pointer": {"tip_mm": [0, 0, 1]}, "stylus": {}},
            r"unknown key.*navigation\.stylus",
        ),
        ({"tools": ["pointer"], "pointer": {"tip_file": "/nonexistent.json"}}, "does not exist"),
        ({"tools": ["pointer"], "pointer": {"tip_mm": [0, 0]}}, r"navigation\.pointer\.tip_mm must be"),
    ],
)
def test_bad_navigation_settings_are_config_errors(nav: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        parse_config({"navigation": nav}, "t.toml")


def test_a_tool_name_too_long_for_openigtlink_is_a_config_error() -> None:
    nav = {"tools": ["diathermy-pen"], "diathermy-pen": {"tip_mm": [0, 0, 1]}}
    assert parse_config({"navigation": nav}).navigation.tools[0].name == "diathermy-pen"
    with pytest.raises(ConfigError, match="20 ASCII bytes"):
        parse_config({"navigation": nav, "openigtlink": {"listen": "127.0.0.1:1"}})
