"""`seedloc ui` server: its WebSocket protocol, roles and refusals, against a real zenoh peer as the daemon.

The daemon here is a zenoh session on loopback that publishes like the daemon and answers cmd/* the way
the daemon does (an ok reply or an error reply); every query it receives is kept, so "the daemon was not
touched" is checked where it matters. The page is aiohttp's own WebSocket client.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import socket
import struct
import threading
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import aiohttp
import pytest
import zenoh

from seedloc.service.config import ConfigError, parse_config
from seedloc.service.ui import server as ui
from seedloc.service.ui.server import UiOptions, UiServer
from testkit.config import write_daemon_config
from testkit.messages import seed_message, status_message
from testkit.processes import peer
from tests.hil.support import free_port

NODE = "uitest"
TOKEN = "correct-horse-battery-staple-42"


class FakeDaemon:
    """The daemon's side of the zenoh contract, enough for the ui: publish, answer cmd/*, keep queries."""

    def __init__(self, port: int) -> None:
        self.session = peer(listen=[f"tcp/127.0.0.1:{port}"])
        self.queryable = self.session.declare_queryable(f"seedloc/{NODE}/cmd/*")
        self.queries: list[tuple[str, str]] = []
        self.state = "localizing"

    def publish(self, key: str, payload: dict[str, Any]) -> None:
        self.session.put(
            f"seedloc/{NODE}/{key}", json.dumps(payload), encoding=zenoh.Encoding.APPLICATION_JSON
        )

    async def serve(self) -> None:
        while True:
            q = self.queryable.try_recv()
            if q is None:
                await asyncio.sleep(0.005)
                continue
            verb = str(q.key_expr).rsplit("/", 1)[-1]
            body = q.payload.to_string() if q.payload is not None else ""
            self.queries.append((verb, body))
            with q:
                if verb == "start" and json.loads(body or "{}").get("mode") == "localize":
                    self.state = "localizing"
                    q.reply(str(q.key_expr), json.dumps({"ok": True, "state": self.state}))
                elif verb == "stop":
                    self.state = "idle"
                    q.reply(str(q.key_expr), json.dumps({"ok": True, "state": self.state}))
                else:
                    q.reply_err(
                        json.dumps({"error": f"{verb} needs state tip-calibration (now {self.state})"})
                    )

    def close(self) -> None:
        self.session.close()


@asynccontextmanager
async def system(**opts: Any) -> AsyncIterator[tuple[UiServer, FakeDaemon, str]]:
    port = free_port()
    daemon = FakeDaemon(port)
    serving = asyncio.create_task(daemon.serve())
    server = UiServer(UiOptions(node=NODE, listen="127.0.0.1:0", connect=(f"tcp/127.0.0.1:{port}",), **opts))
    try:
        url = await server.start()
        yield server, daemon, url
    finally:
        await server.stop()
        serving.cancel()
        with pytest.raises(asyncio.CancelledError):
            await serving
        daemon.close()


@asynccontextmanager
async def hello_page() -> AsyncIterator[tuple[FakeDaemon, aiohttp.ClientWebSocketResponse]]:
    """One loopback page on a ui over FakeDaemon, past the server's hello."""
    async with (
        system() as (_, daemon, url),
        aiohttp.ClientSession() as http,
        http.ws_connect(url + "ws") as ws,
    ):
        await until(ws, lambda m: m["type"] == "hello")
        yield daemon, ws


async def until(
    ws: aiohttp.ClientWebSocketResponse, pred: Callable[[dict[str, Any]], bool]
) -> dict[str, Any]:
    """The next message from the server that satisfies pred (others are skipped), within 10 s."""
    async with asyncio.timeout(10):
        while True:
            m = await ws.receive_json()
            if pred(m):
                return m


async def command(
    ws: aiohttp.ClientWebSocketResponse, cmd_id: int, verb: str, args: dict[str, Any] | None = None
) -> dict[str, Any]:
    """Send the command `verb` (with args) as cmd_id; the server's next reply."""
    await ws.send_json(
        {"type": "cmd", "id": cmd_id, "verb": verb, **({} if args is None else {"args": args})}
    )
    return await until(ws, lambda m: m["type"] == "reply")


