"""CPU time per sample of the ROS 2 output (:mod:`ftbridge.daemon.ros2`), on the pipeline's
thread.

Three costs, each the median over ``--repeats`` batches of ``--samples`` samples of the
thread's CPU time (``time.thread_time_ns``, so other processes' load counts less than in
wall time) divided by the batch's size:

- ``encode``: one WrenchStamped in CDR with rosbags (:class:`WrenchStampedCdr`);
- ``publish_matched``: :meth:`Ros2Outputs.publish` while a subscriber (another session of
  this process, over loopback) matches: encode, attachment and zenoh put;
- ``unmatched``: the daemon's sink (:class:`FanOut` of the zenoh outputs and the ROS 2 node)
  asked whether it wants a topic nobody subscribes to -- all a sample costs then -- beside
  ``unmatched_zenoh_only``, the same question to the zenoh outputs alone (``[ros2]`` off).

Usage: ``python bench/ros2_encode_cost.py [--samples N] [--repeats R]``; prints JSON.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable
from typing import Any

from ftbridge.daemon.ros2.graph import topic_key
from ftbridge.daemon.ros2.publisher import Ros2Outputs
from ftbridge.daemon.ros2.settings import Ros2Settings
from ftbridge.daemon.ros2.wrench_cdr import WRENCH_STAMPED, WrenchStampedCdr
from ftbridge.daemon.runtime.outputs import ZenohOutputs
from ftbridge.daemon.runtime.sinks import FanOut
from ftbridge.daemon.runtime.zenoh_session import listen_locators, open_session
from ftbridge.daemon.wire.messages import PoseSource, WrenchSample

SETTINGS = Ros2Settings(0, "ftbridge", "/bench", "ft_sensor")


def samples(n: int) -> list[WrenchSample]:
    t0 = 1_766_000_000_000_000_000
    return [
        WrenchSample(
            seq=i,
            t_ns=i,
            utc_ns=t0 + i * 1_000_000,
            frame="sensor",
            force=(1.0, 2.0, 3.0 + i),
            torque=(0.1, 0.2, 0.3),
            pose_source=PoseSource.NONE,
        )
        for i in range(n)
    ]


def median_cpu_ns(
    batch: list[WrenchSample], each: Callable[[WrenchSample], object], repeats: int
) -> float:
    """Median over ``repeats`` of the thread's CPU ns per call of ``each`` over ``batch``."""
    per_sample = []
    for _ in range(repeats):
        cpu0 = time.thread_time_ns()
        for sample in batch:
            each(sample)
        per_sample.append((time.thread_time_ns() - cpu0) / len(batch))
    return statistics.median(per_sample)


def wait_for(condition: Callable[[], bool], timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise RuntimeError("no subscriber matched")
        time.sleep(0.01)


def measure(n: int, repeats: int) -> dict[str, Any]:
    batch = samples(n)
    cdr = WrenchStampedCdr()
    results: dict[str, Any] = {
        "samples_per_batch": n,
        "batches": repeats,
        "encode_us": median_cpu_ns(batch, lambda s: cdr.encode(s, "ft_sensor"), repeats) / 1e3,
    }
    daemon = open_session({}, "tcp/127.0.0.1:0")
    host = open_session(
        {"connect": {"endpoints": listen_locators(daemon)}, "listen": {"endpoints": []}}
    )
    outputs = ZenohOutputs(daemon, "bench", "protobuf")
    ros2 = Ros2Outputs(daemon, SETTINGS)
    sink = FanOut(outputs, ros2)
    try:
        outputs.publish("wrench/raw", batch[0])  # declares its publisher; nobody subscribes
        results["unmatched_us"] = (
            median_cpu_ns(batch, lambda s: sink.wants("wrench/raw"), repeats) / 1e3
        )
        results["unmatched_zenoh_only_us"] = (
            median_cpu_ns(batch, lambda s: outputs.wants("wrench/raw"), repeats) / 1e3
        )
        key = topic_key(0, "/bench/wrench/raw", WRENCH_STAMPED, ros2.type_hash)
        subscriber = host.declare_subscriber(key, lambda sample: None)
        wait_for(lambda: ros2.wants("wrench/raw"))
        results["publish_matched_us"] = (
            median_cpu_ns(batch, lambda s: ros2.publish("wrench/raw", s), repeats) / 1e3
        )
        subscriber.undeclare()  # type: ignore[no-untyped-call]
    finally:
        ros2.close()
        outputs.close()
        host.close()  # type: ignore[no-untyped-call]
        daemon.close()  # type: ignore[no-untyped-call]
    return results


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    parser.add_argument("--samples", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=51)
    args = parser.parse_args()
    print(json.dumps(measure(args.samples, args.repeats), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
