"""`seedloc ui`: the cart's page, served by its own process that is a zenoh client of the daemon.

One asyncio loop does everything: aiohttp serves the static page and a WebSocket at /ws; zenoh's callback
threads only queue each sample (bounded, per subscription) and wake the loop, which takes everything
pending in one go and pushes each message to every page (`Inbox`); commands from a page become zenoh
queries on seedloc/<node>/cmd/<verb>, exactly as any other client sends them (docs/zenoh.md), run on a
small executor of our own because `get` blocks.

Roles: a page is an operator if it comes from loopback (unless `loopback_operator = false`) or once it has
sent the configured token in an `auth` message; otherwise it is view-only and told so. The token is
compared in constant time, never logged and never part of a URL.

WebSocket protocol (JSON text frames; docs/ui.md):
  server → page  {"type": "hello", "node", "role", "why", "token_accepted", "verbs", "limit_bytes"}
                 {"type": "msg", "key": "seed" | "probe/tip" | "tool/<name>" | ..., "data": {...}}
                 {"type": "link", "up": bool, "why": str}
                 {"type": "role", "role", "why"}
                 {"type": "reply", "id", "verb", "ok": bool, "result" | "error"}
                 {"type": "error", "error": str}          (a message the server could not use)
                 binary: one camera frame (service/ui/video.py), to a page that asked for the video
  page → server  {"type": "auth", "token": str}
                 {"type": "cmd", "id": int, "verb": str, "args": {...}}
                 {"type": "video", "on": bool}            (show the camera video, or stop it)
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import functools
import hmac
import ipaddress
import json
import logging
import signal
import threading
import time
from collections import deque
from collections.abc import Callable, Coroutine, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import zenoh
from aiohttp import WSMsgType, web

from seedloc.service.ui.video import VideoRelay

log = logging.getLogger(__name__)

UI_HELP = "The cart's web page: a zenoh client of the daemon serving the live 3-D view, status and commands."

STATIC = Path(__file__).resolve().parent / "static"
# The daemon's verbs (docs/zenoh.md); anything else is refused here and never reaches the daemon.
VERBS = ("start", "stop", "reset", "calibrate-time", "calibrate-tip", "estimate", "status")
KEYS = ("seed", "probe/tip", "tool/*", "guidance", "status", "health/*", "event", "calibration")
TOOLS = "tool/*"  # navigated tools (design §5.4), each at the pose rate: only the newest of each matters
RING = 256  # samples waiting per subscription: a flood loses its own oldest, nobody else's
MAX_COMMAND_BYTES = 4096  # the daemon's own limit on a command payload
MAX_MESSAGE_BYTES = 8192  # a page message above this is refused, the connection kept
MAX_FRAME_BYTES = 65536  # above this aiohttp closes the connection (1009, message too big)
CLIENT_QUEUE = 512  # messages waiting for one slow page; it loses its own oldest, nobody else's
LINK_LOST_S = 3.0  # the daemon publishes status every second
KEEP_TIPS = 600  # the tip path a newly opened page starts with (10 s at 60 Hz)
KEEP_EVENTS = 30
COMMAND_TIMEOUT_S = {"calibrate-tip": 120.0, "calibrate-time": 120.0, "stop": 120.0}
AUTH_FAIL_DELAY_S = 1.0
MAX_COMMANDS_IN_FLIGHT = 4
CALIBRATION_DETAIL_KEY = "calibration/detail"  # queryable: the last calibration's plot data (docs/zenoh.md)
CALIBRATION_DETAIL_TIMEOUT_S = 5.0


@dataclass
class UiOptions:
    node: str
    listen: str = "127.0.0.1:8080"
    connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    zenoh_mode: str = "peer"
    zenoh_config_file: str = ""
    token: str = ""  # empty: no LAN operators
    loopback_operator: bool = True


def is_loopback(remote: str | None) -> bool:
    if not remote:
        return False
    try:
        return ipaddress.ip_address(remote.split("%", 1)[0]).is_loopback
    except ValueError:
        return False


def session_config(opts: UiOptions) -> zenoh.Config:
    """A client of the daemon: it connects, listens nowhere, scouts for nobody (like `seedloc watch`)."""
    if opts.zenoh_config_file:
        return zenoh.Config.from_file(opts.zenoh_config_file)
    return zenoh.Config.from_json5(
        json.dumps(
            {
                "mode": opts.zenoh_mode,
                "connect": {"endpoints": list(opts.connect)},
                "listen": {"endpoints": []},
                "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            }
        )
    )


def _dumps(obj: Any) -> str:
    return json.dumps(obj, allow_nan=False, separators=(",", ":"))


def _not_json(constant: str) -> Any:
    """json.loads takes NaN and Infinity, which JSON (and the page's JSON.parse) does not."""
    raise ValueError(f"{constant} is not JSON")


# One decoder for all: json.loads with a keyword argument builds a new one at every call.
_STRICT_JSON = json.JSONDecoder(parse_constant=_not_json)


@functools.lru_cache(maxsize=256)  # a few keys (seed, probe/tip, a tool's, a device's) at the pose rate
def _msg_head(key: str) -> str:
    return f'{{"type":"msg","key":{_dumps(key)},"data":'


@dataclass(eq=False)  # identity: each connection is its own page
class Page:
    """One connected page: its role and its own bounded outgoing queue."""

    ws: web.WebSocketResponse
    remote: str
    operator: bool
    queue: deque[str] = field(default_factory=lambda: deque(maxlen=CLIENT_QUEUE))
    wake: asyncio.Event = field(default_factory=asyncio.Event)
    commands: set[asyncio.Task[None]] = field(default_factory=set)
    dropped: int = 0
    sent: int = 0  # messages and frames handed to the WebSocket by the writer
    # tool/<name> → its newest message not yet sent: a tool at the pose rate (or a flood of them) replaces
    # its own waiting message instead of filling the queue ahead of a seed or a reply.
    tools: dict[str, str] = field(default_factory=dict)
    tools_replaced: int = 0
    # The camera video (service/ui/video.py): only the newest frame waits, apart from the text queue.
    video: bool = False
    frame: bytes | None = None
    frames_dropped: int = 0

    def push(self, text: str) -> None:
        if len(self.queue) == self.queue.maxlen:
            self.dropped += 1
        self.queue.append(text)
        self.wake.set()

    def push_latest(self, key: str, text: str) -> None:
        if key in self.tools:
            self.tools_replaced += 1
        self.tools[key] = text
        self.wake.set()

    def wake_writer(self) -> None:
        self.wake.set()


class Inbox:
    """Hands zenoh samples from its callback threads to the asyncio loop, with one wake-up per batch.

    A callback thread appends its sample to its subscription's bounded queue and calls `notify`, which
    schedules a round (`take`, on the loop) only if none is scheduled already; so a burst of samples costs
    one wake-up, and nothing at all runs while nothing arrives. A round clears the flag before `take`, so a
    sample queued while it runs schedules the next one.
    """

    def __init__(self, loop: asyncio.AbstractEventLoop, take: Callable[[], object]) -> None:
        self._loop, self._take = loop, take
        self._lock = threading.Lock()
        self._scheduled = False
        self.closed = False
        self.wakeups = 0  # rounds run on the loop

    def queue(self, maxlen: int) -> tuple[deque[Any], Callable[[Any], None]]:
        """A bounded queue and the zenoh callback that fills it (the oldest goes when it is full)."""
        q: deque[Any] = deque(maxlen=maxlen)

        def on_sample(sample: Any) -> None:
            q.append(sample)
            self.notify()

        return q, on_sample

    def notify(self) -> None:
        """Any thread: make sure one round runs on the loop soon."""
        with self._lock:
            if self._scheduled or self.closed:
                return
            self._scheduled = True
        with contextlib.suppress(RuntimeError):  # the loop has closed: the ui is stopping
            self._loop.call_soon_threadsafe(self._round)

    def _round(self) -> None:
        with self._lock:
            self._scheduled = False
        self.wakeups += 1
        if not self.closed:
            self._take()


class UiServer:
    def __init__(self, opts: UiOptions) -> None:
        self.opts = opts
        self.prefix = f"seedloc/{opts.node}"
        self.session: zenoh.Session | None = None
        self.subs: dict[str, Any] = {}
        self.pending: dict[str, deque[Any]] = {}  # per subscription: samples not taken yet
        self.inbox: Inbox | None = None
        self.video: VideoRelay | None = None
        self.pages: set[Page] = set()
        # seed, guidance, status, calibration, health/<device>, tool/<name>
        self.latest: dict[str, dict[str, Any]] = {}
        self.latest_mono: dict[str, float] = {}  # when each arrived: a page that opens later is told its age
        self.tips: deque[dict[str, Any]] = deque(maxlen=KEEP_TIPS)
        self.events: deque[dict[str, Any]] = deque(maxlen=KEEP_EVENTS)
        self.last_status_mono = 0.0
        self.link_up = False
        self.bad_messages = 0
        self._executor = ThreadPoolExecutor(max_workers=2, thread_name_prefix="seedloc-ui-cmd")
        self._tasks: list[asyncio.Task[None]] = []
        self._link_timer: asyncio.TimerHandle | None = None
        self.failed: BaseException | None = None  # a round that raised: nothing is delivered after it
        self.runner: web.AppRunner | None = None
        self.address = ""
        # One calibration-detail query at a time: pages that reload it can never take both command threads.
        self._detail_lock = asyncio.Lock()

    # ----- lifecycle ---------------------------------------------------------------------------------
    async def start(self) -> str:
        """Open zenoh, subscribe, bind the HTTP server; returns the page's URL."""
        self.session = zenoh.open(session_config(self.opts))
        self.inbox = Inbox(asyncio.get_running_loop(), self.deliver)
        for k in KEYS:
            self.pending[k], on_sample = self.inbox.queue(RING)
            self.subs[k] = self.session.declare_subscriber(f"{self.prefix}/{k}", on_sample)
        self.video = VideoRelay(self.session, self.prefix, self.inbox.notify)
        app = web.Application(middlewares=[_headers])
        app.router.add_get("/", self._index)
        app.router.add_get("/ws", self._ws)
        app.router.add_get("/calibration", self._calibration_page)  # the calibration result (docs/ui.md)
        app.router.add_get("/calibration.json", self._calibration_detail)
        app.router.add_static("/static/", STATIC, follow_symlinks=False)
        self.runner = web.AppRunner(app, access_log=None, handle_signals=False, shutdown_timeout=2.0)
        await self.runner.setup()
        host, _, port = self.opts.listen.rpartition(":")
        host = host.strip("[]")
        site = web.TCPSite(self.runner, host, int(port))
        try:
            await site.start()
        except OSError as exc:
            await self.stop()
            raise OSError(f"cannot listen on {self.opts.listen}: {exc.strerror or exc}") from None
        bound = site._server.sockets[0].getsockname()  # type: ignore[union-attr]
        shown = f"[{bound[0]}]" if ":" in bound[0] else bound[0]
        self.address = f"http://{shown}:{bound[1]}/"
        self._tasks = [asyncio.create_task(self._ask_latest(), name="seedloc-ui-late-join")]
        return self.address

    async def stop(self) -> None:
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await t
        self._tasks = []
        if self.inbox is not None:
            self.inbox.closed = True
        if self._link_timer is not None:
            self._link_timer.cancel()
            self._link_timer = None
        for p in list(self.pages):
            await p.ws.close(code=1001, message=b"seedloc ui is stopping")
        if self.runner is not None:
            await self.runner.cleanup()
            self.runner = None
        # The session first: closing it ends a command still waiting for the daemon (a solve may take a
        # minute), so the executor's threads are free to join at once.
        if self.session is not None and not self.session.is_closed():
            if self.video is not None:
                self.video.close()
            for s in self.subs.values():
                s.undeclare()
            self.session.close()
        self._executor.shutdown(wait=True, cancel_futures=True)

    # ----- zenoh → pages -----------------------------------------------------------------------------
    def delivering(self) -> bool:
        """zenoh's samples reach the pages: the subscriptions are declared and no round has failed."""
        return (
            self.inbox is not None
            and not self.inbox.closed
            and self.failed is None
            and self.session is not None
            and not self.session.is_closed()
        )

    def deliver(self) -> int:
        """One round on the loop: everything pending, then the link's state. Returns the samples taken."""
        try:
            n = self.take_pending()
            self._check_link()
        except Exception as exc:
            # A page that silently stops moving is worse than a restart: nothing more is delivered, serve()
            # stops pinging the watchdog, and systemd restarts the ui.
            log.exception("delivering zenoh's messages failed; the ui stops delivering them")
            self.failed = exc
            if self.inbox is not None:
                self.inbox.closed = True
            return 0
        return n

    def take_pending(self) -> int:
        n = 0
        for k, q in self.pending.items():
            # What is pending now, and no more: a flood cannot hold the loop, the rest is the next round's.
            count = len(q)
            if not count:
                continue
            if k == TOOLS:  # only each tool's newest of this round is parsed and sent on
                newest: dict[str, Any] = {}
                for _ in range(count):
                    s = q.popleft()
                    newest[str(s.key_expr).removeprefix(self.prefix + "/")] = s
                for key, s in newest.items():
                    self._take_sample(k, key, s)
            else:
                for _ in range(count):
                    s = q.popleft()
                    self._take_sample(k, str(s.key_expr).removeprefix(self.prefix + "/"), s)
            n += count
        if self.video is not None:
            n += self.video.pump()
        return n

    def _check_link(self) -> None:
        now = time.monotonic()
        up = now - self.last_status_mono < LINK_LOST_S
        if up != self.link_up:
            self.link_up = up
            self._broadcast({"type": "link", "up": up, "why": self._link_why()})
            if up:  # (re)joined: ask for the estimate the daemon already has
                self._tasks = [t for t in self._tasks if not t.done()]
                self._tasks.append(asyncio.create_task(self._ask_latest(), name="seedloc-ui-late-join"))
        # While the link is up, one timer at the time it would be lost; a status in between moves it on when
        # it fires. No status, no round: only the timer can tell the link is gone.
        if up and self._link_timer is None and self.failed is None:
            delay = self.last_status_mono + LINK_LOST_S - now
            self._link_timer = asyncio.get_running_loop().call_later(delay, self._link_deadline)

    def _link_deadline(self) -> None:
        self._link_timer = None
        if self.inbox is not None and not self.inbox.closed:
            self._check_link()

    def _take_sample(self, sub: str, key: str, s: Any) -> None:
        try:
            text = s.payload.to_bytes().decode()
            data = _STRICT_JSON.decode(text)
        except ValueError:
            self.bad_messages += 1
            log.warning("%s: a message that is not JSON; ignored (%d so far)", key, self.bad_messages)
            return
        if not isinstance(data, dict):
            self.bad_messages += 1
            return
        self._take(sub, key, data, text)

    def _take(self, sub: str, key: str, data: dict[str, Any], text: str | None = None) -> None:
        """`text`: the message as published, strict JSON; the pages get it as it is, not encoded again."""
        if sub == "probe/tip":
            self.tips.append(data)
        elif sub == "event":
            self.events.append(data)
        else:
            self.latest[key] = data
            self.latest_mono[key] = time.monotonic()
            if sub == "status":
                self.last_status_mono = time.monotonic()
        if text is None:
            out = _dumps({"type": "msg", "key": key, "data": data})
        else:
            out = _msg_head(key) + text + "}"
        if sub == TOOLS:  # latest wins, per page and per tool (the path of tips needs every probe/tip)
            for p in self.pages:
                p.push_latest(key, out)
            return
        for p in self.pages:
            p.push(out)

    def _link_why(self) -> str:
        if self.link_up:
            return ""
        return f"no status from seedloc/{self.opts.node} for {LINK_LOST_S:.0f} s: is the daemon running?"

    def _broadcast(self, obj: dict[str, Any]) -> None:
        text = _dumps(obj)
        for p in self.pages:
            p.push(text)

    async def _ask_latest(self) -> None:
        """A late joiner asks the daemon's `status` and `seed` queryables (docs/zenoh.md)."""
        for key in ("status", "seed"):
            ok, data = await self._query(key, None, 5.0)
            if ok and isinstance(data, dict) and key not in self.latest:
                self._take(key, key, data)

    async def _query(self, key: str, payload: str | None, timeout_s: float) -> tuple[bool, Any]:
        assert self.session is not None
        session = self.session

        def get() -> tuple[bool, Any]:
            replies = list(session.get(f"{self.prefix}/{key}", payload=payload, timeout=timeout_s))
            if not replies:
                return False, f"no reply from the daemon on {self.prefix}/{key}: is it running?"
            r = replies[0]
            if r.ok is not None:
                return True, json.loads(r.ok.payload.to_bytes())
            text = r.err.payload.to_bytes() if r.err is not None else b"{}"
            try:
                err = json.loads(text).get("error")
            except (ValueError, AttributeError):
                err = None
            return False, str(err or text.decode(errors="replace"))

        try:
            return await asyncio.get_running_loop().run_in_executor(self._executor, get)
        except (zenoh.ZError, ValueError) as exc:
            return False, f"{self.prefix}/{key}: {exc}"

    # ----- HTTP --------------------------------------------------------------------------------------
    async def _index(self, request: web.Request) -> web.StreamResponse:
        return web.FileResponse(STATIC / "index.html")

    # ----- the calibration result page (docs/ui.md): viewing only, so every role may see it --------------
    async def _calibration_page(self, request: web.Request) -> web.StreamResponse:
        return web.FileResponse(STATIC / "calibration.html")

    async def _calibration_detail(self, request: web.Request) -> web.StreamResponse:
        """The daemon's `calibration/detail` queryable, relayed: asked when a page wants it, never pushed
        (it is tens of kB, and only this page draws it)."""
        async with self._detail_lock:
            ok, data = await self._query(CALIBRATION_DETAIL_KEY, None, CALIBRATION_DETAIL_TIMEOUT_S)
        if ok and isinstance(data, dict):
            return web.json_response(data, dumps=_dumps)
        # Nothing to draw: no calibration yet (the daemon's own words), or no daemon.
        error = str(data) if not ok else "the daemon's calibration detail is not a JSON object"
        return web.json_response({"error": error}, status=503, dumps=_dumps)

    # -------------------------------------------------------------------------------------------------
    def _same_origin(self, request: web.Request) -> bool:
        """A page from another site must not drive the cart through the operator's browser."""
        origin = request.headers.get("Origin")
        if origin is None:  # not a browser (tests, tools); the role rules still apply
            return True
        try:
            return urlsplit(origin).netloc == request.host
        except ValueError:
            return False

    async def _ws(self, request: web.Request) -> web.StreamResponse:
        if not self._same_origin(request):
            log.warning(
                "refused a WebSocket from origin %r (host %s)", request.headers.get("Origin"), request.host
            )
            return web.Response(status=403, text="cross-origin WebSocket refused\n")
        ws = web.WebSocketResponse(max_msg_size=MAX_FRAME_BYTES, heartbeat=20.0, compress=False)
        await ws.prepare(request)
        remote = request.remote or "?"
        page = Page(ws, remote, operator=self.opts.loopback_operator and is_loopback(request.remote))
        # The greeting and the current picture go out before the page joins the broadcast, so a long
        # snapshot cannot push the greeting out of the page's bounded queue.
        writer: asyncio.Task[None] | None = None
        try:
            await ws.send_str(_dumps(self._hello(page)))
            for snap in self._snapshot():
                await ws.send_str(_dumps(snap))
            self.pages.add(page)
            writer = asyncio.create_task(self._write(page), name="seedloc-ui-writer")
            async for msg in ws:
                if msg.type == WSMsgType.TEXT:
                    await self._on_message(page, msg.data)
                elif msg.type == WSMsgType.BINARY:
                    page.push(
                        _dumps({"type": "error", "error": "binary frames are not accepted; send JSON text"})
                    )
                elif msg.type == WSMsgType.ERROR:
                    log.warning("page %s: %s", remote, ws.exception())
        except ConnectionError:
            pass
        finally:
            self.pages.discard(page)
            if self.video is not None and page.video:
                self.video.want(page, False)
            for task in list(page.commands):
                task.cancel()
            if writer is not None:
                writer.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await writer
        return ws

    async def _write(self, page: Page) -> None:
        while not page.ws.closed:
            await page.wake.wait()
            page.wake.clear()
            while (page.queue or page.tools or page.frame is not None) and not page.ws.closed:
                try:
                    if page.queue:
                        await page.ws.send_str(page.queue.popleft())
                    elif page.tools:  # the queue first: a seed or a reply never waits behind a tool
                        await page.ws.send_str(page.tools.pop(next(iter(page.tools))))
                    else:  # a frame after the messages that came before it; a newer one replaces it
                        frame, page.frame = page.frame, None
                        assert frame is not None
                        await page.ws.send_bytes(frame)
                    page.sent += 1
                except (ConnectionError, RuntimeError):
                    return

    def _hello(self, page: Page) -> dict[str, Any]:
        return {
            "type": "hello",
            "node": self.opts.node,
            "role": self._role(page),
            "why": self._why(page),
            "token_accepted": bool(self.opts.token),
            "verbs": list(VERBS),
            "limit_bytes": MAX_MESSAGE_BYTES,
        }

    def _role(self, page: Page) -> str:
        return "operator" if page.operator else "viewer"

    def _why(self, page: Page) -> str:
        if page.operator:
            return "operator: commands allowed"
        if self.opts.token:
            return "view only: enter the operator token to send commands"
        return "view only: commands are allowed from the cart itself (loopback) only"

    def _snapshot(self) -> Iterator[dict[str, Any]]:
        yield {"type": "link", "up": self.link_up, "why": self._link_why()}
        now = time.monotonic()
        for key, data in self.latest.items():
            yield {"type": "msg", "key": key, "data": data, "age_s": round(now - self.latest_mono[key], 3)}
        for data in self.tips:
            yield {"type": "msg", "key": "probe/tip", "data": data}
        for data in self.events:
            yield {"type": "msg", "key": "event", "data": data}

    # ----- page → daemon -----------------------------------------------------------------------------
    async def _on_message(self, page: Page, text: str) -> None:
        size = len(text.encode())
        if size > MAX_MESSAGE_BYTES:
            return self._refuse(page, f"message is {size} bytes; the limit is {MAX_MESSAGE_BYTES}")
        try:
            msg = json.loads(text)
        except ValueError as exc:
            return self._refuse(page, f"message is not JSON: {exc}")
        except RecursionError:
            return self._refuse(page, "message is not JSON: nested too deeply")
        if not isinstance(msg, dict):
            return self._refuse(page, 'message must be a JSON object, e.g. {"type": "cmd", "verb": "stop"}')
        kind = msg.get("type")
        if kind == "auth":
            return await self._auth(page, msg.get("token"))
        if kind == "cmd":
            # A command waits for the daemon (a tip solve can take a minute); the page's other messages,
            # a Stop among them, are read meanwhile.
            if len(page.commands) >= MAX_COMMANDS_IN_FLIGHT:
                return self._refuse(
                    page,
                    f"{MAX_COMMANDS_IN_FLIGHT} commands are still waiting for the daemon",
                    msg.get("id"),
                    msg.get("verb"),
                )
            task = asyncio.create_task(self._command(page, msg), name="seedloc-ui-command")
            page.commands.add(task)
            task.add_done_callback(page.commands.discard)
            return None
        if kind == "video":
            on = msg.get("on")
            if not isinstance(on, bool):
                return self._refuse(page, 'video needs "on": true or false')
            if self.video is not None:
                self.video.want(page, on)
            return None
        return self._refuse(page, f"unknown message type {kind!r}; use auth, cmd or video")

    def _refuse(self, page: Page, error: str, msg_id: Any = None, verb: Any = None) -> None:
        if not isinstance(msg_id, int) or isinstance(msg_id, bool):
            page.push(_dumps({"type": "error", "error": error}))
        else:
            page.push(_dumps({"type": "reply", "id": msg_id, "verb": verb, "ok": False, "error": error}))

    async def _auth(self, page: Page, token: Any) -> None:
        if not self.opts.token:
            return self._refuse(page, "this ui has no operator token configured (ui.token_file)")
        given = token.encode() if isinstance(token, str) else b""
        if not hmac.compare_digest(given, self.opts.token.encode()):
            log.warning("operator token refused for page %s", page.remote)
            await asyncio.sleep(AUTH_FAIL_DELAY_S)  # slows guessing down
            page.push(_dumps({"type": "role", "role": self._role(page), "why": "wrong operator token"}))
            return None
        page.operator = True
        log.info("page %s is an operator (token)", page.remote)
        page.push(_dumps({"type": "role", "role": "operator", "why": self._why(page)}))
        return None

    async def _command(self, page: Page, msg: dict[str, Any]) -> None:
        msg_id = msg.get("id")
        if not isinstance(msg_id, int) or isinstance(msg_id, bool):
            return self._refuse(page, "cmd needs an integer id")
        verb = msg.get("verb")
        if not page.operator:
            return self._refuse(page, f"{self._why(page)}; {verb!r} not sent", msg_id, verb)
        if verb not in VERBS:
            return self._refuse(page, f"unknown command {verb!r}; commands: {', '.join(VERBS)}", msg_id, verb)
        args = msg.get("args", {})
        if not isinstance(args, dict):
            return self._refuse(page, 'args must be a JSON object, e.g. {"mode": "localize"}', msg_id, verb)
        payload = _dumps(args) if args else None
        if payload is not None and len(payload.encode()) > MAX_COMMAND_BYTES:
            return self._refuse(page, f"args are over {MAX_COMMAND_BYTES} bytes", msg_id, verb)
        log.info("page %s: cmd/%s %s", page.remote, verb, payload or "")
        ok, result = await self._query(f"cmd/{verb}", payload, COMMAND_TIMEOUT_S.get(verb, 15.0))
        reply: dict[str, Any] = {"type": "reply", "id": msg_id, "verb": verb, "ok": ok}
        reply["result" if ok else "error"] = result
        page.push(_dumps(reply))
        return None


@web.middleware
async def _headers(request: web.Request, handler: Any) -> web.StreamResponse:
    resp: web.StreamResponse = await handler(request)
    # Everything the page needs comes from this server; the policy makes the browser refuse anything else.
    resp.headers["Content-Security-Policy"] = (
        "default-src 'self'; connect-src 'self'; img-src 'self' data: blob:; style-src 'self'; "
        "script-src 'self'; object-src 'none'; base-uri 'none'; frame-ancestors 'none'"
    )
    resp.headers["X-Content-Type-Options"] = "nosniff"
    resp.headers["Referrer-Policy"] = "no-referrer"
    resp.headers["Cache-Control"] = "no-cache"
    return resp


# ----- command line ------------------------------------------------------------------------------------


def add_ui_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default=None, help="the daemon's seedloc.toml: node, zenoh endpoints and [ui]")
    p.add_argument(
        "--node", default=None, help="the daemon's node name (default: from --config, else the host name)"
    )
    p.add_argument(
        "--listen", default=None, help="HOST:PORT for the page (default [ui] listen, 127.0.0.1:8080)"
    )
    p.add_argument(
        "--connect",
        action="append",
        default=None,
        help="zenoh endpoint of the daemon or router (default: the config's, else tcp/127.0.0.1:7447)",
    )
    p.add_argument(
        "--router", action="store_true", help="the endpoint is a zenoh router: connect in client mode"
    )
    p.add_argument("--zenoh-config", default=None, help="a full zenoh JSON5 file for this client (TLS, ACL)")
    p.add_argument(
        "--token-file",
        default=None,
        help="file holding the operator token for pages from the LAN (default [ui] token_file)",
    )
    p.add_argument(
        "--no-loopback-operator",
        action="store_true",
        help="pages from loopback are view-only too, unless they send the token",
    )


