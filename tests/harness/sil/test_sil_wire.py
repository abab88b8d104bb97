"""The SIL server's compiled wire code (``harness/sil/_wire.c``) against the protobuf runtime, for all inputs.

The oracle is the protobuf runtime itself: the Sensor frame must be its bytes, and the Actuator fast
path must either agree with its decode (tick, u, compute_ns, all finite, n_u values) or decline.
"""

from __future__ import annotations

import math
import socket
import time

import numpy as np
import pytest
from google.protobuf.message import DecodeError
from hypothesis import given, settings
from hypothesis import strategies as st

from harness.sil import _wire
from harness.sil import protocol as pb

UINT64 = st.integers(min_value=0, max_value=2 ** 64 - 1)
ANY_DOUBLE = st.floats(allow_nan=True, allow_infinity=True)
#: Longest spin the tests wait for nothing to come, ns.
SPIN_NS = 2_000_000


@settings(max_examples=300, deadline=None)
@given(tick=UINT64, t_s=ANY_DOUBLE, z=st.lists(ANY_DOUBLE, max_size=40))
def test_the_sensor_frame_is_the_protobuf_runtimes(tick, t_s, z):
    arr = np.array(z, dtype=float)
    assert pb.sensor_frame(tick, t_s, arr) == pb.encode(pb.Sensor(tick=tick, t_sim_s=t_s, z=arr.tolist()))


def test_the_sensor_frame_keeps_minus_zero_and_refuses_other_dtypes():
    """-0.0 is not the default (its bits are not zero), as protobuf has it; a float32 z is refused, not cast."""
    assert pb.sensor_frame(0, -0.0, np.zeros(0)) == pb.encode(pb.Sensor(t_sim_s=-0.0))
    with pytest.raises(TypeError, match="float64"):
        pb.sensor_frame(1, 0.0, np.zeros(3, dtype=np.float32))


def _protobuf_reading(body: bytes, n_u: int):
    """(tick, u, compute_ns) as the runtime decodes it, if the body is a valid answer of n_u finite values."""
    try:
        msg = pb.Actuator.FromString(body)
    except DecodeError:
        return None
    u = list(msg.u)
    if len(u) != n_u or not all(map(math.isfinite, u)):
        return None
    return msg.tick, u, msg.compute_ns


@settings(max_examples=300, deadline=None)
@given(tick=UINT64, u=st.lists(ANY_DOUBLE, max_size=6), compute=UINT64, n_u=st.integers(1, 6))
def test_the_actuator_fast_path_reads_every_canonical_body(tick, u, compute, n_u):
    body = pb.Actuator(tick=tick, u=u, compute_ns=compute).SerializeToString()
    got = pb.ActuatorParser(n_u)(body)
    want = _protobuf_reading(body, n_u)
    if want is None:
        assert got is None
    else:
        assert (got[0], got[1].tolist(), got[2]) == want


@settings(max_examples=500, deadline=None)
@given(body=st.binary(max_size=64), n_u=st.integers(1, 3))
def test_the_actuator_fast_path_never_disagrees_with_protobuf(body, n_u):
    """On arbitrary bytes the fast path either declines or reads what the runtime reads."""
    got = pb.ActuatorParser(n_u)(body)
    if got is not None:
        assert (got[0], got[1].tolist(), got[2]) == _protobuf_reading(body, n_u)


def test_the_fast_path_declines_a_varint_over_64_bits():
    over = bytes([0x08]) + bytes([0xFF] * 9) + bytes([0x02]) + bytes([0x12, 8]) + np.array([1.0]).tobytes()
    assert pb.ActuatorParser(1)(over) is None


def test_spin_read_appends_what_came_and_tells_nothing_from_end_of_stream():
    a, b = socket.socketpair()
    try:
        buf = bytearray(b"kept")
        start = time.monotonic_ns()
        assert pb.spin_read(a.fileno(), buf, SPIN_NS, 1 << 16) == -1 and buf == b"kept"
        assert time.monotonic_ns() - start >= SPIN_NS  # it waited the whole spin
        b.sendall(b"abc")
        assert pb.spin_read(a.fileno(), buf, SPIN_NS, 2) == 2 and buf == b"keptab"  # at most max_b
        assert pb.spin_read(a.fileno(), buf, SPIN_NS, 1 << 16) == 1 and buf == b"keptabc"
        b.close()
        assert pb.spin_read(a.fileno(), buf, SPIN_NS, 1 << 16) == 0 and buf == b"keptabc"
    finally:
        a.close()
        b.close()


def test_spin_read_raises_on_a_descriptor_that_is_no_socket():
    with pytest.raises(OSError):
        _wire.spin_read(-1, bytearray(), 0, 16)
