"""The Foxglove output: the WebSocket server of ``[foxglove]``, its schemas, the layout, and
recordings that Foxglove opens with the same schemas.

Every check reads what a Foxglove app would: frames from a client written from the
protocol's specification (``tests/foxglove_client.py``), and MCAP files through the ``mcap``
library's reader with message classes built from the stored schema alone.
"""

from __future__ import annotations

import json
import re
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from foxglove_client import FoxgloveClient
from mcap.reader import make_reader
from sim_process import Daemon, SimLauncher, SimProcess, daemon_config
from test_messages import example_wrench, fresh_message_class, plain_from_descriptor

from ftbridge.daemon.cli import build_parser
from ftbridge.daemon.config import FoxgloveSection, NetFtSection, TrackerSection, parse_config
from ftbridge.daemon.demo.plan import DemoOptions, config_toml, demo_config
from ftbridge.daemon.runtime.foxglove_output import FOXGLOVE_TOPICS, FoxgloveOutputs, start_foxglove
from ftbridge.daemon.runtime.sinks import FanOut, compose
from ftbridge.daemon.wire.messages import (
    FILE_DESCRIPTOR_SET,
    Message,
    encode_json,
    schema_name,
)
from ftbridge.daemon.wire.topics import TOPIC_WRENCH_COMPENSATED, TOPIC_WRENCH_RAW
from ftbridge.errors import ConfigError

LAYOUT = Path(__file__).resolve().parents[1] / "examples" / "foxglove-layout.json"


@pytest.fixture(autouse=True, scope="module")
def foxglove_runtime() -> None:
    """Start the SDK's runtime before the per-test leak check looks: the first server of a
    process opens a few sockets of the SDK's own (its async runtime) that live as long as
    the process, whatever is stopped; each server's listening socket closes with it."""
    start_foxglove(FoxgloveSection(enabled=True, port=0), "warm-up").close()


@pytest.fixture
def server() -> Iterator[FoxgloveOutputs]:
    outputs = start_foxglove(FoxgloveSection(enabled=True, port=0), "cell7")
    yield outputs
    outputs.close()


