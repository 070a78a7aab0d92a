"""OpenIGTLink server for 3D Slicer and other navigation software (design §5.4): an adapter on zenoh.

`IgtlAdapter` subscribes to the daemon's own keys (`seed`, `probe/tip`) and turns each message into
OpenIGTLink messages packed with pyigtl's message classes (header version 2, millimetres, device names of
at most 20 bytes, the frame named `Tracker` or after the reference tool):

- TRANSFORM `ProbeToTracker` (marker pose) and `ProbeTipToTracker` (tip, identity rotation), pose rate;
- TRANSFORM `SeedToTracker` (translation = seed, identity rotation), per estimate;
- TRANSFORM `SeedCovToTracker`: affine, columns = the 95 % ellipsoid's principal axes scaled by their
  semi-axis lengths, translation = seed (a unit sphere model under it draws the ellipsoid);
- POINT `Seed` (diameter 2·r95) and STRING `SeedStatus` (the seed JSON message as published);
- for each navigated tool (`tool/<name>`): TRANSFORM `<Tool>TipTo<Frame>` and STRING `<Tool>ToSeed`.

`IgtlServer` is a socket server of our own (pyigtl's blocks, serves one client and replaces the process's
signal handlers): one thread with a selector, any number of clients, each with a bounded queue that drops
its oldest message when full, non-blocking sends, so a slow or stalled client loses only its own messages.
A client whose socket accepts nothing for `send_timeout_s` while messages wait (stalled, or half-open: the
peer vanished without a FIN) is dropped; TCP keep-alive and TCP_USER_TIMEOUT find a half-open peer on an
idle link too. What clients send is framed and checked (codec.MessageReader); a peer that sends garbage,
an absurd body size or a bad CRC is dropped and logged. A dropped client may reconnect at any time.
"""

from __future__ import annotations

import contextlib
import json
import logging
import selectors
import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyigtl

from seedloc.drivers.base import ProtocolError
from seedloc.drivers.igtl.codec import MessageReader
from seedloc.service.config import OpenIGTLinkSettings

log = logging.getLogger(__name__)

HEADER_VERSION = 2
CHI2_3_95 = 7.814727903251178  # 95 % quantile of chi-square with 3 degrees of freedom
# What a client may send us (Slicer sends small status and query messages); more is not a client.
CLIENT_MAX_BODY_BYTES = 1024 * 1024
# A small kernel buffer per client: a stalled client then holds little stale data in the kernel, and our
# own bounded queue (which drops the oldest) decides what it gets when it reads again.
SNDBUF_BYTES = 64 * 1024
SEND_CHUNK_BYTES = 64 * 1024
MAX_CLIENTS = 64
KEEPALIVE_IDLE_S, KEEPALIVE_INTERVAL_S, KEEPALIVE_COUNT = 5, 2, 3


def frame_device(frame: str) -> str:
    """The OpenIGTLink name of the estimate's frame: `tracker` → `Tracker`, `reference` → `Reference`."""
    return frame[:1].upper() + frame[1:]


# ----- zenoh messages → OpenIGTLink messages -------------------------------------------------------------
def _transform(name: str, matrix: np.ndarray, t_unix_s: float) -> pyigtl.TransformMessage:
    m = pyigtl.TransformMessage(matrix, timestamp=t_unix_s, device_name=name)
    m.header_version = HEADER_VERSION
    return m


def ellipsoid_axes_mm(cov_mm2: np.ndarray) -> np.ndarray:
    """3×3 matrix whose columns are the 95 % ellipsoid's principal axes scaled by their semi-axis lengths
    (k·√λ), right-handed, so that it maps the unit sphere onto the ellipsoid."""
    sym = 0.5 * (cov_mm2 + cov_mm2.T)
    lam, vec = np.linalg.eigh(sym)
    if np.linalg.det(vec) < 0:
        vec[:, 0] = -vec[:, 0]
    return np.asarray(vec * np.sqrt(CHI2_3_95 * np.clip(lam, 0.0, None)))


