"""The ROS 2 node's settings, from ``[ros2]`` and the cell's name (no ROS library needed)."""

from __future__ import annotations

from dataclasses import dataclass, field

from ftbridge.daemon.config import Config
from ftbridge.daemon.ros2.graph import Qos, check_namespace
from ftbridge.errors import ConfigError

#: The frame of the daemon's wrench samples that ``frame_id`` names in ROS.
SENSOR_FRAME = "sensor"


@dataclass(frozen=True)
class Ros2Settings:
    """What the ROS 2 node is called and how it publishes (docs/ros2.md).

    Attributes
    ----------
    domain_id : int
        ``ROS_DOMAIN_ID`` of the ROS 2 hosts.
    node : str
        The node's name.
    namespace : str
        The node's namespace (``/`` or ``/a/b``); the topics are relative to it.
    frame_id : str
        ``header.frame_id`` of samples in the sensor frame.
    publish_flagged : bool
        Publish samples flagged as possibly wrong too (WrenchStamped has no flags).
    qos : Qos
    """

    domain_id: int
    node: str
    namespace: str
    frame_id: str
    publish_flagged: bool = False
    qos: Qos = field(default_factory=Qos)


def ros2_settings(config: Config) -> Ros2Settings | None:
    """The node's settings when ``[ros2]`` enables it, else None.

    Raises
    ------
    ConfigError
        When ``namespace`` is left to the cell's name and that is no ROS 2 name.
    """
    r = config.ros2
    if not r.enabled:
        return None
    namespace = r.namespace or f"/{config.cell.name}"
    try:
        check_namespace(namespace)
    except ValueError as err:
        raise ConfigError(
            f"ros2.namespace: the cell's name {config.cell.name!r} is no ROS 2 namespace "
            f"({err}); set [ros2] namespace"
        ) from None
    return Ros2Settings(r.domain_id, r.node, namespace, r.frame_id, r.publish_flagged)
