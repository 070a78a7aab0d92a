"""Session recording: one MCAP file per session, JSON channels with JSON Schemas, so it opens in Foxglove.

Crash safety comes from small chunks, not from fsync: the mcap writer keeps the chunk in progress in
memory, so `Recorder` ends that chunk and flushes the file whenever `flush_period_s` of monotonic time has
passed (checked on every `write`, and by `flush_if_due` for idle ticks). A process killed with SIGKILL
leaves a file of whole chunks followed by at most one partial record; `read_recording` reads it with the
mcap stream reader up to the damage and says what was lost, and `recover` rewrites it as a finalised file
with its summary and index.

Topics are "/seedloc/<channel>"; message encoding "json", schema encoding "jsonschema", schema name the
schema's `$id` (e.g. "seedloc.pose/1"). Every message carries a sequence number that is global across
channels (the order the pipeline wrote them), stored in the MCAP message's own `sequence` field.
"""

from __future__ import annotations

import argparse
import enum
import functools
import json
import logging
import math
import os
import struct
import threading
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from importlib import resources
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Self

from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, DataEnd, Footer, Message, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import LIBRARY_IDENTIFIER, MCAP0_MAGIC, CompressionType, Writer

from seedloc.service.errors import UserError

log = logging.getLogger(__name__)

STATE_ENV = "STATE_DIRECTORY"
CHANNELS = ("pose", "distance", "pair", "command", "estimate", "event", "config", "calibration")
TOPIC_PREFIX = "/seedloc/"
MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"

# channel -> schema file shipped in seedloc.service/schemas
SCHEMA_FILES = {
    "pose": "record.pose.json",
    "distance": "record.distance.json",
    "pair": "record.pair.json",
    "command": "record.command.json",
    "estimate": "seed.json",
    "event": "record.event.json",
    "config": "record.config.json",
    "calibration": "record.calibration.json",
}

# Foxglove's own message types (design §5.4), so its 3-D panel draws a session with no setup: channel ->
# (topic, schema name). The schema names are Foxglove's; the schema files are ours and describe only the
# fields written (Foxglove recognises a type by its name). Registered on first use: a session without
# them (replay, tests) keeps its channel list.
FOXGLOVE_CHANNELS = {
    "foxglove/tf": ("/foxglove/tf", "foxglove.FrameTransforms"),
    "foxglove/scene": ("/foxglove/scene", "foxglove.SceneUpdate"),
}
SCHEMA_FILES.update(
    {"foxglove/tf": "foxglove.FrameTransforms.json", "foxglove/scene": "foxglove.SceneUpdate.json"}
)

_SEQUENCE_LIMIT = 2**32  # MCAP's message sequence is a uint32: ~250 days at 200 messages/s


def _compression() -> CompressionType:
    # zstd: compact, and read by Foxglove and the mcap CLI; without it, record uncompressed rather than not.
    try:
        import zstandard  # noqa: F401
    except ImportError:
        return CompressionType.NONE
    return CompressionType.ZSTD


# --------------------------------------------------------------------------------------------- paths


def default_state_dir() -> Path:
    """The daemon's state directory, created if missing.

    `$STATE_DIRECTORY` when systemd set it (its first entry if it lists several, colon-separated), else
    `$XDG_STATE_HOME/seedloc` (only if that is an absolute path, as the XDG spec says), else
    `~/.local/state/seedloc`.
    """
    state = os.environ.get(STATE_ENV, "").split(":")[0]
    if state:
        path = Path(state)
    else:
        xdg = os.environ.get("XDG_STATE_HOME", "")
        base = Path(xdg) if xdg and Path(xdg).is_absolute() else Path.home() / ".local" / "state"
        path = base / "seedloc"
    path.mkdir(parents=True, exist_ok=True)
    return path


def _safe_node(node: str) -> str:
    # A host name is the default node; keep file names portable and free of path separators.
    cleaned = "".join(c if c.isalnum() or c in "._-" else "_" for c in node).strip(".")
    return cleaned or "seedloc"


