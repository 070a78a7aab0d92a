"""The live filter's buffers: growable arrays, and the raw samples kept for pairing and re-pairing.

Appends never move rows a view already shows, so an anchor being solved on another thread may hold views
of them (estimator/anchor.py); trims and drops copy or shift rows, and the filter does them only where
no anchor can be looking (LiveFilter._trim at a dispatch, _drop_unpaired past the anchor's rows).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from seedloc.estimator.geometry import quat_to_matrix_one
from seedloc.estimator.sync import DistanceTrack, PoseTrack

FloatArray = NDArray[np.float64]


class Grow:
    """A growable float array (amortised O(1) append, views without copies)."""

    def __init__(self, width: tuple[int, ...]) -> None:
        self._a = np.empty((64, *width))
        self.n = 0

    def append(self, row: FloatArray | float) -> None:
        if self.n == len(self._a):
            self._a = np.concatenate([self._a, np.empty_like(self._a)])
        self._a[self.n] = row
        self.n += 1

    def extend(self, rows: FloatArray) -> None:
        need = self.n + len(rows)
        if need > len(self._a):
            grown = np.empty((max(need, 2 * len(self._a)), *self._a.shape[1:]))
            grown[: self.n] = self._a[: self.n]
            self._a = grown
        self._a[self.n : need] = rows
        self.n = need

    @property
    def view(self) -> FloatArray:
        return self._a[: self.n]

    def drop_first(self, k: int) -> None:
        """Forget the oldest k rows (bounded memory for an always-on filter)."""
        if k <= 0:
            return
        keep = self._a[k : self.n].copy()
        self._a = np.empty((max(64, 2 * len(keep)), *self._a.shape[1:]))
        self._a[: len(keep)] = keep
        self.n = len(keep)

    def drop_range(self, a: int, b: int) -> None:
        """Forget rows a..b-1, keeping the order of the rest."""
        if b <= a:
            return
        self._a[a : self.n - (b - a)] = self._a[b : self.n].copy()
        self.n -= b - a


class RawSamples:
    """Valid poses (unit quaternion, its rotation, position, per-pose covariances) and readings (NaN for
    none), each stream in time order."""

    def __init__(self) -> None:
        self._t, self._q, self._p, self._r = Grow(()), Grow((4,)), Grow((3,)), Grow((3, 3))
        self._cov_p, self._cov_r = Grow((3, 3)), Grow((3, 3))
        self._dt, self._dd = Grow(()), Grow(())

    @property
    def pose_t(self) -> FloatArray:
        return self._t.view

    @property
    def distance_t(self) -> FloatArray:
        return self._dt.view

    def check_pose_time(self, t_s: float) -> None:
        if self._t.n and t_s < self._t.view[-1]:
            raise ValueError(f"pose time {t_s} is earlier than the previous pose {self._t.view[-1]}")

    def add_pose(
        self,
        t_s: float,
        q_wxyz: FloatArray,
        p_mm: FloatArray | Sequence[float],
        cov_p_mm2: FloatArray | Sequence[Sequence[float]],
        cov_r_rad2: FloatArray | Sequence[Sequence[float]],
    ) -> None:
        """A valid pose (its time checked first with check_pose_time: an invalid one must be in order too)."""
        qn = q_wxyz / np.linalg.norm(q_wxyz)
        self._t.append(t_s)
        self._q.append(qn)
        self._r.append(quat_to_matrix_one(qn))
        self._p.append(np.asarray(p_mm, dtype=float))
        self._cov_p.append(np.asarray(cov_p_mm2, dtype=float))
        self._cov_r.append(np.asarray(cov_r_rad2, dtype=float))

    def add_distance(self, t_s: float, d_mm: float | None) -> None:
        if self._dt.n and t_s < self._dt.view[-1]:
            raise ValueError(f"distance time {t_s} is earlier than the previous reading {self._dt.view[-1]}")
        if d_mm is not None and not (np.isfinite(d_mm) and d_mm >= 0):
            raise ValueError(f"distance must be finite and >= 0, got {d_mm}")
        self._dt.append(t_s)
        self._dd.append(np.nan if d_mm is None else float(d_mm))

    def tracks(self) -> tuple[PoseTrack, DistanceTrack]:
        """Views of both streams. Times were checked on arrival, so the tracks are built without
        re-validating them, and the rotations are the ones kept as the poses came."""
        poses = object.__new__(PoseTrack)
        for name, value in (
            ("t_s", self._t.view),
            ("q_wxyz", self._q.view),
            ("p_mm", self._p.view),
            ("valid", np.ones(self._t.n, dtype=bool)),
            ("cov_p_mm2", self._cov_p.view),
            ("cov_r_rad2", self._cov_r.view),
            ("_R_cache", self._r.view),
        ):
            object.__setattr__(poses, name, value)
        return poses, DistanceTrack(self._dt.view, self._dd.view)

    def _pose_columns(self) -> tuple[Grow, ...]:
        return (self._t, self._q, self._p, self._r, self._cov_p, self._cov_r)

    def drop_first(self, n_poses: int, n_distances: int) -> None:
        """Forget the oldest poses and readings (new arrays: views held elsewhere stay valid)."""
        for g in self._pose_columns():
            g.drop_first(n_poses)
        self._dt.drop_first(n_distances)
        self._dd.drop_first(n_distances)

    def drop_ranges(self, poses: tuple[int, int], distances: tuple[int, int]) -> None:
        """Forget the poses a..b-1 and the readings c..d-1, keeping the order of the rest (in place)."""
        for g in self._pose_columns():
            g.drop_range(*poses)
        self._dt.drop_range(*distances)
        self._dd.drop_range(*distances)
