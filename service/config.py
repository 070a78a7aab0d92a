"""The daemon's configuration: one TOML file, loaded once into frozen, validated values.

Every error names the file, the field and how to fix it (ConfigError); `seedloc run` exits with 78
(EX_CONFIG) on one, which the systemd unit treats as "do not restart". Unknown keys are errors too: a
misspelt option must not be silently ignored on an operating-room appliance.
"""

from __future__ import annotations

import socket
import sys
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any
from urllib.parse import urlsplit

from seedloc.drivers.base import schemes

if TYPE_CHECKING:
    from seedloc.estimator.quality import NoiseSpec

EX_CONFIG = 78


class ConfigError(ValueError):
    """A bad configuration value; the message is the whole report."""


@dataclass(frozen=True)
class ZenohSettings:
    mode: str = "peer"
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    connect: tuple[str, ...] = ()
    config_file: str = ""


@dataclass(frozen=True)
class DeviceSettings:
    tracker: str = ""
    probe: str = ""
    camera: str = ""

    def named(self) -> dict[str, str]:
        """Configured devices by their health name."""
        return {
            k: v for k, v in (("tracker", self.tracker), ("probe", self.probe), ("camera", self.camera)) if v
        }


@dataclass(frozen=True)
class EstimatorSettings:
    tracker_noise: str = "optical"
    sigma_d_mm: float = 0.5
    tip_file: str = ""
    tip_mm: tuple[float, float, float] | None = None
    time_offset_s: float = 0.0
    mode: str = "localize"
    stop_r95_mm: float = 1.0
    frame: str = "tracker"
    # A budget (sd) for an offset of the distances that stays nearly constant over a session: the probe's
    # bias after its calibration, a slow drift, from a bench test (solve.with_range_offset).
    range_offset_sd_mm: float = 0.0

    def noise_spec(self) -> NoiseSpec:
        """The configured noise: the tracker grade's pose noise, with this distance σ."""
        from seedloc.estimator import quality  # here: `seedloc ui` loads the config and runs without numpy

        grade = quality.CAMERA_SPEC if self.tracker_noise == "camera" else quality.OPTICAL_SPEC
        return replace(grade, sigma_d_mm=self.sigma_d_mm)


@dataclass(frozen=True)
class LatencySettings:
    tracker_s: float = 0.0
    probe_s: float = 0.0
    camera_s: float = 0.0


@dataclass(frozen=True)
class RecordingSettings:
    enabled: bool = True
    dir: str = ""
    # A new file every this many seconds: the MCAP writer keeps each chunk's index in memory until the file
    # closes (about 600 B a second, 50 MB a day), and an hour's file is a size people can move around.
    rotate_s: float = 3600.0


@dataclass(frozen=True)
class OpenIGTLinkSettings:
    listen: str = ""  # "host:port"; empty: no OpenIGTLink server
    queue: int = 256  # messages per client before its oldest are dropped
    send_timeout_s: float = 5.0  # a client that accepts nothing this long is dropped (stalled or half-open)


@dataclass(frozen=True)
class FoxgloveSettings:
    listen: str = ""  # "host:port" of a live Foxglove WebSocket server; empty: off


@dataclass(frozen=True)
class ToolSettings:
    """A navigated tool of the pose tracker (design §5.4): its name on the tracker, its tip in its marker
    frame (tip_mm, or a `calibrate-tip` output file) and the tip's uncertainty."""

    name: str
    tip_mm: tuple[float, float, float] | None = None
    tip_file: str = ""
    tip_sd_mm: float = 0.25


@dataclass(frozen=True)
class NavigationSettings:
    tools: tuple[ToolSettings, ...] = ()


@dataclass(frozen=True)
class UiSettings:
    """`seedloc ui` (docs/ui.md). The token itself lives in token_file, never in this file: the config is
    recorded with every session and the token must not be."""

    listen: str = "127.0.0.1:8080"
    token_file: str = ""
    loopback_operator: bool = True


@dataclass(frozen=True)
class VideoSettings:
    """Camera frames for viewers (the cart page's AR overlay, docs/zenoh.md `camera/frame`): published only
    while someone subscribes, at most `fps` a second (0: never), downscaled to `width` px, JPEG quality."""

    fps: float = 10.0
    width: int = 640
    jpeg_quality: int = 70