def session_path(state_dir: Path, node: str, now_unix_s: float) -> Path:
    """The file for a new session: `<state_dir>/recordings/<node>-YYYYmmddTHHMMSSZ.mcap` (UTC).

    Creates `recordings/` if missing. Never returns an existing file: a second session in the same
    second gets `-1`, `-2`, ... appended. (`Recorder` also opens exclusively, so a race cannot overwrite.)
    """
    folder = Path(state_dir) / "recordings"
    folder.mkdir(parents=True, exist_ok=True)
    stamp = datetime.fromtimestamp(now_unix_s, tz=UTC).strftime("%Y%m%dT%H%M%SZ")
    stem = f"{_safe_node(node)}-{stamp}"
    candidate = folder / f"{stem}.mcap"
    n = 0
    while candidate.exists():
        n += 1
        candidate = folder / f"{stem}-{n}.mcap"
    return candidate


# ------------------------------------------------------------------------------------------- schemas


@functools.cache
def schema_bytes(channel: str) -> bytes:
    """The JSON Schema of a channel, as shipped in the package."""
    return (resources.files("seedloc.service") / "schemas" / SCHEMA_FILES[channel]).read_bytes()


@functools.cache
def schema_for(channel: str) -> dict[str, Any]:
    """The parsed JSON Schema of a channel."""
    parsed: dict[str, Any] = json.loads(schema_bytes(channel))
    return parsed


# ------------------------------------------------------------------------------------------ payloads


def _json_default(obj: object) -> object:
    # numpy scalars and arrays (no numpy import needed), enums as their values
    if isinstance(obj, enum.Enum):
        return obj.value
    tolist = getattr(obj, "tolist", None)
    if callable(tolist):
        return tolist()
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def _find_bad_value(value: object, path: str) -> tuple[str, str] | None:
    """The first field that JSON cannot carry, as (path, what is wrong)."""
    if isinstance(value, bool | int | str) or value is None:
        return None
    if isinstance(value, float):
        return None if math.isfinite(value) else (path, f"is {value!r}")
    if isinstance(value, Mapping):
        for key, item in value.items():
            if not isinstance(key, str | int | float | bool) and key is not None:  # what json accepts
                return (path or "payload", f"has a key JSON cannot carry, {key!r}")
            found = _find_bad_value(item, f"{path}.{key}" if path else str(key))
            if found:
                return found
        return None
    if isinstance(value, list | tuple):
        for i, item in enumerate(value):
            found = _find_bad_value(item, f"{path}[{i}]")
            if found:
                return found
        return None
    try:
        converted = _json_default(value)
    except TypeError as exc:
        return (path, str(exc))
    return _find_bad_value(converted, path)


def encode_payload(channel: str, payload: Mapping[str, Any]) -> bytes:
    """Compact JSON of a payload; ValueError naming the field that holds NaN, infinity or a non-JSON value."""
    try:
        text = json.dumps(payload, allow_nan=False, separators=(",", ":"), default=_json_default)
    except (ValueError, TypeError) as exc:
        found = _find_bad_value(payload, "")
        if found is None:  # pragma: no cover - json refused something the walker accepts
            raise ValueError(f"{channel} payload is not JSON: {exc}") from exc
        where, what = found
        raise ValueError(
            f"{channel} payload field {where} {what}: NaN, infinity and non-JSON values cannot be recorded "
            "(send null for 'no value')"
        ) from exc
    return text.encode()


# ------------------------------------------------------------------------------------------ recorder


def _end_chunk(writer: Writer, stream: IO[bytes]) -> None:
    """Write the chunk in progress (if it holds messages) and push every buffered byte to the OS."""
    public_flush = getattr(writer, "flush", None)
    if callable(public_flush):  # mcap >= 1.6
        public_flush()
    else:
        _end_chunk_private(writer, stream)


def _end_chunk_private(writer: Writer, stream: IO[bytes]) -> None:
    # Older mcap releases have no public way to end a chunk early. These are the two name-mangled
    # private methods that the public Writer.flush() of mcap 1.6 calls; this is the only place this
    # module touches mcap internals (tested against the installed version in test_recording.py).
    writer._Writer__finalize_chunk()  # type: ignore[attr-defined]
    writer._Writer__flush()  # type: ignore[attr-defined]
    stream.flush()


