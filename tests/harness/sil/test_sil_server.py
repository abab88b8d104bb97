"""The SIL session without MuJoCo: real-time misses (hold / zero), late answers, the delay, framing faults.

A client thread on the other end of a ``socket.socketpair`` answers each Sensor as told; the
session is driven tick by tick as the MuJoCo loop drives it (send, applied, stepped). The deadline
is generous (0.2 s) and the late answer is held back by a barrier, not by a timing race: a miss here
is decided by the protocol, not by the machine's load.
"""

from __future__ import annotations

import socket
import threading

import numpy as np
import pytest

from harness.sil import protocol as pb
from harness.sil import server
from sil_fault_client import read  # the test client's frame reader

N_U = 2
DEADLINE_S = 0.2


def client(sock: socket.socket, late_tick: int, release: threading.Event, ticks: int) -> None:
    """Answers u = [tick, -tick]; the answer to ``late_tick`` only after ``release`` is set."""
    buf = bytearray()
    for _ in range(ticks):
        kind, body = read(sock, buf)
        tick = pb.Sensor.FromString(body).tick
        if tick == late_tick:
            release.wait(10)
        sock.sendall(pb.encode(pb.Actuator(tick=tick, u=[float(tick), -float(tick)], compute_ns=5)))


def session(policy: str, delay: int, *, late_tick: int, ticks: int = 4):
    a, b = socket.socketpair()
    release = threading.Event()
    t = threading.Thread(target=client, args=(b, late_tick, release, ticks), daemon=True)
    t.start()
    settings = server.SessionSettings(realtime=True, delay_ticks=delay, deadline_s=DEADLINE_S, miss_policy=policy)
    s = server.SilSession(a, server.FrameReader(a, cancel=None), settings, n_u=N_U, n_ticks=ticks, period_s=1e-3,
                          held0=np.full(N_U, 7.0))
    return s, release, (a, b, t)


@pytest.mark.parametrize("policy, expected", [("hold", [1.0, -1.0]), ("zero", [0.0, 0.0])])
def test_a_late_answer_is_a_miss_and_the_policy_applies(policy, expected):
    s, release, (a, b, t) = session(policy, 0, late_tick=2)
    applied = []
    for k in range(4):
        s.send(k, k * 1e-3, np.zeros(1))
        applied.append(s.applied(k).copy())
        if k == 2:
            release.set()  # the answer to tick 2 arrives after its deadline, during tick 3
        s.stepped(k)
    np.testing.assert_array_equal(applied[2], expected)
    np.testing.assert_array_equal(applied[3], [3.0, -3.0])  # the late answer to 2 was discarded, 3's applied
    assert s.log.missed.tolist() == [False, False, True, False] and s.log.late_discarded == 1
    summary = server.summarize(s, period_s=1e-3)
    assert summary.misses == 1 and summary.answered == 3
    a.close(), b.close(), t.join(5)


def test_with_the_delay_the_answer_applies_one_tick_later():
    s, release, (a, b, t) = session("hold", 1, late_tick=-1)
    release.set()
    applied = []
    for k in range(4):
        s.send(k, k * 1e-3, np.zeros(1))
        applied.append(s.applied(k).copy())
        s.stepped(k)
    np.testing.assert_array_equal(np.array(applied), [[7.0, 7.0], [0.0, -0.0], [1.0, -1.0], [2.0, -2.0]])
    a.close(), b.close(), t.join(5)


def test_a_frame_cut_by_eof_is_named():
    a, b = socket.socketpair()
    b.sendall(pb.HEADER.pack(100, pb.ACTUATOR) + b"\x08")
    b.close()
    with pytest.raises(pb.ControllerFault, match=r"closed the connection at tick 3 \(EOF\) in the middle of a message"):
        server.FrameReader(a, cancel=None).read(deadline=None, tick=3)
    a.close()


def test_protobuf_wire_format_is_the_documented_one():
    """The hand encoding of the README (tag, varint, packed little-endian doubles) is what protobuf writes."""
    body = pb.Actuator(tick=300, u=[1.5, -2.0], compute_ns=7).SerializeToString()
    packed = np.array([1.5, -2.0], "<f8").tobytes()
    assert body == bytes([0x08, 0xAC, 0x02, 0x12, 16]) + packed + bytes([0x18, 7])
    assert pb.frame(pb.ACTUATOR, body)[:5] == len(body).to_bytes(4, "little") + bytes([pb.ACTUATOR])


def test_the_actuator_fast_path_reads_the_canonical_body_and_leaves_the_rest_to_protobuf():
    parse = pb.ActuatorParser(2)
    for tick, compute in ((0, 0), (5, 0), (300, 7), (2 ** 33, 10 ** 9)):
        body = pb.Actuator(tick=tick, u=[1.5, -2.0], compute_ns=compute).SerializeToString()
        got = parse(body)
        assert (got[0], got[1].tolist(), got[2]) == (tick, [1.5, -2.0], compute)
    canonical = pb.Actuator(tick=300, u=[1.5, -2.0], compute_ns=7).SerializeToString()
    unpacked = bytes([0x08, 0xAC, 0x02]) + b"".join(bytes([0x11]) + np.array([x], "<f8").tobytes() for x in (1.5, -2.0))
    reordered = bytes([0x18, 7]) + canonical[:-2]
    others = {"unpacked doubles": unpacked, "another field order": reordered, "an unknown field": canonical + b"\x20\x01",
              "cut short": canonical[:-1], "three values": pb.Actuator(tick=3, u=[1.0, 2.0, 3.0]).SerializeToString(),
              "a NaN": pb.Actuator(tick=3, u=[1.0, np.nan]).SerializeToString(), "empty": b""}
    for why, body in others.items():
        assert parse(body) is None, why
    for body in (unpacked, reordered):  # valid protobuf all the same: the session's full decode accepts it
        np.testing.assert_array_equal(pb.check_actuator(pb.decode(pb.ACTUATOR, body), tick=300, n_u=2), [1.5, -2.0])


def test_a_valid_but_non_canonical_answer_is_applied():
    """The session's fast path falls back to the full decode: an Actuator with unpacked doubles is applied."""
    a, b = socket.socketpair()
    s = server.SilSession(a, server.FrameReader(a, cancel=None), server.SessionSettings(), n_u=N_U, n_ticks=1,
                          period_s=1e-3, held0=np.zeros(0))
    s.send(0, 0.0, np.zeros(1))
    body = b"".join(bytes([0x11]) + np.array([x], "<f8").tobytes() for x in (4.0, -5.0)) + bytes([0x18, 9])
    b.sendall(pb.frame(pb.ACTUATOR, body))
    np.testing.assert_array_equal(s.applied(0), [4.0, -5.0])
    assert s.log.compute_ns[0] == 9 and s.log.received[0][2] == body
    a.close(), b.close()
