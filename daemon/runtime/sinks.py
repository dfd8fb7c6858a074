"""Several output sinks behind the pipeline's one
(:class:`~ftbridge.daemon.runtime.pipeline.OutputSink`).

The daemon composes its sinks where it is assembled (:mod:`ftbridge.daemon.runtime.run_command`):
zenoh always, the ROS 2 node (:mod:`ftbridge.daemon.ros2`) and Foxglove when configured.
The pipeline builds a message when :meth:`FanOut.wants` says any sink wants it; each sink
then decides on its own whether it encodes and sends it, so a sink nobody listens to costs
one check per sample.
"""

from __future__ import annotations

from ftbridge.daemon.runtime.pipeline import OutputSink
from ftbridge.daemon.wire.messages import Message


class FanOut:
    """An output sink that hands every sample to each of ``sinks`` in turn.

    Parameters
    ----------
    sinks : OutputSink
        At least one.
    """

    def __init__(self, *sinks: OutputSink) -> None:
        if not sinks:
            raise ValueError("FanOut needs at least one sink")
        self._sinks = sinks

    def wants(self, topic: str) -> bool:
        """Whether any of the sinks wants ``topic`` now."""
        # A loop, not any() over a generator (ruff's SIM110): asked three times per F/T
        # sample, and the generator costs about 0.7 us more each time (timeit, two sinks).
        for sink in self._sinks:  # noqa: SIM110
            if sink.wants(topic):
                return True
        return False

    def publish(self, topic: str, sample: Message) -> None:
        """Give ``sample`` to every sink (each skips it when it has no listener)."""
        for sink in self._sinks:
            sink.publish(topic, sample)


def compose(*sinks: OutputSink | None) -> OutputSink:
    """One sink for the configured ``sinks`` (None: not configured); the only one as is."""
    present = [sink for sink in sinks if sink is not None]
    return present[0] if len(present) == 1 else FanOut(*present)
