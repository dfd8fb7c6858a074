"""A zenoh subscriber process that notes when each compensated wrench arrives.

Usage::

    python bench/latency_subscriber.py ENDPOINT SECONDS OUT.npz [CONFIG_TOML]

The callback does the least it can -- one ``time.monotonic_ns()`` and one append of the
payload bytes -- so the receive time is not delayed by decoding; the protobuf payloads are
decoded after ``SECONDS``. ``OUT.npz`` holds, one entry per sample received on
``ftbridge/*/wrench/compensated``: ``receive_ns`` (CLOCK_MONOTONIC), ``sensor_seq``,
``seq``, ``t_ns``, ``force`` (N, 3), ``torque`` (N, 3) and ``stale`` (the ``pose_stale``
flag), plus ``window_ns`` (when listening began and ended) and ``status`` (the daemon's
last ``status`` message as JSON, for its own counters). ``CONFIG_TOML``, text in the form
of the daemon's configuration: its ``[zenoh]`` table, if any, applies to this session too.
"""

from __future__ import annotations

import json
import sys
import threading
import time
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from ftbridge.daemon.runtime.zenoh_session import open_session
from ftbridge.daemon.wire.json_codec import to_object
from ftbridge.daemon.wire.messages import Flag, Status, WrenchSample, decode_protobuf


def main(endpoint: str, seconds: float, out: Path, zenoh_table: dict[str, Any]) -> int:
    receive_ns: list[int] = []
    payloads: list[bytes] = []
    last_status: list[bytes] = []
    lock = threading.Lock()
    clock = time.monotonic_ns

    def on_wrench(sample: Any) -> None:
        now = clock()
        data = sample.payload.to_bytes()
        with lock:
            receive_ns.append(now)
            payloads.append(data)

    def on_status(sample: Any) -> None:
        last_status[:] = [sample.payload.to_bytes()]

    session = open_session(
        {"connect": {"endpoints": [endpoint]}, "listen": {"endpoints": []}, **zenoh_table}
    )
    try:
        wrench = session.declare_subscriber("ftbridge/*/wrench/compensated", on_wrench)
        status = session.declare_subscriber("ftbridge/*/status", on_status)
        start = clock()
        print("listening", flush=True)
        time.sleep(seconds)
        end = clock()
        wrench.undeclare()  # type: ignore[no-untyped-call]
        status.undeclare()  # type: ignore[no-untyped-call]
    finally:
        session.close()  # type: ignore[no-untyped-call]
    with lock:
        samples = [decode_protobuf(WrenchSample, p) for p in payloads]
        times = np.asarray(receive_ns, dtype=np.int64)
    status_doc = to_object(decode_protobuf(Status, last_status[0])) if last_status else {}
    np.savez(
        out,
        receive_ns=times,
        sensor_seq=np.asarray([s.sensor_seq for s in samples], dtype=np.int64),
        seq=np.asarray([s.seq for s in samples], dtype=np.int64),
        t_ns=np.asarray([s.t_ns for s in samples], dtype=np.int64),
        force=np.asarray([s.force for s in samples], dtype=np.float64).reshape(-1, 3),
        torque=np.asarray([s.torque for s in samples], dtype=np.float64).reshape(-1, 3),
        stale=np.asarray([Flag.POSE_STALE in s.flags for s in samples], dtype=bool),
        window_ns=np.asarray([start, end], dtype=np.int64),
        status=np.asarray(json.dumps(status_doc, default=str)),
    )
    print(f"received {len(samples)} samples", flush=True)
    return 0


if __name__ == "__main__":
    if len(sys.argv) not in (4, 5):
        sys.exit(__doc__)
    table = tomllib.loads(sys.argv[4]).get("zenoh", {}) if len(sys.argv) == 5 else {}
    raise SystemExit(main(sys.argv[1], float(sys.argv[2]), Path(sys.argv[3]), table))
