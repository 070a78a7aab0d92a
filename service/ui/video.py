"""The camera video for the cart's page (the AR overlay, docs/ui.md): `seedloc ui` subscribes to the
daemon's `camera/frame` only while at least one page shows the video, and hands each page the newest
frame only, so a slow page skips frames and never holds up the others or the JSON messages.

To a page, a frame is one binary WebSocket message: a 4-byte big-endian length n, n bytes of UTF-8 JSON
(the frame's metadata as the daemon published it, `seedloc.camera-frame/1`), then the JPEG.
"""

from __future__ import annotations

import contextlib
import json
import logging
import struct
from collections import deque
from collections.abc import Callable
from typing import Any, Protocol

import zenoh

log = logging.getLogger(__name__)

KEY = "camera/frame"
MAX_HEADER_BYTES = 16384


class VideoPage(Protocol):
    video: bool
    frame: bytes | None
    frames_dropped: int

    def wake_writer(self) -> None: ...


def pack(header: bytes, jpeg: bytes) -> bytes:
    """The page's binary message: u32 big-endian header length, the JSON header, the JPEG."""
    return struct.pack(">I", len(header)) + header + jpeg


class VideoRelay:
    """Subscribes while someone watches; `pump` forwards the newest frame to every watching page.

    zenoh's callback thread keeps only the newest frame and calls `notify` (thread-safe), which makes the
    asyncio loop call `pump` soon; nothing runs for the video while nobody watches.
    """

    def __init__(self, session: zenoh.Session, prefix: str, notify: Callable[[], None]) -> None:
        self.session, self.prefix, self.notify = session, prefix, notify
        self.sub: Any = None
        self.newest: deque[Any] = deque(maxlen=1)  # a newer frame replaces the one not taken yet
        self.watchers: set[VideoPage] = set()
        self.frames = 0
        self.bad_frames = 0

    def want(self, page: VideoPage, on: bool) -> None:
        page.video = on
        if on:
            self.watchers.add(page)
        else:
            self.watchers.discard(page)
            page.frame = None
        self._update()

    def _update(self) -> None:
        if self.watchers and self.sub is None:
            self.sub = self.session.declare_subscriber(f"{self.prefix}/{KEY}", self._on_frame)
            log.info("a page shows the camera video: subscribed to %s/%s", self.prefix, KEY)
        elif not self.watchers and self.sub is not None:
            self.sub.undeclare()
            self.sub = None
            self.newest.clear()
            log.info("no page shows the camera video: unsubscribed")

    def _on_frame(self, sample: Any) -> None:  # zenoh's callback thread
        self.newest.append(sample)
        self.notify()

    def pump(self) -> int:
        """On the loop: the newest frame to every watching page. Returns the frames taken (0 or 1)."""
        try:
            newest = self.newest.popleft()
        except IndexError:
            return 0
        if self.sub is None:  # it came in while the last watcher left
            return 0
        n = 1
        att = newest.attachment
        header = att.to_bytes() if att is not None else b""
        try:
            meta = json.loads(header) if 0 < len(header) <= MAX_HEADER_BYTES else None
        except ValueError:
            meta = None
        if not isinstance(meta, dict) or meta.get("schema") != "seedloc.camera-frame/1":
            self.bad_frames += 1
            if self.bad_frames <= 3:
                log.warning("camera/frame without seedloc.camera-frame/1 metadata; ignored")
            return n
        self.frames += 1
        data = pack(header, newest.payload.to_bytes())
        for p in self.watchers:
            if p.frame is not None:
                p.frames_dropped += 1  # the page has not taken the previous one yet
            p.frame = data
            p.wake_writer()
        return n

    def close(self) -> None:
        self.watchers.clear()
        if self.sub is not None:
            with contextlib.suppress(zenoh.ZError):  # the session is already closed
                self.sub.undeclare()
            self.sub = None
        self.newest.clear()
