"""The software-in-the-loop wire protocol: messages, framing, and what a client did wrong.

One definition of the messages (protobuf, proto3, package ``moms_harness.sil``, built at
runtime like ``harness.io.mcap_schema``'s) is used on the wire and in the MCAP record. Every
field is a scalar or a packed repeated double / a repeated string, so a client in any language
can encode and decode the messages by hand (``examples/sil_client.c`` does, with libc only).

Frame (both directions, on a byte stream: a Unix socket or TCP)::

    u32 body length L, little endian | u8 message type | L bytes: the protobuf message

Message types and fields (proto3: a field equal to its default, 0 / "" / empty, is absent):

=====  ==========  ====================  ===========================================================
type   name        direction             fields (number: type name)
=====  ==========  ====================  ===========================================================
1      Hello       client -> server      1: uint32 protocol_version, 2: string client_name
2      Welcome     server -> client      1: uint32 protocol_version, 2: uint32 n_z, 3: uint32 n_u,
                                         4: double period_s, 5: string sensor_names (repeated),
                                         6: string actuator_names (repeated), 7: string case,
                                         8: uint32 delay_ticks, 9: bool realtime,
                                         10: double controller_x0 (packed), 11: uint64 n_ticks,
                                         12: double deadline_s
3      Sensor      server -> client      1: uint64 tick, 2: double t_sim_s, 3: double z (packed)
4      Actuator    client -> server      1: uint64 tick, 2: double u (packed), 3: uint64 compute_ns
5      Goodbye     either                1: string reason, 2: uint64 ticks, 3: bool ok
=====  ==========  ====================  ===========================================================

Session: the client connects and sends Hello; the server answers Welcome (or, for another
protocol version, Goodbye with ok = false and the reason, and closes); then per tick k the
server sends Sensor{k, t_k, z_k} and the client answers Actuator{k, u_k, compute_ns} (compute_ns:
the client's own time from receiving the Sensor to sending the Actuator, ns); at the end the
server sends Goodbye{ok = true, ticks}. A client that wants to stop sends Goodbye; the server
ends the run as a fault. ``controller_x0`` is the controller's state at tick 0 (the closed-loop
stage's start, e.g. a stationary draw), in the coordinates of the exported controller.
"""

from __future__ import annotations

import math
import struct

import numpy as np
from google.protobuf import descriptor_pb2
from google.protobuf.message import DecodeError

from harness.io.mcap_schema import protobuf_messages

#: Version of the protocol above; a client of another version is refused.
PROTOCOL_VERSION = 1
#: Largest body accepted, bytes (a Welcome of a few hundred names and states is ~10 kB).
MAX_BODY_B = 1 << 20
#: Frame header: body length (u32, little endian) and message type (u8).
HEADER = struct.Struct("<IB")

HELLO, WELCOME, SENSOR, ACTUATOR, GOODBYE = 1, 2, 3, 4, 5
TYPE_NAMES = {HELLO: "Hello", WELCOME: "Welcome", SENSOR: "Sensor", ACTUATOR: "Actuator", GOODBYE: "Goodbye"}


class ControllerFault(Exception):
    """The external controller did something that ends the run; the message names what it did."""


class ProtocolRefused(ControllerFault):
    """The client speaks another protocol version (or never sent a Hello)."""


