"""The floor of the daemon's stack: the least a Python process must do per F/T sample.

``forward``: ask the Net F/T (``ftbridge sim``) for RDT records, and for each datagram
unpack the record, scale its six counts to N and N*m and ``put`` 56 bytes (the sequence
and six doubles) on one zenoh key. No clocks, no pose, no filter, no flags, no status: what
is left when the daemon's work is taken away, so the daemon's CPU can be stated as a
multiple of it, measured against the same sim in the same run (bench/e2e_bench.py,
``floor_cpu_pct``). ``count``: a subscriber of that key, so that the puts are routed to a
matched subscriber as the daemon's are; it prints how many samples it got.

Usage::

    python bench/floor_forwarder.py forward HOST RDT_PORT LISTEN_ENDPOINT SECONDS
    python bench/floor_forwarder.py count CONNECT_ENDPOINT SECONDS
"""

from __future__ import annotations

import socket
import struct
import sys
import time
from typing import Any

from ftbridge.daemon.runtime.zenoh_session import listen_locators, open_session
from ftbridge.drivers.netft_codec import COMMAND_HEADER, RDT_RECORD, RDT_REQUEST

KEY = "ftbridge-floor/wrench"
#: RDT command: start real-time streaming (``sample_count`` 0: until stopped).
START_REALTIME = 0x0002
STOP_STREAMING = 0x0000
#: The sim's counts per unit (its calibration pages say so; the floor does not read them).
COUNTS_PER_FORCE, COUNTS_PER_TORQUE = 1_000_000.0, 1_000_000.0
OUT = struct.Struct("<Q6d")  # 56 bytes


def start_rdt(host: str, port: int) -> socket.socket:
    """A socket the box at ``host:port`` streams real-time RDT records to (reads time out
    after 0.5 s)."""
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.settimeout(0.5)
    udp.connect((host, port))
    udp.send(RDT_REQUEST.pack(COMMAND_HEADER, START_REALTIME, 0))
    return udp


def stop_rdt(udp: socket.socket) -> None:
    """Tell the box to stop streaming, and close the socket."""
    udp.send(RDT_REQUEST.pack(COMMAND_HEADER, STOP_STREAMING, 0))
    udp.close()


def forward(host: str, port: int, listen: str, seconds: float) -> int:
    session = open_session({"listen": {"endpoints": [listen]}})
    publisher = session.declare_publisher(KEY)
    udp = start_rdt(host, port)
    print(f"forwarding on {listen_locators(session)[0]}", flush=True)
    end = time.monotonic() + seconds
    cpf, cpt = 1.0 / COUNTS_PER_FORCE, 1.0 / COUNTS_PER_TORQUE
    forwarded = 0
    try:
        while time.monotonic() < end:
            try:
                datagram = udp.recv(2048)
            except TimeoutError:
                continue
            _, ft_sequence, _, fx, fy, fz, tx, ty, tz = RDT_RECORD.unpack_from(datagram)
            publisher.put(
                OUT.pack(ft_sequence, fx * cpf, fy * cpf, fz * cpf, tx * cpt, ty * cpt, tz * cpt)
            )
            forwarded += 1
    finally:
        stop_rdt(udp)
        session.close()  # type: ignore[no-untyped-call]
    print(f"forwarded {forwarded}", flush=True)
    return 0


def count(connect: str, seconds: float) -> int:
    received = [0]

    def on_sample(sample: Any) -> None:
        received[0] += 1

    session = open_session({"connect": {"endpoints": [connect]}, "listen": {"endpoints": []}})
    session.declare_subscriber(KEY, on_sample)
    print("listening", flush=True)
    time.sleep(seconds)
    session.close()  # type: ignore[no-untyped-call]
    print(f"received {received[0]}", flush=True)
    return 0


if __name__ == "__main__":
    role, *rest = sys.argv[1:]
    if role == "forward":
        raise SystemExit(forward(rest[0], int(rest[1]), rest[2], float(rest[3])))
    raise SystemExit(count(rest[0], float(rest[1])))