@dataclass(frozen=True)
class Config:
    node: str = field(default_factory=socket.gethostname)
    zenoh: ZenohSettings = field(default_factory=ZenohSettings)
    devices: DeviceSettings = field(default_factory=DeviceSettings)
    estimator: EstimatorSettings = field(default_factory=EstimatorSettings)
    latency: LatencySettings = field(default_factory=LatencySettings)
    recording: RecordingSettings = field(default_factory=RecordingSettings)
    openigtlink: OpenIGTLinkSettings = field(default_factory=OpenIGTLinkSettings)
    navigation: NavigationSettings = field(default_factory=NavigationSettings)
    foxglove: FoxgloveSettings = field(default_factory=FoxgloveSettings)
    ui: UiSettings = field(default_factory=UiSettings)
    video: VideoSettings = field(default_factory=VideoSettings)
    source: str = "<defaults>"

    def as_dict(self) -> dict[str, Any]:
        """For the recording's config channel and `status`."""
        from dataclasses import asdict

        return asdict(self)


_SECTIONS = {
    "node",
    "zenoh",
    "devices",
    "estimator",
    "latency",
    "recording",
    "openigtlink",
    "navigation",
    "foxglove",
    "ui",
    "video",
}
_MODES = {"localize", "tracking"}
_NOISES = {"optical", "camera"}


class _Section:
    """Typed access to one TOML table that remembers which keys were read, so leftovers are errors."""

    def __init__(self, where: str, name: str, table: Any) -> None:
        if not isinstance(table, dict):
            raise ConfigError(f"{where}: [{name}] must be a table")
        self.where, self.name, self.table = where, name, table
        self.used: set[str] = set()

    def _field(self, key: str) -> str:
        return f"{self.where}: {self.name}.{key}"

    def get(self, key: str, kind: type | tuple[type, ...], default: Any) -> Any:
        self.used.add(key)
        if key not in self.table:
            return default
        v = self.table[key]
        if kind is float and isinstance(v, int) and not isinstance(v, bool):
            try:
                v = float(v)
            except OverflowError:  # tomllib returns integers of any size
                raise ConfigError(f"{self._field(key)} is an integer beyond the float range") from None
        if not isinstance(v, kind) or (kind is not bool and isinstance(v, bool)):
            name = kind.__name__ if isinstance(kind, type) else " or ".join(k.__name__ for k in kind)
            raise ConfigError(f"{self._field(key)} must be a {name}, got {v!r}")
        return v

    def number(self, key: str, default: float, lo: float, hi: float) -> float:
        v = float(self.get(key, float, default))
        if not lo <= v <= hi:
            raise ConfigError(f"{self._field(key)} = {v} is out of range; use a value in [{lo}, {hi}]")
        return v

    def choice(self, key: str, default: str, options: set[str]) -> str:
        v = str(self.get(key, str, default))
        if v not in options:
            raise ConfigError(f"{self._field(key)} = {v!r}; use one of {', '.join(sorted(options))}")
        return v

    def strings(self, key: str, default: tuple[str, ...]) -> tuple[str, ...]:
        v = self.get(key, list, list(default))
        if not all(isinstance(x, str) for x in v):
            raise ConfigError(f"{self._field(key)} must be a list of strings")
        return tuple(v)

    def finish(self) -> None:
        extra = sorted(set(self.table) - self.used)
        if extra:
            raise ConfigError(
                f"{self.where}: unknown key(s) {', '.join(self.name + '.' + k for k in extra)}; "
                f"known: {', '.join(sorted(self.used))}"
            )


def _endpoint(where: str, key: str, ep: str) -> str:
    proto, sep, rest = ep.partition("/")
    if not sep or proto not in {"tcp", "udp", "tls", "quic", "unixsock-stream", "ws"} or not rest:
        raise ConfigError(
            f"{where}: zenoh.{key} entry {ep!r} is not a zenoh endpoint like tcp/127.0.0.1:7447"
        )
    return ep


