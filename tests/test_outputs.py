"""The zenoh outputs put a sample only for keys a subscriber matches (real sessions on
loopback)."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest
from message_builders import make

from ftbridge.daemon.runtime.outputs import ZenohOutputs
from ftbridge.daemon.runtime.zenoh_session import listen_locators, open_session
from ftbridge.daemon.wire.messages import PoseSource, WrenchSample, decode_protobuf


def wrench(seq: int) -> WrenchSample:
    return make(
        WrenchSample,
        seq,
        10 + seq,
        20 + seq,
        "sensor",
        (1.0, 2.0, 3.0),
        (0.1, 0.2, 0.3),
        PoseSource.NONE,
    )


def wait_until(condition: Callable[[], bool], timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


@pytest.fixture
def daemon() -> Iterator[Any]:
    """A session opened as the daemon opens its own, listening on a free loopback port."""
    session = open_session({}, "tcp/127.0.0.1:0")
    yield session
    session.close()  # type: ignore[no-untyped-call]


@pytest.fixture
def sessions(daemon: Any) -> Iterator[tuple[Any, Any]]:
    endpoint = listen_locators(daemon)[0]
    client = open_session({"connect": {"endpoints": [endpoint]}, "listen": {"endpoints": []}})
    yield daemon, client
    client.close()  # type: ignore[no-untyped-call]


def test_samples_go_out_only_while_a_subscriber_matches(sessions: tuple[Any, Any]) -> None:
    daemon, client = sessions
    outputs = ZenohOutputs(daemon, "c1", "protobuf")
    received: list[WrenchSample] = []
    lock = threading.Lock()

    def on_sample(sample: Any) -> None:
        with lock:
            received.append(decode_protobuf(WrenchSample, sample.payload.to_bytes()))

    try:
        outputs.publish("wrench/raw", wrench(0))  # nobody listens: not put
        assert not outputs.matched("wrench/raw")
        assert not outputs.matched("wrench/filtered")  # never published
        subscriber = client.declare_subscriber("ftbridge/c1/wrench/raw", on_sample)
        assert wait_until(lambda: outputs.matched("wrench/raw"))
        for seq in range(1, 6):
            outputs.publish("wrench/raw", wrench(seq))
        assert wait_until(lambda: len(received) == 5)
        assert [s.seq for s in received] == [1, 2, 3, 4, 5]
        outputs.publish("wrench/filtered", wrench(9))  # another key: no subscriber
        assert not outputs.matched("wrench/filtered")
        subscriber.undeclare()
        assert wait_until(lambda: not outputs.matched("wrench/raw"))
        assert outputs.publish_errors == 0
    finally:
        outputs.close()


#: A subscriber process whose callback never returns once the first sample arrived: its
#: session stops reading the link, as a hung control application's would.
STUCK_SUBSCRIBER = """
import sys, threading
from ftbridge.daemon.runtime.zenoh_session import open_session
session = open_session({"connect": {"endpoints": [sys.argv[1]]}, "listen": {"endpoints": []}})
def never_returns(sample):
    print("stuck", flush=True)
    threading.Event().wait()
session.declare_subscriber("ftbridge/c1/wrench/raw", never_returns)
print("subscribed", flush=True)
threading.Event().wait()
"""


def test_a_subscriber_that_stops_reading_never_blocks_publishing(daemon: Any) -> None:
    # The pipeline thread publishes; if a put waited for a reader, one hung subscriber
    # would stall the F/T stream. Enough samples to fill the kernel's socket buffers many
    # times over (zenoh's low-latency transport blocks here; the defaults drop).
    outputs = ZenohOutputs(daemon, "c1", "protobuf")
    endpoint = listen_locators(daemon)[0]
    published = threading.Event()

    def publish_many() -> None:
        for seq in range(200_000):
            outputs.publish("wrench/raw", wrench(seq))
        published.set()

    command = [sys.executable, "-c", STUCK_SUBSCRIBER, endpoint]
    with subprocess.Popen(command, stdout=subprocess.PIPE, text=True) as subscriber:
        assert subscriber.stdout is not None
        try:
            assert subscriber.stdout.readline().strip() == "subscribed"
            outputs.publish("wrench/raw", wrench(0))  # declares the publisher
            assert wait_until(lambda: outputs.matched("wrench/raw"))
            outputs.publish("wrench/raw", wrench(1))
            assert subscriber.stdout.readline().strip() == "stuck"
            worker = threading.Thread(target=publish_many, daemon=True)
            worker.start()
            # A hang guard, not a timing: the puts take seconds when nothing blocks.
            assert published.wait(90.0), "a put blocked behind a subscriber that stopped reading"
            assert outputs.publish_errors == 0
        finally:
            subscriber.kill()
            outputs.close()
