"""The OpenIGTLink codec against pyigtl's packer (an independent implementation of the same format)."""

from __future__ import annotations

import math

import numpy as np
import pyigtl
import pytest

from seedloc.drivers.base import ProtocolError
from seedloc.drivers.igtl import codec


def packed(name: str, version: int = 1, metadata: dict[str, str] | None = None) -> bytes:
    m = np.eye(4)
    m[:3, 3] = (1, 2, 3)
    msg = pyigtl.TransformMessage(m, timestamp=1.8e9 + 0.25, device_name=name)
    msg.header_version = version
    msg.metadata = metadata or {}
    return bytes(msg.pack())


@pytest.mark.parametrize("version", [1, 2])
def test_a_pyigtl_message_parses_with_its_metadata_and_timestamp(version: int) -> None:
    meta = {"TransformStatus": "OK", "Unit": "mm"} if version == 2 else {}
    (m,) = codec.MessageReader().feed(packed("ProbeToTracker", version, meta))
    assert (m.header.type, m.header.device, m.header.version) == ("TRANSFORM", "ProbeToTracker", version)
    assert m.header.timestamp_s == pytest.approx(1.8e9 + 0.25, abs=1e-6)
    assert m.metadata == meta
    pose = codec.decode_pose(m)
    assert pose.valid and pose.p_mm == (1.0, 2.0, 3.0) and pose.q_wxyz == (1.0, 0.0, 0.0, 0.0)


def test_byte_by_byte_feeding_gives_the_same_messages() -> None:
    stream = packed("A") + packed("B", 2)
    r = codec.MessageReader()
    got = [m.header.device for i in range(len(stream)) for m in r.feed(stream[i : i + 1])]
    assert got == ["A", "B"] and r.pending == 0


def test_messages_before_a_bad_one_are_returned_and_the_error_kept() -> None:
    # Found by the igtl fuzz target: a bad message in the same read discarded the good ones before it.
    bad = bytearray(packed("C"))
    bad[-1] ^= 1
    r = codec.MessageReader()
    got = r.feed(packed("A") + packed("B") + bytes(bad))
    assert [m.header.device for m in got] == ["A", "B"]
    assert r.error is not None and "bad CRC" in str(r.error)
    with pytest.raises(ProtocolError, match="bad CRC"):
        r.feed(packed("D"))


def test_a_scaled_matrix_is_not_a_valid_pose() -> None:
    m = np.diag([2.0, 2.0, 2.0, 1.0])
    msg = pyigtl.TransformMessage(m, device_name="P")
    (parsed,) = codec.MessageReader().feed(bytes(msg.pack()))
    pose = codec.decode_pose(parsed)
    assert not pose.valid and all(math.isnan(v) for v in pose.p_mm)


def test_matrix_to_quat_round_trips_any_rotation() -> None:
    rng = np.random.default_rng(0)
    for _ in range(200):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        w, x, y, z = q
        r = np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
            ]
        )
        got = np.asarray(codec.matrix_to_quat(tuple(map(tuple, r))))
        np.testing.assert_allclose(got, q if q[0] >= 0 else -q, atol=1e-9)
