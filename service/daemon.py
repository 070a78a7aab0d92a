"""`seedloc run`: wire devices → pipeline → zenoh and the recording, and keep it running.

Threads: one reader per device (service.devices), one pipeline thread that owns the Pipeline, the
recorder and every zenoh publish and reply, and the main thread, which waits for a signal and pings the
systemd watchdog only while all of them are alive. Shutdown is in reverse order with bounded joins.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import queue
import signal
import sys
import threading
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING, Any

from seedloc.drivers.base import Sample
from seedloc.estimator.samples import DistanceSample, PoseSample
from seedloc.service.bus import Bus, Request, zenoh_config
from seedloc.service.calibration_detail import load_detail, save_detail
from seedloc.service.config import EX_CONFIG, Config, ConfigError, load_config
from seedloc.service.devices import DeviceEvent, DeviceRunner
from seedloc.service.foxglove import FoxgloveScene
from seedloc.service.navigation import Navigator
from seedloc.service.pipeline import (
    Calibration,
    CommandError,
    Output,
    Pipeline,
    distance_json,
    load_calibration,
    parse_command,
    pose_json,
    save_calibration,
    wall_offset_now,
)

if TYPE_CHECKING:
    from seedloc.service.camera_frames import FramePublisher
    from seedloc.service.foxglove_live import FoxgloveLive
    from seedloc.service.openigtlink import IgtlAdapter

log = logging.getLogger(__name__)

QUEUE_MAX = 100_000
PERIODIC_S = 1.0
PIPELINE_LIVE_S = 30.0
RECORDING_CHUNK_BYTES = 4 * 1024 * 1024  # a second of a session is ~100 kB; a chunk ends at each flush


def config_record(cfg: Config, calibration: Calibration | None, wall_offset_s: float) -> dict[str, Any]:
    """What replay needs to rebuild the same Pipeline: the config, the calibration, the wall offset."""
    return {
        "schema": "seedloc.config/1",
        "config": cfg.as_dict(),
        "calibration": None if calibration is None else calibration.as_dict(),
        "wall_offset_s": wall_offset_s,
    }


class Daemon:
    def __init__(
        self, cfg: Config, zenoh_config_file: str | None = None, state_dir: Path | None = None
    ) -> None:
        from seedloc.service import recording

        self.cfg = cfg
        self.state_dir = state_dir or (
            Path(cfg.recording.dir) if cfg.recording.dir else recording.default_state_dir()
        )
        self.tip_path = (
            Path(cfg.estimator.tip_file) if cfg.estimator.tip_file else self.state_dir / "tip.json"
        )
        if not cfg.estimator.tip_file and cfg.estimator.tip_mm is None and self.tip_path.exists():
            from dataclasses import replace

            cfg = replace(cfg, estimator=replace(cfg.estimator, tip_file=str(self.tip_path)))
            self.cfg = cfg
        self.wall_offset_s = wall_offset_now()
        self._wall_offset_ns = round(self.wall_offset_s * 1e9)
        self.calibration = load_calibration(cfg)
        # The live filter's anchors are solved here, off the pipeline thread: a sample is paired, filtered
        # and published without waiting for one (estimator/anchor.py).
        self.anchor_worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="seedloc-anchor")
        self.pipeline = Pipeline(
            cfg, self.calibration, self.wall_offset_s, self.state_dir, self.anchor_worker
        )
        if self.calibration is not None and self.calibration.source != "config":  # loaded from a tip file
            self.pipeline.calibration_detail = load_detail(
                Path(self.calibration.source), self.calibration.tip_mm, self.calibration.time_offset_s
            )
        self.navigator = Navigator(cfg, self.wall_offset_s) if cfg.navigation.tools else None
        # What the pipeline thread waits on: the devices' samples and events, zenoh's queries, and None,
        # which only wakes it (to stop).
        self.queue: queue.Queue[tuple[str, Sample | DeviceEvent | Request | None, int]] = queue.Queue(
            QUEUE_MAX
        )
        self.dropped = 0
        self._dropped_reported = 0
        # Per stream (device, tool): the last counter seen since the device (re)connected. A jump is a
        # gap event in the recording; a repeat is refused there: nothing is silently lost or doubled.
        self._last_counter: dict[tuple[str, str], int] = {}
        self.gaps: dict[str, int] = {}
        self.internal_errors = 0
        self.stop_event = threading.Event()
        self.bus = Bus(cfg.node, zenoh_config(cfg.zenoh, zenoh_config_file), self._request_arrived)
        self.igtl, self.foxglove_live = self._adapters()
        self.recorder: recording.Recorder | None = None
        self.foxglove = FoxgloveScene()  # Foxglove's 3-D view, recorded alongside
        self._recording_since = time.monotonic()
        if cfg.recording.enabled:
            self._open_recording(None)
        self.runners = [
            DeviceRunner(name, url, self._sink, self.bus.device_alive)
            for name, url in cfg.devices.named().items()
        ]
        self.frames: FramePublisher | None = self._frame_publisher()
        self._pipeline_thread = threading.Thread(target=self._pipeline_loop, name="seedloc-pipeline")
        self._pipeline_beat = time.monotonic()
        self._pipeline_error: BaseException | None = None
        self.latency_ns: deque[int] = deque(maxlen=5000)  # sample read -> estimate published

    def _adapters(self) -> tuple[IgtlAdapter | None, FoxgloveLive | None]:
        """The OpenIGTLink and Foxglove servers that are configured. An address in use raises here, before
        any thread runs ("cannot start"), with the bus closed."""
        cfg = self.cfg
        igtl: IgtlAdapter | None = None
        if cfg.openigtlink.listen:
            from seedloc.service.openigtlink import IgtlAdapter

            try:
                igtl = IgtlAdapter(self.bus.session, self.bus.prefix, cfg.openigtlink)
            except OSError as exc:
                self.bus.close()
                raise OSError(
                    f"OpenIGTLink server on {cfg.openigtlink.listen}: {exc.strerror or exc}"
                ) from exc
        if not cfg.foxglove.listen:
            return igtl, None
        from seedloc.service.foxglove_live import FoxgloveLive

        try:
            return igtl, FoxgloveLive(self.bus.session, self.bus.prefix, cfg.foxglove.listen)
        except OSError:
            if igtl is not None:
                igtl.stop()
            self.bus.close()
            raise

    def _frame_publisher(self) -> FramePublisher | None:
        """Camera frames for viewers (the cart page's overlay) when the pose source is a camera."""
        runner = next((r for r in self.runners if r.url.startswith("camera+")), None)
        if runner is None or self.cfg.video.fps <= 0:
            return None
        from seedloc.drivers.camera.source import CameraDevice
        from seedloc.service.camera_frames import FramePublisher

        if not isinstance(runner.device, CameraDevice):
            return None
        frames = FramePublisher(
            self.bus.session,
            self.bus.prefix,
            self.cfg.node,
            self.cfg.video,
            self.wall_offset_s,
            self.pipeline.pose_latency_s,
            self.cfg.estimator.frame,
            runner.name,
        )
        runner.device.frame_tap = frames.offer
        return frames

    # ----- lifecycle ---------------------------------------------------------------------------------
    def start(self) -> None:
        if self.frames is not None:
            self.frames.start()
        if self.igtl is not None:
            self.igtl.start()
        if self.foxglove_live is not None:
            self.foxglove_live.start()
        self._pipeline_thread.start()
        for r in self.runners:
            r.start()
        log.info(
            "seedloc %s up: prefix %s, devices %s, state %s",
            self.cfg.node,
            self.bus.prefix,
            ", ".join(f"{r.name}={r.url}" for r in self.runners) or "none",
            self.pipeline.state,
        )

    def stop(self) -> None:
        self.stop_event.set()
        with contextlib.suppress(queue.Full):  # a full queue wakes the thread anyway
            self.queue.put_nowait(("", None, 0))
        for r in reversed(self.runners):
            if not r.stop():
                log.error("device %s did not stop in time", r.name)
        self._pipeline_thread.join(5.0)
        if self._pipeline_thread.is_alive():
            log.error("pipeline thread did not stop in time")
        # At most one solve to wait for, a fraction of a second.
        self.anchor_worker.shutdown(wait=True, cancel_futures=True)
        if self.frames is not None and not self.frames.stop():
            log.error("camera frame encoder did not stop in time")
        if self.igtl is not None and not self.igtl.stop():
            log.error("OpenIGTLink server did not stop in time")
        if self.foxglove_live is not None:
            self.foxglove_live.stop()
        if self.recorder is not None:
            self.recorder.close()
            log.info("recording closed: %s (%d messages)", self.recorder.path, self.recorder.messages_written)
        self.bus.close()

    def checks(self) -> dict[str, bool]:
        """Liveness of every thread, for the systemd watchdog."""
        out = {f"device-{r.name}": r.alive for r in self.runners}
        # A tip calibration solves inside the pipeline thread for a few seconds (up to ~10 s on a slow box):
        # the window is generous so that it does not trip the watchdog; a real hang still does.
        out["pipeline"] = (
            self._pipeline_thread.is_alive() and time.monotonic() - self._pipeline_beat < PIPELINE_LIVE_S
        )
        if self.igtl is not None:
            out["openigtlink"] = self.igtl.alive
        return out

    # ----- threads -----------------------------------------------------------------------------------
    def _sink(self, device: str, sample: Sample | DeviceEvent) -> None:
        try:
            # The instant the driver handed the sample over: latency is measured from here (a driver's
            # host_ns may be earlier on purpose, e.g. the NDI frame clock).
            self.queue.put_nowait((device, sample, time.monotonic_ns()))
        except queue.Full:
            self.dropped += 1  # counted and published in status; the pipeline is far behind

    def _pipeline_loop(self) -> None:
        """Samples, events and queries in arrival order, each as it comes; the periodic work every
        PERIODIC_S. The thread sleeps on the queue in between: no polling, no wake-up without work."""
        next_periodic = 0.0
        try:
            while not self.stop_event.is_set():
                now = time.monotonic()
                self._pipeline_beat = now
                if now >= next_periodic:
                    next_periodic = now + PERIODIC_S
                    self._periodic()
                try:
                    device, item, t_ns = self.queue.get(timeout=max(next_periodic - time.monotonic(), 0.0))
                except queue.Empty:
                    continue
                if isinstance(item, Request):
                    self._handle_request(item)
                elif item is not None:
                    self._handle_sample(device, item, t_ns)
                if self.recorder is not None:
                    self.recorder.flush_if_due()
        except BaseException as exc:  # a bug here must show on the watchdog, not vanish
            self._pipeline_error = exc
            log.exception("pipeline thread failed")
            raise

    def _request_arrived(self, req: Request) -> None:
        """A query, on zenoh's thread: it waits its turn on the pipeline thread, which owns the state."""
        try:
            self.queue.put_nowait(("", req, time.monotonic_ns()))
        except queue.Full:
            req.reply_error("the daemon is overloaded (its sample queue is full); try again")

    def _open_recording(self, continues: Path | None) -> None:
        """A new file; after a rotation its config record names the file it continues (replay chains them)."""
        from seedloc.service import recording

        path = recording.session_path(self.state_dir, self.cfg.node, time.time())
        # Flushed between samples only (flush_if_due below), and chunks large enough that only those flushes
        # end them: a kill then never separates a sample from the estimate it produced, and a replay of the
        # recovered file reproduces every estimate in it.
        self.recorder = recording.Recorder(path, flush_on_write=False, chunk_size=RECORDING_CHUNK_BYTES)
        self._recording_since = time.monotonic()
        rec = config_record(self.cfg, self.pipeline.calibration, self.wall_offset_s)
        if continues is not None:
            rec["continues"] = continues.name
        self._record("config", rec, time.monotonic_ns())

    def _rotate_recording(self) -> None:
        old = self.recorder
        assert old is not None
        self._open_recording(old.path)
        old.close()
        new = self.recorder
        assert new is not None
        log.info(
            "recording continues in %s; %s closed (%d messages)", new.path, old.path, old.messages_written
        )

    def _record(self, channel: str, payload: dict[str, Any], t_ns: int) -> None:
        if self.recorder is not None:
            try:
                # Log time on the wall clock (Foxglove shows dates); payloads keep the monotonic host_ns.
                self.recorder.write(channel, payload, t_ns + self._wall_offset_ns)
            except (OSError, ValueError) as exc:
                log.error("recording %s failed: %s", channel, exc)

    def _handle_sample(self, device: str, s: Sample | DeviceEvent, read_ns: int) -> None:
        if isinstance(s, DeviceEvent):
            self._device_event(device, s)
            return
        if not self._account(device, s):
            return
        try:
            if isinstance(s, DistanceSample):
                outs = self.pipeline.on_distance(device, s)
            else:
                assert isinstance(s, PoseSample)
                outs = self.pipeline.on_pose(device, s)
                if self.navigator is not None:  # a navigated tool against the latest estimate
                    outs += self.navigator.on_pose(s, self.pipeline.latest)
        except Exception as exc:  # noqa: BLE001 — a bug on one sample must not stop the appliance
            self._record_sample(device, s)
            self._internal_error("sample", exc, s.host_ns)
            return
        # What the sample produced goes out first; then the sample and its outputs are recorded, in that
        # order (a replay feeds the inputs in file order), off the estimate's path to its subscribers.
        self._publish(outs, read_ns)
        self._record_sample(device, s)
        self._record_outputs(outs, s.host_ns)

    def _record_sample(self, device: str, s: Sample) -> None:
        if isinstance(s, DistanceSample):
            self._record("distance", distance_json(device, s), s.host_ns)
        else:
            assert isinstance(s, PoseSample)
            self._record("pose", pose_json(device, s), s.host_ns)

    def _device_event(self, device: str, ev: DeviceEvent) -> None:
        if ev.kind == "device-connected":  # a new connection numbers its samples afresh
            for key in [k for k in self._last_counter if k[0] == device]:
                del self._last_counter[key]
        self._emit([self.pipeline.device_event(ev.kind, ev.detail, ev.host_ns)], ev.host_ns)

    def _account(self, device: str, s: Sample) -> bool:
        """Record a gap event for a counter jump; refuse a sample whose counter does not advance."""
        key = (device, s.tool if isinstance(s, PoseSample) else "distance")
        last = self._last_counter.get(key)
        if last is not None and s.counter <= last:
            self._record(
                "event",
                {
                    "schema": "seedloc.event/1",
                    "kind": "duplicate",
                    "device": device,
                    "stream": key[1],
                    "counter": s.counter,
                    "last": last,
                },
                s.host_ns,
            )
            return False
        if last is not None and s.counter > last + 1:
            self.gaps[device] = self.gaps.get(device, 0) + 1
            self._record(
                "event",
                {
                    "schema": "seedloc.event/1",
                    "kind": "gap",
                    "device": device,
                    "stream": key[1],
                    "after": last,
                    "missed": s.counter - last - 1,
                },
                s.host_ns,
            )
        self._last_counter[key] = s.counter
        return True

    def _internal_error(self, where: str, exc: Exception, t_ns: int) -> None:
        self.internal_errors += 1
        if self.internal_errors <= 5 or self.internal_errors % 100 == 0:
            log.exception(
                "internal error while handling a %s (%d so far); continuing", where, self.internal_errors
            )
        self._record(
            "event",
            {
                "schema": "seedloc.event/1",
                "kind": "internal-error",
                "where": where,
                "error": f"{type(exc).__name__}: {exc}",
            },
            t_ns,
        )

    def _emit(self, outs: list[Output], t_ns: int) -> None:
        self._publish(outs, None)
        self._record_outputs(outs, t_ns)

    def _publish(self, outs: list[Output], read_ns: int | None) -> None:
        for o in outs:
            self.bus.publish(o.key, o.payload)
            if o.key == "seed" and read_ns is not None:
                self.latency_ns.append(time.monotonic_ns() - read_ns)

    def _record_outputs(self, outs: list[Output], t_ns: int) -> None:
        for o in outs:
            if o.record is not None:
                self._record(o.record, o.payload, t_ns)
            if self.recorder is not None:
                try:
                    fox = self.foxglove.messages(o.key, o.payload)
                except Exception as exc:  # noqa: BLE001 — the 3-D view must not cost the estimate
                    self._internal_error("foxglove scene", exc, t_ns)
                    fox = []
                for channel, payload in fox:
                    self._record(channel, payload, t_ns)
            if o.key == "calibration" and self.pipeline.calibration is not None:
                save_calibration(self.pipeline.calibration, self.tip_path)
                log.info("calibration saved to %s", self.tip_path)
                if self.pipeline.calibration_detail is not None:  # its plots, for the page after a restart
                    save_detail(self.pipeline.calibration_detail, self.tip_path)

    def _handle_request(self, req: Request) -> None:
        now = time.monotonic_ns()
        if req.endpoint == "seed":
            if self.pipeline.latest is not None:
                req.reply(self.pipeline.latest)
            else:
                req.reply_error("no estimate yet")
            return
        if req.endpoint == "calibration/detail":
            if self.pipeline.calibration_detail is not None:
                req.reply(self.pipeline.calibration_detail)
            elif self.pipeline.calibration is None:
                req.reply_error("no calibration yet: run a tip calibration (calibrate-tip)")
            else:
                req.reply_error(
                    f"the calibration in use (from {self.pipeline.calibration.source}) was not solved here and "
                    "has no plots saved: run calibrate-tip or calibrate-time to see some"
                )
            return
        try:
            cmd = parse_command(req.verb, req.payload, req.parameters, now)
        except CommandError as exc:
            self._refuse(req, "bad-command", exc, now)
            return
        self._record("command", cmd.as_dict(), now)
        try:
            reply, outs = self.pipeline.on_command(cmd)
        except CommandError as exc:
            self._refuse(req, "command-refused", exc, now)
            return
        except Exception as exc:  # noqa: BLE001 — reply and keep running; the event says what happened
            self._internal_error(f"command {cmd.verb}", exc, now)
            req.reply_error(f"internal error while running {cmd.verb}: {type(exc).__name__}: {exc}")
            return
        self._emit(outs, now)
        if cmd.verb == "status":
            reply = self.status()
        req.reply(reply)
        if cmd.verb not in ("status", "estimate"):
            self.bus.publish("status", self.status())

    def _refuse(self, req: Request, kind: str, exc: CommandError, now: int) -> None:
        """An error reply, and an event in the recording: a refused command changes nothing else."""
        self._record(
            "event", {"schema": "seedloc.event/1", "kind": kind, "verb": req.verb, "error": str(exc)}, now
        )
        req.reply_error(str(exc))

    def status(self) -> dict[str, Any]:
        st = self.pipeline.status()
        st["devices"] = {
            r.name: {
                "connected": r.connected,
                "errors": r.errors,
                "reconnects": r.reconnects,
                "gaps": self.gaps.get(r.name, 0),
                "stopped": r.stopped or None,  # for good: a configuration error or the end of a file
            }
            for r in self.runners
        }
        st["recording"] = None if self.recorder is None else str(self.recorder.path)
        st["dropped_samples"] = self.dropped
        st["internal_errors"] = self.internal_errors
        st["queue"] = self.queue.qsize()
        if self.igtl is not None:
            st["openigtlink"] = self.igtl.stats()
        if self.foxglove_live is not None:
            st["foxglove"] = self.foxglove_live.stats()
        if self.frames is not None:
            st["video"] = self.frames.stats()
        lat = sorted(self.latency_ns)
        st["latency_ms"] = (
            None
            if not lat
            else {
                "p50": lat[len(lat) // 2] * 1e-6,
                "p99": lat[min(len(lat) - 1, int(0.99 * len(lat)))] * 1e-6,
                "n": len(lat),
            }
        )
        return st

    def _periodic(self) -> None:
        dropped = self.dropped
        if dropped != self._dropped_reported:  # samples the full queue refused: say so in the recording
            t = time.monotonic_ns()
            self._emit(
                [
                    self.pipeline.device_event(
                        "queue-overflow", {"dropped": dropped - self._dropped_reported, "total": dropped}, t
                    )
                ],
                t,
            )
            self._dropped_reported = dropped
        if self.recorder is not None:
            if time.monotonic() - self._recording_since >= self.cfg.recording.rotate_s:
                self._rotate_recording()
            self.recorder.flush_if_due()  # a quiet session still reaches the disk within about a second
        self.bus.publish("status", self.status())
        for r in self.runners:
            self.bus.publish(f"health/{r.name}", r.health(self.cfg.node))


# ----- the command ---------------------------------------------------------------------------------------
def add_run_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, type=Path, help="seedloc.toml (see systemd/seedloc.toml)")
    p.add_argument(
        "--zenoh-config", default=None, help="a full zenoh JSON5 config (router endpoints, TLS, ACL)"
    )
    p.add_argument(
        "--state-dir",
        type=Path,
        default=None,
        help="recordings and calibrations (default: $STATE_DIRECTORY or XDG)",
    )
    p.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])


