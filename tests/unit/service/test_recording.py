"""Session recording: round trip, schemas, sequence, NaN refusal, crash safety, truncation, recovery."""

from __future__ import annotations

import argparse
import itertools
import json
import math
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any, cast

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from seedloc.service import recording as rec
from seedloc.service.errors import UserError

# ----- a JSON Schema checker for the keywords our schemas use (jsonschema is not a dependency) -------

KNOWN_KEYWORDS = {
    "$schema",
    "$id",
    "title",
    "description",
    "type",
    "required",
    "properties",
    "items",
    "minItems",
    "maxItems",
    "const",
    "enum",
    "minimum",
}
TYPES: dict[str, Any] = {
    "object": dict,
    "array": list,
    "string": str,
    "integer": int,
    "number": (int, float),
    "boolean": bool,
    "null": type(None),
}


def _is_type(value: object, name: str) -> bool:
    if isinstance(value, bool) and name in ("integer", "number"):
        return False
    return isinstance(value, TYPES[name])


def check_schema(value: object, schema: dict[str, Any], path: str = "$") -> list[str]:
    """Errors of `value` against the subset of JSON Schema 2020-12 that the shipped schemas use."""
    unknown = set(schema) - KNOWN_KEYWORDS
    assert not unknown, f"checker does not know {unknown} at {path}; extend it before trusting it"
    errors: list[str] = []
    if "type" in schema:
        types = schema["type"] if isinstance(schema["type"], list) else [schema["type"]]
        if not any(_is_type(value, t) for t in types):
            return [f"{path}: {value!r} is not {types}"]
    if "const" in schema and value != schema["const"]:
        errors.append(f"{path}: {value!r} != const {schema['const']!r}")
    if "enum" in schema and value not in schema["enum"]:
        errors.append(f"{path}: {value!r} not in {schema['enum']}")
    if "minimum" in schema and isinstance(value, int | float) and value < schema["minimum"]:
        errors.append(f"{path}: {value!r} < {schema['minimum']}")
    if isinstance(value, dict):
        errors += [f"{path}: missing {k}" for k in schema.get("required", []) if k not in value]
        for k, sub in schema.get("properties", {}).items():
            if k in value:
                errors += check_schema(value[k], sub, f"{path}.{k}")
    if isinstance(value, list):
        if len(value) < schema.get("minItems", 0) or len(value) > schema.get("maxItems", len(value)):
            errors.append(
                f"{path}: length {len(value)} outside [{schema.get('minItems')}, {schema.get('maxItems')}]"
            )
        if "items" in schema:
            for i, item in enumerate(value):
                errors += check_schema(item, schema["items"], f"{path}[{i}]")
    return errors


def test_checker_catches_what_it_claims() -> None:
    schema = rec.schema_for("pose")
    assert check_schema(SAMPLES["pose"], schema) == []
    assert check_schema({**SAMPLES["pose"], "status": "bogus"}, schema)
    assert check_schema({**SAMPLES["pose"], "q_wxyz": [1.0, 0.0]}, schema)
    assert check_schema({**SAMPLES["pose"], "counter": 1.5}, schema)
    assert check_schema({k: v for k, v in SAMPLES["pose"].items() if k != "tool"}, schema)


# ----- one realistic payload per channel (shapes the daemon and pipeline produce) --------------------

