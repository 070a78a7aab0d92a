"""OpenIGTLink pose source: poses of one tool from a PlusServer or any OpenIGTLink server.

    igtl://host:18944?tool=ProbeToReference

Options: `tool` (required: the device name of the TRANSFORM or POSITION messages to use, at most 20 ASCII
bytes), `missing` (s without a message of that tool, while the server keeps talking, before a MISSING
pose is reported, and then again every `missing` s; default 0.25), `timeout` (s without any message at
all before the link counts as stalled: DeviceTimeout, and the caller reconnects; default 5),
`as` (the PoseSample tool, default `probe`, the role the pipeline localises with).

A message that the sender marks invalid (header-v2 metadata `TransformStatus` other than `OK`, as PLUS
does for a tool out of view) or that is not a rigid pose (non-finite, scaled) is a MISSING pose, never
a made-up one. Messages of other devices and types are counted and skipped. The sample counter counts
this connection's samples; host_ns is the instant the bytes were read (the sender's timestamp is its own
wall clock and is not used). Garbage, a bad CRC, an absurd body size or a truncated message is a
ProtocolError or DeviceDisconnected: OpenIGTLink has no resynchronisation marker, so the caller closes
and reconnects.
"""

from __future__ import annotations

import select
import socket
import time
from urllib.parse import urlsplit

from seedloc.drivers.base import (
    Device,
    DeviceConfigError,
    DeviceDisconnected,
    DeviceTimeout,
    ProtocolError,
    Sample,
    UrlOptions,
    no_pose,
)
from seedloc.drivers.igtl import codec
from seedloc.estimator.samples import PoseSample, PoseStatus

DEFAULT_PORT = 18944
_OPTIONS = {"tool", "missing", "timeout", "as"}


class IgtlPoseSource(Device):
    kind = "pose"

    def __init__(self, url: str) -> None:
        super().__init__(url)
        try:
            parts = urlsplit(url)
            port = parts.port or DEFAULT_PORT
        except ValueError as exc:
            raise DeviceConfigError(f"{url}: not a host:port URL: {exc}") from None
        if parts.scheme != "igtl" or not parts.hostname or parts.path not in ("", "/"):
            raise DeviceConfigError(f"{url}: expected igtl://host:port?tool=NAME")
        params = UrlOptions(url, _OPTIONS)
        tool = params.text("tool")
        if not tool or not tool.isascii() or not tool.isprintable() or len(tool) > codec.DEVICE_NAME_BYTES:
            raise DeviceConfigError(
                f"{url}: tool must name the OpenIGTLink device (1 to 20 printable ASCII characters), e.g. ?tool=ProbeToReference"
            )
        self.host, self.port, self.tool = parts.hostname, port, tool
        self.role = params.text("as") or "probe"
        self.missing_s = params.number("missing", 0.25, 0.01, 600)  # seconds
        self.timeout_s = params.number("timeout", 5.0, 0.01, 600)
        self._sock: socket.socket | None = None
        self._reader = codec.MessageReader()
        self._counter = 0
        self._last_tool_ns = 0
        self._last_any_ns = 0
        self._next_missing_ns = 0

    def _open(self) -> None:
        try:
            sock = socket.create_connection((self.host, self.port), timeout=min(self.timeout_s, 5.0))
        except TimeoutError as exc:
            raise DeviceTimeout(f"{self.url}: no answer from {self.host}:{self.port}") from exc
        except OSError as exc:  # refused, unreachable, unknown host (DNS may come back: retry)
            raise DeviceDisconnected(f"{self.url}: cannot connect to {self.host}:{self.port}: {exc}") from exc
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE, 1)
        sock.setblocking(False)
        self._sock = sock
        self._reader = codec.MessageReader()
        self._counter = 0
        now = time.monotonic_ns()
        self._last_tool_ns = self._last_any_ns = now
        self._next_missing_ns = now + int(self.missing_s * 1e9)

    def _close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def _read(self, timeout_s: float) -> list[Sample]:
        assert self._sock is not None
        deadline = time.monotonic_ns() + int(timeout_s * 1e9)
        out: list[Sample] = []
        while not out:
            now = time.monotonic_ns()
            if now >= self._next_missing_ns:
                out.append(self._missing(now))
                break
            if now - self._last_any_ns > self.timeout_s * 1e9:
                raise DeviceTimeout(f"{self.url}: no OpenIGTLink message for {self.timeout_s:g} s")
            wait_ns = min(deadline, self._next_missing_ns) - now
            if wait_ns <= 0:
                break
            ready, _, _ = select.select([self._sock], [], [], wait_ns * 1e-9)
            if not ready:
                continue
            try:
                data = self._sock.recv(1 << 16)
            except BlockingIOError:
                continue
            except OSError as exc:
                raise DeviceDisconnected(f"{self.url}: connection lost: {exc}") from exc
            read_ns = time.monotonic_ns()
            if not data:
                held = self._reader.pending
                raise DeviceDisconnected(
                    f"{self.url}: the server closed the connection"
                    + (f" in the middle of a message ({held} bytes held)" if held else "")
                )
            try:
                messages = self._reader.feed(data)
            except ProtocolError as exc:
                self.stats.corrupt += 1
                raise ProtocolError(f"{self.url}: {exc}") from None
            if messages:
                self._last_any_ns = read_ns
            for m in messages:
                if m.header.device != self.tool or m.header.type not in ("TRANSFORM", "POSITION"):
                    self.stats.extra["other_messages"] = self.stats.extra.get("other_messages", 0) + 1
                    continue
                try:
                    pose = codec.decode_pose(m)
                except ProtocolError as exc:
                    self.stats.corrupt += 1
                    raise ProtocolError(f"{self.url}: {exc}") from None
                out.append(self._sample(read_ns, pose))
            if self._reader.error is not None:  # after the good messages that came before it
                self.stats.corrupt += 1
                raise ProtocolError(f"{self.url}: {self._reader.error}")
        return out

    def _sample(self, read_ns: int, pose: codec.Pose) -> PoseSample:
        self._counter += 1
        self._last_tool_ns = read_ns
        self._next_missing_ns = read_ns + int(self.missing_s * 1e9)
        if not pose.valid:
            return no_pose(read_ns, self._counter, PoseStatus.MISSING, self.role)
        return PoseSample(read_ns, self._counter, pose.q_wxyz, pose.p_mm, PoseStatus.OK, self.role)

    def _missing(self, now_ns: int) -> PoseSample:
        self._counter += 1
        self._next_missing_ns = now_ns + int(self.missing_s * 1e9)
        return no_pose(now_ns, self._counter, PoseStatus.MISSING, self.role)


def from_url(url: str) -> Device:
    """The pose source a URL names (not yet opened); raises DeviceConfigError for a bad URL."""
    return IgtlPoseSource(url)
