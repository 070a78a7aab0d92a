"""testkit's daemon config writer: every kind of config the tests and benchmarks write loads through the real
loader (service/config.py) with the values that were meant, and values TOML cannot hold are refused by
name."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from seedloc.service.config import ConfigError, load_config
from testkit.config import TIP_IN_MARKER_MM, write_daemon_config
from tests.hil.support import write_config

EPOCH_NS = 1_700_000_000_000_000_000
S2_CAMERA = f"camera+synthetic://?scene=S2&seed=0&epoch_ns={EPOCH_NS}&width=1280&height=720&fps=30"
S2_PROBE = f"probe+emu://?scene=S2&seed=0&epoch_ns={EPOCH_NS}"

# The kinds of config written by the suite and the benchmarks (the file that writes each in the comment),
# with what the loaded config must then say.
VARIANTS: dict[str, tuple[dict[str, Any], dict[str, Any]]] = {
    "camera daemon (tests/hil/test_daemon.py, benchmarks/daemon.py --camera)": (
        {
            "node": "cam",
            "zenoh": {"listen": ["tcp/127.0.0.1:7450"]},
            "devices": {"camera": S2_CAMERA, "probe": S2_PROBE},
            "estimator": {"tip_mm": TIP_IN_MARKER_MM, "tracker_noise": "camera"},
            "recording": {"enabled": False},
        },
        {
            "node": "cam",
            "zenoh.listen": ("tcp/127.0.0.1:7450",),
            "devices.camera": S2_CAMERA,
            "devices.probe": S2_PROBE,
            "estimator.tip_mm": TIP_IN_MARKER_MM,
            "estimator.tracker_noise": "camera",
            "recording.enabled": False,
        },
    ),
    "zenoh only (tests/hil/test_daemon.py)": (
        {"zenoh": {"listen": ["tcp/127.0.0.1:0"]}},
        {"zenoh.listen": ("tcp/127.0.0.1:0",), "devices.named": {}},
    ),
    "video file and emulated probe (tests/hil/test_first_hour.py)": (
        {
            "node": "files",
            "zenoh": {"listen": ["tcp/127.0.0.1:7451"]},
            "devices": {
                "camera": "camera+file:///tmp/a run/run.avi?pace=fast",
                "probe": "probe+emu://?scene=S1&seed=0",
            },
            "recording": {"enabled": False},
        },
        {"devices.camera": "camera+file:///tmp/a run/run.avi?pace=fast", "estimator.tip_mm": None},
    ),
    "a device option the driver refuses later (tests/unit/service/test_first_hour.py)": (
        {"node": "n", "devices": {"probe": "probe+emu://?scene=S1&bogus=1"}, "recording": {"enabled": False}},
        {"node": "n", "devices.probe": "probe+emu://?scene=S1&bogus=1"},
    ),
    "ui token file (tests/unit/service/ui/test_server.py)": (
        {
            "node": "cart",
            "zenoh": {"listen": ["tcp/127.0.0.1:7999"]},
            "ui": {"token_file": Path("/tmp/ui.token")},
        },
        {"ui.token_file": "/tmp/ui.token", "zenoh.connect": ()},
    ),
    "ui listen (tests/unit/service/test_systemd.py)": (
        {"node": "uiunit", "ui": {"listen": "127.0.0.1:7452"}},
        {"ui.listen": "127.0.0.1:7452"},
    ),
    "emulated probe only (tests/unit/service/test_systemd.py)": (
        {
            "node": "notifytest",
            "zenoh": {"listen": ["tcp/127.0.0.1:7453"]},
            "devices": {"probe": "probe+emu://?scene=S1&seed=0"},
            "estimator": {"tip_mm": TIP_IN_MARKER_MM},
            "recording": {"enabled": False},
        },
        {"devices.named": {"probe": "probe+emu://?scene=S1&seed=0"}, "estimator.tip_mm": TIP_IN_MARKER_MM},
    ),
    "soak optical node with USB faults (benchmarks/soak.py)": (
        {
            "node": "optical",
            "zenoh": {"listen": ["tcp/127.0.0.1:7454"]},
            "devices": {
                "tracker": "ndi+socket://127.0.0.1:7455",
                "probe": f"probe+emu://?scene=S1&seed=0&epoch_ns={EPOCH_NS}&fault=stall@12.500%2B3.000",
            },
            "estimator": {"tip_mm": TIP_IN_MARKER_MM, "tracker_noise": "optical"},
            "recording": {"dir": Path("/tmp/soak/optical")},
        },
        {
            "devices.probe": f"probe+emu://?scene=S1&seed=0&epoch_ns={EPOCH_NS}&fault=stall@12.500%2B3.000",
            "recording.dir": "/tmp/soak/optical",
            "recording.enabled": True,
        },
    ),
    "soak camera node on a serial probe (benchmarks/soak.py)": (
        {
            "node": "camera",
            "devices": {
                "camera": S2_CAMERA + "&fault=lost@1.000%2B2.000",
                "probe": "probe+serial:///dev/pts/7",
            },
            "estimator": {"tip_mm": np.array(TIP_IN_MARKER_MM), "tracker_noise": "camera"},
        },
        {"devices.probe": "probe+serial:///dev/pts/7", "estimator.tip_mm": TIP_IN_MARKER_MM},
    ),
    "navigated tool (a sub-table)": (
        {
            "devices": {"tracker": "ndi+socket://127.0.0.1:7456?tools=probe,pointer"},
            "navigation": {"tools": ["pointer"], "pointer": {"tip_mm": [1.0, 2.0, 3.0]}},
        },
        {"navigation.tools.0.name": "pointer", "navigation.tools.0.tip_mm": (1.0, 2.0, 3.0)},
    ),
}


def _field(obj: Any, dotted: str) -> Any:
    for part in dotted.split("."):
        if part == "named":
            obj = obj.named()
        elif part.isdigit():
            obj = obj[int(part)]
        else:
            obj = getattr(obj, part)
    return obj


@pytest.mark.parametrize("name", VARIANTS)
def test_each_kind_of_config_loads_with_its_values(tmp_path: Path, name: str) -> None:
    sections, expected = VARIANTS[name]
    cfg = load_config(write_daemon_config(tmp_path / "seedloc.toml", **sections))
    assert {k: _field(cfg, k) for k in expected} == expected


@pytest.mark.parametrize(
    ("zenoh", "recording", "expected"),
    [
        (
            {"listen": ["tcp/127.0.0.1:7460"]},
            None,
            {"zenoh.mode": "peer", "zenoh.listen": ("tcp/127.0.0.1:7460",)},
        ),
        (  # tests/hil/test_daemon.py: two nodes on a router
            {"mode": "client", "listen": [], "connect": ["tcp/127.0.0.1:7461"]},
            None,
            {"zenoh.mode": "client", "zenoh.listen": (), "zenoh.connect": ("tcp/127.0.0.1:7461",)},
        ),
        (
            {"listen": ["tcp/127.0.0.1:0"]},
            {"rotate_s": 2},
            {"recording.rotate_s": 2.0},
        ),  # tests/hil/test_faults.py
        ({}, None, {"zenoh.listen": ("tcp/127.0.0.1:7447",)}),  # tests/hil/test_access.py: zenoh from a file
        (  # tests/unit/service/ui/test_page.py
            {"listen": ["tcp/127.0.0.1:7463"]},
            {"enabled": False},
            {"recording.enabled": False},
        ),
    ],
)
def test_the_emulated_ndi_system_config_loads(
    tmp_path: Path, zenoh: dict[str, Any], recording: dict[str, Any] | None, expected: dict[str, Any]
) -> None:
    """tests/hil/support.py's config: NDI emulator on TCP, emulated probe on scene S1, the known tip."""
    cfg = load_config(write_config(tmp_path, "hil", zenoh, 7462, EPOCH_NS, recording))
    assert cfg.node == "hil"
    assert cfg.devices.tracker == "ndi+socket://127.0.0.1:7462"
    assert cfg.devices.probe == f"probe+emu://?scene=S1&seed=0&epoch_ns={EPOCH_NS}"
    assert cfg.estimator.tip_mm == TIP_IN_MARKER_MM
    assert cfg.recording.dir == str(tmp_path)
    assert {k: _field(cfg, k) for k in expected} == expected


