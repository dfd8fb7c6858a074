"""A ``std_srvs/srv/Trigger`` server of the ROS 2 node, as rmw_zenoh maps services.

rmw_zenoh's design document ("Service Servers"): a *complete* queryable on the service's key
(``<domain>/<name>/std_srvs::srv::dds_::Trigger_/<type hash>``, the topics' format) and an
``SS`` liveliness token. A client's query carries the CDR request and an attachment with its
sequence number and GID; the reply carries the CDR response and an attachment with the same
sequence number and client GID and the reply's own timestamp. A query without a valid
attachment or request is counted and answered with an error.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import zenoh

from ftbridge.daemon.ros2.attachment import decode_attachment, encode_attachment
from ftbridge.daemon.ros2.graph import (
    SERVICE_SERVER,
    Durability,
    History,
    Node,
    Qos,
    Reliability,
    entity_gid,
    topic_key,
)
from ftbridge.daemon.ros2.trigger_cdr import TRIGGER, TriggerCdr

#: ROS 2's default service QoS (``rmw_qos_profile_services_default``): reliable, volatile,
#: the last 10.
SERVICES_QOS = Qos(Reliability.RELIABLE, Durability.VOLATILE, History.KEEP_LAST, 10)

#: What a Trigger server runs: ``(success, message)`` of the response.
TriggerHandler = Callable[[], tuple[bool, str]]


class TriggerService:
    """Serves ``name`` (fully qualified) for ``node`` on ``session`` with ``handler``.

    Parameters
    ----------
    session : zenoh.Session
    node : Node
    entity_id : int
        The server's number within the node (unique among its entities).
    name : str
        The fully qualified service name, e.g. ``/cell1/tare``.
    handler : callable
        Runs the service (on zenoh's thread) and gives the response.
    """

    def __init__(
        self,
        session: zenoh.Session,
        node: Node,
        entity_id: int,
        name: str,
        handler: TriggerHandler,
    ) -> None:
        self._cdr = TriggerCdr()
        self._handler = handler
        #: Queries that were no ROS 2 request (answered with an error).
        self.bad_requests = 0
        #: Requests whose handler raised (answered ``success: false`` with the reason).
        self.failed_requests = 0
        token = node.endpoint_token(
            entity_id, SERVICE_SERVER, name, TRIGGER, self._cdr.type_hash, SERVICES_QOS
        )
        self.gid = entity_gid(token)
        self._queryable = session.declare_queryable(
            topic_key(node.domain_id, name, TRIGGER, self._cdr.type_hash),
            self._on_query,
            complete=True,
        )
        self._token = session.liveliness().declare_token(token)

    @property
    def type_hash(self) -> str:
        """The RIHS01 hash of std_srvs/srv/Trigger in the key and token."""
        return self._cdr.type_hash

    def _on_query(self, query: Any) -> None:
        attachment = query.attachment.to_bytes() if query.attachment is not None else b""
        payload = query.payload.to_bytes() if query.payload is not None else b""
        try:
            sequence_number, _, client_gid = decode_attachment(attachment)
            self._cdr.check_request(payload)
        except ValueError as err:
            self.bad_requests += 1
            query.reply_err(str(err).encode())
            return
        try:
            success, message = self._handler()
        except Exception as err:
            self.failed_requests += 1
            success, message = False, f"the service failed: {type(err).__name__}: {err}"
        query.reply(
            query.key_expr,
            self._cdr.encode_response(success, message),
            attachment=encode_attachment(sequence_number, time.time_ns(), client_gid),
        )

    def close(self) -> None:
        """Undeclare the queryable and the token."""
        self._queryable.undeclare()  # type: ignore[no-untyped-call]
        self._token.undeclare()  # type: ignore[no-untyped-call]
