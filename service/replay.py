"""`seedloc replay FILE [FILE...]`: re-run a recording through the same Pipeline and check the estimates match.

A session longer than `recording.rotate_s` is several files, each naming the one it continues in its
config record; they replay together, in order, through one Pipeline.

The recording holds the pipeline's inputs (poses, distances, commands) with one sequence number across
channels, and the config, calibration and wall-clock offset it started with. Feeding the inputs in
sequence order to a fresh Pipeline must reproduce every recorded estimate exactly; a difference means the
estimator changed (or the file is damaged), and is reported with the first one.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from seedloc.estimator.samples import DistanceSample, PoseSample, PoseStatus
from seedloc.service.config import parse_config
from seedloc.service.errors import UserError
from seedloc.service.pipeline import Calibration, Command, CommandError, Pipeline

if TYPE_CHECKING:
    from seedloc.service.recording import ReadReport, RecordedMessage


def _adoptions(recorded: list[dict[str, Any]]) -> frozenset[int] | None:
    """The seq of the recorded estimates that adopted an anchor; None for a recording made before seed
    messages said so (its anchors were adopted at the next anchor point, as a replay then does)."""
    if not any("anchored" in m for m in recorded):
        return None
    return frozenset(int(m["seq"]) for m in recorded if m.get("anchored"))


def _config_from_record(
    rec: dict[str, Any], adoptions: frozenset[int] | None = None
) -> tuple[Pipeline, dict[str, Any]]:
    c = rec["config"]
    data: dict[str, Any] = {
        "node": {"name": c["node"]},
        "zenoh": {
            k: list(v) if isinstance(v, list | tuple) else v
            for k, v in c["zenoh"].items()
            if k != "config_file"
        },
        "devices": c["devices"],
        "estimator": {k: v for k, v in c["estimator"].items() if v is not None and k != "tip_file"},
        "latency": c["latency"],
        "recording": {"enabled": False, "dir": ""},
    }
    cfg = parse_config(data, "<recording>")
    cal = rec.get("calibration")
    calibration = None
    if cal is not None:
        extra = {k: v for k, v in cal.items() if k not in ("schema", "tip_mm", "time_offset_s", "source")}
        t = [float(v) for v in cal["tip_mm"]]
        calibration = Calibration((t[0], t[1], t[2]), float(cal["time_offset_s"]), str(cal["source"]), extra)
    return Pipeline(cfg, calibration, float(rec["wall_offset_s"]), None, adoptions=adoptions), data


def _pose(p: dict[str, Any]) -> PoseSample:
    q = p["q_wxyz"] or [1.0, 0.0, 0.0, 0.0]
    x = p["p_mm"] or [0.0, 0.0, 0.0]
    return PoseSample(
        host_ns=int(p["host_ns"]),
        counter=int(p["counter"]),
        q_wxyz=(q[0], q[1], q[2], q[3]),
        p_mm=(x[0], x[1], x[2]),
        status=PoseStatus(p["status"]),
        tool=p["tool"],
        quality=float("nan") if p["quality"] is None else p["quality"],
        cov_p_mm2=_mat(p.get("cov_p_mm2")),
        cov_r_rad2=_mat(p.get("cov_r_rad2")),
    )


Row = tuple[float, float, float]


def _mat(m: list[list[float]] | None) -> tuple[Row, Row, Row] | None:
    if m is None:
        return None
    r0, r1, r2 = ((float(r[0]), float(r[1]), float(r[2])) for r in m)
    return (r0, r1, r2)


def replay_file(path: Path, *more: Path) -> dict[str, Any]:
    """Replay one recording, or the parts of a rotated session in order (path, then more)."""
    messages, report = _read_session(path, more)
    config = next(m.payload for m in messages if m.channel == "config")
    recorded = [m.payload for m in messages if m.channel == "estimate"]
    pipeline, _ = _config_from_record(config, _adoptions(recorded))
    replayed, refused = _feed(pipeline, messages)
    n = min(len(recorded), len(replayed))
    same = sum(1 for a, b in zip(recorded[:n], replayed[:n], strict=True) if a == b)
    first_diff = next((i for i in range(n) if recorded[i] != replayed[i]), None)
    moved = _position_differences(recorded[:n], replayed[:n])
    return {
        "file": str(path),
        "complete_file": report.complete,
        "read_report": report.detail,
        "messages": len(messages),
        "parts": 1 + len(more),
        "estimates_recorded": len(recorded),
        "estimates_replayed": len(replayed),
        "identical": same,
        "reproduced": same == len(recorded) == len(replayed) if report.complete else same == n,
        "first_difference": first_diff,
        # When the estimator changed: how far the replayed seeds are from the recorded ones.
        "position_difference": moved,
        "commands_refused": refused,
        "final": replayed[-1] if replayed else None,
    }


def _read_session(path: Path, more: tuple[Path, ...]) -> tuple[list[RecordedMessage], ReadReport]:
    """The messages of a session's parts in order, and the read report of the last part; UserError when
    a file is no session recording, or the parts do not follow one another."""
    from seedloc.service.recording import read_recording

    messages, report = read_recording(path)
    configs = [m for m in messages if m.channel == "config"]
    if not configs:
        raise UserError(
            f"{path}: no config message; this is not a seedloc session recording ({report.detail})"
        )
    if "continues" in configs[0].payload:
        raise UserError(
            f"{path} continues {configs[0].payload['continues']}: replay the parts together, in order "
            f"(seedloc replay {configs[0].payload['continues']} ... {path.name})"
        )
    previous = path
    for part in more:
        part_messages, part_report = read_recording(part)
        head = next((m.payload for m in part_messages if m.channel == "config"), {})
        if head.get("continues") != previous.name:
            raise UserError(
                f"{part} does not continue {previous.name} (it continues {head.get('continues')!r})"
            )
        if not report.complete:
            raise UserError(f"{previous} is cut short ({report.detail}); a later part cannot follow it")
        messages += part_messages
        report, previous = part_report, part
    return messages, report


def _feed(pipeline: Pipeline, messages: list[RecordedMessage]) -> tuple[list[dict[str, Any]], int]:
    """The recorded inputs through the pipeline in their order: the estimates (as JSON would carry them)
    and how many commands it refused."""
    replayed: list[dict[str, Any]] = []
    refused = 0
    for m in messages:
        if m.channel == "pose":
            outs = pipeline.on_pose(m.payload["device"], _pose(m.payload))
        elif m.channel == "distance":
            p = m.payload
            outs = pipeline.on_distance(
                p["device"],
                DistanceSample(int(p["host_ns"]), int(p["counter"]), p["d_mm"], int(p["status_bits"])),
            )
        elif m.channel == "command":
            try:
                _, outs = pipeline.on_command(
                    Command(m.payload["verb"], m.payload["args"], int(m.payload["host_ns"]))
                )
            except CommandError:
                refused += 1
                outs = []
        else:
            continue
        replayed += [json.loads(json.dumps(o.payload)) for o in outs if o.record == "estimate"]
    return replayed, refused


def _position_differences(
    recorded: list[dict[str, Any]], replayed: list[dict[str, Any]]
) -> dict[str, Any] | None:
    """How far each replayed seed is from the recorded one: in mm, and in units of the recorded r95."""
    d = [
        (math.dist(a["position_mm"], b["position_mm"]), a.get("r95_mm"))
        for a, b in zip(recorded, replayed, strict=True)
        if a.get("position_mm") is not None and b.get("position_mm") is not None
    ]
    if not d:
        return None
    mm = sorted(x for x, _ in d)
    rel = [x / r for x, r in d if r]
    return {"median_mm": mm[len(mm) // 2], "max_mm": mm[-1], "max_over_r95": max(rel) if rel else None}


def add_replay_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", type=Path, help="a session recording (.mcap) written by `seedloc run`")
    p.add_argument(
        "more", type=Path, nargs="*", help="the files that continue it, in order (a rotated session)"
    )


def run_replay(args: argparse.Namespace) -> int:
    res = replay_file(args.file, *args.more)
    print(json.dumps(res, indent=2))
    if not res["reproduced"]:
        print(
            f"seedloc replay: {res['estimates_recorded'] - res['identical']} estimates differ from the recording "
            f"(first at index {res['first_difference']})",
            file=sys.stderr,
        )
        return 1
    return 0
