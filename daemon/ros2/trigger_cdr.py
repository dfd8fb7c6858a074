"""``std_srvs/srv/Trigger`` in CDR and its RIHS01 type hash, with rosbags.

rosbags ships no ``std_srvs``, and a service's hash covers the service's whole type
description: ``request_message``, ``response_message`` and the ``event_message`` that ROS
generates for every service (``Trigger_Event``: a ``service_msgs/msg/ServiceEventInfo`` and
at most one request and one response). The definitions are registered here from
``std_srvs/srv/Trigger.srv`` and ``service_msgs/msg/ServiceEventInfo.msg`` into a store of
their own. ``ServiceEventInfo.client_gid`` is declared ``char[16]``, and ROS's IDL reads a
``.msg`` ``char`` as ``uint8``; rosbags' own ``ServiceEventInfo`` keeps it a char, which gives
another hash. With ``uint8`` the hash is the one ROS generates (``tests/test_ros2_output.py``
checks it against ROS's constant).
"""

from __future__ import annotations

from typing import Any

from rosbags.interfaces import Nodetype
from rosbags.typesys import Stores, get_typestore

TRIGGER = "std_srvs/srv/Trigger"
_REQUEST = "std_srvs/srv/Trigger_Request"
_RESPONSE = "std_srvs/srv/Trigger_Response"
_EVENT = "std_srvs/srv/Trigger_Event"
_EVENT_INFO = "service_msgs/msg/ServiceEventInfo"
_TIME = "builtin_interfaces/msg/Time"


def _base(name: str) -> tuple[Nodetype, tuple[str, int]]:
    return (Nodetype.BASE, (name, 0))


_DEFINITIONS: dict[str, Any] = {
    _TIME: ([], [("sec", _base("int32")), ("nanosec", _base("uint32"))]),
    _EVENT_INFO: (
        [
            ("REQUEST_SENT", "uint8", 0),
            ("REQUEST_RECEIVED", "uint8", 1),
            ("RESPONSE_SENT", "uint8", 2),
            ("RESPONSE_RECEIVED", "uint8", 3),
        ],
        [
            ("event_type", _base("uint8")),
            ("stamp", (Nodetype.NAME, _TIME)),
            ("client_gid", (Nodetype.ARRAY, (_base("uint8"), 16))),
            ("sequence_number", _base("int64")),
        ],
    ),
    _REQUEST: ([], []),  # empty: CDR and the hash give it one uint8 member
    _RESPONSE: ([], [("success", _base("bool")), ("message", _base("string"))]),
    _EVENT: (
        [],
        [
            ("info", (Nodetype.NAME, _EVENT_INFO)),
            ("request", (Nodetype.SEQUENCE, ((Nodetype.NAME, _REQUEST), 1))),
            ("response", (Nodetype.SEQUENCE, ((Nodetype.NAME, _RESPONSE), 1))),
        ],
    ),
    TRIGGER: (
        [],
        [
            ("request_message", (Nodetype.NAME, _REQUEST)),
            ("response_message", (Nodetype.NAME, _RESPONSE)),
            ("event_message", (Nodetype.NAME, _EVENT)),
        ],
    ),
}


class TriggerCdr:
    """Decodes Trigger requests and encodes responses; knows the service's RIHS01 hash."""

    def __init__(self) -> None:
        self._store = get_typestore(Stores.EMPTY)
        self._store.register(_DEFINITIONS)
        self._response = self._store.types[_RESPONSE]
        self.type_hash: str = self._store.hash_rihs01(TRIGGER)

    def check_request(self, payload: bytes) -> None:
        """Raise ValueError unless ``payload`` is a CDR ``Trigger_Request``."""
        try:
            self._store.deserialize_cdr(payload, _REQUEST)
        except Exception as err:  # rosbags raises assorted errors on short or odd input
            raise ValueError(f"not a CDR std_srvs/srv/Trigger request: {err}") from err

    def encode_response(self, success: bool, message: str) -> bytes:
        """A CDR ``Trigger_Response``."""
        response = self._response(success=success, message=message)
        return bytes(self._store.serialize_cdr(response, _RESPONSE, little_endian=True))