def _check_device_schemes(where: str, dev: DeviceSettings) -> None:
    """Each device URL's scheme is one a backend for its role has (drivers/base.py)."""
    for role, url in dev.named().items():
        try:
            scheme = urlsplit(url).scheme
        except ValueError as exc:  # e.g. an unclosed IPv6 bracket
            raise ConfigError(f"{where}: devices.{role} = {url!r} is not a URL: {exc}") from None
        if scheme == "replay":  # design §5.0 lists it; a recording is replayed whole, not as one device
            raise ConfigError(
                f"{where}: devices.{role} = {url!r}: a recording is not played back as a live device; "
                f"run `seedloc replay {urlsplit(url).path or 'SESSION.mcap'}` to re-run it"
            )
        if scheme not in schemes(role):
            raise ConfigError(
                f"{where}: devices.{role} = {url!r} has scheme {scheme!r}; use one of {', '.join(sorted(schemes(role)))}"
            )


def parse_config(data: dict[str, Any], where: str = "<config>") -> Config:
    unknown = sorted(set(data) - _SECTIONS)
    if unknown:
        raise ConfigError(
            f"{where}: unknown section(s) {', '.join(unknown)}; known: {', '.join(sorted(_SECTIONS))}"
        )
    # In the order of the file's sections, so that the first error reported is the first in the file.
    name = _node(where, data.get("node", {}))
    zen = _zenoh(where, data.get("zenoh", {}))
    dev = _devices(where, data.get("devices", {}))
    est = _estimator(where, data.get("estimator", {}))
    latency = _latency(where, data.get("latency", {}))
    rec = _recording(where, data.get("recording", {}))
    igtl = _openigtlink(where, data.get("openigtlink", {}), est.frame)
    navigation = _navigation(where, data.get("navigation", {}), est.frame if igtl.listen else None)
    fox = _foxglove(where, data.get("foxglove", {}), igtl.listen)
    ui = _ui(where, data.get("ui", {}))
    video = _video(where, data.get("video", {}))
    return Config(
        node=name,
        zenoh=zen,
        devices=dev,
        estimator=est,
        latency=latency,
        recording=rec,
        openigtlink=igtl,
        navigation=navigation,
        foxglove=fox,
        ui=ui,
        video=video,
        source=where,
    )


def _node(where: str, table: Any) -> str:
    node = _Section(where, "node", table)
    name = node.get("name", str, socket.gethostname())
    if not name or any(c in name for c in "/*?#$ "):
        raise ConfigError(
            f"{where}: node.name {name!r} must be non-empty without / * ? # $ or spaces (it is a zenoh key chunk)"
        )
    node.finish()
    return name


def _zenoh(where: str, table: Any) -> ZenohSettings:
    z = _Section(where, "zenoh", table)
    zen = ZenohSettings(
        mode=z.choice("mode", "peer", {"peer", "client", "router"}),
        listen=tuple(_endpoint(where, "listen", e) for e in z.strings("listen", ZenohSettings.listen)),
        connect=tuple(_endpoint(where, "connect", e) for e in z.strings("connect", ())),
        config_file=z.get("config_file", str, ""),
    )
    z.finish()
    if zen.config_file and not Path(zen.config_file).is_file():
        raise ConfigError(f"{where}: zenoh.config_file {zen.config_file!r} does not exist")
    if zen.mode == "client" and not zen.connect and not zen.config_file:
        raise ConfigError(
            f"{where}: zenoh.mode = 'client' needs zenoh.connect endpoints (a router to connect to)"
        )
    return zen


def _devices(where: str, table: Any) -> DeviceSettings:
    d = _Section(where, "devices", table)
    dev = DeviceSettings(
        tracker=d.get("tracker", str, ""), probe=d.get("probe", str, ""), camera=d.get("camera", str, "")
    )
    d.finish()
    _check_device_schemes(where, dev)
    if dev.tracker and dev.camera:
        raise ConfigError(f"{where}: set devices.tracker or devices.camera, not both (one pose source)")
    return dev


def _estimator(where: str, table: Any) -> EstimatorSettings:
    e = _Section(where, "estimator", table)
    tip = _tip(where, "estimator.tip_mm", e.get("tip_mm", list, None))
    est = EstimatorSettings(
        tracker_noise=e.choice("tracker_noise", "optical", _NOISES),
        sigma_d_mm=e.number("sigma_d_mm", 0.5, 0.01, 20.0),
        tip_file=e.get("tip_file", str, ""),
        tip_mm=tip,
        time_offset_s=e.number("time_offset_s", 0.0, -1.0, 1.0),
        mode=e.choice("mode", "localize", _MODES),
        stop_r95_mm=e.number("stop_r95_mm", 1.0, 0.01, 50.0),
        frame=e.get("frame", str, "tracker"),
        range_offset_sd_mm=e.number("range_offset_sd_mm", 0.0, 0.0, 5.0),
    )
    e.finish()
    return est


