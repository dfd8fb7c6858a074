"""A Foxglove WebSocket client written from the protocol's specification, for the tests.

The spec (foxglove/ws-protocol, ``docs/spec.md``): the client opens a WebSocket with a
subprotocol of the protocol; the server sends a ``serverInfo`` and an ``advertise`` of its
channels (JSON text frames: ``id``, ``topic``, ``encoding``, ``schemaName``,
``schemaEncoding``, and ``schema`` -- for protobuf, the serialized ``FileDescriptorSet`` in
base64); the client sends ``{"op": "subscribe", "subscriptions": [{"id", "channelId"}]}``
and receives binary ``Message Data`` frames::

    opcode 0x01 (uint8) | subscription id (uint32 LE) | log time ns (uint64 LE) | payload

foxglove-sdk 0.30 serves the protocol under the subprotocol name ``foxglove.sdk.v1``: it
answers a handshake that offers only the older name, ``foxglove.websocket.v1``, with HTTP 400.

Messages are decoded with classes built from the advertised schema alone (a fresh
descriptor pool, not ftbridge's generated module), as the Foxglove app does.
"""

from __future__ import annotations

import base64
import json
import struct
import time
from dataclasses import dataclass
from typing import Any

import websocket
from test_messages import fresh_message_class, plain_from_descriptor

SUBPROTOCOL = "foxglove.sdk.v1"
MESSAGE_DATA = 0x01
_HEADER = struct.Struct("<BIQ")


@dataclass(frozen=True)
class Advertised:
    """One channel of an ``advertise``."""

    id: int
    topic: str
    encoding: str
    schema_name: str
    schema_encoding: str
    schema: bytes


class FoxgloveClient:
    """A connection to a Foxglove WebSocket server on ``ws://host:port``.

    Parameters
    ----------
    url : str
    timeout_s : float
        Longest wait for one frame.
    """

    def __init__(self, url: str, timeout_s: float = 10.0) -> None:
        self.ws = websocket.create_connection(url, subprotocols=[SUBPROTOCOL], timeout=timeout_s)
        self.server_info: dict[str, Any] = {}
        self.channels: dict[str, Advertised] = {}
        self._subscriptions: dict[int, Advertised] = {}

    def read_hello(self, topics: set[str], timeout_s: float = 10.0) -> None:
        """Read frames until ``serverInfo`` came and every one of ``topics`` was advertised."""
        deadline = time.monotonic() + timeout_s
        while not (self.server_info and topics <= set(self.channels)):
            assert time.monotonic() < deadline, (self.server_info, sorted(self.channels))
            frame = self.ws.recv()
            if isinstance(frame, bytes):
                continue  # no subscription yet: a stray data frame is not ours to read
            self._on_text(json.loads(frame))

    def _on_text(self, op: dict[str, Any]) -> None:
        if op["op"] == "serverInfo":
            self.server_info = op
        elif op["op"] == "advertise":
            for c in op["channels"]:
                self.channels[c["topic"]] = Advertised(
                    c["id"],
                    c["topic"],
                    c["encoding"],
                    c["schemaName"],
                    c["schemaEncoding"],
                    base64.b64decode(c["schema"]),
                )

    def subscribe(self, *topics: str) -> None:
        """Subscribe to ``topics`` (advertised already), one subscription id each."""
        subscriptions = []
        for topic in topics:
            sub_id = len(self._subscriptions) + 1
            self._subscriptions[sub_id] = self.channels[topic]
            subscriptions.append({"id": sub_id, "channelId": self.channels[topic].id})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))

    def messages(self, count: int) -> list[tuple[str, int, dict[str, Any]]]:
        """The next ``count`` data frames: ``(topic, log time ns, decoded message)``."""
        out: list[tuple[str, int, dict[str, Any]]] = []
        while len(out) < count:
            frame = self.ws.recv()
            if not isinstance(frame, bytes):
                self._on_text(json.loads(frame))
                continue
            opcode, sub_id, log_time = _HEADER.unpack_from(frame)
            assert opcode == MESSAGE_DATA, opcode
            channel = self._subscriptions[sub_id]
            assert channel.encoding == "protobuf"
            assert channel.schema_encoding == "protobuf"
            parsed = fresh_message_class(channel.schema, channel.schema_name).FromString(
                frame[_HEADER.size :]
            )
            out.append((channel.topic, log_time, plain_from_descriptor(parsed)))
        return out

    def close(self) -> None:
        self.ws.close()