def _message_classes() -> dict[str, type]:
    """Build the ``moms_harness.sil`` messages, as the module docstring lists them."""
    fld = descriptor_pb2.FieldDescriptorProto
    rep, one = True, False
    layouts = {
        "Hello": [("protocol_version", fld.TYPE_UINT32, one), ("client_name", fld.TYPE_STRING, one)],
        "Welcome": [("protocol_version", fld.TYPE_UINT32, one), ("n_z", fld.TYPE_UINT32, one),
                    ("n_u", fld.TYPE_UINT32, one), ("period_s", fld.TYPE_DOUBLE, one),
                    ("sensor_names", fld.TYPE_STRING, rep), ("actuator_names", fld.TYPE_STRING, rep),
                    ("case", fld.TYPE_STRING, one), ("delay_ticks", fld.TYPE_UINT32, one),
                    ("realtime", fld.TYPE_BOOL, one), ("controller_x0", fld.TYPE_DOUBLE, rep),
                    ("n_ticks", fld.TYPE_UINT64, one), ("deadline_s", fld.TYPE_DOUBLE, one)],
        "Sensor": [("tick", fld.TYPE_UINT64, one), ("t_sim_s", fld.TYPE_DOUBLE, one), ("z", fld.TYPE_DOUBLE, rep)],
        "Actuator": [("tick", fld.TYPE_UINT64, one), ("u", fld.TYPE_DOUBLE, rep),
                     ("compute_ns", fld.TYPE_UINT64, one)],
        "Goodbye": [("reason", fld.TYPE_STRING, one), ("ticks", fld.TYPE_UINT64, one), ("ok", fld.TYPE_BOOL, one)],
    }
    return protobuf_messages("moms_harness/sil.proto", "moms_harness.sil", layouts)


_CLASSES = _message_classes()
Hello = _CLASSES["Hello"]
Welcome = _CLASSES["Welcome"]
Sensor = _CLASSES["Sensor"]
Actuator = _CLASSES["Actuator"]
Goodbye = _CLASSES["Goodbye"]
CLASS_OF_TYPE = {HELLO: Hello, WELCOME: Welcome, SENSOR: Sensor, ACTUATOR: Actuator, GOODBYE: Goodbye}
_TYPE_OF_CLASS = {cls: kind for kind, cls in CLASS_OF_TYPE.items()}


def frame(kind: int, body: bytes) -> bytes:
    """One frame: header (body length, type) and the serialized message.

    Parameters
    ----------
    kind : message type (``HELLO`` .. ``GOODBYE``).
    body : the serialized protobuf message.
    """
    return HEADER.pack(len(body), kind) + body


def encode(message) -> bytes:
    """The frame of a message object of one of the five classes.

    Parameters
    ----------
    message : a ``Hello``, ``Welcome``, ``Sensor``, ``Actuator`` or ``Goodbye``.
    """
    body = message.SerializeToString()
    return HEADER.pack(len(body), _TYPE_OF_CLASS[type(message)]) + body


def decode(kind: int, body: bytes, *, tick: int | None = None):
    """Parse a frame's body as its type's message.

    Parameters
    ----------
    kind : the frame's message type.
    body : its bytes.
    tick : the tick the server is at, for the fault message (None before the loop).

    Raises
    ------
    ControllerFault : unknown type or a body that is not that message.
    """
    where = f" at tick {tick}" if tick is not None else " during the handshake"
    cls = CLASS_OF_TYPE.get(kind)
    if cls is None:
        raise ControllerFault(f"the controller sent a malformed message{where}: unknown message type {kind} "
                              f"(valid: {', '.join(f'{k} {n}' for k, n in TYPE_NAMES.items())})")
    try:
        return cls.FromString(bytes(body))
    except DecodeError as exc:
        raise ControllerFault(f"the controller sent a malformed message{where}: {len(body)} bytes that are not a "
                              f"{TYPE_NAMES[kind]} message ({exc})") from exc


def check_actuator(msg, *, tick: int, n_u: int) -> np.ndarray:
    """The u of an Actuator message, after checking it answers ``tick`` with n_u finite values.

    Parameters
    ----------
    msg : a decoded ``Actuator``.
    tick : the tick whose Sensor it must answer.
    n_u : the number of actuators.

    Returns
    -------
    (n_u,) array of float, N.

    Raises
    ------
    ControllerFault : wrong tick, wrong length, or a NaN / inf.
    """
    if msg.tick != tick:
        raise ControllerFault(f"the controller answered the Sensor of tick {tick} with an Actuator for tick "
                              f"{msg.tick} (wrong tick number)")
    u = list(msg.u)
    if len(u) != n_u:
        raise ControllerFault(f"the controller sent {len(u)} actuator values at tick {tick}; the plant has {n_u} "
                              "actuators (wrong dimensions)")
    if not all(map(math.isfinite, u)):
        i = next(i for i, x in enumerate(u) if not math.isfinite(x))
        raise ControllerFault(f"the controller sent a non-finite actuator value at tick {tick}: u[{i}] = "
                              f"{_fmt(u[i])}")
    return np.array(u)


