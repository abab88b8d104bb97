"""The plant side of a SIL session: socket, handshake, one Sensor / Actuator exchange per tick, pacing.

``SilSession`` is a ``harness.sim.closed_loop.ExternalController``: the MuJoCo loop hands it z_k
and applies what it returns, so the loop, its noise, its recording and its statistics are the
closed-loop stage's own.

Lockstep (default): the simulator owns the clock; each tick waits for the Actuator message (up to
``tick_timeout_s``, then the client is taken to hang). Deterministic: the run is the in-process
loop with u computed elsewhere.

Real time: tick k is sent at wall time t0 + k period (sleeping until then; a tick already late is
sent at once), and its Actuator must arrive within ``deadline_s`` of the send. A late one is a
*miss*: the previous applied u is held (``miss_policy = "hold"``) or zero is applied (``"zero"``);
the late message is discarded when it arrives. Round-trip latency (send to receipt), the client's
own ``compute_ns`` and misses are kept per tick (``TickLog``).

Delay (``delay_ticks = 1``): the u answering z_k is applied over tick k + 1; tick k applies the one
received before (at tick 0: ``held0``). The Actuator of tick k is awaited after tick k's physics
(in real time the controller then has until just before the next tick: the physics and the
controller's computation overlap, as on a real target).
"""

from __future__ import annotations

import math
import os
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from harness.cancel import CancelToken
from harness.sil import protocol as pb

#: What a missed deadline applies (``--on-miss``).
MISS_POLICIES = ("hold", "zero")
#: Lockstep: seconds without an Actuator message before the client is taken to hang.
DEFAULT_TICK_TIMEOUT_S = 10.0
#: Seconds to wait for the client to connect and say Hello.
DEFAULT_CONNECT_TIMEOUT_S = 30.0
#: Real time: deadline after the Sensor send, as a fraction of the period, without / with the delay
#: (without: the physics of the tick must fit in the rest of the period; with: the controller has
#: until the next tick, less a margin for the send).
DEFAULT_DEADLINE_FRACTION = {0: 0.5, 1: 0.9}
#: Longest single wait on the socket, s: Ctrl-C (the cancel token) is seen within this.
POLL_S = 0.2
#: Nanoseconds to poll for an answer without sleeping before a blocking wait (``FrameReader``).
SPIN_NS = 200_000
#: Receive buffer per recv call, bytes.
RECV_B = 1 << 16


@dataclass(frozen=True)
class Address:
    """Where the server listens: a Unix socket path, or a TCP host and port."""

    kind: str
    path: str = ""
    host: str = ""
    port: int = 0

    def __str__(self) -> str:
        return f"unix:{self.path}" if self.kind == "unix" else f"tcp:{self.host}:{self.port}"


def parse_tcp(text: str) -> Address:
    """``HOST:PORT`` -> Address; ValueError naming the value otherwise.

    Parameters
    ----------
    text : e.g. ``"127.0.0.1:5555"`` (port 0: any free port).
    """
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"--tcp {text!r}: must be HOST:PORT with a port in 0..65535, e.g. 127.0.0.1:5555")
    return Address(kind="tcp", host=host, port=int(port))


