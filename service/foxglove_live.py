"""Live Foxglove: a Foxglove WebSocket server (foxglove-sdk) fed from the daemon's zenoh keys.

`[foxglove] listen = "127.0.0.1:8766"` (empty, the default: off; never 8765, the Vega's port). Foxglove
(app or browser) opens `ws://<listen>` and sees the same `/foxglove/tf` and `/foxglove/scene` as a
recording (service/foxglove.py: probe, tip path, seed ellipsoid, navigated tools, in metres) and the
estimate on `/seedloc/estimate`. Like the OpenIGTLink server it is an adapter on the zenoh contract: it
subscribes to `seed`, `probe/tip` and `tool/*`; the callbacks only convert and hand the message to the
SDK, whose server queues per client and drops for a slow one (its own threads do the sending).
"""

from __future__ import annotations

import json
import logging
import threading
from collections.abc import Callable
from typing import Any

from seedloc.service import recording
from seedloc.service.foxglove import FoxgloveScene

log = logging.getLogger(__name__)


class FoxgloveLive:
    """Listens at construction (an address in use raises); `start` subscribes, `stop` undeclares and stops."""

    def __init__(self, session: Any, prefix: str, listen: str) -> None:
        import foxglove

        host, _, port = listen.rpartition(":")
        self._ctx = foxglove.Context()
        try:
            self.server = foxglove.start_server(name="seedloc", host=host, port=int(port), context=self._ctx)
        except RuntimeError as exc:  # the SDK reports a bind failure this way
            raise OSError(f"Foxglove WebSocket server on {listen}: {exc}") from exc
        self.address = f"{host}:{self.server.port}"

        def channel(topic: str, name: str, schema_channel: str) -> Any:
            schema = foxglove.Schema(
                name=name, encoding="jsonschema", data=recording.schema_bytes(schema_channel)
            )
            return foxglove.Channel(topic, schema=schema, message_encoding="json", context=self._ctx)

        self._channels = {c: channel(t, n, c) for c, (t, n) in recording.FOXGLOVE_CHANNELS.items()}
        self._channels["estimate"] = channel("/seedloc/estimate", "seedloc.seed/1", "estimate")
        self._scene = FoxgloveScene()
        self._lock = threading.Lock()  # the scene keeps the tip path: one message at a time
        self._session, self._prefix = session, prefix
        self._subs: list[Any] = []
        self.errors = 0
        self.last_error = ""

    def start(self) -> None:
        self._subs = [
            self._session.declare_subscriber(f"{self._prefix}/{key}", self._callback(key))
            for key in ("seed", "probe/tip", "tool/*")
        ]
        log.info("Foxglove WebSocket server on ws://%s", self.address)

    def stop(self) -> None:
        for s in self._subs:  # before the session closes (zenoh-python #434)
            s.undeclare()
        self._subs = []
        self.server.stop()

    def stats(self) -> dict[str, Any]:
        return {"listen": self.address, "errors": self.errors, "last_error": self.last_error or None}

    def _callback(self, key: str) -> Callable[[Any], None]:
        def on_sample(sample: Any) -> None:
            try:
                msg = json.loads(sample.payload.to_string())
                t_ns = round(float(msg["t_unix_s"]) * 1e9)
                with self._lock:
                    out = self._scene.messages(str(sample.key_expr).removeprefix(self._prefix + "/"), msg)
                if key == "seed":
                    out.append(("estimate", msg))
                for channel, payload in out:
                    self._channels[channel].log(payload, log_time=t_ns)
            except Exception as exc:  # noqa: BLE001 — a bad message must not reach zenoh's thread
                self.errors += 1
                self.last_error = f"{sample.key_expr}: {type(exc).__name__}: {exc}"
                if self.errors <= 5 or self.errors % 100 == 0:
                    log.error("Foxglove: cannot convert %s (%d so far)", self.last_error, self.errors)

        return on_sample