def varint(n: int) -> bytes:
    """Protobuf base-128 varint of a non-negative int (least significant group first).

    Parameters
    ----------
    n : the value, >= 0.
    """
    if n < 0x80:
        return _BYTE[n]
    out = bytearray()
    while n >= 0x80:
        out.append(n & 0x7F | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


_BYTE = [bytes((i,)) for i in range(0x80)]
#: Keys (field number << 3 | wire type) of the per-tick messages' fields.
_TICK_KEY, _T_KEY, _Z_KEY = b"\x08", b"\x11", b"\x1a"  # Sensor: 1 varint, 2 fixed64, 3 length-delimited
_U_KEY, _COMPUTE_KEY = 0x12, 0x18  # Actuator: 2 length-delimited, 3 varint
_DOUBLE = struct.Struct("<d")
_ZERO_DOUBLE = bytes(8)


def sensor_frame(tick: int, t_s: float, z: np.ndarray) -> bytes:
    """The frame of ``Sensor{tick, t_sim_s, z}``, by hand: the same bytes as ``encode(Sensor(...))``.

    Per tick on the server's critical path: about a fifth of building and serializing the message
    object (proto3: a field equal to its default is left out, as the protobuf runtime does).

    Parameters
    ----------
    tick : k, >= 0.
    t_s : t_k, s.
    z : (n_z,) float64 measurement, m/s.
    """
    t = _DOUBLE.pack(t_s)
    body = ((_TICK_KEY + varint(tick) if tick else b"") + (_T_KEY + t if t != _ZERO_DOUBLE else b"")
            + (_Z_KEY + varint(8 * z.size) + z.astype("<f8", copy=False).tobytes() if z.size else b""))
    return HEADER.pack(len(body), SENSOR) + body


class ActuatorParser:
    """The fast path of the Actuator decode: the canonical serialization with n_u finite values.

    A body laid out as the protobuf runtime (and both example clients) write it -- field 1, then
    2 (packed, n_u doubles), then 3, each left out when it is its default -- is read with one
    ``struct`` unpack; anything else (another field order, unpacked doubles, unknown fields,
    another length, a NaN / inf) returns None, and the caller decodes it with ``decode`` and
    ``check_actuator``, which accept every valid encoding and name every fault.

    Parameters
    ----------
    n_u : the number of actuators.
    """

    def __init__(self, n_u: int) -> None:
        self._u_prefix = bytes((_U_KEY,)) + varint(8 * n_u)
        self._u = struct.Struct(f"<{n_u}d")
        self._n_u = n_u

    def __call__(self, body: bytes) -> tuple[int, tuple[float, ...], int] | None:
        """(tick, u, compute_ns) of a canonical body, else None (class docstring).

        Parameters
        ----------
        body : the frame's body.
        """
        i, end, tick, compute = 0, len(body), 0, 0
        if end and body[0] == 0x08:
            tick, i = _read_varint(body, 1)
        if not body.startswith(self._u_prefix, i) or i + len(self._u_prefix) + self._u.size > end:
            return None
        u = self._u.unpack_from(body, i + len(self._u_prefix))
        i += len(self._u_prefix) + self._u.size
        if i < end and body[i] == _COMPUTE_KEY:
            compute, i = _read_varint(body, i + 1)
        if i != end or not all(map(math.isfinite, u)):
            return None
        return tick, u, compute


def _read_varint(buf: bytes, i: int) -> tuple[int, int]:
    """(value, index after it) of the varint at ``buf[i]``; a truncated one reads past the end (-> no match)."""
    value = shift = 0
    while i < len(buf):
        b = buf[i]
        value |= (b & 0x7F) << shift
        i += 1
        if not b & 0x80:
            return value, i
        shift += 7
    return value, len(buf) + 1


def _fmt(x: float) -> str:
    return "nan" if math.isnan(x) else ("inf" if x > 0 else "-inf")
