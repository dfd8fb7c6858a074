"""The ROS 2 graph as rmw_zenoh lays it onto zenoh: key expressions, QoS and liveliness tokens.

The format is that of ``rmw_zenoh_cpp`` 0.2.x (ROS 2 Jazzy) and 0.6 and later (Kilted,
Rolling), as its design document (``docs/design.md``, "Topic and Service name mapping" and
"Graph Cache") gives it:

- data: ``<domain_id>/<fully qualified name without the leading '/'>/<DDS type name>/<type
  hash>``, e.g. ``0/cell1/wrench/raw/geometry_msgs::msg::dds_::WrenchStamped_/RIHS01_...``;
- node token: ``@ros2_lv/<domain_id>/<zid>/<node_id>/<node_id>/NN/<enclave>/<namespace>/<node>``;
- publisher (``MP``) and service server (``SS``) token: ``@ros2_lv/<domain_id>/<zid>/<node_id>/
  <entity_id>/<kind>/<enclave>/<namespace>/<node>/<name>/<DDS type name>/<type hash>/<qos>``,

where enclave, namespace and name are *mangled* (every ``/`` replaced by ``%``, so the root
namespace is ``%``) and ``<qos>`` is rmw_zenoh's compact QoS form (:meth:`Qos.keyexpr`).
"""

from __future__ import annotations

import enum
import hashlib
import re
from dataclasses import dataclass

#: The hermetic zenoh namespace of rmw_zenoh's liveliness tokens (``**`` never matches it).
ADMIN_SPACE = "@ros2_lv"

#: rmw_zenoh's entity kinds.
NODE = "NN"
PUBLISHER = "MP"
SERVICE_SERVER = "SS"

#: A ROS 2 name token: a letter or underscore, then letters, digits and underscores.
_TOKEN = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


class Reliability(enum.IntEnum):
    """``rmw_qos_reliability_policy_e`` (rmw/types.h)."""

    RELIABLE = 1
    BEST_EFFORT = 2


class Durability(enum.IntEnum):
    """``rmw_qos_durability_policy_e``."""

    TRANSIENT_LOCAL = 1
    VOLATILE = 2


class History(enum.IntEnum):
    """``rmw_qos_history_policy_e``."""

    KEEP_LAST = 1
    KEEP_ALL = 2


@dataclass(frozen=True)
class Qos:
    """A publisher's QoS as rmw_zenoh advertises it (deadline, lifespan and liveliness at their
    defaults: infinite, infinite, automatic -- rmw_zenoh implements no others).

    The default is ROS 2's sensor-data profile (``rclcpp::SensorDataQoS``): best effort,
    volatile, the last 5 samples.
    """

    reliability: Reliability = Reliability.BEST_EFFORT
    durability: Durability = Durability.VOLATILE
    history: History = History.KEEP_LAST
    depth: int = 5

    def keyexpr(self) -> str:
        """rmw_zenoh's compact form: ``R:D:H,depth:dl_s,dl_ns:ls_s,ls_ns:lv,lease_s,lease_ns``.

        A value equal to rmw_zenoh's default (reliable, volatile, keep-last, depth 42,
        infinite durations, automatic liveliness) is left empty, so the sensor-data profile
        is ``2::,5:,:,:,,``.
        """

        def unless(value: int, default: int) -> str:
            return "" if value == default else str(int(value))

        return (
            f"{unless(self.reliability, Reliability.RELIABLE)}:"
            f"{unless(self.durability, Durability.VOLATILE)}:"
            f"{unless(self.history, History.KEEP_LAST)},{unless(self.depth, 42)}"
            ":,:,:,,"
        )


def check_name(kind: str, name: str) -> None:
    """Raise ValueError unless ``name`` is one ROS 2 name token (a node's or a topic's part)."""
    if _TOKEN.fullmatch(name) is None:
        raise ValueError(
            f"{kind} must be a ROS 2 name token (a letter or '_', then letters, digits, '_'), "
            f"got {name!r}"
        )


def check_namespace(namespace: str) -> None:
    """Raise ValueError unless ``namespace`` is ``/`` or ``/token(/token)*``."""
    if namespace == "/":
        return
    parts = namespace.split("/")
    if parts[0] != "" or len(parts) < 2:
        raise ValueError(f"namespace must start with '/', got {namespace!r}")
    for part in parts[1:]:
        check_name("each part of the namespace", part)


def fully_qualified(namespace: str, topic: str) -> str:
    """``/ns/topic`` for a topic relative to the node's namespace (``/`` for none)."""
    return f"{namespace.rstrip('/')}/{topic}"


def mangle(name: str) -> str:
    """A name with each ``/`` replaced by ``%`` (one key chunk; the root ``/`` is ``%``)."""
    return name.replace("/", "%")


def dds_type_name(ros_type: str) -> str:
    """``pkg/msg/Type`` -> ``pkg::msg::dds_::Type_`` (``srv`` alike), the name in DDS and CDR."""
    package, kind, name = ros_type.split("/")
    return f"{package}::{kind}::dds_::{name}_"


def topic_key(domain_id: int, topic: str, ros_type: str, type_hash: str) -> str:
    """The zenoh key expression of a fully qualified topic or service name."""
    return f"{domain_id}/{topic.strip('/')}/{dds_type_name(ros_type)}/{type_hash}"


@dataclass(frozen=True)
class Node:
    """One ROS 2 node on a zenoh session (rmw_zenoh: one context, one session).

    Attributes
    ----------
    domain_id : int
        ``ROS_DOMAIN_ID``.
    zid : str
        The zenoh session id as zenoh prints it (``str(session.info.zid())``).
    name : str
    namespace : str
        ``/`` or ``/a/b``.
    node_id : int
        The node's number within the session.
    enclave : str
        The SROS enclave (``/`` when none).
    """

    domain_id: int
    zid: str
    name: str
    namespace: str = "/"
    node_id: int = 0
    enclave: str = "/"

    def _prefix(self, entity_id: int, kind: str) -> str:
        return (
            f"{ADMIN_SPACE}/{self.domain_id}/{self.zid}/{self.node_id}/{entity_id}/{kind}/"
            f"{mangle(self.enclave)}/{mangle(self.namespace)}/{self.name}"
        )

    def token(self) -> str:
        """The node's liveliness token (kind ``NN``; its entity id is its node id)."""
        return self._prefix(self.node_id, NODE)

    def endpoint_token(
        self, entity_id: int, kind: str, name: str, ros_type: str, type_hash: str, qos: Qos
    ) -> str:
        """The liveliness token of this node's publisher (``kind`` :data:`PUBLISHER`) or
        service server (:data:`SERVICE_SERVER`) on the fully qualified ``name``."""
        return (
            f"{self._prefix(entity_id, kind)}/{mangle(name)}/{dds_type_name(ros_type)}/"
            f"{type_hash}/{qos.keyexpr()}"
        )


def entity_gid(token: str) -> bytes:
    """A 16-byte GID for the entity of a liveliness token: a hash of the token, so it is the
    same for the same entity and differs between entities.

    rmw_zenoh derives its GIDs from the token too, with XXH3-128; subscribers take the GID
    from each sample's attachment as it comes (``rmw_message_info_t.publisher_gid``), so a
    different hash only means that ``ros2 topic info --verbose`` (computed from the token on
    the ROS host) and the samples' GID differ.
    """
    return hashlib.blake2b(token.encode(), digest_size=16).digest()
