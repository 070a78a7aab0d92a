"""`seedloc solve --live`: the live filter over a recorded acquisition (filled in with the live filter)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from seedloc.estimator.solve import SolveOptions
from seedloc.estimator.sync import DistanceTrack, PoseTrack
from seedloc.service.errors import UserError


def run_live(
    poses: PoseTrack, dists: DistanceTrack, tip: np.ndarray, opts: SolveOptions, trace: Path | None
) -> dict[str, Any]:
    raise UserError("--live is not available yet")