def reply(cmd_id: int, verb: str, **outcome: Any) -> dict[str, Any]:
    """The reply the page should get to command cmd_id: ok with its result, or not with its error."""
    return {"type": "reply", "id": cmd_id, "verb": verb, **outcome}


def run(test: Callable[[], Awaitable[None]]) -> None:
    asyncio.run(test())


SEED = seed_message(
    NODE,
    7,
    [1.0, 2.0, 3.0],
    [[0.04, 0, 0], [0, 0.01, 0], [0, 0, 0.01]],
    0.56,
    t_unix_s=1.0,
    n_used=40,
    n_rejected=1,
    coverage=5,
)


def test_loopback_page_is_operator_gets_the_stream_and_commands_reach_the_daemon() -> None:
    async def body() -> None:
        async with system() as (_, daemon, url), aiohttp.ClientSession() as http:
            async with http.ws_connect(url + "ws") as ws:
                hello = await ws.receive_json()
                assert hello["type"] == "hello" and hello["role"] == "operator" and hello["node"] == NODE
                assert hello["verbs"] == list(ui.VERBS)
                await asyncio.sleep(0.3)  # the ui's subscriptions reach the daemon's session
                daemon.publish("seed", SEED)
                m = await until(ws, lambda m: m.get("key") == "seed")
                assert m["data"]["seq"] == 7 and m["data"]["r95_mm"] == 0.56
                await asyncio.sleep(0.2)
                async with http.ws_connect(url + "ws") as late:  # a page opened later gets it, with its age
                    m = await until(late, lambda m: m.get("key") == "seed")
                    assert m["data"] == SEED and 0.2 <= m["age_s"] < 5
                r = await command(ws, 1, "stop")
                assert r == reply(1, "stop", ok=True, result={"ok": True, "state": "idle"})
                r = await command(ws, 2, "start", {"mode": "localize"})
                assert r["ok"] and r["result"]["state"] == "localizing"
                # A refusal comes back with the daemon's own text.
                r = await command(ws, 3, "calibrate-tip")
                error = "calibrate-tip needs state tip-calibration (now localizing)"
                assert r == reply(3, "calibrate-tip", ok=False, error=error)
            assert daemon.queries == [("stop", ""), ("start", '{"mode":"localize"}'), ("calibrate-tip", "")]

    run(body)


@pytest.mark.parametrize(
    ("message", "expected"),
    [
        ("{not json", "message is not JSON"),
        ("[1, 2]", "message must be a JSON object"),
        ('{"type": "shout"}', "unknown message type 'shout'"),
        ('{"type": "cmd", "verb": "stop"}', "cmd needs an integer id"),
        (
            '{"type": "cmd", "id": 5, "verb": "selfdestruct"}',
            "unknown command 'selfdestruct'; commands: start",
        ),
        ('{"type": "cmd", "id": 6, "verb": "start", "args": ["localize"]}', "args must be a JSON object"),
        (
            '{"type": "cmd", "id": 7, "verb": "start", "args": {"mode": "' + "x" * 5000 + '"}}',
            "args are over 4096",
        ),
        ("[" * 8000, "message is not JSON: nested too deeply"),
        ('{"type": "video", "on": "yes"}', 'video needs "on": true or false'),
    ],
)
def test_bad_messages_are_refused_clearly_and_the_connection_stays(message: str, expected: str) -> None:
    async def body() -> None:
        async with hello_page() as (daemon, ws):
            await ws.send_str(message)
            r = await until(ws, lambda m: m["type"] in ("error", "reply"))
            assert expected in r["error"], r
            r = await command(ws, 9, "stop")  # still connected and working
            assert r["id"] == 9 and r["ok"]
        assert [v for v, _ in daemon.queries] == ["stop"]  # the bad message never reached the daemon

    run(body)


