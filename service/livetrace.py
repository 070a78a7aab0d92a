"""`seedloc solve --live`: the live filter over a recorded acquisition, in arrival order."""

from __future__ import annotations

import csv
from concurrent.futures import Executor
from pathlib import Path
from typing import Any

import numpy as np

from seedloc.estimator.live import LiveConfig, LiveEstimate, LiveFilter
from seedloc.estimator.solve import SolveOptions
from seedloc.estimator.sync import DistanceTrack, PoseTrack


def replay_live(
    poses: PoseTrack, dists: DistanceTrack, cfg: LiveConfig, anchor_executor: Executor | None = None
) -> list[LiveEstimate]:
    """Feed both streams to a LiveFilter merged by time (poses first on ties); return every estimate."""
    return feed(LiveFilter(cfg, anchor_executor), poses, dists)


def feed(live: LiveFilter, poses: PoseTrack, dists: DistanceTrack) -> list[LiveEstimate]:
    """replay_live on a filter of the caller's (whose state it can then read)."""
    out: list[LiveEstimate] = []
    i = j = 0
    n, m = len(poses), len(dists)
    while i < n or j < m:
        if j >= m or (i < n and poses.t_s[i] <= dists.t_s[j]):
            out += live.add_pose(float(poses.t_s[i]), poses.q_wxyz[i], poses.p_mm[i], bool(poses.valid[i]))
            i += 1
        else:
            d = float(dists.d_mm[j])
            out += live.add_distance(float(dists.t_s[j]), None if not np.isfinite(d) else d)
            j += 1
    return out


def run_live(
    poses: PoseTrack, dists: DistanceTrack, tip: np.ndarray, opts: SolveOptions, trace: Path | None
) -> dict[str, Any]:
    cfg = LiveConfig(
        tip_mm=(float(tip[0]), float(tip[1]), float(tip[2])),
        spec=opts.spec,
        time_offset_s=opts.time_offset_s or 0.0,
        tip_cov_mm2=opts.tip_cov_mm2,
    )
    estimates = replay_live(poses, dists, cfg)
    if trace is not None:
        with open(trace, "w", newline="", encoding="utf-8") as f:
            w = csv.writer(f)
            w.writerow(["t_s", "x_mm", "y_mm", "z_mm", "r95_mm", "state"])
            for e in estimates:
                w.writerow(
                    [f"{e.t_s:.6f}", *(f"{v:.5f}" for v in e.position_mm), f"{e.r95_mm:.5f}", e.state.value]
                )
    if not estimates:
        return {"error": "the live filter produced no estimate (no usable pairs)"}
    last = estimates[-1]
    first_ready = next((e for e in estimates if e.stop_ready), None)
    out = last.as_dict()
    out["n_updates"] = len(estimates)
    out["stop_ready_at_s"] = None if first_ready is None else first_ready.t_s - estimates[0].t_s
    return out
