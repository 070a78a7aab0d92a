"""The daemon's core, without threads or I/O: samples and commands in, messages out.

The state machine of design §5: idle → [time-calibration] → tip-calibration | localizing → idle, plus
tracking (live localisation that follows a moving seed). The daemon feeds it from its reader threads
and command queryables and sends what it returns to zenoh and the recording; `seedloc replay` feeds it
the recorded inputs in their recorded order and gets the same outputs, because nothing here reads a
clock: wall time is the monotonic sample time plus an offset fixed at start (and recorded).
"""

from __future__ import annotations

import enum
import json
import logging
import math
import time
from collections import deque
from concurrent.futures import Executor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from seedloc.estimator import quality, solve
from seedloc.estimator.geometry import quat_to_matrix_one
from seedloc.estimator.live import LiveConfig, LiveEstimate, LiveFilter
from seedloc.estimator.samples import DistanceSample, PoseSample
from seedloc.estimator.sync import DistanceTrack, PoseTrack
from seedloc.service.calibration_detail import detail_message
from seedloc.service.config import Config

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]

# A calibration acquisition takes a minute or two. One left running keeps only its newest 5 minutes (60 Hz
# poses, 45 Hz readings): bounded memory, and a solve that stays a few seconds long.
CALIBRATION_MAX_POSES = 18_000
CALIBRATION_MAX_DISTANCES = 13_500

SEED_SCHEMA = "seedloc.seed/1"


class State(enum.StrEnum):
    """The pipeline's state (design §5); its value is what status and command replies say."""

    IDLE = "idle"
    LOCALIZING = "localizing"
    TRACKING = "tracking"
    TIP_CALIBRATION = "tip-calibration"
    TIME_CALIBRATION = "time-calibration"


STATES = tuple(s.value for s in State)
START_MODES = {
    "localize": State.LOCALIZING,
    "tracking": State.TRACKING,
    "tip-calibration": State.TIP_CALIBRATION,
    "time-calibration": State.TIME_CALIBRATION,
}
CALIBRATING = (State.TIP_CALIBRATION, State.TIME_CALIBRATION)  # samples are kept for a batch solve
MESSAGES = {
    State.IDLE: "idle",
    State.LOCALIZING: "localizing: move the probe around the seed, from above",
    State.TRACKING: "tracking: live localisation following the seed",
    State.TIP_CALIBRATION: "tip calibration: circle the seed above, then flipped below, tilting the probe 15–20°",
    State.TIME_CALIBRATION: "time calibration: move the probe towards and away from the seed",
}
VERBS = ("start", "stop", "reset", "calibrate-time", "calibrate-tip", "estimate", "status")
MAX_COMMAND_BYTES = 4096


class CommandError(ValueError):
    """A command that cannot be carried out; the state is unchanged. The message says why."""


@dataclass(frozen=True)
class Command:
    verb: str
    args: dict[str, Any]
    host_ns: int

    def as_dict(self) -> dict[str, Any]:
        return {"verb": self.verb, "args": self.args, "host_ns": self.host_ns}


@dataclass(frozen=True)
class Output:
    """A message for zenoh (`key` under seedloc/<node>/) and, if `record` is set, for the recording."""

    key: str
    payload: dict[str, Any]
    record: str | None = None


@dataclass(frozen=True)
class Calibration:
    """The tip calibration in use (marker frame) and the time offset τ."""

    tip_mm: tuple[float, float, float]
    time_offset_s: float
    source: str
    detail: dict[str, Any] = field(default_factory=dict)

    @property
    def tip_cov_mm2(self) -> tuple[tuple[float, float, float], ...] | None:
        """The tip's covariance from its calibration (detail's tip_covariance_mm2), None if not known."""
        c = self.detail.get("tip_covariance_mm2")
        return None if c is None else solve.tip_cov_rows(c)

    def as_dict(self) -> dict[str, Any]:
        return {
            "tip_mm": list(self.tip_mm),
            "time_offset_s": self.time_offset_s,
            "source": self.source,
            **self.detail,
        }


