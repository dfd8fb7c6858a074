"""A ROS 2 node on the daemon's zenoh session: WrenchStamped publishers for rmw_zenoh hosts,
and the services it is asked to serve (:mod:`ftbridge.daemon.ros2.service`).

:class:`Ros2Outputs` is an :class:`~ftbridge.daemon.runtime.pipeline.OutputSink` for the
three wrench
topics. At start it declares the node's liveliness token and, per topic, a zenoh publisher on
the rmw_zenoh data key and the publisher's token, so ``ros2 topic list`` on a ROS 2 host of
the same zenoh network lists the topics whether anyone subscribes or not. A sample is encoded
only while a subscriber matches the key (zenoh's matching listener, as in
:mod:`ftbridge.daemon.runtime.outputs`): nobody listening costs nothing.

WrenchStamped has no place for the daemon's flags, so a sample whose flags say that its
number may be wrong would reach ROS as a plain number: it is withheld and counted unless
``publish_flagged`` says otherwise. Which flags those are depends on the stream
(:data:`WITHHELD_BY`): the raw wrench does not depend on the pose or the filter, the
filtered one not on the pose. ``pose_extrapolated`` (within ``[sync] max_extrapolation_ms``)
and ``input_gap`` (samples lost *before* this one) describe a valid sample and withhold
nothing.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import zenoh

from ftbridge.daemon.ros2.attachment import encode_attachment
from ftbridge.daemon.ros2.graph import PUBLISHER, Node, entity_gid, fully_qualified, topic_key
from ftbridge.daemon.ros2.service import TriggerHandler, TriggerService
from ftbridge.daemon.ros2.settings import SENSOR_FRAME, Ros2Settings
from ftbridge.daemon.ros2.wrench_cdr import WRENCH_STAMPED, WrenchStampedCdr
from ftbridge.daemon.runtime.outputs import MatchedPublisher
from ftbridge.daemon.wire.messages import Flag, Message, WrenchSample
from ftbridge.daemon.wire.topics import (
    TOPIC_WRENCH_COMPENSATED,
    TOPIC_WRENCH_FILTERED,
    TOPIC_WRENCH_RAW,
)

#: The daemon's topics published to ROS 2, under the node's namespace with the same names.
ROS2_TOPICS = (TOPIC_WRENCH_RAW, TOPIC_WRENCH_FILTERED, TOPIC_WRENCH_COMPENSATED)

# A wrong reading or a time stamp that may be off by the stream's delay: wrong on any stream.
_READING = frozenset({Flag.SENSOR_SATURATED, Flag.SENSOR_FAULT, Flag.TIME_UNCERTAIN})
_FILTERED = _READING | {Flag.FILTER_SETTLING}

#: Per topic, the flags that keep a sample from ROS 2 (unless ``publish_flagged``).
WITHHELD_BY: dict[str, frozenset[Flag]] = {
    TOPIC_WRENCH_RAW: _READING,
    TOPIC_WRENCH_FILTERED: _FILTERED,
    TOPIC_WRENCH_COMPENSATED: _FILTERED | {Flag.POSE_STALE, Flag.UNCALIBRATED},
}


@dataclass
class Ros2Counters:
    """What did not reach ROS 2 although a subscriber matched, per reason."""

    withheld_flagged: int = 0
    unencodable: int = 0
    publish_errors: int = 0


class Ros2Outputs:
    """The node, its publishers and their liveliness tokens on an open zenoh session.

    Parameters
    ----------
    session : zenoh.Session
        The daemon's session (not closed here).
    settings : Ros2Settings
    """

    def __init__(self, session: zenoh.Session, settings: Ros2Settings) -> None:
        self._settings = settings
        self._cdr = WrenchStampedCdr()
        self.counters = Ros2Counters()
        liveliness = session.liveliness()
        self.node = Node(
            settings.domain_id, str(session.info.zid()), settings.node, settings.namespace
        )
        self._tokens: list[Any] = [liveliness.declare_token(self.node.token())]
        self._publications: dict[str, _Publication] = {}
        for entity_id, topic in enumerate(ROS2_TOPICS, start=self.node.node_id + 1):
            name = fully_qualified(settings.namespace, topic)
            token = self.node.endpoint_token(
                entity_id, PUBLISHER, name, WRENCH_STAMPED, self._cdr.type_hash, settings.qos
            )
            publisher = session.declare_publisher(
                topic_key(settings.domain_id, name, WRENCH_STAMPED, self._cdr.type_hash),
                # Not express, dropped under congestion: as the daemon's own wrench keys
                # (ftbridge.daemon.runtime.zenoh_session).
                congestion_control=zenoh.CongestionControl.DROP,
            )
            self._publications[topic] = _Publication(
                publisher,
                entity_gid(token),
                frozenset() if settings.publish_flagged else WITHHELD_BY[topic],
            )
            self._tokens.append(liveliness.declare_token(token))
        self._session = session
        self._next_entity_id = self.node.node_id + len(ROS2_TOPICS) + 1
        self._services: list[TriggerService] = []
        self._reported = ""

    @property
    def type_hash(self) -> str:
        """The RIHS01 hash of WrenchStamped in the keys and tokens."""
        return self._cdr.type_hash

    def wants(self, topic: str) -> bool:
        """Whether a ROS 2 subscriber matches ``topic``'s key now."""
        publication = self._publications.get(topic)
        return publication is not None and publication.matching

    def publish(self, topic: str, sample: Message) -> None:
        """Put ``sample`` as WrenchStamped on ``topic``'s key if a subscriber matches."""
        publication = self._publications.get(topic)
        if publication is None or not publication.matching:
            return
        assert isinstance(sample, WrenchSample)  # ROS2_TOPICS carry wrenches only
        if not publication.withheld_by.isdisjoint(sample.flags):
            self.counters.withheld_flagged += 1
            return
        frame = sample.frame
        try:
            payload = self._cdr.encode(
                sample, self._settings.frame_id if frame == SENSOR_FRAME else frame
            )
        except ValueError:  # a UTC time ROS 2 cannot hold
            self.counters.unencodable += 1
            return
        publication.sequence += 1
        attachment = encode_attachment(publication.sequence, time.time_ns(), publication.gid)
        try:
            publication.publisher.put(payload, attachment=attachment)
        except Exception:  # a closed session during shutdown: count, never crash the pipeline
            self.counters.publish_errors += 1

    def report(self) -> str:
        """What matched subscribers did not get so far, per reason; empty when nothing."""
        c = self.counters
        bad = sum(server.bad_requests for server in self._services)
        failed = sum(server.failed_requests for server in self._services)
        if not (c.withheld_flagged or c.unencodable or c.publish_errors or bad or failed):
            return ""
        return (
            f"ROS 2: {c.withheld_flagged} flagged samples withheld, {c.unencodable} without "
            f"a ROS 2 time, {c.publish_errors} failed puts, {bad} service queries that were "
            f"no ROS 2 request, {failed} failed requests"
        )

    def report_if_changed(self) -> str | None:
        """:meth:`report` when it differs from the last one this returned, else None (the
        daemon logs it at the status rate)."""
        line = self.report()
        if line == self._reported:
            return None
        self._reported = line
        return line

    @property
    def services(self) -> tuple[TriggerService, ...]:
        """The services served (their request counters)."""
        return tuple(self._services)

    def serve_trigger(self, service: str, handler: TriggerHandler) -> TriggerService:
        """Serve ``std_srvs/srv/Trigger`` on ``service`` (relative to the node's namespace)."""
        server = TriggerService(
            self._session,
            self.node,
            self._next_entity_id,
            fully_qualified(self._settings.namespace, service),
            handler,
        )
        self._next_entity_id += 1
        self._services.append(server)
        return server

    def close(self) -> None:
        """Undeclare the services, the publishers and the tokens (the session stays open)."""
        for server in self._services:
            server.close()
        self._services.clear()
        for publication in self._publications.values():
            publication.close()
        for token in self._tokens:
            token.undeclare()
        self._publications.clear()
        self._tokens.clear()


class _Publication(MatchedPublisher):
    """A matched publisher with its GID and sequence number, and the flags that withhold a
    sample."""

    def __init__(self, publisher: Any, gid: bytes, withheld_by: frozenset[Flag]) -> None:
        super().__init__(publisher)
        self.gid = gid
        self.withheld_by = withheld_by
        self.sequence = 0