def eventually(condition: Callable[[], bool], timeout_s: float = 5.0) -> bool:
    """Poll ``condition`` until it holds or ``timeout_s`` passed (a state, not a rate)."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def test_the_server_advertises_each_output_with_its_protobuf_schema(
    server: FoxgloveOutputs,
) -> None:
    assert server.port > 0  # port 0 asked: the OS chose one, and the SDK reports it
    client = FoxgloveClient(f"ws://127.0.0.1:{server.port}")
    try:
        client.read_hello(set(FOXGLOVE_TOPICS))
    finally:
        client.close()
    assert client.server_info["name"] == "ftbridge cell7"
    for topic, message_type in FOXGLOVE_TOPICS.items():
        channel = client.channels[topic]
        assert (channel.encoding, channel.schema_encoding) == ("protobuf", "protobuf")
        assert channel.schema_name == schema_name(message_type)
        assert channel.schema == FILE_DESCRIPTOR_SET
        # A viewer builds the class from the advertised bytes alone.
        fresh_message_class(channel.schema, channel.schema_name)


def test_a_sample_is_encoded_only_for_a_subscribed_channel_and_decodes_from_the_schema(
    server: FoxgloveOutputs,
) -> None:
    client = FoxgloveClient(f"ws://127.0.0.1:{server.port}")
    try:
        client.read_hello({TOPIC_WRENCH_RAW})
        assert not server.wants(TOPIC_WRENCH_RAW)  # connected, but not subscribed
        client.subscribe(TOPIC_WRENCH_RAW)
        assert eventually(lambda: server.wants(TOPIC_WRENCH_RAW))
        assert not server.wants(TOPIC_WRENCH_COMPENSATED)
        sample = example_wrench()
        server.publish(TOPIC_WRENCH_COMPENSATED, sample)  # nobody listens: dropped unencoded
        server.publish(TOPIC_WRENCH_RAW, sample)
        [(topic, log_time, decoded)] = client.messages(1)
    finally:
        client.close()
    assert topic == TOPIC_WRENCH_RAW
    assert log_time == sample.t_ns
    assert decoded == json.loads(encode_json(sample))
    # A client gone: nothing wants the topic any more.
    assert eventually(lambda: not server.wants(TOPIC_WRENCH_RAW))
    assert server.publish_errors == 0


def test_the_port_taken_is_a_config_error(server: FoxgloveOutputs) -> None:
    with pytest.raises(ConfigError, match="foxglove: cannot serve"):
        start_foxglove(FoxgloveSection(enabled=True, port=server.port), "cell8")


def test_the_section_is_validated_and_off_by_default() -> None:
    assert not parse_config("", "test").foxglove.enabled
    with pytest.raises(ConfigError, match=r"foxglove: port must be 0..65535"):
        parse_config("[foxglove]\nenabled = true\nport = 70000\n", "test")
    assert parse_config("[foxglove]\nenabled = true\nport = 0\n", "test").foxglove.port == 0


def test_the_demo_flag_turns_the_server_on_in_the_daemons_configuration(tmp_path: Path) -> None:
    assert build_parser().parse_args(["demo", "--foxglove-port", "0"]).foxglove_port == 0
    assert build_parser().parse_args(["demo"]).foxglove_port is None
    with pytest.raises(ConfigError, match="--foxglove-port"):
        DemoOptions(foxglove_port=70000)
    common: dict[str, Any] = {
        "netft": NetFtSection(host="127.0.0.1", rdt_port=40001, http_port=40002),
        "tracker": TrackerSection(host="127.0.0.1", port=40004),
        "state_dir": tmp_path,
        "record_dir": tmp_path / "rec",
        "encoding": "protobuf",
        "egm_port": 40005,
    }
    assert not demo_config(**common).foxglove.enabled
    config = demo_config(**common, foxglove_port=0)
    assert config.foxglove == FoxgloveSection(enabled=True, host="127.0.0.1", port=0)
    assert parse_config(config_toml(config)) == config  # as `ftbridge run` will read it


class ListSink:
    """An output sink that keeps what it gets, wanting only ``topics``."""

    def __init__(self, *topics: str) -> None:
        self.topics = set(topics)
        self.got: list[tuple[str, Message]] = []

    def wants(self, topic: str) -> bool:
        return topic in self.topics

    def publish(self, topic: str, sample: Message) -> None:
        if topic in self.topics:
            self.got.append((topic, sample))


def test_fan_out_wants_what_any_sink_wants_and_gives_each_its_own() -> None:
    zenoh_like, foxglove_like = ListSink(TOPIC_WRENCH_RAW), ListSink(TOPIC_WRENCH_COMPENSATED)
    sink = compose(zenoh_like, None, foxglove_like)
    assert isinstance(sink, FanOut)
    assert sink.wants(TOPIC_WRENCH_RAW)
    assert sink.wants(TOPIC_WRENCH_COMPENSATED)
    assert not sink.wants("status")
    sample = example_wrench()
    sink.publish(TOPIC_WRENCH_RAW, sample)
    sink.publish(TOPIC_WRENCH_COMPENSATED, sample)
    assert zenoh_like.got == [(TOPIC_WRENCH_RAW, sample)]
    assert foxglove_like.got == [(TOPIC_WRENCH_COMPENSATED, sample)]
    assert compose(zenoh_like, None) is zenoh_like  # one sink: no fan-out in the hot path


# --- the layout ------------------------------------------------------------------------


def _field_exists(descriptor: Any, path: str) -> bool:
    """Whether ``force[0]``-style ``path`` names a field chain of ``descriptor``."""
    for part in path.split("."):
        name = re.sub(r"\[\d+\]$", "", part)
        field = descriptor.fields_by_name.get(name)
        if field is None:
            return False
        if field.message_type is not None:
            descriptor = field.message_type
    return True


def _layout_paths(node: Any) -> Iterator[str]:
    if isinstance(node, dict):
        for key, value in node.items():
            if key in ("value", "topicPath") and isinstance(value, str):
                yield value
            else:
                yield from _layout_paths(value)
    elif isinstance(node, list):
        for item in node:
            yield from _layout_paths(item)


def test_the_layout_plots_raw_against_compensated_on_the_served_topics() -> None:
    layout = json.loads(LAYOUT.read_text(encoding="utf-8"))
    paths = list(_layout_paths(layout["configById"]))
    plotted = {p for p in paths if "." in p}
    for axis in range(3):
        for quantity in ("force", "torque"):
            assert f"wrench/raw.{quantity}[{axis}]" in plotted
            assert f"wrench/compensated.{quantity}[{axis}]" in plotted
    for path in paths:
        topic, _, field_path = path.partition(".")
        assert topic in FOXGLOVE_TOPICS, path
        message_class = fresh_message_class(
            FILE_DESCRIPTOR_SET, schema_name(FOXGLOVE_TOPICS[topic])
        )
        assert not field_path or _field_exists(message_class.DESCRIPTOR, field_path), path
    # Every panel of the tree has its configuration.
    panels = re.findall(r'"([A-Za-z]+![A-Za-z0-9]+)"', json.dumps(layout["layout"]))
    assert set(panels) == set(layout["configById"])


# --- the daemon, live and recorded -----------------------------------------------------


@pytest.fixture
def start_sim() -> Iterator[Callable[..., SimProcess]]:
    launcher = SimLauncher()
    yield launcher.start
    launcher.close()


#: The line ``ftbridge run`` prints when its Foxglove server listens.
FOXGLOVE_LINE = r"foxglove on (ws://127\.0\.0\.1:\d+)"


@pytest.mark.multiprocess
@pytest.mark.flaky(reruns=2, reruns_delay=2)
def test_the_daemon_serves_foxglove_live_and_its_recording_has_the_same_schemas(
    start_sim: Callable[..., SimProcess], tmp_path: Path
) -> None:
    sim = start_sim("--start-at", "96")
    record = tmp_path / "rec"
    config = daemon_config(
        tmp_path,
        sim,
        cell="fox",
        extra=f'[foxglove]\nenabled = true\nport = 0\n[record]\ndir = "{record}"\n',
    )
    daemon = Daemon(config, wait_for=(FOXGLOVE_LINE,))
    wanted = {TOPIC_WRENCH_RAW, TOPIC_WRENCH_COMPENSATED}
    try:
        client = FoxgloveClient(daemon.found[FOXGLOVE_LINE])
        try:
            client.read_hello(set(FOXGLOVE_TOPICS))
            client.subscribe(TOPIC_WRENCH_RAW, TOPIC_WRENCH_COMPENSATED)
            # The compensated wrench goes out from the first served pose on, which a loaded
            # machine may bring after hundreds of raw samples: read until both topics came.
            received: list[tuple[str, int, dict[str, Any]]] = []
            while {topic for topic, _, _ in received} != wanted and len(received) < 20_000:
                received += client.messages(400)
        finally:
            client.close()
    finally:
        daemon.stop()
    by_topic: dict[str, list[dict[str, Any]]] = {}
    for topic, log_time, message in received:
        assert log_time == message["t_ns"]
        by_topic.setdefault(topic, []).append(message)
    assert set(by_topic) == wanted
    assert all(m["frame"] for m in by_topic[TOPIC_WRENCH_COMPENSATED])

    # The recording: every served topic is a channel with the schema advertised live, and
    # its messages decode from the file's schema alone.
    (path,) = record.iterdir()
    with path.open("rb") as file:
        reader = make_reader(file)
        summary = reader.get_summary()
        assert summary is not None
        schemas = summary.schemas
        recorded = {c.topic: schemas[c.schema_id] for c in summary.channels.values()}
        for topic, advertised in client.channels.items():
            stored = recorded[topic]
            assert (stored.name, stored.encoding, stored.data) == (
                advertised.schema_name,
                advertised.schema_encoding,
                advertised.schema,
            )
        decoded = 0
        for schema, _channel, entry in reader.iter_messages(topics=[TOPIC_WRENCH_COMPENSATED]):
            assert schema is not None
            parsed = fresh_message_class(schema.data, schema.name).FromString(entry.data)
            assert plain_from_descriptor(parsed)["t_ns"] == entry.log_time
            decoded += 1
        # It holds at least what went out live (recording began before the first client).
        assert decoded >= len(by_topic[TOPIC_WRENCH_COMPENSATED]) > 0
