"""The one writer of daemon config files (service/config.py's TOML) for the tests and the benchmarks.

Each config section is a keyword argument holding that section's table; a section left out is not written,
so the daemon's default applies. Values are written as given, also ones the loader refuses: the tests of a
bad config write it here too. tests/unit/test_testkit_config.py loads every kind the suite writes through
the real loader.
"""

from __future__ import annotations

import json
import math
import numbers
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

TIP_IN_MARKER_MM = (
    5.0,
    -8.0,
    150.0,
)  # the emulated scenes' probe tip (drivers/scene.py), as tests configure it

Table = Mapping[str, Any]

_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")


def write_daemon_config(
    path: Path,
    *,
    node: str | None = None,
    zenoh: Table | None = None,
    devices: Table | None = None,
    estimator: Table | None = None,
    latency: Table | None = None,
    recording: Table | None = None,
    openigtlink: Table | None = None,
    navigation: Table | None = None,
    foxglove: Table | None = None,
    ui: Table | None = None,
    video: Table | None = None,
) -> Path:
    """Write a daemon config to `path` and return it: [node] name = node, then each section given."""
    sections: dict[str, Table | None] = {
        "node": None if node is None else {"name": node},
        "zenoh": zenoh,
        "devices": devices,
        "estimator": estimator,
        "latency": latency,
        "recording": recording,
        "openigtlink": openigtlink,
        "navigation": navigation,
        "foxglove": foxglove,
        "ui": ui,
        "video": video,
    }
    lines: list[str] = []
    for name, table in sections.items():
        if table is not None:
            lines += _table(name, table)
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def unit_allocator_env() -> dict[str, str]:
    """The MALLOC_* settings of the shipped systemd unit, so a daemon started here runs as deployed."""
    unit = Path(__file__).resolve().parents[1] / "systemd" / "seedloc.service"
    out = {}
    for line in unit.read_text(encoding="utf-8").splitlines():
        if line.startswith("Environment="):
            for item in line.removeprefix("Environment=").split():
                key, _, value = item.partition("=")
                if key.startswith("MALLOC_"):
                    out[key] = value
    return out


def _table(name: str, table: Table) -> list[str]:
    """[name] with its values, then its sub-tables as [name.key]."""
    lines = [f"[{name}]"]
    subtables = []
    for key, value in table.items():
        if isinstance(value, Mapping):
            subtables.append((f"{name}.{_key(key)}", value))
        else:
            lines.append(f"{_key(key)} = {_value(f'{name}.{key}', value)}")
    for sub_name, sub in subtables:
        lines += _table(sub_name, sub)
    return lines


def _key(key: str) -> str:
    return key if _BARE_KEY.fullmatch(key) else _string(key)


def _string(text: str) -> str:
    # JSON's escapes are TOML's, except that TOML also forbids a raw DEL in a basic string.
    return json.dumps(text, ensure_ascii=False).replace("\x7f", "\\u007f")


def _value(where: str, value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, numbers.Integral):
        return str(int(value))
    if isinstance(value, numbers.Real):
        x = float(value)
        return repr(x) if math.isfinite(x) else ("nan" if math.isnan(x) else ("inf" if x > 0 else "-inf"))
    if isinstance(value, str | Path):
        return _string(str(value))
    if hasattr(value, "tolist"):  # a numpy array or scalar, e.g. a tip
        return _value(where, value.tolist())
    if isinstance(value, Sequence):
        return "[" + ", ".join(_value(f"{where}[{i}]", x) for i, x in enumerate(value)) + "]"
    raise TypeError(f"{where} = {value!r}: a {type(value).__name__} has no TOML form here")