def options_from_args(args: argparse.Namespace) -> UiOptions:
    import socket

    from seedloc.service.config import Config, ConfigError, listen_address, load_config
    from seedloc.service.errors import UserError

    try:
        cfg = load_config(args.config) if args.config else Config()
        listen = listen_address(args.listen, "--listen") if args.listen else cfg.ui.listen
    except ConfigError as exc:
        raise UserError(str(exc)) from None
    if args.connect:
        connect = tuple(args.connect)
    elif args.config:
        z = cfg.zenoh
        connect = z.connect if z.mode == "client" or not z.listen else z.listen
    else:
        connect = ("tcp/127.0.0.1:7447",)
    mode = (
        "client"
        if args.router or (args.config and not args.connect and cfg.zenoh.mode == "client")
        else "peer"
    )
    token_file = args.token_file if args.token_file is not None else cfg.ui.token_file
    token = ""
    if token_file:
        try:
            token = Path(token_file).read_text(encoding="utf-8").strip()
        except (OSError, UnicodeDecodeError) as exc:
            raise UserError(f"token file {token_file}: cannot read: {exc}") from None
        if len(token) < 16:
            raise UserError(f"token file {token_file}: the token must be at least 16 characters")
    zcfg = args.zenoh_config or ""
    if zcfg and not Path(zcfg).is_file():
        raise UserError(f"--zenoh-config {zcfg}: no such file")
    return UiOptions(
        node=args.node or (cfg.node if args.config else socket.gethostname()),
        listen=listen,
        connect=connect,
        zenoh_mode=mode,
        zenoh_config_file=zcfg,
        token=token,
        loopback_operator=cfg.ui.loopback_operator and not args.no_loopback_operator,
    )


