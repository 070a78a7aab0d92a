"""The interchange CSV files (design §5.2) and tip-calibration JSON, read strictly.

poses.csv:     t_s,qw,qx,qy,qz,x_mm,y_mm,z_mm[,valid]   (marker -> tracker; valid 0/1, default 1; a row
                                                        with valid 0 may leave all pose fields blank)
distances.csv: t_s,d_mm                                 (empty d_mm = no reading)

Every problem is reported as `FILE:LINE: what is wrong` through UserError; nothing is silently skipped.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np

from seedloc.estimator.solve import check_tip_covariance
from seedloc.estimator.sync import DistanceTrack, PoseTrack
from seedloc.service.config import read_user_file
from seedloc.service.errors import UserError

POSE_COLUMNS = ["t_s", "qw", "qx", "qy", "qz", "x_mm", "y_mm", "z_mm"]
DISTANCE_COLUMNS = ["t_s", "d_mm"]


def _rows(
    path: Path, required: list[str], optional: list[str]
) -> tuple[list[str], list[tuple[int, list[str]]]]:
    text = read_user_file(path, UserError)
    reader = csv.reader(text.splitlines())
    try:
        header = [h.strip() for h in next(reader)]
    except StopIteration:
        raise UserError(f"{path}: empty file; expected a header row {','.join(required)}") from None
    missing = [c for c in required if c not in header]
    if missing:
        raise UserError(
            f"{path}:1: missing column(s) {', '.join(missing)}; the header must be {','.join(required)}"
        )
    unknown = [c for c in header if c not in required + optional]
    if unknown:
        raise UserError(
            f"{path}:1: unknown column(s) {', '.join(unknown)}; allowed: {','.join(required + optional)}"
        )
    rows = []
    for lineno, row in enumerate(reader, start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != len(header):
            raise UserError(f"{path}:{lineno}: {len(row)} fields, the header has {len(header)}")
        rows.append((lineno, row))
    if not rows:
        raise UserError(f"{path}: no data rows after the header")
    return header, rows


def _number(path: Path, lineno: int, column: str, text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise UserError(f"{path}:{lineno}: {column} is not a number: {text.strip()!r}") from None
    if not math.isfinite(v):
        raise UserError(f"{path}:{lineno}: {column} is {text.strip()}; only finite numbers are allowed")
    return v


def _check_times(path: Path, lines: list[int], t: np.ndarray) -> None:
    bad = np.nonzero(np.diff(t) < 0)[0]
    if len(bad):
        i = int(bad[0]) + 1
        raise UserError(
            f"{path}:{lines[i]}: t_s {t[i]} is earlier than the row before ({t[i - 1]}); rows must be in time order"
        )


def read_poses(path: str | Path) -> PoseTrack:
    p = Path(path)
    header, rows = _rows(p, POSE_COLUMNS, ["valid"])
    col = {c: header.index(c) for c in header}
    n = len(rows)
    t = np.empty(n)
    q = np.empty((n, 4))
    xyz = np.empty((n, 3))
    valid = np.ones(n, dtype=bool)
    lines = []
    for i, (lineno, row) in enumerate(rows):
        lines.append(lineno)
        t[i] = _number(p, lineno, "t_s", row[col["t_s"]])
        if "valid" in col:
            v = row[col["valid"]].strip()
            if v not in ("0", "1", ""):
                raise UserError(f"{p}:{lineno}: valid must be 0 or 1, got {v!r}")
            valid[i] = v != "0"
        pose_fields = [row[col[c]].strip() for c in POSE_COLUMNS[1:]]
        if not valid[i] and all(f == "" for f in pose_fields):
            # A tracker export writes a missing tool as a row with valid = 0 and no pose.
            q[i], xyz[i] = (1.0, 0.0, 0.0, 0.0), 0.0
            continue
        for j, c in enumerate(("qw", "qx", "qy", "qz")):
            q[i, j] = _number(p, lineno, c, row[col[c]])
        for j, c in enumerate(("x_mm", "y_mm", "z_mm")):
            xyz[i, j] = _number(p, lineno, c, row[col[c]])
        if valid[i]:
            norm = float(np.linalg.norm(q[i]))
            if norm < 1e-6:
                raise UserError(f"{p}:{lineno}: zero quaternion (qw,qx,qy,qz all 0) in a row marked valid")
            if abs(norm - 1.0) > 1e-2:
                raise UserError(f"{p}:{lineno}: quaternion norm is {norm:.4f}, not 1; write unit quaternions")
    _check_times(p, lines, t)
    return PoseTrack.from_arrays(t, q, xyz, valid)


def read_distances(path: str | Path) -> DistanceTrack:
    p = Path(path)
    header, rows = _rows(p, DISTANCE_COLUMNS, [])
    col = {c: header.index(c) for c in header}
    n = len(rows)
    t = np.empty(n)
    d = np.empty(n)
    lines = []
    for i, (lineno, row) in enumerate(rows):
        lines.append(lineno)
        t[i] = _number(p, lineno, "t_s", row[col["t_s"]])
        text = row[col["d_mm"]].strip()
        if text == "":
            d[i] = np.nan
            continue
        d[i] = _number(p, lineno, "d_mm", text)
        if d[i] < 0:
            raise UserError(
                f"{p}:{lineno}: d_mm is negative ({d[i]}); a distance is >= 0, leave it empty for no reading"
            )
    _check_times(p, lines, t)
    return DistanceTrack(t, d)


def write_poses(path: str | Path, poses: PoseTrack) -> None:
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow([*POSE_COLUMNS, "valid"])
        for i in range(len(poses)):
            w.writerow(
                [f"{poses.t_s[i]:.6f}"]
                + [f"{v:.9f}" for v in poses.q_wxyz[i]]
                + [f"{v:.5f}" for v in poses.p_mm[i]]
                + [int(poses.valid[i])]
            )


def write_distances(path: str | Path, distances: DistanceTrack) -> None:
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(DISTANCE_COLUMNS)
        for t, d in zip(distances.t_s, distances.d_mm, strict=True):
            w.writerow([f"{t:.6f}", "" if not np.isfinite(d) else f"{d:.5f}"])


def _finite_number(v: object) -> bool:
    try:
        return isinstance(v, int | float) and math.isfinite(v)
    except OverflowError:  # a JSON integer beyond the float range
        return False


def read_tip(path: str | Path) -> tuple[np.ndarray, float | None, np.ndarray | None]:
    """Tip (marker frame, mm), the calibrated time offset and the tip's covariance (mm²) from a
    `calibrate-tip` output file; the last two may be absent (None)."""
    p = Path(path)
    try:
        obj = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise UserError(f"{p}: no such file") from None
    except (OSError, ValueError) as exc:
        raise UserError(f"{p}: not a JSON tip file: {exc}") from None
    except RecursionError:  # brackets nested deeper than the json module recurses
        raise UserError(f"{p}: not a JSON tip file: nested too deeply") from None
    tip = obj.get("tip_mm") if isinstance(obj, dict) else None
    if not (isinstance(tip, list) and len(tip) == 3 and all(_finite_number(v) for v in tip)):
        raise UserError(f"{p}: tip_mm must be a list of 3 finite numbers (mm, marker frame)")
    tau = obj.get("time_offset_s")
    if tau is not None and not _finite_number(tau):
        raise UserError(f"{p}: time_offset_s must be a number of seconds or absent")
    cov = obj.get("tip_covariance_mm2")
    if cov is not None:
        try:
            cov = check_tip_covariance(cov)
        except ValueError as exc:
            raise UserError(f"{p}: tip_covariance_mm2: {exc}, or absent") from None
    return np.asarray(tip, dtype=float), (None if tau is None else float(tau)), cov
