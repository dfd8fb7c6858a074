"""The ROS 2 output as a ROS 2 host running rmw_zenoh would see it, judged by independent
means: the key expressions, liveliness tokens and attachment layout of rmw_zenoh's design
document (ros2/rmw_zenoh, docs/design.md, the Jazzy 0.2.4+/Rolling 0.6+ format) written out
here by hand, the WrenchStamped type hash as ROS's own code generator printed it, and the
payload decoded by mcap_ros2 (Foxglove's CDR decoder, not rosbags that encoded it) from the
message definition text.

Real zenoh sessions on loopback: the daemon's side opened as the daemon opens its own, a
"ROS host" session connected to it with explicit endpoints.
"""

from __future__ import annotations

import json
import struct
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from mcap.records import Schema
from mcap_ros2.decoder import DecoderFactory
from message_builders import make
from sim_process import Daemon, SimLauncher, daemon_config

from ftbridge.daemon.config import NetFtSection, TrackerSection, parse_config
from ftbridge.daemon.demo.plan import DemoOptions, config_toml, demo_config
from ftbridge.daemon.ros2.publisher import Ros2Outputs
from ftbridge.daemon.ros2.settings import Ros2Settings, ros2_settings
from ftbridge.daemon.ros2.trigger_cdr import TriggerCdr
from ftbridge.daemon.ros2.wrench_cdr import WrenchStampedCdr
from ftbridge.daemon.runtime.sinks import FanOut
from ftbridge.daemon.runtime.zenoh_session import listen_locators, open_session
from ftbridge.daemon.wire.messages import Flag, Message, PoseSource, WrenchSample
from ftbridge.errors import ConfigError

#: geometry_msgs/msg/WrenchStamped's RIHS01 hash as rosidl_generator_c wrote it into
#: geometry_msgs' generated wrench_stamped__description.c (ROS 2 Kilted; the definition and
#: so the hash are the same in Jazzy and Rolling).
ROS_WRENCH_STAMPED_HASH = "RIHS01_8dc3deaf06b2ab281f9f9a742a8961c328ca7cec16e3fd6586d3a5c83fa78f77"
DDS_TYPE = "geometry_msgs::msg::dds_::WrenchStamped_"

#: The message definitions of ROS 2's .msg files (comments left out), concatenated the way
#: MCAP's ros2msg schemas are.
WRENCH_STAMPED_DEFINITION = """std_msgs/Header header
geometry_msgs/Wrench wrench
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
================================================================================
MSG: geometry_msgs/Wrench
Vector3 force
Vector3 torque
================================================================================
MSG: geometry_msgs/Vector3
float64 x
float64 y
float64 z
"""

#: std_srvs/srv/Trigger's RIHS01 hash as rosidl_generator_c wrote it into std_srvs'
#: generated trigger__struct.h (``std_srvs__srv__Trigger__TYPE_HASH``).
ROS_TRIGGER_HASH = "RIHS01_eeff2cd6fa5ad9d27cdf4dec64818317839b62f212a91e6b5304b634b2062c5f"
#: CDR of an empty request: the encapsulation header, then the one uint8 member ROS gives an
#: empty message.
EMPTY_REQUEST = b"\x00\x01\x00\x00\x00"
TRIGGER_RESPONSE_DEFINITION = "bool success\nstring message\n"

SETTINGS = Ros2Settings(domain_id=7, node="bridge", namespace="/cell1", frame_id="ft_link")


def data_key(topic: str) -> str:
    """rmw_zenoh's ``<domain>/<fully qualified name>/<type name>/<type hash>`` for SETTINGS."""
    return f"7/cell1/{topic}/{DDS_TYPE}/{ROS_WRENCH_STAMPED_HASH}"


def decoder(
    name: str = "geometry_msgs/msg/WrenchStamped", definition: str = WRENCH_STAMPED_DEFINITION
) -> Callable[[bytes], Any]:
    schema = Schema(id=1, name=name, encoding="ros2msg", data=definition.encode())
    decode = DecoderFactory().decoder_for("cdr", schema)
    assert decode is not None
    return decode