class Listener:
    """A listening socket; the Unix socket file is this server's own and removed on close.

    Parameters
    ----------
    address : where to listen; a Unix path that exists is refused (never replaced).
    """

    def __init__(self, address: Address) -> None:
        if address.kind == "unix":
            if os.path.lexists(address.path):
                raise FileExistsError(f"--socket {address.path!r} exists; give a path that does not "
                                      "(the server creates the socket and removes it at the end)")
            self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            self.sock.bind(address.path)
            self._owned = address.path
            self.address = address
        else:
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.sock.bind((address.host, address.port))
            self._owned = None
            self.address = Address(kind="tcp", host=address.host, port=self.sock.getsockname()[1])
        self.sock.listen(1)

    def accept(self, *, timeout_s: float, alive: Callable[[], str | None], cancel: CancelToken | None
               ) -> socket.socket:
        """The client's connection.

        Parameters
        ----------
        timeout_s : give up after this many seconds (a ``ControllerFault``).
        alive : returns why the client can no longer connect (its process ended), else None.
        cancel : checked every ``POLL_S``.
        """
        end = time.monotonic() + timeout_s
        self.sock.settimeout(POLL_S)
        while True:
            try:
                conn, _ = self.sock.accept()
                break
            except TimeoutError:
                if cancel is not None:
                    cancel.check()
                why = alive()
                if why:
                    raise pb.ControllerFault(f"the controller {why} before connecting to {self.address}") from None
                if time.monotonic() > end:
                    raise pb.ControllerFault(f"no controller connected to {self.address} within {timeout_s:g} s") \
                        from None
        conn.settimeout(None)
        if self.address.kind == "tcp":
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return conn

    def close(self) -> None:
        """Close the socket and remove the Unix socket file this server bound."""
        self.sock.close()
        if self._owned is not None and os.path.exists(self._owned):
            os.unlink(self._owned)  # safe: the socket file this Listener bound (it refused an existing path)
            self._owned = None


class FrameReader:
    """Frames from a stream socket, with a deadline per read (no buffered-file state lost on a timeout).

    Parameters
    ----------
    sock : the connected socket.
    cancel : checked every ``POLL_S`` while waiting.
    """

    def __init__(self, sock: socket.socket, *, cancel: CancelToken | None) -> None:
        self._sock = sock
        self._buf = bytearray()
        self._cancel = cancel
        # the blocking reads wait at most POLL_S at a time (the cancel token); _spin polls with MSG_DONTWAIT
        sock.settimeout(POLL_S)
        self._timeout: float | None = POLL_S
        self._fd = sock.fileno()

    def _spin(self, buf: bytearray) -> bool:
        """Poll the socket without sleeping for up to ``SPIN_NS`` (yielding the core between polls, in C:
        ``harness/sil/_wire.c``); True if bytes came. An answer usually comes within tens of µs: waiting
        for it awake saves the sleep and the wake-up, ~10-30 µs per tick on this VM."""
        return pb.spin_read(self._fd, buf, SPIN_NS, RECV_B) > 0

    def read(self, *, deadline: float | None, tick: int | None) -> tuple[int, bytes] | None:
        """The next frame (type, body), or None if ``deadline`` (``time.monotonic``) passes first.

        Parameters
        ----------
        deadline : monotonic time, s; None waits indefinitely (still seeing the cancel token).
        tick : the current tick, for fault messages.

        Raises
        ------
        ControllerFault : the connection closed (EOF or reset), or a frame longer than ``MAX_BODY_B``.
        """
        buf = self._buf
        while True:
            if len(buf) >= pb.HEADER.size:
                n, kind = pb.HEADER.unpack_from(buf)
                if n > pb.MAX_BODY_B:
                    raise pb.ControllerFault(f"the controller sent a malformed message{_at(tick)}: a frame header "
                                             f"announcing {n} bytes (limit {pb.MAX_BODY_B})")
                if len(buf) >= pb.HEADER.size + n:
                    body = bytes(buf[pb.HEADER.size:pb.HEADER.size + n])
                    del buf[:pb.HEADER.size + n]
                    return kind, body
            if self._spin(buf):
                continue
            wait = POLL_S if deadline is None else min(POLL_S, deadline - time.monotonic())
            if wait <= 0:
                return None
            if wait != self._timeout:
                self._sock.settimeout(wait)
                self._timeout = wait
            try:
                chunk = self._sock.recv(RECV_B)
            except TimeoutError:
                if self._cancel is not None:
                    self._cancel.check()
                continue
            except (ConnectionResetError, BrokenPipeError) as exc:
                raise pb.ControllerFault(f"the controller closed the connection{_at(tick)} ({exc.strerror})") \
                    from None
            if not chunk:
                raise pb.ControllerFault(f"the controller closed the connection{_at(tick)} (EOF)"
                                         + (f" in the middle of a message ({len(buf)} bytes)" if buf else ""))
            buf += chunk


