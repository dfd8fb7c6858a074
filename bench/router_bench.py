"""How many messages per second one zenoh router forwards here, and the CPU it takes.

Three processes on loopback: a router (a router-mode zenoh session, scouting off), a
publisher and a subscriber, both zenoh clients of the router as the cells' daemons are
(tests/test_cells_routed.py). The publisher puts a 92-byte payload (the protobuf size of a
compensated WrenchSample of a running cell, without flags) as fast as it can for ``--seconds``, with
congestion control BLOCK so that nothing is dropped and the count is what the chain
sustains; the subscriber counts what arrives. Per run: delivered messages per second (the
subscriber's count over the put interval), the router's CPU over the same interval (ticks
of /proc/PID/stat), the CPU per message, and how busy the whole machine was. The median of
``--runs`` runs is printed as JSON.

The publisher and subscriber are Python (one core each at most): the figure is a lower
bound of the router's capacity whenever the router itself is below one core.

``--rate HZ`` paces the publisher instead, with the daemon's batching (no sample held back
to join a batch): the router's cost per message at the small batches a plant's cells send.

Usage: ``.venv/bin/python bench/router_bench.py [--runs 5] [--seconds 5] [--rate HZ]``
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import zenoh
from proc_stats import CLK_TCK, machine_busy_ticks, process_cpu_ticks

PAYLOAD = bytes(92)
KEY = "ftbridge/bench/wrench/compensated"


def _session(mode: str, endpoint: str, *, paced: bool = False) -> zenoh.Session:
    config = zenoh.Config()
    entries: dict[str, Any] = {
        "mode": mode,
        "scouting/multicast/enabled": False,
        "scouting/gossip/enabled": False,
    }
    if paced:  # as the daemon sends (ftbridge.daemon.runtime.zenoh_session.SAFE_DEFAULTS)
        entries["transport/link/tx/queue/batching/time_limit"] = 0
    if mode == "router":
        entries.update(
            {
                "listen/endpoints": [endpoint],
                "adminspace/enabled": True,
                "adminspace/permissions/read": True,
            }
        )
    else:
        entries.update({"connect/endpoints": [endpoint], "listen/endpoints": []})
    for path, value in entries.items():
        config.insert_json5(path, json.dumps(value))
    return zenoh.open(config)


def run_router() -> None:
    """Serve until stdin closes; print the bound endpoint first."""
    from ftbridge.daemon.runtime.zenoh_session import listen_locators

    session = _session("router", "tcp/127.0.0.1:0")
    print(listen_locators(session)[0], flush=True)
    sys.stdin.read()
    session.close()  # type: ignore[no-untyped-call]


def run_subscriber(endpoint: str) -> None:
    """Count samples; print the count whenever a line arrives on stdin, stop at EOF."""
    session = _session("client", endpoint)
    count = [0]
    lock = threading.Lock()

    def on_sample(_: zenoh.Sample) -> None:
        with lock:
            count[0] += 1

    subscriber = session.declare_subscriber(KEY, on_sample)
    print("ready", flush=True)
    for _ in sys.stdin:
        with lock:
            print(count[0], flush=True)
    subscriber.undeclare()  # type: ignore[no-untyped-call]
    session.close()  # type: ignore[no-untyped-call]


def run_publisher(endpoint: str, seconds: float, rate_hz: float) -> None:
    """Put for ``seconds`` once a subscriber matches, as fast as possible (``rate_hz`` 0) or
    paced at ``rate_hz`` with the daemon's batching (none held back); print the count."""
    session = _session("client", endpoint, paced=rate_hz > 0)
    # Any: the stubs type matching_status as a bool; it is a MatchingStatus object.
    publisher: Any = session.declare_publisher(
        KEY, congestion_control=zenoh.CongestionControl.BLOCK
    )
    while not publisher.matching_status.matching:
        time.sleep(0.01)
    print("start", flush=True)
    sent, start = 0, time.monotonic()
    end = start + seconds
    while (now := time.monotonic()) < end:
        if rate_hz > 0:
            # The samples due by now (a busy wait: sleeps are too coarse at these rates).
            due = int((now - start) * rate_hz)
            for _ in range(due - sent):
                publisher.put(PAYLOAD)
            sent = max(sent, due)
            continue
        for _ in range(100):
            publisher.put(PAYLOAD)
        sent += 100
    print(sent, flush=True)
    publisher.undeclare()
    session.close()  # type: ignore[no-untyped-call]


def _child(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, __file__, *args],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )


def _line(process: subprocess.Popen[str]) -> str:
    assert process.stdout is not None
    return process.stdout.readline().strip()


def one_run(seconds: float, rate_hz: float) -> dict[str, float]:
    """One router, one publisher, one subscriber: what went through and what it cost."""
    router = _child("--role", "router")
    endpoint = _line(router)
    subscriber = _child("--role", "subscriber", "--endpoint", endpoint)
    assert _line(subscriber) == "ready"
    publisher = _child(
        "--role",
        "publisher",
        "--endpoint",
        endpoint,
        "--seconds",
        str(seconds),
        "--rate",
        str(rate_hz),
    )
    try:
        assert _line(publisher) == "start"
        ticks0, wall0, machine0 = (
            process_cpu_ticks(router.pid),
            time.monotonic(),
            machine_busy_ticks(),
        )
        assert subscriber.stdin is not None
        subscriber.stdin.write("\n")
        subscriber.stdin.flush()
        received0 = int(_line(subscriber))
        sent = int(_line(publisher))
        time.sleep(0.2)  # the last batches in flight
        subscriber.stdin.write("\n")
        subscriber.stdin.flush()
        received = int(_line(subscriber)) - received0
        ticks1, wall1, machine1 = (
            process_cpu_ticks(router.pid),
            time.monotonic(),
            machine_busy_ticks(),
        )
    finally:
        for process in (publisher, subscriber, router):
            assert process.stdin is not None
            process.stdin.close()
            process.wait(timeout=30)
    interval = wall1 - wall0
    router_cpu_s = (ticks1 - ticks0) / CLK_TCK
    return {
        "sent": sent,
        "received": received,
        "messages_per_s": received / interval,
        "router_cpu_percent_of_core": 100 * router_cpu_s / interval,
        "router_cpu_us_per_message": 1e6 * router_cpu_s / max(received, 1),
        "machine_busy_percent": 100 * (machine1[0] - machine0[0]) / (machine1[1] - machine0[1]),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--role", choices=("router", "subscriber", "publisher"))
    parser.add_argument("--endpoint")
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument(
        "--rate", type=float, default=0.0, help="messages per second offered (0: flat out)"
    )
    parser.add_argument("--out", type=Path, help="also write the result here (JSON)")
    args = parser.parse_args()
    if args.role == "router":
        return run_router()
    if args.role == "subscriber":
        return run_subscriber(args.endpoint)
    if args.role == "publisher":
        return run_publisher(args.endpoint, args.seconds, args.rate)
    runs = [one_run(args.seconds, args.rate) for _ in range(args.runs)]
    result = {
        "date": time.strftime("%Y-%m-%d", time.gmtime()),
        "offered_rate_hz": args.rate or "flat out",
        "runs": runs,
        "median": {key: statistics.median(run[key] for run in runs) for key in runs[0]},
    }
    text = json.dumps(result, indent=2)
    print(text)
    if args.out is not None:
        args.out.write_text(text + "\n")
    return None


if __name__ == "__main__":
    main()