async def serve(opts: UiOptions, ready: Any = None) -> None:
    """Run until SIGTERM or SIGINT. `ready(address)` is called once the page can be opened."""
    from seedloc.service.sdnotify import Notifier

    server = UiServer(opts)
    notifier = Notifier()
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    try:
        address = await server.start()
        if ready is not None:
            ready(address)
        notifier.ready(f"serving {address} for seedloc/{opts.node}")
        period = notifier.watchdog_interval_s()
        while not stop.is_set():
            # The watchdog is pinged from the loop that serves the pages, and only while zenoh's messages
            # are delivered.
            if period is not None and server.delivering():
                notifier.watchdog()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), timeout=(period or 2.0) / 2)
        notifier.stopping()
    finally:
        await server.stop()


def run_loop(main: Coroutine[Any, Any, None]) -> None:
    """Run `main` on uvloop, or on asyncio's own loop where uvloop is not installed.

    Only the ui's own process does this: tests that build a UiServer keep whatever loop they run."""
    try:
        import uvloop
    except ImportError:
        log.info("uvloop is not installed: asyncio's own event loop")
        asyncio.run(main)
        return
    uvloop.run(main)


def run_ui(args: argparse.Namespace) -> int:
    import sys

    from seedloc.service.config import EX_CONFIG
    from seedloc.service.errors import UserError

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        opts = options_from_args(args)
    except UserError as exc:  # a bad config or token file: 78, which the unit does not restart on
        print(f"seedloc ui: error: {exc}", file=sys.stderr)
        return EX_CONFIG

    def ready(address: str) -> None:
        # One JSON line on stdout, like `seedloc run`, so a parent process knows where the page is.
        print(json.dumps({"ui": address, "node": opts.node, "connect": list(opts.connect)}), flush=True)

    try:
        run_loop(serve(opts, ready))
    except zenoh.ZError as exc:
        raise UserError(f"zenoh: {str(exc).split(' at /', 1)[0]}") from None
    return 0


def main(argv: list[str] | None = None) -> int:
    """`seedloc ui` on its own parser, with the page's help (service/cli.py hands over to it)."""
    import sys

    from seedloc.service.errors import UserError

    p = argparse.ArgumentParser(prog="seedloc ui", description=UI_HELP)
    add_ui_arguments(p)
    args = p.parse_args(argv)
    try:
        return run_ui(args)
    except UserError as exc:
        print(f"seedloc ui: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # the listen address is taken or not ours
        print(f"seedloc ui: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
