"""The names of the daemon's streams: one place, imported by every module that uses them.

A leaf module (it imports nothing of ftbridge), so the pipeline, the zenoh outputs, the
recorder, the monitor and clients of the interface all name a topic the same way. Zenoh key
expressions are ``ftbridge/<cell>/<topic>`` (:func:`cell_key`); an MCAP recording's channels
are the topics themselves.
"""

from __future__ import annotations

#: The first chunk of every key the daemon declares.
KEY_ROOT = "ftbridge"

# Inputs, as delivered by the drivers (recordings only).
TOPIC_INPUT_FT = "input/ft"
TOPIC_INPUT_TRACKER = "input/tracker"
TOPIC_INPUT_ROBOT = "input/robot"

# Outputs: published on zenoh and recorded.
TOPIC_WRENCH_RAW = "wrench/raw"
TOPIC_WRENCH_FILTERED = "wrench/filtered"
TOPIC_WRENCH_COMPENSATED = "wrench/compensated"
TOPIC_POSE_SENSOR = "pose/sensor"
TOPIC_STATUS = "status"

# Outputs for control (:mod:`ftbridge.daemon.runtime.control_outputs`): built and published only
# while a subscriber matches, never recorded (a replay of the inputs makes them again).
#: The compensated wrench of each raw sample, before the Kalman filter (no filter lag).
TOPIC_WRENCH_COMPENSATED_UNFILTERED = "wrench/compensated_unfiltered"
#: The compensated (filtered) wrench about the tool point, in ``[control] tcp_axes``.
TOPIC_WRENCH_TCP = "wrench/tcp"
#: The unfiltered compensated wrench about the tool point, in ``[control] tcp_axes``.
TOPIC_WRENCH_TCP_UNFILTERED = "wrench/tcp_unfiltered"
#: The sensor pose at every F/T sample (``pose/sensor`` has every ``pose_decimation``-th).
TOPIC_POSE_SENSOR_FULL = "pose/sensor_full"

#: ``WrenchSample.frame`` values: the reference point, then ``@`` and the axes when they are
#: not the point's own. ``sensor``: sensor origin, sensor axes; ``tcp``: the tool point,
#: its axes; ``tcp@sensor`` / ``tcp@tracker`` / ``tcp@base``: the tool point, the axes of the
#: sensor, the tracker or the robot base.
FRAMES = ("sensor", "tcp", "tcp@sensor", "tcp@tracker", "tcp@base")

#: The liveliness token a running daemon holds.
TOKEN_ALIVE = "alive"

# Queryables, under ``srv/``.
SERVICE_STATUS = "status"
SERVICE_CALIBRATION = "calibration"
SERVICE_TARE = "tare"
SERVICE_IDENTIFY = "identify"
SERVICE_TOOL = "tool"


def cell_prefix(cell: str) -> str:
    """``ftbridge/<cell>``: the root of one cell's keys."""
    return f"{KEY_ROOT}/{cell}"


def cell_key(cell: str, topic: str) -> str:
    """The zenoh key of one of a cell's topics, ``ftbridge/<cell>/<topic>``."""
    return f"{cell_prefix(cell)}/{topic}"


def service_key(cell: str, service: str) -> str:
    """The zenoh key of one of a cell's queryables, ``ftbridge/<cell>/srv/<service>``."""
    return f"{cell_prefix(cell)}/srv/{service}"