def test_message_over_the_limit_is_refused_with_its_size() -> None:
    async def body() -> None:
        async with hello_page() as (daemon, ws):
            await ws.send_str(json.dumps({"type": "cmd", "id": 1, "verb": "stop", "pad": "x" * 9000}))
            r = await until(ws, lambda m: m["type"] == "error")
            assert r["error"].startswith("message is 90") and "the limit is 8192" in r["error"]
            await ws.send_bytes(b"\x00\x01")
            r = await until(ws, lambda m: m["type"] == "error")
            assert "binary frames are not accepted" in r["error"]
        assert daemon.queries == []

    run(body)


def test_oversize_frame_closes_the_connection_with_1009_and_the_server_goes_on() -> None:
    async def body() -> None:
        async with system() as (_, daemon, url), aiohttp.ClientSession() as http:
            async with http.ws_connect(url + "ws") as ws:
                await until(ws, lambda m: m["type"] == "hello")
                await ws.send_str("x" * (ui.MAX_FRAME_BYTES + 1))
                async with asyncio.timeout(10):
                    msg = await ws.receive()
                    while msg.type == aiohttp.WSMsgType.TEXT:
                        msg = await ws.receive()
                assert msg.type in (aiohttp.WSMsgType.CLOSE, aiohttp.WSMsgType.CLOSED)
                assert ws.close_code == aiohttp.WSCloseCode.MESSAGE_TOO_BIG
            async with http.ws_connect(url + "ws") as ws:  # the next page is served as before
                assert (await until(ws, lambda m: m["type"] == "hello"))["role"] == "operator"
            assert daemon.queries == []

    run(body)


def test_view_only_page_cannot_command_until_it_sends_the_token(caplog: pytest.LogCaptureFixture) -> None:
    async def body() -> None:
        async with (
            system(token=TOKEN, loopback_operator=False) as (_, daemon, url),
            aiohttp.ClientSession() as http,
        ):
            async with http.ws_connect(url + "ws") as ws:
                hello = await until(ws, lambda m: m["type"] == "hello")
                assert hello["role"] == "viewer" and hello["token_accepted"]
                assert "view only" in hello["why"]
                r = await command(ws, 1, "stop")
                assert not r["ok"] and "view only" in r["error"]
                await ws.send_json({"type": "auth", "token": TOKEN[:-1] + "x"})
                r = await until(ws, lambda m: m["type"] == "role")
                assert r["role"] == "viewer" and r["why"] == "wrong operator token"
                await ws.send_json({"type": "auth", "token": 12345})
                assert (await until(ws, lambda m: m["type"] == "role"))["role"] == "viewer"
                assert daemon.queries == []
                await ws.send_json({"type": "auth", "token": TOKEN})
                assert (await until(ws, lambda m: m["type"] == "role"))["role"] == "operator"
                assert (await command(ws, 2, "stop"))["ok"]
            async with http.ws_connect(url + "ws") as ws:  # the role belongs to that connection only
                assert (await until(ws, lambda m: m["type"] == "hello"))["role"] == "viewer"
            assert daemon.queries == [("stop", "")]

    with caplog.at_level(logging.DEBUG):
        run(body)
    assert "operator token refused" in caplog.text
    assert TOKEN not in caplog.text and TOKEN[:-1] not in caplog.text


def test_without_a_token_a_lan_page_is_told_commands_are_loopback_only() -> None:
    async def body() -> None:
        async with (
            system(loopback_operator=False) as (_, _d, url),
            aiohttp.ClientSession() as http,
            http.ws_connect(url + "ws") as ws,
        ):
            hello = await until(ws, lambda m: m["type"] == "hello")
            assert hello["role"] == "viewer" and not hello["token_accepted"]
            await ws.send_json({"type": "auth", "token": "anything"})
            r = await until(ws, lambda m: m["type"] == "error")
            assert "no operator token configured" in r["error"]

    run(body)


def test_cross_origin_websocket_is_refused() -> None:
    # Another site open in the cart's browser must not reach the loopback operator role.
    async def body() -> None:
        async with system() as (_, _d, url), aiohttp.ClientSession() as http:
            with pytest.raises(aiohttp.WSServerHandshakeError) as err:
                await http.ws_connect(url + "ws", headers={"Origin": "http://evil.example"})
            assert err.value.status == 403
            async with http.ws_connect(url + "ws", headers={"Origin": url.rstrip("/")}) as ws:
                assert (await until(ws, lambda m: m["type"] == "hello"))["role"] == "operator"

    run(body)