def seed_messages(seed: dict[str, Any], raw_json: str | None = None) -> list[pyigtl.MessageBase]:
    """SeedToTracker, SeedCovToTracker, Seed and SeedStatus for one `seed` message."""
    f = frame_device(str(seed["frame"]))
    t = float(seed["t_unix_s"])
    pos = np.asarray(seed["position_mm"], dtype=float).reshape(3)
    cov = np.asarray(seed["covariance_mm2"], dtype=float).reshape(3, 3)
    out: list[pyigtl.MessageBase] = []
    m = np.eye(4)
    m[:3, 3] = pos
    out.append(_transform(f"SeedTo{f}", m, t))
    if np.all(np.isfinite(cov)):
        c = np.eye(4)
        c[:3, :3] = ellipsoid_axes_mm(cov)
        c[:3, 3] = pos
        out.append(_transform(f"SeedCovTo{f}", c, t))
    r95 = seed.get("r95_mm")
    diameter = 2.0 * float(r95) if isinstance(r95, int | float) and np.isfinite(r95) else 0.0
    point = pyigtl.PointMessage(
        positions=pos,
        names="Seed",
        groups="seedloc",
        rgba_colors=[0, 200, 80, 255],
        diameters=diameter,
        timestamp=t,
        device_name="Seed",
    )
    point.header_version = HEADER_VERSION
    out.append(point)
    text = raw_json if raw_json is not None and raw_json.isascii() else None
    if text is None:  # pyigtl 0.3.4 packs only ASCII strings (its encode_text catches the wrong error)
        text = json.dumps(seed, separators=(",", ":"))
    status = pyigtl.StringMessage(text, timestamp=t, device_name="SeedStatus")
    status.header_version = HEADER_VERSION
    out.append(status)
    return out


