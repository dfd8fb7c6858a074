"""CPU cost of one F/T sample's processing on the pipeline thread: the Python path of
``Pipeline._process`` against its compiled twin (``FtStep``), on the same streams.

The streams are the virtual cell's (the paper cell, 3.2 s) as the daemon's drivers deliver
them, fed to the daemon's pipeline in host-time order (``tests/driver_streams.py``); the
sink takes the compiled encoder's bytes and wants the compensated wrench, as the zenoh
outputs with one subscriber do, but keeps them in memory (no zenoh ``put``: its cost is
the same on both paths). Both paths run alternately (python, twin, twin, python per
repeat); each figure is the median over repeats of the median per-sample
``time.thread_time`` of a run. With ``--gap-ms`` the thread sleeps that long before each
F/T sample, as the daemon's does between samples at 1000 Hz: the same work on caches the
sleep left cold.

Usage: ``python bench/ft_step_cost.py [--repeats K] [--gap-ms MS]``
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from driver_streams import (
    FT,
    ROBOT,
    TRACKER,
    driver_samples,
    offline_pipeline,
    paper_world,
    truth_calibration,
)

from ftbridge import sample_core
from ftbridge.daemon.wire.messages import Message
from ftbridge.daemon.wire.topics import TOPIC_WRENCH_COMPENSATED


class CompensatedBytes:
    """A sink of the compiled encoder's bytes that wants the compensated wrench only."""

    protobuf = True

    def __init__(self) -> None:
        self.count = 0

    def wants(self, topic: str) -> bool:
        return topic == TOPIC_WRENCH_COMPENSATED

    def publish(self, topic: str, sample: Message) -> None:
        self.count += 1

    def put_protobuf(self, topic: str, message_type: type[Message], data: bytes) -> None:
        self.count += 1


def per_sample_us(
    events: list[tuple[int, Any]], calibration: Any, twin: bool, gap_s: float
) -> float:
    """The median CPU of one F/T sample's processing over one run, us."""
    with sample_core.using("compiled"):
        pipeline = offline_pipeline(calibration, CompensatedBytes())
    if not twin:
        pipeline._step = None  # the Python path of _process
    elif pipeline._step is None:
        sys.exit("the compiled twin does not cover this configuration")
    times = []
    for rank, stamped in events:
        if rank == TRACKER:
            pipeline.add_tracker_sample(stamped)
        elif rank == ROBOT:
            pipeline.add_robot_sample(stamped)
        else:
            assert rank == FT
            if gap_s:
                time.sleep(gap_s)
            start = time.thread_time_ns()
            pipeline.process_ft_sample(stamped)
            times.append(time.thread_time_ns() - start)
    return statistics.median(times) / 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--gap-ms", type=float, default=0.0)
    args = parser.parse_args()
    if not sample_core.available():
        sys.exit(f"the compiled core is not installed: {sample_core.UNAVAILABLE_REASON}")
    world = paper_world(11)
    data = world.sample_dataset(start_s=2.0, end_s=5.2)
    events = driver_samples(data, np.random.default_rng(3))
    calibration = truth_calibration(world)
    results: dict[str, list[float]] = {"python": [], "twin": []}
    for _ in range(args.repeats):
        for path in ("python", "twin", "twin", "python"):
            results[path].append(
                per_sample_us(events, calibration, path == "twin", args.gap_ms / 1e3)
            )
    print(f"us CPU per F/T sample, median of {2 * args.repeats} runs (gap {args.gap_ms} ms):")
    for path, values in results.items():
        spread = ", ".join(f"{v:.1f}" for v in values)
        print(f"  {path:7s} {statistics.median(values):6.1f}   ({spread})")


if __name__ == "__main__":
    main()