def test_no_daemon_gives_a_clear_reply_and_link_down() -> None:
    async def body() -> None:
        server = UiServer(
            UiOptions(node="nobody", listen="127.0.0.1:0", connect=(f"tcp/127.0.0.1:{free_port()}",))
        )
        url = await server.start()
        try:
            async with aiohttp.ClientSession() as http, http.ws_connect(url + "ws") as ws:
                link = await until(ws, lambda m: m["type"] == "link")
                assert not link["up"] and "is the daemon running?" in link["why"]
                r = await command(ws, 1, "status")
                assert (
                    not r["ok"]
                    and r["error"] == "no reply from the daemon on seedloc/nobody/cmd/status: is it running?"
                )
        finally:
            await server.stop()

    run(body)


def test_a_message_that_is_not_strict_json_is_ignored_and_the_next_one_delivered() -> None:
    # Python's json takes NaN; the page's JSON.parse does not, so it never reaches a page.
    async def body() -> None:
        async with (
            system() as (server, daemon, url),
            aiohttp.ClientSession() as http,
            http.ws_connect(url + "ws") as ws,
        ):
            await until(ws, lambda m: m["type"] == "hello")
            await asyncio.sleep(0.3)  # the ui's subscriptions reach the daemon's session
            daemon.publish("seed", SEED | {"seq": 6, "r95_mm": float("nan")})
            daemon.session.put(f"seedloc/{NODE}/seed", b"\xff not utf-8")
            daemon.publish("seed", SEED)
            m = await until(ws, lambda m: m.get("key") == "seed")
            assert m["data"] == SEED and server.bad_messages == 2 and server.delivering()

    run(body)


def test_link_is_lost_after_the_status_stops_and_comes_back_with_it(monkeypatch: pytest.MonkeyPatch) -> None:
    # Nothing arrives once the daemon is gone, so no message can tell the ui: its timer must.
    monkeypatch.setattr(ui, "LINK_LOST_S", 0.5)
    status = status_message(NODE, state="idle")

    async def body() -> None:
        async with (
            system() as (server, daemon, url),
            aiohttp.ClientSession() as http,
            http.ws_connect(url + "ws") as ws,
        ):
            assert not (await until(ws, lambda m: m["type"] == "link"))["up"]
            await asyncio.sleep(0.3)  # the ui's subscriptions reach the daemon's session
            for _ in range(3):  # a status every 0.2 s keeps the link up past LINK_LOST_S
                daemon.publish("status", status)
                await asyncio.sleep(0.2)
            assert (await until(ws, lambda m: m["type"] == "link"))["up"]
            assert server.link_up
            lost = await until(ws, lambda m: m["type"] == "link")  # the status stopped
            assert not lost["up"] and "no status from seedloc/uitest" in lost["why"]
            assert server.delivering()
            daemon.publish("status", status)
            assert (await until(ws, lambda m: m["type"] == "link"))["up"]

    run(body)


