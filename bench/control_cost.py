"""CPU cost of the outputs for control alone (:mod:`ftbridge.daemon.runtime.control_outputs`).

What the pipeline adds per sample once the compensation is done: the per-sample bound,
the unfiltered and TCP wrenches and the full-rate pose, each message built and
protobuf-encoded as for a subscriber (no put). Four cases: nobody subscribed, the bound
alone, the four control keys subscribed, both (TCP in tracker axes, and in tool axes).
``time.thread_time`` per sample, median over interleaved batches (the machine is shared).

Usage: ``python bench/control_cost.py [--batches N]``
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from ftbridge.daemon.calibration import Calibration
from ftbridge.daemon.runtime.control_outputs import ControlOutputs, ControlSettings, TcpAxes
from ftbridge.daemon.runtime.sync import SyncedPose
from ftbridge.daemon.wire.messages import Message, PoseSource, encode_protobuf
from ftbridge.daemon.wire.topics import (
    TOPIC_POSE_SENSOR_FULL,
    TOPIC_WRENCH_COMPENSATED_UNFILTERED,
    TOPIC_WRENCH_TCP,
    TOPIC_WRENCH_TCP_UNFILTERED,
)
from ftbridge.estimator.frames import exp_so3, make_transform
from ftbridge.estimator.payload import PayloadParams
from ftbridge.estimator.tool_point import ToolPoint

CONTROL_TOPICS = frozenset(
    {
        TOPIC_WRENCH_COMPENSATED_UNFILTERED,
        TOPIC_WRENCH_TCP,
        TOPIC_WRENCH_TCP_UNFILTERED,
        TOPIC_POSE_SENSOR_FULL,
    }
)


class EncodingSink:
    """Encodes what a subscriber of ``topics`` gets."""

    def __init__(self, topics: frozenset[str]) -> None:
        self._topics = topics

    def wants(self, topic: str) -> bool:
        return topic in self._topics

    def publish(self, topic: str, sample: Message) -> None:
        encode_protobuf(sample)


def outputs(control: bool, bound: bool, axes: TcpAxes = "tracker") -> ControlOutputs:
    payload = PayloadParams(176.0, np.array([0.03, 0.01, 0.04]))
    sigmas = np.repeat([0.05, 0.02, 2e-4, 0.005], 3)
    calibration = Calibration(payload, A_T_S=np.eye(4), payload_covariance=np.diag(sigmas**2))
    settings = ControlSettings(ToolPoint(np.array([0.0, 0.0, 0.2])), axes, bound)
    out = ControlOutputs(EncodingSink(CONTROL_TOPICS if control else frozenset()), settings)
    out.set_calibration(calibration, "tracker", payload_used=True)
    return out


def per_sample_us(out: ControlOutputs, pose: SyncedPose, n: int = 2000) -> float:
    wrench = np.arange(6.0)
    cpu0 = time.thread_time_ns()
    for k in range(n):
        sigma = out.sample_sigma(pose)
        # pose/sensor_full included
        out.publish(k, 0, 0, 0, pose, PoseSource.TRACKER, frozenset(), 0, wrench, wrench, sigma)
    return (time.thread_time_ns() - cpu0) / n / 1e3


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    parser.add_argument("--batches", type=int, default=15)
    args = parser.parse_args()
    A = make_transform(exp_so3(np.array([0.1, 0.2, 0.3])), np.zeros(3))
    quat = (1.0, 0.0, 0.0, 0.0)  # not read by the cost
    pose = SyncedPose(0, A, A[:3, :3], quat, "tracker", "tracker", False, False, 0, 0)
    cases = {
        "nobody subscribed": outputs(False, False),
        "per-sample bound": outputs(False, True),
        "control keys subscribed": outputs(True, False),
        "both, TCP in tracker axes": outputs(True, True),
        "both, TCP in tool axes": outputs(True, True, "tool"),
    }
    times: dict[str, list[float]] = {name: [] for name in cases}
    for _ in range(args.batches):
        for name, out in cases.items():
            times[name].append(per_sample_us(out, pose))
    for name, values in times.items():
        print(f"{name}: median {np.median(values):.1f} us CPU per sample")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
