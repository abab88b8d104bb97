"""A SIL client that misbehaves on purpose at one tick (for tests/harness/sil/test_sil.py).

Usage: sil_fault_client.py CONTROLLER.json FAULT TICK [ADDRESS]. Until TICK it runs the exported
controller correctly; at TICK it does FAULT (``FAULTS``). ``version`` sends a Hello of another
protocol version and prints the refusal it receives. ``nudge=DELTA`` is no fault: u[0] of TICK is
sent DELTA (N) larger, every other u exactly as numpy computes it (a run one rounding away from
``harness simulate``'s).
"""

from __future__ import annotations

import json
import os
import socket
import sys
import time

import numpy as np

from harness.sil import protocol as pb

FAULTS = ("eof", "hang", "malformed", "unknown_type", "huge_frame", "dims", "tick", "nan", "inf", "goodbye",
          "version", "nudge=DELTA")
#: The protocol version a "version" client claims.
WRONG_VERSION = 99


def read(sock: socket.socket, buf: bytearray) -> tuple[int, bytes]:
    while True:
        if len(buf) >= pb.HEADER.size:
            n, kind = pb.HEADER.unpack_from(buf)
            if len(buf) >= pb.HEADER.size + n:
                body = bytes(buf[pb.HEADER.size:pb.HEADER.size + n])
                del buf[:pb.HEADER.size + n]
                return kind, body
        chunk = sock.recv(65536)
        if not chunk:
            sys.exit(0)
        buf += chunk


def main() -> None:
    doc, fault, at = json.load(open(sys.argv[1])), sys.argv[2], int(sys.argv[3])
    address = sys.argv[4] if len(sys.argv) > 4 else os.environ["MOMS_SIL_ADDRESS"]
    a, b, c, d = (np.array(doc[k]) for k in "ABCD")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.connect(address.removeprefix("unix:"))
    buf = bytearray()
    version = WRONG_VERSION if fault == "version" else pb.PROTOCOL_VERSION
    sock.sendall(pb.encode(pb.Hello(protocol_version=version, client_name=f"fault:{fault}")))
    kind, body = read(sock, buf)
    if kind == pb.GOODBYE:
        print(f"refused: {pb.Goodbye.FromString(body).reason}", file=sys.stderr)
        sys.exit(1)
    x = np.array(pb.Welcome.FromString(body).controller_x0)
    while True:
        kind, body = read(sock, buf)
        if kind == pb.GOODBYE:
            sys.exit(0)
        s = pb.Sensor.FromString(body)
        z = np.array(s.z)
        u = c @ x + d @ z
        x = a @ x + b @ z
        tick = s.tick
        if tick == at:
            if fault == "eof":
                sock.close()
                sys.exit(0)
            if fault == "hang":
                time.sleep(3600)
            if fault == "malformed":
                sock.sendall(pb.frame(pb.ACTUATOR, b"\x0a\xff\xff\xff"))
                continue
            if fault == "unknown_type":
                sock.sendall(pb.frame(9, b""))
                continue
            if fault == "huge_frame":
                sock.sendall(pb.HEADER.pack(1 << 30, pb.ACTUATOR))
                continue
            if fault == "goodbye":
                sock.sendall(pb.encode(pb.Goodbye(reason="operator stop")))
                continue
            if fault.startswith("nudge="):
                u[0] += float(fault.removeprefix("nudge="))
            u = {"dims": np.append(u, 0.0), "nan": np.where(np.arange(u.size) == 1, np.nan, u),
                 "inf": np.where(np.arange(u.size) == 0, np.inf, u)}.get(fault, u)
            tick = tick + 1 if fault == "tick" else tick
        sock.sendall(pb.encode(pb.Actuator(tick=tick, u=u, compute_ns=1)))


if __name__ == "__main__":
    main()