def test_a_round_that_fails_stops_the_delivery_so_the_watchdog_stops(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    async def body() -> None:
        async with system() as (server, daemon, _url):
            await asyncio.sleep(0.3)  # the ui's subscriptions reach the daemon's session
            assert server.delivering()

            def broken(*_args: Any) -> None:
                raise RuntimeError("a bug in the ui")

            monkeypatch.setattr(server, "_take_sample", broken)
            daemon.publish("seed", SEED)
            async with asyncio.timeout(10):
                while server.delivering():
                    await asyncio.sleep(0.02)
            assert isinstance(server.failed, RuntimeError)

    with caplog.at_level(logging.ERROR):
        run(body)
    assert "delivering zenoh's messages failed" in caplog.text


def test_a_burst_of_samples_is_taken_in_one_round_and_nothing_runs_without_one() -> None:
    async def body() -> None:
        taken: list[list[int]] = []
        inbox: ui.Inbox

        def take() -> None:
            taken.append([q.popleft() for _ in range(len(q))])

        inbox = ui.Inbox(asyncio.get_running_loop(), take)
        q, on_sample = inbox.queue(maxlen=ui.RING)
        threads = [
            threading.Thread(target=lambda k=k: [on_sample(100 * k + i) for i in range(100)])
            for k in range(3)
        ]
        for t in threads:  # zenoh's callback threads, while the loop is busy
            t.start()
        for t in threads:
            t.join()
        assert taken == [] and inbox.wakeups == 0
        await asyncio.sleep(0.05)
        assert len(taken) == 1 and inbox.wakeups == 1  # one wake-up for the burst
        assert len(taken[0]) == ui.RING and taken[0][-1] in (99, 199, 299)  # bounded: the oldest went
        await asyncio.sleep(0.2)
        assert inbox.wakeups == 1  # and none while nothing arrives
        on_sample(7)
        await asyncio.sleep(0.05)
        assert taken[1:] == [[7]] and inbox.wakeups == 2
        inbox.closed = True  # stopping: no more rounds
        on_sample(8)
        await asyncio.sleep(0.05)
        assert inbox.wakeups == 2 and list(q) == [8]

    run(body)


def test_page_and_assets_are_served_with_a_same_origin_policy() -> None:
    async def body() -> None:
        async with system() as (_, _d, url), aiohttp.ClientSession() as http:
            async with http.get(url) as r:
                assert r.status == 200
                csp = r.headers["Content-Security-Policy"]
                assert "default-src 'self'" in csp and "connect-src 'self'" in csp
                html = await r.text()
            assert 'src="/static/app.js"' in html
            async with http.get(url + "static/vendor/three/three.module.min.js") as r:
                assert r.status == 200 and "javascript" in r.headers["Content-Type"]
            async with http.get(url + "static/../server.py") as r:
                assert r.status in (403, 404)

    run(body)


def test_ui_verbs_are_the_daemons() -> None:
    from seedloc.service.pipeline import VERBS

    assert tuple(ui.VERBS) == tuple(VERBS)


def test_ui_config_section(tmp_path: Path) -> None:
    cfg = parse_config({"ui": {"listen": "0.0.0.0:9000", "token_file": "/etc/seedloc/ui.token"}})
    assert cfg.ui.listen == "0.0.0.0:9000" and cfg.ui.loopback_operator
    assert parse_config({}).ui.listen == "127.0.0.1:8080"
    for bad in ("8080", "host:²", "host:0", "host:" + "9" * 5000, ":8080"):
        with pytest.raises(ConfigError, match=r"ui\.listen = .* is not HOST:PORT"):
            parse_config({"ui": {"listen": bad}})
    with pytest.raises(ConfigError, match=r"unknown key\(s\) ui\.token"):
        parse_config({"ui": {"token": "secret"}})  # the token lives in a file, never in the recorded config
    with pytest.raises(ConfigError, match=r"ui\.loopback_operator must be a bool"):
        parse_config({"ui": {"loopback_operator": "no"}})


def test_cli_options_read_the_token_file_and_refuse_a_short_token(tmp_path: Path) -> None:
    import argparse

    from seedloc.service.errors import UserError

    cfg = tmp_path / "seedloc.toml"
    tok = tmp_path / "ui.token"
    tok.write_text(TOKEN + "\n")
    write_daemon_config(cfg, node="cart", zenoh={"listen": ["tcp/127.0.0.1:7999"]}, ui={"token_file": tok})
    p = argparse.ArgumentParser()
    ui.add_ui_arguments(p)
    o = ui.options_from_args(p.parse_args(["--config", str(cfg), "--listen", "127.0.0.1:9001"]))
    assert (o.node, o.listen, o.connect, o.token, o.loopback_operator) == (
        "cart",
        "127.0.0.1:9001",
        ("tcp/127.0.0.1:7999",),
        TOKEN,
        True,
    )
    tok.write_text("short")
    with pytest.raises(UserError, match="at least 16 characters"):
        ui.options_from_args(p.parse_args(["--config", str(cfg)]))
    with pytest.raises(UserError, match="--listen = 'nowhere' is not HOST:PORT"):
        ui.options_from_args(p.parse_args(["--listen", "nowhere"]))


def test_the_ui_runs_on_uvloop_and_on_asyncios_loop_where_uvloop_is_missing(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    import sys

    loops: list[str] = []

    async def main() -> None:
        loops.append(type(asyncio.get_running_loop()).__module__)

    ui.run_loop(main())
    monkeypatch.setitem(sys.modules, "uvloop", None)  # `import uvloop` raises ImportError
    with caplog.at_level(logging.INFO):
        ui.run_loop(main())
    assert loops == ["uvloop", "asyncio.unix_events"]
    assert "uvloop is not installed" in caplog.text


def test_three_js_is_the_pinned_release_with_its_licence() -> None:
    import hashlib

    pinned = {  # three@0.185.0 from the npm registry, as listed in docs/ui.md
        "three.module.min.js": "86bcee248b64f44bcfc23c331ae74619061957d59cab040171dcb6fb5900beb6",
        "three.core.min.js": "0e9dd2793e01d0d9eb4f2ab00b4ffcdd4488275ebebee5c31fa8d347bc29f0bf",
        "LICENSE": "8b378ebe60e2fe500158cb0ac71cb5e8b7d92953c2abcc63a0eb90499653b5bc",
    }
    folder = ui.STATIC / "vendor" / "three"
    assert sorted(p.name for p in folder.iterdir()) == sorted(pinned)
    for name, digest in pinned.items():
        assert hashlib.sha256((folder / name).read_bytes()).hexdigest() == digest, name
    assert "MIT License" in (folder / "LICENSE").read_text()
    docs = (Path(__file__).resolve().parents[4] / "docs" / "ui.md").read_text()
    assert all(d in docs for d in pinned.values()) and "three@0.185.0" in docs
    # Everything the page can load, together, within the page budget.
    assert sum(p.stat().st_size for p in ui.STATIC.rglob("*") if p.is_file()) <= 1_000_000


def test_stopping_ends_a_command_still_waiting_for_the_daemon(monkeypatch: pytest.MonkeyPatch) -> None:
    # A tip solve can keep cmd/calibrate-tip open for a minute; SIGTERM must not wait for it. The wait here
    # is longer than the test's own timeout, so a stop that waited for the reply fails the test.
    monkeypatch.setitem(ui.COMMAND_TIMEOUT_S, "calibrate-tip", 600.0)

    async def body() -> None:
        port = free_port()
        daemon = FakeDaemon(port)  # declares cmd/* but nobody serves it here: the query stays open
        server = UiServer(UiOptions(node=NODE, listen="127.0.0.1:0", connect=(f"tcp/127.0.0.1:{port}",)))
        url = await server.start()
        try:
            async with aiohttp.ClientSession() as http, http.ws_connect(url + "ws") as ws:
                await until(ws, lambda m: m["type"] == "hello")
                await ws.send_json({"type": "cmd", "id": 1, "verb": "calibrate-tip"})
                await asyncio.sleep(0.5)
                await server.stop()
                assert not server.delivering() and server.session is not None and server.session.is_closed()
        finally:
            await server.stop()
            daemon.close()

    run(body)


def test_camera_frames_go_only_to_pages_that_ask_and_a_slow_page_gets_the_newest() -> None:
    async def body() -> None:
        async with system() as (server, daemon, url), aiohttp.ClientSession() as http:
            assert server.video is not None
            pub = daemon.session.declare_publisher(
                f"seedloc/{NODE}/camera/frame", encoding=zenoh.Encoding.IMAGE_JPEG
            )
            async with http.ws_connect(url + "ws") as watcher, http.ws_connect(url + "ws") as other:
                await until(watcher, lambda m: m["type"] == "hello")
                await until(other, lambda m: m["type"] == "hello")
                assert server.video.sub is None and not pub.matching_status.matching  # nobody asked
                await watcher.send_json({"type": "video", "on": True})
                async with asyncio.timeout(10):
                    while not pub.matching_status.matching:  # the ui subscribed
                        await asyncio.sleep(0.02)
                # The watcher reads nothing while 60 frames of 300 kB go out: it must not collect them all.
                n = 60
                for i in range(n):
                    meta = {"schema": "seedloc.camera-frame/1", "index": i}
                    pub.put(b"\xff\xd8" + bytes(300_000), attachment=json.dumps(meta))
                    await asyncio.sleep(0.01)
                await asyncio.sleep(0.3)
                got: list[int] = []
                with contextlib.suppress(TimeoutError):
                    while True:
                        m = await asyncio.wait_for(watcher.receive(), 0.5)
                        if m.type == aiohttp.WSMsgType.BINARY:
                            (length,) = struct.unpack(">I", m.data[:4])
                            got.append(json.loads(m.data[4 : 4 + length])["index"])
                            assert m.data[4 + length : 4 + length + 2] == b"\xff\xd8"
                assert got and got[-1] == n - 1 and len(got) < n, got  # the newest, not every one
                assert got == sorted(got)
                with contextlib.suppress(TimeoutError):  # the other page asked for nothing, got nothing
                    while True:
                        m = await asyncio.wait_for(other.receive(), 0.3)
                        assert m.type == aiohttp.WSMsgType.TEXT
                await watcher.send_json({"type": "video", "on": False})
                async with asyncio.timeout(10):
                    while pub.matching_status.matching:  # the last watcher left: unsubscribed
                        await asyncio.sleep(0.02)
                assert server.video.sub is None
            pub.undeclare()

    run(body)


def _tool(name: str, i: int) -> dict[str, Any]:
    """A tool/<name> message as the daemon publishes it (service/navigation.py); `frame_counter` numbers it."""
    return {
        "schema": "seedloc.tool/1",
        "node": NODE,
        "tool": name,
        "t_unix_s": 1.0 + i / 60,
        "frame": "tracker",
        "tip_mm": [1.0, 2.0, 3.0 + 20.0],
        "axis": [0.0, 0.0, 1.0],
        "frame_counter": i,
        "distance_mm": 20.0 + i * 1e-3,
        "direction": [0.0, 0.0, -1.0],
        "distance_sd_mm": 0.3,
        "ahead_deg": 180.0,
        "seed_seq": 7,
    }


def test_tool_messages_reach_the_page_and_a_new_page_gets_each_tools_latest_with_its_age() -> None:
    async def body() -> None:
        async with system() as (_, daemon, url), aiohttp.ClientSession() as http:
            async with http.ws_connect(url + "ws") as ws:
                await until(ws, lambda m: m["type"] == "hello")
                await asyncio.sleep(0.3)  # the ui's subscriptions reach the daemon's session
                daemon.publish("tool/pointer", _tool("pointer", 1))
                daemon.publish("tool/pen", _tool("pen", 2))
                got = {}
                while len(got) < 2:
                    m = await until(ws, lambda m: str(m.get("key", "")).startswith("tool/"))
                    got[m["key"]] = m["data"]
                assert got == {"tool/pointer": _tool("pointer", 1), "tool/pen": _tool("pen", 2)}
            await asyncio.sleep(0.2)
            async with http.ws_connect(url + "ws") as late:
                snap = {}
                while len(snap) < 2:
                    m = await until(late, lambda m: str(m.get("key", "")).startswith("tool/"))
                    snap[m["key"]] = m
                assert snap["tool/pen"]["data"] == _tool("pen", 2) and 0.2 <= snap["tool/pen"]["age_s"] < 5

    run(body)


def _buffers(transport: Any, option: int, size: int) -> None:
    transport.get_extra_info("socket").setsockopt(socket.SOL_SOCKET, option, size)


def test_a_flood_of_tool_messages_does_not_delay_or_push_out_a_seed() -> None:
    """A slow page (it reads nothing for a while) and tools at any rate: each tool has one message waiting at
    most, so the seed that came in the middle of the flood is neither pushed out of the page's bounded queue
    nor kept behind the tools' backlog; when the page reads again it gets the seed and each tool's newest."""
    names, n = ("pointer", "pen", "probe2"), 600

    async def body() -> None:
        async with system() as (server, daemon, url), aiohttp.ClientSession() as http:
            async with http.ws_connect(url + "ws") as slow:
                await until(slow, lambda m: m["type"] == "hello")
                await asyncio.sleep(0.3)
                page = next(iter(server.pages))
                # A page that reads nothing, behind a link with small buffers (a tablet on a busy Wi-Fi):
                # the ui's writer for it blocks after a few hundred messages instead of a few megabytes.
                _buffers(page.ws._writer.transport, socket.SO_SNDBUF, 4096)  # type: ignore[union-attr]
                _buffers(slow._writer.transport, socket.SO_RCVBUF, 4096)
                slow._writer.transport.pause_reading()  # type: ignore[attr-defined]
                for i in range(2 * n):  # n/3 of each tool before the seed, n/3 after
                    if i == n:
                        daemon.publish("seed", SEED)
                    # Padded to 2 kB, so that the buffers on the way (some 100 kB) fill up soon.
                    daemon.publish(f"tool/{names[i % 3]}", _tool(names[i % 3], i) | {"pad": "x" * 2000})
                    if i % 3 == 2:
                        await asyncio.sleep(0.001)  # the ui's loop takes them meanwhile, as it would
                async with asyncio.timeout(10):  # until the ui has taken the seed and each tool's last
                    while not (
                        "seed" in server.latest
                        and all(
                            server.latest.get(f"tool/{t}", {}).get("frame_counter") == 2 * n - 3 + k
                            for k, t in enumerate(names)
                        )
                    ):
                        await asyncio.sleep(0.01)
                # Nothing of the tools waits in the page's queue, and one message at most per tool beside it.
                assert not any('"key":"tool/' in text for text in page.queue)
                assert len(page.tools) <= len(names)
                assert page.tools_replaced > 0  # the page was slow: some tool messages were replaced
                on_the_wire = page.sent + 1  # and one more that the writer waits to finish
                # It reads again, over a good link (tiny buffers make loopback TCP wait for delayed acks).
                _buffers(page.ws._writer.transport, socket.SO_SNDBUF, 1 << 20)  # type: ignore[union-attr]
                _buffers(slow._writer.transport, socket.SO_RCVBUF, 1 << 20)
                slow._writer.transport.resume_reading()  # type: ignore[attr-defined]
                received: list[dict[str, Any]] = []

                def newest_of_each(m: dict[str, Any]) -> bool:
                    return any(
                        m.get("key") == f"tool/{t}" and m["data"]["frame_counter"] == 2 * n - 3 + k
                        for k, t in enumerate(names)
                    )

                # Until the seed and each tool's newest are in (a loaded box may pause the link for longer
                # than any fixed silence), then whatever else comes: nothing more should.
                async with asyncio.timeout(10):
                    while not (
                        "seed" in [m.get("key") for m in received]
                        and sum(newest_of_each(m) for m in received) == len(names)
                    ):
                        received.append(await slow.receive_json())
                with contextlib.suppress(TimeoutError):
                    while True:
                        received.append(await asyncio.wait_for(slow.receive_json(), 0.5))
            keys = [m.get("key") for m in received]
            assert keys.count("seed") == 1, keys[:20]
            tools = [m for m in received if str(m.get("key", "")).startswith("tool/")]
            # Ahead of the seed: only what was already on the way when the page stopped reading; no backlog.
            ahead = [k for k in keys[: keys.index("seed")] if str(k).startswith("tool/")]
            assert len(ahead) <= on_the_wire, (len(ahead), on_the_wire)
            # The page got far fewer than were published, and each tool's newest came last.
            assert len(tools) < 2 * n
            for k, t in enumerate(names):
                last = [m["data"] for m in tools if m["key"] == f"tool/{t}"][-1]
                assert last["frame_counter"] == 2 * n - 3 + k and last["pad"] == "x" * 2000
            assert page.dropped == 0  # the queue never overflowed: no seed, status or reply was lost

    run(body)
