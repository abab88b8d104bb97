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

try:
    from harness.sil import _wire
except ImportError as exc:  # not built: reported with its fix
    raise ImportError("harness.sil._wire (the SIL server's compiled wire code) is missing: install the package "
                      "with `python3 -m pip install -e .` (it compiles harness/sil/_wire.c)") from exc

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


def sensor_frame(tick: int, t_s: float, z: np.ndarray) -> bytes:
    """The frame of ``Sensor{tick, t_sim_s, z}``: the same bytes as ``encode(Sensor(...))``.

    Built in C (``harness/sil/_wire.c``), on the server's per-tick critical path: 0.13-0.18 µs against
    1.6 µs for a hand encoding in Python and 2.1 µs for the message object (warm caches; right after
    mj_step, medians 2.0 µs against 5.6 µs for the hand encoding). Proto3: a field equal to its default
    is left out, as the protobuf runtime does.

    Parameters
    ----------
    tick : k, >= 0.
    t_s : t_k, s.
    z : (n_z,) C-contiguous float64 measurement, m/s.
    """
    return _wire.sensor_frame(tick, t_s, z)


def spin_read(fd: int, buf: bytearray, spin_ns: int, max_b: int) -> int:
    """Poll the socket ``fd`` without sleeping (``sched_yield`` between polls) for up to ``spin_ns``; append
    what came to ``buf`` (in C: ``harness/sil/_wire.c``).

    Parameters
    ----------
    fd : a connected stream socket's descriptor.
    buf : the receive buffer, appended to.
    spin_ns : longest poll, ns.
    max_b : most bytes to take, > 0 (at most 64 KiB are taken per call).

    Returns
    -------
    Bytes appended; 0 at end of stream; -1 if nothing came (or the connection was reset: the caller's
    blocking read reports it).
    """
    return _wire.spin_read(fd, buf, spin_ns, max_b)


class ActuatorParser:
    """The fast path of the Actuator decode: the canonical serialization with n_u finite values.

    A body laid out as the protobuf runtime (and both example clients) write it -- field 1, then
    2 (packed, n_u doubles), then 3, each left out when it is its default -- is read in C
    (``harness/sil/_wire.c``); anything else (another field order, unpacked doubles, unknown fields,
    another length, a NaN / inf) returns None, and the caller decodes it with ``decode`` and
    ``check_actuator``, which accept every valid encoding and name every fault.

    Parameters
    ----------
    n_u : the number of actuators.
    """

    def __init__(self, n_u: int) -> None:
        self._n_u = n_u

    def __call__(self, body: bytes) -> tuple[int, np.ndarray, int] | None:
        """(tick, u, compute_ns) of a canonical body, else None (class docstring).

        Parameters
        ----------
        body : the frame's body.

        Returns
        -------
        tick; u : (n_u,) a new float64 array, N; compute_ns : the client's compute time, ns.
        """
        u = np.empty(self._n_u)
        got = _wire.parse_actuator(body, u)
        return None if got is None else (got[0], u, got[1])


def _fmt(x: float) -> str:
    return "nan" if math.isnan(x) else ("inf" if x > 0 else "-inf")