def _latency(where: str, table: Any) -> LatencySettings:
    lat = _Section(where, "latency", table)
    latency = LatencySettings(
        tracker_s=lat.number("tracker_s", 0.0, -1.0, 1.0),
        probe_s=lat.number("probe_s", 0.0, -1.0, 1.0),
        camera_s=lat.number("camera_s", 0.0, -1.0, 1.0),
    )
    lat.finish()
    return latency


def _recording(where: str, table: Any) -> RecordingSettings:
    r = _Section(where, "recording", table)
    rec = RecordingSettings(
        enabled=r.get("enabled", bool, True),
        dir=r.get("dir", str, ""),
        rotate_s=r.number("rotate_s", 3600.0, 1.0, 86400.0),
    )
    r.finish()
    return rec


def _openigtlink(where: str, table: Any, frame: str) -> OpenIGTLinkSettings:
    o = _Section(where, "openigtlink", table)
    igtl = OpenIGTLinkSettings(
        listen=_host_port(where, "openigtlink.listen", o.get("listen", str, "")),
        queue=o.get("queue", int, 256),
        send_timeout_s=o.number("send_timeout_s", 5.0, 0.1, 600.0),
    )
    o.finish()
    if not 1 <= igtl.queue <= 100_000:
        raise ConfigError(
            f"{where}: openigtlink.queue = {igtl.queue} is out of range; use a value in [1, 100000]"
        )
    # The longest OpenIGTLink device name is ProbeTipTo<Frame>; the protocol allows 20 ASCII bytes.
    if igtl.listen and (not frame.isascii() or len("ProbeTipTo" + frame) > 20):
        raise ConfigError(
            f"{where}: estimator.frame = {frame!r} cannot name OpenIGTLink devices (ProbeTipTo<frame> must "
            "fit in 20 ASCII bytes); use a frame name of at most 10 ASCII characters"
        )
    return igtl


def _foxglove(where: str, table: Any, igtl_listen: str) -> FoxgloveSettings:
    fx = _Section(where, "foxglove", table)
    fox = FoxgloveSettings(listen=_host_port(where, "foxglove.listen", fx.get("listen", str, "")))
    fx.finish()
    if fox.listen.endswith(":8765"):
        raise ConfigError(
            f"{where}: foxglove.listen = {fox.listen!r}: 8765 is the Polaris Vega's port; use another, e.g. 8766"
        )
    if fox.listen and igtl_listen and fox.listen == igtl_listen:
        raise ConfigError(f"{where}: foxglove.listen and openigtlink.listen are both {fox.listen!r}")
    return fox


def _ui(where: str, table: Any) -> UiSettings:
    u = _Section(where, "ui", table)
    ui = UiSettings(
        listen=listen_address(u.get("listen", str, UiSettings.listen), f"{where}: ui.listen"),
        token_file=u.get("token_file", str, ""),
        loopback_operator=u.get("loopback_operator", bool, True),
    )
    u.finish()
    return ui


def _video(where: str, table: Any) -> VideoSettings:
    v = _Section(where, "video", table)
    d = VideoSettings()
    out = VideoSettings(
        fps=v.number("fps", d.fps, 0.0, 60.0),
        width=v.get("width", int, d.width),
        jpeg_quality=v.get("jpeg_quality", int, d.jpeg_quality),
    )
    v.finish()
    if not 64 <= out.width <= 4096:
        raise ConfigError(
            f"{where}: video.width = {out.width} is out of range; use a width in px in [64, 4096]"
        )
    if not 10 <= out.jpeg_quality <= 100:
        raise ConfigError(
            f"{where}: video.jpeg_quality = {out.jpeg_quality} is out of range; use a value in [10, 100]"
        )
    return out