def _at(tick: int | None) -> str:
    return f" at tick {tick}" if tick is not None else " during the handshake"


class TickLog:
    """Per tick: monotonic send and receive times (ns), the client's compute_ns, misses.

    Parameters
    ----------
    n_ticks : ticks of the run.
    """

    def __init__(self, n_ticks: int) -> None:
        self.send_ns = np.zeros(n_ticks, dtype=np.int64)
        self.recv_ns = np.zeros(n_ticks, dtype=np.int64)  # receipt of the tick's answer, late or not; 0: none
        self.compute_ns = np.zeros(n_ticks, dtype=np.int64)
        self.missed = np.zeros(n_ticks, dtype=bool)
        self.ticks = 0
        self.late_discarded = 0
        #: Wire messages not yet recorded: (tick, monotonic ns, protobuf body), Sensors sent and
        #: Actuators received (late ones too), drained by the recording (``harness.sil.run``).
        self.sent: list[tuple[int, int, bytes]] = []
        self.received: list[tuple[int, int, bytes]] = []


@dataclass(frozen=True)
class SessionSettings:
    """How the server runs the session.

    Attributes
    ----------
    realtime : pace to the wall clock (else lockstep).
    delay_ticks : 0 or 1 (module docstring).
    deadline_s : real time: seconds after the Sensor send by which the Actuator must arrive.
    miss_policy : ``"hold"`` or ``"zero"``.
    tick_timeout_s : lockstep: seconds before a silent client is taken to hang.
    """

    realtime: bool = False
    delay_ticks: int = 0
    deadline_s: float = 0.0
    miss_policy: str = "hold"
    tick_timeout_s: float = DEFAULT_TICK_TIMEOUT_S


def handshake(sock: socket.socket, reader: FrameReader, welcome, *, timeout_s: float) -> str:
    """Read the client's Hello, refuse another protocol version, send the Welcome; the client's name.

    Parameters
    ----------
    sock : the connection.
    reader : its frame reader.
    welcome : the ``Welcome`` message to send.
    timeout_s : seconds to wait for the Hello.

    Raises
    ------
    ProtocolRefused : no Hello first, or another protocol version (the client is sent a Goodbye
        with ok = false and the reason first).
    """
    got = reader.read(deadline=time.monotonic() + timeout_s, tick=None)
    if got is None:
        raise pb.ProtocolRefused(f"the controller connected but sent no Hello within {timeout_s:g} s")
    kind, body = got
    if kind != pb.HELLO:
        reason = (f"the controller sent a {pb.TYPE_NAMES.get(kind, f'type-{kind}')} message first; the protocol "
                  "starts with Hello")
        _refuse(sock, reason)
        raise pb.ProtocolRefused(reason)
    hello = pb.decode(kind, body)
    if hello.protocol_version != pb.PROTOCOL_VERSION:
        reason = (f"the controller speaks protocol version {hello.protocol_version}; this server speaks version "
                  f"{pb.PROTOCOL_VERSION} (refused)")
        _refuse(sock, reason)
        raise pb.ProtocolRefused(reason)
    sock.sendall(pb.encode(welcome))
    return hello.client_name


def _refuse(sock: socket.socket, reason: str) -> None:
    try:
        sock.sendall(pb.encode(pb.Goodbye(reason=reason, ok=False)))
    except OSError:
        pass  # the client is gone already: the reason is still reported here


def goodbye(sock: socket.socket, *, reason: str, ticks: int, ok: bool) -> None:
    """Send the Goodbye (best effort: a client that is gone is not a second fault).

    Parameters
    ----------
    sock : the connection.
    reason : why the session ends.
    ticks : ticks run.
    ok : the run completed.
    """
    try:
        sock.sendall(pb.encode(pb.Goodbye(reason=reason, ticks=ticks, ok=ok)))
    except OSError:
        pass


