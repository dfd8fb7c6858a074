"""The daemon's zenoh interface: publishers, service queryables and the liveliness token.

Key expressions (docs/architecture.md), under ``ftbridge/<cell>/``:

| key | kind |
|---|---|
| ``wrench/raw``, ``wrench/filtered``, ``wrench/compensated`` | publisher (WrenchSample) |
| ``pose/sensor`` | publisher (SensorPose) |
| ``status`` | publisher (Status), 1 Hz |
| ``srv/status``, ``srv/calibration``, ``srv/tare``, ``srv/identify`` | queryables |
| ``alive`` | liveliness token |

Payloads are protobuf (``application/protobuf;ftbridge.<Message>``) or JSON by
configuration. A sample for a key no subscriber matches is neither encoded nor put
(zenoh's matching listener keeps one flag per publisher): at 7000 Hz the wrench topics
nobody reads would otherwise cost two encodings and two puts per sample, each put a
release and re-acquisition of the GIL that the receive thread may take in between
(``bench/profile_pipeline.py``). ``wants`` is a dictionary lookup and ``publisher_puts``
the publishers' own ``put``, so that the pipeline's compiled step
(``Pipeline._compiled_step``) asks and puts without a Python call in between. The recorder
is fed by the pipeline, not from here, so a recording holds every topic whoever
subscribes. Service replies are JSON documents (they
are for people and scripts). Services that change the calibration answer with an error
unless the configuration enables them (``[services]``).
"""

from __future__ import annotations

import functools
import json
import threading
from collections.abc import Callable
from typing import Any

import zenoh

from ftbridge.daemon.wire.messages import Message, PayloadEncoding, encode, zenoh_encoding
from ftbridge.daemon.wire.topics import TOKEN_ALIVE, cell_prefix, service_key
from ftbridge.errors import FtBridgeError

#: A service handler: the query's payload (may be empty) and parameters -> a JSON reply.
ServiceHandler = Callable[[bytes, str], dict[str, Any]]


