"""A scene's pointer navigated against the live estimate, as the daemon runs it (service/navigation.py).

The config of a daemon that navigates the scene's pointer, and the scene's samples in host-time order:
distances and tracker poses go to the Pipeline, and each tracker pose's pointer pose is handed back for the
Navigator.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from seedloc.drivers.scene import Scene
from seedloc.estimator.samples import PoseSample
from seedloc.service.config import Config, parse_config
from seedloc.service.pipeline import Pipeline


def pointer_config(scene: Scene, node: str) -> Config:
    """No recording; the pointer navigated with the scene's own tip."""
    return parse_config(
        {
            "node": {"name": node},
            "recording": {"enabled": False},
            "navigation": {"tools": ["pointer"], "pointer": {"tip_mm": list(scene.pointer_tip_in_marker_mm)}},
        }
    )


def pointer_poses(scene: Scene, seconds: float, pipeline: Pipeline) -> Iterator[tuple[int, PoseSample]]:
    """The first `seconds` of the scene's samples into pipeline by host time; after each tracker pose k,
    yields (k, the pointer's pose k)."""
    kp = np.arange(int(seconds * scene.tracker.rate_hz))
    kd = np.arange(int(seconds * scene.distance.rate_hz))
    items = sorted(
        [(scene.pose_sample(int(k)).host_ns, 0, int(k)) for k in kp]
        + [(scene.distance_sample(int(k)).host_ns, 1, int(k)) for k in kd]
    )
    for _, kind, k in items:
        if kind == 1:
            pipeline.on_distance("probe", scene.distance_sample(k))
            continue
        pipeline.on_pose("tracker", scene.pose_sample(k))
        yield k, scene.pose_sample(k, "pointer")
