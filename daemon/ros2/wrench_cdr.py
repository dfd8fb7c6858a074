"""``geometry_msgs/msg/WrenchStamped`` in CDR, encoded by rosbags' typestore.

One message per :class:`~ftbridge.daemon.wire.messages.WrenchSample`::

    header.stamp     = utc_ns as (sec, nanosec): sec = floor(utc_ns / 1e9), nanosec = the rest
    header.frame_id  = the ROS frame of the sample's frame
    wrench.force     = (fx, fy, fz), N
    wrench.torque    = (tx, ty, tz), N*m

CDR as ROS 2 writes it: the 4-byte encapsulation header (little-endian CDR, ``00 01 00 00``),
then the fields in order, each aligned to its size. ``builtin_interfaces/msg/Time.sec`` is an
int32, so a UTC time after 2038-01-19 (or before 1901) has no stamp: :meth:`encode` refuses it.
"""

from __future__ import annotations

from typing import Any

from rosbags.typesys import Stores, get_typestore

from ftbridge.daemon.wire.messages import WrenchSample

#: The ROS 2 type published.
WRENCH_STAMPED = "geometry_msgs/msg/WrenchStamped"

_INT32_MIN, _INT32_MAX = -(2**31), 2**31 - 1


class WrenchStampedCdr:
    """Encodes wrench samples as WrenchStamped; knows the type's RIHS01 hash.

    The message objects are built once and refilled per sample (the typestore's serializer
    only reads their attributes), so a sample allocates nothing but its payload; one thread
    encodes at a time (the pipeline's).
    """

    def __init__(self) -> None:
        # The definitions of Header, Wrench and Vector3 are the same in every ROS 2 release
        # with type hashes (Iron and later); Jazzy's store is the one of the rmw_zenoh
        # version followed (ftbridge.daemon.ros2.graph).
        self._store = get_typestore(Stores.ROS2_JAZZY)
        types = self._store.types
        # The store's classes are made at run time: their fields are unknown to mypy.
        self._time: Any = types["builtin_interfaces/msg/Time"](sec=0, nanosec=0)
        self._header: Any = types["std_msgs/msg/Header"](stamp=self._time, frame_id="")
        vector3 = types["geometry_msgs/msg/Vector3"]
        self._force: Any = vector3(x=0.0, y=0.0, z=0.0)
        self._torque: Any = vector3(x=0.0, y=0.0, z=0.0)
        wrench = types["geometry_msgs/msg/Wrench"](force=self._force, torque=self._torque)
        self._message = types[WRENCH_STAMPED](header=self._header, wrench=wrench)
        self.type_hash: str = self._store.hash_rihs01(WRENCH_STAMPED)

    def encode(self, sample: WrenchSample, frame_id: str) -> bytes:
        """The CDR bytes of ``sample`` with ``header.frame_id = frame_id``.

        Raises
        ------
        ValueError
            When ``sample.utc_ns`` does not fit ``builtin_interfaces/msg/Time``.
        """
        sec, nanosec = divmod(sample.utc_ns, 1_000_000_000)
        if not _INT32_MIN <= sec <= _INT32_MAX:
            raise ValueError(f"utc_ns {sample.utc_ns} is outside ROS 2 Time's int32 seconds")
        self._time.sec = sec
        self._time.nanosec = nanosec
        self._header.frame_id = frame_id
        force, torque = self._force, self._torque
        force.x, force.y, force.z = sample.force
        torque.x, torque.y, torque.z = sample.torque
        return bytes(self._store.serialize_cdr(self._message, WRENCH_STAMPED, little_endian=True))
