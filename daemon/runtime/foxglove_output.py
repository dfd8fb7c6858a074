"""The live streams over the Foxglove WebSocket protocol (``[foxglove]``), with foxglove-sdk.

One channel per output topic, named as the MCAP recording names it (``wrench/raw``,
``wrench/filtered``, ``wrench/compensated``, ``pose/sensor``, ``status``), each with the
protobuf schema the recordings carry: the message's full name (``ftbridge.WrenchSample``)
and the serialized ``FileDescriptorSet`` of ``proto/ftbridge.proto``. So one Foxglove layout
(``examples/foxglove-layout.json``) plots a live daemon and a recording alike, with the same
message paths (``/wrench/raw.force[0]``). Protobuf rather than JSON: the schema is the wire
schema itself, with no second description to keep in step, and Foxglove decodes it into
the same typed fields it shows for a recording.

Messages are logged with their own time (``t_ns``, the host's monotonic clock) as log time,
as the recorder writes them. A sample is encoded only while a client subscribes to its
channel (:meth:`FoxgloveOutputs.wants`): with no Foxglove app connected, the pipeline
builds nothing for it.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any, TextIO

from ftbridge.daemon.config import FoxgloveSection
from ftbridge.daemon.wire.messages import (
    FILE_DESCRIPTOR_SET,
    Message,
    SensorPose,
    Status,
    WrenchSample,
    encode_protobuf,
    schema_name,
)
from ftbridge.daemon.wire.topics import (
    TOPIC_POSE_SENSOR,
    TOPIC_STATUS,
    TOPIC_WRENCH_COMPENSATED,
    TOPIC_WRENCH_FILTERED,
    TOPIC_WRENCH_RAW,
)
from ftbridge.errors import ConfigError

#: The topics served, and the message type of each.
FOXGLOVE_TOPICS: dict[str, type[Message]] = {
    TOPIC_WRENCH_RAW: WrenchSample,
    TOPIC_WRENCH_FILTERED: WrenchSample,
    TOPIC_WRENCH_COMPENSATED: WrenchSample,
    TOPIC_POSE_SENSOR: SensorPose,
    TOPIC_STATUS: Status,
}


class FoxgloveOutputs:
    """An output sink that logs the pipeline's outputs to a Foxglove WebSocket server.

    Parameters
    ----------
    server : foxglove.websocket.WebSocketServer
        The running server; stopped by :meth:`close`.
    channels : dict of str to foxglove.Channel
        One channel per topic, in the server's context.
    context : foxglove.Context
        The context of the server and the channels.
    """

    def __init__(self, server: Any, channels: dict[str, Any], context: Any) -> None:
        self._server = server
        # Held for the server's life: the channels stop reaching it once it is collected.
        self._context = context
        self._channels = channels
        self.publish_errors = 0

    @property
    def port(self) -> int:
        """The TCP port the server listens on (the one the OS chose for port 0)."""
        port: int = self._server.port
        return port

    def wants(self, topic: str) -> bool:
        """Whether a Foxglove client subscribes to ``topic`` now."""
        channel = self._channels.get(topic)
        return channel is not None and bool(channel.has_sinks())

    def publish(self, topic: str, sample: Message) -> None:
        """Encode ``sample`` and log it on its channel, if a client subscribes to it."""
        channel = self._channels.get(topic)
        if channel is None or not channel.has_sinks():
            return
        try:
            channel.log(encode_protobuf(sample), log_time=sample_time_ns(sample))
        except Exception:  # a server stopping during shutdown: count, never crash the pipeline
            self.publish_errors += 1

    def close(self) -> None:
        """Close the channels and stop the server."""
        for channel in self._channels.values():
            channel.close()
        self._server.stop()


def sample_time_ns(sample: Message) -> int:
    """The log time of a message, as the recorder takes it: ``t_ns`` of an output,
    ``host_ns`` of an input."""
    if isinstance(sample, WrenchSample | SensorPose | Status):
        return sample.t_ns
    return sample.host_ns


def start_foxglove(section: FoxgloveSection, cell: str) -> FoxgloveOutputs:
    """Start the WebSocket server of ``[foxglove]`` with one channel per output topic.

    Raises
    ------
    ConfigError
        When foxglove-sdk is not installed (the ``foxglove`` extra) or the port is taken.
    """
    try:
        import foxglove
    except ImportError as err:
        raise ConfigError(
            "[foxglove] is enabled but foxglove-sdk is not installed: "
            "pip install 'ftbridge[foxglove]'"
        ) from err
    # A context of our own: nothing logged elsewhere in the process reaches the server.
    context = foxglove.Context()
    channels = {
        topic: foxglove.Channel(
            topic,
            message_encoding="protobuf",
            schema=foxglove.Schema(
                name=schema_name(message_type), encoding="protobuf", data=FILE_DESCRIPTOR_SET
            ),
            context=context,
        )
        for topic, message_type in FOXGLOVE_TOPICS.items()
    }
    try:
        server = foxglove.start_server(
            name=f"ftbridge {cell}", host=section.host, port=section.port, context=context
        )
    except Exception as err:  # the SDK raises its own error type, e.g. for a port in use
        for channel in channels.values():
            channel.close()
        raise ConfigError(
            f"foxglove: cannot serve on {section.host}:{section.port} ({err})"
        ) from err
    return FoxgloveOutputs(server, channels, context)


@contextlib.contextmanager
def foxglove_outputs(
    section: FoxgloveSection, cell: str, log: TextIO
) -> Iterator[FoxgloveOutputs | None]:
    """The server of ``[foxglove]`` while the block runs (its address logged to ``log``), or
    None when it is off."""
    if not section.enabled:
        yield None
        return
    outputs = start_foxglove(section, cell)
    print(f"ftbridge run: foxglove on ws://{section.host}:{outputs.port}", file=log, flush=True)
    try:
        yield outputs
    finally:
        outputs.close()
        if outputs.publish_errors:
            print(
                f"ftbridge run: foxglove: {outputs.publish_errors} samples could not be logged",
                file=log,
                flush=True,
            )
