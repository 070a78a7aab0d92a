"""`seedloc ui`'s calibration result page: served with the same policy, and its data relayed from the
daemon's `calibration/detail` queryable (or a clear error when there is none), to viewers too."""

from __future__ import annotations

import asyncio
import json

import aiohttp
import zenoh

from tests.unit.service.ui.test_server import NODE, run, system

DETAIL = {
    "schema": "seedloc.calibration-detail/1",
    "node": NODE,
    "kind": "time-calibration",
    "time_offset_s": 0.04,
    "residuals": {
        "n": 2,
        "shown": 2,
        "t_s": [0.0, 0.1],
        "d_mm": [20.0, 21.0],
        "resid_mm": [0.1, -0.2],
        "rejected": [1],
    },
}


def test_the_calibration_page_is_served_with_a_same_origin_policy() -> None:
    async def body() -> None:
        async with system() as (_, _, url), aiohttp.ClientSession() as http:
            async with http.get(url + "calibration") as r:
                assert r.status == 200 and "calibration.js" in await r.text()
                assert r.headers["Content-Security-Policy"].startswith("default-src 'self'")
            for asset in ("calibration.js", "calibration.css"):
                async with http.get(url + "static/" + asset) as r:
                    assert r.status == 200, asset
            async with http.get(url) as r:  # the live page links to it
                assert 'href="/calibration"' in await r.text()

    run(body)


def test_the_detail_is_relayed_from_the_daemons_queryable_even_to_a_viewer() -> None:
    async def body() -> None:
        # A viewer: loopback is not an operator here, and needs no token to look.
        async with system(loopback_operator=False) as (_, daemon, url), aiohttp.ClientSession() as http:
            async with http.get(url + "calibration.json") as r:  # the daemon has none yet: no reply at all
                assert r.status == 503 and "no reply from the daemon" in (await r.json())["error"]
            q = daemon.session.declare_queryable(f"seedloc/{NODE}/calibration/detail")
            asked: list[str] = []

            async def answer(reply: dict | None) -> None:
                while (query := q.try_recv()) is None:
                    await asyncio.sleep(0.005)
                asked.append(str(query.key_expr))
                with query:
                    if reply is None:
                        query.reply_err(
                            json.dumps({"error": "no calibration solved since the daemon started"})
                        )
                    else:
                        query.reply(
                            str(query.key_expr), json.dumps(reply), encoding=zenoh.Encoding.APPLICATION_JSON
                        )

            await asyncio.sleep(0.3)  # the queryable reaches the ui's session
            for reply, status in ((None, 503), (DETAIL, 200)):
                answering = asyncio.create_task(answer(reply))
                async with http.get(url + "calibration.json") as r:
                    got = await r.json()
                    assert r.status == status and r.headers["Content-Type"].startswith("application/json")
                    assert r.headers["Content-Security-Policy"].startswith("default-src 'self'")
                await answering
                if reply is None:
                    assert got == {"error": "no calibration solved since the daemon started"}
                else:
                    assert got == DETAIL
            assert asked == [f"seedloc/{NODE}/calibration/detail"] * 2
            assert [v for v, _ in daemon.queries] == []  # no command was sent for it
            q.undeclare()

    run(body)


def test_pages_reloading_the_detail_ask_the_daemon_one_at_a_time() -> None:
    """Each query holds one of the ui's two command threads while it waits; one at a time keeps the other
    free for a Stop whatever the pages do."""

    async def body() -> None:
        async with system() as (_, daemon, url), aiohttp.ClientSession() as http:
            q = daemon.session.declare_queryable(f"seedloc/{NODE}/calibration/detail")
            await asyncio.sleep(0.3)
            overlapped = []

            async def answer_slowly(n: int) -> None:
                for _ in range(n):
                    while (query := q.try_recv()) is None:
                        await asyncio.sleep(0.005)
                    await asyncio.sleep(0.3)  # a daemon busy solving
                    overlapped.append(q.try_recv() is not None)
                    with query:
                        query.reply(str(query.key_expr), json.dumps(DETAIL))

            answering = asyncio.create_task(answer_slowly(3))

            async def get() -> int:
                async with http.get(url + "calibration.json") as r:
                    return r.status

            assert await asyncio.gather(get(), get(), get()) == [200, 200, 200]
            await answering
            assert overlapped == [False, False, False]
            q.undeclare()

    run(body)