class SilSession:
    """One connected client as the loop's ``ExternalController`` (module docstring).

    Parameters
    ----------
    sock : the connection, after the handshake.
    reader : its frame reader.
    settings : lockstep or real time, delay, deadline, miss policy, timeout.
    n_u : actuators; n_ticks : ticks of the run (burn-in included); period_s : T_c, s.
    held0 : (n_u,) force held over tick 0 with the delay, N (the loop's initial state).
    """

    def __init__(self, sock: socket.socket, reader: FrameReader, settings: SessionSettings, *, n_u: int,
                 n_ticks: int, period_s: float, held0: np.ndarray) -> None:
        self._sock, self._reader, self._s = sock, reader, settings
        self._n_u, self._period = n_u, period_s
        self.log = TickLog(n_ticks)
        self._held = np.array(held0, dtype=float)
        self._last_applied = np.zeros(n_u) if settings.delay_ticks == 0 else self._held.copy()
        self._fast = pb.ActuatorParser(n_u)
        self._fd = sock.fileno()
        self._t0: float | None = None
        self.wall_start_ns = 0
        self.wall_end_ns = 0

    def send(self, tick: int, t_s: float, z: np.ndarray) -> None:
        """Send tick ``tick``'s Sensor (in real time, at its wall time).

        Parameters
        ----------
        tick : the tick number k.
        t_s : its simulated time t_k, s.
        z : (n_z,) measurement, m/s.
        """
        if self._t0 is None:
            self._t0 = time.monotonic()
            self.wall_start_ns = time.monotonic_ns()
        if self._s.realtime:
            wait = self._t0 + tick * self._period - time.monotonic()
            if wait > 0:
                time.sleep(wait)
        data = pb.sensor_frame(tick, t_s, z)
        self.log.send_ns[tick] = sent = time.monotonic_ns()
        try:
            try:  # one system call as a rule: the socket's timeout makes sendall poll before it sends
                n = os.write(self._fd, data)
            except BlockingIOError:
                n = 0
            if n < len(data):  # a full send buffer: wait for room as sendall does
                self._sock.sendall(data[n:])
        except (BrokenPipeError, ConnectionResetError) as exc:
            raise pb.ControllerFault(f"the controller closed the connection at tick {tick} ({exc.strerror})") \
                from None
        except TimeoutError:  # the socket's timeout is the last read's: only a full send buffer waits that long
            raise pb.ControllerFault(f"the controller stopped reading: its Sensor messages fill the socket at "
                                     f"tick {tick}") from None
        self.log.sent.append((tick, sent, data[pb.HEADER.size:]))  # after the send: while the client computes

    def applied(self, tick: int) -> np.ndarray:
        """The force over tick ``tick``: this tick's answer, or (delay) the one held from the last.

        Parameters
        ----------
        tick : the tick number k.

        Returns
        -------
        (n_u,) force, N.
        """
        if self._s.delay_ticks == 0:
            u = self._receive(tick)
        else:
            u = self._held
        self._last_applied = u
        return u

    def stepped(self, tick: int) -> None:
        """With the delay: receive tick ``tick``'s answer now, to apply over the next tick.

        Parameters
        ----------
        tick : the tick number k whose physics is done.
        """
        if self._s.delay_ticks:
            self._held = self._receive(tick)
        self.log.ticks = tick + 1
        self.wall_end_ns = time.monotonic_ns()

    def _receive(self, tick: int) -> np.ndarray:
        s = self._s
        if s.realtime:
            deadline = self.log.send_ns[tick] * 1e-9 + s.deadline_s
        else:
            deadline = time.monotonic() + s.tick_timeout_s
        while True:
            got = self._reader.read(deadline=deadline, tick=tick)
            if got is None:
                if not s.realtime:
                    raise pb.ControllerFault(f"the controller sent no Actuator message for tick {tick} within "
                                             f"{s.tick_timeout_s:g} s (it hangs)")
                self.log.missed[tick] = True
                return self._last_applied if s.miss_policy == "hold" else np.zeros(self._n_u)
            kind, body = got
            received = time.monotonic_ns()
            fast = self._fast(body) if kind == pb.ACTUATOR else None
            if fast is not None and fast[0] == tick:  # the usual answer: canonical, this tick's, finite
                self.log.received.append((tick, received, body))
                self.log.recv_ns[tick] = received
                self.log.compute_ns[tick] = fast[2]
                if not s.realtime or received * 1e-9 <= deadline:
                    return fast[1]
                return self._late(tick)
            if kind == pb.GOODBYE:
                bye = pb.decode(kind, body, tick=tick)
                raise pb.ControllerFault(f"the controller said goodbye at tick {tick}: {bye.reason or '(no reason)'}")
            if kind != pb.ACTUATOR:
                pb.decode(kind, body, tick=tick)  # an unknown type is reported as such
                raise pb.ControllerFault(f"the controller sent a malformed message at tick {tick}: a "
                                         f"{pb.TYPE_NAMES[kind]} message where an Actuator was expected")
            msg = pb.decode(kind, body, tick=tick)
            self.log.received.append((msg.tick, received, body))
            if s.realtime and msg.tick < tick and self.log.missed[msg.tick]:
                self.log.recv_ns[msg.tick] = received  # the answer to a tick already missed: discarded
                self.log.compute_ns[msg.tick] = msg.compute_ns
                self.log.late_discarded += 1
                continue
            u = pb.check_actuator(msg, tick=tick, n_u=self._n_u)
            self.log.recv_ns[tick] = received
            self.log.compute_ns[tick] = msg.compute_ns
            if s.realtime and received * 1e-9 > deadline:
                return self._late(tick)
            return u

    def _late(self, tick: int) -> np.ndarray:
        """An answer read only after its deadline: a miss all the same; the miss policy's force."""
        self.log.missed[tick] = True
        self.log.late_discarded += 1
        return self._last_applied if self._s.miss_policy == "hold" else np.zeros(self._n_u)