@pytest.mark.parametrize(
    ("estimator", "message"),
    [
        ({"sigma_d_mm": "half a mm"}, r"estimator\.sigma_d_mm must be a float"),  # tests/hil/test_daemon.py
        ({"sigma_d_mm": -1}, r"estimator\.sigma_d_mm"),  # tests/unit/service/test_systemd.py
    ],
)
def test_a_bad_value_is_written_as_given_for_the_loader_to_refuse(
    tmp_path: Path, estimator: dict[str, Any], message: str
) -> None:
    with pytest.raises(ConfigError, match=message):
        load_config(write_daemon_config(tmp_path / "bad.toml", estimator=estimator))


def test_strings_and_keys_that_need_escaping_read_back_as_written(tmp_path: Path) -> None:
    odd = 'a "quoted" \\ back\tslash\nnew line, DEL \x7f, é, 🧲'
    path = write_daemon_config(tmp_path / "x.toml", ui={"token_file": odd, "a key.with dots": [1, 2.5, True]})
    assert tomllib.loads(path.read_text(encoding="utf-8"))["ui"] == {
        "token_file": odd,
        "a key.with dots": [1, 2.5, True],
    }


def test_a_value_with_no_toml_form_is_refused_by_name(tmp_path: Path) -> None:
    with pytest.raises(TypeError, match=r"estimator\.tip_mm\[1\] = None: a NoneType has no TOML form"):
        write_daemon_config(tmp_path / "x.toml", estimator={"tip_mm": [1.0, None, 3.0]})


def test_the_unit_allocator_settings_are_read_from_the_shipped_unit() -> None:
    from testkit.config import unit_allocator_env

    env = unit_allocator_env()
    assert env and all(k.startswith("MALLOC_") for k in env)
    assert env.get("MALLOC_ARENA_MAX") == "2"