def _tip(where: str, key: str, tip_list: list[Any] | None) -> tuple[float, float, float] | None:
    if tip_list is None:
        return None
    if len(tip_list) != 3 or not all(
        isinstance(v, int | float) and not isinstance(v, bool) and abs(v) <= sys.float_info.max
        for v in tip_list
    ):
        raise ConfigError(f"{where}: {key} must be [x, y, z] in mm (marker frame)")
    return (float(tip_list[0]), float(tip_list[1]), float(tip_list[2]))


def _navigation(where: str, table: Any, igtl_frame: str | None) -> NavigationSettings:
    nav = _Section(where, "navigation", table)
    names = nav.strings("tools", ())
    tools = []
    for name in names:
        if not name or not name.isascii() or any(c in name for c in "/*?#$ ") or name == "probe":
            raise ConfigError(
                f"{where}: navigation.tools entry {name!r} must be a tool name of the tracker (ASCII, no / * ? # $ "
                "or spaces; not the localising probe)"
            )
        if names.count(name) > 1:
            raise ConfigError(f"{where}: navigation.tools names {name!r} twice")
        if igtl_frame is not None:  # <Tool>TipTo<Frame> and <Tool>ToSeed are OpenIGTLink device names
            longest = max(len(name) + 5 + len(igtl_frame), len(name) + 6)
            if longest > 20:
                raise ConfigError(
                    f"{where}: navigation tool {name!r} with openigtlink.listen: {name[:1].upper() + name[1:]}TipTo"
                    f"{igtl_frame[:1].upper() + igtl_frame[1:]} must fit in 20 ASCII bytes; use a shorter name"
                )
        t = _Section(where, f"navigation.{name}", nav.get(name, dict, {}))
        tool = ToolSettings(
            name=name,
            tip_mm=_tip(where, f"navigation.{name}.tip_mm", t.get("tip_mm", list, None)),
            tip_file=t.get("tip_file", str, ""),
            tip_sd_mm=t.number("tip_sd_mm", 0.25, 0.0, 50.0),
        )
        t.finish()
        if (tool.tip_mm is None) == (not tool.tip_file):
            raise ConfigError(
                f"{where}: [navigation.{name}] needs tip_mm = [x, y, z] or tip_file (one of them)"
            )
        if tool.tip_file and not Path(tool.tip_file).is_file():
            raise ConfigError(f"{where}: navigation.{name}.tip_file {tool.tip_file!r} does not exist")
        tools.append(tool)
    nav.finish()
    return NavigationSettings(tuple(tools))


def _host_port(where: str, key: str, value: str) -> str:
    """An empty string, or "host:port" with an IP address or host name and a port in 1..65535."""
    if not value:
        return value
    host, sep, port = value.rpartition(":")
    if (
        not sep
        or not host
        or not port.isdigit()
        or not 0 < int(port) < 65536
        or any(c in host for c in "/ []")
    ):
        raise ConfigError(f"{where}: {key} = {value!r} is not host:port like 127.0.0.1:18944 (or empty: off)")
    return value


def listen_address(text: str, what: str) -> str:
    """HOST:PORT for a server socket ([::1]:8080 for IPv6); ConfigError naming `what` otherwise."""
    host, sep, port = text.rpartition(":")
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    # isascii: "²".isdigit() is true too, and int() refuses it.
    if (
        not sep
        or not host
        or not (port.isascii() and port.isdigit() and len(port) <= 5)
        or not 0 < int(port) < 65536
    ):
        raise ConfigError(f"{what} = {text!r} is not HOST:PORT, e.g. 127.0.0.1:8080")
    return text


def read_user_file(path: Path, error: type[Exception], missing_hint: str = "") -> str:
    """A user's UTF-8 text file; `error` with a one-line "PATH: no such file" (then the hint, if any) or
    "PATH: cannot read: why" when it cannot be had."""
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise error(f"{path}: no such file{missing_hint}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise error(f"{path}: cannot read: {exc}") from None


def load_config(path: str | Path) -> Config:
    p = Path(path)
    text = read_user_file(p, ConfigError, "; pass --config with the path of a seedloc.toml")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    except RecursionError:  # tomllib recurses once per nested array or inline table
        raise ConfigError(f"{p}: not valid TOML: a value is nested too deeply") from None
    except ValueError as exc:  # an integer beyond Python's 4300-digit conversion limit
        raise ConfigError(f"{p}: not a usable TOML value: {exc}") from None
    return parse_config(data, str(p))