@dataclass(frozen=True)
class TimingSummary:
    """Latency and deadline statistics of a session (``summarize``).

    Attributes
    ----------
    ticks : ticks run; answered : ticks with an answer in time.
    round_trip_p50_us, round_trip_p99_us, round_trip_max_us : Sensor send to Actuator receipt, µs, over
        every answer received (late ones too).
    compute_p50_us, compute_p99_us, compute_max_us : the client's own compute_ns, µs.
    misses : deadline misses (real time; 0 in lockstep); late_discarded : late answers thrown away.
    wall_s : wall time of the loop, s; realtime_factor : simulated time / wall time.
    """

    ticks: int
    answered: int
    round_trip_p50_us: float
    round_trip_p99_us: float
    round_trip_max_us: float
    compute_p50_us: float
    compute_p99_us: float
    compute_max_us: float
    misses: int
    late_discarded: int
    wall_s: float
    realtime_factor: float


def summarize(session: SilSession, *, period_s: float) -> TimingSummary:
    """Percentiles of the session's round trips and compute times, misses, real-time factor.

    Parameters
    ----------
    session : a session that ran.
    period_s : controller period, s.
    """
    log = session.log
    n = log.ticks
    ok = log.recv_ns[:n] > 0
    rt = (log.recv_ns[:n][ok] - log.send_ns[:n][ok]) * 1e-3
    comp = log.compute_ns[:n][ok] * 1e-3

    def pct(a: np.ndarray, q: float) -> float:
        return float(np.percentile(a, q)) if a.size else math.nan

    wall = max((session.wall_end_ns - session.wall_start_ns) * 1e-9, 1e-12)
    return TimingSummary(ticks=n, answered=int((ok & ~log.missed[:n]).sum()), round_trip_p50_us=pct(rt, 50), round_trip_p99_us=pct(rt, 99),
                         round_trip_max_us=float(rt.max()) if rt.size else math.nan, compute_p50_us=pct(comp, 50),
                         compute_p99_us=pct(comp, 99), compute_max_us=float(comp.max()) if comp.size else math.nan,
                         misses=int(log.missed[:n].sum()), late_discarded=log.late_discarded, wall_s=wall,
                         realtime_factor=n * period_s / wall)
