"""One fault grammar, KIND@T[+D] in scene seconds, for the probe, camera and NDI emulators."""

from __future__ import annotations

import pytest

from seedloc.drivers.base import DeviceConfigError
from seedloc.drivers.camera.source import parse_lost
from seedloc.drivers.faults import Fault
from seedloc.drivers.ndi.emulator import parse_faults as ndi_faults
from seedloc.drivers.probe.emulator import parse_faults as probe_faults


def test_the_three_emulators_read_the_same_grammar() -> None:
    assert probe_faults("unplug@2+0.5,stall@3") == [Fault("unplug", 2.0, 0.5), Fault("stall", 3.0, None)]
    assert parse_lost("lost@2+0.5, lost@4 0.25") == ((2.0, 2.5), (4.0, 4.25))  # "+" arrives as " " from a URL
    assert ndi_faults("drop@2,stall@3+1.5").schedule == [Fault("drop", 2.0, None), Fault("stall", 3.0, 1.5)]


@pytest.mark.parametrize("parse", [probe_faults, parse_lost, ndi_faults])
def test_a_bad_item_is_named_with_the_grammar(parse: object) -> None:
    with pytest.raises(DeviceConfigError, match=r"'melt@1'.*KIND@START\[\+DURATION\]"):
        parse("melt@1")  # type: ignore[operator]


def test_ndi_reply_faults_hit_the_first_reply_at_t_or_every_reply_for_d() -> None:
    f = ndi_faults("drop@1,corrupt@2+0.5")
    assert f.take(0.5) == (None, 0.0)
    assert f.take(1.0) == ("drop", 0.0)
    assert f.take(1.1) == (None, 0.0)  # one reply only
    assert [f.take(t)[0] for t in (2.0, 2.2, 2.49, 2.5, 3.0)] == ["corrupt", "corrupt", "corrupt", None, None]


def test_ndi_stall_disconnect_and_out_of_volume_on_schedule() -> None:
    f = ndi_faults("stall@1+1.5,disconnect@2+0.3,oov@3+1")
    assert f.take(1.0) == (None, 1.5)
    assert f.take(1.2) == (None, 0.0)
    assert f.take(2.0) == ("disconnect", 0.0) and f.unplug_s == 0.3
    assert not f.is_out_of_volume("probe")
    f.take(3.0)
    assert f.is_out_of_volume("probe") and f.is_out_of_volume("reference")
    f.take(4.0)
    assert not f.is_out_of_volume("probe") and not f.schedule


def test_out_of_volume_needs_its_duration() -> None:
    with pytest.raises(DeviceConfigError, match="bad NDI fault 'oov@3'"):
        ndi_faults("oov@3")