EYE = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
SAMPLES: dict[str, dict[str, Any]] = {
    "pose": {
        "host_ns": 1_000_000_000,
        "device": "tracker",
        "tool": "probe",
        "counter": 17,
        "status": "ok",
        "q_wxyz": [0.5, 0.5, -0.5, 0.5],
        "p_mm": [10.0, -20.5, -1500.25],
        "quality": 0.12,
    },
    "distance": {"host_ns": 1_000_100_000, "device": "probe", "counter": 9, "d_mm": 23.4, "status_bits": 0},
    "pair": {
        "t_s": 1.0001,
        "d_mm": 23.4,
        "R": EYE,
        "p_mm": [10.0, -20.5, -1500.25],
        "bracket": 16,
        "cov_p_mm2": None,
        "cov_r_rad2": None,
    },
    "command": {"verb": "start", "args": {"mode": "localize"}, "host_ns": 999_000_000},
    "estimate": {
        "schema": "seedloc.seed/1",
        "node": "cart1",
        "seq": 3,
        "t_unix_s": 1797126301.5,
        "frame": "tracker",
        "position_mm": [1.0, 2.0, -1490.0],
        "covariance_mm2": EYE,
        "r95_mm": 0.8,
        "weak_axis": [0.0, 0.0, 1.0],
        "state": "converging",
        "stop_ready": False,
        "n_used": 120,
        "n_rejected": 2,
        "residual_rms_mm": None,
        "gdop": 2.5,
        "coverage": 7,
        "time_offset_s": 0.012,
    },
    "event": {
        "schema": "seedloc.event/1",
        "node": "cart1",
        "kind": "tip-calibrated",
        "t_unix_s": 1797126302.0,
        "residual_rms_mm": 0.3,
    },
    "config": {
        "schema": "seedloc.config/1",
        "config": {"node": "cart1", "devices": {"probe": "probe+emu://"}},
        "calibration": None,
        "wall_offset_s": 1797120000.25,
    },
    "calibration": {
        "tip_mm": [0.1, -0.2, 150.3],
        "time_offset_s": 0.011,
        "source": "tip-calibration",
        "tip_covariance_mm2": EYE,
        "seed_mm": [1.0, 2.0, -1490.0],
        "n_used": 3000,
        "n_rejected": 12,
    },
}


def _distance(i: int, d_mm: float | None = 20.0) -> dict[str, Any]:
    return {"host_ns": i, "device": "probe", "counter": i, "d_mm": d_mm, "status_bits": 0}


def _write_file(
    path: Path, n: int, per_chunk: int, *, close: bool = True, payload_pad: int = 0
) -> tuple[rec.Recorder, list[dict[str, Any]]]:
    """n distance messages, log time = 1 ms * i (strictly increasing), a chunk every `per_chunk`."""
    r = rec.Recorder(path, flush_period_s=3600.0)
    sent = []
    for i in range(n):
        p = _distance(i, 10.0 + 0.01 * i)
        if payload_pad:
            p["pad"] = "x" * payload_pad
        r.write("distance", p, 1_000_000 * (i + 1))
        sent.append(p)
        if (i + 1) % per_chunk == 0:
            r.flush()
    if close:
        r.close()
    return r, sent


# ----- schemas -----------------------------------------------------------------------------------------


@pytest.mark.parametrize("channel", rec.CHANNELS)
def test_shipped_schema_is_2020_12_with_a_seedloc_id(channel: str) -> None:
    schema = json.loads(rec.schema_bytes(channel))
    assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    assert schema["$id"].startswith("seedloc.")
    assert schema["$id"].endswith("/1")
    assert schema["type"] == "object"
    assert set(schema["required"]) <= set(schema["properties"])
    check_schema({}, schema)  # every keyword is one the checker understands
    assert check_schema(SAMPLES[channel], schema) == []


def test_estimate_channel_uses_the_published_seed_schema() -> None:
    assert rec.SCHEMA_FILES["estimate"] == "seed.json"
    assert rec.schema_for("estimate")["$id"] == "seedloc.seed/1"


def test_the_pipelines_record_shapes_match_the_schemas(tmp_path: Path) -> None:
    # Contract with service/pipeline.py, which builds the payloads the daemon records.
    from seedloc.estimator.samples import DistanceSample, PoseSample, PoseStatus
    from seedloc.service.pipeline import Calibration, Command, distance_json, pose_json

    nan3, nan4 = (math.nan,) * 3, (math.nan,) * 4
    payloads = [
        ("pose", pose_json("tracker", PoseSample(5, 1, (1.0, 0.0, 0.0, 0.0), (1.0, 2.0, 3.0), quality=0.1))),
        ("pose", pose_json("tracker", PoseSample(6, 2, nan4, nan3, status=PoseStatus.MISSING))),
        ("distance", distance_json("probe", DistanceSample(7, 3, 21.5))),
        ("distance", distance_json("probe", DistanceSample(8, 4, None, status_bits=2))),
        ("command", Command("start", {"mode": "localize"}, 9).as_dict()),
        (
            "calibration",
            Calibration((0.1, 0.2, 150.0), 0.01, "tip-calibration", {"residual_rms_mm": 0.2}).as_dict(),
        ),
    ]
    with rec.Recorder(tmp_path / "s.mcap") as r:
        for channel, payload in payloads:
            assert check_schema(payload, rec.schema_for(channel)) == [], (channel, payload)
            r.write(channel, payload, 0)
    messages, _ = rec.read_recording(tmp_path / "s.mcap")
    assert messages[1].payload["q_wxyz"] is None
    assert messages[3].payload["d_mm"] is None