def parse_command(
    verb: str, payload: bytes | str | None, parameters: dict[str, str] | None, host_ns: int
) -> Command:
    """Validate a command from the wire: known verb, a JSON object payload of bounded size, known options."""
    if verb not in VERBS:
        raise CommandError(f"unknown command {verb!r}; commands: {', '.join(VERBS)}")
    raw = payload.encode() if isinstance(payload, str) else (payload or b"")
    if len(raw) > MAX_COMMAND_BYTES:
        raise CommandError(f"command payload is {len(raw)} bytes; the limit is {MAX_COMMAND_BYTES}")
    args: dict[str, Any] = {}
    if raw.strip():
        try:
            obj = json.loads(raw)
        except (ValueError, UnicodeDecodeError) as exc:
            raise CommandError(f"command payload is not JSON: {exc}") from None
        except RecursionError:  # 4 kB of brackets nest deeper than the json module recurses
            raise CommandError("command payload is not JSON: nested too deeply") from None
        if not isinstance(obj, dict):
            raise CommandError('command payload must be a JSON object, e.g. {"mode": "localize"}')
        args.update(obj)
    for k, v in (parameters or {}).items():
        args.setdefault(k, v)
    allowed = {"start": {"mode"}}.get(verb, set())
    unknown = sorted(set(args) - allowed)
    if unknown:
        raise CommandError(
            f"{verb}: unknown option(s) {', '.join(unknown)}; allowed: {', '.join(sorted(allowed)) or 'none'}"
        )
    if verb == "start":
        mode = args.get("mode")
        if not isinstance(mode, str) or mode not in START_MODES:  # a JSON list or object is unhashable
            raise CommandError(f"start: mode must be one of {', '.join(START_MODES)}, got {mode!r}")
    return Command(verb, args, host_ns)


def finite_pose(s: PoseSample) -> bool:
    """A valid pose with every number finite (math on the tuples: numpy costs 10 µs a pose here)."""
    return s.valid and all(map(math.isfinite, s.q_wxyz)) and all(map(math.isfinite, s.p_mm))


def pose_json(device: str, s: PoseSample) -> dict[str, Any]:
    finite = finite_pose(s)
    return {
        "host_ns": s.host_ns,
        "device": device,
        "tool": s.tool,
        "counter": s.counter,
        "status": s.status.value,
        "q_wxyz": list(s.q_wxyz) if finite else None,
        "p_mm": list(s.p_mm) if finite else None,
        "quality": None if not np.isfinite(s.quality) else s.quality,
        "cov_p_mm2": None if s.cov_p_mm2 is None else [list(r) for r in s.cov_p_mm2],
        "cov_r_rad2": None if s.cov_r_rad2 is None else [list(r) for r in s.cov_r_rad2],
    }


def distance_json(device: str, s: DistanceSample) -> dict[str, Any]:
    return {
        "host_ns": s.host_ns,
        "device": device,
        "counter": s.counter,
        "d_mm": s.d_mm,
        "status_bits": s.status_bits,
    }