class Recorder:
    """Writes one session to an MCAP file: one JSON channel per entry of `CHANNELS`.

    The file is created exclusively (an existing file is never overwritten: FileExistsError). The
    chunk in progress is written out and the file flushed whenever `flush_period_s` of monotonic time
    has passed since the last flush (checked on each `write` and by `flush_if_due`), or when a chunk
    exceeds `chunk_size` bytes, so a killed process loses at most about `flush_period_s` of messages.
    With `flush_on_write=False` the owner calls `flush_if_due` where a cut is harmless (the daemon: between
    samples, so that a sample and the estimate it produced are on the same side of a kill).
    Safe to call from several threads (one lock), though the pipeline thread is meant to own it.
    """

    def __init__(
        self,
        path: Path,
        *,
        flush_period_s: float = 1.0,
        chunk_size: int = 64 * 1024,
        flush_on_write: bool = True,
    ) -> None:
        if not flush_period_s > 0:
            raise ValueError(f"flush_period_s must be > 0, got {flush_period_s!r}")
        if chunk_size <= 0:
            raise ValueError(f"chunk_size must be > 0, got {chunk_size!r}")
        self._path = Path(path)
        self._flush_period_s = float(flush_period_s)
        self._flush_on_write = flush_on_write
        self._lock = threading.Lock()
        self._closed = False
        self._sequence = 0
        self._required = {
            c: tuple(schema_for(c).get("required", ())) for c in (*CHANNELS, *FOXGLOVE_CHANNELS)
        }
        self._schema_ids = {c: str(schema_for(c)["$id"]) for c in (*CHANNELS, *FOXGLOVE_CHANNELS)}
        self._file: IO[bytes] = open(self._path, "xb")  # noqa: SIM115 - owned until close()
        try:
            self._writer = Writer(self._file, chunk_size=chunk_size, compression=_compression())
            self._writer.start(profile="", library=f"seedloc; {LIBRARY_IDENTIFIER}")
            self._channel_ids: dict[str, int] = {}
            for channel in CHANNELS:
                schema_id = self._writer.register_schema(
                    name=self._schema_ids[channel], encoding=SCHEMA_ENCODING, data=schema_bytes(channel)
                )
                self._channel_ids[channel] = self._writer.register_channel(
                    topic=TOPIC_PREFIX + channel, message_encoding=MESSAGE_ENCODING, schema_id=schema_id
                )
            # The magic and header reach the disk now, so even an empty session is a readable MCAP.
            _end_chunk(self._writer, self._file)
        except BaseException:
            self._file.close()
            raise
        self._last_flush = time.monotonic()
        log.info("recording to %s", self._path)

    @property
    def path(self) -> Path:
        """The file being written."""
        return self._path

    @property
    def messages_written(self) -> int:
        """How many messages `write` accepted (durable only up to the last flush)."""
        return self._sequence

    @property
    def closed(self) -> bool:
        """True once `close` has finalised the file."""
        return self._closed

    def write(self, channel: str, payload: Mapping[str, Any], log_time_ns: int) -> int:
        """Record one message; returns its sequence number (global across channels, from 0).

        `log_time_ns` is the MCAP log time (also used as publish time); Foxglove shows it as a date, so
        Unix-epoch nanoseconds are the friendliest choice. Raises ValueError for an unknown channel, a
        payload missing a field its schema requires, a `schema` field naming another schema than the
        channel's, or a value JSON cannot carry (NaN, infinity), naming the field; nothing is recorded
        then and the sequence number is not used.
        """
        channel_id = self._channel_ids.get(channel)
        if channel_id is None and channel not in FOXGLOVE_CHANNELS:
            known = ", ".join((*CHANNELS, *FOXGLOVE_CHANNELS))
            raise ValueError(f"unknown recording channel {channel!r}; expected one of {known}")
        if not isinstance(payload, Mapping):
            raise TypeError(f"{channel} payload must be a JSON object (dict), got {type(payload).__name__}")
        if isinstance(log_time_ns, bool) or not isinstance(log_time_ns, int) or log_time_ns < 0:
            raise ValueError(f"log_time_ns must be a non-negative integer, got {log_time_ns!r}")
        missing = [name for name in self._required[channel] if name not in payload]
        if missing:
            raise ValueError(
                f"{channel} payload lacks required field(s) {', '.join(missing)} "
                f"(schema {self._schema_ids[channel]})"
            )
        tag = payload.get("schema", self._schema_ids[channel])
        if tag != self._schema_ids[channel]:  # a message sent to the wrong channel
            raise ValueError(
                f"{channel} payload field schema is {tag!r}; "
                f"the {channel} channel records {self._schema_ids[channel]}"
            )
        data = encode_payload(channel, payload)
        with self._lock:
            if self._closed:
                raise ValueError(f"recording {self._path} is closed")
            sequence = self._sequence
            if channel_id is None:
                channel_id = self._register_foxglove(channel)
            if sequence >= _SEQUENCE_LIMIT:
                raise ValueError(
                    f"recording {self._path} is full: {sequence} messages (MCAP sequence is 32-bit)"
                )
            self._writer.add_message(
                channel_id=channel_id,
                log_time=log_time_ns,
                data=data,
                publish_time=log_time_ns,
                sequence=sequence,
            )
            self._sequence += 1
            if self._flush_on_write and time.monotonic() - self._last_flush >= self._flush_period_s:
                self._flush_locked()
        return sequence

    def _register_foxglove(self, channel: str) -> int:
        """With the lock held: the schema and channel records go into the chunk in progress, before the
        channel's first message, so a reader of a cut-off file still finds them."""
        topic, name = FOXGLOVE_CHANNELS[channel]
        schema_id = self._writer.register_schema(
            name=name, encoding=SCHEMA_ENCODING, data=schema_bytes(channel)
        )
        channel_id: int = self._writer.register_channel(
            topic=topic, message_encoding=MESSAGE_ENCODING, schema_id=schema_id
        )
        self._channel_ids[channel] = channel_id
        return channel_id

    def flush(self) -> None:
        """Write the chunk in progress and flush the file: everything written so far is then on disk in
        whole chunks, readable by `read_recording` even if the process dies next. No-op once closed."""
        with self._lock:
            if not self._closed:
                self._flush_locked()

    def flush_if_due(self) -> bool:
        """Flush if `flush_period_s` has passed since the last flush; True if it did.

        Call this from the owner's idle ticks so a sparse stream is still flushed on time (`write`
        checks the same clock, but only when a message arrives)."""
        with self._lock:
            if self._closed or time.monotonic() - self._last_flush < self._flush_period_s:
                return False
            self._flush_locked()
            return True

    def _flush_locked(self) -> None:
        _end_chunk(self._writer, self._file)
        self._last_flush = time.monotonic()

    def close(self) -> None:
        """Finalise the file (last chunk, summary, index, footer) and close it. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._writer.finish()
            finally:
                self._file.close()
        log.info("recording closed: %s (%d messages)", self._path, self._sequence)

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


# ------------------------------------------------------------------------------------------- reading


@dataclass(frozen=True, slots=True)
class RecordedMessage:
    """One message read back from a recording."""

    channel: str  # "pose", "distance", ... (the topic without "/seedloc/")
    sequence: int
    log_time_ns: int
    payload: dict[str, Any]


@dataclass(frozen=True)
class ReadReport:
    """What reading a recording found."""

    messages: int
    complete: bool  # False if the file ends without its footer/summary (killed process) or is truncated
    bytes_read: int  # end of the last whole record read
    bytes_total: int
    last_log_time_ns: int | None
    detail: str  # human sentence: what was cut, where


@dataclass(frozen=True, slots=True)
class _Raw:
    """A message as stored, with the channel and schema it was recorded under (for `recover`)."""

    message: Message
    channel: Channel
    schema: Schema | None


def _opcode_name(opcode: int) -> str:
    try:
        return Opcode(opcode).name
    except ValueError:
        return f"unknown (opcode 0x{opcode:02x})"


class RecordingReader:
    """Streams the messages of a recording in file order, in constant memory; then `report`.

    File order is sequence order for a file `Recorder` wrote (sequence numbers are taken under the same
    lock that writes), so a long session can be replayed without holding it all::

        reader = RecordingReader(path)
        for m in reader:
            ...
        print(reader.report.detail)

    Reads records with the mcap stream reader (never needs the summary) and stops at the first record
    that is cut or unreadable; a whole chunk whose CRC or decompression fails is skipped and reported.
    """

    def __init__(self, path: Path) -> None:
        self._path = Path(path)
        self._report: ReadReport | None = None
        self._is_mcap = True

    @property
    def path(self) -> Path:
        """The file being read."""
        return self._path

    @property
    def report(self) -> ReadReport:
        """What was read and what was lost; RuntimeError until the iteration has run to its end."""
        if self._report is None:
            raise RuntimeError(f"read {self._path} to the end before asking for its report")
        return self._report

    def __iter__(self) -> Iterator[RecordedMessage]:
        for raw, payload in self._scan():
            yield RecordedMessage(
                channel=raw.channel.topic.removeprefix(TOPIC_PREFIX),
                sequence=raw.message.sequence,
                log_time_ns=raw.message.log_time,
                payload=payload,
            )

    def _scan(self) -> Iterator[tuple[_Raw, dict[str, Any]]]:
        """Every readable message in file order; sets `report` when the file is exhausted."""
        self._report = None
        scan = _Scan(total=self._path.stat().st_size)
        with open(self._path, "rb") as f:
            for inner in _whole_records(f, scan):
                yield from _messages(inner, scan)
            _look_at_the_end(f, scan)
        self._is_mcap = scan.starts_like_mcap or scan.total == 0
        self._report = ReadReport(
            messages=scan.n,
            complete=scan.finished and not scan.bad_chunks and not scan.skipped,
            bytes_read=scan.good_end,
            bytes_total=scan.total,
            last_log_time_ns=scan.last_log,
            detail=_state_sentence(self._path.name, scan) + _losses_sentence(scan),
        )


@dataclass(slots=True)
class _Scan:
    """What reading a recording has found so far (RecordingReader._scan fills it as it reads)."""

    total: int  # the file's size in bytes
    good_end: int = 0  # byte offset just past the last record read whole
    chunks_ok: int = 0
    n: int = 0  # messages yielded
    last_log: int | None = None
    bad_chunks: list[int] = field(default_factory=list)  # byte offsets of chunks that failed CRC or decoding
    skipped: int = 0  # messages in whole chunks that could not be decoded (no channel, not JSON)
    saw_data_end: bool = False
    saw_footer: bool = False
    finished: bool = False  # the stream reader reached the end of a finalised file
    starts_like_mcap: bool = False
    next_opcode: int | None = None  # of the record that is cut, if any
    next_length: int | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)


def _whole_records(f: IO[bytes], scan: _Scan) -> Iterator[list[object]]:
    """The records of each whole top-level record in turn (a chunk's contents, or the record itself), up
    to the first that is cut or unreadable; a chunk that fails its CRC or decompression gives none."""
    records = iter(
        StreamReader(f, emit_chunks=True, validate_crcs=True, record_size_limit=scan.total).records
    )
    while scan.total > 0:
        start = f.tell()
        try:
            record = next(records)
        except StopIteration:
            scan.finished = True
            scan.good_end = f.tell()
            return
        except Exception:  # noqa: BLE001 - whatever the parser raises on cut or damaged bytes
            return
        inner: list[object] = [record]
        if isinstance(record, Chunk):
            try:
                inner = list(breakup_chunk(record, validate_crc=True))
            except Exception:  # noqa: BLE001 - a whole chunk with damaged bytes: skip it, read on
                scan.bad_chunks.append(start)
                inner = []
            else:
                scan.chunks_ok += 1
        scan.good_end = f.tell()
        scan.saw_data_end = scan.saw_data_end or isinstance(record, DataEnd)
        scan.saw_footer = scan.saw_footer or isinstance(record, Footer)
        yield inner


def _messages(records: list[object], scan: _Scan) -> Iterator[tuple[_Raw, dict[str, Any]]]:
    """The messages among `records` whose channel is known and whose payload is a JSON object; schemas and
    channels are taken note of as they come."""
    for r in records:
        if isinstance(r, Schema):
            scan.schemas[r.id] = r
        elif isinstance(r, Channel):
            scan.channels[r.id] = r
        elif isinstance(r, Message):
            channel = scan.channels.get(r.channel_id)
            try:
                payload = json.loads(r.data) if channel is not None else None
            except ValueError:
                payload = None
            if channel is None or not isinstance(payload, dict):
                scan.skipped += 1
                continue
            scan.n += 1
            scan.last_log = r.log_time if scan.last_log is None else max(scan.last_log, r.log_time)
            yield _Raw(r, channel, scan.schemas.get(channel.schema_id)), payload


def _look_at_the_end(f: IO[bytes], scan: _Scan) -> None:
    """Whether the file starts like an MCAP, and the opcode and declared length of the record it is cut in."""
    f.seek(0)
    scan.starts_like_mcap = scan.total > 0 and MCAP0_MAGIC.startswith(f.read(len(MCAP0_MAGIC)))
    if not scan.finished and scan.good_end < scan.total:
        f.seek(scan.good_end)
        head = f.read(9)
        if head:
            scan.next_opcode = head[0]
        if len(head) == 9:
            scan.next_length = struct.unpack("<Q", head[1:])[0]


def _state_sentence(name: str, scan: _Scan) -> str:
    """How the file ends: empty, not an MCAP, complete, unfinalised, or cut (and where)."""
    n, total, good_end = scan.n, scan.total, scan.good_end
    chunk_words = f"{scan.chunks_ok} whole chunk{'s' if scan.chunks_ok != 1 else ''}"
    if total == 0:
        return f"{name} is empty: nothing was written (the writer died before its first flush)."
    if good_end == 0 and not scan.starts_like_mcap:
        return f"{name} is not an MCAP file (it does not start with the MCAP magic); nothing recovered."
    if good_end == 0:
        return f"{name} is cut inside its magic and header (only {total} bytes): nothing was recorded."
    if scan.finished and (scan.bad_chunks or scan.skipped):
        return (
            f"{name} was finalised (summary and footer present), but is damaged: "
            f"{n} messages in {chunk_words}."
        )
    if scan.finished:
        detail = f"{name} is complete: {n} messages in {chunk_words}, summary and footer present."
        if good_end < total:
            detail += f" {total - good_end} bytes after the footer were ignored."
        return detail
    if scan.saw_footer:
        return (
            f"{name}: all {n} messages read, but the closing magic after the footer is cut "
            f"(file ends at byte {total})."
        )
    if scan.saw_data_end:
        return (
            f"{name}: all {n} messages read (data section complete), but the summary is cut at byte "
            f"{good_end} of {total}; `seedloc recover` rewrites it."
        )
    if good_end == total:
        return (
            f"{name} was not finalised (writer killed, or still recording): {n} messages in "
            f"{chunk_words}, all {total} bytes read; whatever the writer still held in memory (at most "
            "one flush period) is not in the file."
        )
    what = "record" if scan.next_opcode is None else f"{_opcode_name(scan.next_opcode)} record"
    declared = "" if scan.next_length is None else f" (declared {scan.next_length} bytes)"
    return (
        f"{name} is cut inside a {what}{declared} starting at byte {good_end} of {total}: "
        f"{n} messages read from {chunk_words} before it; the last {total - good_end} bytes are lost."
    )


def _losses_sentence(scan: _Scan) -> str:
    """What was skipped inside the part that was read (empty when nothing was)."""
    detail = ""
    if scan.bad_chunks:
        bad = scan.bad_chunks
        where = ", ".join(str(b) for b in bad[:5]) + (", ..." if len(bad) > 5 else "")
        detail += (
            f" {len(bad)} damaged chunk(s) failed their CRC or decompression and were skipped "
            f"(at byte {where})."
        )
    if scan.skipped:
        detail += f" {scan.skipped} message(s) without a known channel or with invalid JSON were skipped."
    return detail


def read_recording(path: Path) -> tuple[list[RecordedMessage], ReadReport]:
    """Every readable message of a recording, sorted by sequence (the order the pipeline wrote them).

    Works on a finalised file, on the file of a killed process (no summary), and on a file cut at any
    byte: everything in the whole chunks before the damage is returned, and the report says what was
    lost and where. Holds every message in memory (about 2 kB each); `RecordingReader` streams.
    """
    reader = RecordingReader(path)
    messages = sorted(reader, key=lambda m: m.sequence)
    return messages, reader.report


def recover(path: Path, out_path: Path) -> ReadReport:
    """Write a new, finalised MCAP (summary, chunk and message indexes) with everything readable from a
    damaged one: the same schemas, channels, sequence numbers and times, in file order, streamed. Returns
    the report of reading the damaged file. Refuses to overwrite: `out_path` must not exist
    (FileExistsError). ValueError if the input is not an MCAP file at all (nothing is written then)."""
    path, out_path = Path(path), Path(out_path)
    if out_path.resolve() == path.resolve():
        raise ValueError(f"recover would overwrite its input {path}; choose another output file")
    reader = RecordingReader(path)
    with open(out_path, "xb") as out:
        try:
            writer = Writer(out, chunk_size=1024 * 1024, compression=_compression())
            writer.start(profile="", library=f"seedloc recover; {LIBRARY_IDENTIFIER}")
            schema_ids: dict[int, int] = {}
            channel_ids: dict[int, int] = {}
            for raw, _ in reader._scan():
                message, channel, schema = raw.message, raw.channel, raw.schema
                if channel.id not in channel_ids:
                    new_schema = 0
                    if schema is not None:
                        if schema.id not in schema_ids:
                            schema_ids[schema.id] = writer.register_schema(
                                schema.name, schema.encoding, schema.data
                            )
                        new_schema = schema_ids[schema.id]
                    channel_ids[channel.id] = writer.register_channel(
                        channel.topic, channel.message_encoding, new_schema, dict(channel.metadata)
                    )
                writer.add_message(
                    channel_id=channel_ids[channel.id],
                    log_time=message.log_time,
                    data=message.data,
                    publish_time=message.publish_time,
                    sequence=message.sequence,
                )
            if not reader._is_mcap:
                raise ValueError(reader.report.detail)
            writer.finish()
        except BaseException:
            out.close()
            out_path.unlink(missing_ok=True)
            raise
    report = reader.report
    log.info("recovered %d messages from %s into %s", report.messages, path, out_path)
    return report


# ---------------------------------------------------------------------------------------------- CLI


def add_recover_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of `seedloc recover FILE [--out OUT]`."""
    parser.description = (
        "Read a session recording that a killed or crashed daemon left without its summary (or that was cut "
        "short), report what is readable and what was lost, and write a finalised copy."
    )
    parser.add_argument("file", type=Path, help="the damaged .mcap recording")
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="where to write the finalised copy (default FILE.recovered.mcap)",
    )


def run_recover(args: argparse.Namespace) -> int:
    """`seedloc recover`: print the read report as a sentence and write the finalised copy.

    Exit code 0 when messages were recovered, 1 when the file held none (OUT is still written)."""
    src: Path = args.file
    out: Path = args.out if args.out is not None else src.with_suffix(".recovered.mcap")
    if not src.is_file():
        raise UserError(f"{src}: no such recording")
    if out.exists():
        raise UserError(f"{out} already exists; remove it or choose another file with --out")
    try:
        report = recover(src, out)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    print(report.detail)
    print(f"Wrote {report.messages} messages to {out} (finalised, with summary and index).")
    return 0 if report.messages > 0 else 1