class ZenohOutputs:
    """Publishes pipeline outputs on a zenoh session and serves the cell's queryables.

    Parameters
    ----------
    session : zenoh.Session
        An open session (see :mod:`ftbridge.daemon.runtime.zenoh_session`); not closed here.
    cell : str
    encoding : {"protobuf", "json"}
    """

    def __init__(self, session: zenoh.Session, cell: str, encoding: PayloadEncoding) -> None:
        self._session = session
        self._cell = cell
        self._prefix = cell_prefix(cell)
        self._encoding: PayloadEncoding = encoding
        self._publishers: dict[str, MatchedPublisher] = {}
        self._wanted = _Wanted()
        #: ``wants(topic)``: whether :meth:`publish` would put a sample on ``topic``: a
        #: subscriber matches, or the topic's publisher is not declared yet (the first
        #: sample declares it). A bound ``dict`` lookup: no Python frame once the topic is
        #: declared (before, the dictionary's ``__missing__`` answers).
        self.wants: Callable[[str], bool] = self._wanted.__getitem__
        #: The ``put`` of each declared topic's publisher, by topic: :meth:`put_protobuf`
        #: without its own calls once the topic is declared. A caller that puts through
        #: these counts a put that raises in :attr:`publish_errors`, as ``put_protobuf`` does.
        self.publisher_puts: dict[str, Callable[[bytes], object]] = {}
        self._queryables: list[Any] = []
        self._lock = threading.Lock()
        self._token = session.liveliness().declare_token(f"{self._prefix}/{TOKEN_ALIVE}")
        self.publish_errors = 0

    @property
    def protobuf(self) -> bool:
        """Whether samples go out as protobuf (then :meth:`put_protobuf` takes their bytes)."""
        return self._encoding == "protobuf"

    def publish(self, topic: str, sample: Message) -> None:
        """Encode ``sample`` and put it on ``ftbridge/<cell>/<topic>`` if anyone subscribes."""
        publication = self._publication(topic, type(sample))
        if publication.matching:
            self._put(publication, encode(sample, self._encoding))

    def put_protobuf(self, topic: str, message_type: type[Message], data: bytes) -> None:
        """Put a sample already encoded as protobuf (``data``, a ``message_type``) as
        :meth:`publish` would (with the protobuf encoding only)."""
        publication = self._publication(topic, message_type)
        if publication.matching:
            self._put(publication, data)

    def _publication(self, topic: str, message_type: type[Message]) -> MatchedPublisher:
        publication = self._publishers.get(topic)
        if publication is None:
            publisher = self._session.declare_publisher(
                f"{self._prefix}/{topic}",
                encoding=zenoh.Encoding(zenoh_encoding(message_type, self._encoding)),
                # Not express: see SAFE_DEFAULTS in ftbridge.daemon.runtime.zenoh_session.
                congestion_control=zenoh.CongestionControl.DROP,
            )
            publication = MatchedPublisher(
                publisher, functools.partial(self._wanted.__setitem__, topic)
            )
            self._publishers[topic] = publication
            self.publisher_puts[topic] = publisher.put
        return publication

    def _put(self, publication: MatchedPublisher, data: bytes) -> None:
        try:
            publication.publisher.put(data)
        except Exception:  # a closed session during shutdown: count, never crash the pipeline
            self.publish_errors += 1

    def matched(self, topic: str) -> bool:
        """Whether a subscriber matches ``ftbridge/<cell>/<topic>`` (False before the first
        sample on it declared its publisher)."""
        publication = self._publishers.get(topic)
        return publication is not None and publication.matching

    def serve(self, name: str, handler: ServiceHandler) -> None:
        """Answer queries on ``ftbridge/<cell>/srv/<name>`` with ``handler``'s JSON."""

        def on_query(query: zenoh.Query) -> None:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            try:
                reply = handler(payload, str(query.parameters))
            except (FtBridgeError, ValueError) as err:
                query.reply_err(json.dumps({"error": str(err)}).encode())
                return
            query.reply(
                query.key_expr, json.dumps(reply).encode(), encoding=zenoh.Encoding.APPLICATION_JSON
            )

        self._queryables.append(
            self._session.declare_queryable(service_key(self._cell, name), on_query)
        )

    def close(self) -> None:
        """Undeclare everything (the session stays open)."""
        for q in self._queryables:
            q.undeclare()
        for p in self._publishers.values():
            p.close()
        self._token.undeclare()  # type: ignore[no-untyped-call]
        self._queryables.clear()
        self._publishers.clear()
        self.publisher_puts.clear()
        self._wanted.clear()


class _Wanted(dict[str, bool]):
    """Whether a subscriber matches each declared topic (kept by their matching listeners);
    True for a topic not declared yet."""

    def __missing__(self, topic: str) -> bool:
        return True


class MatchedPublisher:
    """A publisher and whether any subscriber matches its key (kept by zenoh's matching
    listener, so a publish reads one attribute per sample).

    Parameters
    ----------
    publisher : zenoh.Publisher
        Undeclared by :meth:`close`.
    on_change : callable, optional
        Called with the new state whenever it is set (first here, then by the listener).
    """

    def __init__(self, publisher: Any, on_change: Callable[[bool], object] | None = None) -> None:
        self.publisher = publisher
        self._on_change = on_change
        self.matching = False
        self._lock = threading.Lock()
        self._heard = False  # the listener has reported: its state is newer than a read
        self._listener = publisher.declare_matching_listener(self._on_matching)
        initial = bool(publisher.matching_status.matching)
        with self._lock:
            if not self._heard:
                self._set(initial)

    def _on_matching(self, status: Any) -> None:
        with self._lock:
            self._heard = True
            self._set(bool(status.matching))

    def _set(self, matching: bool) -> None:
        self.matching = matching
        if self._on_change is not None:
            self._on_change(matching)

    def close(self) -> None:
        self._listener.undeclare()
        self.publisher.undeclare()
