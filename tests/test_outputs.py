"""The zenoh outputs put a sample only for keys a subscriber matches, and the pipeline's
compiled step puts through them as its Python path does (real sessions on loopback)."""

from __future__ import annotations

import collections
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest
from driver_streams import ROBOT, TRACKER, offline_pipeline
from message_builders import make
from test_pipeline_bytes import _streams

from ftbridge import sample_core
from ftbridge.daemon.runtime.outputs import ZenohOutputs
from ftbridge.daemon.runtime.zenoh_session import listen_locators, open_session
from ftbridge.daemon.wire.messages import PoseSource, WrenchSample, decode_protobuf
from ftbridge.daemon.wire.topics import (
    TOPIC_WRENCH_COMPENSATED,
    TOPIC_WRENCH_FILTERED,
    TOPIC_WRENCH_RAW,
)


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


def test_wants_follows_the_subscribers_and_publisher_puts_the_declared_topics(
    sessions: tuple[Any, Any],
) -> None:
    daemon, client = sessions
    outputs = ZenohOutputs(daemon, "c1", "protobuf")
    received: list[bytes] = []
    try:
        assert outputs.wants("wrench/raw")  # not declared: the first sample declares it
        assert outputs.publisher_puts == {}
        outputs.publish("wrench/raw", wrench(0))
        assert not outputs.wants("wrench/raw")  # declared, nobody listens
        assert set(outputs.publisher_puts) == {"wrench/raw"}
        subscriber = client.declare_subscriber(
            "ftbridge/c1/wrench/raw", lambda sample: received.append(sample.payload.to_bytes())
        )
        assert wait_until(lambda: outputs.wants("wrench/raw"))
        outputs.publisher_puts["wrench/raw"](b"\x08\x07")
        assert wait_until(lambda: received == [b"\x08\x07"])
        subscriber.undeclare()
        assert wait_until(lambda: not outputs.wants("wrench/raw"))
    finally:
        outputs.close()
    assert outputs.publisher_puts == {}
    assert outputs.wants("wrench/raw")  # undeclared again


def _through_zenoh(
    path: str, daemon: Any, events: list[Any], calibration: Any, fail_from: int, sent: list[bytes]
) -> tuple[int, dict[str, int]]:
    """The streams through a pipeline on ``path`` (python, twin) into zenoh outputs of cell
    ``path``, whose compensated wrench a subscriber appends to ``sent``; the compensated
    publisher is undeclared under the outputs at event ``fail_from``. The puts that failed,
    and the calls of ``put_protobuf`` by topic."""
    outputs = ZenohOutputs(daemon, path, "protobuf")
    try:
        outputs.put_protobuf(TOPIC_WRENCH_COMPENSATED, WrenchSample, b"")  # declares it
        assert wait_until(lambda: outputs.matched(TOPIC_WRENCH_COMPENSATED))
        calls: collections.Counter[str] = collections.Counter()
        put_protobuf = outputs.put_protobuf

        def counted(topic: str, message_type: type[Any], data: bytes) -> None:
            calls[topic] += 1
            put_protobuf(topic, message_type, data)

        outputs.put_protobuf = counted  # type: ignore[method-assign]
        with sample_core.using("compiled"):
            pipeline = offline_pipeline(calibration, outputs)
        assert pipeline._step is not None
        pipeline._utc_offset_ns = 0  # the UTC stamps from the same (wall) clock
        if path == "python":
            pipeline._step = None
        for k, (rank, stamped) in enumerate(events):
            if (k < fail_from and k % 100 == 0) or k == fail_from:
                # what was put arrives before more is put, and before the publisher goes
                published = pipeline.counters.published + 1
                assert wait_until(lambda: len(sent) == published)  # noqa: B023
            if k == fail_from:
                outputs._publishers[TOPIC_WRENCH_COMPENSATED].publisher.undeclare()
            if rank == TRACKER:
                pipeline.add_tracker_sample(stamped)
            elif rank == ROBOT:
                pipeline.add_robot_sample(stamped)
            else:
                pipeline.process_ft_sample(stamped)
        return outputs.publish_errors, dict(calls)
    finally:
        # the undeclared publisher took its matching listener with it
        outputs._publishers.pop(TOPIC_WRENCH_COMPENSATED, None)
        outputs.close()


@pytest.mark.skipif(not sample_core.available(), reason=sample_core.UNAVAILABLE_REASON)
def test_the_compiled_step_puts_through_the_publishers_as_the_python_path_puts(
    daemon: Any,
) -> None:
    # The pipeline's compiled step (FtStep) puts the compensated wrench through the
    # publisher's own put, not put_protobuf: the same bytes must arrive, and a put that
    # fails (the publisher undeclared under it, as at shutdown) is counted the same. The
    # subscriber is the session's own: its samples do not cross a link, whose transmission
    # queue drops samples on a loaded machine (congestion control DROP).
    events, calibration = _streams()
    events = events[: len(events) // 3]
    fail_from = 2 * len(events) // 3
    received: dict[str, list[bytes]] = {"python": [], "twin": []}

    def on_sample(sample: Any) -> None:
        received[str(sample.key_expr).split("/")[1]].append(sample.payload.to_bytes())

    subscriber = daemon.declare_subscriber(f"ftbridge/*/{TOPIC_WRENCH_COMPENSATED}", on_sample)
    try:
        runs = {
            path: _through_zenoh(path, daemon, events, calibration, fail_from, received[path])
            for path in ("python", "twin")
        }
    finally:
        subscriber.undeclare()
    assert len(received["python"]) > 500
    assert received["twin"] == received["python"]
    (python_errors, python_calls), (twin_errors, twin_calls) = runs["python"], runs["twin"]
    # the undeclared publisher's listener never reports it unmatched (zenoh 1.10): both
    # paths go on putting, and count every failed put
    assert twin_errors == python_errors > 100
    # the twin asked put_protobuf only to declare the topics nobody subscribes to
    assert twin_calls == {TOPIC_WRENCH_RAW: 1, TOPIC_WRENCH_FILTERED: 1}
    assert python_calls[TOPIC_WRENCH_COMPENSATED] > 500