def parse_attachment(raw: bytes) -> tuple[int, int, bytes]:
    """The design document's layout: int64 sequence number, int64 ns since the epoch (both
    little-endian), one byte of GID length, the GID."""
    assert len(raw) == 8 + 8 + 1 + 16
    sequence, stamp = struct.unpack_from("<qq", raw)
    assert raw[16] == 16
    return sequence, stamp, raw[17:]


def wrench(
    seq: int, *, utc_ns: int = 1_766_000_000_123_456_789, flags: frozenset[Flag] = frozenset()
) -> WrenchSample:
    return make(
        WrenchSample,
        seq,
        10 + seq,
        utc_ns + seq,
        "sensor",
        (1.0 + seq, -2.0, 3.5),
        (0.1, -0.2, 0.3 * seq),
        PoseSource.TRACKER,
        flags,
    )


def wait_until(condition: Callable[[], bool], timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


@pytest.fixture
def sessions() -> Iterator[tuple[Any, Any]]:
    """The daemon's session (listening on a free loopback port) and a ROS host's."""
    daemon = open_session({}, "tcp/127.0.0.1:0")
    endpoint = listen_locators(daemon)[0]
    host = open_session({"connect": {"endpoints": [endpoint]}, "listen": {"endpoints": []}})
    yield daemon, host
    host.close()  # type: ignore[no-untyped-call]
    daemon.close()  # type: ignore[no-untyped-call]


class Received:
    """Samples a subscriber got: (payload, attachment) pairs."""

    def __init__(self) -> None:
        self.samples: list[tuple[bytes, bytes]] = []
        self._lock = threading.Lock()

    def __call__(self, sample: Any) -> None:
        attachment = sample.attachment.to_bytes() if sample.attachment is not None else b""
        with self._lock:
            self.samples.append((sample.payload.to_bytes(), attachment))

    def count(self) -> int:
        with self._lock:
            return len(self.samples)


def test_the_type_hashes_are_the_ones_ros_generates() -> None:
    assert WrenchStampedCdr().type_hash == ROS_WRENCH_STAMPED_HASH
    assert TriggerCdr().type_hash == ROS_TRIGGER_HASH


def live_tokens(host: Any, domain: int, until: Callable[[list[str]], bool]) -> list[str]:
    """The ``@ros2_lv`` tokens of ``domain`` once ``until`` holds for them (a token reaches
    another session a moment after its declaration)."""
    tokens: list[str] = []

    def ready() -> bool:
        replies = host.liveliness().get(f"@ros2_lv/{domain}/**", timeout=5)
        tokens[:] = [str(r.ok.key_expr) for r in replies if r.ok is not None]
        return until(tokens)

    assert wait_until(ready)
    return tokens


def call_trigger(host: Any, key: str, attachment: bytes | None) -> tuple[Any, int, int]:
    """Query a Trigger server as an rmw_zenoh client does; the reply and the time around."""
    before_ns = time.time_ns()
    replies = list(host.get(key, payload=EMPTY_REQUEST, attachment=attachment, timeout=5))
    after_ns = time.time_ns()
    assert len(replies) == 1
    return replies[0], before_ns, after_ns


def test_a_trigger_service_answers_as_rmw_zenoh_servers_do(sessions: tuple[Any, Any]) -> None:
    daemon, host = sessions
    outputs = Ros2Outputs(daemon, SETTINGS)
    calls: list[int] = []

    def handler() -> tuple[bool, str]:
        calls.append(1)
        if len(calls) > 1:
            raise RuntimeError("the store is gone")
        return True, "tared"

    key = f"7/cell1/tare/std_srvs::srv::dds_::Trigger_/{ROS_TRIGGER_HASH}"
    client_gid = bytes(range(100, 116))
    try:
        server = outputs.serve_trigger("tare", handler)
        # The token is declared after the queryable, so the queryable is known once it is.
        tokens = live_tokens(host, 7, lambda found: any("/SS/" in t for t in found))
        request = struct.pack("<qqB16s", 42, time.time_ns(), 16, client_gid)
        reply, before_ns, after_ns = call_trigger(host, key, request)
        refused, _, _ = call_trigger(host, key, None)  # no attachment: not a ROS client
        failed, _, _ = call_trigger(host, key, request)  # the handler raises: still answered
    finally:
        outputs.close()
    (service,) = [t.split("/") for t in tokens if t.split("/")[5] == "SS"]
    assert service[6:] == [
        "%", "%cell1", "bridge", "%cell1%tare", "std_srvs::srv::dds_::Trigger_", ROS_TRIGGER_HASH,
        "::,10:,:,:,,",  # ROS 2's services default: reliable, volatile, keep last 10
    ]  # fmt: skip
    publisher_ids = {t.split("/")[4] for t in tokens if t.split("/")[5] == "MP"}
    assert service[4] not in publisher_ids | {"0"}
    assert reply.ok is not None
    response = decoder("std_srvs/srv/Trigger_Response", TRIGGER_RESPONSE_DEFINITION)(
        reply.ok.payload.to_bytes()
    )
    assert (response.success, response.message) == (True, "tared")
    sequence, stamp_ns, gid = parse_attachment(reply.ok.attachment.to_bytes())
    assert (sequence, gid) == (42, client_gid)
    assert before_ns <= stamp_ns <= after_ns
    assert refused.err is not None
    assert server.bad_requests == 1
    assert failed.ok is not None
    failure = decoder("std_srvs/srv/Trigger_Response", TRIGGER_RESPONSE_DEFINITION)(
        failed.ok.payload.to_bytes()
    )
    assert not failure.success
    assert "RuntimeError: the store is gone" in failure.message
    assert server.failed_requests == 1
    assert calls == [1, 1]


def test_samples_on_the_rmw_zenoh_key_decode_as_wrench_stamped(
    sessions: tuple[Any, Any],
) -> None:
    daemon, host = sessions
    outputs = Ros2Outputs(daemon, SETTINGS)
    received = Received()
    try:
        outputs.publish("wrench/raw", wrench(0))  # nobody subscribes: not encoded, not put
        subscriber = host.declare_subscriber(data_key("wrench/raw"), received)
        assert wait_until(lambda: outputs.wants("wrench/raw"))
        assert not outputs.wants("wrench/filtered")
        before_ns = time.time_ns()
        for seq in range(1, 4):
            outputs.publish("wrench/raw", wrench(seq))
        outputs.publish("wrench/filtered", wrench(9))  # no subscriber on this one
        assert wait_until(lambda: received.count() == 3)
        after_ns = time.time_ns()
        subscriber.undeclare()
    finally:
        outputs.close()
    decode = decoder()
    gids = set()
    for index, (payload, attachment) in enumerate(received.samples):
        seq = index + 1
        sample = wrench(seq)
        message = decode(payload)
        assert payload[:4] == b"\x00\x01\x00\x00"  # CDR, little-endian
        assert message.header.frame_id == "ft_link"
        assert message.header.stamp.sec * 1_000_000_000 + message.header.stamp.nanosec == (
            sample.utc_ns
        )
        w = message.wrench
        assert (w.force.x, w.force.y, w.force.z) == tuple(sample.force)
        assert (w.torque.x, w.torque.y, w.torque.z) == tuple(sample.torque)
        sequence, stamp_ns, gid = parse_attachment(attachment)
        # The first sample a subscriber saw is the publisher's first: the one put while
        # nobody listened was never counted.
        assert sequence == seq
        assert before_ns <= stamp_ns <= after_ns
        gids.add(gid)
    assert len(gids) == 1
    assert outputs.counters.publish_errors == 0


def test_liveliness_tokens_announce_the_node_and_its_publishers(
    sessions: tuple[Any, Any],
) -> None:
    daemon, host = sessions
    outputs = Ros2Outputs(daemon, SETTINGS)
    try:
        tokens = live_tokens(host, 7, lambda found: len(found) >= 4)
    finally:
        outputs.close()
    zid = str(daemon.info.zid())
    nodes = [t.split("/") for t in tokens if t.split("/")[5] == "NN"]
    # @ros2_lv/<domain>/<zid>/<node_id>/<node_id>/NN/<enclave>/<namespace>/<node>
    assert nodes == [["@ros2_lv", "7", zid, "0", "0", "NN", "%", "%cell1", "bridge"]]
    publishers = sorted(t.split("/") for t in tokens if t.split("/")[5] == "MP")
    assert len(publishers) == 3
    topics = []
    for parts in publishers:
        # .../<node_id>/<entity_id>/MP/<enclave>/<namespace>/<node>/<topic>/<type>/<hash>/<qos>
        assert len(parts) == 13
        assert parts[:4] == ["@ros2_lv", "7", zid, "0"]
        assert parts[6:9] == ["%", "%cell1", "bridge"]
        assert parts[10:12] == [DDS_TYPE, ROS_WRENCH_STAMPED_HASH]
        # reliability:durability:history,depth:deadline:lifespan:liveliness, empty = the
        # rmw_zenoh default: best effort (2), volatile, keep last 5 -- the sensor-data profile
        reliability, durability, history, deadline, lifespan, liveliness = parts[12].split(":")
        assert (reliability, durability, history) == ("2", "", ",5")
        assert (deadline, lifespan, liveliness) == (",", ",", ",,")
        topics.append(parts[9].replace("%", "/"))
    assert sorted(topics) == [
        "/cell1/wrench/compensated",
        "/cell1/wrench/filtered",
        "/cell1/wrench/raw",
    ]
    entity_ids = [parts[4] for parts in publishers]
    assert len(set(entity_ids)) == 3
    assert "0" not in entity_ids  # the node's
    # Gone with the outputs: a ROS host's graph forgets the node.
    assert wait_until(lambda: not list(host.liveliness().get("@ros2_lv/7/**", timeout=1)))


def test_samples_whose_flags_make_them_wrong_are_withheld_and_counted(
    sessions: tuple[Any, Any],
) -> None:
    daemon, host = sessions
    outputs = Ros2Outputs(daemon, SETTINGS)
    raw, compensated = Received(), Received()
    stale = frozenset({Flag.POSE_STALE})
    try:
        subscribers = [
            host.declare_subscriber(data_key("wrench/raw"), raw),
            host.declare_subscriber(data_key("wrench/compensated"), compensated),
        ]
        assert wait_until(lambda: outputs.wants("wrench/raw"))
        assert wait_until(lambda: outputs.wants("wrench/compensated"))
        # A held pose makes the compensated wrench wrong, not the raw one.
        outputs.publish("wrench/compensated", wrench(1, flags=stale))
        outputs.publish("wrench/raw", wrench(1, flags=stale))
        # Within the extrapolation limit, after lost samples: valid samples.
        valid = frozenset({Flag.POSE_EXTRAPOLATED, Flag.INPUT_GAP})
        outputs.publish("wrench/compensated", wrench(2, flags=valid))
        # A stamp that may be off, a reading at the sensor's range: wrong everywhere.
        outputs.publish("wrench/raw", wrench(2, flags=frozenset({Flag.TIME_UNCERTAIN})))
        outputs.publish("wrench/raw", wrench(3, flags=frozenset({Flag.SENSOR_SATURATED})))
        outputs.publish("wrench/raw", wrench(4, utc_ns=2**31 * 1_000_000_000))  # no ROS Time
        outputs.publish("wrench/raw", wrench(5))
        assert wait_until(lambda: raw.count() == 2 and compensated.count() == 1)
        for subscriber in subscribers:
            subscriber.undeclare()
    finally:
        outputs.close()
    assert outputs.counters.withheld_flagged == 3
    assert outputs.counters.unencodable == 1
    # reported while running (the daemon logs it at the status rate), once per change
    line = outputs.report_if_changed()
    assert line is not None
    assert line.startswith("ROS 2: 3 flagged samples withheld, 1 without a ROS 2 time")
    assert outputs.report_if_changed() is None
    decode = decoder()
    assert [decode(p).wrench.force.x for p, _ in raw.samples] == [
        wrench(1).force[0],
        wrench(5).force[0],
    ]
    # The withheld ones took no sequence number.
    assert [parse_attachment(a)[0] for _, a in raw.samples] == [1, 2]
    ((payload, _),) = compensated.samples
    assert decode(payload).wrench.force.x == wrench(2).force[0]


def test_flagged_samples_go_out_when_configured(sessions: tuple[Any, Any]) -> None:
    daemon, host = sessions
    settings = Ros2Settings(7, "bridge", "/cell1", "ft_link", publish_flagged=True)
    outputs = Ros2Outputs(daemon, settings)
    received = Received()
    try:
        subscriber = host.declare_subscriber(data_key("wrench/filtered"), received)
        assert wait_until(lambda: outputs.wants("wrench/filtered"))
        outputs.publish("wrench/filtered", wrench(1, flags=frozenset({Flag.FILTER_SETTLING})))
        assert wait_until(lambda: received.count() == 1)
        subscriber.undeclare()
    finally:
        outputs.close()
    assert outputs.counters.withheld_flagged == 0


class ListSink:
    """A sink that keeps what it is given, wanting only ``wanted``."""

    def __init__(self, wanted: set[str]) -> None:
        self.wanted = wanted
        self.published: list[tuple[str, Message]] = []

    def publish(self, topic: str, sample: Message) -> None:
        self.published.append((topic, sample))

    def wants(self, topic: str) -> bool:
        return topic in self.wanted


def test_the_fan_out_wants_what_any_sink_wants_and_hands_on_to_all() -> None:
    a, b = ListSink({"wrench/raw"}), ListSink({"wrench/filtered"})
    sink = FanOut(a, b)
    assert sink.wants("wrench/raw")
    assert sink.wants("wrench/filtered")
    assert not sink.wants("wrench/compensated")
    sample = wrench(1)
    sink.publish("wrench/raw", sample)
    assert a.published == b.published == [("wrench/raw", sample)]


def test_ros2_configuration_defaults_to_the_cell_namespace() -> None:
    config = parse_config('[cell]\nname = "press_3"\n[ros2]\nenabled = true\ndomain_id = 4\n')
    settings = ros2_settings(config)
    assert settings == Ros2Settings(4, "ftbridge", "/press_3", "ft_sensor")
    assert ros2_settings(parse_config("")) is None  # off by default


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ("domain_id = 233", "ros2: domain_id must be 0 to 232"),
        ('node = "2fast"', "ros2: node must be a ROS 2 name"),
        ('namespace = "cell1"', "ros2: namespace must start with '/'"),
        ('namespace = "/a//b"', "ros2: each part of the namespace must be a ROS 2 name"),
        ('frame_id = ""', "ros2: frame_id must not be empty"),
    ],
)
def test_bad_ros2_keys_are_refused_by_name(table: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        parse_config(f"[ros2]\nenabled = true\n{table}\n")


def test_the_demo_with_a_ros2_domain_writes_a_configuration_that_enables_it(
    tmp_path: Path,
) -> None:
    def config(ros2_domain: int | None) -> Any:
        return demo_config(
            netft=NetFtSection(host="127.0.0.1"),
            tracker=TrackerSection(host="127.0.0.1"),
            state_dir=tmp_path,
            record_dir=tmp_path,
            encoding="protobuf",
            egm_port=0,
            ros2_domain=ros2_domain,
        )

    written = parse_config(config_toml(config(0)))
    assert ros2_settings(written) == Ros2Settings(0, "ftbridge", "/demo", "ft_sensor")
    assert ros2_settings(parse_config(config_toml(config(None)))) is None
    with pytest.raises(ConfigError, match="--ros2-domain"):
        DemoOptions(ros2_domain=233)


def test_a_cell_name_that_is_no_ros_name_needs_a_namespace() -> None:
    config = parse_config('[cell]\nname = "cell-1"\n[ros2]\nenabled = true\n')
    with pytest.raises(ConfigError, match=r"ros2\.namespace: the cell's name 'cell-1'"):
        ros2_settings(config)


@pytest.mark.multiprocess
@pytest.mark.flaky(reruns=2, reruns_delay=2)
def test_the_daemon_publishes_what_its_own_keys_carry(tmp_path: Path) -> None:
    """``ftbridge run`` with ``[ros2]`` on the sim: the ROS 2 samples of wrench/raw are the
    daemon's own ``ftbridge/<cell>/wrench/raw`` samples (matched by time stamp), and the
    ROS 2 tare stores the next calibration version."""
    launcher = SimLauncher()
    try:
        sim = launcher.start("--start-at", "96")
        extra = (
            "[ros2]\nenabled = true\ndomain_id = 3\ntare_service = true\n"
            "[services]\nallow_tare = true\n"
        )
        config = daemon_config(tmp_path, sim, cell="rosy", extra=extra)
        # Started only once the node is announced on the domain the configuration names.
        daemon = Daemon(config, wait_for=(r"(ROS 2 node /rosy/ftbridge on domain 3)",))
        try:
            ros, native, tare = _listen(daemon.endpoint)
        finally:
            daemon.stop()
    finally:
        launcher.close()
    decode = decoder()
    by_stamp = {doc["utc_ns"]: doc for doc in native}
    matched = 0
    sequences = []
    for payload, attachment in ros:
        message = decode(payload)
        assert message.header.frame_id == "ft_sensor"
        stamp = message.header.stamp.sec * 1_000_000_000 + message.header.stamp.nanosec
        sequences.append(parse_attachment(attachment)[0])
        doc = by_stamp.get(stamp)
        if doc is None:  # put while the other subscriber was not declared yet
            continue
        matched += 1
        # withheld: a wrong reading or an unsettled clock
        assert not {"sensor_saturated", "sensor_fault", "time_uncertain"} & set(doc["flags"])
        force = message.wrench.force
        assert [force.x, force.y, force.z] == doc["force"]
        torque = message.wrench.torque
        assert [torque.x, torque.y, torque.z] == doc["torque"]
    assert matched >= 100
    assert sequences == sorted(sequences)
    assert len(set(sequences)) == len(sequences)
    response = decoder("std_srvs/srv/Trigger_Response", TRIGGER_RESPONSE_DEFINITION)(tare)
    assert response.success, response.message
    assert "(version 2) in use" in response.message  # the truth was version 1


def _listen(endpoint: str) -> tuple[list[tuple[bytes, bytes]], list[Any], bytes]:
    """Subscribe to the ROS 2 key and the daemon's own wrench/raw until 300 of each came,
    then call the ROS 2 tare: the samples and the tare's response."""
    host = open_session({"connect": {"endpoints": [endpoint]}, "listen": {"endpoints": []}})
    ros = Received()
    native: list[Any] = []
    lock = threading.Lock()

    def on_native(sample: Any) -> None:
        with lock:
            native.append(json.loads(sample.payload.to_bytes()))

    try:
        tokens = live_tokens(host, 3, lambda found: len(found) >= 5)
        assert len([t for t in tokens if "/MP/" in t]) == 3
        assert len([t for t in tokens if "/SS/" in t]) == 1
        subscribers = [
            host.declare_subscriber("ftbridge/rosy/wrench/raw", on_native),
            host.declare_subscriber(f"3/rosy/wrench/raw/{DDS_TYPE}/{ROS_WRENCH_STAMPED_HASH}", ros),
        ]

        def enough() -> bool:
            with lock:
                return ros.count() >= 300 and len(native) >= 300

        assert wait_until(enough, timeout_s=60)
        for subscriber in subscribers:
            subscriber.undeclare()  # type: ignore[no-untyped-call]
        request = struct.pack("<qqB16s", 1, time.time_ns(), 16, bytes(16))
        key = f"3/rosy/tare/std_srvs::srv::dds_::Trigger_/{ROS_TRIGGER_HASH}"
        reply, _, _ = call_trigger(host, key, request)
        assert reply.ok is not None, reply.err.payload.to_bytes()
        tare = reply.ok.payload.to_bytes()
    finally:
        host.close()  # type: ignore[no-untyped-call]
    with lock:
        return list(ros.samples), list(native), tare
