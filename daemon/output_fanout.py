"""One :class:`~ftbridge.daemon.pipeline.OutputSink` made of several: the daemon's zenoh
keys and, when configured, the ROS 2 publishers (:mod:`ftbridge.daemon.ros2`).

The pipeline builds a message only when its sink :meth:`~FanOut.wants` the topic, so a
topic nobody reads on any of the sinks costs nothing more than with one sink; each sink
still decides for itself whether to encode and put (its own matching subscribers).
"""

from __future__ import annotations

from collections.abc import Sequence

from ftbridge.daemon.messages import Message
from ftbridge.daemon.pipeline import OutputSink


class FanOut:
    """Publishes every sample to each of ``sinks`` in turn."""

    def __init__(self, sinks: Sequence[OutputSink]) -> None:
        self._sinks = tuple(sinks)

    def publish(self, topic: str, sample: Message) -> None:
        """Hand ``sample`` to every sink (each puts it only where a subscriber matches)."""
        for sink in self._sinks:
            sink.publish(topic, sample)

    def wants(self, topic: str) -> bool:
        """Whether any sink would put a sample on ``topic`` now."""
        # A loop, not any() over a generator (ruff's SIM110): asked three times per F/T
        # sample, and the generator costs about 0.7 us more each time (timeit, two sinks).
        for sink in self._sinks:  # noqa: SIM110
            if sink.wants(topic):
                return True
        return False