def tip_messages(tip: dict[str, Any]) -> list[pyigtl.MessageBase]:
    """ProbeToTracker (when the message carries the marker pose) and ProbeTipToTracker for `probe/tip`."""
    f = frame_device(str(tip["frame"]))
    t = float(tip["t_unix_s"])
    out: list[pyigtl.MessageBase] = []
    q, p = tip.get("marker_q_wxyz"), tip.get("marker_p_mm")
    if q is not None and p is not None:
        w, x, y, z = (float(v) for v in q)
        n = (w * w + x * x + y * y + z * z) ** 0.5
        w, x, y, z = w / n, x / n, y / n, z / n
        m = np.eye(4)
        m[:3, :3] = [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
        m[:3, 3] = np.asarray(p, dtype=float)
        out.append(_transform(f"ProbeTo{f}", m, t))
    m = np.eye(4)
    m[:3, 3] = np.asarray(tip["tip_mm"], dtype=float)
    out.append(_transform(f"ProbeTipTo{f}", m, t))
    return out


def tool_messages(tool: dict[str, Any], raw_json: str | None = None) -> list[pyigtl.MessageBase]:
    """<Tool>TipTo<Frame> (tip, identity rotation) and <Tool>ToSeed (the tool JSON) for `tool/<name>`."""
    f = frame_device(str(tool["frame"]))
    name = frame_device(str(tool["tool"]))
    t = float(tool["t_unix_s"])
    m = np.eye(4)
    m[:3, 3] = np.asarray(tool["tip_mm"], dtype=float)
    text = (
        raw_json if raw_json is not None and raw_json.isascii() else json.dumps(tool, separators=(",", ":"))
    )
    status = pyigtl.StringMessage(text, timestamp=t, device_name=f"{name}ToSeed")
    status.header_version = HEADER_VERSION
    return [_transform(f"{name}TipTo{f}", m, t), status]


# ----- the socket server ---------------------------------------------------------------------------------
@dataclass
class _Client:
    sock: socket.socket
    peer: str
    queue: deque[bytes]
    reader: MessageReader = field(default_factory=lambda: MessageReader(CLIENT_MAX_BODY_BYTES))
    out: memoryview = field(default_factory=lambda: memoryview(b""))
    progress_s: float = 0.0  # monotonic s of the last send that moved bytes (or when data began to wait)
    error: str = ""  # a send failed on a publishing thread; the server thread drops the client
    sent_messages: int = 0
    dropped_messages: int = 0
    received_messages: int = 0


class IgtlServer:
    """Listens at construction (an address in use raises OSError); `start` runs the thread."""

    def __init__(self, host: str, port: int, queue_max: int = 256, send_timeout_s: float = 5.0) -> None:
        self.queue_max = queue_max
        self.send_timeout_s = send_timeout_s
        self._listener = socket.create_server((host, port), backlog=16)
        self._listener.setblocking(False)
        self.address: tuple[str, int] = self._listener.getsockname()[:2]
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._woken = False
        self._sel = selectors.DefaultSelector()
        self._sel.register(self._listener, selectors.EVENT_READ, None)
        self._sel.register(self._wake_r, selectors.EVENT_READ, None)
        self._clients: dict[int, _Client] = {}
        self._lock = threading.Lock()  # the client table and queues: broadcast() runs on other threads
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="seedloc-openigtlink")
        self.heartbeat = time.monotonic()
        self.accepted = 0
        self.dropped_clients: dict[str, int] = {}  # reason -> count
        self.broadcasts = 0

    # ----- public, any thread ------------------------------------------------------------------------
    def start(self) -> None:
        self._thread.start()
        log.info("OpenIGTLink server listening on %s:%d", *self.address)

    def stop(self, timeout_s: float = 3.0) -> bool:
        self._stop.set()
        self._wake()
        if self._thread.is_alive():
            self._thread.join(timeout_s)
        stopped = not self._thread.is_alive()
        if stopped:  # the thread owns the sockets while it runs
            with self._lock:
                for c in list(self._clients.values()):
                    self._close(c, None)
            self._sel.close()
            self._listener.close()
            self._wake_r.close()
            self._wake_w.close()
        return stopped

    @property
    def alive(self) -> bool:
        return self._thread.is_alive() and time.monotonic() - self.heartbeat < 10.0

    def broadcast(self, data: bytes) -> None:
        """Queue one packed message (or several, concatenated) for every client, and send it at once to
        each client with nothing else waiting (non-blocking: the socket takes it or the server thread
        sends it later). Sending here spares a thread hop and a GIL hand-over, which would otherwise add
        up to the interpreter's switch interval (5 ms) while the publishing thread computes on."""
        wake = False
        with self._lock:
            self.broadcasts += 1
            for c in self._clients.values():
                if c.error:
                    continue
                idle = not c.out and not c.queue
                if len(c.queue) == c.queue.maxlen:
                    c.dropped_messages += 1  # the deque drops its oldest on append
                c.queue.append(data)
                if idle:
                    c.progress_s = time.monotonic()
                    c.error = self._flush_locked(c)
                wake = wake or bool(c.error or c.out or c.queue)
            wake = wake and not self._woken
            self._woken = self._woken or wake
        if wake:
            self._wake()

    def _flush_locked(self, c: _Client) -> str:
        """Send what waits until the socket would block; with the lock held. An error text, or ""."""
        while True:
            if not c.out:
                if not c.queue:
                    return ""
                parts, size = [], 0
                while c.queue and size < SEND_CHUNK_BYTES:
                    parts.append(c.queue.popleft())
                    size += len(parts[-1])
                c.out = memoryview(b"".join(parts))
                c.sent_messages += len(parts)
            try:
                n = c.sock.send(c.out)
            except BlockingIOError:
                return ""
            except OSError as exc:  # ECONNRESET, EPIPE, ETIMEDOUT (TCP_USER_TIMEOUT on a half-open link)
                return f"send failed: {exc}"
            if n == 0:
                return ""
            c.out = c.out[n:]
            c.progress_s = time.monotonic()

    def stats(self) -> dict[str, Any]:
        with self._lock:
            clients = [
                {
                    "peer": c.peer,
                    "queued": len(c.queue),
                    "sent": c.sent_messages,
                    "dropped": c.dropped_messages,
                    "received": c.received_messages,
                }
                for c in self._clients.values()
            ]
        return {
            "listen": f"{self.address[0]}:{self.address[1]}",
            "clients": clients,
            "accepted": self.accepted,
            "dropped_clients": dict(self.dropped_clients),
        }

    # ----- the thread --------------------------------------------------------------------------------
    def _wake(self) -> None:
        # Full: a wake-up is already pending; closed: stopping.
        with contextlib.suppress(BlockingIOError, OSError):
            self._wake_w.send(b"\0")

    def _run(self) -> None:
        while not self._stop.is_set():
            self.heartbeat = time.monotonic()
            for key, events in self._sel.select(timeout=0.5):
                sock = key.fileobj
                if sock is self._listener:
                    self._accept()
                elif sock is self._wake_r:
                    try:
                        while self._wake_r.recv(4096):
                            pass
                    except BlockingIOError:
                        pass
                    with self._lock:
                        self._woken = False
                else:
                    c = key.data
                    if c.sock.fileno() < 0:  # dropped earlier in this batch
                        continue
                    if events & selectors.EVENT_READ:
                        self._receive(c)
                    if events & selectors.EVENT_WRITE:
                        self._send(c)
            with self._lock:
                clients = list(self._clients.values())
            for c in clients:
                self._send(c)

    def _accept(self) -> None:
        while True:
            try:
                sock, addr = self._listener.accept()
            except BlockingIOError:
                return
            except OSError as exc:  # e.g. out of file descriptors: keep serving the others
                log.error("OpenIGTLink accept failed: %s", exc)
                return
            peer = f"{addr[0]}:{addr[1]}"
            if len(self._clients) >= MAX_CLIENTS:
                log.error("OpenIGTLink client %s refused: already %d clients", peer, MAX_CLIENTS)
                sock.close()
                self._count_drop("too-many-clients")
                continue
            self._configure(sock)
            c = _Client(sock, peer, deque(maxlen=self.queue_max))
            with self._lock:
                self._clients[sock.fileno()] = c
            self._sel.register(sock, selectors.EVENT_READ, c)
            self.accepted += 1
            log.info("OpenIGTLink client %s connected (%d in all)", peer, len(self._clients))

    def _configure(self, sock: socket.socket) -> None:
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # a pose is a small message: send it now
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SNDBUF_BYTES)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE, 1)
        for opt, value in (
            ("TCP_KEEPIDLE", KEEPALIVE_IDLE_S),
            ("TCP_KEEPINTVL", KEEPALIVE_INTERVAL_S),
            ("TCP_KEEPCNT", KEEPALIVE_COUNT),
            ("TCP_USER_TIMEOUT", int(1000 * self.send_timeout_s)),
        ):
            if hasattr(socket, opt):  # Linux; elsewhere the send timeout below still applies
                sock.setsockopt(socket.IPPROTO_TCP, getattr(socket, opt), value)

    def _receive(self, c: _Client) -> None:
        try:
            data = c.sock.recv(65536)
        except BlockingIOError:
            return
        except OSError as exc:
            self._drop(c, "connection-error", f"receive failed: {exc}")
            return
        if not data:
            self._drop(c, "closed", "closed the connection", level=logging.INFO)
            return
        try:
            msgs = c.reader.feed(data)
        except ProtocolError as exc:
            self._drop(c, "bad-message", str(exc))
            return
        c.received_messages += len(msgs)
        for m in msgs:  # Slicer's status and query messages: nothing to answer for a streaming server
            log.debug("OpenIGTLink client %s sent %s %r", c.peer, m.header.type, m.header.device)
        if c.reader.error is not None:
            self._drop(c, "bad-message", str(c.reader.error))

    def _send(self, c: _Client) -> None:
        if c.sock.fileno() < 0:
            return
        with self._lock:
            was_pending = bool(c.out or c.queue)
            error = c.error or self._flush_locked(c)
            pending = bool(c.out or c.queue)
            now = time.monotonic()
            if pending and not was_pending:
                c.progress_s = now
            stalled = pending and now - c.progress_s > self.send_timeout_s
        if error:
            self._drop(c, "connection-error", error)
            return
        if stalled:
            self._drop(c, "stalled", f"accepted no data for {self.send_timeout_s:g} s (stalled or half-open)")
            return
        want = selectors.EVENT_READ | (selectors.EVENT_WRITE if pending else 0)
        if self._sel.get_key(c.sock).events != want:
            self._sel.modify(c.sock, want, c)

    def _count_drop(self, reason: str) -> None:
        self.dropped_clients[reason] = self.dropped_clients.get(reason, 0) + 1

    def _drop(self, c: _Client, reason: str, detail: str, level: int = logging.WARNING) -> None:
        log.log(
            level,
            "OpenIGTLink client %s %s; dropped (%d messages sent, %d lost to its full queue)",
            c.peer,
            detail,
            c.sent_messages,
            c.dropped_messages,
        )
        self._count_drop(reason)
        with self._lock:
            self._close(c, reason)

    def _close(self, c: _Client, reason: str | None) -> None:
        """With the lock held."""
        self._clients.pop(c.sock.fileno(), None)
        with contextlib.suppress(KeyError, ValueError):
            self._sel.unregister(c.sock)
        c.sock.close()


