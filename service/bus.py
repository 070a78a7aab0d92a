"""The zenoh side of the daemon (design §5.1): publishers, command queryables, liveliness, late joiners.

Key space under `seedloc/<node>/`: seed, probe/tip, probe/distance, guidance, status, health/<device>,
event, calibration (publish); cmd/<verb>, status, seed (queryable: a late joiner asks `seed` for the
latest estimate), calibration/detail (queryable: the last calibration's plot data); alive and
device/<name>/alive (liveliness tokens). Payloads are JSON with Encoding.APPLICATION_JSON and a `schema`
field.

A query arrives on zenoh's own thread, where the queryable's callback only wraps it in a Request and hands
it on (the daemon puts it on the pipeline thread's queue): commands run on the one thread that owns the
state, and that thread sleeps until a sample or a query comes instead of polling for queries.
"""

from __future__ import annotations

import functools
import json
import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh

from seedloc.service.config import ConfigError, ZenohSettings

log = logging.getLogger(__name__)


def zenoh_config(settings: ZenohSettings, config_file: str | None = None) -> zenoh.Config:
    """A session config: a full zenoh file when given (LAN, router, TLS, ACL), else the config's endpoints
    with multicast scouting off — the default runs anywhere and talks to nobody it was not told about."""
    path = config_file or settings.config_file
    if path:
        try:
            return zenoh.Config.from_file(path)
        except zenoh.ZError as exc:  # a config error (exit 78), not a fault to restart on
            detail = str(exc).split(" at /", 1)[0]  # zenoh appends the Rust source location
            raise ConfigError(f"zenoh config {path}: {detail}") from None
    d = {
        "mode": settings.mode,
        "listen": {"endpoints": list(settings.listen)},
        "connect": {"endpoints": list(settings.connect)},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }
    return zenoh.Config.from_json5(json.dumps(d))


def dumps(payload: dict[str, Any]) -> str:
    """JSON without NaN/Infinity (not JSON; browsers and headsets reject them)."""
    return json.dumps(payload, allow_nan=False, separators=(",", ":"))


@dataclass(frozen=True)
class Request:
    """One query taken from a queryable: which endpoint, the verb, its payload and parameters."""

    endpoint: str  # "cmd", "status", "seed" or "calibration/detail"
    verb: str
    payload: bytes
    parameters: dict[str, str]
    query: Any

    def reply(self, payload: dict[str, Any]) -> None:
        with self.query:
            self.query.reply(
                str(self.query.key_expr), dumps(payload), encoding=zenoh.Encoding.APPLICATION_JSON
            )

    def reply_error(self, message: str) -> None:
        with self.query:
            self.query.reply_err(dumps({"error": message}), encoding=zenoh.Encoding.APPLICATION_JSON)


def _deliver(on_request: Callable[[Request], None], endpoint: str, query: zenoh.Query) -> None:
    on_request(_request(endpoint, query))


def _request(endpoint: str, query: zenoh.Query) -> Request:
    key = str(query.key_expr)
    verb = key.rsplit("/", 1)[-1] if endpoint == "cmd" else endpoint
    payload = query.payload.to_bytes() if query.payload is not None else b""
    params = {str(k): str(v) for k, v in dict(query.parameters).items()}  # type: ignore[call-overload]
    return Request(endpoint, verb, payload, params, query)


# The queryables: endpoint -> key under the prefix.
QUERYABLES = {"cmd": "cmd/*", "status": "status", "seed": "seed", "calibration/detail": "calibration/detail"}


class Bus:
    def __init__(
        self, node: str, config: zenoh.Config, on_request: Callable[[Request], None] | None = None
    ) -> None:
        """on_request: called on zenoh's thread with each query as a Request (None: no queryables)."""
        self.node = node
        self.prefix = f"seedloc/{node}"
        self.session = zenoh.open(config)
        self._pubs: dict[str, Any] = {}
        self._queryables = []
        if on_request is not None:
            for endpoint, key in QUERYABLES.items():
                deliver = functools.partial(_deliver, on_request, endpoint)
                self._queryables.append(self.session.declare_queryable(f"{self.prefix}/{key}", deliver))
        self._alive = self.session.liveliness().declare_token(f"{self.prefix}/alive")
        self._device_tokens: dict[str, Any] = {}
        self.publish_errors = 0

    def publish(self, key: str, payload: dict[str, Any]) -> None:
        pub = self._pubs.get(key)
        if pub is None:
            # DROP for every key: with BLOCK a viewer that stops reading stalls this thread (zenoh waits up to
            # 5 s, then closes the link), and with it every other viewer and the estimator. Only the stalled
            # link loses messages; events and calibrations are also in the recording and `status`.
            pub = self.session.declare_publisher(
                f"{self.prefix}/{key}",
                encoding=zenoh.Encoding.APPLICATION_JSON,
                congestion_control=zenoh.CongestionControl.DROP,
            )
            self._pubs[key] = pub
        try:
            pub.put(dumps(payload))
        except (ValueError, zenoh.ZError) as exc:
            self.publish_errors += 1
            log.error("cannot publish %s: %s", key, exc)

    def device_alive(self, name: str, alive: bool) -> None:
        tok = self._device_tokens.get(name)
        if alive and tok is None:
            self._device_tokens[name] = self.session.liveliness().declare_token(
                f"{self.prefix}/device/{name}/alive"
            )
        elif not alive and tok is not None:
            tok.undeclare()
            del self._device_tokens[name]

    def close(self) -> None:
        if self.session.is_closed():
            return
        self.session.close()
