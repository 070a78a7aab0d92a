"""Foxglove's 3-D view of a session: the daemon's messages as foxglove.FrameTransforms and SceneUpdate.

Recorded on `/foxglove/tf` and `/foxglove/scene` (service/recording.py, jsonschema encoding), in metres, so
that Foxglove's 3-D panel draws a recording with no setup (design §5.4):

- `/foxglove/tf`: `<frame>` → `probe` (the probe marker's pose) at up to ~30 Hz, from `probe/tip`;
- `/foxglove/scene`, entity `probe`: an arrow from the marker origin to the tip, locked to the `probe`
  frame (sent again only when the calibrated tip moves);
- entity `tip-path`: the tip's last `PATH_S` seconds as a line strip in `<frame>`, sampled every
  `PATH_STEP_S` and sent every `PATH_EVERY_S`;
- entity `seed`: a sphere primitive shaped as the 95 % ellipsoid (orientation = the eigenvectors,
  size = 2·k·√λ per axis) and a small solid sphere at its centre, at most every `ENTITY_EVERY_S`;
- entity `tool-<name>` for each navigated tool: its tip, a line to the seed and the distance as text, at
  most every `ENTITY_EVERY_S`.

Foxglove draws an entity only when a transform path to the display frame is valid at its timestamp; all
of them carry the time of the message they come from. `<frame>` is the estimate's frame (`tracker`).
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import numpy as np

from seedloc.estimator.geometry import matrix_to_quat, quat_to_matrix_one

CHI2_3_95 = 7.814727903251178  # 95 % quantile of chi-square with 3 degrees of freedom
MM = 1e-3
PATH_S = 20.0
PATH_STEP_S = 0.1
PATH_EVERY_S = 1.0  # 200 points, ~12 kB a second in the recording
PROBE_FRAME = "probe"
# The seed and the tools change slowly on screen: at most ten scene updates a second each keeps the
# recording small (an entity is about 1 kB of JSON; estimates come at 45 Hz, tool poses at 60 Hz).
ENTITY_EVERY_S = 0.1
TF_EVERY_S = 0.03  # the probe's transform at up to ~30 Hz: smooth on screen, half the pose rate's bytes

_SEED_COLOR = {"r": 0.1, "g": 0.8, "b": 0.3, "a": 0.35}
_CENTRE_COLOR = {"r": 0.1, "g": 0.8, "b": 0.3, "a": 1.0}
_PROBE_COLOR = {"r": 0.9, "g": 0.6, "b": 0.1, "a": 1.0}
_PATH_COLOR = {"r": 0.3, "g": 0.5, "b": 1.0, "a": 0.8}
_TOOL_COLOR = {"r": 0.9, "g": 0.2, "b": 0.7, "a": 1.0}
_IDENTITY = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}


def stamp(t_unix_s: float) -> dict[str, int]:
    sec = math.floor(t_unix_s)
    nsec = min(999_999_999, round((t_unix_s - sec) * 1e9))
    return {"sec": max(0, int(sec)), "nsec": int(nsec)}


def _xyz_m(v_mm: Any) -> dict[str, float]:
    return {"x": float(v_mm[0]) * MM, "y": float(v_mm[1]) * MM, "z": float(v_mm[2]) * MM}


def _entity(t: dict[str, int], frame: str, entity_id: str, frame_locked: bool = False) -> dict[str, Any]:
    return {
        "timestamp": t,
        "frame_id": frame,
        "id": entity_id,
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": frame_locked,
        "metadata": [],
        "arrows": [],
        "cubes": [],
        "spheres": [],
        "cylinders": [],
        "lines": [],
        "triangles": [],
        "texts": [],
        "models": [],
    }


def _quat_xyzw(r: np.ndarray) -> dict[str, float]:
    """Scalar-last quaternion of a rotation matrix, as Foxglove wants it."""
    w, x, y, z = (float(v) for v in matrix_to_quat(r))
    return {"x": x, "y": y, "z": z, "w": w}


def seed_entity(seed: dict[str, Any]) -> dict[str, Any]:
    """The seed as a SceneEntity: its 95 % ellipsoid (translucent) and its centre."""
    t = stamp(float(seed["t_unix_s"]))
    e = _entity(t, str(seed["frame"]), "seed")
    pos = _xyz_m(seed["position_mm"])
    cov = np.asarray(seed["covariance_mm2"], dtype=float).reshape(3, 3)
    if np.all(np.isfinite(cov)):
        lam, vec = np.linalg.eigh(0.5 * (cov + cov.T))
        if np.linalg.det(vec) < 0:  # a rotation, so that it has a quaternion
            vec[:, 0] = -vec[:, 0]
        d = 2.0 * np.sqrt(CHI2_3_95 * np.clip(lam, 0.0, None)) * MM
        e["spheres"].append(
            {
                "pose": {"position": pos, "orientation": _quat_xyzw(vec)},
                "size": {"x": float(d[0]), "y": float(d[1]), "z": float(d[2])},
                "color": _SEED_COLOR,
            }
        )
    centre = 1.0 * MM
    e["spheres"].append(
        {
            "pose": {"position": pos, "orientation": _IDENTITY},
            "size": {"x": centre, "y": centre, "z": centre},
            "color": _CENTRE_COLOR,
        }
    )
    return e


def tool_entity(tool: dict[str, Any]) -> dict[str, Any]:
    """A navigated tool: a sphere at its tip and, once there is an estimate, a line to the seed and the
    distance as text."""
    t = stamp(float(tool["t_unix_s"]))
    e = _entity(t, str(tool["frame"]), f"tool-{tool['tool']}")
    tip = _xyz_m(tool["tip_mm"])
    size = 3.0 * MM
    e["spheres"].append(
        {
            "pose": {"position": tip, "orientation": _IDENTITY},
            "size": {"x": size, "y": size, "z": size},
            "color": _TOOL_COLOR,
        }
    )
    d = tool.get("distance_mm")
    if d is not None and tool.get("direction") is not None:
        seed_mm = np.asarray(tool["tip_mm"], dtype=float) + d * np.asarray(tool["direction"], dtype=float)
        e["lines"].append(
            {
                "type": 0,
                "pose": {"position": _xyz_m((0, 0, 0)), "orientation": _IDENTITY},
                "thickness": 1.5,
                "scale_invariant": True,
                "points": [tip, _xyz_m(seed_mm)],
                "color": _TOOL_COLOR,
                "colors": [],
                "indices": [],
            }
        )
        sd = tool.get("distance_sd_mm")
        label = f"{tool['tool']} {d:.1f} mm" + (f" ± {sd:.1f}" if sd is not None else "")
        e["texts"].append(
            {
                "pose": {"position": tip, "orientation": _IDENTITY},
                "billboard": True,
                "font_size": 14.0,
                "scale_invariant": True,
                "color": _TOOL_COLOR,
                "text": label,
            }
        )
    return e


class FoxgloveScene:
    """Keeps the tip path and the probe arrow; `messages` turns one daemon message into recording messages
    (channel, payload) for the recorder's `foxglove/tf` and `foxglove/scene` channels."""

    def __init__(self) -> None:
        self._path: deque[tuple[float, dict[str, float]]] = deque(maxlen=int(PATH_S / PATH_STEP_S) + 1)
        self._last_path_point_s = -math.inf
        self._last_path_sent_s = -math.inf
        self._tip_in_marker_mm: np.ndarray | None = None
        self._entity_sent_s: dict[str, float] = {}

    def messages(self, key: str, payload: dict[str, Any]) -> list[tuple[str, dict[str, Any]]]:
        if key == "seed":
            if not self._due("seed", payload):
                return []
            return [("foxglove/scene", {"deletions": [], "entities": [seed_entity(payload)]})]
        if key == "probe/tip":
            return self._tip(payload)
        if key.startswith("tool/"):
            if not self._due(key, payload):
                return []
            return [("foxglove/scene", {"deletions": [], "entities": [tool_entity(payload)]})]
        return []

    def _due(self, entity: str, payload: dict[str, Any]) -> bool:
        return self._due_every(entity, float(payload["t_unix_s"]), ENTITY_EVERY_S)

    def _due_every(self, what: str, t: float, every_s: float) -> bool:
        last = self._entity_sent_s.get(what)
        if last is not None and 0 <= t - last < every_s:
            return False
        self._entity_sent_s[what] = t
        return True

    def _tip(self, tip: dict[str, Any]) -> list[tuple[str, dict[str, Any]]]:
        t_s = float(tip["t_unix_s"])
        t = stamp(t_s)
        frame = str(tip["frame"])
        out: list[tuple[str, dict[str, Any]]] = []
        entities: list[dict[str, Any]] = []
        q, p = tip.get("marker_q_wxyz"), tip.get("marker_p_mm")
        if q is not None and p is not None and self._due_every("tf", t_s, TF_EVERY_S):
            r = quat_to_matrix_one(q)
            out.append(
                (
                    "foxglove/tf",
                    {
                        "transforms": [
                            {
                                "timestamp": t,
                                "parent_frame_id": frame,
                                "child_frame_id": PROBE_FRAME,
                                "translation": _xyz_m(p),
                                "rotation": {
                                    "x": float(q[1]),
                                    "y": float(q[2]),
                                    "z": float(q[3]),
                                    "w": float(q[0]),
                                },
                            }
                        ]
                    },
                )
            )
            tip_in_marker = r.T @ (np.asarray(tip["tip_mm"], dtype=float) - np.asarray(p, dtype=float))
            moved = (
                self._tip_in_marker_mm is None
                or np.linalg.norm(tip_in_marker - self._tip_in_marker_mm) > 0.01
            )
            if moved and np.linalg.norm(tip_in_marker) > 0:
                self._tip_in_marker_mm = tip_in_marker
                entities.append(self._probe_entity(t, tip_in_marker))
        if t_s - self._last_path_point_s >= PATH_STEP_S:
            self._last_path_point_s = t_s
            self._path.append((t_s, _xyz_m(tip["tip_mm"])))
        if t_s - self._last_path_sent_s >= PATH_EVERY_S and len(self._path) >= 2:
            self._last_path_sent_s = t_s
            e = _entity(t, frame, "tip-path")
            e["lines"].append(
                {
                    "type": 0,
                    "pose": {"position": _xyz_m((0, 0, 0)), "orientation": _IDENTITY},
                    "thickness": 2.0,
                    "scale_invariant": True,
                    "points": [pt for _, pt in self._path],
                    "color": _PATH_COLOR,
                    "colors": [],
                    "indices": [],
                }
            )
            entities.append(e)
        if entities:
            out.append(("foxglove/scene", {"deletions": [], "entities": entities}))
        return out

    def _probe_entity(self, t: dict[str, int], tip_in_marker_mm: np.ndarray) -> dict[str, Any]:
        """An arrow along the probe, from the marker origin to the tip, in the marker's own frame."""
        length = float(np.linalg.norm(tip_in_marker_mm))
        u = tip_in_marker_mm / length
        # The arrow primitive points along its pose's +x: rotate +x onto u (about x × u).
        axis = np.cross([1.0, 0.0, 0.0], u)
        s, c = float(np.linalg.norm(axis)), float(u[0])
        if s < 1e-12:
            orientation = _IDENTITY if c > 0 else {"x": 0.0, "y": 0.0, "z": 1.0, "w": 0.0}
        else:
            half = 0.5 * math.atan2(s, c)
            k = axis / s * math.sin(half)
            orientation = {"x": float(k[0]), "y": float(k[1]), "z": float(k[2]), "w": math.cos(half)}
        e = _entity(t, PROBE_FRAME, "probe", frame_locked=True)
        head = min(10.0, 0.2 * length) * MM
        e["arrows"].append(
            {
                "pose": {"position": _xyz_m((0, 0, 0)), "orientation": orientation},
                "shaft_length": length * MM - head,
                "shaft_diameter": 3.0 * MM,
                "head_length": head,
                "head_diameter": 6.0 * MM,
                "color": _PROBE_COLOR,
            }
        )
        return e
