"""The device URL schemes the config accepts are exactly the backends' (drivers.base), and a recording is
refused as a device with a pointer to `seedloc replay`."""

from __future__ import annotations

import pytest

from seedloc.drivers.base import DeviceConfigError, open_url, schemes
from seedloc.service.config import ConfigError, parse_config


@pytest.mark.parametrize("role", ["tracker", "probe", "camera"])
def test_replay_urls_are_refused_at_validation_naming_seedloc_replay(role: str) -> None:
    with pytest.raises(ConfigError, match=r"seedloc replay /data/session\.mcap") as err:
        parse_config({"devices": {role: "replay:///data/session.mcap"}}, "seedloc.toml")
    assert f"devices.{role}" in str(err.value)


DESIGN_SCHEMES = [
    "ndi",
    "ndi+socket",
    "igtl",
    "probe+usb",
    "probe+serial",
    "probe+emu",
    "camera+v4l2",
    "camera+file",
    "camera+synthetic",
    "replay",
]


@pytest.mark.parametrize("role", ["tracker", "probe", "camera"])
def test_the_config_accepts_a_scheme_only_where_a_backend_fills_that_role(role: str) -> None:
    for scheme in DESIGN_SCHEMES:
        try:
            parse_config({"devices": {role: f"{scheme}://localhost/x"}}, "seedloc.toml")
            accepted = True
        except ConfigError:
            accepted = False
        assert accepted == (scheme in schemes(role)), scheme


@pytest.mark.parametrize("scheme", sorted(schemes("tracker") | schemes("probe") | schemes("camera")))
def test_every_configurable_scheme_reaches_its_backend(scheme: str) -> None:
    with pytest.raises(DeviceConfigError) as err:
        open_url(f"{scheme}://?no_such_option=1")  # refused by the backend itself, not as unknown
    assert "unknown device URL scheme" not in str(err.value)


def test_a_scheme_of_another_role_is_refused_with_this_roles_list() -> None:
    with pytest.raises(ConfigError, match="probe\\+emu") as err:
        parse_config({"devices": {"tracker": "probe+emu://?scene=S1"}}, "seedloc.toml")
    assert "ndi+socket" in str(err.value) and "replay" not in str(err.value)
