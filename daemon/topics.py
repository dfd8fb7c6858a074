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
