"""A pose track and a distance track fed to a LiveFilter one sample at a time, in time order.

service/livetrace.py's replay_live does this in one call; the benchmark that times each call and the
tests that look between calls take the order and the single step from here instead.
"""

from __future__ import annotations

import heapq

import numpy as np

from seedloc.estimator.live import LiveEstimate, LiveFilter
from seedloc.estimator.sync import DistanceTrack, PoseTrack

POSE, DISTANCE = 0, 1


def time_order(poses: PoseTrack, dists: DistanceTrack) -> list[tuple[int, int]]:
    """(POSE, index) or (DISTANCE, index) of every sample by time, poses first on ties (as replay_live)."""
    merged = heapq.merge(
        ((float(t), POSE, i) for i, t in enumerate(poses.t_s)),
        ((float(t), DISTANCE, j) for j, t in enumerate(dists.t_s)),
    )
    return [(kind, k) for _, kind, k in merged]


def add_sample(
    live: LiveFilter, poses: PoseTrack, dists: DistanceTrack, kind: int, k: int
) -> list[LiveEstimate]:
    """Sample k of the track `kind` into live (a non-finite distance as no reading); what it published."""
    if kind == POSE:
        return live.add_pose(float(poses.t_s[k]), poses.q_wxyz[k], poses.p_mm[k], bool(poses.valid[k]))
    d = float(dists.d_mm[k])
    return live.add_distance(float(dists.t_s[k]), None if not np.isfinite(d) else d)
