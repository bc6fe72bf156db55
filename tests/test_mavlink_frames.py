"""ENU <-> NED conversions of flight/mavlink_link.py: round trips and matrix identities."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flight.mavlink_link import (
    LinkError,
    enu_to_ned,
    euler_to_quat,
    load_signing_key,
    ned_to_enu,
    parse_link_spec,
    quat_enu_to_ned,
    quat_matrix,
    quat_ned_to_enu,
    quat_to_euler,
    yaw_enu_to_ned,
    yaw_ned_to_enu,
)

finite = st.floats(-1e3, 1e3, allow_nan=False)
vec3 = st.tuples(finite, finite, finite).map(np.array)
angle = st.floats(-math.pi, math.pi, allow_nan=False)
R_ENU_NED = np.array([[0.0, 1, 0], [1, 0, 0], [0, 0, -1]])
R_FLU_FRD = np.diag([1.0, -1, -1])


def _unit_quat(v):
    q = np.asarray(v, float)
    return q / np.linalg.norm(q)


quats = st.tuples(*[st.floats(-1, 1)] * 4).filter(
    lambda t: np.linalg.norm(t) > 0.1).map(_unit_quat)


@given(vec3)
def test_vector_round_trip(v):
    assert np.array_equal(ned_to_enu(enu_to_ned(v)), v)  # a swap and a sign flip: exact
    assert np.allclose(enu_to_ned(v), R_ENU_NED @ v)


@given(angle)
def test_yaw_round_trip_and_east_is_ninety_degrees(yaw):
    back = yaw_ned_to_enu(yaw_enu_to_ned(yaw))
    assert abs(math.remainder(back - yaw, 2 * math.pi)) < 1e-12
    # The heading's unit vector converts like a vector.
    h_enu = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    y_ned = yaw_enu_to_ned(yaw)
    assert np.allclose(enu_to_ned(h_enu), [math.cos(y_ned), math.sin(y_ned), 0.0], atol=1e-12)


@settings(max_examples=200)
@given(quats)
def test_quaternion_round_trip_and_matrix(q):
    q_ned = quat_enu_to_ned(q)
    back = quat_ned_to_enu(q_ned)
    # q and -q are the same attitude (the map fixes w >= 0).
    assert min(np.abs(back - q).max(), np.abs(back + q).max()) < 1e-12
    # R_ned (FRD->NED) = R_ENU_NED R_enu (FLU->ENU) R_FRD_FLU, to float rounding.
    assert np.allclose(quat_matrix(q_ned), R_ENU_NED @ quat_matrix(q) @ R_FLU_FRD, atol=1e-12)


@given(st.floats(-3.0, 3.0), st.floats(-1.5, 1.5), angle)
def test_euler_round_trip(roll, pitch, yaw):
    r, p, y = quat_to_euler(euler_to_quat(roll, pitch, yaw))
    # 1e-9 rad: asin near +-pi/2 loses digits (pitch limited to 1.5 rad).
    assert abs(math.remainder(r - roll, 2 * math.pi)) < 1e-9
    assert abs(p - pitch) < 1e-9
    assert abs(math.remainder(y - yaw, 2 * math.pi)) < 1e-9


def test_level_north_facing_vehicle():
    # ENU yaw pi/2 (facing north) is NED yaw 0, level: identity attitude in NED.
    q_enu = np.array([math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)])
    assert np.allclose(quat_enu_to_ned(q_enu), [1, 0, 0, 0], atol=1e-12)


@pytest.mark.parametrize("spec, device, baud", [
    ("mavlink://127.0.0.1:14540", "udpout:127.0.0.1:14540", None),
    ("udpin:0.0.0.0:14550", "udpin:0.0.0.0:14550", None),
    ("udpout:10.0.0.2:14555", "udpout:10.0.0.2:14555", None),
    ("tcp:127.0.0.1:5760", "tcp:127.0.0.1:5760", None),
    ("/dev/ttyUSB0:57600", "/dev/ttyUSB0", 57600),
])
def test_link_specs(spec, device, baud):
    assert parse_link_spec(spec) == (device, baud)


@pytest.mark.parametrize("bad", ["mavlink://nohost", "udp:1.2.3.4:5", "mavlink://h:99999", ""])
def test_bad_link_specs(bad):
    with pytest.raises(ValueError):
        parse_link_spec(bad)


def test_signing_key_file_and_passphrase(tmp_path):
    raw = bytes(range(32))
    (tmp_path / "k.bin").write_bytes(raw)
    assert load_signing_key(tmp_path / "k.bin") == raw
    (tmp_path / "k.txt").write_text("correct horse\n")
    import hashlib

    assert load_signing_key(tmp_path / "k.txt") == hashlib.sha256(b"correct horse").digest()
    with pytest.raises(LinkError):
        load_signing_key(tmp_path / "missing")