class Pipeline:
    """One acquisition at a time; owned by one thread."""

    def __init__(
        self,
        cfg: Config,
        calibration: Calibration | None,
        wall_offset_s: float,
        state_dir: Path | None,
        anchor_executor: Executor | None = None,
        adoptions: frozenset[int] | None = None,
    ) -> None:
        """anchor_executor: where the live filter solves its anchors (the daemon's worker thread, so the
        samples never wait for them); None solves them in this thread.
        adoptions: the `seq` of the seed messages that adopted an anchor, from a recording (replay), so the
        filters adopt at the same estimates; None: as soon as each anchor is solved."""
        self.cfg = cfg
        self.anchor_executor = anchor_executor
        self.adoptions = adoptions
        self.calibration = calibration
        self.wall_offset_s = wall_offset_s
        self.state_dir = state_dir
        self.spec = cfg.estimator.noise_spec()
        self.pose_latency_s = cfg.latency.camera_s if cfg.devices.camera else cfg.latency.tracker_s
        self.probe_latency_s = cfg.latency.probe_s
        self.state = State.IDLE
        self.seq = 0
        self.live: LiveFilter | None = None
        self.latest: dict[str, Any] | None = None
        # The plot data of the calibration in use (service/calibration_detail.py), answered on
        # `calibration/detail`: this pipeline's last solve, or what the daemon loaded beside the tip file.
        self.calibration_detail: dict[str, Any] | None = None
        self.message = ""
        self._poses: deque[PoseSample] = deque(maxlen=CALIBRATION_MAX_POSES)
        self._dists: deque[DistanceSample] = deque(maxlen=CALIBRATION_MAX_DISTANCES)
        self._window_warned = False
        self.n_poses = 0
        self.n_distances = 0
        self.n_out_of_order = 0
        self._last_pose_t = -np.inf
        self._last_distance_t = -np.inf
        start_mode = cfg.estimator.mode
        if calibration is not None:
            self._start(START_MODES[start_mode])
        else:
            self.message = "no tip calibration loaded: send cmd/start with mode=tip-calibration"

    # ----- samples -----------------------------------------------------------------------------------
    def on_pose(self, device: str, s: PoseSample) -> list[Output]:
        self.n_poses += 1
        out: list[Output] = []
        if s.tool != "probe":
            return out
        t = s.host_ns * 1e-9 - self.pose_latency_s
        tip = self.tip_in_use_mm()
        if tip is not None and finite_pose(s):
            r = quat_to_matrix_one(s.q_wxyz)
            pos = r @ tip + np.asarray(s.p_mm)
            axis = r @ (tip / np.linalg.norm(tip))
            out.append(
                Output(
                    "probe/tip",
                    {
                        "schema": "seedloc.tip/1",
                        "node": self.cfg.node,
                        "t_unix_s": t + self.wall_offset_s,
                        "frame": self.cfg.estimator.frame,
                        "tip_mm": pos.tolist(),
                        "axis": axis.tolist(),
                        "tip_in_marker_mm": tip.tolist(),
                        "frame_counter": s.counter,
                        "marker_q_wxyz": list(s.q_wxyz),
                        "marker_p_mm": list(s.p_mm),
                    },
                )
            )
        if t < self._last_pose_t:
            return out + [self._out_of_order("pose", device, t, self._last_pose_t, s.host_ns)]
        self._last_pose_t = t
        if self.state in CALIBRATING:
            out += self._window_full(self._poses, "poses", s.host_ns)
            self._poses.append(s)
        elif self.live is not None:
            for e in self.live.add_pose(t, s.q_wxyz, s.p_mm, s.valid, s.cov_p_mm2, s.cov_r_rad2):
                out += self._estimate_outputs(e, s.host_ns)
        return out

    def _out_of_order(self, kind: str, device: str, t: float, last: float, host_ns: int) -> Output:
        """A sample stamped before its predecessor (a device that reconnected with a new clock fit): it is
        recorded and counted, never fed to the estimator, and the daemon keeps running."""
        self.n_out_of_order += 1
        log.warning(
            "%s sample from %s is %.1f ms older than the previous one; not used",
            kind,
            device,
            1e3 * (last - t),
        )
        return self._event("out-of-order", {"stream": kind, "device": device, "late_s": last - t}, host_ns)

    def on_distance(self, device: str, s: DistanceSample) -> list[Output]:
        self.n_distances += 1
        t = s.host_ns * 1e-9 - self.probe_latency_s
        bad = s.d_mm is not None and not (np.isfinite(s.d_mm) and s.d_mm >= 0)
        out = [
            Output(
                "probe/distance",
                {
                    "schema": "seedloc.distance/1",
                    "node": self.cfg.node,
                    "t_unix_s": t + self.wall_offset_s,
                    "d_mm": None if bad else s.d_mm,
                    "in_range": s.d_mm is not None and not bad,
                    "seq": s.counter,
                },
            )
        ]
        if t < self._last_distance_t:
            return out + [self._out_of_order("distance", device, t, self._last_distance_t, s.host_ns)]
        self._last_distance_t = t
        if bad:  # a driver bug, not a reading: reported, never fed to the estimator
            return out + [self._event("bad-distance", {"device": device}, s.host_ns)]
        if self.state in CALIBRATING:
            out += self._window_full(self._dists, "distances", s.host_ns)
            self._dists.append(s)
        elif self.live is not None:
            for e in self.live.add_distance(t, s.d_mm):
                out += self._estimate_outputs(e, s.host_ns)
        return out

    def _estimate_outputs(self, e: LiveEstimate, trigger_ns: int) -> list[Output]:
        msg = self.seed_message(e)
        msg["read_mono_s"] = trigger_ns * 1e-9  # when the sample that completed this estimate was read
        self.latest = msg
        out = [Output("seed", msg, record="estimate")]
        if e.anchored and e.guidance is not None:
            g = e.guidance
            out.append(
                Output(
                    "guidance",
                    {
                        "schema": "seedloc.guidance/1",
                        "node": self.cfg.node,
                        "t_unix_s": msg["t_unix_s"],
                        "frame": self.cfg.estimator.frame,
                        "move_toward": list(g.move_toward),
                        "weak_axis": list(g.weak_axis),
                        "uncovered_cells": list(g.uncovered_cells),
                        "cells": list(e.cells),
                        "stop_ready": e.stop_ready,
                    },
                )
            )
        return out

    def seed_message(self, e: LiveEstimate) -> dict[str, Any]:
        d = e.as_dict()
        self.seq += 1
        return {
            "schema": SEED_SCHEMA,
            "node": self.cfg.node,
            "seq": self.seq,
            "t_unix_s": e.t_s + self.wall_offset_s,
            "t_mono_s": e.t_s,
            "frame": self.cfg.estimator.frame,
            "mode": "tracking" if self.state is State.TRACKING else "localize",
            "position_mm": d["position_mm"],
            "covariance_mm2": d["covariance_mm2"],
            "r95_mm": d["r95_mm"],
            "weak_axis": d["weak_axis"],
            "state": d["state"],
            "stop_ready": d["stop_ready"],
            "n_pairs": d["n_pairs"],
            "n_used": d["n_used"],
            "n_rejected": d["n_rejected"],
            "residual_rms_mm": d["residual_rms_mm"],
            "residual_ratio": d["residual_ratio"],
            "gdop": d["gdop"],
            "coverage": d["coverage"],
            "time_offset_s": d["time_offset_s"],
            "time_offset_sd_s": d["time_offset_sd_s"],
            "time_offset_identified": d["time_offset_identified"],
            "anchored": e.anchored,
            "noise": None if self.live is None else self.live.spec.as_dict(),
        }

    # ----- commands ----------------------------------------------------------------------------------
    def on_command(self, cmd: Command) -> tuple[dict[str, Any], list[Output]]:
        """Carry out a command; CommandError leaves the state as it was."""
        handlers = {
            "status": self._cmd_status,
            "estimate": self._cmd_estimate,
            "start": self._cmd_start,
            "reset": self._cmd_reset,
            "stop": self._cmd_stop,
            "calibrate-tip": self._cmd_calibrate_tip,
            "calibrate-time": self._cmd_calibrate_time,
        }
        handler = handlers.get(cmd.verb)
        if handler is None:
            raise CommandError(f"unknown command {cmd.verb!r}; commands: {', '.join(VERBS)}")
        return handler(cmd)

    def _cmd_status(self, cmd: Command) -> tuple[dict[str, Any], list[Output]]:
        return self.status(), []

    def _cmd_estimate(self, cmd: Command) -> tuple[dict[str, Any], list[Output]]:
        if self.latest is None:
            raise CommandError(f"no estimate yet (state {self.state}); start localize and move the probe")
        return self.latest, []

    def _cmd_start(self, cmd: Command) -> tuple[dict[str, Any], list[Output]]:
        target = START_MODES[cmd.args["mode"]]
        if target is not State.TIP_CALIBRATION and self.calibration is None:
            raise CommandError(
                f"cannot start {cmd.args['mode']}: no tip calibration; start mode=tip-calibration first"
            )
        self._start(target)
        return {"ok": True, "state": self.state}, [
            self._event("start", {"mode": cmd.args["mode"]}, cmd.host_ns)
        ]

    def _cmd_reset(self, cmd: Command) -> tuple[dict[str, Any], list[Output]]:
        self._start(self.state)
        return {"ok": True, "state": self.state}, [self._event("reset", {}, cmd.host_ns)]

    def _cmd_stop(self, cmd: Command) -> tuple[dict[str, Any], list[Output]]:
        result: dict[str, Any] = {"ok": True, "previous": self.state}
        outs: list[Output] = []
        if self.state is State.TIP_CALIBRATION:
            result["calibration"], outs = self._calibrate_tip(cmd.host_ns)
        elif self.state is State.TIME_CALIBRATION:
            result["calibration"], outs = self._calibrate_time(cmd.host_ns)
        elif self.latest is not None:
            result["estimate"] = self.latest
        self._start(State.IDLE)
        result["state"] = self.state
        return result, [*outs, self._event("stop", {"previous": result["previous"]}, cmd.host_ns)]

    def _cmd_calibrate_tip(self, cmd: Command) -> tuple[dict[str, Any], list[Output]]:
        return self._cmd_calibrate(cmd, State.TIP_CALIBRATION, "and move the probe first")

    def _cmd_calibrate_time(self, cmd: Command) -> tuple[dict[str, Any], list[Output]]:
        return self._cmd_calibrate(cmd, State.TIME_CALIBRATION, "first")

    def _cmd_calibrate(self, cmd: Command, needs: State, then: str) -> tuple[dict[str, Any], list[Output]]:
        """calibrate-tip / calibrate-time: solve what the calibration state acquired, then go idle."""
        if self.state is not needs:
            raise CommandError(
                f"{cmd.verb} needs state {needs} (now {self.state}); send start mode={needs} {then}"
            )
        solve_it = self._calibrate_tip if needs is State.TIP_CALIBRATION else self._calibrate_time
        res, outs = solve_it(cmd.host_ns)
        self._start(State.IDLE)
        return {"ok": True, "calibration": res, "state": self.state}, outs

    def _start(self, state: State) -> None:
        self.state = state
        self._poses.clear()
        self._dists.clear()
        self._window_warned = False
        self.live = None
        self.latest = None if state is not State.IDLE else self.latest
        if state in (State.LOCALIZING, State.TRACKING) and self.calibration is not None:
            self.live = LiveFilter(
                LiveConfig(
                    tip_mm=self.calibration.tip_mm,
                    spec=self.spec,
                    time_offset_s=self.calibration.time_offset_s,
                    tip_cov_mm2=self._tip_cov(),
                    tracking=state is State.TRACKING,
                    stop_rule=quality.StopRule(r95_mm=self.cfg.estimator.stop_r95_mm),
                ),
                self.anchor_executor,
                self._adopt_at(),
            )
        self.message = MESSAGES[state]

    def _tip_cov(self) -> tuple[tuple[float, float, float], ...] | None:
        """The tip's covariance with the configured range-offset budget along its axis."""
        assert self.calibration is not None
        cal, sd = self.calibration, self.cfg.estimator.range_offset_sd_mm
        return solve.with_range_offset(cal.tip_cov_mm2, cal.tip_mm, sd)

    def _adopt_at(self) -> frozenset[int] | None:
        """The recorded adoptions as a new filter counts its estimates: its first gets seq + 1."""
        if self.adoptions is None:
            return None
        return frozenset(s - self.seq - 1 for s in self.adoptions if s > self.seq)

    def _window_full(self, buf: deque[Any], what: str, host_ns: int) -> list[Output]:
        """The one event that says a calibration acquisition left running now keeps only its newest samples."""
        if len(buf) < (buf.maxlen or 0) or self._window_warned:
            return []
        self._window_warned = True
        msg = f"calibration acquisition is long: keeping the newest {buf.maxlen} {what}; finish it with calibrate-tip or calibrate-time"
        log.warning(msg)
        return [
            self._event(
                "calibration-window-full", {"stream": what, "kept": buf.maxlen, "message": msg}, host_ns
            )
        ]

    def _tracks(self) -> tuple[PoseTrack, DistanceTrack]:
        probe = [p for p in self._poses if p.tool == "probe"]
        return PoseTrack.from_samples(probe, self.pose_latency_s), DistanceTrack.from_samples(
            self._dists, self.probe_latency_s
        )

    def _calibrate_tip(self, host_ns: int) -> tuple[dict[str, Any], list[Output]]:
        poses, dists = self._tracks()
        opts = solve.SolveOptions(spec=self.spec, time_offset_s=None)
        try:
            sol = solve.calibrate_tip(poses, dists, opts)
        except (solve.SolveError, ValueError) as exc:
            raise CommandError(f"tip calibration failed: {exc}") from None
        detail = sol.as_dict()
        date_unix_s = host_ns * 1e-9 + self.wall_offset_s
        detail["date_unix_s"] = date_unix_s
        tip = (float(sol.tip_mm[0]), float(sol.tip_mm[1]), float(sol.tip_mm[2]))
        self.calibration = Calibration(tip, sol.time_offset_s, "tip-calibration", detail)
        result = self.calibration.as_dict()
        self._keep_detail("tip-calibration", result, sol, poses, dists, date_unix_s, opts)
        return result, [
            Output("calibration", result, record="calibration"),
            self._event("tip-calibrated", {"residual_rms_mm": sol.residual_rms_mm}, host_ns),
        ]

    def _calibrate_time(self, host_ns: int) -> tuple[dict[str, Any], list[Output]]:
        assert self.calibration is not None
        poses, dists = self._tracks()
        opts = solve.SolveOptions(spec=self.spec, time_offset_s=None, tip_cov_mm2=self._tip_cov())
        try:
            sol = solve.localize(poses, dists, np.asarray(self.calibration.tip_mm), opts)
        except (solve.SolveError, ValueError) as exc:
            raise CommandError(f"time calibration failed: {exc}") from None
        detail = dict(self.calibration.detail)
        date_unix_s = host_ns * 1e-9 + self.wall_offset_s
        detail.update({"time_offset_sd_s": sol.time_offset_sd_s, "time_calibrated_unix_s": date_unix_s})
        self.calibration = Calibration(
            self.calibration.tip_mm, sol.time_offset_s, self.calibration.source, detail
        )
        result = self.calibration.as_dict()
        self._keep_detail("time-calibration", result, sol, poses, dists, date_unix_s, opts)
        return result, [
            Output("calibration", result, record="calibration"),
            self._event("time-calibrated", {"time_offset_s": sol.time_offset_s}, host_ns),
        ]

    def _keep_detail(
        self,
        kind: str,
        calibration: dict[str, Any],
        sol: solve.TipSolution | solve.SeedSolution,
        poses: PoseTrack,
        dists: DistanceTrack,
        date_unix_s: float,
        opts: solve.SolveOptions,
    ) -> None:
        """Keep the plot data of the calibration just solved (never published: asked for on a queryable)."""
        if sol.diagnostics is None:
            return
        firsts = [float(tr.t_s[0]) for tr in (poses, dists) if len(tr)]
        self.calibration_detail = detail_message(
            node=self.cfg.node,
            kind=kind,
            calibration=calibration,
            diagnostics=sol.diagnostics,
            t0_s=min(firsts, default=0.0),
            date_unix_s=date_unix_s,
            time_offset_sd_s=sol.time_offset_sd_s,
            residual_rms_mm=sol.residual_rms_mm,
            n_used=sol.n_used,
            n_rejected=sol.n_rejected,
            opts=opts,
            n_gated_poses=sol.n_gated_poses if isinstance(sol, solve.SeedSolution) else None,
            n_poses=int(np.count_nonzero(poses.valid)),
        )

    def device_event(self, kind: str, detail: dict[str, Any], host_ns: int) -> Output:
        """An event the daemon raises about its devices (fault, reconnection, overflow): published and
        recorded like the pipeline's own; the estimator state is untouched."""
        return self._event(kind, detail, host_ns)

    def _event(self, kind: str, detail: dict[str, Any], host_ns: int) -> Output:
        return Output(
            "event",
            {
                "schema": "seedloc.event/1",
                "node": self.cfg.node,
                "kind": kind,
                "t_unix_s": host_ns * 1e-9 + self.wall_offset_s,
                **detail,
            },
            record="event",
        )

    def tip_in_use_mm(self) -> FloatArray | None:
        """The tip the estimate uses (marker frame): the calibration's, as the live filter has refined it
        when the calibration gave its covariance; None without a calibration."""
        if self.live is not None:
            return self.live.tip
        return None if self.calibration is None else np.asarray(self.calibration.tip_mm, dtype=float)

    def status(self) -> dict[str, Any]:
        tip = self.tip_in_use_mm()
        return {
            "schema": "seedloc.status/1",
            "node": self.cfg.node,
            "state": self.state,
            "message": self.message,
            "calibration": None if self.calibration is None else self.calibration.as_dict(),
            "tip_in_use_mm": None if tip is None else tip.tolist(),
            "range_offset_sd_mm": self.cfg.estimator.range_offset_sd_mm,
            "buffered": {"poses": len(self._poses), "distances": len(self._dists)},
            "samples": {
                "poses": self.n_poses,
                "distances": self.n_distances,
                "out_of_order": self.n_out_of_order,
            },
            "latest": None
            if self.latest is None
            else {
                k: self.latest[k]
                for k in ("position_mm", "r95_mm", "state", "stop_ready", "time_offset_identified")
            },
        }


def load_calibration(cfg: Config) -> Calibration | None:
    """The tip in use: estimator.tip_mm, else the tip file (calibrate-tip output), else none."""
    e = cfg.estimator
    if e.tip_mm is not None:
        return Calibration(e.tip_mm, e.time_offset_s, "config")
    if e.tip_file:
        p = Path(e.tip_file)
        if not p.exists():
            log.warning("tip file %s does not exist yet; calibrate the tip first", p)
            return None
        from seedloc.service.interchange import read_tip

        tip, tau, cov = read_tip(p)
        return Calibration(
            (float(tip[0]), float(tip[1]), float(tip[2])),
            e.time_offset_s if tau is None else tau,
            str(p),
            {} if cov is None else {"tip_covariance_mm2": cov.tolist()},
        )
    return None


def save_calibration(cal: Calibration, path: Path) -> None:
    """Write the calibration so that `seedloc solve --tip` and the next start accept it (atomic rename)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(cal.as_dict(), indent=2) + "\n", encoding="utf-8")
    tmp.replace(path)


def wall_offset_now() -> float:
    """time.time() − time.monotonic(): fixed once per session (and recorded), so replays reproduce it."""
    return time.time() - time.monotonic()
