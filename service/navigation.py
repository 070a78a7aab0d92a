"""Tool navigation (design §5.4): how far a further tool of the tracker is from the seed, and where.

For each tool named in `[navigation] tools` (a pointer, a diathermy pen: any tool the tracker also
tracks, with its tip in its marker frame), every valid pose gives one `seedloc/<node>/tool/<name>`
message (`seedloc.tool/1`): the tip in the estimate's frame, the tool axis, and against the latest
estimate the distance from the tip to the seed's centre, the unit direction tip → seed, its standard
deviation along that direction and `ahead_deg`, the angle between the tool axis and that direction.

distance_sd_mm = √(uᵀ (Σ_seed + Σ_tip) u): Σ_seed the estimate's covariance; Σ_tip the tip's own
uncertainty (isotropic `tip_sd_mm`, rotated into the frame) plus the tracker's position noise and its
rotation noise carried to the tip by the lever arm (the sample's covariances, else the configured
spec). Before the first estimate the distance fields are null.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from seedloc.estimator.geometry import quat_to_matrix_one, skew
from seedloc.estimator.samples import PoseSample
from seedloc.service.config import Config
from seedloc.service.pipeline import Output

TOOL_SCHEMA = "seedloc.tool/1"


class Navigator:
    def __init__(self, cfg: Config, wall_offset_s: float) -> None:
        from seedloc.service.interchange import read_tip

        self.cfg = cfg
        self.wall_offset_s = wall_offset_s
        self.latency_s = cfg.latency.camera_s if cfg.devices.camera else cfg.latency.tracker_s
        spec = cfg.estimator.noise_spec()
        self._cov_p = np.diag(np.square(spec.sigma_p_mm))
        self._cov_r = np.eye(3) * np.deg2rad(spec.sigma_r_deg) ** 2
        self.tools: dict[str, tuple[np.ndarray, float]] = {}
        for t in cfg.navigation.tools:
            tip = np.asarray(t.tip_mm, dtype=float) if t.tip_mm is not None else read_tip(t.tip_file)[0]
            self.tools[t.name] = (tip, t.tip_sd_mm)

    def on_pose(self, s: PoseSample, seed: dict[str, Any] | None) -> list[Output]:
        tool = self.tools.get(s.tool)
        if tool is None or not s.valid or not (np.all(np.isfinite(s.q_wxyz)) and np.all(np.isfinite(s.p_mm))):
            return []
        tip_in_marker, tip_sd = tool
        r = quat_to_matrix_one(s.q_wxyz)
        lever = r @ tip_in_marker
        tip = lever + np.asarray(s.p_mm)
        axis = lever / np.linalg.norm(lever)
        msg: dict[str, Any] = {
            "schema": TOOL_SCHEMA,
            "node": self.cfg.node,
            "tool": s.tool,
            "t_unix_s": s.host_ns * 1e-9 - self.latency_s + self.wall_offset_s,
            "frame": self.cfg.estimator.frame,
            "tip_mm": tip.tolist(),
            "axis": axis.tolist(),
            "frame_counter": s.counter,
            "distance_mm": None,
            "direction": None,
            "distance_sd_mm": None,
            "ahead_deg": None,
            "seed_seq": None,
        }
        if seed is not None:
            v = np.asarray(seed["position_mm"], dtype=float) - tip
            d = float(np.linalg.norm(v))
            if d > 0 and math.isfinite(d):
                u = v / d
                cov_p = np.asarray(s.cov_p_mm2) if s.cov_p_mm2 is not None else self._cov_p
                cov_r = np.asarray(s.cov_r_rad2) if s.cov_r_rad2 is not None else self._cov_r
                lx = skew(lever)  # a small rotation δ moves the tip by δ × lever = -[lever]× δ
                cov_tip = tip_sd**2 * np.eye(3) + cov_p + lx @ cov_r @ lx.T
                cov = np.asarray(seed["covariance_mm2"], dtype=float) + cov_tip
                var = float(u @ cov @ u)
                msg.update(
                    distance_mm=d,
                    direction=u.tolist(),
                    distance_sd_mm=math.sqrt(var) if var >= 0 and math.isfinite(var) else None,
                    ahead_deg=math.degrees(math.acos(max(-1.0, min(1.0, float(axis @ u))))),
                    seed_seq=seed.get("seq"),
                )
        return [Output(f"tool/{s.tool}", msg)]
