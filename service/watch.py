"""`seedloc watch`: a zenoh client that shows the live estimate in a terminal.

It subscribes to seedloc/<node>/{seed, guidance, status, health/*} and redraws a small view: state,
position and r95, a bar for r95 against the stop threshold, the coverage map of the hemisphere (20 cells:
4 rings from the top × 5 sectors), the suggested direction, and each device's health. Given the truth
(the demo knows it), it also shows the error. Without a terminal (piped), it prints one line a second.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import threading
import time
from collections.abc import Callable
from typing import Any, TextIO

import numpy as np
import zenoh

from seedloc.service.errors import UserError

CELL = {0: "·", 1: "░", 2: "▒", 3: "▓"}
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"  # zenoh's usual port; `seedloc demo` listens there too


def client_config(connect: list[str], mode: str = "peer") -> zenoh.Config:
    """A session that talks only to the given endpoints: the daemon itself (peer) or a router (client)."""
    return zenoh.Config.from_json5(
        json.dumps(
            {
                "mode": mode,
                "connect": {"endpoints": connect},
                "listen": {"endpoints": []},
                "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            }
        )
    )


class View:
    """Latest messages by kind, filled from zenoh subscriptions (channel handlers, read by the caller)."""

    def __init__(self, session: zenoh.Session, node: str) -> None:
        self.prefix = f"seedloc/{node}"
        self.subs = {
            k: session.declare_subscriber(f"{self.prefix}/{k}", zenoh.handlers.RingChannel(64))
            for k in ("seed", "guidance", "status", "health/*", "event", "calibration", "tool/*")
        }
        self.latest: dict[str, Any] = {}
        self.health: dict[str, Any] = {}
        self.tools: dict[str, Any] = {}
        self.events: list[str] = []
        self.n_seed = 0
        self.n_messages = 0  # of any kind: 0 means nothing has answered yet
        self.notice = ""  # shown while nothing answers (watch_loop sets it)

    def pump(self) -> None:
        for k, sub in self.subs.items():
            while True:
                s = sub.try_recv()
                if s is None:
                    break
                try:
                    msg = json.loads(s.payload.to_string())
                except ValueError:
                    continue
                self.n_messages += 1
                if k == "health/*":
                    self.health[str(s.key_expr).rsplit("/", 1)[-1]] = msg
                elif k == "tool/*":
                    self.tools[str(s.key_expr).rsplit("/", 1)[-1]] = msg
                elif k == "event":
                    self.events = ([*self.events, f"{msg.get('kind')}"])[-4:]
                else:
                    self.latest[k] = msg
                    if k == "seed":
                        self.n_seed += 1


def render(view: View, truth_mm: np.ndarray | None, title: str, stop_r95_mm: float = 1.0) -> str:
    """The view as text: state, seed, coverage, tip, tools, devices, events (the truth, if given, in mm)."""
    lines = [f"seedloc · {title}", ""]
    st = view.latest.get("status", {})
    lines.append(f"state   {st.get('state', '?'):18s} {st.get('message', '')}")
    seed = view.latest.get("seed")
    if seed is None:
        lines.append("seed    (no estimate yet)")
    else:
        lines += _seed_lines(seed, truth_mm, stop_r95_mm)
    g = view.latest.get("guidance")
    if g is not None:
        lines += _guidance_lines(g)
    cal = view.latest.get("calibration") or (st.get("calibration") if st else None)
    if cal:
        t = cal["tip_mm"]
        u = st.get("tip_in_use_mm") if st else None  # the live filter's refined tip, when it moved
        refined = (
            ""
            if u is None or max(abs(a - b) for a, b in zip(u, t, strict=True)) < 0.05
            else f", in use [{u[0]:.2f} {u[1]:.2f} {u[2]:.2f}] (refined)"
        )
        lines.append(
            f"tip     [{t[0]:.2f} {t[1]:.2f} {t[2]:.2f}] mm (marker frame){refined}, "
            f"τ {1e3 * cal['time_offset_s']:.1f} ms"
        )
    lines += [_tool_line(name, t) for name, t in sorted(view.tools.items())]
    lines += [_device_line(name, h) for name, h in sorted(view.health.items())]
    if view.events:
        lines.append(f"events  {' · '.join(view.events)}")
    if view.notice and not view.n_messages:
        lines.append(f"note    {view.notice}")
    return "\n".join(lines)


def _seed_lines(seed: dict[str, Any], truth_mm: np.ndarray | None, stop_r95_mm: float) -> list[str]:
    """The estimate: position, r95 against the stop threshold, the error against the truth, the fit."""
    p = seed["position_mm"]
    r95 = seed["r95_mm"] if seed["r95_mm"] is not None else float("inf")
    bar_n = int(max(0, min(30, 30 * (1 - np.log10(max(r95, 1e-3) / stop_r95_mm) / 2))))
    stop_ready = "  STOP-READY" if seed["stop_ready"] else ""
    lines = [
        f"seed    [{p[0]:9.2f} {p[1]:9.2f} {p[2]:9.2f}] mm ({seed['frame']})   {seed['state']}{stop_ready}",
        f"r95     {r95:8.3f} mm  [{'#' * bar_n}{'.' * (30 - bar_n)}]  target < {stop_r95_mm} mm",
    ]
    if truth_mm is not None:
        err = float(np.linalg.norm(np.asarray(p) - truth_mm))
        lines.append(f"error   {err:8.3f} mm against the emulated truth")
    ratio = seed.get("residual_ratio")
    lines.append(
        f"fit     {seed['n_used']} readings used, {seed['n_rejected']} rejected, residual "
        f"{seed['residual_rms_mm'] if seed['residual_rms_mm'] is not None else float('nan'):.2f} mm "
        f"({ratio if ratio is not None else float('nan'):.2f}× spec), GDOP "
        f"{seed['gdop'] if seed['gdop'] is not None else float('inf'):.1f}, τ {1e3 * seed['time_offset_s']:.1f} ms"
    )
    return lines


def _guidance_lines(g: dict[str, Any]) -> list[str]:
    """The coverage map (4 rings × 5 sectors) and where to move the probe next."""
    cells = g["cells"]
    lines = ["coverage (4 rings from the top × 5 sectors; darker = more readings)"]
    for ring in range(4):
        row = "".join(CELL[min(3, (c + 4) // 5)] * 2 + " " for c in cells[ring * 5 : ring * 5 + 5])
        lines.append(f"        {row}")
    mt = g["move_toward"]
    lines.append(
        f"next    move the probe towards [{mt[0]:+.2f} {mt[1]:+.2f} {mt[2]:+.2f}] (from the seed); "
        f"{len(g['uncovered_cells'])} cells still empty"
    )
    return lines


def _tool_line(name: str, t: dict[str, Any]) -> str:
    """A navigated tool: its distance and angle to the seed, or its tip while there is no estimate."""
    if t.get("distance_mm") is None:
        return f"tool    {name:8s} tip [{t['tip_mm'][0]:.1f} {t['tip_mm'][1]:.1f} {t['tip_mm'][2]:.1f}] mm, no estimate yet"
    return (
        f"tool    {name:8s} {t['distance_mm']:7.1f} ± {t.get('distance_sd_mm') or float('nan'):.2f} mm to the seed, "
        f"{t['ahead_deg']:5.1f}° off its axis"
    )


def _device_line(name: str, h: dict[str, Any]) -> str:
    """One device's health, or why it stopped for good."""
    if h.get("stopped"):  # for good: a configuration error or a file at its end, not retried
        return f"device  {name:8s} STOPPED  {h['stopped']}"
    return (
        f"device  {name:8s} {'up  ' if h['connected'] else 'DOWN'} {h['rate_hz']:5.0f} Hz  "
        f"errors {h['errors']}  reconnects {h['reconnects']}"
        f"{'  last: ' + h['last_error'] if h.get('last_error') else ''}"
    )