def configure_logging(level: str) -> None:
    """The only place that configures handlers (library modules only log). journald adds timestamps."""
    under_systemd = "INVOCATION_ID" in os.environ
    fmt = (
        "%(levelname)s %(name)s: %(message)s"
        if under_systemd
        else "%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    logging.basicConfig(level=getattr(logging, level), format=fmt, stream=sys.stderr)


def check_device_urls(cfg: Config, where: str) -> None:
    """Build (not open) every configured device, so a bad URL option is a config error at start (exit 78)
    rather than a reader that stops later; faults that need the device itself still show in health."""
    from seedloc.drivers.base import DeviceConfigError, open_url

    for role, url in cfg.devices.named().items():
        try:
            open_url(url)
        except DeviceConfigError as exc:
            raise ConfigError(f"{where}: devices.{role}: {exc}") from None


def run(args: argparse.Namespace) -> int:
    configure_logging(args.log_level)
    try:
        cfg = load_config(args.config)
        zenoh_config(cfg.zenoh, args.zenoh_config)  # parsed up front: a bad file must not restart-loop
        check_device_urls(cfg, str(args.config))
    except ConfigError as exc:
        print(f"seedloc run: config error: {exc}", file=sys.stderr)
        return EX_CONFIG
    from seedloc.service.sdnotify import Notifier, Watchdog

    notifier = Notifier()
    try:
        daemon = Daemon(cfg, args.zenoh_config, args.state_dir)
    except Exception as exc:  # noqa: BLE001 (zenoh endpoint in use, state dir not writable, ...: one line, exit 1)
        log.error("cannot start: %s", exc)
        print(f"seedloc run: cannot start: {exc}", file=sys.stderr)
        return 1
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        log.info("signal %d: stopping", signum)
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    daemon.start()
    watchdog = Watchdog(notifier, daemon.checks)
    notifier.ready(f"{daemon.pipeline.state}; devices: {', '.join(r.name for r in daemon.runners) or 'none'}")
    print(
        json.dumps(
            {
                "event": "ready",
                "node": cfg.node,
                "prefix": daemon.bus.prefix,
                "recording": None if daemon.recorder is None else str(daemon.recorder.path),
            }
        ),
        flush=True,
    )
    while not stop.wait(0.2):
        watchdog.tick(time.monotonic())
        if daemon._pipeline_error is not None:
            log.error("pipeline failed; exiting so that systemd restarts the service")
            break
    notifier.stopping("stopping")
    daemon.stop()
    return 0 if daemon._pipeline_error is None else 1
