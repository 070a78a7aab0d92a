"""Messages as the daemon publishes them (service/schemas/), for sessions that stand in for the daemon.

Each builder fills the schema's every field with a plausible value; keyword arguments replace or add fields.
"""

from __future__ import annotations

import time
from typing import Any


def seed_message(
    node: str,
    seq: int,
    position_mm: list[float],
    covariance_mm2: list[list[float]],
    r95_mm: float,
    **fields: Any,
) -> dict[str, Any]:
    """A `seed` (seedloc.seed/1) in the tracker frame: a converging estimate of seq pairs, stamped now."""
    return {
        "schema": "seedloc.seed/1",
        "node": node,
        "seq": seq,
        "t_unix_s": time.time(),
        "frame": "tracker",
        "position_mm": position_mm,
        "covariance_mm2": covariance_mm2,
        "r95_mm": r95_mm,
        "weak_axis": [1.0, 0.0, 0.0],
        "state": "converging",
        "stop_ready": False,
        "n_used": seq,
        "n_rejected": 0,
        "residual_rms_mm": 0.5,
        "gdop": 3.0,
        "coverage": 10,
        "time_offset_s": 0.0,
        **fields,
    }


def status_message(node: str, message: str = "", **fields: Any) -> dict[str, Any]:
    """A `status` (seedloc.status/1) of a daemon localising, with no device, calibration or recording."""
    return {
        "schema": "seedloc.status/1",
        "node": node,
        "state": "localizing",
        "message": message,
        "calibration": None,
        "devices": {},
        "recording": None,
        **fields,
    }