def watch_loop(
    view: View,
    seconds: float | None,
    out: TextIO,
    truth: np.ndarray | None,
    title: str,
    stop: threading.Event | None = None,
    silence: tuple[float, Callable[[], str]] | None = None,
) -> None:
    """Redraw (a terminal) or print a line a second until `seconds` or `stop`. With `silence` = (s, note):
    when nothing has answered after s seconds, note() says why; it shows until a message arrives."""
    tty = out.isatty()
    t_start = time.monotonic()
    t_end = None if seconds is None else t_start + seconds
    last_line = 0.0
    while (t_end is None or time.monotonic() < t_end) and not (stop is not None and stop.is_set()):
        view.pump()
        if silence is not None and not view.n_messages and time.monotonic() - t_start >= silence[0]:
            view.notice = silence[1]()
            silence = None  # said once; the view keeps showing it while nothing answers
            if not tty:
                out.write(f"{title}: {view.notice}\n")
        if tty:
            out.write("\x1b[H\x1b[2J" + render(view, truth, title) + "\n")
            out.flush()
        elif time.monotonic() - last_line >= 1.0:
            last_line = time.monotonic()
            seed = view.latest.get("seed")
            st = view.latest.get("status", {})
            if seed is not None:
                err = (
                    ""
                    if truth is None
                    else f" err {np.linalg.norm(np.asarray(seed['position_mm']) - truth):.3f} mm"
                )
                out.write(
                    f"{title}: {st.get('state', '?')} r95 {seed['r95_mm']:.3f} mm{err} used {seed['n_used']} "
                    f"{seed['state']}{' stop-ready' if seed['stop_ready'] else ''}\n"
                )
            else:
                out.write(f"{title}: {st.get('state', '?')} (no estimate yet)\n")
            out.flush()
        time.sleep(0.2)