# ----- the adapter ---------------------------------------------------------------------------------------
class IgtlAdapter:
    """Subscribes to `<prefix>/seed`, `<prefix>/probe/tip` and `<prefix>/tool/*` on a zenoh session and
    feeds the server.

    The callbacks run on whichever thread zenoh delivers on (for the daemon's own session, the publishing
    pipeline thread): they only decode JSON, pack and append to bounded queues, never touch a socket."""

    def __init__(self, session: Any, prefix: str, settings: OpenIGTLinkSettings) -> None:
        host, _, port = settings.listen.rpartition(":")
        self.server = IgtlServer(host, int(port), settings.queue, settings.send_timeout_s)
        self._session, self._prefix = session, prefix
        self._subs: list[Any] = []
        self.errors = 0
        self.last_error = ""

    def start(self) -> None:
        self.server.start()
        self._subs = [
            self._session.declare_subscriber(f"{self._prefix}/seed", self._callback(self._on_seed)),
            self._session.declare_subscriber(f"{self._prefix}/probe/tip", self._callback(self._on_tip)),
            self._session.declare_subscriber(f"{self._prefix}/tool/*", self._callback(self._on_tool)),
        ]

    def stop(self) -> bool:
        for s in self._subs:  # before the session closes (zenoh-python #434)
            s.undeclare()
        self._subs = []
        return self.server.stop()

    @property
    def alive(self) -> bool:
        return self.server.alive

    def stats(self) -> dict[str, Any]:
        st = self.server.stats()
        st["errors"] = self.errors
        st["last_error"] = self.last_error or None
        return st

    def _callback(
        self, handle: Callable[[dict[str, Any], str], list[pyigtl.MessageBase]]
    ) -> Callable[[Any], None]:
        def on_sample(sample: Any) -> None:
            try:
                text = sample.payload.to_string()
                msg = json.loads(text)
                packed = b"".join(m.pack() for m in handle(msg, text))
            except Exception as exc:  # noqa: BLE001 — a bad message must not reach zenoh's thread
                self.errors += 1
                self.last_error = f"{sample.key_expr}: {type(exc).__name__}: {exc}"
                if self.errors <= 5 or self.errors % 100 == 0:
                    log.error("OpenIGTLink: cannot convert %s (%d so far)", self.last_error, self.errors)
                return
            self.server.broadcast(packed)

        return on_sample

    def _on_seed(self, msg: dict[str, Any], text: str) -> list[pyigtl.MessageBase]:
        return seed_messages(msg, text)

    def _on_tip(self, msg: dict[str, Any], _text: str) -> list[pyigtl.MessageBase]:
        return tip_messages(msg)

    def _on_tool(self, msg: dict[str, Any], text: str) -> list[pyigtl.MessageBase]:
        return tool_messages(msg, text)