# ----- round trip ------------------------------------------------------------------------------------


def test_every_channel_round_trips_and_validates_against_its_schema(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    with rec.Recorder(path) as r:
        for i, channel in enumerate(rec.CHANNELS):
            assert r.write(channel, SAMPLES[channel], 1_000 + i) == i
        assert r.messages_written == len(rec.CHANNELS)
        assert r.path == path
    assert r.closed
    messages, report = rec.read_recording(path)
    assert report.complete
    assert report.messages == len(rec.CHANNELS)
    assert report.bytes_read == report.bytes_total == path.stat().st_size
    assert report.last_log_time_ns == 1_000 + len(rec.CHANNELS) - 1
    assert "complete" in report.detail
    assert [m.channel for m in messages] == list(rec.CHANNELS)
    for m in messages:
        assert m.payload == SAMPLES[m.channel]
        assert check_schema(m.payload, rec.schema_for(m.channel)) == [], m.channel

    # What Foxglove sees: the standard seeking reader, one JSON channel per topic with its JSON Schema.
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        assert summary.statistics is not None
        assert summary.statistics.message_count == len(rec.CHANNELS)
        by_topic = {c.topic: c for c in summary.channels.values()}
        assert set(by_topic) == {f"/seedloc/{c}" for c in rec.CHANNELS}
        for channel in rec.CHANNELS:
            ch = by_topic[f"/seedloc/{channel}"]
            schema = summary.schemas[ch.schema_id]
            assert ch.message_encoding == "json"
            assert schema.encoding == "jsonschema"
            assert schema.name == rec.schema_for(channel)["$id"]
            assert schema.data == rec.schema_bytes(channel)
        decoded = [(c.topic, json.loads(m.data)) for _, c, m in reader.iter_messages()]
    assert decoded == [(f"/seedloc/{c}", SAMPLES[c]) for c in rec.CHANNELS]


def test_sequence_is_global_across_channels_and_reads_back_in_write_order(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    order = ["distance", "pose", "pose", "event", "distance", "estimate", "distance", "command"]
    with rec.Recorder(path) as r:
        # log times deliberately out of order: sequence, not time, is the pipeline's order
        seqs = [r.write(c, SAMPLES[c], 10_000 - 7 * k) for k, c in enumerate(order)]
        r.flush()
        seqs += [r.write("pose", SAMPLES["pose"], 5)]
    assert seqs == list(range(len(order) + 1))
    messages, _ = rec.read_recording(path)
    assert [m.sequence for m in messages] == seqs
    assert [m.channel for m in messages] == [*order, "pose"]
    assert messages[-1].log_time_ns == 5


def test_numpy_values_are_written_as_plain_json(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    with rec.Recorder(path) as r:
        r.write("event", {"kind": "k", "x": np.float32(2.5), "m": np.eye(2), "n": np.int64(7)}, 0)
    (m,), _ = rec.read_recording(path)
    assert m.payload == {"kind": "k", "x": 2.5, "m": [[1.0, 0.0], [0.0, 1.0]], "n": 7}


def test_recording_reader_streams_in_file_order_then_reports(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    writer, sent = _write_file(path, n=25, per_chunk=10, close=False)
    reader = rec.RecordingReader(path)
    with pytest.raises(RuntimeError, match="to the end"):
        _ = reader.report
    it = iter(reader)
    first = next(it)
    assert first.sequence == 0
    assert first.payload == sent[0]
    with pytest.raises(RuntimeError):
        _ = reader.report  # half-way: no report yet
    rest = list(it)
    assert [m.sequence for m in rest] == list(range(1, 20))  # the last 5 were never flushed
    assert reader.report.messages == 20
    assert not reader.report.complete
    assert reader.path == path
    messages, report = rec.read_recording(path)
    assert messages == [first, *rest]
    assert report == reader.report
    writer.close()


# ----- refusals ---------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("payload", "field"),
    [
        ({**SAMPLES["estimate"], "r95_mm": math.nan}, "r95_mm"),
        (
            {**SAMPLES["estimate"], "covariance_mm2": [[1.0, 0, 0], [0, 1.0, math.inf], [0, 0, 1.0]]},
            "covariance_mm2[1][2]",
        ),
        ({**SAMPLES["estimate"], "position_mm": np.array([1.0, np.nan, 3.0])}, "position_mm[1]"),
        ({**SAMPLES["estimate"], "extra": {"deep": [0.0, -math.inf]}}, "extra.deep[1]"),
    ],
)
def test_non_finite_values_are_refused_naming_the_field(
    tmp_path: Path, payload: dict[str, Any], field: str
) -> None:
    with rec.Recorder(tmp_path / "s.mcap") as r:
        with pytest.raises(ValueError, match=f"estimate payload field {re.escape(field)} is"):
            r.write("estimate", payload, 0)
        assert r.messages_written == 0  # nothing recorded, the sequence number not spent
        assert r.write("estimate", SAMPLES["estimate"], 0) == 0


def test_unknown_channel_missing_field_and_bad_values_are_value_errors(tmp_path: Path) -> None:
    with rec.Recorder(tmp_path / "s.mcap") as r:
        with pytest.raises(ValueError, match="unknown recording channel 'poses'"):
            r.write("poses", SAMPLES["pose"], 0)
        with pytest.raises(ValueError, match=r"pose payload lacks required field.*tool"):
            r.write("pose", {k: v for k, v in SAMPLES["pose"].items() if k != "tool"}, 0)
        with pytest.raises(ValueError, match=r"estimate payload field schema is 'seedloc.guidance/1'"):
            r.write("estimate", {**SAMPLES["estimate"], "schema": "seedloc.guidance/1"}, 0)
        with pytest.raises(ValueError, match="event payload field when"):
            r.write("event", {"kind": "k", "when": object()}, 0)
        with pytest.raises(ValueError, match="log_time_ns"):
            r.write("event", {"kind": "k"}, -1)
        with pytest.raises(TypeError, match="JSON object"):
            r.write("event", cast(Any, [1, 2]), 0)
        assert r.messages_written == 0
    with pytest.raises(ValueError, match="closed"):
        r.write("event", {"kind": "k"}, 0)
    r.close()  # idempotent


def test_never_overwrites_an_existing_file(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    path.write_bytes(b"precious")
    with pytest.raises(FileExistsError):
        rec.Recorder(path)
    assert path.read_bytes() == b"precious"


# ----- crash safety ------------------------------------------------------------------------------------


def test_an_abandoned_writer_leaves_everything_up_to_the_last_flush(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    r = rec.Recorder(path, flush_period_s=3600.0)
    for i in range(30):
        r.write("distance", _distance(i), i)
    r.flush()
    for i in range(30, 40):
        r.write("distance", _distance(i), i)  # still in the writer's memory: what a kill loses
    # Reading now sees exactly what a SIGKILL would leave on disk (Python buffers were flushed at flush()).
    messages, report = rec.read_recording(path)
    assert [m.sequence for m in messages] == list(range(30))
    assert not report.complete
    assert report.bytes_read == report.bytes_total
    assert report.last_log_time_ns == 29
    assert "not finalised" in report.detail
    r.close()
    messages, report = rec.read_recording(path)
    assert report.complete
    assert len(messages) == 40


def test_a_fresh_recorder_is_already_a_readable_file(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    r = rec.Recorder(path)
    messages, report = rec.read_recording(path)
    assert messages == []
    assert not report.complete
    assert report.bytes_total > 0
    r.close()


class FakeClock:
    """Stands in for the `time` module inside recording.py, so the flush period is exact in tests."""

    def __init__(self) -> None:
        self.now_s = 1000.0

    def monotonic(self) -> float:
        return self.now_s


@pytest.fixture
def clock(monkeypatch: pytest.MonkeyPatch) -> FakeClock:
    fake = FakeClock()
    monkeypatch.setattr(rec, "time", fake)
    return fake


def test_write_flushes_once_the_period_has_passed(tmp_path: Path, clock: FakeClock) -> None:
    path = tmp_path / "s.mcap"
    with rec.Recorder(path, flush_period_s=1.0) as r:
        r.write("distance", _distance(0), 0)
        clock.now_s += 0.75  # (binary-exact steps, so the boundary is exactly 1 s)
        r.write("distance", _distance(1), 1)
        assert rec.read_recording(path)[0] == []  # 0.75 s: still in memory
        clock.now_s += 0.25
        r.write("distance", _distance(2), 2)  # 1 s since the last flush: this write ends the chunk
        assert [m.sequence for m in rec.read_recording(path)[0]] == [0, 1, 2]
        clock.now_s += 0.5
        r.write("distance", _distance(3), 3)  # the period restarts at each flush
        assert len(rec.read_recording(path)[0]) == 3
        r.flush()  # on demand, whatever the clock says
        assert len(rec.read_recording(path)[0]) == 4


def test_flush_if_due_serves_sparse_streams(tmp_path: Path, clock: FakeClock) -> None:
    path = tmp_path / "s.mcap"
    with rec.Recorder(path, flush_period_s=1.0) as r:
        r.write("event", {"kind": "alone"}, 0)
        clock.now_s += 0.875
        assert r.flush_if_due() is False  # not due yet: the message stays in memory
        assert rec.read_recording(path)[0] == []
        clock.now_s += 0.125
        assert r.flush_if_due() is True
        assert [m.payload["kind"] for m in rec.read_recording(path)[0]] == ["alone"]
        assert r.flush_if_due() is False  # just flushed
    assert r.flush_if_due() is False  # closed


def test_long_period_keeps_messages_in_memory_until_the_chunk_fills(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    with rec.Recorder(path, flush_period_s=3600.0, chunk_size=2048) as r:
        r.flush()
        for i in range(3):
            r.write("distance", _distance(i), i)
        assert rec.read_recording(path)[0] == []  # small chunk, long period: nothing yet
        for i in range(3, 100):
            r.write("distance", _distance(i), i)
        on_disk = len(rec.read_recording(path)[0])
        assert 0 < on_disk < 100  # size-triggered chunks went out, the open one did not


def test_private_chunk_end_fallback_works_on_the_installed_mcap(tmp_path: Path) -> None:
    # The fallback for mcap releases without Writer.flush() relies on two private methods; if a new
    # release renames them, this fails here rather than in a daemon on an old install.
    path = tmp_path / "s.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("seedloc.event/1", "jsonschema", rec.schema_bytes("event"))
        cid = w.register_channel("/seedloc/event", "json", sid)
        w.add_message(cid, log_time=5, data=b'{"kind":"k"}', publish_time=5, sequence=0)
        rec._end_chunk_private(w, f)
        messages, report = rec.read_recording(path)
        assert [m.payload for m in messages] == [{"kind": "k"}]
        assert not report.complete
        w.finish()


CHILD = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    from seedloc.service.recording import Recorder

    r = Recorder(Path(sys.argv[1]), flush_period_s=0.2)
    print("ready", flush=True)
    i = 0
    while True:
        t = time.monotonic()
        seq = r.write("distance", {"host_ns": i, "device": "probe", "counter": i, "d_mm": 20.0,
                                   "status_bits": 0, "t_mono_s": t}, time.time_ns())
        print(seq, t, flush=True)
        i += 1
        time.sleep(0.004)
    """
)


def test_sigkilled_writer_loses_at_most_the_last_flush_period(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(path)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        assert child.stdout is not None
        assert child.stdout.readline().strip() == "ready"
        time.sleep(1.5)
        child.send_signal(signal.SIGKILL)
        out, err = child.communicate(timeout=10)
    finally:
        if child.poll() is None:
            child.kill()
            child.communicate()
    assert child.returncode == -signal.SIGKILL, err
    acknowledged = [line.split() for line in out.splitlines() if len(line.split()) == 2]
    last_seq, last_t = int(acknowledged[-1][0]), float(acknowledged[-1][1])
    assert last_seq > 50  # it really wrote for a while

    messages, report = rec.read_recording(path)
    assert not report.complete
    assert report.detail
    seqs = [m.sequence for m in messages]
    assert seqs == list(range(len(seqs)))  # a prefix: nothing missing in the middle
    assert len(seqs) > 0
    times = [m.payload["t_mono_s"] for m in messages]
    # Loss bound in the child's own time: the last recorded message was written at most one flush
    # period (plus the longest gap between its writes, for a descheduled child) before the last
    # write the child acknowledged.
    ack_times = [float(t) for _, t in acknowledged]
    longest_gap = max(b - a for a, b in itertools.pairwise(ack_times))
    assert last_t - times[-1] <= 0.2 + longest_gap + 0.01
    assert len(seqs) >= last_seq + 1 - int((0.2 + longest_gap + 0.01) / 0.004) - 1

    # and the damaged file recovers into a finalised one
    out_path = tmp_path / "killed.recovered.mcap"
    assert rec.recover(path, out_path).messages == len(seqs)
    again, report2 = rec.read_recording(out_path)
    assert report2.complete
    assert [m.payload for m in again] == [m.payload for m in messages]


# ----- truncation ---------------------------------------------------------------------------------------


def _chunk_spans(path: Path) -> list[tuple[int, int, int, int]]:
    """(start, end, first log time, last log time) of every chunk, from the finalised file's summary."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    return [
        (
            c.chunk_start_offset,
            c.chunk_start_offset + c.chunk_length,
            c.message_start_time,
            c.message_end_time,
        )
        for c in summary.chunk_indexes
    ]


def test_a_file_cut_at_any_byte_reads_every_whole_chunk_before_the_cut(tmp_path: Path) -> None:
    full = tmp_path / "full.mcap"
    _, sent = _write_file(full, n=60, per_chunk=6)
    data = full.read_bytes()
    spans = _chunk_spans(full)
    assert len(spans) == 10
    boundaries = {s for span in spans for s in span[:2]}
    cuts = sorted({*range(0, len(data), 11), *(b + d for b in boundaries for d in (-1, 0, 1)), len(data) - 1})
    cut_path = tmp_path / "cut.mcap"
    for cut in cuts:
        if not 0 <= cut < len(data):
            continue
        cut_path.write_bytes(data[:cut])
        messages, report = rec.read_recording(cut_path)
        # log time is 1 ms * (i + 1), so the chunks wholly before the cut hold exactly these messages
        expected = sum((last - first) // 1_000_000 + 1 for start, end, first, last in spans if end <= cut)
        assert len(messages) == expected, (cut, report.detail)
        assert [m.payload for m in messages] == sent[:expected], cut
        assert not report.complete, cut
        assert report.bytes_total == cut
        assert report.bytes_read <= cut
        assert report.detail.endswith("."), cut
        if expected:
            assert report.last_log_time_ns == 1_000_000 * expected


@pytest.mark.parametrize(
    ("where", "phrase"),
    [
        ("header", "cut inside its magic and header"),
        ("mid-chunk", "is cut inside a CHUNK record"),
        ("at-chunk-end", "is cut inside a MESSAGE_INDEX record"),
        ("summary", "the summary is cut"),
        ("magic", "closing magic after the footer is cut"),
    ],
)
def test_the_report_says_what_was_cut_and_where(tmp_path: Path, where: str, phrase: str) -> None:
    full = tmp_path / "full.mcap"
    _write_file(full, n=40, per_chunk=10)
    data = full.read_bytes()
    spans = _chunk_spans(full)
    cut = {
        "header": 12,
        "mid-chunk": (spans[2][0] + spans[2][1]) // 2,
        "at-chunk-end": spans[2][1] + 3,
        "summary": len(data) - 60,
        "magic": len(data) - 3,
    }[where]
    path = tmp_path / "cut.mcap"
    path.write_bytes(data[:cut])
    messages, report = rec.read_recording(path)
    assert phrase in report.detail, report.detail
    assert not report.complete
    if where in ("mid-chunk", "at-chunk-end"):
        assert len(messages) == (20 if where == "mid-chunk" else 30)
        assert f"of {cut}" in report.detail
    if where in ("summary", "magic"):
        assert len(messages) == 40


def test_a_damaged_chunk_in_the_middle_is_skipped_and_reported(tmp_path: Path) -> None:
    full = tmp_path / "full.mcap"
    _write_file(full, n=40, per_chunk=10)
    spans = _chunk_spans(full)
    data = bytearray(full.read_bytes())
    middle = (spans[1][0] + spans[1][1]) // 2 + 10
    data[middle] ^= 0xFF  # a flipped bit inside chunk 2's compressed data
    path = tmp_path / "bad.mcap"
    path.write_bytes(bytes(data))
    messages, report = rec.read_recording(path)
    assert [m.payload["counter"] for m in messages] == [*range(10), *range(20, 40)]
    assert not report.complete
    assert "is damaged: 30 messages in 3 whole chunks" in report.detail
    assert "complete" not in report.detail
    assert "1 damaged chunk" in report.detail
    assert str(spans[1][0]) in report.detail


def test_not_an_mcap_file_and_empty_file(tmp_path: Path) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"hello, this is not a recording at all")
    messages, report = rec.read_recording(junk)
    assert messages == []
    assert not report.complete
    assert "not an MCAP file" in report.detail
    with pytest.raises(ValueError, match="not an MCAP file"):
        rec.recover(junk, tmp_path / "out.mcap")
    assert not (tmp_path / "out.mcap").exists()
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    messages, report = rec.read_recording(empty)
    assert messages == []
    assert "empty" in report.detail
    assert report.bytes_total == 0


# ----- recover -------------------------------------------------------------------------------------------


def test_recover_writes_a_finalised_file_with_summary_and_index(tmp_path: Path) -> None:
    full = tmp_path / "full.mcap"
    r, _ = _write_file(full, n=50, per_chunk=5, close=False)
    r.write("estimate", SAMPLES["estimate"], 10**12)
    r.flush()
    r.write("distance", _distance(99), 10**12 + 1)  # lost: never flushed
    original, source_report = rec.read_recording(full)
    out = tmp_path / "out.mcap"
    report = rec.recover(full, out)
    assert report == source_report
    assert not report.complete
    assert report.messages == 51

    with open(out, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        assert summary.statistics is not None
        assert summary.statistics.message_count == 51
        assert summary.chunk_indexes
        topics = {c.topic for c in summary.channels.values()}
        assert topics == {"/seedloc/distance", "/seedloc/estimate"}
        assert {s.name for s in summary.schemas.values()} == {"seedloc.distance/1", "seedloc.seed/1"}
        got = [(m.sequence, m.log_time, json.loads(m.data)) for _, _, m in reader.iter_messages()]
    assert got == [(m.sequence, m.log_time_ns, m.payload) for m in original]
    recovered, final = rec.read_recording(out)
    assert final.complete
    assert recovered == original
    r.close()


def test_recover_refuses_to_overwrite(tmp_path: Path) -> None:
    full = tmp_path / "full.mcap"
    _write_file(full, n=5, per_chunk=5)
    (tmp_path / "taken.mcap").write_bytes(b"x")
    with pytest.raises(FileExistsError):
        rec.recover(full, tmp_path / "taken.mcap")
    with pytest.raises(ValueError, match="overwrite its input"):
        rec.recover(full, full)
    assert (tmp_path / "taken.mcap").read_bytes() == b"x"


def _recover_cli(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="seedloc recover")
    rec.add_recover_arguments(parser)
    return parser.parse_args(argv)


def test_recover_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = tmp_path / "cart1-20261213T014501Z.mcap"
    r, _ = _write_file(src, n=12, per_chunk=4, close=False)
    assert rec.run_recover(_recover_cli([str(src)])) == 0
    out = capsys.readouterr().out
    assert "not finalised" in out
    assert "Wrote 12 messages" in out
    default_out = tmp_path / "cart1-20261213T014501Z.recovered.mcap"
    assert rec.read_recording(default_out)[1].complete
    with pytest.raises(UserError, match="already exists"):
        rec.run_recover(_recover_cli([str(src)]))
    assert rec.run_recover(_recover_cli([str(src), "--out", str(tmp_path / "other.mcap")])) == 0
    with pytest.raises(UserError, match="no such recording"):
        rec.run_recover(_recover_cli([str(tmp_path / "missing.mcap")]))
    junk = tmp_path / "junk.bin"
    junk.write_bytes(b"\x00" * 100)
    with pytest.raises(UserError, match="not an MCAP file"):
        rec.run_recover(_recover_cli([str(junk)]))
    r.close()


# ----- paths ----------------------------------------------------------------------------------------------


def test_session_path_names_by_node_and_utc_time_and_never_overwrites(tmp_path: Path) -> None:
    t = 1797126301.7  # 2026-12-13T01:45:01.7Z
    first = rec.session_path(tmp_path, "cart1", t)
    assert first == tmp_path / "recordings" / "cart1-20261213T014501Z.mcap"
    assert first.parent.is_dir()
    assert not first.exists()
    rec.Recorder(first).close()
    second = rec.session_path(tmp_path, "cart1", t)
    assert second == tmp_path / "recordings" / "cart1-20261213T014501Z-1.mcap"
    second.write_bytes(b"")
    assert rec.session_path(tmp_path, "cart1", t).name == "cart1-20261213T014501Z-2.mcap"
    assert rec.session_path(tmp_path, "../or/a b", t).parent == tmp_path / "recordings"
    assert rec.session_path(tmp_path, "", t).name.startswith("seedloc-")


def test_default_state_dir_prefers_systemd_then_xdg_then_home(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "xdg"))
    monkeypatch.setenv(rec.STATE_ENV, f"{tmp_path / 'systemd'}:{tmp_path / 'second'}")
    assert rec.default_state_dir() == tmp_path / "systemd"
    assert (tmp_path / "systemd").is_dir()
    assert not (tmp_path / "second").exists()

    monkeypatch.delenv(rec.STATE_ENV)
    assert rec.default_state_dir() == tmp_path / "xdg" / "seedloc"
    assert (tmp_path / "xdg" / "seedloc").is_dir()

    monkeypatch.setenv("XDG_STATE_HOME", "relative/ignored")  # the XDG spec says relative paths are invalid
    assert rec.default_state_dir() == tmp_path / "home" / ".local" / "state" / "seedloc"
    monkeypatch.delenv("XDG_STATE_HOME")
    monkeypatch.setenv(rec.STATE_ENV, "")
    assert rec.default_state_dir() == tmp_path / "home" / ".local" / "state" / "seedloc"
    assert (tmp_path / "home" / ".local" / "state" / "seedloc").is_dir()
    assert not (tmp_path / "relative").exists()  # nothing was created relative to the working directory


def test_replay_says_how_far_a_changed_estimator_moved_the_seed() -> None:
    from seedloc.service.replay import _position_differences

    rec = [
        {"position_mm": [0.0, 0.0, 0.0], "r95_mm": 2.0},
        {"position_mm": [1.0, 0.0, 0.0], "r95_mm": 0.5},
        {"position_mm": None, "r95_mm": None},
        {"position_mm": [5.0, 5.0, 5.0], "r95_mm": 0.1},
    ]
    rep = [
        {"position_mm": [0.0, 0.3, 0.4], "r95_mm": 2.0},
        {"position_mm": [1.0, 0.0, 0.1], "r95_mm": 0.5},
        {"position_mm": [9.0, 9.0, 9.0], "r95_mm": 1.0},
        {"position_mm": [5.0, 5.0, 5.0], "r95_mm": 0.1},
    ]
    d = _position_differences(rec, rep)
    assert d is not None
    assert d["max_mm"] == pytest.approx(0.5) and d["median_mm"] == pytest.approx(0.1)
    assert d["max_over_r95"] == pytest.approx(0.25)  # 0.5 mm at r95 2 mm; the unpublished one is skipped
    assert _position_differences(rec[2:3], rep[2:3]) is None