def add_watch_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--node", required=True, help="the daemon's node name (seedloc/<node>/...)")
    p.add_argument(
        "--connect",
        action="append",
        default=None,
        help=f"zenoh endpoint of the daemon (default {DEFAULT_ENDPOINT}); repeat for more",
    )
    p.add_argument(
        "--no-answer-s",
        type=float,
        default=3.0,
        help="say so when nothing has answered after this many seconds (default 3)",
    )
    p.add_argument("--seconds", type=float, default=None, help="stop after this long (default: until Ctrl-C)")
    p.add_argument(
        "--router", action="store_true", help="the endpoint is a zenoh router: connect in client mode"
    )


def silence_note(session: zenoh.Session, node: str, endpoints: list[str]) -> str:
    """Why nothing answers: no daemon on the endpoint, or daemons there under other node names."""
    where = ", ".join(endpoints)
    replies = session.liveliness().get("seedloc/*/alive", timeout=1.0)
    nodes = sorted({str(r.ok.key_expr).split("/")[1] for r in replies if r.ok is not None})
    if nodes:
        return (
            f"no node {node!r} answers on {where}; nodes there: {', '.join(nodes)} (pick one with --node); "
            "still waiting"
        )
    return (
        f"nothing answers on {where}: is the daemon running? Point watch at its endpoint with "
        "--connect ENDPOINT (`seedloc demo` prints it; --router for a zenoh router); still waiting"
    )


def run_watch(args: argparse.Namespace) -> int:
    endpoints = args.connect or [DEFAULT_ENDPOINT]
    try:
        session = zenoh.open(client_config(endpoints, "client" if args.router else "peer"))
    except zenoh.ZError as exc:  # a malformed endpoint, or (client mode) no router there
        detail = str(exc).split(" at /", 1)[0].rstrip("!. ")  # zenoh appends the Rust source location
        raise UserError(
            f"cannot connect to {', '.join(endpoints)}: {detail}; point watch at the daemon with "
            "--connect ENDPOINT, e.g. tcp/127.0.0.1:7447"
        ) from None
    with session:
        view = View(session, args.node)
        silence = (args.no_answer_s, lambda: silence_note(session, args.node, endpoints))
        with contextlib.suppress(KeyboardInterrupt):
            watch_loop(view, args.seconds, sys.stdout, None, f"node {args.node}", silence=silence)
    return 0
