"""Quaternion maths lives in estimator/geometry.py only; the drivers and the Foxglove scene use it."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np

from seedloc.estimator.geometry import matrix_to_quat, quat_to_matrix, relative_pose

ROOT = Path(__file__).resolve().parents[3]
# A Hamilton product (aw * bw - ...) or Shepperd's matrix-to-quaternion step (0.25 * s): quaternion maths.
QUAT_MATHS = re.compile(r"\b\w*w\w* \* \w*w\w* - \w*x\w* \* \w*x\w*|0\.25 \* s\b")


def test_no_module_outside_geometry_does_its_own_quaternion_maths() -> None:
    offenders = []
    for folder in ("drivers", "service"):
        for path in (ROOT / folder).rglob("*.py"):
            if QUAT_MATHS.search(path.read_text()):
                offenders.append(str(path.relative_to(ROOT)))
    assert offenders == []
    assert QUAT_MATHS.search((ROOT / "estimator" / "geometry.py").read_text())


def test_relative_pose_is_the_reference_frame_view_of_the_marker() -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        q_ref, q = (v / np.linalg.norm(v) for v in rng.normal(size=(2, 4)))
        p_ref, p = rng.normal(scale=100.0, size=(2, 3))
        q_rel, p_rel = relative_pose(tuple(q_ref), tuple(p_ref), tuple(q), tuple(p))
        r_ref = quat_to_matrix(q_ref)
        np.testing.assert_allclose(quat_to_matrix(q_rel), r_ref.T @ quat_to_matrix(q), atol=1e-12)
        np.testing.assert_allclose(p_rel, r_ref.T @ (p - p_ref), atol=1e-9)
        assert q_rel[0] >= 0 and math.isclose(float(np.linalg.norm(q_rel)), 1.0)
        np.testing.assert_allclose(matrix_to_quat(quat_to_matrix(q_rel)), q_rel, atol=1e-12)
