#!/usr/bin/env python3
"""A SIL controller client (numpy only): runs an exported controller against `harness sil`.

    harness export-controller RUN --case MOMS:24:collocated --out ctrl.json
    harness sil RUN --case MOMS:24:collocated --controller-cmd "python3 examples/sil_client.py ctrl.json"

Usage: sil_client.py CONTROLLER.json [ADDRESS]; ADDRESS is unix:PATH or tcp:HOST:PORT (default:
$MOMS_SIL_ADDRESS, which `harness sil --controller-cmd` sets). Copy this file and replace `step`
with your own controller. The protocol (frames of little-endian u32 length, u8 type, protobuf body)
is in the README; the protobuf is encoded by hand here, so nothing beyond numpy is needed. Waiting
awake for up to SPIN_US saves a process wake-up per tick (tens of µs) at the price of a busy core.
"""
import json
import os
import select
import socket
import struct
import sys
import time

import numpy as np

PROTOCOL_VERSION = 1
HELLO, WELCOME, SENSOR, ACTUATOR, GOODBYE = 1, 2, 3, 4, 5
VARINT, FIXED64, LEN = 0, 1, 2  # protobuf wire types used by the protocol
SPIN_US = 2000  # poll this long for the next message before a blocking read ($MOMS_SIL_SPIN_US; 0: block at once)


def varint(n):
    out = bytearray()
    while True:
        b, n = n & 0x7F, n >> 7
        out.append(b | (0x80 if n else 0))
        if not n:
            return bytes(out)


def field(number, wire, payload):
    return varint(number << 3 | wire) + payload


def parse(body):
    """Protobuf body -> {field number: [values]}: ints for varints, bytes for the rest."""
    fields, i = {}, 0
    while i < len(body):
        key, i = read_varint(body, i)
        number, wire = key >> 3, key & 7
        if wire == VARINT:
            value, i = read_varint(body, i)
        elif wire == FIXED64:
            value, i = body[i:i + 8], i + 8
        elif wire == LEN:
            n, i = read_varint(body, i)
            value, i = body[i:i + n], i + n
        else:
            raise ValueError(f"unexpected wire type {wire}")
        fields.setdefault(number, []).append(value)
    return fields


def read_varint(buf, i):
    shift = result = 0
    while True:
        b = buf[i]
        result |= (b & 0x7F) << shift
        i, shift = i + 1, shift + 7
        if not b & 0x80:
            return result, i


def doubles(fields, number):
    """A packed (or unpacked) repeated double field as an array."""
    raw = fields.get(number, [])
    return np.frombuffer(raw[0] if len(raw) == 1 else b"".join(raw), dtype="<f8")


class Connection:
    def __init__(self, address):
        kind, _, where = address.partition(":")
        if kind == "unix":
            self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            self.sock.connect(where)
        else:
            host, _, port = where.rpartition(":")
            self.sock = socket.create_connection((host, int(port)))
            self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.buf = b""
        self.spin_s = float(os.environ.get("MOMS_SIL_SPIN_US", SPIN_US)) * 1e-6

    def send(self, kind, body):
        self.sock.sendall(struct.pack("<IB", len(body), kind) + body)

    def fill(self, need):
        """Until the buffer holds `need` bytes: poll for up to spin_s (no wake-up), then a blocking read."""
        while len(self.buf) < need:
            until = time.perf_counter() + self.spin_s
            while not select.select([self.sock], [], [], 0)[0] and time.perf_counter() < until:
                os.sched_yield()
            chunk = self.sock.recv(1 << 16)
            if not chunk:
                raise EOFError("the plant server closed the connection")
            self.buf += chunk

    def receive(self):
        self.fill(5)
        n, kind = struct.unpack_from("<IB", self.buf)
        self.fill(5 + n)
        body, self.buf = self.buf[5:5 + n], self.buf[5 + n:]
        return kind, parse(body)


def main():
    if len(sys.argv) < 2 or (len(sys.argv) < 3 and "MOMS_SIL_ADDRESS" not in os.environ):
        sys.exit("usage: sil_client.py CONTROLLER.json [ADDRESS] (ADDRESS or $MOMS_SIL_ADDRESS)")
    doc = json.load(open(sys.argv[1]))
    address = sys.argv[2] if len(sys.argv) > 2 else os.environ["MOMS_SIL_ADDRESS"]
    A, B, C, D = (np.array(doc[k], dtype=float) for k in "ABCD")
    conn = Connection(address)
    name = b"examples/sil_client.py"
    conn.send(HELLO, field(1, VARINT, varint(PROTOCOL_VERSION)) + field(2, LEN, varint(len(name)) + name))
    kind, w = conn.receive()
    if kind == GOODBYE:
        sys.exit(f"refused: {w.get(1, [b''])[0].decode()}")
    n_z, n_u = w.get(2, [0])[0], w.get(3, [0])[0]
    if (n_z, n_u) != (B.shape[1], C.shape[0]):
        sys.exit(f"the plant has n_z = {n_z}, n_u = {n_u}; {sys.argv[1]} is for {B.shape[1]}, {C.shape[0]}")
    x = doubles(w, 10) if 10 in w else np.zeros(A.shape[0])  # the controller state at tick 0
    if x.size != A.shape[0]:
        sys.exit(f"the plant's controller has {x.size} states, {sys.argv[1]} {A.shape[0]}: export the same case")
    u_key = field(2, LEN, varint(8 * n_u))  # the Actuator's u field: key and length, then the doubles
    while True:
        kind, m = conn.receive()
        t_in = time.perf_counter_ns()
        if kind == GOODBYE:
            ok = bool(m.get(3, [0])[0])
            print(f"sil_client: goodbye after {m.get(2, [0])[0]} ticks: {m.get(1, [b''])[0].decode()}", file=sys.stderr)
            sys.exit(0 if ok else 1)
        tick, z = m.get(1, [0])[0], doubles(m, 3)
        # --- the controller: x[k+1] = A x + B z, u = C x + D z (replace with yours) ---
        u = C @ x + D @ z
        x = A @ x + B @ z
        # ---
        body = (field(1, VARINT, varint(tick)) + u_key + u.astype("<f8").tobytes()
                + field(3, VARINT, varint(time.perf_counter_ns() - t_in)))
        conn.send(ACTUATOR, body)


if __name__ == "__main__":
    main()
