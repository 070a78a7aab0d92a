"""One typed URL-options helper: every device parser refuses a bad value the same way, naming the option,
the value and the URL; and every driver refuses a bad URL as a config error that says what is wrong."""

from __future__ import annotations

import pytest

from seedloc.drivers.base import DeviceConfigError, UrlOptions, open_url

BAD = [
    ("ndi+socket://127.0.0.1:8765?timeout=soon", "timeout", "'soon'"),
    ("ndi+socket://127.0.0.1:8765?timeout=99", "timeout", "'99'"),
    ("ndi+socket://127.0.0.1:8765?baud=12345", "baud", "'12345'"),
    ("ndi+socket://127.0.0.1:8765?bx2=2", "bx2", "'2'"),
    ("probe+emu://?stale_s=soon", "stale_s", "'soon'"),
    ("probe+emu://?max_corrupt=1.5", "max_corrupt", "'1.5'"),
    ("probe+emu://?address=200", "address", "'200'"),
    ("probe+emu://?epoch_ns=later", "epoch_ns", "'later'"),
    ("camera+synthetic://?fps=fast", "fps", "'fast'"),
    ("camera+synthetic://?width=wide", "width", "'wide'"),
    ("igtl://127.0.0.1:18944?tool=P&missing=nan", "missing", "'nan'"),
]


@pytest.mark.parametrize(("url", "name", "value"), BAD)
def test_every_parser_names_the_option_the_value_and_the_url(url: str, name: str, value: str) -> None:
    with pytest.raises(DeviceConfigError) as err:
        open_url(url)
    assert str(err.value).startswith(f"bad option in {url!r}: {name}={value} (")


# Most are refused when the URL is parsed; the probe's endpoint and read size only when it is opened.
REFUSED = [
    ("camera+synthetic://?bogus=1", "unknown option"),
    ("camera+synthetic://?dict=DICT_9X9_1", "dictionary"),
    ("camera+synthetic://?scene=S1", "in front of the camera"),
    ("camera+synthetic://?scene=nope", "unknown scenario"),
    ("camera+synthetic://?frame=reference", "ref_id"),
    ("camera+synthetic://?calib=/nonexistent.yaml", "does not exist"),
    ("camera+synthetic://?id=x", "bad option"),
    ("camera+file://", "needs a path"),
    ("camera+v4l2:///dev/video0?pace=fast", "unknown option"),
    ("igtl://127.0.0.1:18944", "tool must name"),
    ("igtl://127.0.0.1:18944?tool=" + "x" * 21, "tool must name"),
    ("igtl://127.0.0.1:18944?tool=P&missing=0", "missing='0'"),
    ("igtl://127.0.0.1:18944?tool=P&timeout=soon", "timeout='soon'"),
    ("igtl://127.0.0.1:18944?tool=P&rate=60", "unknown option"),
    ("igtl://127.0.0.1:99999?tool=P", "not a host:port"),
    ("igtl:///dev/x?tool=P", "expected igtl://host:port"),
    ("probe+usb://zz:01", "VID:PID"),
    ("probe+usb://1209:0001?colour=red", "unknown option"),
    ("probe+emu://?codec=morse", "unknown probe codec"),
    ("probe+emu://?fault=melt@1", "bad fault"),
    ("probe+emu://?scene=S99", "unknown scenario"),
    ("probe+emu://?stale_s=0", "stale_s"),
    ("probe+serial://", "no port"),
    ("probe+emu://?ep=0x83", "no IN endpoint 0x83"),
    ("probe+emu://?read_size=100", "multiple"),
]


@pytest.mark.parametrize(("url", "match"), REFUSED)
def test_every_driver_refuses_a_bad_url_as_a_config_error(url: str, match: str) -> None:
    with pytest.raises(DeviceConfigError, match=match):
        _open_and_close(url)


def _open_and_close(url: str) -> None:
    dev = open_url(url)
    dev.open()
    dev.close()


def test_typed_reads() -> None:
    q = UrlOptions("x://?a=1.5&b=0x81&c=on&e=", {"a", "b", "c", "d", "e"})
    assert q.number("a", 0.0, 0, 2) == 1.5
    assert q.integer("b", 0, 0x81, 0x8F) == 0x81 and q.number("b", 0.0) == 129.0
    assert q.choice("c", "off", ("on", "off")) == "on" and q.choice("d", "off", ("on", "off")) == "off"
    assert q.number("d", 7.0) == 7.0 and q.integer("d", 3) == 3 and q.text("e", "x") == ""
    assert "a" in q and "d" not in q
    with pytest.raises(DeviceConfigError, match=r"a=1\.5 \(an integer\)|a='1\.5' \(an integer\)"):
        q.integer("a", 0)
    with pytest.raises(DeviceConfigError, match="given 2 times"):
        UrlOptions("x://?a=1&a=2", {"a"})
    with pytest.raises(DeviceConfigError, match="unknown option"):
        UrlOptions("x://?z=1", {"a"})
